"""The motion limiter: every command respects position, velocity and acceleration limits, for any input,
every method, offline and streaming; feasible motion passes unchanged; nearest equivalent angles; ramps
after lost tracking."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dextele.retarget.limiter import (
    MotionLimiter,
    MotionLimits,
    angle_difference,
    braking_speed,
    least_deviation,
    nearest_equivalent,
    rate_violations,
    safety_report,
    smooth_trajectory,
)

FPS = 30.0
#: relative slack for float round-off when checking a bound
TOL = 1e-7


def toy_limits() -> MotionLimits:
    """Three joints: an ordinary one, one with range > 2π (wraps), a slow narrow one."""
    return MotionLimits(joint_names=("a", "w", "s"), lower=np.array([-1.0, -5.0, 0.0]),
                        upper=np.array([1.0, 5.0, 0.5]), max_velocity=np.array([2.0, 3.0, 0.6]),
                        max_acceleration=np.array([20.0, 30.0, 3.0]), wraps=np.array([False, True, False]),
                        neutral=np.array([0.0, 0.0, 0.1]), parts={"left_arm": slice(0, 3)})


def assert_within(q: np.ndarray, lim: MotionLimits, fps: float = FPS) -> None:
    """Every frame inside the position limits, every step inside the velocity and acceleration limits."""
    assert np.isfinite(q).all()
    assert (q >= lim.lower - 1e-12).all() and (q <= lim.upper + 1e-12).all()
    v = np.abs(np.diff(q, axis=0)) * fps
    assert (v <= lim.max_velocity * (1 + TOL) + 1e-12).all(), v.max(0) / lim.max_velocity
    a = np.abs(np.diff(q, n=2, axis=0)) * fps ** 2
    assert (a <= lim.max_acceleration * (1 + TOL) + 1e-9).all(), a.max(0) / lim.max_acceleration


hostile_value = st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.just(float("nan")),
                          st.sampled_from([2.0, -2.0, 1e300, -1e300, 7.0, -7.0]))


@settings(max_examples=80, deadline=None)
@given(st.lists(st.lists(hostile_value, min_size=3, max_size=3), min_size=2, max_size=60),
       st.lists(st.booleans(), min_size=60, max_size=60), st.booleans())
def test_any_targets_stay_within_limits_streaming_and_offline(rows, holds, use_hold):
    lim = toy_limits()
    targets = np.asarray(rows, dtype=float)
    hold = np.repeat(np.asarray(holds[: len(targets)])[:, None], 3, axis=1) if use_hold else None
    assert_within(MotionLimiter(lim, FPS).run(targets, hold), lim)
    assert_within(smooth_trajectory(targets, lim, FPS, hold), lim)
    start = MotionLimiter(lim, FPS, start=np.array([0.9, -4.9, 0.5]))
    assert_within(np.vstack([start.q, start.run(targets, hold)]), lim)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_feasible_motion_passes_unchanged(seed):
    """Smooth motion inside the bounds that starts and ends at rest (a robot does) is passed through exactly,
    streaming and offline: sums of ``A (1 - cos(w t))`` with whole periods, at <= 80 % of every limit."""
    lim = toy_limits()
    rng = np.random.default_rng(seed)
    T = 150
    t = np.arange(T)[:, None] / FPS
    w = 2 * np.pi * rng.integers(1, 5, size=(2, 3)) / ((T - 1) / FPS)  # whole periods over the clip
    half = (lim.upper - lim.lower) / 2
    # each of the two terms at most 40 % of the position, velocity and acceleration limits
    amp = np.min(np.stack([0.2 * half, 0.4 * lim.max_velocity / w.max(0), 0.4 * lim.max_acceleration / (w ** 2).max(0)]), 0)
    q = lim.lower + 0.2 * half + amp * (2 - np.cos(w[0] * t) - np.cos(w[1] * t))
    np.testing.assert_allclose(MotionLimiter(lim, FPS).run(q), q, atol=1e-9)
    np.testing.assert_allclose(smooth_trajectory(q, lim, FPS), q, atol=1e-9)
    report = safety_report(MotionLimiter(lim, FPS).run(q), q, lim, FPS)
    assert report["binds_pct"] == 0.0 and report["lag_frames"] == 0


def test_braking_speed_is_the_largest_speed_that_stops_in_time():
    a, dt = np.array(7.0), 1 / FPS
    for d in (0.0, 1e-4, 0.003, 0.0117, 0.05, 0.4, 3.0):
        def covered(v0):
            total, v = 0.0, v0
            while v > 0:
                total += v * dt
                v -= a * dt
            return total
        v = float(braking_speed(np.array(d), a, dt))
        assert covered(v) <= d + 1e-12
        assert covered(v * (1 + 1e-6) + 1e-9) > d - 1e-12


def test_nearest_equivalent_angle_on_a_joint_with_range_over_two_pi():
    lim = toy_limits()
    # the method says -2.26 rad while the robot is at 3.9 rad: the same angle 2π away is 4.02 rad, inside
    got = nearest_equivalent(np.array([0.5, -2.26, 0.2]), np.array([0.0, 3.9, 0.2]), lim)
    np.testing.assert_allclose(got, [0.5, -2.26 + 2 * math.pi, 0.2])
    # the nearer twin would be outside the limits: keep the target
    got = nearest_equivalent(np.array([0.0, 2.0, 0.0]), np.array([0.0, -4.9, 0.0]), lim)
    assert got[1] == pytest.approx(2.0 - 2 * math.pi)  # -4.28 is inside [-5, 5] and nearer -4.9
    got = nearest_equivalent(np.array([0.0, 4.5, 0.0]), np.array([0.0, -4.9, 0.0]), lim)
    assert got[1] == pytest.approx(4.5 - 2 * math.pi)
    got = nearest_equivalent(np.array([0.0, 0.5, 0.0]), np.array([0.0, -4.9, 0.0]), lim)
    assert got[1] == pytest.approx(0.5)  # 0.5 - 2π = -5.78 is outside
    # streaming: a target flipping between the twins is followed without moving
    L = MotionLimiter(lim, FPS, start=np.array([0.0, 3.9, 0.1]))
    q = L.run(np.array([[0.0, 3.9, 0.1], [0.0, 3.9 - 2 * math.pi, 0.1]] * 5))
    np.testing.assert_allclose(q[:, 1], 3.9, atol=1e-12)
    assert np.abs(angle_difference(q, np.array([[0.0, 3.9 - 2 * math.pi, 0.1]]), lim)).max() < 1e-9


def test_hold_then_ramp_on_reacquire_never_jumps():
    lim = toy_limits()
    T = 90
    targets = np.zeros((T, 3))
    targets[40:] = [0.9, 4.0, 0.45]
    hold = np.zeros((T, 3), dtype=bool)
    hold[20:40] = True  # tracking lost before the target moved
    L = MotionLimiter(lim, FPS)
    q = L.run(targets, hold)
    assert_within(q, lim)
    np.testing.assert_allclose(q[20:40], 0.0, atol=1e-12)  # held where it was
    assert np.abs(q[41] - q[40]).max() < 0.2  # ramps, no jump
    # and arrives (at 4.0 - 2π for the wrapping joint: the same angle, nearer where it was)
    np.testing.assert_allclose(q[-1], [0.9, 4.0 - 2 * math.pi, 0.45], atol=1e-6)
    # a stream that starts at the robot's neutral pose ramps to the first target
    L = MotionLimiter(lim, FPS, start=lim.neutral)
    first = L.step(np.array([1.0, 5.0, 0.5]))
    assert np.abs(first - lim.neutral).max() <= (lim.max_acceleration / FPS ** 2).max() + 1e-12


def test_rate_violations_counts_hand_computed_cases():
    lim = toy_limits()
    q = np.zeros((5, 3))
    q[2, 0] = 0.1  # 3 rad/s > 2: two velocity violations (up and down), accel 90 and 180 > 20
    r = rate_violations(q, lim, FPS)
    assert r["steps"] == 12 and r["velocity"] == 2 and r["acceleration"] == 3
    assert r["max_jump"] == pytest.approx(0.1) and r["max_rate_ratio"] == pytest.approx(1.5)


# ------------------------------------------------------------------------------------------------
# every method, offline and streaming, on hostile motion
# ------------------------------------------------------------------------------------------------
def hostile_clip(seed: int):
    """A short synthetic clip with 2 m teleports, flipped palm frames, NaN frames, a hand missing every other
    frame and a far-away arm."""
    from dextele.motion.synth import synthesize

    m = synthesize(1.2, FPS, seed=seed % 100_000)
    rng = np.random.default_rng(seed)
    arrays = {k: v.copy() for k, v in m.arrays().items()}
    T = m.T
    tele = rng.choice(T, 4, replace=False)
    for key in ("right_arm_pos", "right_hand_pos"):
        arrays[key][tele] += np.array([2.0, -2.0, 1.0])
    flips = rng.choice(T, 5, replace=False)
    for side in ("left", "right"):  # palm frame turned by π about its x axis (normal flipped)
        x, y, z, w = np.moveaxis(arrays[f"{side}_arm_quat"][flips, 2], -1, 0)
        arrays[f"{side}_arm_quat"][flips, 2] = np.stack([w, -z, y, -x], axis=-1)
    arrays["left_hand_pos"][1::2] = np.nan  # missing part toggling every frame
    nan_frames = rng.choice(T, 3, replace=False)
    for key in arrays:
        arrays[key][nan_frames] = np.nan
    arrays["left_arm_pos"][10:14] += 500.0  # huge coordinates
    return m.replace(**arrays)


@pytest.fixture(scope="module")
def yumi():
    from dextele.robot import load_robot

    return load_robot("yumi")


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ik", "sag-gcn", "nlo"])
def test_every_method_output_obeys_the_limits_on_hostile_motion(yumi, method):
    from dextele.retarget.api import make_retargeter

    lim = MotionLimits.from_robot(yumi)
    clip = hostile_clip(3)
    options = {"iters": 20} if method != "ik" else {}
    rt = make_retargeter(method, yumi, **options)
    q = rt.retarget(clip)
    assert q.shape == (clip.T, lim.n)
    assert_within(q, lim, clip.fps)
    raw = rate_violations(rt.last_unlimited, lim, clip.fps)
    if method == "sag-gcn":  # its offline output is planned within the limits
        assert raw["velocity"] + raw["acceleration"] == 0
    else:
        assert raw["velocity"] + raw["acceleration"] > 0  # the method's own output did need limiting
    rt.reset()
    stream = np.stack([rt.step(clip.frame(t)) for t in range(clip.T)])
    assert_within(stream, lim, clip.fps)
    rt.reset()  # resetting the method keeps the robot where it is: the next command ramps from there
    after = rt.step(clip.frame(0))
    assert_within(np.vstack([stream[-2:], after]), lim, clip.fps)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2**31 - 1))
def test_hostile_motion_property_for_ik_offline_and_streaming(yumi, seed):
    """Hypothesis over hostile clips (which frames teleport, flip, vanish; which part is missing) through ik."""
    from dextele.retarget.api import make_retargeter

    lim = MotionLimits.from_robot(yumi)
    clip = hostile_clip(seed)
    rt = make_retargeter("ik", yumi, restarts=2)
    assert_within(rt.retarget(clip), lim, clip.fps)
    rt.reset()
    assert_within(np.stack([rt.step(clip.frame(t)) for t in range(clip.T)]), lim, clip.fps)


def test_limited_is_the_default_everywhere(yumi, tmp_path):
    """retarget writes limited commands and reports the limiter's figures; --no-limit says research only."""
    from click.testing import CliRunner

    from dextele.cli import cli
    from dextele.motion import save_motion
    from dextele.trajectory import load_trajectory

    clip = hostile_clip(5)
    path = tmp_path / "clip.npz"
    save_motion(clip, path)
    runner = CliRunner()
    res = runner.invoke(cli, ["retarget", str(path), "--robot", "yumi", "--method", "ik", "-o", str(tmp_path / "a.npz")])
    assert res.exit_code == 0, res.output
    assert "limiter: changed" in res.output
    traj = load_trajectory(tmp_path / "a.npz")
    assert_within(traj.q, MotionLimits.from_robot(yumi), clip.fps)
    safety = traj.metrics["safety"]
    assert safety["velocity_violations"] == 0 and safety["acceleration_violations"] == 0
    assert safety["raw_velocity_violations"] > 0
    res = runner.invoke(cli, ["retarget", str(path), "--robot", "yumi", "--method", "ik", "--no-limit",
                              "-o", str(tmp_path / "b.npz")])
    assert res.exit_code == 0, res.output
    assert "limiter OFF (research only)" in res.output
    assert load_trajectory(tmp_path / "b.npz").metrics["safety"]["velocity_violations"] > 0


def test_robot_yaml_rate_overrides(twoarm_dir, tmp_path):
    """max_velocity / max_acceleration per joint, by pattern, default and scale; unknown joints refused."""
    import shutil

    import yaml

    from dextele.errors import DescriptorError
    from dextele.robot import load_descriptor

    folder = tmp_path / "robot"
    shutil.copytree(twoarm_dir, folder)
    base = load_descriptor(folder)
    joints = base.descriptor.actuated_joints
    doc = yaml.safe_load((folder / "robot.yaml").read_text())
    doc["max_velocity"] = {"joints": {joints[0]: 0.7, "*": 1.5}, "scale": 0.5}
    doc["max_acceleration"] = {"default": 4.0}
    (folder / "robot.yaml").write_text(yaml.safe_dump(doc))
    robot = load_descriptor(folder)
    assert robot.max_velocity[0] == pytest.approx(0.35)
    assert robot.max_velocity[1] <= 0.75 + 1e-12  # the pattern (a mimic may tighten it further)
    np.testing.assert_allclose(robot.max_acceleration, 4.0)
    doc["max_velocity"] = {"joints": {"no_such_joint": 1.0}}
    (folder / "robot.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(DescriptorError, match=r"max_velocity\.joints\.no_such_joint: 'no_such_joint' matches no"):
        load_descriptor(folder)
    doc["max_velocity"] = {"default": -1.0}
    (folder / "robot.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(DescriptorError, match="max_velocity"):
        load_descriptor(folder)


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 1000))
def test_limiter_is_causal(seed):
    """Streaming output at frame t depends on frames <= t only."""
    lim = toy_limits()
    rng = np.random.default_rng(seed)
    a = rng.uniform(-3, 3, size=(30, 3))
    b = a.copy()
    b[20:] = rng.uniform(-3, 3, size=(10, 3))
    qa, qb = MotionLimiter(lim, FPS).run(a), MotionLimiter(lim, FPS).run(b)
    np.testing.assert_array_equal(qa[:20], qb[:20])


@pytest.mark.parametrize("seed", range(4))
def test_run_passes_a_trajectory_within_the_limits_as_its_steps_do(seed):
    """run() returns a trajectory every step would pass unchanged without taking the steps: the same commands
    and the same final state as step() frame by frame, both for smooth trajectories within the limits (the
    shortcut) and for ones that break them (the steps)."""
    lim = toy_limits()
    rng = np.random.default_rng(seed)
    taken = 0
    for size in (1e-4, 1e-3, 1e-2, 1e-1):  # jerk per step: from well within the limits to far beyond them
        x = np.cumsum(np.cumsum(rng.normal(size=(40, 3)) * size, 0), 0) * 0.1 + lim.neutral
        x = np.clip(x, lim.lower, lim.upper)
        fast, slow = MotionLimiter(lim, FPS), MotionLimiter(lim, FPS)
        for m in (fast, slow):
            m.set_state(x[0], (x[1] - x[0]) * FPS, last_target=x[0])
        taken += fast._passes(x[1:])
        out = fast.run(x[1:], wrap=False)
        np.testing.assert_allclose(out, np.stack([slow.step(t, wrap=False) for t in x[1:]]), atol=1e-12)
        np.testing.assert_allclose(fast.q, slow.q, atol=1e-12)
        np.testing.assert_allclose(fast.v, slow.v, atol=1e-9)
        assert_within(np.vstack([x[:1], out]), lim)
    assert 0 < taken < 4  # both paths ran


def test_offline_is_the_least_squares_trajectory_within_the_bounds():
    """A step of the target: the offline result is within the bounds, centred on the step (q[t] + q[T-1-t] = the
    step's height, no lag) and nearer the target than the causal limiter's."""
    lim = toy_limits()
    T = 60
    targets = np.zeros((T, 3))
    targets[T // 2:] = [0.8, 3.0, 0.4]
    offline = smooth_trajectory(targets, lim, FPS)
    assert_within(offline, lim)
    # (to the solver's tolerance: ADMM stops once the bounds hold to 1e-4 of themselves)
    np.testing.assert_allclose(offline + offline[::-1], np.broadcast_to([0.8, 3.0, 0.4], (T, 3)), atol=1e-2)
    causal = MotionLimiter(lim, FPS).run(targets)
    assert np.sum((offline - targets) ** 2) < 0.7 * np.sum((causal - targets) ** 2)
    assert safety_report(offline, targets, lim, FPS)["lag_frames"] == 0


def test_a_high_rate_clip_far_beyond_the_limits_gets_the_optimum():
    """10 s at 240 frames/s of targets far beyond the limits (a 2.5 rad square wave, a fast sine with noise, a
    joint held at its lower limit, noise above it): in the solver's units positions reach 1e4 against
    accelerations of 1. The offline solution costs, joint by joint, no more than the causal limiter's
    (feasible, so never below the optimum), and the held joint stays at its target. Started from the targets
    themselves the interior point took steps of 1e-7 and stopped at its cap: the held joint 6.35 rad² off
    over the clip."""
    N, fps, T = 4, 240.0, 2400
    lim = MotionLimits(joint_names=tuple("abcd"), lower=np.array([-3.0, -3.0, 0.0, 0.0]),
                       upper=np.array([3.0, 3.0, 1.7, 1.7]), max_velocity=np.full(N, 3.0),
                       max_acceleration=np.full(N, 20.0), wraps=np.zeros(N, bool), neutral=np.zeros(N),
                       parts={"left_arm": slice(0, N)})
    t = np.arange(T) / fps
    rng = np.random.default_rng(0)
    targets = np.stack([2.5 * np.sign(np.sin(2.1 * t)), 2.0 * np.sin(7 * t) + rng.normal(size=T) * 0.3,
                        np.zeros(T), np.clip(rng.normal(size=T), 0, None)], 1)
    for metric in (None, {"left_arm": (np.broadcast_to(np.eye(N), (T, N, N)), None)}):
        offline = smooth_trajectory(targets, lim, fps, metric=metric)
        assert_within(offline, lim, fps)
        causal = MotionLimiter(lim, fps).run(targets)
        # (an interior point ends a little inside a limit where the optimum lies on it: the held joint 2e-5 rad)
        assert (((offline - targets) ** 2).sum(0) <= ((causal - targets) ** 2).sum(0) + 1e-5).all()
        np.testing.assert_allclose(offline[:, 2], 0.0, atol=1e-4)


def test_a_constant_diagonal_metric_gives_the_joint_by_joint_solution():
    """Joints are independent under a diagonal metric, so weighing each alike over time changes nothing."""
    lim = toy_limits()
    T = 40
    targets = np.zeros((T, 3))
    targets[T // 2:] = [0.8, 3.0, 0.4]
    plain = least_deviation(targets, lim, FPS)
    weighted = least_deviation(targets, lim, FPS, metric=np.broadcast_to(np.diag([3.0, 0.2, 40.0]), (T, 3, 3)),
                               settle=1e-5)
    np.testing.assert_allclose(weighted, plain, atol=2e-3)


def test_the_metric_solution_is_the_constrained_optimum():
    """A coupled metric and a linear term on a small problem: the ADMM result is feasible and matches a
    general-purpose constrained solver (SLSQP) on the same cost, and its cost is below the joint-by-joint
    solution's; the linear term moves the optimum as the cost says."""
    from scipy.optimize import minimize

    lim = MotionLimits(joint_names=("a", "b"), lower=np.array([-1.0, -1.0]), upper=np.array([1.0, 1.0]),
                       max_velocity=np.array([1.5, 1.5]), max_acceleration=np.array([30.0, 30.0]),
                       wraps=np.array([False, False]), neutral=np.zeros(2), parts={"left_arm": slice(0, 2)})
    T, fps = 10, 10.0
    rng = np.random.default_rng(3)
    targets = np.zeros((T, 2))
    targets[T // 2:] = [0.9, -0.6]  # a jump far beyond one frame's velocity
    # what matters is mostly the sum a + b (a chain's end angle), a little each joint
    A = rng.normal(size=(T, 2, 2)) * 0.1
    M = np.einsum("tij,tkj->tik", A, A) + np.array([[1.0, 1.0], [1.0, 1.0]]) * 10.0 + 0.1 * np.eye(2)
    g = rng.normal(size=(T, 2))

    def cost(x, g=g):
        d = x.reshape(T, 2) - targets
        return 0.5 * np.einsum("ti,tij,tj->", d, M, d) + (g * d).sum()

    dt = 1 / fps

    def slack(x, n, bound):  # >= 0 where the n-th difference is within its bound
        return (bound - np.abs(np.diff(x.reshape(T, 2), n=n, axis=0))).ravel()

    cons = [{"type": "ineq", "fun": slack, "args": (1, lim.max_velocity * dt)},
            {"type": "ineq", "fun": slack, "args": (2, lim.max_acceleration * dt * dt)}]
    ref = minimize(cost, np.zeros(2 * T), constraints=cons, bounds=[(-1, 1)] * (2 * T), method="SLSQP",
                   options={"maxiter": 500, "ftol": 1e-12}).x.reshape(T, 2)
    x = least_deviation(targets, lim, fps, metric=M, gradient=g, max_iters=20000, tol=1e-6, settle=1e-6)
    assert np.all(np.abs(np.diff(x, axis=0)) <= lim.max_velocity * dt * (1 + 1e-5))
    np.testing.assert_allclose(x, ref, atol=5e-3)
    assert cost(x.ravel()) < cost(least_deviation(targets, lim, fps).ravel())
    without = least_deviation(targets, lim, fps, metric=M, max_iters=20000, tol=1e-6, settle=1e-6)
    assert cost(without.ravel(), g * 0) < cost(x.ravel(), g * 0)  # the linear term moved it off the plain optimum


@pytest.mark.parametrize("dense", [False, True])
@pytest.mark.parametrize("T", [3, 4, 5])
def test_short_clips_get_the_constrained_optimum(T, dense, monkeypatch):
    """The banded system of a clip of 3-5 frames (where the difference operators' end rows overlap) is the
    right one, and so is the dense one of a small problem: the interior point's result (banded) and the
    ADMM's (dense) match SLSQP on the same bounded least-squares problem. With 3 frames the second
    difference's normal matrix is [1, -2, 1] ⊗ itself, middle 4, not the 5 of longer clips."""
    from scipy.optimize import minimize

    import dextele.retarget.limiter as limiter

    monkeypatch.setattr(limiter, "DENSE_SIZE", 400 if dense else 0)

    lim = MotionLimits(joint_names=("a",), lower=np.array([-1.0]), upper=np.array([1.0]),
                       max_velocity=np.array([3.0]), max_acceleration=np.array([30.0]), wraps=np.array([False]),
                       neutral=np.zeros(1), parts={"left_arm": slice(0, 1)})
    fps = 10.0
    targets = np.zeros((T, 1))
    targets[-1] = 0.9  # a jump beyond one frame's acceleration
    dt = 1 / fps
    cons = [{"type": "ineq", "fun": lambda x, n=n, b=b: b - np.abs(np.diff(x, n=n))}
            for n, b in ((1, 3.0 * dt), (2, 30.0 * dt * dt))]
    ref = minimize(lambda x: np.sum((x - targets[:, 0]) ** 2), np.zeros(T), constraints=cons,
                   bounds=[(-1, 1)] * T, method="SLSQP", options={"maxiter": 500, "ftol": 1e-12}).x
    # (an identity metric: without one the solver stops once feasible, and the causal pass finishes)
    x = least_deviation(targets, lim, fps, metric=np.ones((T, 1, 1)), max_iters=20000, tol=1e-7, settle=1e-7)
    np.testing.assert_allclose(x[:, 0], ref, atol=2e-3)


def _random_problem(T, N, seed):
    rng = np.random.default_rng(seed)
    lim = MotionLimits(joint_names=tuple(f"j{i}" for i in range(N)), lower=-np.full(N, 2.0), upper=np.full(N, 2.0),
                       max_velocity=np.full(N, 2.0), max_acceleration=np.full(N, 20.0), wraps=np.zeros(N, bool),
                       neutral=np.zeros(N), parts={"left_arm": slice(0, N)})
    targets = np.cumsum(rng.normal(size=(T, N)) * 0.3, axis=0)  # faster than the joints
    A = rng.normal(size=(T, N, N))
    return lim, targets, np.einsum("tij,tkj->tik", A, A) + np.eye(N), rng.normal(size=(T, N))


@pytest.mark.parametrize("T, N", [(5, 7), (12, 3)])
def test_the_dense_solver_of_small_problems_reaches_the_interior_point_optimum(T, N, monkeypatch):
    """Below DENSE_SIZE unknowns least_deviation runs ADMM with dense matrices (a stream's window), above it
    the banded interior-point solver: run to convergence, the ADMM reaches the interior-point optimum, with
    and without a metric, at the same cost."""
    import dextele.retarget.limiter as limiter

    lim, targets, M, g = _random_problem(T, N, 1)

    def cost(x):
        d = x - targets
        return 0.5 * np.einsum("ti,tij,tj->", d, M, d) + (g * d).sum()

    for kw in ({}, {"metric": M, "gradient": g}):
        monkeypatch.setattr(limiter, "DENSE_SIZE", 0)
        banded = least_deviation(targets, lim, FPS, **kw)
        monkeypatch.setattr(limiter, "DENSE_SIZE", 400)
        dense = least_deviation(targets, lim, FPS, max_iters=50000, tol=1e-9, settle=1e-9,
                                **(kw or {"metric": np.broadcast_to(np.eye(N), (T, N, N))}))
        np.testing.assert_allclose(dense, banded, atol=1e-5)
        if kw:
            assert cost(banded) == pytest.approx(cost(dense), rel=1e-7)


def test_pinned_frames_are_fixed_and_the_rest_optimal(monkeypatch):
    """The first frames pinned (a stream's last commands): the dense ADMM and the banded interior point (both
    with the pinned frames as constants) reach the optimum SLSQP finds with the pins as equality
    constraints; a warm start of the ADMM from a shifted window reaches the same optimum."""
    from scipy.optimize import minimize

    import dextele.retarget.limiter as limiter

    T, N = 6, 2
    lim, targets, M, g = _random_problem(T, N, 2)
    pins = np.stack([targets[0], targets[0] + 0.03])  # moving within the limits
    dt = 1 / FPS

    def cost(x):
        d = x.reshape(T, N) - targets
        return 0.5 * np.einsum("ti,tij,tj->", d, M, d) + (g * d).sum()

    cons = [{"type": "ineq", "fun": lambda x, n=n, b=b: (b - np.abs(np.diff(x.reshape(T, N), n=n, axis=0))).ravel()}
            for n, b in ((1, 2.0 * dt), (2, 20.0 * dt * dt))]
    cons.append({"type": "eq", "fun": lambda x: (x.reshape(T, N)[:2] - pins).ravel()})
    x0 = np.vstack([pins, np.repeat(pins[1:], T - 2, axis=0)]).ravel()
    ref = minimize(cost, x0, constraints=cons, bounds=[(-2, 2)] * (T * N), method="SLSQP",
                   options={"maxiter": 1000, "ftol": 1e-14}).x.reshape(T, N)
    kw = dict(metric=M, gradient=g, pinned=pins, max_iters=50000, tol=1e-8, settle=1e-8)
    for size in (0, 400):
        monkeypatch.setattr(limiter, "DENSE_SIZE", size)
        x = least_deviation(targets, lim, FPS, **kw)
        np.testing.assert_allclose(x[:2], pins, atol=1e-6)
        np.testing.assert_allclose(x, ref, atol=1e-4)
    # the window one frame on: a warm start from the solve above, moved by one frame
    warm = {}
    least_deviation(targets, lim, FPS, warm=warm, **kw)
    nxt = np.vstack([targets[1:], targets[-1:] + 0.05])
    kw_next = dict(kw, pinned=np.stack([ref[1], ref[2]]))
    cold = least_deviation(nxt, lim, FPS, **kw_next)
    warm["shift"] = 1
    np.testing.assert_allclose(least_deviation(nxt, lim, FPS, warm=warm, **kw_next), cold, atol=1e-5)


def test_a_trajectory_from_a_start_continues_within_the_limits():
    """smooth_trajectory(start=(q, v)): the window continues from a command already sent, so the steps from
    that command and velocity on are within the velocity and acceleration limits, whatever the targets."""
    lim = toy_limits()
    rng = np.random.default_rng(4)
    q0, v0 = np.array([0.2, 1.0, 0.3]), np.array([1.5, -2.0, 0.4])  # moving, within the velocity limits
    for _ in range(5):
        targets = rng.uniform(lim.lower, lim.upper, size=(4, 3))
        out = smooth_trajectory(targets, lim, FPS, start=(q0, v0), max_iters=30)
        whole = np.vstack([q0 - v0 / FPS, q0, out])
        v = rate_violations(whole, lim, FPS)
        assert v["velocity"] == 0 and v["acceleration"] == 0, v
        assert_within(out, lim)


@pytest.mark.parametrize("fps", [30.0, 240.0])
def test_windows_chained_from_their_own_commands_stay_within_the_limits(fps):
    """A stream's windows (a lookahead): each planned from the last command sent, its first frame sent. Driven
    against a position limit at speed, the sent commands brake in time and never exceed a velocity or
    acceleration limit: the state carried between windows is the commands' own (a velocity the limiter
    reclipped for braking, as it did at 240 frames/s, lets the next window overrun the limit and bounce)."""
    lim = toy_limits()
    rng = np.random.default_rng(5)
    q, v = np.array([0.5, 0.0, 0.2]), np.array([1.9, 2.5, 0.55])  # heading for the upper limits
    sent = [q - v / fps, q]
    for _ in range(int(fps)):
        targets = np.array([1.5, 6.0, 0.8]) + rng.normal(size=(4, 3)) * 0.05  # beyond them
        out = smooth_trajectory(targets, lim, fps, start=(q, v), max_iters=20)
        q, v = out[0], (out[0] - q) * fps
        sent.append(q)
    sent = np.array(sent)
    counts = rate_violations(sent, lim, fps)
    assert counts["velocity"] == 0 and counts["acceleration"] == 0, counts
    assert_within(sent, lim, fps)
    assert abs(sent[-1, 0] - 1.0) < 1e-3  # it got there


def test_hold_filled_keeps_the_last_tracked_value():
    from dextele.retarget.limiter import hold_filled

    x = np.array([[1.0, 5.0], [2.0, 6.0], [3.0, 7.0], [4.0, 8.0]])
    held = np.array([[True, True], [False, True], [True, True], [False, True]])
    out = hold_filled(x, held, neutral=np.array([0.0, 0.0]))
    np.testing.assert_array_equal(out[:, 0], [2.0, 2.0, 2.0, 4.0])  # first tracked value before any
    np.testing.assert_array_equal(out[:, 1], x[:, 1])  # never tracked: the method's own values


def test_lag_frames_hand_computed():
    from dextele.retarget.limiter import lag_frames

    lim = toy_limits()
    t = np.arange(100)[:, None] / FPS
    x = 0.3 * np.sin(2 * np.pi * 0.5 * t) * np.ones((1, 3))
    assert lag_frames(x, x, lim) == 0
    assert lag_frames(np.roll(x, 3, axis=0), x, lim) == 3  # trails by 3 frames
    assert lag_frames(np.roll(x, -2, axis=0), x, lim) == -2
    assert lag_frames(np.zeros((100, 3)), np.zeros((100, 3)), lim) == 0  # a still output: no lag


def test_lag_frames_on_a_clip_shorter_than_the_largest_shift():
    """Clips of fewer frames than ``max_lag`` (a 0.4 s clip) try only the shifts that leave frames to compare."""
    from dextele.retarget.limiter import lag_frames

    lim = toy_limits()
    x = 0.3 * np.sin(np.arange(6)[:, None] / 2.0) * np.ones((1, 3))
    assert lag_frames(x[:-1], x[1:], lim, max_lag=15) == 1   # limited[t] = unlimited[t - 1]
    assert lag_frames(x[:1], x[:1], lim) == 0
