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
