"""The safety layer between any grasp policy and the hand.

Three rules, applied to every command whatever policy produced it:

* a command never asks a finger for more than the hand's force limit: beyond the measured angle a
  position servo's force grows with ``stiffness * (theta1 - theta2)``, so ``theta1`` is capped at
  ``theta2 + force_limit / stiffness`` (and clipped into the joint limits);
* a NaN or missing sensor reading (or a NaN command) holds the last command that passed these checks; a
  NaN or infinite command from the policy while the readings are good is also logged as an error naming the
  policy, once per grasp (:meth:`SafetyFilter.reset`), so a broken policy is not silently held forever;
* a target force outside the hand's range is clamped into it, with a warning.
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from dextele.grasp.policy import HandSpec

log = logging.getLogger(__name__)

MIN_TARGET_G = 10.0
"""Smallest target force the hand can hold reliably [g] (below its reading noise)."""


class SafetyFilter:
    """Checks every command against the hand's limits.

    Args:
        hand: The hand facts.
        margin_g: Force kept in reserve below the hand's limit [g].
        source: What proposes the commands, as the error about a NaN command names it (e.g.
            ``"grasp policy 'mpc-rf'"``).

    Attributes:
        holds: Commands held since :meth:`reset` (bad readings and bad commands).
        bad_commands: Of those, the commands that were NaN or infinite while the readings were good.
    """

    def __init__(self, hand: HandSpec, margin_g: float = 20.0, source: str = "the grasp policy"):
        self.hand = hand
        self.max_force_g = hand.force_limit_g - margin_g
        self.source = source
        self.last_safe: Optional[np.ndarray] = None
        self.holds = 0
        self.bad_commands = 0

    def reset(self, theta_start: np.ndarray) -> None:
        """Forget history; ``theta_start`` [A] is the command held if the first reading is bad."""
        self.last_safe = self.hand.clip(np.asarray(theta_start, dtype=float))
        self.holds = 0
        self.bad_commands = 0

    def filter(self, theta1: Optional[np.ndarray], theta2: Optional[np.ndarray],
               force: Optional[np.ndarray]) -> np.ndarray:
        """The command to send.

        Args:
            theta1: [A] proposed command [rad] (None or NaN: hold).
            theta2: [A] measured angles [rad] (None or NaN: hold).
            force: [A] measured forces [g] (None or NaN: hold).

        Returns:
            [A] a safe command [rad].
        """
        bad = [v is None or not np.all(np.isfinite(v)) for v in (theta1, theta2, force)]
        if any(bad):
            self.holds += 1
            if self.last_safe is None:
                raise ValueError("SafetyFilter.filter: bad reading before any safe command; call reset first")
            if theta1 is not None and bad == [True, False, False]:
                self.bad_commands += 1
                if self.bad_commands == 1:
                    log.error("%s returned a command that is not finite (%s) from good readings; holding the last "
                              "safe command (logged once per grasp)", self.source,
                              np.array2string(np.asarray(theta1, dtype=float), precision=3))
            return self.last_safe.copy()
        cap = np.asarray(theta2, dtype=float) + self.max_force_g / self.hand.stiffness_g_per_rad
        theta = np.where(self.hand.grip, np.minimum(theta1, cap), theta1)
        theta = self.hand.clip(theta)
        self.last_safe = theta
        return theta.copy()

    def clamp_target(self, target_g: float) -> float:
        """``target_g`` clamped into [MIN_TARGET_G, max force]; warns when it had to clamp."""
        lo, hi = MIN_TARGET_G, self.max_force_g
        if not np.isfinite(target_g):
            log.warning("target force %r is not a number; using the lowest target %.0f g", target_g, lo)
            return lo
        if target_g < lo or target_g > hi:
            clamped = float(np.clip(target_g, lo, hi))
            log.warning("target force %.0f g is outside the hand's range [%.0f, %.0f] g; clamped to %.0f g",
                        target_g, lo, hi, clamped)
            return clamped
        return float(target_g)
