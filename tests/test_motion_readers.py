"""Readers: each on a small file the test writes in that layout, plus the real samples when present."""

from pathlib import Path

import numpy as np
import pytest

from dextele.errors import MotionError
from dextele.motion.readers import (motion_from_hand_joints, read_any, read_bvh, read_mediapipe, read_sign_h5)
from dextele.geometry import quat_angle, quat_to_matrix, rot_z
from dextele.motion.synth import synthesize

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FINGER_SLOTS = {"index": (5, 6, 8), "middle": (9, 10, 12), "ring": (13, 14, 16), "pinky": (17, 18, 20)}


def test_sign_h5_round_trip(tmp_path):
    h5py = pytest.importorskip("h5py")
    ref = synthesize(2, 30, seed=4)
    yaw = 0.3
    R = rot_z(np.array(yaw))
    offset = np.array([10.0, -5.0, 120.0])  # cm
    path = tmp_path / "sign.h5"
    with h5py.File(path, "w") as f:
        for word in ("hello", "thanks"):
            g = f.create_group(word)
            for side in ("left", "right"):
                s = side[0]
                src = ref.arm_pos(side) @ R.T * 100 + offset
                R_src_hand = R @ quat_to_matrix(ref.arm_quat(side)[:, 2])
                for k, part in enumerate(("up", "fr", "hd")):
                    g[f"{s}_{part}_pos"] = src[:, k]
                    g[f"{s}_{part}_quat"] = _quat(R_src_hand) if part == "hd" else np.tile([0.0, 0, 0, 1], (ref.T, 1))
                local = np.einsum("tji,tpj->tpi", R_src_hand, (ref.hand_pos(side) - ref.hand_pos(side)[:, :1]) @ R.T)
                fingers = [local[:, list(FINGER_SLOTS[f])] for f in ("pinky", "ring", "middle", "index")]
                g[f"{s}_glove_pos"] = np.concatenate(fingers + [local[:, 1:5]], axis=1) * 100
                g[f"{s}_glove_angle"] = np.zeros((ref.T, 14))
    clips = read_sign_h5(path)
    assert list(clips) == ["hello", "thanks"]
    m = clips["hello"]
    assert m.T == ref.T and m.meta["word"] == "hello"
    for side in ("left", "right"):
        np.testing.assert_allclose(m.arm_pos(side), ref.arm_pos(side), atol=1e-9)
        keep = [i for i in range(21) if i not in (7, 11, 15, 19)]  # DIPs are inferred
        np.testing.assert_allclose(m.hand_pos(side)[:, keep], ref.hand_pos(side)[:, keep], atol=1e-9)
        assert quat_angle(m.arm_quat(side), ref.arm_quat(side)).max() < 1e-6
        dip_err = np.linalg.norm(m.hand_pos(side)[:, 7] - ref.hand_pos(side)[:, 7], axis=-1)
        assert dip_err.max() < 0.012


def _quat(R):
    from dextele.geometry import matrix_to_quat

    return matrix_to_quat(R)


def test_sign_h5_bad_layout(tmp_path):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as f:
        f.create_group("word")["l_up_pos"] = np.zeros((3, 3))
    with pytest.raises(MotionError, match=r"bad.h5: word/l_fr_pos: missing dataset"):
        read_sign_h5(path)


TORSO_TO_MP = np.array([[0.0, 1, 0], [0, 0, -1], [-1, 0, 0]])  # rows: MediaPipe x right, y down, z away


def _write_mediapipe(path, ref, gaps):
    T = ref.T
    pose = np.zeros((T, 33, 3))
    hips = np.array([0.0, 0.0, -0.5])
    for side, (s, e, w) in (("left", (11, 13, 15)), ("right", (12, 14, 16))):
        pose[:, [s, e, w]] = ref.arm_pos(side)
        hand = ref.hand_pos(side)
        pose[:, [17 if side == "left" else 18, 19 if side == "left" else 20, 21 if side == "left" else 22]] = \
            hand[:, [17, 5, 2]]
    pose[:, 23] = hips + [0, 0.1, 0]
    pose[:, 24] = hips - [0, 0.1, 0]
    pose = (pose - hips) @ TORSO_TO_MP.T
    data = {"pose_world_landmarks": pose, "pose_world_visibility": np.ones((T, 33)), "fps": np.float32(30)}
    for side in ("left", "right"):
        h = ref.hand_pos(side) @ TORSO_TO_MP.T
        h = h - h.mean(axis=1, keepdims=True)  # hand-centred
        for a, b in gaps.get(side, []):
            h[a:b] = np.nan
        data[f"{side}_hand_world_landmarks"] = h
    np.savez(path, **data)


def test_mediapipe_reader(tmp_path):
    ref = synthesize(3, 30, seed=8)
    path = tmp_path / "lm.npz"
    _write_mediapipe(path, ref, {"right": [(10, 13), (40, 70)]})
    m = read_mediapipe(path, max_gap=5)
    for side in ("left", "right"):
        np.testing.assert_allclose(m.arm_pos(side), ref.arm_pos(side), atol=1e-9)
    np.testing.assert_allclose(m.left_hand_pos, ref.left_hand_pos, atol=1e-9)
    assert quat_angle(m.left_arm_quat, ref.left_arm_quat).max() < 1e-6
    miss = m.missing("right_hand")
    assert not miss[10:13].any()  # short gap interpolated
    assert miss[40:70].all() and miss.sum() == 30  # long gap flagged missing
    # hand orientation in the long gap comes from the pose's hand points: close to the true hand frame
    assert np.degrees(quat_angle(m.right_arm_quat[40:70, 2], ref.right_arm_quat[40:70, 2])).max() < 20
    np.testing.assert_allclose(m.right_hand_pos[11], ref.right_hand_pos[11], atol=0.02)


def _write_bvh(path):
    joints = """HIERARCHY
ROOT Hips
{
 OFFSET 0 0 0
 CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
 JOINT Chest
 {
  OFFSET 0 40 0
  CHANNELS 3 Zrotation Xrotation Yrotation
  JOINT LeftShoulder
  {
   OFFSET 20 0 0
   CHANNELS 3 Zrotation Xrotation Yrotation
   JOINT LeftElbow
   {
    OFFSET 30 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT LeftWrist
    {
     OFFSET 25 0 0
     CHANNELS 3 Zrotation Xrotation Yrotation
     End Site
     {
      OFFSET 18 0 0
     }
    }
   }
  }
  JOINT RightShoulder
  {
   OFFSET -20 0 0
   CHANNELS 3 Zrotation Xrotation Yrotation
   JOINT RightElbow
   {
    OFFSET -30 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT RightWrist
    {
     OFFSET -25 0 0
     CHANNELS 3 Zrotation Xrotation Yrotation
     End Site
     {
      OFFSET -18 0 0
     }
    }
   }
  }
 }
}
MOTION
Frames: 2
Frame Time: 0.01
"""
    zero = ["0"] * (6 + 3 * 7)
    down = list(zero)
    down[6 + 3 * 1] = "-90"  # LeftShoulder Zrotation: the left arm hangs down
    path.write_text(joints + " ".join(zero) + "\n" + " ".join(down) + "\n")


def test_bvh_reader(tmp_path):
    path = tmp_path / "t.bvh"
    _write_bvh(path)
    m = read_bvh(path)
    assert m.T == 2 and m.fps == pytest.approx(100) and m.missing("left_hand").all()
    np.testing.assert_allclose(m.left_arm_pos[0], [[0, 0.2, 0], [0, 0.5, 0], [0, 0.75, 0]], atol=1e-9)
    np.testing.assert_allclose(m.right_arm_pos[0], [[0, -0.2, 0], [0, -0.5, 0], [0, -0.75, 0]], atol=1e-9)
    np.testing.assert_allclose(m.left_arm_pos[1], [[0, 0.2, 0], [0, 0.2, -0.3], [0, 0.2, -0.55]], atol=1e-9)
    R = quat_to_matrix(m.left_arm_quat[0, 2])  # T-pose, palm down: fingers left, index forward, z palmar
    np.testing.assert_allclose(R, np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]]).T, atol=1e-9)
    R = quat_to_matrix(m.right_arm_quat[0, 2])  # fingers right, index forward, z dorsal (up)
    np.testing.assert_allclose(R, np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]).T, atol=1e-9)
    R = quat_to_matrix(m.left_arm_quat[1, 2])  # hanging: fingers down
    np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-9)


def _mirror(name: str) -> str:
    """The right arm's name of a left arm joint (``Left`` -> ``Right``, a trailing ``_l`` -> ``_r``)."""
    return name[:-2] + "_r" if name.endswith("_l") else name.replace("Left", "Right")


def _chain_bvh(path, arm: list, prefix: str = "", root: tuple = (0,) * 6):
    """A one-frame BVH: a chest 40 cm above the hips and two arm chains mirrored in x, ``[(left name, length
    along x [cm] or an offset [x, y, z]), ...]`` (:func:`_mirror` names the right one); the root's channels
    ``root`` (x, y, z position, then z, x, y rotation [deg]), every other channel 0 (the rest pose)."""
    lines, depth = ["HIERARCHY", "ROOT Hips", "{", " OFFSET 0 0 0",
                    " CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
                    " JOINT Chest", " {", "  OFFSET 0 40 0", "  CHANNELS 3 Zrotation Xrotation Yrotation"], 2
    for sign in (1, -1):
        for name, offset in arm:
            x, y, z = (offset, 0, 0) if np.isscalar(offset) else offset
            pad = " " * depth
            lines += [f"{pad}JOINT {prefix}{name if sign > 0 else _mirror(name)}", pad + "{",
                      f"{pad} OFFSET {sign * x} {y} {z}", f"{pad} CHANNELS 3 Zrotation Xrotation Yrotation"]
            depth += 1
        pad = " " * depth
        lines += [pad + "End Site", pad + "{", f"{pad} OFFSET {sign * 18} 0 0", pad + "}"]
        for _ in arm:
            depth -= 1
            lines.append(" " * depth + "}")
    lines += [" }", "}", "MOTION", "Frames: 1", "Frame Time: 0.01"]
    values = [str(v) for v in root] + ["0"] * (3 * (1 + 2 * len(arm)))
    path.write_text("\n".join(lines) + "\n" + " ".join(values) + "\n")


@pytest.mark.parametrize("arm, prefix, names", [
    # Mixamo: LeftShoulder is the clavicle above LeftArm; a twist joint between shoulder and elbow
    ([("LeftShoulder", 8), ("LeftArm", 12), ("LeftArmRoll", 15), ("LeftForeArm", 15), ("LeftHand", 25)],
     "mixamorig:", ["LeftArm", "LeftForeArm", "LeftHand"]),
    # Xsens MVN: LeftShoulder (clavicle), LeftUpperArm, LeftForeArm, LeftHand
    ([("LeftShoulder", 8), ("LeftUpperArm", 12), ("LeftForeArm", 30), ("LeftHand", 25)], "",
     ["LeftUpperArm", "LeftForeArm", "LeftHand"]),
    # a collar above a joint named LeftShoulder: that one is the shoulder
    ([("LeftCollar", 8), ("LeftShoulder", 12), ("LeftElbow", 30), ("LeftWrist", 25)], "",
     ["LeftShoulder", "LeftElbow", "LeftWrist"]),
    # Unreal style: the side at the end, lower case
    ([("clavicle_l", 8), ("upperarm_l", 12), ("lowerarm_l", 30), ("hand_l", 25)], "",
     ["upperarm_l", "lowerarm_l", "hand_l"]),
])
def test_bvh_shoulder_is_the_joint_above_the_elbow(tmp_path, arm, prefix, names):
    path = tmp_path / "arm.bvh"
    _chain_bvh(path, arm, prefix)
    m = read_bvh(path)
    assert m.meta["joints"]["left"] == [prefix + n for n in names]
    assert m.meta["joints"]["right"] == [prefix + _mirror(n) for n in names]
    reach = dict(zip([n for n, _ in arm], np.cumsum([length for _, length in arm]) / 100))  # from the chest [m]
    # torso frame: origin at the shoulders' midpoint, y towards the left shoulder; a T-pose arm lies along y
    np.testing.assert_allclose(m.left_arm_pos[0], [[0, reach[n], 0] for n in names], atol=1e-9)
    np.testing.assert_allclose(m.right_arm_pos[0], -m.left_arm_pos[0], atol=1e-9)


def test_bvh_hand_frame_from_the_rest_pose(tmp_path):
    path = tmp_path / "arm.bvh"
    t_pose = [("LeftArm", 12), ("LeftForeArm", 30), ("LeftHand", 25)]
    _chain_bvh(path, t_pose)
    R_t = quat_to_matrix(read_bvh(path).left_arm_quat[0, 2])
    np.testing.assert_allclose(R_t, np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]]).T, atol=1e-9)  # palm down
    # the person turned 90 degrees about the up axis: the same hand frame in the torso frame
    _chain_bvh(path, t_pose, root=(0, 0, 0, 0, 0, 90))
    np.testing.assert_allclose(quat_to_matrix(read_bvh(path).left_arm_quat[0, 2]), R_t, atol=1e-9)
    # an A-pose rest (the arms 45 degrees down), at rest: the fingers continue the forearm, down and out, and
    # the palm faces the body and down
    c = np.sqrt(0.5)
    _chain_bvh(path, [("LeftArm", 12), ("LeftForeArm", [30 * c, -30 * c, 0]), ("LeftHand", [25 * c, -25 * c, 0])])
    m = read_bvh(path)
    R = quat_to_matrix(m.left_arm_quat[0, 2])
    forearm = m.left_arm_pos[0, 2] - m.left_arm_pos[0, 1]
    np.testing.assert_allclose(R[:, 0], forearm / np.linalg.norm(forearm), atol=1e-9)
    np.testing.assert_allclose(R[:, 0], [0, c, -c], atol=1e-9)  # torso frame: y left, z up
    np.testing.assert_allclose(R[:, 2], [0, -c, -c], atol=1e-9)  # palmar: towards the body and down
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-9)  # the index side forward, as in the T-pose


def test_bvh_arm_joint_errors(tmp_path):
    path = tmp_path / "a.bvh"
    _chain_bvh(path, [("LeftArm", 12), ("LeftKnee", 30), ("LeftHand", 25)])
    with pytest.raises(MotionError, match=r"a.bvh: left elbow joint: none of leftelbow, leftforearm, .*joints: Hips"):
        read_bvh(path)
    # a wrist name exists, but not below the elbow
    _chain_bvh(path, [("LeftHand", 12), ("LeftForeArm", 30), ("LeftFinger", 25)])
    with pytest.raises(MotionError, match=r"a.bvh: left shoulder joint: none of .* above LeftForeArm"):
        read_bvh(path)
    _chain_bvh(path, [("LeftArm", 12), ("LeftForeArm", 30), ("LeftFinger", 25)])
    with pytest.raises(MotionError, match=r"a.bvh: left wrist joint: none of leftwrist, lefthand, .* below LeftForeArm"):
        read_bvh(path)


def test_readers_make_a_zero_filled_frame_missing(tmp_path):
    """Trackers write zeros for "not detected": such a frame (points that coincide) is missing, like a NaN
    frame, not a hand folded into one point (the format refuses that)."""
    ref = synthesize(1, 30, seed=2)
    cam = (ref.right_hand_pos - ref.right_hand_pos[:1, :1]) @ TORSO_TO_MP.T
    cam[5] = 0.0
    cam[9] = cam[9, :1]  # all points at the wrist
    m = motion_from_hand_joints(cam, 30, "right")
    nan = cam.copy()
    nan[[5, 9]] = np.nan
    expected = motion_from_hand_joints(nan, 30, "right")
    np.testing.assert_array_equal(m.right_hand_pos, expected.right_hand_pos)
    assert m.meta["conditioning"] == expected.meta["conditioning"]


def test_hand_joints_and_dispatch(tmp_path):
    ref = synthesize(1, 30, seed=2)
    cam = (ref.right_hand_pos - ref.right_hand_pos[:1, :1]) @ TORSO_TO_MP.T
    m = motion_from_hand_joints(cam, 30, "right")
    assert m.missing("right_arm").all() and not m.missing("right_hand").any() and m.missing("left_hand").all()
    np.testing.assert_allclose(m.right_hand_pos - m.right_hand_pos[:1, :1], ref.right_hand_pos - ref.right_hand_pos[:1, :1],
                               atol=1e-9)
    np.save(tmp_path / "h.npy", cam)
    assert list(read_any(tmp_path / "h.npy")) == ["h"]
    with pytest.raises(MotionError, match=r"x.txt: cannot tell the layout from the extension '.txt'"):
        (tmp_path / "x.txt").write_text("")
        read_any(tmp_path / "x.txt")
    with pytest.raises(MotionError, match=r"joints: shape \[30, 16, 3\]; expected \[T, 21, 3\]"):
        motion_from_hand_joints(np.zeros((30, 16, 3)), 30)


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared real-motion samples not present")
def test_real_samples_read():
    m = read_mediapipe(SHARED / "landmarks" / "slp_test_video.npz")
    assert m.T == 58 and not m.missing("right_arm").all()
    assert 0.35 < np.nanmedian(np.linalg.norm(np.diff(m.right_arm_pos, axis=1), axis=-1).sum(-1)) < 0.7
    b = read_bvh(SHARED / "keypoints" / "xsens_Walk-001.bvh")
    assert b.T == 2370 and b.fps == pytest.approx(240, rel=1e-3)
    assert (b.left_arm_pos[:, 2, 2] < -0.3).all()  # walking: wrists below the shoulders
    d = read_any(SHARED / "keypoints" / "pyroki_dexycb_motion.pkl")
    (clip,) = d.values()
    assert clip.T == 74 and not clip.missing("right_hand").any()
