"""The paper's metrics on hand-computed cases, and evaluate() on a human motion made from the robot's own FK."""

import numpy as np
import pytest

from dextele import metrics
from dextele.geometry import matrix_to_quat, rot_x, rot_z
from dextele.motion import Motion
from dextele.motion.mapping import map_to_robot, robot_lengths
from dextele.motion.skeleton import arm_quats
from dextele.robot.kinematics import kinematics_of


def test_mpjpe_hand_computed():
    pred = np.zeros((2, 3, 3))
    target = np.zeros((2, 3, 3))
    target[0, 1] = [3.0, 4.0, 0.0]  # one joint 5 m off in frame 0
    target[1, 2] = [0.0, 0.0, 1.0]  # one joint 1 m off in frame 1
    assert metrics.mpjpe(pred, target) == pytest.approx(6 / 6)
    assert metrics.mpjpe(pred, target, np.array([True, False])) == pytest.approx(5 / 3)
    assert np.isnan(metrics.mpjpe(pred, target, np.array([False, False])))


def test_quat_error_geodesic_and_sign_invariant():
    q1 = np.array([[0.0, 0, 0, 1], [0.0, 0, 0, 1]])
    q2 = matrix_to_quat(rot_z(np.array([0.3, 1.2])))
    assert metrics.quat_error(q1, q2) == pytest.approx((0.3 + 1.2) / 2)
    assert metrics.quat_error(q1, -q2) == pytest.approx((0.3 + 1.2) / 2)
    assert metrics.quat_error(q1, q2, np.array([False, True])) == pytest.approx(1.2)


def test_velocity_and_acceleration_errors():
    fps = 30.0
    t = np.arange(10) / fps
    pred = np.zeros((10, 3, 3))
    pred[:, 0, 0] = 0.3 * t  # 0.3 m/s along x, one joint of three
    target = np.zeros_like(pred)
    assert metrics.velocity_error(pred, target, fps) == pytest.approx(0.3 / 3)
    assert metrics.acceleration_error(pred, target, fps) == pytest.approx(0.0, abs=1e-9)
    acc = np.zeros_like(pred)
    acc[:, :, 2] = 0.5 * 2.0 * t[:, None] ** 2  # 2 m/s² on every joint
    assert metrics.acceleration_error(acc, target, fps) == pytest.approx(2.0)
    # an invalid frame removes the pairs (triples) it belongs to, not the others
    valid = np.ones(10, dtype=bool)
    valid[4] = False
    jump = pred.copy()
    jump[4] += 1.0  # a glitch in the excluded frame must not count
    assert metrics.velocity_error(jump, target, fps, valid) == pytest.approx(0.3 / 3)
    assert metrics.acceleration_error(acc + (np.arange(10) == 4)[:, None, None], target, fps, valid) == pytest.approx(2.0)


def test_finger_angle_error():
    bent = np.array([[[0.0, 0, 0], [1, 0, 0], [1, 1, 0]]])  # 90 degrees at the middle point
    straight = np.array([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]])  # 180 degrees
    assert metrics.finger_angle_error(bent, straight) == pytest.approx(np.pi / 2)
    assert metrics.finger_angle_error(bent * 3.0, bent) == pytest.approx(0.0, abs=1e-12)


def _motion_from_robot(kin, q):
    """A human clip whose mapped targets are exactly the robot's FK along q (scales are 1)."""
    robot = metrics.robot_points(kin, q)
    fields = {}
    for side in ("left", "right"):
        arm = robot["arm_pos"][side]
        R = robot["hand_rot"][side]
        w = arm[:, 2]
        hand = w[:, None] + 0.01 * np.arange(21)[None, :, None] * R[:, :, 0][:, None]  # filler
        hand[:, 0] = w
        hand[:, 9] = w + 0.08 * R[:, :, 0]
        for f, (b, m, t) in {"thumb": (1, 2, 4), "index": (5, 6, 8)}.items():
            hand[:, [b, m, t]] = robot["fingers"][side][f]
        hand[:, 17] = hand[:, 5] - 0.04 * R[:, :, 1]  # so that the human hand frame is the robot's
        fields[f"{side}_arm_pos"] = arm
        fields[f"{side}_arm_quat"] = arm_quats(arm, hand)
        fields[f"{side}_hand_pos"] = hand
    return Motion(fps=30.0, **fields)


@pytest.fixture(scope="module")
def kin(twoarm):
    return kinematics_of(twoarm)


def _trajectory(kin, T=20, seed=0):
    rng = np.random.default_rng(seed)
    lim = kin.robot.limits
    t = np.linspace(0, 1, T)[:, None]
    a, b = rng.uniform(lim[:, 0], lim[:, 1]), rng.uniform(lim[:, 0], lim[:, 1])
    return a + (b - a) * (3 * t ** 2 - 2 * t ** 3)


def test_evaluate_zero_when_human_is_the_robot(kin):
    q = _trajectory(kin)
    motion = _motion_from_robot(kin, q)
    targets = map_to_robot(motion, kin)
    assert targets.arm_scale["left"] == pytest.approx(1.0) and targets.hand_scale["right"] == pytest.approx(1.0)
    res = metrics.evaluate(motion, kin, q)
    for key in ("mpjpe", "quat", "ve", "ae"):
        assert res[key] == pytest.approx(0.0, abs=1e-6), key
    assert set(res["finger"]) == {"thumb", "index"}
    assert max(res["finger"].values()) == pytest.approx(0.0, abs=1e-6)


def test_evaluate_known_errors(kin):
    q = _trajectory(kin, seed=1)
    motion = _motion_from_robot(kin, q)
    # rotate the left human hand frame by 0.4 rad about its own x axis: Quat = 0.4 on one of two hands
    R = metrics.robot_points(kin, q)["hand_rot"]["left"] @ rot_x(0.4)
    lq = motion.left_arm_quat.copy()
    lq[:, 2] = matrix_to_quat(R)
    res = metrics.evaluate(motion.replace(left_arm_quat=lq), kin, q)
    assert res["quat"] == pytest.approx(0.4 / 2, abs=1e-6)
    assert res["mpjpe"] == pytest.approx(0.0, abs=1e-6)
    # missing frames are excluded: drop the right arm in half the frames, error there is not counted
    q_bad = q.copy()
    sl = kin.robot.descriptor.joint_slices()["right_arm"]
    q_bad[:10, sl] += 0.5
    rp = motion.right_arm_pos.copy()
    rquat = motion.right_arm_quat.copy()
    rp[:10] = np.nan
    rquat[:10] = np.nan
    res = metrics.evaluate(motion.replace(right_arm_pos=rp, right_arm_quat=rquat), kin, q_bad)
    assert res["mpjpe"] == pytest.approx(0.0, abs=1e-6)
    assert metrics.evaluate(motion, kin, q_bad)["mpjpe"] > 0.01


def test_counts_are_the_samples_each_mean_is_over(kin):
    """``counts``: MPJPE and Quat average over the (frame, side) pairs with the arm present, VE over pairs and
    AE over triples of such frames, a finger over the (frame, side) pairs with the hand present (hand-counted
    on a 20-frame clip whose right arm is missing in frames 0-9 and left hand in frames 5-6)."""
    q = _trajectory(kin, seed=3)
    motion = _motion_from_robot(kin, q)
    rp, rquat, lh = motion.right_arm_pos.copy(), motion.right_arm_quat.copy(), motion.left_hand_pos.copy()
    rp[:10], rquat[:10], lh[5:7] = np.nan, np.nan, np.nan
    res = metrics.evaluate(motion.replace(right_arm_pos=rp, right_arm_quat=rquat, left_hand_pos=lh), kin, q)
    # arms: left 20 frames, right 10
    assert res["counts"]["mpjpe"] == res["counts"]["quat"] == 20 + 10
    assert res["counts"]["ve"] == 19 + 9 and res["counts"]["ae"] == 18 + 8
    # hands: left 18 frames, right 20 (a hand counts without its arm)
    assert res["counts"]["finger"] == {"thumb": 18 + 20, "index": 18 + 20}
    assert res["frames"] == 20


def test_a_mean_over_clips_weighs_each_clip_by_what_it_measured():
    """A table's mean over clips weighs a clip's MPJPE by its arm samples, its finger error by its hand
    samples, and the limiter's lag by its frames: a clip that sees the arms in 16 of its 621 frames weighs 16 in
    MPJPE, not 621 (as every column was weighed before). Without counts (a manifest of an earlier version)
    every column is weighed by frames."""
    from dextele.retarget.runner import aggregate_rows, column_weights

    sf = {"steps": 0, "raw_velocity_violations": 0, "raw_acceleration_violations": 0, "velocity_violations": 0,
          "acceleration_violations": 0, "binds_pct": 0.0, "raw_max_jump": 0.0, "max_jump": 0.0}
    flat_a = {"mpjpe": 0.4, "mpjpe_unlimited": 0.1, "thumb": 0.2, "lag_frames": 2.0}
    flat_b = {"mpjpe": 0.02, "mpjpe_unlimited": 0.02, "thumb": 0.1, "lag_frames": 0.0}
    metrics_a = {"counts": {"mpjpe": 16, "quat": 16, "ve": 10, "ae": 5, "finger": {"thumb": 600}}}
    metrics_b = {"counts": {"mpjpe": 200, "quat": 200, "ve": 198, "ae": 196, "finger": {"thumb": 200}}}
    row = aggregate_rows([(flat_a, sf, column_weights(metrics_a, 621)), (flat_b, sf, column_weights(metrics_b, 100))])
    assert row["mpjpe"] == pytest.approx((0.4 * 16 + 0.02 * 200) / 216)
    assert row["mpjpe_unlimited"] == pytest.approx((0.1 * 16 + 0.02 * 200) / 216)   # weighed as MPJPE
    assert row["thumb"] == pytest.approx((0.2 * 600 + 0.1 * 200) / 800) == row["finger_mean"]
    assert row["lag_frames"] == pytest.approx(2.0 * 621 / 721)
    old = aggregate_rows([(flat_a, sf, column_weights({}, 621)), (flat_b, sf, 100)])
    assert old["mpjpe"] == pytest.approx((0.4 * 621 + 0.02 * 100) / 721)


def test_mapping_anchors_and_scales(kin):
    T = 3
    human = np.zeros((T, 3, 3))
    human[:, 0] = [0.0, 0.2, 0.0]
    human[:, 1] = [0.0, 0.2, -0.3]
    human[:, 2] = [0.25, 0.2, -0.3]  # arm length 0.55
    hand = np.tile(human[:, 2:3], (1, 21, 1)) + np.linspace(0, 0.1, 21)[None, :, None] * np.array([1.0, 0, 0])
    hand[:, 5] += [0, 0.02, 0]
    hand[:, 17] += [0, -0.02, 0]
    fields = {}
    for side in ("left", "right"):
        fields[f"{side}_arm_pos"] = human
        fields[f"{side}_arm_quat"] = arm_quats(human, hand)
        fields[f"{side}_hand_pos"] = hand
    m = Motion(fps=10, **fields)
    targets = map_to_robot(m, kin)
    rl = robot_lengths(kin)["left"]
    k = rl["arm"] / 0.55
    assert rl["arm"] == pytest.approx(0.25 + 0.22, abs=2e-3)  # twoarm: 0.25 upper arm, 0.22 forearm
    assert targets.arm_scale["left"] == pytest.approx(k)
    np.testing.assert_allclose(targets.arm_pos["left"][:, 0], np.tile(rl["shoulder"], (T, 1)))
    np.testing.assert_allclose(targets.arm_pos["left"][:, 1], np.tile(rl["shoulder"] + k * np.array([0, 0, -0.3]), (T, 1)))
    np.testing.assert_allclose(targets.hand_pos["left"][:, 0], targets.arm_pos["left"][:, 2])
    kh = targets.hand_scale["left"]
    np.testing.assert_allclose(targets.hand_pos["left"][:, 9] - targets.hand_pos["left"][:, 0],
                               kh * (hand[:, 9] - hand[:, 0]))


def test_finger_errors_need_only_the_hand_points(kin):
    """A hand whose arm is missing (hand-only recordings: MANO, DexYCB) still gets finger errors: the same
    as with the arm present, since finger angles depend on the hand points alone."""
    q = _trajectory(kin, seed=2)
    motion = _motion_from_robot(kin, q)
    q_off = q.copy()
    for part in ("left_hand", "right_hand"):
        q_off[:, kin.robot.descriptor.joint_slices()[part]] += 0.2  # fingers off by a known amount
    full = metrics.evaluate(motion, kin, q_off)["finger"]
    assert min(full.values()) > 0.01
    nan = np.full_like(motion.left_arm_pos, np.nan)
    nanq = np.full_like(motion.left_arm_quat, np.nan)
    hand_only = motion.replace(left_arm_pos=nan, right_arm_pos=nan, left_arm_quat=nanq, right_arm_quat=nanq)
    res = metrics.evaluate(hand_only, kin, q_off)
    assert np.isnan(res["mpjpe"]) and np.isnan(res["quat"])
    for f, v in full.items():
        assert res["finger"][f] == pytest.approx(v, abs=1e-9), f
    # A missing hand still does not count.
    lh = motion.left_hand_pos.copy()
    lh[:] = np.nan
    res = metrics.evaluate(hand_only.replace(left_hand_pos=lh), kin, q_off)
    right_only = metrics.evaluate(motion.replace(left_hand_pos=lh), kin, q_off)["finger"]
    for f, v in right_only.items():
        assert res["finger"][f] == pytest.approx(v, abs=1e-9), f


def test_stream_lengths_converge_to_the_offline_scale(kin):
    """Frame by frame, HumanLengths gives the median length of the frames seen so far, so after the whole
    clip a frame maps exactly as it does in the offline mapping (whose scale is the clip's median), while a
    frame scaled by its own lengths does not (the clip's noise changes each frame's apparent length)."""
    from dextele.motion.mapping import HumanLengths, human_arm_length
    from dextele.motion.synth import synthesize

    clip = synthesize(3.0, 30.0, seed=4, noise=0.01)
    offline = map_to_robot(clip, kin)
    lengths = HumanLengths()
    seen = []
    for t in range(clip.T):
        frame = clip.frame(t)
        got = lengths.update(frame, kin)
        seen.append(human_arm_length(frame.arm_pos("left")))
        assert got["left"]["arm"] == pytest.approx(float(np.median(seen)), rel=1e-12)
    last = clip.frame(clip.T - 1)
    streamed = map_to_robot(last, kin, got)
    own = map_to_robot(last, kin)
    for side in ("left", "right"):
        assert streamed.arm_scale[side] == pytest.approx(offline.arm_scale[side], rel=1e-12)
        assert streamed.hand_scale[side] == pytest.approx(offline.hand_scale[side], rel=1e-12)
        np.testing.assert_allclose(streamed.arm_pos[side][0], offline.arm_pos[side][-1], atol=1e-12)
        assert abs(own.arm_scale[side] - offline.arm_scale[side]) > 1e-4  # per-frame scale differs


def test_stream_lengths_window_and_missing_frames(kin):
    from dextele.motion.mapping import HumanLengths
    from dextele.motion.synth import synthesize

    clip = synthesize(1.0, 30.0, seed=5, noise=0.01)
    lengths = HumanLengths(window=5)
    gap = clip.frame(0).replace(left_arm_pos=np.full((1, 3, 3), np.nan), left_arm_quat=np.full((1, 3, 4), np.nan))
    assert np.isnan(lengths.update(gap, kin)["left"]["arm"])  # nothing seen yet: map_to_robot's own scale
    for t in range(12):
        got = lengths.update(clip.frame(t), kin)
    arm = np.linalg.norm(np.diff(clip.arm_pos("left")[7:12], axis=1), axis=-1).sum(-1)
    assert got["left"]["arm"] == pytest.approx(float(np.median(arm)), rel=1e-12)  # the last 5 frames only
