"""Input conditioning: flip repair, keypoint outliers, gap filling, One-Euro, the streaming conditioner."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dextele.motion.conditioning import (ConditioningParams, OneEuroParams, StreamingConditioner, condition_motion,
                                         fill_gaps, hand_angular_rate, mirror_hand)
from dextele.geometry import rotation_angle
from dextele.motion.readers import CAMERA_TO_TORSO, motion_from_hand_joints
from dextele.motion.skeleton import hand_frames
from dextele.motion.synth import synthesize

FPS = 30.0
LIMIT = ConditioningParams().max_hand_rate
VIEW = np.array([1.0, 0.0, 0.0])


def _flippable(motion, side="right"):
    """Frames (not in the first 5) where the depth mirror turns the hand frame by more than 2x the limit."""
    h = motion.hand_pos(side)
    angle = rotation_angle(hand_frames(h), hand_frames(mirror_hand(h, VIEW)))
    frames = np.flatnonzero(angle * motion.fps > 2 * LIMIT)
    return frames[frames >= 5]


def _inject_flips(motion, frames, side="right"):
    h = motion.hand_pos(side).copy()
    h[frames] = mirror_hand(h[frames], VIEW)
    return motion.replace(**{f"{side}_hand_pos": h})


def _assert_same(a, b):
    for key, value in a.arrays().items():
        np.testing.assert_array_equal(value, b.arrays()[key], err_msg=key)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_clean_synthetic_clips_are_unchanged(seed):
    m = synthesize(8, FPS, seed=seed)
    c = condition_motion(m)
    assert all(n == 0 for per_side in c.meta["conditioning"]["counts"].values() for n in per_side.values())
    _assert_same(m, c)


def test_injected_flips_are_found_exactly_and_repaired():
    m = synthesize(10, FPS, seed=3)
    flips = np.random.default_rng(0).choice(_flippable(m), 10, replace=False)
    flips = np.sort(np.concatenate([flips, [flips[0] + 1, flips[0] + 2]]))  # a run of three too
    flips = np.unique(flips[np.isin(flips, _flippable(m))])
    bad = _inject_flips(m, flips)
    assert np.nanmax(hand_angular_rate(hand_frames(bad.right_hand_pos), FPS)) > 2 * LIMIT
    c = condition_motion(bad)
    record = c.meta["conditioning"]
    assert set(record["frames"]["hand_flip"]["right"]) == set(flips.tolist())
    assert record["counts"]["hand_flip"] == {"left": 0, "right": len(flips)}
    assert record["counts"]["hand_jump"] == {"left": 0, "right": 0}
    assert np.nanmax(hand_angular_rate(hand_frames(c.right_hand_pos), FPS)) < LIMIT
    np.testing.assert_allclose(c.right_hand_pos, m.right_hand_pos, atol=1e-12)  # the points, not only the frame
    np.testing.assert_allclose(c.right_arm_quat, m.right_arm_quat, atol=1e-9)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), data=st.data())
def test_any_set_of_flips_is_found_exactly(seed, data):
    m = synthesize(3, FPS, seed=seed)
    candidates = _flippable(m).tolist()
    flips = sorted(data.draw(st.sets(st.sampled_from(candidates), max_size=6))) if candidates else []
    c = condition_motion(_inject_flips(m, flips))
    assert c.meta["conditioning"]["frames"]["hand_flip"]["right"] == flips
    assert np.nanmax(hand_angular_rate(hand_frames(c.right_hand_pos), FPS)) < LIMIT


def test_conditioning_is_idempotent():
    m = _inject_flips(synthesize(6, FPS, seed=1), _flippable(synthesize(6, FPS, seed=1))[:3])
    once = condition_motion(m)
    assert condition_motion(once) is once  # meta says it was done: skipped
    again = condition_motion(once, force=True)
    assert all(n == 0 for r in ("hand_flip", "hand_jump", "keypoint_outlier")
               for n in again.meta["conditioning"]["counts"][r].values())
    _assert_same(once, again)


def test_reader_repairs_a_depth_flip_in_camera_axes():
    m = synthesize(4, FPS, seed=2)
    cam = (m.right_hand_pos - m.right_hand_pos[:, :1]) @ CAMERA_TO_TORSO  # torso -> camera axes (x right, y down, z away)
    clean = motion_from_hand_joints(cam, FPS)
    depth_angle = rotation_angle(hand_frames(cam), hand_frames(cam * [1, 1, -1]))
    flips = [t for t in np.flatnonzero(depth_angle * FPS > 2 * LIMIT) if t >= 5][:4]
    cam[flips, :, 2] *= -1  # MediaPipe's depth ambiguity: the depth of every point negated
    m_read = motion_from_hand_joints(cam, FPS)
    assert m_read.meta["conditioning"]["frames"]["hand_flip"]["right"] == flips
    np.testing.assert_allclose(m_read.right_hand_pos, clean.right_hand_pos, atol=1e-9)


def test_a_hand_jump_without_a_consistent_mirror_is_interpolated():
    m = synthesize(4, FPS, seed=4)
    h = m.right_hand_pos.copy()
    t = 50
    wrist = h[t, :1]
    R = hand_frames(h[t:t + 1])[0]
    turn = R @ np.diag([-1.0, -1.0, 1.0]) @ R.T  # 180 deg about the palm normal: no mirror undoes it
    h[t] = wrist + (h[t] - wrist) @ turn.T
    c = condition_motion(m.replace(right_hand_pos=h))
    assert c.meta["conditioning"]["frames"]["hand_jump"]["right"] == [t]
    assert c.meta["conditioning"]["frames"]["hand_flip"]["right"] == []
    np.testing.assert_allclose(c.right_hand_pos[t], (m.right_hand_pos[t - 1] + m.right_hand_pos[t + 1]) / 2,
                               atol=1e-12)
    assert np.nanmax(hand_angular_rate(hand_frames(c.right_hand_pos), FPS)) < LIMIT


def test_injected_keypoint_outliers_are_found_and_replaced():
    m = synthesize(4, FPS, seed=6)
    rng = np.random.default_rng(1)
    injected = {(20, 8), (33, 12), (47, 2), (60, 19), (71, 10)}  # tips, a thumb MCP, PIP/DIP
    h = m.left_hand_pos.copy()
    for t, k in injected:
        d = rng.normal(size=3)
        h[t, k] += 0.15 * d / np.linalg.norm(d)
    arm = m.left_arm_pos.copy()
    arm[90, 1] += [0.0, 0.0, 0.25]  # the elbow
    c = condition_motion(m.replace(left_hand_pos=h, left_arm_pos=arm))
    record = c.meta["conditioning"]
    assert set(record["frames"]["keypoint_outlier"]["left"]) == {t for t, _ in injected} | {90}
    assert record["counts"]["hand_flip"]["left"] == record["counts"]["hand_jump"]["left"] == 0
    changed = {tuple(x) for x in np.argwhere((c.left_hand_pos != h).any(-1))}
    assert changed == injected  # only the injected points were touched
    for t, k in injected:  # ... and replaced by the interpolation of their neighbours in time
        np.testing.assert_allclose(c.left_hand_pos[t, k], (h[t - 1, k] + h[t + 1, k]) / 2)
        assert np.linalg.norm(c.left_hand_pos[t, k] - m.left_hand_pos[t, k]) < 0.01
    assert np.linalg.norm(c.left_arm_pos[90, 1] - m.left_arm_pos[90, 1]) < 0.01
    np.testing.assert_array_equal(c.left_arm_pos[90, [0, 2]], m.left_arm_pos[90, [0, 2]])


def test_fill_gaps_fills_short_runs_only():
    x = np.arange(12, dtype=float)[:, None] * [1.0, 2.0]
    x[[0, 3, 4, 8, 9, 10]] = np.nan
    out = fill_gaps(x, 2)
    np.testing.assert_allclose(out[3:5], [[3, 6], [4, 8]])
    assert np.isnan(out[[0, 8, 9, 10]]).all() and np.isfinite(out[[1, 2, 5, 6, 7, 11]]).all()


def test_short_hand_gaps_are_filled_and_counted():
    m = synthesize(4, FPS, seed=7)
    h = m.right_hand_pos.copy()
    h[20:23] = np.nan  # 3 frames: filled
    h[60:70] = np.nan  # 10 frames: stays missing
    c = condition_motion(m.replace(right_hand_pos=h))
    assert c.meta["conditioning"]["frames"]["gap_filled"]["right"] == [20, 21, 22]
    assert c.missing("right_hand")[60:70].all() and not c.missing("right_hand")[20:23].any()
    np.testing.assert_allclose(c.right_hand_pos[20:23], m.right_hand_pos[20:23], atol=0.01)


def test_one_euro_for_files_is_optional_and_recorded():
    m = synthesize(3, FPS, seed=1, noise=0.008)
    filtered = condition_motion(m, one_euro=OneEuroParams())
    assert filtered.meta["conditioning"]["one_euro"] == {"min_cutoff": 1.0, "beta": 40.0, "d_cutoff": 1.0}
    assert condition_motion(m).meta["conditioning"]["one_euro"] is None
    clean = synthesize(3, FPS, seed=1)
    err = lambda x: np.nanstd(x.right_hand_pos[30:] - clean.right_hand_pos[30:])  # noqa: E731
    assert err(filtered) < 0.8 * err(m)


def test_one_euro_defaults_constant_ramp_and_jitter():
    still = np.full((60, 4, 3), 0.3)
    np.testing.assert_allclose(OneEuroParams().make().filter_sequence(still, FPS), still, atol=1e-15)
    t = np.arange(60) / FPS
    for speed in (0.1, 0.5, 1.0):  # [m/s]
        ramp = (speed * t)[:, None]
        lag_frames = (ramp[-1, 0] - OneEuroParams().make().filter_sequence(ramp, FPS)[-1, 0]) / (speed / FPS)
        assert 0 < lag_frames < 3.0 and (speed < 0.5 or lag_frames < 1.0)
    rng = np.random.default_rng(0)
    noisy = 0.3 + rng.normal(0, 0.003, (90, 21, 3))
    out = OneEuroParams().make().filter_sequence(noisy, FPS)
    assert np.std(out[30:] - 0.3) < 0.5 * np.std(noisy[30:] - 0.3)


def _stream(motion, conditioner):
    frames = [conditioner.step(motion.frame(t)) for t in range(motion.T)]
    return {k: np.concatenate([f.arrays()[k] for f in frames]) for k in motion.arrays()}


def test_streaming_finds_what_offline_finds_and_passes_clean_frames_unchanged():
    m = synthesize(6, FPS, seed=3)
    flips = _flippable(m)[::15][:6]
    bad = _inject_flips(m, flips)
    conditioner = StreamingConditioner(FPS, one_euro=None)
    out = _stream(bad, conditioner)
    assert conditioner.counts["hand_flip"] == {"left": 0, "right": len(flips)}
    offline = condition_motion(bad)
    for key, value in out.items():
        np.testing.assert_allclose(value, offline.arrays()[key], atol=1e-9, err_msg=key)
    clean = _stream(m, StreamingConditioner(FPS, one_euro=None))
    for key, value in m.arrays().items():
        np.testing.assert_array_equal(clean[key], value)


def test_streaming_outliers_are_held_on_their_bone():
    m = synthesize(3, FPS, seed=6)
    h = m.left_hand_pos.copy()
    h[40, 8] += [0.0, 0.0, 0.2]
    conditioner = StreamingConditioner(FPS, one_euro=None)
    out = _stream(m.replace(left_hand_pos=h), conditioner)
    assert conditioner.counts["keypoint_outlier"]["left"] == 1
    expected = m.left_hand_pos[40, 7] + (m.left_hand_pos[39, 8] - m.left_hand_pos[39, 7])
    np.testing.assert_allclose(out["left_hand_pos"][40, 8], expected)


@settings(max_examples=6, deadline=None)
@given(cut=st.integers(10, 80), seed=st.integers(0, 1000))
def test_streaming_is_causal(cut, seed):
    m = synthesize(3, FPS, seed=seed)
    flips = _flippable(m)
    a = _inject_flips(m, flips[flips > cut][:3])
    rng = np.random.default_rng(seed)
    later = {k: v.copy() for k, v in a.arrays().items()}
    for key in ("left_hand_pos", "right_hand_pos", "left_arm_pos", "right_arm_pos"):
        later[key][cut + 1:] += rng.normal(0, 0.2, later[key][cut + 1:].shape)  # the future: anything
    b = m.replace(**{k: v for k, v in later.items() if not k.endswith("quat")})
    out_a = _stream(a, StreamingConditioner(FPS))
    out_b = _stream(b, StreamingConditioner(FPS))
    for key in out_a:
        np.testing.assert_array_equal(out_a[key][:cut + 1], out_b[key][:cut + 1], err_msg=key)


def test_motion_info_reports_repairs(tmp_path):
    from click.testing import CliRunner

    from dextele.cli import cli
    from dextele.motion import save_motion

    m = synthesize(4, FPS, seed=3)
    path = tmp_path / "flipped.npz"
    save_motion(condition_motion(_inject_flips(m, _flippable(m)[:2])), path)
    out = CliRunner().invoke(cli, ["motion", "info", str(path)], catch_exceptions=False).output
    assert "repaired frames: hand flip 0 left / 2 right, hand jump 0 left / 0 right" in out and "None" not in out
    save_motion(m.replace(left_hand_pos=np.full_like(m.left_hand_pos, np.nan)), path)
    out = CliRunner().invoke(cli, ["motion", "info", str(path)], catch_exceptions=False).output
    assert "not conditioned; conditioning would repair: hand flip 0 left / 0 right" in out
    assert "left: arm 0." in out and "hand missing" in out and "None" not in out


def test_live_capture_conditions_with_the_one_euro_filter_by_default():
    from dextele.capture.teleop import LandmarksToMotionStage

    assert LandmarksToMotionStage(30.0, (640, 480), "camera 0").conditioner.one_euro == OneEuroParams()
    assert LandmarksToMotionStage(30.0, (640, 480), "camera 0", one_euro=None).conditioner.one_euro is None


def test_filled_arm_gap_without_an_orientation_stays_missing():
    """A 5-frame gap (max_gap) in arm and hand, then a hand frame turned 120 deg (rejected as a jump): the arm
    points fill across the gap, the hand frame cannot (6 frames), so those arm frames stay missing instead of
    giving positions without orientations (which the motion format refuses: `capture` failed on a real video)."""
    from dextele.motion import Motion

    m = synthesize(2.0, 30.0, seed=3)
    a = {k: v.copy() for k, v in m.arrays().items()}
    for key in ("left_arm_pos", "left_arm_quat", "left_hand_pos"):
        a[key][20:25] = np.nan
    hand = a["left_hand_pos"]
    wrist, x = hand[25, 0], (hand[25, 9] - hand[25, 0]) / np.linalg.norm(hand[25, 9] - hand[25, 0])
    K = np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
    turn = np.eye(3) + np.sin(np.radians(120)) * K + (1 - np.cos(np.radians(120))) * K @ K
    hand[25] = wrist + (hand[25] - wrist) @ turn.T
    out = condition_motion(Motion(fps=m.fps, meta={"source": "test"}, **a))  # raised MotionError before
    pos_ok = np.isfinite(out.left_arm_pos).all(axis=(1, 2))
    assert np.array_equal(pos_ok, np.isfinite(out.left_arm_quat).all(axis=(1, 2)))
    assert not pos_ok[20:25].any() and pos_ok[:20].all() and pos_ok[26:].all()
    assert out.meta["conditioning"]["counts"]["gap_filled"]["left"] == 0  # nothing claimed as filled there
