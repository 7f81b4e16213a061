"""The motion limiter: every command DexTele emits is one the robot can follow.

It runs after every retargeting method (SAG-GCN, ik, nlo, third-party), offline and streaming, and
bounds each actuated joint's position, velocity and acceleration (:class:`MotionLimits`: the URDF's
position and velocity limits, ``robot.yaml``'s ``limits``, ``max_velocity`` and ``max_acceleration``).

One step, period ``dt = 1 / fps``, per joint, from the previous command ``q`` and velocity ``v``:

1. **Target.** A joint of a part that is missing in the frame (lost tracking), or whose method output is
   not finite, holds: its target is ``q``. A joint whose range exceeds 2π takes, of the target's
   equivalents ``q* + 2πk`` inside its limits, the one nearest ``q``. The target is clipped to the limits.
2. **Desired velocity.** ``v_t`` estimates the target's own velocity (its last step, clipped to ``±v_max``;
   0 after a hold). The command catches up with the target
   at most as fast as it can still brake relative to it:
   ``v_des = v_t + clip(e / dt − v_t, ±b(|e|))``, ``e = q* − q``, where ``b(d)`` is the largest speed
   from which steps that lose ``a_max dt`` each stop within ``d`` (:func:`braking_speed`, exact for the
   discrete steps). A target that moves within the limits is passed through unchanged (``e = v_t dt``).
3. **Bounds.** ``v`` is clipped to ``[v − a_max dt, v + a_max dt]``, to ``±v_max``, and to
   ``[−b(q − lower), b(upper − q)]`` (it can always stop inside the position limits); the command is
   ``q + v dt``.

Streaming keeps one frame of state (``q``, ``v``, the last target) and looks at no future frame. Offline
(:func:`smooth_trajectory`) knows the whole clip: it takes the trajectory nearest the method's output (least
squares in joint space) that respects every bound (:func:`least_deviation`), then one causal pass makes the
bounds exact. It does not lag, and where the method's output is jittery beyond the acceleration limit it
keeps the mean path instead of chasing the jitter.
"""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass

import numpy as np

from dextele.errors import InputError, RetargetError
from dextele.motion.format import Motion
from dextele.retarget.base import Retargeter, lag_of

TWO_PI = 2.0 * math.pi
#: relative slack when counting a step as above a limit (float round-off of a command exactly at it)
RATE_TOLERANCE = 1e-6
#: relative slack of a velocity bound within which :meth:`MotionLimiter.run` passes a trajectory unchanged
#: (float round-off; far below :data:`RATE_TOLERANCE`)
PASS_TOLERANCE = 1e-12


@dataclass(frozen=True)
class MotionLimits:
    """Per actuated joint bounds, all arrays [N] in :attr:`RobotDescriptor.actuated_joints` order.

    Attributes:
        joint_names: The joints.
        lower, upper: Position limits [rad or m].
        max_velocity: [rad/s or m/s] (> 0).
        max_acceleration: [rad/s² or m/s²] (> 0).
        wraps: Whether the range exceeds 2π (a revolute joint with several equivalents of one angle).
        neutral: The robot's safe pose, taken by a joint that has never had a finite command.
        parts: ``{part: slice}`` of ``left_arm``, ``right_arm``, ``left_hand``, ``right_hand``.
    """

    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    wraps: np.ndarray
    neutral: np.ndarray
    parts: dict

    @classmethod
    def from_robot(cls, robot) -> "MotionLimits":
        """The limits of a :class:`~dextele.robot.Robot` (its URDF and ``robot.yaml``)."""
        d = robot.descriptor
        lim = robot.limits
        prismatic = np.array([robot.urdf_info.joints[j].type == "prismatic" for j in d.actuated_joints])
        return cls(joint_names=tuple(d.actuated_joints), lower=lim[:, 0].copy(), upper=lim[:, 1].copy(),
                   max_velocity=np.asarray(robot.max_velocity, dtype=float),
                   max_acceleration=np.asarray(robot.max_acceleration, dtype=float),
                   wraps=(lim[:, 1] - lim[:, 0] > TWO_PI + 1e-9) & ~prismatic,
                   neutral=np.asarray(robot.neutral, dtype=float), parts=d.joint_slices())

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.joint_names)


def braking_speed(distance: np.ndarray, a_max: np.ndarray, dt: float) -> np.ndarray:
    """Largest speed [unit/s] from which steps that lose ``a_max dt`` each (the last one what is left) stop
    within ``distance`` (>= 0).

    With ``u = a_max dt`` and a speed ``n u``, the steps move ``u dt (n + (n − 1) + ... + (n − m))``,
    ``m = floor(n)``; this is the largest ``n`` whose total is at most ``distance``.
    """
    u = a_max * dt
    D = np.maximum(distance, 0.0) / (u * dt)
    m = np.floor((np.sqrt(1.0 + 8.0 * D) - 1.0) / 2.0)  # whole steps: m (m + 1) / 2 <= D
    n = np.minimum(m + 1.0, (D + 0.5 * m * (m + 1.0)) / (m + 1.0))
    return u * n


def velocity_bounds(q: np.ndarray, v: np.ndarray | None, limits: MotionLimits, dt: float):
    """The velocities [N] ``(lo, hi)`` a joint at ``q`` moving at ``v`` (None: unknown, no acceleration bound)
    may take over the next step of ``dt``: within ``±v_max``, within ``a_max dt`` of ``v``, and slow enough to
    stop inside the position limits (:func:`braking_speed`). The limiter's step, and what a method can use
    to stay within reach (SAG-GCN's refinement does)."""
    a = limits.max_acceleration
    lo = np.maximum(-limits.max_velocity, -braking_speed(q - limits.lower, a, dt))
    hi = np.minimum(limits.max_velocity, braking_speed(limits.upper - q, a, dt))
    if v is not None:
        lo, hi = np.maximum(lo, v - a * dt), np.minimum(hi, v + a * dt)
    return lo, hi


def nearest_equivalent(target: np.ndarray, reference: np.ndarray, limits: MotionLimits) -> np.ndarray:
    """For joints whose range exceeds 2π, the equivalent ``target + 2πk`` inside the limits nearest
    ``reference``; other joints unchanged. Arrays [N] (or [..., N])."""
    target = np.asarray(target, dtype=float)
    if not limits.wraps.any():
        return target
    k = np.round((reference - target) / TWO_PI)
    candidate = target + TWO_PI * k
    # the rounded k may land just outside the range: step one turn back inside
    candidate = np.where(candidate > limits.upper, candidate - TWO_PI, candidate)
    candidate = np.where(candidate < limits.lower, candidate + TWO_PI, candidate)
    inside = (candidate >= limits.lower) & (candidate <= limits.upper)
    ok = limits.wraps & inside & np.isfinite(candidate)
    return np.where(ok, candidate, target)


class MotionLimiter:
    """Causal position / velocity / acceleration limiter (see the module docstring).

    Args:
        limits: The joint bounds.
        fps: Command rate [1/s].
        start: Command the robot is at before the first step [N] (at rest). None: each joint's first
            target is taken as it is (a trajectory file starts at its first pose; a joint whose first
            target is not finite starts at the neutral pose).
    """

    def __init__(self, limits: MotionLimits, fps: float, start: np.ndarray | None = None):
        if not (np.isfinite(fps) and fps > 0):
            raise InputError(f"motion limiter: fps {fps}; expected a finite rate > 0")
        self.limits = limits
        self.dt = 1.0 / float(fps)
        self.set_state(start)

    def set_state(self, q: np.ndarray | None, v: np.ndarray | None = None,
                  last_target: np.ndarray | None = None, brake: bool = True) -> None:
        """Set the robot's current command [N] and velocity [N] (default at rest); None: unknown (the next
        target is taken as it is, or the neutral pose where it is not finite). ``last_target`` [N] is the
        target of the step that led there (the next step's target velocity is measured from it); None:
        none, the next target is taken as still. ``v`` is clipped to a velocity it can still brake from
        inside the position limits; ``brake=False`` takes it as it is (the state a limiter's own step left,
        which its next step continues consistently)."""
        n = self.limits.n
        self.q = np.full(n, np.nan) if q is None else np.clip(np.asarray(q, dtype=float), self.limits.lower,
                                                              self.limits.upper)
        self.v = np.zeros(n)
        if v is not None and q is not None and not brake:
            self.v = np.asarray(v, dtype=float).copy()
        elif v is not None and q is not None:  # a velocity it can still brake from inside the limits
            lim, a = self.limits, self.limits.max_acceleration
            self.v = np.clip(np.asarray(v, dtype=float),
                             np.maximum(-lim.max_velocity, -braking_speed(self.q - lim.lower, a, self.dt)),
                             np.minimum(lim.max_velocity, braking_speed(lim.upper - self.q, a, self.dt)))
        self._last_target = np.full(n, np.nan) if last_target is None else np.asarray(last_target, dtype=float)

    def step(self, target: np.ndarray, hold: np.ndarray | None = None, wrap: bool = True) -> np.ndarray:
        """One limited command.

        Args:
            target: The method's command [N] (NaN = no command for that joint: hold).
            hold: bool [N] joints to hold (their part is not tracked), or None.
            wrap: Choose the nearest equivalent angle for joints whose range exceeds 2π.

        Returns:
            The command [N], within every bound.
        """
        lim, dt = self.limits, self.dt
        target = np.asarray(target, dtype=float).reshape(-1)
        if target.shape != (lim.n,):
            raise RetargetError(f"motion limiter: command has {target.size} values; expected {lim.n} "
                                f"({', '.join(lim.joint_names[:4])}, ...)")
        unknown = ~np.isfinite(self.q)
        if unknown.any():  # never commanded: start at the first target (or the neutral pose), at rest
            first = np.where(np.isfinite(target), target, lim.neutral)
            self.q = np.where(unknown, np.clip(first, lim.lower, lim.upper), self.q)
            self.v = np.where(unknown, 0.0, self.v)
        q, v = self.q, self.v
        held = ~np.isfinite(target)
        if hold is not None:
            held |= hold
        tgt = np.where(held, q, target)
        if wrap:
            tgt = nearest_equivalent(tgt, q, lim)
        tgt = np.clip(tgt, lim.lower, lim.upper)

        v_t = (tgt - self._last_target) / dt
        v_t = np.where(np.isfinite(v_t) & ~held, np.clip(v_t, -lim.max_velocity, lim.max_velocity), 0.0)
        e = tgt - q
        brake = braking_speed(np.abs(e), lim.max_acceleration, dt)
        v_des = v_t + np.clip(e / dt - v_t, -brake, brake)

        lo, hi = velocity_bounds(q, v, lim, dt)
        v_new = np.minimum(np.maximum(v_des, lo), hi)
        q_new = np.clip(q + v_new * dt, lim.lower, lim.upper)
        v_new = (q_new - q) / dt  # the same unless float round-off met a position limit

        self._last_target = np.where(held, np.nan, tgt)
        self.q, self.v = q_new, v_new
        return q_new.copy()

    def run(self, targets: np.ndarray, hold: np.ndarray | None = None, wrap: bool = True) -> np.ndarray:
        """:meth:`step` over a trajectory [T, N] (``hold`` bool [T, N] or None), from the current state. A
        trajectory that every step would pass unchanged (:meth:`_passes`) is returned as it is, without the
        steps: an offline plan within the bounds, 15 ms for 120 frames of yumi's."""
        targets = np.asarray(targets, dtype=float)
        if hold is None and not wrap and self._passes(targets):
            v = (targets[-1] - (targets[-2] if len(targets) > 1 else self.q)) / self.dt
            self.q, self.v, self._last_target = targets[-1].copy(), v, targets[-1].copy()
            return targets.copy()
        out = np.empty_like(targets)
        for t in range(len(targets)):
            out[t] = self.step(targets[t], None if hold is None else hold[t], wrap=wrap)
        return out

    def _passes(self, targets: np.ndarray) -> bool:
        """Whether :meth:`step` (no hold, no wrap) would pass every row of ``targets`` [T, N] unchanged, from the
        current state: finite, within the position limits, and each step's velocity within ``±v_max``, within
        ``a_max dt`` of the step before, and one it can brake from inside the limits (:func:`velocity_bounds`),
        with the last target the current command (so that the target's velocity is the step's), each velocity
        bound to :data:`PASS_TOLERANCE` of ``v_max``."""
        lim, dt = self.limits, self.dt
        if len(targets) == 0 or not (np.isfinite(targets).all() and np.isfinite(self.q).all()
                                     and np.array_equal(self._last_target, self.q)):
            return False
        q = np.vstack([self.q[None], targets])
        if not ((targets >= lim.lower).all() and (targets <= lim.upper).all()):
            return False
        v = np.diff(q, axis=0) / dt  # [T, N]: each step's velocity
        lo, hi = velocity_bounds(q[:-1], np.vstack([self.v[None], v[:-1]]), lim, dt)  # each step's, from the one before
        slack = PASS_TOLERANCE * lim.max_velocity  # float round-off of a plan exactly at a bound
        return bool((v >= lo - slack).all() and (v <= hi + slack).all())


def smooth_trajectory(targets: np.ndarray, limits: MotionLimits, fps: float,
                      hold: np.ndarray | None = None, metric: dict | None = None,
                      start: tuple[np.ndarray, np.ndarray] | None = None, max_iters: int = 3000,
                      warm: dict | None = None) -> np.ndarray:
    """Offline limiting: the trajectory nearest the method's (least squares) that respects every bound.

    Wrapping joints are unwrapped first; a held joint (its part missing, or a non-finite command) keeps its
    last command (its first one before any). :func:`least_deviation` then solves the bounded least-squares
    problem; one pass of the causal limiter, started at its first pose and velocity, makes the bounds exact
    (it changes nothing where the solver has converged). With ``start`` the trajectory continues from a
    command already sent (a window of a stream: :class:`~dextele.retarget.latent.LatentRetargeter`'s
    ``lookahead``): the two frames before it are fixed, and the causal pass starts there.

    Args:
        targets: [T, N] the method's trajectory (NaN = no command).
        limits: The bounds.
        fps: Frame rate [1/s].
        hold: bool [T, N] joints whose part is not tracked, or None.
        metric: ``{part: (M [T, n, n], g [T, n] or None)}``: the deviation of that part's joints (a key of
            ``limits.parts``) weighed by ``M`` with the linear term ``g`` (:func:`least_deviation`) instead
            of joint by joint; a held frame's gradient is ignored.
        start: ``(q, v)`` [N] each: the command and velocity before the first frame, or None (the trajectory
            starts where the solution does).
        max_iters: The solver's iteration cap (the causal pass makes the bounds exact after it).
        warm: The solver's warm start for a small problem (:func:`least_deviation`), or None.

    Returns:
        [T, N] finite, within every bound.
    """
    targets = np.asarray(targets, dtype=float)
    if len(targets) == 0:
        return targets
    n_pin = 0
    if start is not None:  # the two commands before the window, fixed: its position and velocity
        q0, v0 = (np.asarray(a, dtype=float).reshape(-1) for a in start)
        targets = np.vstack([q0 - v0 / fps, q0, targets])
        if hold is not None:
            hold = np.vstack([np.zeros((2, targets.shape[1]), dtype=bool), hold])
        n_pin = 2
    targets = unwrap(targets, limits)
    held = ~np.isfinite(targets) if hold is None else (~np.isfinite(targets) | hold)
    filled = hold_filled(targets, held, limits.neutral)
    pinned = filled[:n_pin]
    metric = metric or {}
    if metric and filled.size <= DENSE_SIZE:  # small (a stream's window): every joint in one solve
        M, g = _joined_metric(metric, held[n_pin:], limits, fps)
        if n_pin:  # rows for the fixed frames (constants of the dense solve: their weight is not used)
            M = np.concatenate([np.broadcast_to(M.mean(0), (n_pin, *M.shape[1:])), M])
            g = np.vstack([np.zeros((n_pin, g.shape[1])), g])
        x = least_deviation(filled, limits, fps, metric=M, gradient=g, pinned=pinned, max_iters=max_iters,
                            warm=warm)
    else:
        if n_pin:
            metric = {part: (_pin_rows(M), None if g is None else np.vstack([np.zeros((n_pin, g.shape[1])), g]))
                      for part, (M, g) in metric.items()}
        x = np.empty_like(filled)
        free = np.ones(filled.shape[1], dtype=bool)
        for part, (M, g) in metric.items():
            sl = limits.parts[part]
            free[sl] = False
            if g is not None:
                g = np.where(held[:, sl], 0.0, g)
            x[:, sl] = least_deviation(filled[:, sl], limits, fps, metric=M, gradient=g, joints=sl,
                                       pinned=pinned[:, sl], max_iters=max_iters)
        if free.any():
            x[:, free] = least_deviation(filled[:, free], limits, fps, joints=free, pinned=pinned[:, free],
                                         max_iters=max_iters)
    limiter = MotionLimiter(limits, fps)
    if n_pin:  # from the command already sent, moving exactly as it does (limited, so it can brake)
        limiter.set_state(pinned[1], (pinned[1] - pinned[0]) * fps, last_target=pinned[1], brake=False)
        return limiter.run(x[n_pin:], wrap=False)
    # at the solution's first pose, moving as it does, so that a feasible solution passes unchanged
    limiter.set_state(x[0], (x[1] - x[0]) * fps if len(x) > 1 else None, last_target=x[0])
    return np.vstack([limiter.q[None], limiter.run(x[1:], wrap=False)])


def _joined_metric(metric: dict, held: np.ndarray, limits: MotionLimits, fps: float):
    """``(M [T, N, N], g [T, N])``: :func:`smooth_trajectory`'s per-part metrics as one block-diagonal metric
    of all joints, each part's block scaled as :func:`least_deviation` scales a metric (mean diagonal 1 in
    the scaled joints), the joints of the parts without one weighed alike (identity in the scaled joints).
    The parts stay independent, so each one's optimum is that of its own solve."""
    T, N = len(held), limits.n
    scale = limits.max_acceleration / (fps * fps)
    M_all = np.zeros((T, N, N))
    g_all = np.zeros((T, N))
    M_all[:, np.arange(N), np.arange(N)] = 1.0 / (scale * scale)
    for part, (M, g) in metric.items():
        sl = limits.parts[part]
        s = scale[sl]
        c = _mean_diagonal(M * s[None, :, None] * s[None, None, :])
        M_all[:, sl, sl] = M / c
        if g is not None:
            g_all[:, sl] = np.where(held[:, sl], 0.0, g) / c
    return M_all, g_all


def _mean_diagonal(M: np.ndarray) -> float:
    """The mean diagonal entry of a metric [T, n, n] in the scaled joints (1 when it is not positive): what
    :func:`least_deviation` divides a metric by, so that its ADMM penalty ``rho`` keeps its meaning."""
    c = float(np.mean(np.trace(M, axis1=1, axis2=2))) / M.shape[1]
    return c if c > 0 else 1.0


def _pin_rows(M: np.ndarray) -> np.ndarray:
    """A metric [T, n, n] with two rows before it for fixed frames (a multiple of the identity of M's mean
    scale; their values are fixed by their bounds, so the weight only keeps the solver's scaling)."""
    n = M.shape[1]
    pin = np.eye(n) * (np.trace(M, axis1=1, axis2=2).mean() / n)
    return np.concatenate([np.broadcast_to(pin, (2, n, n)), M])


def hold_filled(targets: np.ndarray, held: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """[T, N] with held entries replaced by the joint's last non-held value (its first one before any). A
    joint held in every frame (its part never tracked) keeps the method's own finite values, and takes the
    neutral pose where it has none."""
    out = targets.copy()
    T = len(out)
    finite = np.isfinite(out)
    ok = ~held & finite
    ok = np.where(ok.any(0), ok, finite)  # never tracked: what the method gave
    idx = np.where(ok, np.arange(T)[:, None], -1)
    last = np.maximum.accumulate(idx, axis=0)  # index of the last good frame at or before t
    first = np.where(ok.any(0), ok.argmax(0), -1)
    last = np.where(last < 0, first[None, :], last)
    cols = np.arange(out.shape[1])[None, :].repeat(T, 0)
    have = last >= 0
    out[have] = out[last[have], cols[have]]
    out[~have] = np.broadcast_to(neutral, out.shape)[~have]
    return out


def least_deviation(targets: np.ndarray, limits: MotionLimits, fps: float, max_iters: int = 3000,
                    tol: float = 1e-4, metric: np.ndarray | None = None, gradient: np.ndarray | None = None,
                    joints: slice | np.ndarray = slice(None), settle: float = 1e-2,
                    pinned: np.ndarray | None = None, warm: dict | None = None) -> np.ndarray:
    """``argmin_q Σ (q − targets)²`` subject to the position, velocity and acceleration bounds, per joint;
    with ``metric``, ``argmin_q Σ_t ½ (q_t − targets_t)ᵀ M_t (q_t − targets_t) + g_tᵀ (q_t − targets_t)``.

    Each joint is scaled by its acceleration step ``a_max dt²``. A large problem (a clip) goes to a
    primal-dual interior-point method (:func:`_banded_ipm`): exact to round-off in 8-25 iterations, each
    one banded Cholesky factorisation (bandwidth 2N with a metric, whose joints of a frame are coupled; 2
    without one, joint by joint). Without a metric, targets that already keep every bound to ``tol`` are
    returned as they are. A small problem (at most :data:`DENSE_SIZE` unknowns: a stream's window) goes to
    ADMM with dense matrices (:func:`_dense_admm`; penalty ρ = 10, over-relaxation 1.6, warm-started from
    the last window), which stops when no constraint is violated by more than ``tol`` of its bound (with a
    metric: and no joint moved by more than ``settle`` of its acceleration step in the last iteration), or
    after ``max_iters``. Either way the caller's causal pass then makes the bounds exact.

    Args:
        targets: [T, N] finite joint values.
        limits: The bounds.
        fps: Frame rate [1/s].
        max_iters: Iteration cap (the interior-point solver's is at most :data:`IPM_ITERS`).
        tol: Relative constraint tolerance (the ADMM's stopping rule; without a metric, feasible targets).
        metric: [T, N, N] symmetric positive semi-definite weights of the deviation per frame (e.g. the
            Gauss–Newton Hessian of a retargeting loss at ``targets``: the solution then gives up what the
            loss values least), or None for the identity. Scaled internally together with ``gradient``: only
            the relative weights matter.
        gradient: [T, N] the cost's gradient at ``targets`` in the units of ``metric`` (with ``metric``
            only): a linearised cost ``½ δᵀ M δ + gᵀ δ``, so that repeated calls take Gauss–Newton steps.
        joints: The joints of ``limits`` the N columns are (a slice or a boolean mask).
        settle: The ADMM's, with ``metric``: the largest change of a joint in the last iteration, in
            acceleration steps, that counts as converged.
        pinned: [m, N] the values of the first m frames, fixed (constants of the solve), or None.
        warm: For a small problem (a stream's window, solved with dense matrices): a dict the solver leaves
            its iterates in, and starts from when they fit (the same frame and pinned counts), moved by
            ``warm["shift"]`` frames (a window that advanced; 0: the same window, e.g. the next
            Gauss–Newton step). None: a cold start.

    Returns:
        [T, N].
    """
    T, N = targets.shape
    lower, upper = limits.lower[joints], limits.upper[joints]
    n_pin = 0 if pinned is None else len(pinned)
    if T < 3:
        out = np.clip(targets, lower, upper)
        out[:n_pin] = pinned
        return out
    dt = 1.0 / fps
    scale = limits.max_acceleration[joints] * dt * dt  # per joint: |Δ²x| <= 1 after scaling
    v_bound = limits.max_velocity[joints] * dt / scale
    lo, hi = lower / scale, upper / scale
    x_ref = targets / scale
    if n_pin:
        x_ref = x_ref.copy()
        x_ref[:n_pin] = pinned / scale
    rho, relax = 10.0, 1.6
    if metric is None:
        base, M = x_ref, None
    else:
        # the metric in the scaled joints, normalised to a mean diagonal of 1 (so rho keeps its meaning)
        M = np.asarray(metric, dtype=float) * scale[None, :, None] * scale[None, None, :]
        c = _mean_diagonal(M)
        M = M / c
        base = np.einsum("tij,tj->ti", M, x_ref)
        if gradient is not None:
            base = base - np.asarray(gradient, dtype=float) * scale / c
    if T * N <= DENSE_SIZE:  # the pinned frames are constants there
        return _dense_admm(M, base, x_ref, v_bound, lo, hi, rho, relax, max_iters, tol, settle, n_pin, warm) * scale
    if M is None and _feasible(x_ref, v_bound, lo, hi, tol):  # the targets themselves are the optimum
        return x_ref * scale
    return _banded_ipm(M, base, x_ref, v_bound, lo, hi, n_pin, min(max_iters, IPM_ITERS)) * scale


def _feasible(x: np.ndarray, v_bound: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float) -> bool:
    """Whether a trajectory [T, N] in the scaled joints keeps every bound to ``tol`` of itself."""
    return bool((np.abs(np.diff(x, axis=0)) <= v_bound * (1 + tol)).all()
                and (np.abs(np.diff(x, n=2, axis=0)) <= 1.0 + tol).all()
                and (x >= lo - tol).all() and (x <= hi + tol).all())


#: :func:`least_deviation`'s interior-point solver: its iteration cap (it converges in 8-25), and the
#: duality gap (relative to the objective) and residuals (relative to the data) at which it stops
IPM_ITERS = 100
IPM_TOL = 1e-9


def _banded_ipm(M, base, x_ref, v_bound, lo, hi, n_pin: int, max_iters: int) -> np.ndarray:
    """:func:`least_deviation`'s solver of a large problem, in the scaled joints: ``argmin ½ xᵀPx − baseᵀx``
    (``P = blockdiag(M_t)``, or the identity when ``M`` is None) subject to ``|Δx| <= v_bound``,
    ``|Δ²x| <= 1`` and ``lo <= x <= hi``, the first ``n_pin`` frames fixed at ``x_ref`` (constants).

    A primal-dual interior-point method (Mehrotra's predictor-corrector). The constraint rows are
    ``r = C x`` (first differences, second differences, positions), each bounded on both sides; a row on
    pinned frames only is left out. Each Newton step solves ``(P + Cᵀ W C) dx = ...`` with ``W`` the rows'
    diagonal barrier weights: banded, so one banded Cholesky factor per iteration serves the predictor and
    the corrector. With a metric the unknowns are ordered frame by frame (bandwidth 2N, the metric couples
    a frame's joints); without one, joint by joint (the joints are independent: bandwidth 2). It starts
    at rest inside the position limits (strictly feasible; with pinned frames, from the targets clipped to
    the position limits), its multipliers at the size of the objective's gradient there: started from the
    targets with multipliers of 1, a 240 frames/s clip far beyond the limits took steps of 1e-7 and did not
    converge in 100 iterations (now 47)."""
    from scipy.linalg.lapack import dpbtrf, dpbtrs

    T, N = x_ref.shape
    F = T - n_pin  # the unknown frames
    n1, n2 = (T - 1) * N, (T - 2) * N
    vb = np.broadcast_to(v_bound, (T - 1, N)).ravel()
    low = np.concatenate([-vb, np.full(n2, -1.0), np.broadcast_to(lo, (T, N)).ravel()])
    high = np.concatenate([vb, np.ones(n2), np.broadcast_to(hi, (T, N)).ravel()])
    R = len(low)
    used = np.concatenate([np.repeat(np.arange(T - 1) >= n_pin - 1, N), np.repeat(np.arange(T - 2) >= n_pin - 2, N),
                           np.repeat(np.arange(T) >= n_pin, N)])  # a row on some unknown
    d = np.concatenate([low, -high])  # both sides stacked: E r >= d with E = [I; -I]
    on = np.concatenate([used, used]) & np.isfinite(d)
    d = np.where(on, d, 0.0)
    on = on.astype(float)  # 1 on a bounded side, 0 where a row is left out
    m = on.sum()
    pinned = x_ref[:n_pin]
    no_pins = np.zeros_like(pinned)
    b = base[n_pin:]

    def rows(x_free, pins):  # E C x
        x = np.vstack([pins, x_free])
        r = np.concatenate([np.diff(x, axis=0).ravel(), np.diff(x, n=2, axis=0).ravel(), x.ravel()])
        return np.concatenate([r, -r])

    def rows_t(y):  # (E C)ᵀ y on the unknown frames
        y = y[:R] - y[R:]
        y1, y2, out = y[:n1].reshape(T - 1, N), y[n1:n1 + n2].reshape(T - 2, N), y[n1 + n2:].reshape(T, N).copy()
        out[:-1] -= y1
        out[1:] += y1
        out[:-2] += y2
        out[1:-1] -= 2.0 * y2
        out[2:] += y2
        return out[n_pin:]

    if M is not None:
        Mf = M[n_pin:]
        u = 2 * N
        iu, ju = np.triu_indices(N, 1)
        m_at = ((u + iu - ju)[None, :], (np.arange(F) * N)[:, None] + ju[None, :])
        m_diag, m_off = np.einsum("tii->ti", Mf), Mf[:, iu, ju]

    def factor(w):  # a solver of (P + Cᵀ W C) dx = rhs [F, N], W = diag(w) per stacked row (None: none)
        w = w[:R] + w[R:]
        w1, w2 = w[:n1].reshape(T - 1, N), w[n1:n1 + n2].reshape(T - 2, N)
        d0 = w[n1 + n2:].reshape(T, N).copy()  # the diagonal of Cᵀ W C: positions, D1ᵀ W D1, D2ᵀ W D2
        d0[:-1] += w1
        d0[1:] += w1
        d0[:-2] += w2
        d0[1:-1] += 4.0 * w2
        d0[2:] += w2
        d1 = -w1  # (t, t + 1)
        d1[:-1] -= 2.0 * w2
        d1[1:] -= 2.0 * w2
        d0, d1, d2 = d0[n_pin:], d1[n_pin:], w2[n_pin:]  # (t, t + 2): w2
        if M is None:  # joint-major: pentadiagonal blocks
            ab = np.zeros((3, N, F))
            ab[2] = (d0 + 1.0).T
            ab[1, :, 1:] = d1.T
            ab[0, :, 2:] = d2.T
            ab = ab.reshape(3, N * F)
        else:
            ab = np.zeros((u + 1, F * N))  # frame-major, upper banded form
            ab[u] = (d0 + m_diag).ravel()
            ab[m_at] = m_off
            ab[u - N, N:] = d1.ravel()
            ab[0, 2 * N:] = d2.ravel()
        c, info = dpbtrf(ab)
        if info:  # round-off of barrier weights 1e15 apart near the end: regularised once, else None
            ab[-1] += 1e-12 * ab[-1].max()
            c, info = dpbtrf(ab)
            if info:
                return None
        if M is None:
            return lambda r: dpbtrs(c, r.T.reshape(-1, 1))[0].reshape(N, F).T
        return lambda r: dpbtrs(c, r.reshape(-1, 1))[0].reshape(F, N)

    P_times = (lambda x: x) if M is None else (lambda x: np.einsum("tij,tj->ti", Mf, x))
    if n_pin == 0:  # a strictly feasible start: at rest, inside the position limits
        x = np.broadcast_to(np.clip(x_ref.mean(0), lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo)), (F, N)).copy()
    else:
        x = np.clip(x_ref[n_pin:], lo, hi)
    s = np.where(on > 0, np.maximum(rows(x, pinned) - d, 1e-3), 1.0)  # slacks (1 where a row is left out)
    z = on * max(1.0, np.abs(P_times(x) - b).max())  # multipliers at the objective's gradient (0 there)
    off = 1.0 - on
    scale_b, scale_d = 1.0 + np.abs(b).max(), 1.0 + np.abs(d).max()
    for _ in range(max_iters):
        rp = on * (rows(x, pinned) - d - s)
        Px = P_times(x)
        rd = Px - b - rows_t(z)
        gap = (s * z).sum()  # the duality gap, at a feasible point
        if gap <= IPM_TOL * max(1.0, abs(0.5 * (x * Px).sum() - (b * x).sum())) \
                and np.abs(rd).max() <= IPM_TOL * scale_b and np.abs(rp).max() <= IPM_TOL * scale_d:
            break
        gap /= m
        solve = factor(on * z / s)
        if solve is None:  # no positive definite system left in floating point: the last iterate
            break

        def direction(rc):  # the Newton step for complementarity residual rc (s z -> rc's target)
            dx = solve(-rd - rows_t(on * (rc + z * rp) / s))
            ds = on * (rows(dx, no_pins) + rp)
            return dx, ds, -on * (rc + z * ds) / s

        def to_boundary(ds, dz):  # the largest step keeping s and z positive
            t = max((-ds / s).max(), (-dz / (z + off)).max())
            return 1.0 / t if t > 0 else np.inf

        dx, ds, dz = direction(s * z)  # predictor (affine scaling)
        a = min(1.0, to_boundary(ds, dz))
        sigma = (((s + a * ds) * (z + a * dz)).sum() / m / gap) ** 3  # centring
        dx, ds, dz = direction(on * (s * z + ds * dz - sigma * gap))  # corrector
        a = min(1.0, 0.99 * to_boundary(ds, dz))
        if not (a > 1e-12 and np.isfinite(dx).all()):  # no progress left in floating point: the last iterate
            break
        x, s, z = x + a * dx, s + a * ds, z + a * dz
    return np.vstack([pinned, x])


#: :func:`least_deviation` solves a problem of at most this many unknowns (frames x joints; a stream's
#: window) with dense matrices: the same iterations, a few matrix products each instead of the banded
#: solver's many small steps
DENSE_SIZE = 400


@functools.lru_cache(maxsize=32)
def _dense_operator(T: int, N: int, n_pin: int):
    """The constraint operator of :func:`_dense_admm` for T frames of N joints, the first ``n_pin`` fixed:
    ``(free [T N] bool, rows bool: the rows of A = [D1; D2; I] ⊗ I_N on some unknown, A_free, A_pinned,
    A_freeᵀ A_free, the index of the free frames' N x N blocks in the unknowns' matrix)``."""
    eye = np.eye(T)
    A = np.vstack([np.kron(np.diff(eye, axis=0), np.eye(N)), np.kron(np.diff(eye, n=2, axis=0), np.eye(N)),
                   np.eye(T * N)])
    free = np.arange(T * N) >= n_pin * N
    rows = np.abs(A[:, free]).sum(1) > 0
    A_free, A_pin = A[rows][:, free], A[rows][:, ~free]
    t, i, j = np.meshgrid(np.arange(T - n_pin), np.arange(N), np.arange(N), indexing="ij")
    blocks = ((t * N + i).ravel(), (t * N + j).ravel())
    for a in (free, rows, A_free, A_pin):
        a.setflags(write=False)
    return free, rows, A_free, A_pin, A_free.T @ A_free, blocks


def _dense_admm(M, base, x_ref, v_bound, lo, hi, rho, relax, max_iters, tol, settle, n_pin: int = 0,
                warm: dict | None = None) -> np.ndarray:
    """:func:`least_deviation`'s ADMM for a small problem, in the scaled joints: the constraint operator
    ``A = [D1; D2; I] ⊗ I_N`` and the inverse of ``P + rho AᵀA`` (``P``: ``blockdiag(M_t)``, or the identity
    when ``M`` is None) as dense matrices; the same iterates and stopping rule as the banded solver. The
    first ``n_pin`` frames are fixed at ``x_ref`` (constants, not unknowns: exact). ``warm``: see
    :func:`least_deviation`."""
    T, N = x_ref.shape
    free, rows, A, A_pin, AtA, blocks = _dense_operator(T, N, n_pin)
    n2 = (T - 2) * N
    vb = np.broadcast_to(v_bound, (T - 1, N)).ravel()
    low = np.concatenate([-vb, np.full(n2, -1.0), np.broadcast_to(lo, (T, N)).ravel()])[rows]
    high = np.concatenate([vb, np.full(n2, 1.0), np.broadcast_to(hi, (T, N)).ravel()])[rows]
    slack = np.concatenate([vb * tol, np.full(n2 + T * N, tol)])[rows]  # the stopping rule's tolerance per row
    x_all = x_ref.ravel().copy()
    offset = A_pin @ x_all[~free]
    low, high = low - offset, high - offset
    low_ok, high_ok = low - slack, high + slack
    F = A.shape[1]
    P = np.eye(F)
    if M is not None:  # blockdiag(M_t) of the free frames (no pinned-free coupling)
        P = np.zeros((F, F))
        P[blocks] = M[n_pin:].ravel()
    b = base.ravel()[free]
    K = np.linalg.inv(P + rho * AtA)
    x, u = x_all[free], np.zeros(len(low))
    if warm and warm.get("x") is not None and warm["x"].shape == (T, N) and warm["n_pin"] == n_pin:
        k = int(warm.get("shift", 0))  # the previous solve's window, k frames earlier
        x_prev = np.vstack([warm["x"][k:], x_ref[T - k:]]).ravel()
        parts = np.split(warm["u"], [(T - 1) * N, (2 * T - 3) * N])  # velocity, acceleration, position rows
        u_prev = np.concatenate([np.vstack([p.reshape(-1, N)[k:], np.zeros((k, N))]).ravel() for p in parts])
        x, u = x_prev[free], u_prev[rows]
    z = A @ x
    KAt = rho * (K @ A.T)
    Kb = K @ b
    for _ in range(max_iters):
        x_before = x
        x = Kb + KAt @ (z - u)
        settled = M is None or np.abs(x - x_before).max() <= settle
        Ax = A @ x
        h = relax * Ax + (1 - relax) * z
        z = np.clip(h + u, low, high)
        u += h - z
        if settled and (Ax >= low_ok).all() and (Ax <= high_ok).all():
            break
    x_all[free] = x
    if warm is not None:
        u_all = np.zeros(len(rows))
        u_all[rows] = u
        warm.update(x=x_all.reshape(T, N), u=u_all, n_pin=n_pin, shift=0)
    return x_all.reshape(T, N)


def unwrap(targets: np.ndarray, limits: MotionLimits) -> np.ndarray:
    """[T, N] with each wrapping joint moved to the equivalent nearest its previous finite value."""
    out = np.asarray(targets, dtype=float).copy()
    if not limits.wraps.any():
        return out
    ref = np.full(limits.n, np.nan)
    for t in range(len(out)):
        out[t] = np.where(np.isfinite(ref), nearest_equivalent(out[t], ref, limits), out[t])
        ref = np.where(np.isfinite(out[t]), out[t], ref)
    return out


def hold_mask(motion: Motion, limits: MotionLimits) -> np.ndarray:
    """bool [T, N]: joints of parts that are missing in each frame (an arm: its arm points; a hand: its
    hand points)."""
    mask = np.zeros((motion.T, limits.n), dtype=bool)
    for part, sl in limits.parts.items():
        if sl.stop > sl.start:
            mask[:, sl] = motion.missing(part)[:, None]
    return mask


# --------------------------------------------------------------------------------------------------
# the limited retargeter: what every consumer gets
# --------------------------------------------------------------------------------------------------
class LimitedRetargeter(Retargeter):
    """Any :class:`~dextele.retarget.base.Retargeter` followed by the motion limiter.

    ``retarget`` limits the whole clip offline (:func:`smooth_trajectory`); ``step`` limits each frame
    causally. :meth:`reset` resets the method's streaming state but not the limiter's: the robot is still
    where the last command left it, so the next command ramps from there. The method's own output of the
    last call stays in :attr:`last_unlimited` (for the safety metrics; after :meth:`flush`, [k, N]).

    A method with a ``lag`` (its command is for an earlier frame, :attr:`Retargeter.lag`) is limited with
    that frame's missing parts; its "no command yet" rows (NaN) hold the robot at :attr:`start`, and pass
    as NaN without a start (nothing commanded yet).

    Args:
        method: The retargeting method.
        start: The robot's command [N] before the first :meth:`step` (e.g. its neutral pose in a live
            session). None: the first command is taken as it is.
        robot: The :class:`~dextele.robot.Robot` (default ``method.robot``), for a method that is not a
            :class:`~dextele.retarget.base.Retargeter` but has ``step``, ``retarget`` and ``reset``.
    """

    def __init__(self, method, start: np.ndarray | None = None, robot=None):
        robot = robot if robot is not None else method.robot
        super().__init__(robot, **getattr(method, "options", {}))
        self.method = method
        self.name = getattr(method, "name", "") or type(method).__name__
        self.limits = MotionLimits.from_robot(robot)
        self.start = None if start is None else np.asarray(start, dtype=float)
        self._stream: MotionLimiter | None = None
        self.last_unlimited: np.ndarray | None = None
        self._holds: collections.deque = collections.deque()  # with a lag: the missing parts of waiting frames

    @property
    def lag(self) -> int:
        """The method's :attr:`~dextele.retarget.base.Retargeter.lag` (0 for one that has none)."""
        return lag_of(self.method)

    def __getattr__(self, attr):  # options and state of the wrapped method (checkpoint, model, ...)
        if attr == "method":
            raise AttributeError(attr)
        return getattr(self.method, attr)

    def restart(self) -> None:
        """A new session: :meth:`reset` and forget the limiter's state too (the next :meth:`step` starts from
        :attr:`start`, or takes its command as it is)."""
        self.reset()
        self._stream = None

    def retarget(self, motion: Motion) -> np.ndarray:
        raw = np.asarray(self.method.retarget(motion), dtype=float)
        self.last_unlimited = raw
        return self.limit(motion, raw)

    def limit(self, motion: Motion, raw: np.ndarray) -> np.ndarray:
        """The offline limiter alone: commands [T, N] for the method's output ``raw`` [T, N] of ``motion``
        (what :meth:`retarget` returns; ``batch`` uses it on a clip retargeted in chunks)."""
        return smooth_trajectory(raw, self.limits, motion.fps, hold_mask(motion, self.limits))

    def step(self, frame: Motion) -> np.ndarray:
        raw = np.asarray(self.method.step(frame), dtype=float).reshape(-1)
        self.last_unlimited = raw
        if self._stream is None or abs(self._stream.dt * frame.fps - 1.0) > 1e-9:
            previous = self._stream
            self._stream = MotionLimiter(self.limits, frame.fps, self.start)
            if previous is not None:
                self._stream.set_state(previous.q, previous.v)
        hold = hold_mask(frame, self.limits)[0]
        if self.lag:  # the command is for the frame `lag` steps back: its parts
            self._holds.append(hold)
            if len(self._holds) <= self.lag:  # no command yet
                return raw.copy() if self.start is None and not np.isfinite(self._stream.q).any() \
                    else self._stream.step(raw, np.ones_like(hold))
            hold = self._holds.popleft()
        return self._stream.step(raw, hold)

    def flush(self) -> np.ndarray:
        """The method's last commands (:meth:`~dextele.retarget.base.Retargeter.flush`), limited; [k, N]."""
        flush = getattr(self.method, "flush", None)
        raw = np.asarray(flush() if flush is not None else np.empty((0, self.limits.n)), dtype=float)
        raw = raw.reshape(-1, self.limits.n)
        self.last_unlimited = raw
        out = np.empty_like(raw)
        for k, row in enumerate(raw):
            hold = self._holds.popleft() if self._holds else None
            out[k] = self._stream.step(row, hold)
        self._holds.clear()
        return out

    def reset(self) -> None:
        self.method.reset()
        self._holds.clear()

    def warm_up(self) -> None:
        warm = getattr(self.method, "warm_up", None)
        if warm is not None:
            warm()

    @property
    def stream_limiter(self) -> MotionLimiter | None:
        """The streaming limiter (its state: the last command and velocity), None before the first step."""
        return self._stream


# --------------------------------------------------------------------------------------------------
# safety metrics
# --------------------------------------------------------------------------------------------------
def rate_violations(q: np.ndarray, limits: MotionLimits, fps: float) -> dict:
    """Joint steps of a trajectory [T, N] above the velocity or acceleration limits.

    Returns:
        ``{"steps": joint steps with both frames finite, "velocity": count above max_velocity,
        "acceleration": count of joint second differences above max_acceleration, "max_jump": largest
        |Δq| [rad], "max_rate_ratio": largest |Δq| fps / max_velocity}``.
    """
    q = np.asarray(q, dtype=float)
    dq = np.diff(q, axis=0)
    ok = np.isfinite(dq)
    vel = np.abs(np.where(ok, dq, 0.0)) * fps
    ddq = np.diff(q, n=2, axis=0)
    ok2 = np.isfinite(ddq)
    acc = np.abs(np.where(ok2, ddq, 0.0)) * fps ** 2
    vmax, amax = limits.max_velocity, limits.max_acceleration
    return {
        "steps": int(ok.sum()),
        "velocity": int((vel > vmax * (1 + RATE_TOLERANCE) + 1e-9).sum()),
        "acceleration": int((acc > amax * (1 + RATE_TOLERANCE) + 1e-9).sum()),
        "max_jump": float(vel.max() / fps) if vel.size else 0.0,
        "max_rate_ratio": float((vel / vmax).max()) if vel.size else 0.0,
    }


def angle_difference(a: np.ndarray, b: np.ndarray, limits: MotionLimits) -> np.ndarray:
    """``a − b`` [..., N], for joints whose range exceeds 2π the equivalent in [−π, π) (the same pose)."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    return np.where(limits.wraps, np.mod(d + math.pi, TWO_PI) - math.pi, d)


def lag_frames(limited: np.ndarray, unlimited: np.ndarray, limits: MotionLimits, max_lag: int = 15) -> int:
    """Shift k [frames] (−max_lag..max_lag) minimising the mean squared difference between
    ``limited[t]`` and ``unlimited[t − k]``: how far the limited output trails the method's. Shifts are tried
    from 0 outwards and a farther one must lower the error by 1 %, so an output that equals the method's, or
    a still one, gives 0."""
    T = len(limited)
    max_lag = min(max_lag, T - 1)  # a shorter clip: only the shifts that leave frames to compare
    best, best_err = 0, np.inf
    for k in sorted(range(-max_lag, max_lag + 1), key=abs):
        a = limited[max(k, 0): T + min(k, 0)]
        b = unlimited[max(-k, 0): T - max(k, 0)]
        d = angle_difference(a, b, limits)
        ok = np.isfinite(d)
        if ok.sum() == 0:
            continue
        err = float(np.mean(np.square(d[ok])))
        if err < 0.99 * best_err - 1e-15:
            best, best_err = k, err
    return best


def mean_jerk(q: np.ndarray, fps: float) -> float:
    """Mean |Δ³q| fps³ [rad/s³] over finite joint steps (NaN for fewer than 4 frames)."""
    d3 = np.diff(np.asarray(q, dtype=float), n=3, axis=0) * fps ** 3
    d3 = d3[np.isfinite(d3)]
    return float(np.mean(np.abs(d3))) if d3.size else float("nan")


def safety_report(limited: np.ndarray, unlimited: np.ndarray | None, limits: MotionLimits, fps: float) -> dict:
    """The motion-safety columns of ``retarget`` and ``eval``.

    Args:
        limited: [T, N] the commands sent.
        unlimited: [T, N] the method's own output (None with ``--no-limit``: then they are the same).
        limits: The bounds.
        fps: Frame rate [1/s].

    Returns:
        ``{"limited": bool, "raw_velocity_violations", "raw_acceleration_violations", "velocity_violations",
        "acceleration_violations", "steps", "binds_pct" (% of joint steps the limiter changed),
        "raw_max_jump", "max_jump" [rad], "max_rate_ratio" (of the commands sent), "lag_frames",
        "jerk" [rad/s³] of the commands}``.
    """
    limited = np.asarray(limited, dtype=float)
    raw = limited if unlimited is None else np.asarray(unlimited, dtype=float)
    r_raw = rate_violations(raw, limits, fps)
    r_out = rate_violations(limited, limits, fps)
    changed = np.abs(angle_difference(limited, raw, limits))
    changed = np.where(np.isfinite(changed), changed, 0.0) > 1e-6
    return {
        "limited": unlimited is not None,
        "steps": r_out["steps"],
        "raw_velocity_violations": r_raw["velocity"],
        "raw_acceleration_violations": r_raw["acceleration"],
        "velocity_violations": r_out["velocity"],
        "acceleration_violations": r_out["acceleration"],
        "binds_pct": 100.0 * float(changed[1:].sum()) / max(1, changed[1:].size),
        "raw_max_jump": r_raw["max_jump"],
        "max_jump": r_out["max_jump"],
        "max_rate_ratio": r_out["max_rate_ratio"],
        "lag_frames": lag_frames(limited, raw, limits) if unlimited is not None else 0,
        "jerk": mean_jerk(limited, fps),
    }
