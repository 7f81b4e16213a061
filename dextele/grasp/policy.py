"""The grasp-policy contract and the hand facts every policy is given.

A policy turns the operator's retargeted hand command into the command actually sent to the hand, once
per control cycle, so that each finger presses with the target force. The framework calls exactly two
methods: :meth:`GraspPolicy.reset` when the target force is known (at first contact) and
:meth:`GraspPolicy.step` every control cycle after that.

Joint vectors have the hand's actuator order (:attr:`HandSpec.actuators`, the order of the robot's
``hands.<side>.joints``); angles are the actuated joints' angles in [rad] (the open pre-shape at or near the
lower limits, larger = more closed); forces are the hand's readings in [g]. ``NaN`` in a reading means the
sensor dropped it; a policy that returns ``NaN`` is held at the last safe command, with a warning.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import numpy as np


@dataclass(frozen=True, eq=False)
class HandSpec:
    """What a policy may know about the hand (A actuators).

    Attributes:
        lower: [A] lower joint limit of each actuated joint [rad].
        upper: [A] upper joint limit [rad].
        force_limit_g: Highest force any finger may be commanded to [g].
        stiffness_g_per_rad: [A] static force reading per radian of command beyond the measured angle
            [g/rad] (the position servo's gain expressed in force-reading units).
        dt: Control period [s].
        actuators: [A] actuator names (the robot's ``hand_model.actuators``).
        grip: [A] bool: the actuators that press on the object (force-controlled); the others only place
            fingers and follow the operator's command.
        force_model: The hand's fitted force model (``hand_model.force_model``; None: it has none).
        name: The hand, for messages (``"<hand model> (<robot> <side>)"``).
    """

    lower: np.ndarray
    upper: np.ndarray
    force_limit_g: float
    stiffness_g_per_rad: np.ndarray
    dt: float
    actuators: tuple[str, ...]
    grip: np.ndarray
    force_model: Optional[Path] = None
    name: str = "hand"

    @property
    def n(self) -> int:
        """Number of actuators A."""
        return len(self.actuators)

    def clip(self, theta: np.ndarray) -> np.ndarray:
        """``theta`` [A] clipped into the joint limits."""
        return np.clip(theta, self.lower, self.upper)

    def target(self, target_g: float) -> np.ndarray:
        """[A] per-actuator target: ``target_g`` on every gripping actuator, NaN on the others."""
        return np.where(self.grip, float(target_g), np.nan)


class GraspPolicy(abc.ABC):
    """A grasp policy.

    Subclasses implement :meth:`reset` and :meth:`step` and are registered through the
    ``dextele_grasp_policies`` hook. The framework builds every policy with
    ``get_registry().create("grasp_policy", name, hand=..., model_path=...)``, which calls
    :meth:`from_options`: the constructor receives ``hand`` positionally, plus ``model_path=`` when the
    policy sets :attr:`uses_force_model`. A policy need not enforce the hand's limits itself: the caller
    passes every command through :class:`dextele.grasp.safety.SafetyFilter`, which holds the last safe
    command (and logs an error naming the policy, once per trial) when :meth:`step` returns NaN.

    Attributes:
        name: The name users select the policy by.
        uses_force_model: True for a policy built on a force model (``dextele grasp fit``): its
            constructor takes ``model_path`` (None: the hand's own, :attr:`HandSpec.force_model`) and the
            CLI's ``--model`` reaches it.
    """

    name: str = ""
    uses_force_model: ClassVar[bool] = False

    def __init__(self, hand: HandSpec, **options):
        if options:
            raise TypeError(f"{type(self).__name__}: unknown options {sorted(options)}")
        self.hand = hand

    @classmethod
    def from_options(cls, *, hand: HandSpec, model_path: Optional[str] = None) -> "GraspPolicy":
        """The options contract of a grasp policy: what :meth:`dextele.plugins.Registry.create` passes.

        Args:
            hand: The hand facts: actuator names and which grip, joint limits [rad], force limit [g], servo
                stiffness [g/rad], the hand's own force model and the control period ``hand.dt`` [s] at
                which :meth:`step` is called.
            model_path: A force-model file written by ``dextele grasp fit`` (None: the hand's own,
                ``hand.force_model``); given to the constructor as ``model_path=`` only when
                :attr:`uses_force_model` is set.

        Returns:
            ``cls(hand)`` or ``cls(hand, model_path=model_path)``.

        Raises:
            PluginError: ``hand`` is not a :class:`HandSpec`.
        """
        from dextele.errors import PluginError

        if not isinstance(hand, HandSpec):
            raise PluginError(f"grasp policy {cls.name!r}: option hand: {type(hand).__name__}; expected a "
                              f"dextele.grasp.policy.HandSpec")
        if cls.uses_force_model and model_path is not None:
            return cls(hand, model_path=model_path)
        return cls(hand)

    @abc.abstractmethod
    def reset(self, target_force: np.ndarray) -> None:
        """Start a grasp.

        Args:
            target_force: [A] target reading per actuator [g]; NaN where the actuator is not
                force-controlled (not in :attr:`HandSpec.grip`).
        """

    @abc.abstractmethod
    def step(self, theta1_prior: np.ndarray, theta2: np.ndarray, force: np.ndarray) -> np.ndarray:
        """One control cycle.

        Args:
            theta1_prior: [A] the operator's retargeted command [rad].
            theta2: [A] measured joint angles [rad].
            force: [A] measured force readings [g].

        Returns:
            [A] the command to send [rad].
        """


class SlipReflex:
    """Grip harder when the grip gives way: the target force a policy tracks, raised on a loss of grip.

    A person who feels an object start to slip squeezes harder within a tenth of a second, then relaxes
    towards the grip they meant once it holds. This is the same reflex on the readings a policy has. Its
    signal is the mean reading of the gripping fingers (dropped readings left out); it can be low-passed
    (gain ``smooth`` per cycle), but is not by default: the reflex must act within a cycle or two, and
    ``min_drop_g`` keeps the readings' noise from counting.

    * The grip is *settled* once that signal has stayed at ``settle`` x the mean target or above for
      ``steady_s``.
    * Once settled, a signal below the target by ``drop`` x the target, and by ``min_drop_g`` at least, is a
      loss of grip: the load has grown (the object is lifted off its support or accelerated) or the object
      moves in the fingers.
    * The target is then raised to ``boost`` x the target given to :meth:`reset` (at most
      ``hand.force_limit_g``) and decays back towards it with the time constant ``tau``; the grip must
      settle again before the next boost.

    Args:
        hand: The hand facts (which actuators grip, the force limit, the control period).
        drop: Relative shortfall that counts as a loss of grip.
        min_drop_g: Smallest shortfall that counts [g].
        boost: Factor on the target right after a loss of grip.
        tau: Time constant of the return to the target [s] (``inf``: the raised target is kept).
        settle: Fraction of the target the signal must hold before a loss of grip can count.
        steady_s: How long it must hold it [s].
        smooth: Low-pass gain per cycle of the signal (1: the raw mean reading).

    Attributes:
        filled: [A] the target now with 0 in place of NaN (what a policy's loss compares the readings with);
            a new array only when the target changes.
    """

    def __init__(self, hand: HandSpec, drop: float = 0.1, min_drop_g: float = 6.0, boost: float = 1.5,
                 tau: float = 0.3, settle: float = 0.9, steady_s: float = 0.1, smooth: float = 1.0):
        self.hand, self.drop, self.min_drop_g = hand, drop, min_drop_g
        self.boost, self.tau, self.settle, self.smooth = boost, tau, settle, smooth
        self.steady_cycles = max(1, int(round(steady_s / hand.dt)))
        self.reset(hand.target(0.0))

    def reset(self, target_force: np.ndarray) -> None:
        """Start a grasp at ``target_force`` [A] [g] (NaN off the gripping actuators)."""
        self.base = np.asarray(target_force, dtype=float)
        self._idx = np.flatnonzero(self.hand.grip & np.isfinite(self.base) & (self.base > 0))
        self._target = self.base.copy()
        self.filled = np.nan_to_num(self._target)
        self._wanted = float(self.base[self._idx].mean()) if len(self._idx) else 0.0
        self.factor = 1.0
        self.signal = float("nan")
        self.steady = 0
        self.fired = 0

    @property
    def settled(self) -> bool:
        """Whether a loss of grip would count now."""
        return self.steady >= self.steady_cycles

    @property
    def target(self) -> np.ndarray:
        """[A] the target [g] now."""
        return self._target

    def update(self, force: np.ndarray) -> np.ndarray:
        """The target [A] [g] for this cycle, given the readings ``force`` [A] [g] (NaN: dropped)."""
        idx = self._idx
        if not len(idx):
            return self._target
        values = np.asarray(force, dtype=float)[idx]
        values = values[values == values]          # dropped (NaN) readings left out
        if not len(values):
            return self._target
        if self.factor != 1.0:
            self.factor = 1.0 + (self.factor - 1.0) * math.exp(-self.hand.dt / self.tau)
            if self.factor - 1.0 < 1e-6:
                self.factor = 1.0
            self._set_target()
        reading = float(values.mean())
        if math.isnan(self.signal):
            self.signal = reading
        else:
            self.signal += self.smooth * (reading - self.signal)
        wanted = self._wanted
        settled = self.settled
        if settled and wanted - self.signal > max(self.drop * wanted, self.min_drop_g):
            self.factor = self.boost
            self._set_target()
            self.steady = 0
            self.fired += 1
        elif not settled:
            self.steady = self.steady + 1 if self.signal >= self.settle * wanted else 0
        return self._target

    def _set_target(self) -> None:
        idx = self._idx
        self._target = self.base.copy()
        self._target[idx] = np.minimum(self.base[idx] * self.factor, self.hand.force_limit_g)
        self.filled = np.nan_to_num(self._target)
        self._wanted = float(self._target[idx].mean())
