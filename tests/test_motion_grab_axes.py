"""The GRAB-style MANO pickle reader and ``--axes`` (source axes) on the commands that read motion."""

import pickle
import re

import numpy as np
import pytest

from dextele.errors import InputError, MotionError
from dextele.motion import load_motion
from dextele.motion.axes import axes_text, parse_axes
from dextele.motion.readers import NOMINAL_WRIST, read_any, read_bvh, read_grab_pickle
from dextele.motion.synth import synthesize
from test_hardening_motion import Marker, assert_refused, run
from test_motion_readers import _write_bvh

#: MANO's 16 joints in its own order, then smplx's / manopth's tip order, by name
MANO_NAMES = ["wrist"] + [f"{f}{k}" for f in ("index", "middle", "pinky", "ring", "thumb") for k in (1, 2, 3)] + [
    f"{f}_tip" for f in ("thumb", "index", "middle", "ring", "pinky")]
#: DexTele's (MediaPipe / MANO-21) order, by the same names
DEXTELE_NAMES = ["wrist"] + [n for f in ("thumb", "index", "middle", "ring", "pinky")
                             for n in (f"{f}1", f"{f}2", f"{f}3", f"{f}_tip")]
#: GRAB's world: z up; the subject faces this yaw [rad] and stands at this place [m] in it
YAW, PLACE = 0.7, np.array([0.4, -1.1, 1.05])


def _world(points: np.ndarray) -> np.ndarray:
    c, s = np.cos(YAW), np.sin(YAW)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return points @ R.T + PLACE


def _mano16_and_tips(hand21: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A [T, 21, 3] hand in DexTele's order as MANO's 16 joints and the 5 tips, placed by name."""
    by_name = {n: hand21[:, i] for i, n in enumerate(DEXTELE_NAMES)}
    mano = np.stack([by_name[n] for n in MANO_NAMES], axis=1)
    return mano[:, :16], mano[:, 16:]


def _write(path, data, protocol=4):
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    return path


@pytest.fixture(scope="module")
def ref():
    return synthesize(1.5, 30, seed=5)


def test_mano_orders_by_name():
    assert len(set(MANO_NAMES)) == len(set(DEXTELE_NAMES)) == 21 and set(MANO_NAMES) == set(DEXTELE_NAMES)
    hand = np.arange(21 * 3, dtype=float).reshape(1, 21, 3)
    j16, tips = _mano16_and_tips(hand)
    assert j16[0, 13, 0] == hand[0, 1, 0] and tips[0, 0, 0] == hand[0, 4, 0]  # thumb1 -> 1, thumb tip -> 4


def test_grab_hands_only_mano21_and_16_plus_tips(tmp_path, ref):
    left, right = _world(ref.left_hand_pos), _world(ref.right_hand_pos)
    j16, tips = _mano16_and_tips(right)
    a = _write(tmp_path / "a.pkl", {"framerate": 120.0, "lhand": {"joints": left.astype(np.float32)},
                                    "rhand": {"joints": right, "params": {"global_orient": np.zeros((ref.T, 3)),
                                                                          "transl": np.zeros((ref.T, 3))}}})
    b = _write(tmp_path / "b.pkl", {"framerate": 120.0, "lhand": {"joints": left},
                                    "rhand": {"joints": j16, "tips": tips}})
    (ma,) = read_any(a).values()
    (mb,) = read_any(b).values()
    assert ma.meta["source"] == "grab" and ma.fps == 120.0 and "fps_assumed" not in ma.meta
    assert ma.meta["hands"] == {"left": "mano21", "right": "mano21"} and mb.meta["hands"]["right"] == "mano16+tips"
    assert ma.missing("left_arm").all() and ma.missing("right_arm").all()
    # identity axes: world offsets only; the two first wrists' midpoint lands on the nominal wrists' midpoint
    anchor = (left[0, 0] + right[0, 0]) / 2
    target = (NOMINAL_WRIST["left"] + NOMINAL_WRIST["right"]) / 2
    np.testing.assert_allclose(ma.left_hand_pos, left - anchor + target, atol=1e-5)  # float32 input
    np.testing.assert_allclose(ma.right_hand_pos, right - anchor + target, atol=1e-9)
    np.testing.assert_allclose(mb.right_hand_pos, ma.right_hand_pos, atol=1e-9)
    np.testing.assert_allclose(mb.right_hand_pos[:, 4] - mb.right_hand_pos[:, 0], tips[:, 0] - j16[:, 0], atol=1e-9)


def test_grab_one_hand_and_assumed_fps(tmp_path, ref):
    right = _world(ref.right_hand_pos)
    path = _write(tmp_path / "r.pkl", {"rhand": {"joints": right}})
    (m,) = read_any(path).values()
    assert m.fps == 120.0 and m.meta["fps_assumed"] == 120.0 and m.missing("left_hand").all()
    np.testing.assert_allclose(m.right_hand_pos, right - right[0, 0] + NOMINAL_WRIST["right"], atol=1e-9)
    (m,) = read_any(path, fps=60.0).values()
    assert m.fps == 60.0 and "fps_assumed" not in m.meta


def test_grab_with_body_rebuilds_the_torso_frame(tmp_path, ref):
    T = ref.T
    body = np.zeros((T, 55, 3))
    body[:, [16, 18, 20]] = _world(ref.left_arm_pos)
    body[:, [17, 19, 21]] = _world(ref.right_arm_pos)
    data = {"framerate": 30, "body": {"joints": body},
            "lhand": {"joints": _world(ref.left_hand_pos)}, "rhand": {"joints": _world(ref.right_hand_pos)}}
    m = read_grab_pickle(_write(tmp_path / "b.pkl", data))
    assert m.meta["body"] is True
    for side in ("left", "right"):
        np.testing.assert_allclose(m.arm_pos(side), ref.arm_pos(side), atol=1e-9)
        np.testing.assert_allclose(m.hand_pos(side), ref.hand_pos(side), atol=1e-9)
        np.testing.assert_allclose(m.arm_quat(side), ref.arm_quat(side), atol=1e-9)
    # the same clip stored y up (DexTele z = source y, x = source z, y = source x): --axes z,x,y reads it back
    M = parse_axes("z,x,y")
    y_up = {k: ({"joints": v["joints"] @ M} if isinstance(v, dict) else v) for k, v in data.items()}
    (my,) = read_any(_write(tmp_path / "y.pkl", y_up), axes="z,x,y").values()
    assert my.meta["axes"] == "z,x,y"
    for side in ("left", "right"):
        np.testing.assert_allclose(my.arm_pos(side), ref.arm_pos(side), atol=1e-9)
        np.testing.assert_allclose(my.hand_pos(side), ref.hand_pos(side), atol=1e-9)
    # without its hand an arm has no hand frame, so it is missing
    (m,) = read_any(_write(tmp_path / "n.pkl", {k: v for k, v in data.items() if k != "lhand"})).values()
    assert m.missing("left_arm").all() and m.missing("left_hand").all() and not m.missing("right_arm").any()


@pytest.mark.parametrize("data, expected", [
    ({"rhand": {"params": {"global_orient": np.zeros((4, 3)), "transl": np.zeros((4, 3))}}},
     r"rhand/joints: missing; expected an array of points \[m\] \(GRAB's own sequences hold MANO parameters only"),
    ({"rhand": {"joints": np.zeros((4, 20, 3))}}, r"rhand/joints: shape \[4, 20, 3\]; expected \[T, 21, 3\]"),
    ({"rhand": {"joints": np.zeros((4, 16, 3))}}, r"rhand/tips: missing; expected the 5 fingertips"),
    ({"rhand": {"joints": np.zeros((4, 16, 3)), "tips": np.zeros((3, 5, 3))}},
     r"rhand/tips: shape \[3, 5, 3\]; expected \[4, 5, 3\]"),
    ({"rhand": {"joints": np.zeros((4, 21, 3))}, "lhand": {"joints": np.zeros((5, 21, 3))}},
     r"frames: lhand/joints 5, rhand/joints 4; expected the same T >= 1"),
    ({"rhand": {"joints": np.full((4, 21, 3), 5e3)}}, r"rhand/joints: coordinate 5e\+03 m in frame 0"),
    ({"rhand": {"joints": np.zeros((4, 21, 3))}, "body": {"joints": np.zeros((4, 21, 3))}},
     r"body/joints: shape \[4, 21, 3\]; expected \[T, J >= 22, 3\]"),
    ({"rhand": [1, 2]}, r"rhand: a list; expected a dict with joints"),
    ({"rhand": {"joints": np.zeros((4, 21, 3))}, "framerate": "fast"}, r"framerate: got shape \[\] dtype <U4"),
])
def test_bad_grab_files(tmp_path, data, expected):
    path = _write(tmp_path / "g.pkl", data)
    with pytest.raises(MotionError, match=expected):
        read_any(path)
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)
    assert not (tmp_path / "x.npz").exists()


def test_hostile_grab_pickles_are_refused(tmp_path):
    marker = tmp_path / "marker"
    for i, (how, protocol) in enumerate([("system", 2), ("exec", 4), ("subprocess", 5)]):
        path = _write(tmp_path / f"evil{i}.pkl", {"rhand": {"joints": np.zeros((3, 21, 3)),
                                                            "tips": Marker(marker, how)}}, protocol)
        code, out = run("motion", "convert", path, "-o", tmp_path / "x.npz")
        assert_refused(code, out, path)
        assert "pickle: disallowed global" in out, out
    assert not marker.exists() and not (tmp_path / "x.npz").exists()


# --------------------------------------------------------------------------------------------------
# --axes
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, rows", [
    ("x,y,z", np.eye(3)), ("-z,x,-y", [[0, 0, -1], [1, 0, 0], [0, -1, 0]]), (" Z, +X ,Y", [[0, 0, 1], [1, 0, 0], [0, 1, 0]]),
    ("z,-x,y", [[0, 0, 1], [-1, 0, 0], [0, 1, 0]]),
])
def test_parse_axes(text, rows):
    R = parse_axes(text)
    np.testing.assert_array_equal(R, np.array(rows, dtype=float))
    assert parse_axes(axes_text(R)).tolist() == R.tolist()


@pytest.mark.parametrize("text", ["x,x,y", "x,y", "x,y,z,x", "x,y,w", "", "xyz", "--x,y,z", "x,-y,+-z"])
def test_bad_axes_are_one_line(text):
    with pytest.raises(InputError, match=rf"^--axes {re.escape(repr(text))}: not a signed permutation of x, y, z; "
                                         rf"expected three"):
        parse_axes(text)


def test_axes_on_hand_joints_equal_the_rotated_clip(tmp_path, ref):
    cam = parse_axes("-z,x,-y")  # the reader's default: a camera facing the person
    src = (ref.right_hand_pos - ref.right_hand_pos[:1, :1]) @ cam  # torso -> camera coordinates
    np.save(tmp_path / "cam.npy", src)
    (default,) = read_any(tmp_path / "cam.npy").values()
    for text in ("z,x,y", "x,-z,y", "y,z,x", "z,-x,y"):  # y up, z up (y toward the back), a cycle, left-handed
        M = parse_axes(text)
        np.save(tmp_path / "other.npy", src @ cam.T @ M)  # the same points in a source with those axes
        (m,) = read_any(tmp_path / "other.npy", axes=text).values()
        np.testing.assert_allclose(m.right_hand_pos, default.right_hand_pos, atol=1e-9)
        np.testing.assert_allclose(m.right_hand_pos - NOMINAL_WRIST["right"], (src @ cam.T @ M - src[0, 0] @ cam.T @ M)
                                   @ M.T, atol=1e-9)
        assert m.meta["axes"] == text and m.meta.get("source_handedness") == ("left" if text == "z,-x,y" else None)
    path = tmp_path / "d.pkl"  # DexYCB takes them too
    _write(path, {"world_hand_joints": src @ cam.T @ parse_axes("z,x,y")})
    (m,) = read_any(path, axes="z,x,y").values()
    np.testing.assert_allclose(m.right_hand_pos, default.right_hand_pos, atol=1e-9)


def test_axes_on_bvh_only_the_up_axis_counts(tmp_path):
    path = tmp_path / "t.bvh"
    _write_bvh(path)
    base = read_bvh(path)
    for text in ("z,x,y", "-x,z,y", "x,-z,y"):  # all three: the source's y is up
        (m,) = read_any(path, axes=text).values()
        np.testing.assert_allclose(m.left_arm_pos, base.left_arm_pos, atol=1e-9)
        np.testing.assert_allclose(m.left_arm_quat, base.left_arm_quat, atol=1e-9)
        np.testing.assert_allclose(m.right_arm_quat, base.right_arm_quat, atol=1e-9)
    (m,) = read_any(path, axes="x,y,z").values()  # z up: the arms, along y, are read as hanging / raised
    assert not np.allclose(m.left_arm_pos, base.left_arm_pos, atol=1e-3)


def test_axes_refused_where_they_do_not_apply(tmp_path, ref):
    from dextele.motion import save_motion

    save_motion(ref, tmp_path / "v1.npz")
    assert_refused(*run("motion", "info", tmp_path / "v1.npz", "--axes", "z,x,y"), tmp_path / "v1.npz")
    code, out = run("motion", "info", tmp_path / "v1.npz", "--axes", "z,x,y")
    assert "--axes z,x,y: a DexTele motion v1 file is already in DexTele's frame; expected no --axes" in out
    np.savez(tmp_path / "lm.npz", pose_world_landmarks=np.zeros((2, 33, 3)),
             left_hand_world_landmarks=np.zeros((2, 21, 3)), right_hand_world_landmarks=np.zeros((2, 21, 3)))
    code, out = run("motion", "convert", tmp_path / "lm.npz", "--axes", "z,x,y", "-o", tmp_path / "x.npz")
    assert_refused(code, out, tmp_path / "lm.npz")
    assert "the mediapipe reader builds its frame from the data and takes no source axes" in out


@pytest.mark.parametrize("command", [
    ["motion", "info", "{f}"], ["motion", "convert", "{f}", "-o", "{o}"], ["retarget", "{f}", "--robot", "yumi", "-o", "{o}"],
    ["eval", "--robot", "yumi", "--data", "{f}"], ["train", "--robot", "yumi", "--data", "{f}", "-o", "{o}"],
    ["batch", "{f}", "--robot", "yumi", "-o", "{d}"],
])
def test_every_reading_command_validates_axes(tmp_path, command, ref):
    np.save(tmp_path / "h.npy", ref.right_hand_pos)
    args = [a.format(f=tmp_path / "h.npy", o=tmp_path / "out.npz", d=tmp_path / "out") for a in command]
    code, out = run(*args, "--axes", "x,y,y")
    assert_refused(code, out, None)
    assert out.startswith("Error: --axes 'x,y,y': not a signed permutation of x, y, z; expected three source axes "
                          "for DexTele's x (forward), y (left), z (up)"), out
    assert not (tmp_path / "out.npz").exists() and not (tmp_path / "out").exists()


def test_convert_and_info_with_axes(tmp_path, ref):
    src = (ref.right_hand_pos - ref.right_hand_pos[:1, :1]) @ parse_axes("z,x,y")
    np.save(tmp_path / "h.npy", src)
    code, out = run("motion", "convert", tmp_path / "h.npy", "--axes", "z,x,y", "-o", tmp_path / "h.npz")
    assert code == 0, out
    m = load_motion(tmp_path / "h.npz")
    np.testing.assert_allclose(m.right_hand_pos - m.right_hand_pos[:1, :1], ref.right_hand_pos - ref.right_hand_pos[:1, :1],
                               atol=1e-9)
    code, out = run("motion", "info", tmp_path / "h.npy", "--axes", "z,x,y", "--json")
    assert code == 0 and '"frames": 45' in out, out


def test_batch_records_the_axes(tmp_path, ref):
    import json

    np.save(tmp_path / "h.npy", ref.slice(0, 20).right_hand_pos @ parse_axes("z,x,y"))
    code, out = run("batch", tmp_path / "h.npy", "--axes", "z,x,y", "--robot", "yumi", "--method", "ik", "--jobs", "1",
                    "--quiet", "-o", tmp_path / "out")
    assert code == 0, out
    (row,) = [json.loads(line) for line in (tmp_path / "out" / "manifest.jsonl").read_text().splitlines()]
    assert row["status"] == "ok" and row["axes"] == "z,x,y"
    code, out = run("batch", tmp_path / "h.npy", "--robot", "yumi", "--method", "ik", "--jobs", "1", "--quiet",
                    "-o", tmp_path / "out", "--json")
    assert code == 0 and json.loads(out)["reused"] == 0, out  # other axes, other key: redone


def _doc_table(heading: str) -> dict[str, list[str]]:
    """First-column backticked name -> the row's cells, of the first table under ``heading`` in formats.md."""
    from pathlib import Path

    lines = (Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("#") and heading in line)
    rows, table = {}, []
    for line in lines[start + 1:]:
        if line.startswith("|"):
            table.append([c.strip() for c in line.strip("|").split("|")])
        elif table:
            break
    for cells in table[2:]:  # after the header and the |---| line
        for name in re.findall(r"`([^`]+)`", cells[0]):
            rows[name] = cells
    return rows


def test_formats_doc_lists_every_reader_and_its_axes():
    from dextele.motion.readers import motion_readers

    readers = {n: r for n, r in motion_readers().items() if type(r).__module__ == "dextele.motion.readers"}
    assert set(_doc_table("Other human-motion sources")) == set(readers)
    axes = _doc_table("Source axes")
    assert set(axes) == set(readers)
    for name, reader in readers.items():
        documented = re.findall(r"`([^`]+)`", axes[name][1])
        assert documented == ([reader.source_axes] if reader.source_axes else []), (name, axes[name])


def test_formats_doc_lists_the_grab_keys():
    keys = set(_doc_table("GRAB-style MANO pickles"))
    assert keys == {"lhand", "rhand", "lhand.joints", "rhand.joints", "lhand.tips", "rhand.tips", "body.joints",
                    "framerate"}
