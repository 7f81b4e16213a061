"""The ``ik`` baseline: reaches FK-generated targets, respects limits and mimic couplings, smooths, holds missing parts."""

import numpy as np
import pytest

from dextele.geometry import matrix_to_quat
from dextele.motion.synth import synthesize
from dextele.retarget.ik import TIP_INDEX, FrameTargets, IKRetargeter
from dextele.robot.kinematics import kinematics_of
from dextele.robot.schema import ARM_POINTS, SIDES


def fk_targets(robot, q) -> FrameTargets:
    """Targets a perfect retargeter reaches exactly: the robot's own FK at ``q`` (hand frame from the descriptor)."""
    kin, d = kinematics_of(robot), robot.descriptor
    targets = FrameTargets()
    for side in SIDES:
        pos, rot = kin.pin_fk(q, [getattr(d.arms[side].frames, p) for p in ARM_POINTS])
        targets.arm_pos[side] = pos
        targets.hand_quat[side] = matrix_to_quat(rot[2] @ d.arms[side].R_wrist_hand)
        points = np.repeat(pos[2:3], 21, axis=0)  # points the solver does not use sit at the wrist
        for finger, frames in d.hands[side].fingers.items():
            points[TIP_INDEX[finger]] = kin.pin_fk(q, [frames.tip])[0][0]
        targets.hand_pos[side] = points
    return targets


def random_q(robot, rng):
    lim = robot.limits
    return rng.uniform(lim[:, 0], lim[:, 1])


def frame_errors(robot, q_a, q_b) -> np.ndarray:
    """[F] distances [m] between the descriptor frames (arm points and finger frames) at two configurations."""
    kin = kinematics_of(robot)
    return np.linalg.norm(kin.pin_fk(q_a)[0] - kin.pin_fk(q_b)[0], axis=-1)


def test_registered_as_plugin():
    from dextele.plugins import get_registry

    assert get_registry().get("retarget_method", "ik").value is IKRetargeter


def test_unknown_option_is_named(twoarm):
    from dextele.errors import RetargetError

    with pytest.raises(RetargetError, match="unknown option 'elbow_wieght'; available: wrist_weight"):
        IKRetargeter(twoarm, elbow_wieght=1.0)


def test_reaches_reachable_targets_cold(twoarm):
    rng = np.random.default_rng(3)
    for _ in range(8):
        q_true = random_q(twoarm, rng)
        ik = IKRetargeter(twoarm)
        q = ik.solve_frame(fk_targets(twoarm, q_true))
        err = frame_errors(twoarm, q, q_true)
        assert err.mean() < 2e-5 and err.max() < 1e-4, err  # MPJPE ~ 0 over arms and finger frames


def test_tracks_reachable_trajectory_warm(twoarm):
    """Warm-started frames along a smooth joint path stay on it (the previous-frame term only biases slightly)."""
    rng = np.random.default_rng(4)
    q_a, q_b = random_q(twoarm, rng), random_q(twoarm, rng)
    path = q_a + np.linspace(0, 1, 40)[:, None] * (q_b - q_a) * 0.3
    ik = IKRetargeter(twoarm)
    errs = [frame_errors(twoarm, ik.solve_frame(fk_targets(twoarm, q)), q).max() for q in path]
    assert max(errs) < 2e-3 and np.median(errs) < 5e-4, errs


def test_hand_jacobian_matches_finite_differences(twoarm):
    """The hand solver's Jacobian goes through the mimic map (theta = A q + b)."""
    ik = IKRetargeter(twoarm)
    rng = np.random.default_rng(5)
    for side in SIDES:
        hand = ik.hands[side]
        q = random_q(twoarm, rng)
        vecs, J = hand.robot_vectors(q)
        eps = 1e-6
        for k, i in enumerate(hand.index):
            dq = np.zeros_like(q)
            dq[i] = eps
            fd = (hand.robot_vectors(q + dq)[0] - hand.robot_vectors(q - dq)[0]).reshape(-1) / (2 * eps)
            np.testing.assert_allclose(J[:, k], fd, atol=1e-7)


def test_mimic_joints_follow_their_drivers(twoarm):
    """Fingertips (moved by mimic joints too) are reached, and the model angles obey every coupling."""
    ik = IKRetargeter(twoarm)
    kin = ik.kin
    q_true = random_q(twoarm, np.random.default_rng(6))
    q = ik.solve_frame(fk_targets(twoarm, q_true))
    names = [kin.model.names[j] for j in range(1, kin.model.njoints)]
    theta = dict(zip(names, kin.model_angles(q)))
    assert twoarm.mimic
    for m in twoarm.mimic:
        assert theta[m.joint] == pytest.approx(m.multiplier * theta[m.source] + m.offset, abs=1e-12)
    tips = [f.tip for s in SIDES for f in twoarm.descriptor.hands[s].fingers.values()]
    np.testing.assert_allclose(kin.pin_fk(q, tips)[0], kin.pin_fk(q_true, tips)[0], atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_limits_respected_offline_and_streaming(twoarm, seed):
    motion = synthesize(1.5, 30.0, seed=seed, noise=0.02)
    # Exaggerate the motion so many targets are out of reach (pushes joints onto their limits).
    far = motion.replace(left_arm_pos=motion.left_arm_pos * 3.0, right_hand_pos=motion.right_hand_pos * 2.0)
    lim = twoarm.limits
    ik = IKRetargeter(twoarm)
    q = ik.retarget(far)
    assert q.shape == (far.T, len(twoarm.descriptor.actuated_joints))
    assert np.all(q >= lim[:, 0]) and np.all(q <= lim[:, 1])
    ik.reset()
    for t in range(0, far.T, 3):
        q_t = ik.step(far.frame(t))
        assert np.all(q_t >= lim[:, 0]) and np.all(q_t <= lim[:, 1])


def jitter(q: np.ndarray) -> float:
    """Mean absolute second difference [rad/frame²]."""
    return float(np.abs(np.diff(q, n=2, axis=0)).mean())


def test_smoothing_reduces_jitter(twoarm):
    motion = synthesize(2.0, 30.0, seed=2, noise=0.01)
    raw = IKRetargeter(twoarm, cutoff_hz=0.0, previous_weight=0.0, rate_limits=False).retarget(motion)
    smooth = IKRetargeter(twoarm).retarget(motion)
    assert jitter(smooth) < 0.5 * jitter(raw)
    streaming = IKRetargeter(twoarm)
    q_stream = np.stack([streaming.step(motion.frame(t)) for t in range(motion.T)])
    assert jitter(q_stream) < 0.7 * jitter(raw)


def test_missing_hand_holds_last_value_and_neutral_before(twoarm):
    motion = synthesize(1.0, 30.0, seed=3)
    right = motion.right_hand_pos.copy()
    right[10:20] = np.nan  # a dropout in the middle
    left = motion.left_hand_pos.copy()
    left[:5] = np.nan  # missing from the start
    gappy = motion.replace(right_hand_pos=right, left_hand_pos=left)
    assert gappy.missing("right_hand")[10:20].all()
    s = twoarm.descriptor.joint_slices()
    ik = IKRetargeter(twoarm, cutoff_hz=0.0)
    q = np.stack([ik.step(gappy.frame(t)) for t in range(gappy.T)])
    np.testing.assert_array_equal(q[10:20, s["right_hand"]], np.repeat(q[9:10, s["right_hand"]], 10, axis=0))
    np.testing.assert_array_equal(q[:5, s["left_hand"]], np.repeat(twoarm.neutral[None, s["left_hand"]], 5, axis=0))
    assert np.abs(np.diff(q[:12, s["left_arm"]], axis=0)).max() > 0  # the arms keep moving meanwhile
    offline = IKRetargeter(twoarm).retarget(gappy)
    assert np.all(np.isfinite(offline))


def test_reset_makes_streaming_repeatable(twoarm):
    motion = synthesize(0.5, 30.0, seed=4)
    ik = IKRetargeter(twoarm)
    first = np.stack([ik.step(motion.frame(t)) for t in range(motion.T)])
    ik.reset()
    second = np.stack([ik.step(motion.frame(t)) for t in range(motion.T)])
    np.testing.assert_array_equal(first, second)


def test_rate_limits_bound_every_warm_step(twoarm):
    """With ``rate_limits`` (the default) no joint of a warm-started frame moves faster than its velocity limit;
    without, the same noisy clip does (so the bound is the option's doing)."""
    motion = synthesize(2.0, 30.0, seed=5, noise=0.01)
    v_max = twoarm.max_velocity * (1 + 1e-6) + 1e-9
    rates = lambda q: np.abs(np.diff(q, axis=0)) * motion.fps  # noqa: E731
    free = IKRetargeter(twoarm, cutoff_hz=0.0, rate_limits=False).retarget(motion)
    assert (rates(free) > v_max).any()
    for ik in (IKRetargeter(twoarm, cutoff_hz=0.0), IKRetargeter(twoarm)):
        assert (rates(ik.retarget(motion)) <= v_max).all()
        ik.reset()
        stream = np.stack([ik.step(motion.frame(t)) for t in range(motion.T)])
        assert (rates(stream)[1:] <= v_max).all()  # the first step leaves the cold start
