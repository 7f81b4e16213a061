"""``mpc-rf``: the paper's controller -- a random-forest force model and Adam on the command each cycle.

Every control cycle minimises, over the gripping fingers' commands ``theta1``,

    L(theta1) = sum_i ((M_i(theta1, theta2) - F*_i) / S)^2 + lambda * ||theta1 - theta1_prior||^2

with ``M`` the forest (:class:`dextele.grasp.forcemodel.RFForceModel`), ``theta2`` the measured angles,
``S`` a force scale (100 g) and ``F*`` the target. A forest is piecewise constant, so its own derivative
is zero almost everywhere; the gradient Adam follows is a **central finite difference of L with step h**
(default 0.02 rad, about 40 g of reading; wider than the forest's leaf spacing, so it measures the slope
of the forest at scale h). Each finger's forest sees only its own command (the model's Jacobian is
diagonal), so the three commands ``theta1``, ``theta1 + h`` and ``theta1 - h`` -- every finger shifted at
once -- give the loss and all five partial derivatives from **one batched predict of three rows** per Adam
iteration.

Adam's settings: 3 iterations of step ``lr`` = 0.02 rad per cycle; ``eps`` = 10 (in gradient units) keeps
the small-error gain of one iteration below one (with Adam's usual tiny eps every step has size ``lr``
whatever the error, and the command limit-cycles by about ``lr * stiffness`` = 40 g around the target).

Three additions to the paper, all switchable:

* warm start: each cycle's Adam starts at the previous cycle's solution (the first at ``theta1_prior``);
* offset-free tracking: ``F*`` is the target minus a low-passed model error ``F_measured - M(theta1, theta2)``,
  which removes the forest's bias on the object at hand (these two are standard for receding-horizon control);
* a slip reflex (:class:`dextele.grasp.policy.SlipReflex`): once the grip has settled, a mean reading of the
  gripping fingers that falls away from the target (the object lifted off its support, or moving in the
  fingers) raises the target to 1.5 x, which then decays back with a 0.3 s time constant.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from dextele import hookimpl
from dextele.grasp.forcemodel import RFForceModel, load_force_models
from dextele.grasp.policy import GraspPolicy, HandSpec, SlipReflex

FORCE_SCALE_G = 100.0


class MPCRFPolicy(GraspPolicy):
    """The paper's RF + Adam controller.

    Args:
        hand: The hand facts.
        model_path: A force-model file (``dextele grasp fit``); the built-in one when None.
        model: An already loaded forest (overrides ``model_path``).
        lam: Weight of the prior term ``lambda`` [1/rad^2].
        lr: Adam step size [rad].
        iters: Adam iterations per control cycle.
        fd_step: Finite-difference step h [rad].
        eps: Adam's epsilon (in units of the gradient, [1/rad]); a large value makes small steps
            proportional to the gradient, so the command settles instead of chattering by ``lr``.
        bias_gain: Low-pass gain of the model-error estimate per cycle (0 turns offset-free tracking off).
        warm_start: Start each cycle from the previous solution.
        slip_reflex: Raise the target for a while when the grip gives way
            (:class:`~dextele.grasp.policy.SlipReflex`).
    """

    name = "mpc-rf"
    uses_force_model = True

    def __init__(self, hand: HandSpec, model_path: Optional[str] = None, model: Optional[RFForceModel] = None,
                 lam: float = 0.05, lr: float = 0.02, iters: int = 3, fd_step: float = 0.02,
                 eps: float = 10.0, bias_gain: float = 0.1, warm_start: bool = True,
                 slip_reflex: bool = True):
        super().__init__(hand)
        self.model = model if model is not None else load_force_models(model_path, hand).rf
        self.lam, self.lr, self.iters, self.h = lam, lr, iters, fd_step
        self.eps, self.bias_gain, self.warm_start = eps, bias_gain, warm_start
        self.reflex = SlipReflex(hand) if slip_reflex else None
        grip = hand.grip
        self._idx = np.flatnonzero(grip)
        self._offsets = np.zeros((3, hand.n))
        self._offsets[1, grip] = fd_step
        self._offsets[2, grip] = -fd_step
        self.reset(hand.target(0.0))

    def reset(self, target_force: np.ndarray) -> None:
        """Set the target; forget the previous solution and the model-error estimate."""
        self.target = np.nan_to_num(np.asarray(target_force, dtype=float))
        if self.reflex is not None:
            self.reflex.reset(target_force)
        self.bias = np.zeros(self.hand.n)
        self._theta: Optional[np.ndarray] = None
        self._last_pred: Optional[np.ndarray] = None

    def loss_and_grad(self, theta1: np.ndarray, theta1_prior: np.ndarray, theta2: np.ndarray,
                      target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Loss, its finite-difference gradient and the predicted forces, from one batched predict.

        Args:
            theta1: [A] command [rad].
            theta1_prior: [A] operator command [rad].
            theta2: [A] measured angles [rad].
            target: [A] force the model should predict [g].

        Returns:
            ``(L, dL/dtheta1 [A] (zero off the gripping fingers), M(theta1, theta2) [A])``.
        """
        batch = theta1 + self._offsets                                      # [3, A]
        pred = self.model.predict(batch, theta2)
        # per-finger loss terms: finger i's prediction depends on its own command only
        per_finger = ((pred - target) / FORCE_SCALE_G) ** 2 + self.lam * (batch - theta1_prior) ** 2
        per_finger[:, ~self.hand.grip] = 0.0
        grad = (per_finger[1] - per_finger[2]) / (2 * self.h)
        return float(per_finger[0].sum()), grad, pred[0]

    def step(self, theta1_prior, theta2, force):
        """Offset-free target, then ``iters`` Adam steps on the command."""
        theta1_prior, theta2, force = (np.asarray(v, dtype=float) for v in (theta1_prior, theta2, force))
        if self._theta is not None and self.bias_gain > 0:
            # the model's prediction for the command now acting, at the angles measured now
            pred_now = self.model.predict(self._theta[None], theta2)[0]
            self.bias += self.bias_gain * (force - pred_now - self.bias)
        if self.reflex is not None:
            self.reflex.update(force)
            self.target = self.reflex.filled
        target = self.target - self.bias
        x = self._theta.copy() if (self._theta is not None and self.warm_start) else theta1_prior.copy()
        m, v = np.zeros(self.hand.n), np.zeros(self.hand.n)
        b1, b2 = 0.9, 0.999
        for t in range(1, self.iters + 1):
            _, g, _ = self.loss_and_grad(x, theta1_prior, theta2, target)
            m = b1 * m + (1 - b1) * g
            v = b2 * v + (1 - b2) * g * g
            x = x - self.lr * (m / (1 - b1 ** t)) / (np.sqrt(v / (1 - b2 ** t)) + self.eps)
            x = self.hand.clip(np.where(self.hand.grip, x, theta1_prior))
        self._theta = x
        return x.copy()


@hookimpl
def dextele_grasp_policies():
    return {MPCRFPolicy.name: MPCRFPolicy}
