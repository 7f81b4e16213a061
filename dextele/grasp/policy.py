"""The grasp-policy contract and the hand facts every policy is given.

A policy turns the operator's retargeted hand command into the command actually sent to the hand, once
per control cycle, so that each finger presses with the target force. The framework calls exactly two
methods: :meth:`GraspPolicy.reset` when the target force is known (at first contact) and
:meth:`GraspPolicy.step` every control cycle after that.

Joint vectors have the hand's actuator order :data:`ACTUATORS`; angles are the actuated joints' angles in
[rad] (0 = open, larger = more closed); forces are the hand's readings in [g].
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar, Optional

import numpy as np

ACTUATORS = ("pinky", "ring", "middle", "index", "thumb_bend", "thumb_rotate")
"""Actuator order of the Inspire hand (its drivers' order)."""

GRIP = np.array([True, True, True, True, True, False])
"""Actuators that press on the object; ``thumb_rotate`` only places the thumb and is not force-controlled."""

FORCE_LIMIT_G = 1000.0
"""The hand's force limit per finger [g] (Inspire RH56: 0..1000)."""


@dataclass(frozen=True)
class HandSpec:
    """What a policy may know about the hand.

    Attributes:
        lower: [6] lower joint limit of each actuated joint [rad].
        upper: [6] upper joint limit [rad].
        force_limit_g: Highest force any finger may be commanded to [g].
        stiffness_g_per_rad: [6] static force reading per radian of command beyond the measured angle
            [g/rad] (the position servo's gain expressed in force-reading units).
        dt: Control period [s].
    """

    lower: np.ndarray
    upper: np.ndarray
    force_limit_g: float
    stiffness_g_per_rad: np.ndarray
    dt: float

    def clip(self, theta: np.ndarray) -> np.ndarray:
        """``theta`` [6] clipped into the joint limits."""
        return np.clip(theta, self.lower, self.upper)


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
            constructor takes ``model_path`` (None: the built-in models) and the CLI's ``--model`` reaches it.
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
            hand: The hand facts: joint limits [rad], force limit [g], servo stiffness [g/rad] and the
                control period ``hand.dt`` [s] at which :meth:`step` is called.
            model_path: A force-model file written by ``dextele grasp fit`` (None: the built-in models);
                given to the constructor as ``model_path=`` only when :attr:`uses_force_model` is set.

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
            target_force: [6] target reading per actuator [g]; NaN where the actuator is not
                force-controlled (``thumb_rotate``).
        """

    @abc.abstractmethod
    def step(self, theta1_prior: np.ndarray, theta2: np.ndarray, force: np.ndarray) -> np.ndarray:
        """One control cycle.

        Args:
            theta1_prior: [6] the operator's retargeted command [rad].
            theta2: [6] measured joint angles [rad].
            force: [6] measured force readings [g].

        Returns:
            [6] the command to send [rad].
        """


def target_vector(target_g: float) -> np.ndarray:
    """[6] per-actuator target: ``target_g`` on every gripping finger, NaN on ``thumb_rotate``."""
    return np.where(GRIP, float(target_g), np.nan)
