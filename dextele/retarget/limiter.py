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

import math
from dataclasses import dataclass

import numpy as np

from dextele.errors import InputError, RetargetError
from dextele.motion.format import Motion
from dextele.retarget.base import Retargeter

TWO_PI = 2.0 * math.pi
#: relative slack when counting a step as above a limit (float round-off of a command exactly at it)
RATE_TOLERANCE = 1e-6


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
                  last_target: np.ndarray | None = None) -> None:
        """Set the robot's current command [N] and velocity [N] (default at rest); None: unknown (the next
        target is taken as it is, or the neutral pose where it is not finite). ``last_target`` [N] is the
        target of the step that led there (the next step's target velocity is measured from it); None:
        none, the next target is taken as still."""
        n = self.limits.n
        self.q = np.full(n, np.nan) if q is None else np.clip(np.asarray(q, dtype=float), self.limits.lower,
                                                              self.limits.upper)
        self.v = np.zeros(n)
        if v is not None and q is not None:  # a velocity it can still brake from inside the limits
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
        """:meth:`step` over a trajectory [T, N] (``hold`` bool [T, N] or None), from the current state."""
        targets = np.asarray(targets, dtype=float)
        out = np.empty_like(targets)
        for t in range(len(targets)):
            out[t] = self.step(targets[t], None if hold is None else hold[t], wrap=wrap)
        return out


def smooth_trajectory(targets: np.ndarray, limits: MotionLimits, fps: float,
                      hold: np.ndarray | None = None, metric: dict | None = None) -> np.ndarray:
    """Offline limiting: the trajectory nearest the method's (least squares) that respects every bound.

    Wrapping joints are unwrapped first; a held joint (its part missing, or a non-finite command) keeps its
    last command (its first one before any). :func:`least_deviation` then solves the bounded least-squares
    problem; one pass of the causal limiter, started at its first pose and velocity, makes the bounds exact
    (it changes nothing where the solver has converged).

    Args:
        targets: [T, N] the method's trajectory (NaN = no command).
        limits: The bounds.
        fps: Frame rate [1/s].
        hold: bool [T, N] joints whose part is not tracked, or None.
        metric: ``{part: (M [T, n, n], g [T, n] or None)}``: the deviation of that part's joints (a key of
            ``limits.parts``) weighed by ``M`` with the linear term ``g`` (:func:`least_deviation`) instead
            of joint by joint; a held frame's gradient is ignored.

    Returns:
        [T, N] finite, within every bound.
    """
    targets = unwrap(np.asarray(targets, dtype=float), limits)
    if len(targets) == 0:
        return targets
    held = ~np.isfinite(targets) if hold is None else (~np.isfinite(targets) | hold)
    filled = hold_filled(targets, held, limits.neutral)
    metric = metric or {}
    x = np.empty_like(filled)
    free = np.ones(filled.shape[1], dtype=bool)
    for part, (M, g) in metric.items():
        sl = limits.parts[part]
        free[sl] = False
        if g is not None:
            g = np.where(held[:, sl], 0.0, g)
        x[:, sl] = least_deviation(filled[:, sl], limits, fps, metric=M, gradient=g, joints=sl)
    if free.any():
        x[:, free] = least_deviation(filled[:, free], limits, fps, joints=free)
    limiter = MotionLimiter(limits, fps)
    # at the solution's first pose, moving as it does, so that a feasible solution passes unchanged
    limiter.set_state(x[0], (x[1] - x[0]) * fps if len(x) > 1 else None, last_target=x[0])
    return np.vstack([limiter.q[None], limiter.run(x[1:], wrap=False)])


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
                    joints: slice | np.ndarray = slice(None), settle: float = 1e-2) -> np.ndarray:
    """``argmin_q Σ (q − targets)²`` subject to the position, velocity and acceleration bounds, per joint;
    with ``metric``, ``argmin_q Σ_t ½ (q_t − targets_t)ᵀ M_t (q_t − targets_t) + g_tᵀ (q_t − targets_t)``.

    ADMM (penalty ρ = 10, over-relaxation 1.6; a few hundred iterations on typical clips) on the splitting
    ``z = (Δq, Δ²q, q)`` with box constraints on ``z``. Each joint is scaled by its
    acceleration step ``a_max dt²``. Without a metric every joint shares one pentadiagonal system
    ``(I + ρ (D1ᵀD1 + D2ᵀD2 + I)) x = ...``, factored once (banded Cholesky); with one the joints of a frame
    are coupled and the system is block-pentadiagonal (bandwidth 2N), factored once too. Stops when no
    constraint is violated by more than ``tol`` of its bound (with a metric: and no joint moved by more than
    ``settle`` of its acceleration step in the last iteration, as feasible is not yet optimal), or after
    ``max_iters`` (the caller's causal pass then makes the bounds exact).

    Args:
        targets: [T, N] finite joint values.
        limits: The bounds.
        fps: Frame rate [1/s].
        max_iters: Iteration cap.
        tol: Relative constraint tolerance.
        metric: [T, N, N] symmetric positive semi-definite weights of the deviation per frame (e.g. the
            Gauss–Newton Hessian of a retargeting loss at ``targets``: the solution then gives up what the
            loss values least), or None for the identity. Scaled internally together with ``gradient``: only
            the relative weights matter.
        gradient: [T, N] the cost's gradient at ``targets`` in the units of ``metric`` (with ``metric``
            only): a linearised cost ``½ δᵀ M δ + gᵀ δ``, so that repeated calls take Gauss–Newton steps.
        joints: The joints of ``limits`` the N columns are (a slice or a boolean mask).
        settle: With ``metric``: the largest change of a joint in the last iteration, in acceleration steps,
            that counts as converged.

    Returns:
        [T, N].
    """
    import scipy.linalg
    from scipy.linalg.lapack import dpbtrs  # cho_solve_banded without its checks: ~20x less per call

    T, N = targets.shape
    lower, upper = limits.lower[joints], limits.upper[joints]
    if T < 3:
        return np.clip(targets, lower, upper)
    dt = 1.0 / fps
    scale = limits.max_acceleration[joints] * dt * dt  # per joint: |Δ²x| <= 1 after scaling
    v_bound = limits.max_velocity[joints] * dt / scale
    lo, hi = lower / scale, upper / scale
    x_ref = targets / scale
    rho, relax = 10.0, 1.6
    d1 = np.full(T, 2.0)
    d1[[0, -1]] = 1.0
    d2 = np.full(T, 6.0)
    d2[[0, -1]] = 1.0
    d2[[1, -2]] = 5.0
    off1 = np.full(T - 1, -4.0)
    off1[[0, -1]] = -2.0
    if metric is None:
        bands = np.zeros((3, T))  # upper banded form of I + rho (D1'D1 + D2'D2 + I)
        bands[2] = 1.0 + rho * (1.0 + d1 + d2)
        bands[1, 1:] = rho * (-1.0 + off1)
        bands[0, 2:] = rho * 1.0
        base = x_ref
        columns = (T, N)  # every joint a right-hand side of the same system
    else:
        # the metric in the scaled joints, normalised to a mean diagonal of 1 (so rho keeps its meaning)
        M = np.asarray(metric, dtype=float) * scale[None, :, None] * scale[None, None, :]
        c = float(np.mean(np.trace(M, axis1=1, axis2=2))) / N
        c = c if c > 0 else 1.0
        M = M / c
        base = np.einsum("tij,tj->ti", M, x_ref)
        if gradient is not None:
            base = base - np.asarray(gradient, dtype=float) * scale / c
        # upper banded form of blockdiag(M_t) + rho (D1'D1 + D2'D2 + I) ⊗ I_N, unknowns ordered frame-major
        u = 2 * N
        bands = np.zeros((u + 1, T * N))
        rows, cols = np.triu_indices(N)
        bands[(u + rows - cols)[None, :], np.arange(T)[:, None] * N + cols[None, :]] = M[:, rows, cols]
        bands[u] += np.repeat(rho * (1.0 + d1 + d2), N)
        bands[u - N, N:] += np.repeat(rho * (-1.0 + off1), N)
        bands[0, 2 * N:] += rho
        columns = (T * N, 1)  # one right-hand side, the frames' joints in turn
    chol = scipy.linalg.cholesky_banded(bands)

    def solve(rhs):
        x, _ = dpbtrs(chol, rhs.reshape(columns))  # the factor exists: its info is 0
        return x.reshape(T, N)

    def d1t(y):
        out = np.zeros((T, N))
        out[:-1] -= y
        out[1:] += y
        return out

    def d2t(y):
        out = np.zeros((T, N))
        out[:-2] += y
        out[1:-1] -= 2.0 * y
        out[2:] += y
        return out

    x = x_ref.copy()
    z1, z2, z3 = np.diff(x, axis=0), np.diff(x, n=2, axis=0), x.copy()
    u1, u2, u3 = np.zeros_like(z1), np.zeros_like(z2), np.zeros_like(z3)
    for _ in range(max_iters):
        x_before = x
        x = solve(base + rho * (d1t(z1 - u1) + d2t(z2 - u2) + z3 - u3))
        # with a metric, feasible is not enough: the cost must have settled too
        settled = metric is None or np.abs(x - x_before).max() <= settle
        dx, ddx = np.diff(x, axis=0), np.diff(x, n=2, axis=0)
        h1, h2, h3 = relax * dx + (1 - relax) * z1, relax * ddx + (1 - relax) * z2, relax * x + (1 - relax) * z3
        z1, z2, z3 = np.clip(h1 + u1, -v_bound, v_bound), np.clip(h2 + u2, -1.0, 1.0), np.clip(h3 + u3, lo, hi)
        u1 += h1 - z1
        u2 += h2 - z2
        u3 += h3 - z3
        if settled and (np.abs(dx) <= v_bound * (1 + tol)).all() and (np.abs(ddx) <= 1.0 + tol).all() \
                and (x >= lo - tol).all() and (x <= hi + tol).all():
            break
    return x * scale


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
    last call stays in :attr:`last_unlimited` (for the safety metrics).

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
        return self._stream.step(raw, hold_mask(frame, self.limits)[0])

    def reset(self) -> None:
        self.method.reset()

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
