"""Two reference grasp policies: no force control at all, and close-until-threshold."""

from __future__ import annotations

import numpy as np

from dextele import hookimpl
from dextele.grasp.policy import GraspPolicy, HandSpec


class PositionPolicy(GraspPolicy):
    """The operator's command passed through unchanged (the paper's "without AGM")."""

    name = "position"

    def reset(self, target_force: np.ndarray) -> None:
        """Nothing to remember."""

    def step(self, theta1_prior, theta2, force):
        """Return ``theta1_prior``."""
        return np.array(theta1_prior, dtype=float)


class FixedThresholdPolicy(GraspPolicy):
    """Close each finger at a fixed speed until its reading reaches the threshold, then hold it there.

    Starting from the measured angles at first contact, every gripping finger's command advances by
    ``speed * dt`` per cycle until that finger's reading is at or above the threshold; from then on the
    finger's command is frozen. The non-gripping actuators (a thumb's rotation) follow the operator.

    Args:
        hand: The hand facts.
        speed: Closing speed [rad/s].
        threshold_g: Fixed threshold [g]; None uses the target force given to :meth:`reset`.
    """

    name = "fixed-threshold"

    def __init__(self, hand: HandSpec, speed: float = 0.4, threshold_g: float | None = None):
        super().__init__(hand)
        self.speed = speed
        self.threshold_g = threshold_g
        self._theta = None

    def reset(self, target_force: np.ndarray) -> None:
        """Set the threshold and start closing."""
        target = np.asarray(target_force, dtype=float)
        self._threshold = np.full(self.hand.n, self.threshold_g) if self.threshold_g is not None else target
        self._done = ~self.hand.grip
        self._theta = None

    def step(self, theta1_prior, theta2, force):
        """Advance unfinished fingers; freeze those at the threshold."""
        if self._theta is None:
            self._theta = np.array(theta2, dtype=float)
        grip = self.hand.grip
        self._done |= grip & (np.asarray(force) >= self._threshold)
        advance = grip & ~self._done
        self._theta = np.where(advance, self._theta + self.speed * self.hand.dt, self._theta)
        self._theta = np.where(grip, self._theta, theta1_prior)
        return self.hand.clip(self._theta)


@hookimpl
def dextele_grasp_policies():
    return {PositionPolicy.name: PositionPolicy, FixedThresholdPolicy.name: FixedThresholdPolicy}
