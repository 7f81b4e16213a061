"""The ``ik`` method on hand-only recordings (arm points missing, hand points present: GRAB-style mocap,
DexYCB): the fingers follow the hand points, offline and streaming; the arms hold the neutral pose."""

import numpy as np
import pytest

from dextele.metrics import evaluate
from dextele.motion.synth import synthesize
from dextele.retarget.ik import IKRetargeter, frame_targets
from dextele.robot.kinematics import kinematics_of
from dextele.robot.schema import SIDES


@pytest.fixture(scope="module")
def yumi():
    from dextele.robot import load_robot

    return load_robot("yumi")


@pytest.fixture(scope="module")
def clips():
    """A synthetic clip and the same clip without arm points (NaN positions and orientations, both sides)."""
    full = synthesize(4.0, 30.0, seed=1, noise=0.002)
    nan = {key: np.full_like(getattr(full, key), np.nan)
           for side in SIDES for key in (f"{side}_arm_pos", f"{side}_arm_quat")}
    hand_only = full.replace(**nan)
    assert not hand_only.valid("left_arm").any() and not hand_only.valid("right_arm").any()
    assert hand_only.valid("left_hand").any() and hand_only.valid("right_hand").any()
    return full, hand_only


def _run(ik, motion, streaming):
    if streaming:
        ik.reset()
        return np.stack([ik.step(motion.frame(t)) for t in range(motion.T)])
    return ik.retarget(motion)


def _mean_finger_error(motion, kin, q):
    errors = evaluate(motion, kin, q)["finger"]
    assert errors and all(np.isfinite(v) for v in errors.values()), errors
    return float(np.mean(list(errors.values())))


@pytest.mark.parametrize("streaming", [False, True], ids=["retarget", "step"])
def test_hand_only_clip_moves_the_fingers(yumi, clips, streaming):
    full, hand_only = clips
    d, kin = yumi.descriptor, kinematics_of(yumi)
    hand_idx = [d.actuated_joints.index(j) for side in SIDES for j in d.hand_joints(side)]
    arm_idx = [d.actuated_joints.index(j) for side in SIDES for j in d.arm_joints(side)]
    ik = IKRetargeter(yumi)
    q_full = _run(ik, full, streaming)
    q_hand = _run(ik, hand_only, streaming)
    assert q_hand.shape == (hand_only.T, kin.n) and np.isfinite(q_hand).all()

    # (a) every hand joint moves (a frozen hand has spread 0; on this clip each one spans > 0.11 rad)
    spread = np.ptp(q_hand[:, hand_idx], axis=0)
    assert spread.min() > 0.02, spread

    # (b) the fingers are as good as with the arm: measured equal (0.19 rad); a frozen hand scores 0.62 rad
    err_full = _mean_finger_error(full, kin, q_full)
    err_hand = _mean_finger_error(hand_only, kin, q_hand)
    assert abs(err_hand - err_full) <= max(0.2 * err_full, 0.02), (err_hand, err_full)
    frozen = np.repeat(yumi.neutral[None], hand_only.T, axis=0)
    assert _mean_finger_error(hand_only, kin, frozen) > 1.5 * err_full  # the bound above rules a frozen hand out

    # (c) with no arm point in the whole clip, the arms stay at the neutral pose
    np.testing.assert_allclose(q_hand[:, arm_idx], np.repeat(yumi.neutral[None, arm_idx], hand_only.T, axis=0),
                               atol=1e-9)


def test_arm_lost_mid_clip_holds_while_fingers_go_on(yumi, clips):
    """Arm points dropping out mid-stream: the arm holds its last solution, the hand keeps following its points."""
    full, _ = clips
    d = yumi.descriptor
    cut = full.T // 2
    lost = {}
    for side in SIDES:
        for key in (f"{side}_arm_pos", f"{side}_arm_quat"):
            a = getattr(full, key).copy()
            a[cut:] = np.nan
            lost[key] = a
    motion = full.replace(**lost)
    ik = IKRetargeter(yumi)
    ik.reset()
    raw = np.stack([ik.solve_frame(t, motion.fps) for t in frame_targets(motion, kinematics_of(yumi))])
    for side in SIDES:
        arm = [d.actuated_joints.index(j) for j in d.arm_joints(side)]
        hand = [d.actuated_joints.index(j) for j in d.hand_joints(side)]
        np.testing.assert_allclose(raw[cut:, arm], np.repeat(raw[cut - 1:cut, arm], full.T - cut, axis=0), atol=1e-12)
        assert np.ptp(raw[cut:, hand], axis=0).min() > 0.01

