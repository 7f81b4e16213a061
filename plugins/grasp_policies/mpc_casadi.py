"""``mpc-casadi``: a short-horizon MPC on a smooth force model, solved exactly with CasADi + IPOPT.

Decision: the gripping fingers' commands over the horizon, ``x_k in R^5``, ``k = 0..H-1``. Prediction:
the smooth model ``F_k = M(x_k, theta2)`` (:class:`dextele.grasp.forcemodel.SmoothForceModel`) with the
measured angles held over the horizon (quasi-static: a finger on the object barely moves in ``H * dt``).
Problem solved every cycle::

    min  sum_k ||(M(x_k, theta2) - F*) / S||^2 + lambda ||x_k - theta1_prior||^2 + mu ||x_k - x_{k-1}||^2
    s.t. lower <= x_k <= upper                      (joint bounds)
         M(x_k, theta2) <= force_limit              (force bound)
         |x_k - x_{k-1}| <= rate * dt               (slew bound; x_{-1} = the last command)

The first step ``x_0`` is sent. As in ``mpc-rf``, ``F*`` is the target minus a low-passed model error
(offset-free tracking), and the solver is warm-started from the previous solution shifted by one step. The
target is raised for a while when the grip gives way (:class:`dextele.grasp.policy.SlipReflex`, as in
``mpc-rf``).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from dextele import hookimpl
from dextele.errors import require
from dextele.grasp.forcemodel import SmoothForceModel, load_force_models
from dextele.grasp.policy import GraspPolicy, HandSpec, SlipReflex

FORCE_SCALE_G = 100.0


class MPCCasadiPolicy(GraspPolicy):
    """Exact short-horizon MPC with force and joint bounds.

    Args:
        hand: The hand facts.
        model_path: A force-model file; the built-in one when None.
        model: An already loaded smooth model (overrides ``model_path``).
        horizon: Steps H.
        lam: Prior weight [1/rad^2].
        mu: Smoothness weight [1/rad^2].
        rate: Largest command change [rad/s].
        bias_gain: Low-pass gain of the model-error estimate per cycle (0: off).
        slip_reflex: Raise the target for a while when the grip gives way
            (:class:`~dextele.grasp.policy.SlipReflex`).
    """

    name = "mpc-casadi"
    uses_force_model = True

    def __init__(self, hand: HandSpec, model_path: Optional[str] = None,
                 model: Optional[SmoothForceModel] = None, horizon: int = 4, lam: float = 0.05,
                 mu: float = 1.0, rate: float = 1.0, bias_gain: float = 0.1, slip_reflex: bool = True):
        super().__init__(hand)
        self.reflex = SlipReflex(hand) if slip_reflex else None
        ca = require("casadi", "grasp")
        self.model = model if model is not None else load_force_models(model_path, hand).smooth
        self.H, self.bias_gain = horizon, bias_gain
        idx = np.flatnonzero(hand.grip)
        self._idx = idx
        n = len(idx)
        X = ca.SX.sym("x", n, horizon)
        p_theta2 = ca.SX.sym("theta2", n)
        p_prior = ca.SX.sym("prior", n)
        p_target = ca.SX.sym("target", n)
        p_last = ca.SX.sym("last", n)
        cost = 0
        g, lbg, ubg = [], [], []
        step_max = rate * hand.dt
        prev = p_last
        for k in range(horizon):
            for j, i in enumerate(idx):
                f = self.model.casadi(X[j, k], p_theta2[j], int(i))
                cost += ((f - p_target[j]) / FORCE_SCALE_G) ** 2 + lam * (X[j, k] - p_prior[j]) ** 2
                cost += mu * (X[j, k] - prev[j]) ** 2
                g += [f, X[j, k] - prev[j]]
                lbg += [-ca.inf, -step_max]
                ubg += [hand.force_limit_g, step_max]
            prev = X[:, k]
        nlp = {"x": ca.vec(X), "p": ca.vertcat(p_theta2, p_prior, p_target, p_last), "f": cost,
               "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 50,
                "ipopt.tol": 1e-6, "ipopt.warm_start_init_point": "yes"}
        self._solver = ca.nlpsol("grasp_mpc", "ipopt", nlp, opts)
        self._lbx = np.tile(hand.lower[idx], horizon)
        self._ubx = np.tile(hand.upper[idx], horizon)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self.reset(hand.target(0.0))

    def reset(self, target_force: np.ndarray) -> None:
        """Set the target; forget the previous solution and the model-error estimate."""
        self.target = np.nan_to_num(np.asarray(target_force, dtype=float))
        if self.reflex is not None:
            self.reflex.reset(target_force)
        self.bias = np.zeros(self.hand.n)
        self._last: Optional[np.ndarray] = None
        self._warm: Optional[np.ndarray] = None
        self.failures = 0

    def step(self, theta1_prior, theta2, force):
        """Solve the MPC and return its first step."""
        theta1_prior, theta2, force = (np.asarray(v, dtype=float) for v in (theta1_prior, theta2, force))
        idx = self._idx
        last = self._last if self._last is not None else theta1_prior
        if self._last is not None and self.bias_gain > 0:
            pred = self.model.predict(self._last[None], theta2)[0]
            self.bias += self.bias_gain * (force - pred - self.bias)
        if self.reflex is not None:
            self.reflex.update(force)
            self.target = self.reflex.filled
        target = self.target - self.bias
        p = np.concatenate([theta2[idx], theta1_prior[idx], target[idx], last[idx]])
        x0 = self._warm if self._warm is not None else np.tile(last[idx], self.H)
        sol = self._solver(x0=x0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        xs = np.asarray(sol["x"]).ravel()
        if not self._solver.stats()["success"]:
            self.failures += 1
        first = xs[: len(idx)]  # ca.vec stacks columns: x_0 comes first
        out = theta1_prior.copy()
        out[idx] = first
        self._warm = np.concatenate([xs[len(idx):], xs[-len(idx):]])
        self._last = out
        return out.copy()


@hookimpl
def dextele_grasp_policies():
    return {MPCCasadiPolicy.name: MPCCasadiPolicy}
