"""The synthetic generator: deterministic, within human ranges, frames consistent with the points."""

import numpy as np
import pytest

from dextele.geometry import quat_angle, quat_to_matrix
from dextele.motion.normalise import normalise
from dextele.motion.skeleton import arm_quats, finger_angles
from dextele.motion.synth import ROM, Body, forward, hand_shape, synthesize


def test_deterministic_per_seed():
    a, b, c = synthesize(3, 30, seed=5), synthesize(3, 30, seed=5), synthesize(3, 30, seed=6)
    np.testing.assert_array_equal(a.right_hand_pos, b.right_hand_pos)
    assert a.meta == b.meta
    assert not np.allclose(a.right_hand_pos, c.right_hand_pos)
    assert a.T == 90 and a.fps == 30


def test_segment_lengths_follow_body_and_quats_match_points():
    m = synthesize(6, 30, seed=2, height=1.80)
    body = m.meta["body"]
    for side in ("left", "right"):
        arm = m.arm_pos(side)
        np.testing.assert_allclose(np.linalg.norm(arm[:, 1] - arm[:, 0], axis=-1), body["upper_arm"], atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(arm[:, 2] - arm[:, 1], axis=-1), body["forearm"], atol=1e-4)
        np.testing.assert_allclose(arm[:, 0], np.tile([0, (1 if side == "left" else -1) * body["shoulders"] / 2, 0],
                                                      (m.T, 1)), atol=1e-4)
        assert quat_angle(arm_quats(arm, m.hand_pos(side)), m.arm_quat(side)).max() < 1e-6
    assert body["upper_arm"] == pytest.approx(0.186 * 1.80, rel=0.15)


def test_rest_posture_frames_are_as_documented():
    body = Body(1.75)
    theta = np.zeros((1, 27))
    theta[0, 3] = np.pi / 2  # elbow bent 90 deg, forearm forward, thumb up
    for side, dorsal in (("left", -1.0), ("right", 1.0)):
        arm, quat, hand = forward(body, side, theta)
        R = quat_to_matrix(quat[0])
        np.testing.assert_allclose(R[0][:, 0], [0, 0, -1], atol=1e-9)  # upper arm hangs down
        np.testing.assert_allclose(R[0][:, 1], [0, -1, 0], atol=1e-9)  # elbow axis points right
        np.testing.assert_allclose(R[1][:, 0], [1, 0, 0], atol=1e-9)  # forearm forward
        np.testing.assert_allclose(R[2][:, 0], [1, 0, 0], atol=1e-9)  # fingers forward
        np.testing.assert_allclose(R[2][:, 1], [0, 0, 1], atol=1e-9)  # index side up (thumb up)
        # hand z: back of the hand for the right hand (pointing right, -y), the palm for the left
        np.testing.assert_allclose(R[2][:, 2], [0, -1, 0], atol=1e-9)
        palm_normal = np.cross(hand[0, 5] - hand[0, 0], hand[0, 17] - hand[0, 0])
        assert dorsal * np.sign(palm_normal @ R[2][:, 2]) != 0


def test_joint_ranges_and_coverage():
    m = synthesize(120, 30, seed=0)
    kinds = {g[s] for g in m.meta["timeline"] for s in ("left", "right")}
    assert {"reach", "wave", "point", "pinch", "power_grasp", "two_handed", "sign"} <= kinds
    ang = np.concatenate([np.degrees(a) for a in finger_angles(m.right_hand_pos).values()])
    assert ang.min() < 80 and ang.max() > 170  # fingers both curled and straight
    rel = m.right_arm_pos[:, 2] - m.right_arm_pos[:, 0]
    assert (np.ptp(rel, axis=0) > [0.35, 0.5, 0.7]).all()  # the wrist sweeps the workspace [m]
    assert rel[:, 2].max() > 0.2  # above the shoulder (waving, reaching up)
    for side in ("left", "right"):
        elbow_flex = np.arccos(np.clip(np.sum(np.diff(m.arm_pos(side), axis=1)[:, 0] *
                                              np.diff(m.arm_pos(side), axis=1)[:, 1], -1) /
                                       (np.linalg.norm(np.diff(m.arm_pos(side), axis=1), axis=-1).prod(-1)), -1, 1))
        assert elbow_flex.max() <= ROM[3, 1] + 1e-6


def test_smooth_motion():
    m = synthesize(10, 60, seed=3)
    speed = np.linalg.norm(np.diff(m.right_hand_pos, axis=0), axis=-1) * 60
    assert speed.max() < 8.0  # m/s; no teleporting joints


def test_pinch_brings_thumb_to_index():
    rng = np.random.default_rng(0)
    body = Body(1.75)
    theta = np.zeros((1, 27))
    theta[0, 3] = 1.0
    theta[0, 7:] = hand_shape("pinch", rng, body, "right")
    _, _, hand = forward(body, "right", theta)
    assert np.linalg.norm(hand[0, 4] - hand[0, 8]) < 0.025
    theta[0, 7:] = hand_shape("open", rng, body, "right")
    _, _, hand = forward(body, "right", theta)
    assert np.linalg.norm(hand[0, 4] - hand[0, 8]) > 0.05


def test_noise_and_dropout():
    clean = synthesize(4, 30, seed=1)
    noisy = synthesize(4, 30, seed=1, noise=0.01, dropout=0.05)
    ok = noisy.valid("right_hand")
    assert 0 < (~ok).sum() < noisy.T
    d = noisy.right_hand_pos[ok] - clean.right_hand_pos[ok]
    assert 0.005 < d.std() < 0.02
    assert not noisy.missing("right_arm").any()


def test_normalise_numpy_and_torch():
    import torch

    p = np.array([[[0.0, 0, 0], [2, 0, 0]], [[1.0, 1, 1], [1, 1, 1]]])
    pbar, c, s = normalise(p)
    np.testing.assert_allclose(c, [[1, 0, 0], [1, 1, 1]])
    np.testing.assert_allclose(s[0], 1.0)
    np.testing.assert_allclose(pbar[0], [[-1, 0, 0], [1, 0, 0]])
    assert np.isfinite(pbar[1]).all() and s[1] > 0  # coincident points: centred, not blown up
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 21, 3))
    a, ca, sa = normalise(x)
    t = torch.tensor(x, requires_grad=True)
    b, cb, sb = normalise(t)
    np.testing.assert_allclose(b.detach().numpy(), a, atol=1e-12)
    np.testing.assert_allclose(np.sqrt((a ** 2).sum(-1).mean(-1)), 1.0)
    b.sum().backward()
    assert t.grad is not None
