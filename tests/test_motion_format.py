"""DexTele motion v1: the Motion object, strict validation, file round trip."""

import json
from pathlib import Path

import numpy as np
import pytest

from dextele.errors import InputError, MotionError
from dextele.motion import PARTS, Motion, load_motion, save_motion
from dextele.motion.format import ARRAY_KEYS


def _arrays(T=4):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(T, 3, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return {
        "left_arm_pos": rng.normal(size=(T, 3, 3)), "right_arm_pos": rng.normal(size=(T, 3, 3)),
        "left_arm_quat": q, "right_arm_quat": q[::-1].copy(),
        "left_hand_pos": rng.normal(size=(T, 21, 3)), "right_hand_pos": rng.normal(size=(T, 21, 3)),
    }


def _write(path, **override):
    data = {"fps": np.float64(30.0), "meta": np.str_(json.dumps({"source": "test"}))} | _arrays() | override
    np.savez(path, **{k: v for k, v in data.items() if v is not None})
    return path


def test_round_trip_and_views(tmp_path):
    arr = _arrays(6)
    arr["right_hand_pos"][2] = np.nan
    m = Motion(fps=25.0, meta={"subject": "a"}, **arr)
    save_motion(m, tmp_path / "m.npz")
    back = load_motion(tmp_path / "m.npz")
    for key in ARRAY_KEYS:
        np.testing.assert_array_equal(getattr(back, key), getattr(m, key))
    assert back.fps == 25.0 and back.T == 6 and back.duration == pytest.approx(6 / 25)
    assert back.meta["subject"] == "a" and back.meta["format"] == "dextele-motion-v1"
    assert back.missing("right_hand").tolist() == [False, False, True, False, False, False]
    assert not back.missing("left_arm").any()
    assert set(PARTS) == {"left_arm", "right_arm", "left_hand", "right_hand"}
    s = back.slice(1, 4)
    assert s.T == 3 and s.missing("right_hand").tolist() == [False, True, False]
    np.testing.assert_array_equal(back.frame(-1).left_hand_pos[0], back.left_hand_pos[5])
    with pytest.raises(MotionError):
        back.slice(4, 4)


def test_missing_arm_frame_is_explicit():
    arr = _arrays()
    arr["left_arm_pos"][1] = np.nan
    arr["left_arm_quat"][1] = np.nan
    assert Motion(fps=30, **arr).missing("left_arm").tolist() == [False, True, False, False]


@pytest.mark.parametrize("override, message", [
    ({"fps": np.float64(0.0)}, "m.npz: fps: got 0.0; expected a finite number > 0"),
    ({"fps": np.float64(np.nan)}, "m.npz: fps: got nan; expected a finite number > 0"),
    ({"left_arm_pos": np.zeros((4, 3))}, "m.npz: left_arm_pos: shape [4, 3]; expected [T, 3, 3]"),
    ({"right_hand_pos": np.zeros((4, 16, 3))}, "m.npz: right_hand_pos: shape [4, 16, 3]; expected [T, 21, 3]"),
    ({"left_hand_pos": np.zeros((5, 21, 3))},
     "m.npz: left_hand_pos: 5 frames but left_arm_pos has 4; expected the same T in every array"),
    ({"left_arm_quat": np.tile([0.0, 0, 0, 2], (4, 3, 1))},
     "m.npz: left_arm_quat: quaternion in frame 0 has norm 2; expected unit quaternions (x, y, z, w), "
     "|norm - 1| <= 0.001"),
    ({"meta": np.str_("{nope")}, "m.npz: meta: not valid JSON"),
    ({"meta": np.str_("[1]")}, "m.npz: meta: a JSON list; expected a JSON object"),
    ({"meta": None}, "m.npz: meta: missing key; expected keys fps"),
])
def test_bad_files_are_refused_with_one_line(tmp_path, override, message):
    path = _write(tmp_path / "m.npz", **override)
    with pytest.raises(MotionError) as err:
        load_motion(path)
    text = str(err.value)
    assert text.startswith(str(path.parent / message.split(":")[0])) and "\n" not in text
    assert message.split(": ", 1)[1] in text
    assert isinstance(err.value, InputError)


def test_partial_nan_and_inf_are_refused(tmp_path):
    hand = _arrays()["left_hand_pos"]
    hand[2, 5, 1] = np.nan
    with pytest.raises(MotionError, match=r"left_hand_pos: frame 2 is partly NaN; expected finite values or a "
                                          r"whole frame of NaN"):
        load_motion(_write(tmp_path / "a.npz", left_hand_pos=hand))
    pos = _arrays()["right_arm_pos"]
    pos[3, 0, 0] = np.inf
    with pytest.raises(MotionError, match="right_arm_pos: infinite value in frame 3"):
        load_motion(_write(tmp_path / "b.npz", right_arm_pos=pos))


def test_parts_whose_points_coincide_are_refused(tmp_path):
    """A zero fill is no measurement: an arm with a segment, or a hand with a spread, under 1 mm is refused in
    one line (a missing part is a frame of NaN); just above it is accepted."""
    arm = _arrays()["left_arm_pos"]
    arm[1, 2] = arm[1, 1] + [0.0005, 0, 0]  # the wrist 0.5 mm from the elbow
    with pytest.raises(MotionError, match=r"a.npz: left_arm_pos: frame 1: its shorter segment \(shoulder-elbow, "
                                          r"elbow-wrist\) is 0.0005 m; expected at least 0.001 m"):
        load_motion(_write(tmp_path / "a.npz", left_arm_pos=arm))
    hand = _arrays()["right_hand_pos"]
    hand[3] = hand[3, :1]  # all 21 points at the wrist
    with pytest.raises(MotionError, match=r"b.npz: right_hand_pos: frame 3: its points' largest distance from "
                                          r"the wrist is 0 m; expected at least 0.001 m"):
        load_motion(_write(tmp_path / "b.npz", right_hand_pos=hand))
    hand[3, 1:] += 0.0011  # a tiny hand, but a hand
    hand[2] = np.nan  # and a missing frame is not checked
    load_motion(_write(tmp_path / "c.npz", right_hand_pos=hand))


def test_arm_pos_and_quat_missing_together(tmp_path):
    pos = _arrays()["left_arm_pos"]
    pos[0] = np.nan
    with pytest.raises(MotionError, match="left_arm_quat: frame 0 is present but left_arm_pos is not"):
        load_motion(_write(tmp_path / "a.npz", left_arm_pos=pos))


def test_unknown_key_and_unreadable_file(tmp_path):
    with pytest.raises(MotionError, match=r"a.npz: left_hand_poss: unknown key"):
        load_motion(_write(tmp_path / "a.npz", left_hand_poss=np.zeros(3)))
    bad = tmp_path / "b.npz"
    bad.write_text("not a zip")
    with pytest.raises(MotionError, match=r"b.npz: not a readable .npz"):
        load_motion(bad)
    with pytest.raises(MotionError, match=r"c.npz: no such file"):
        load_motion(tmp_path / "c.npz")


def test_in_memory_validation():
    arr = _arrays()
    arr["left_arm_quat"] = arr["left_arm_quat"] * 1.1
    with pytest.raises(MotionError, match=r"^Motion: left_arm_quat: quaternion in frame 0"):
        Motion(fps=30, **arr)
    with pytest.raises(MotionError, match=r"^Motion: meta: not JSON-serialisable"):
        Motion(fps=30, meta={"x": object()}, **_arrays())


def test_failed_save_leaves_nothing(tmp_path, monkeypatch):
    import dextele.io

    m = Motion(fps=30, **_arrays())

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError):
        save_motion(m, tmp_path / "out.npz")
    assert list(tmp_path.iterdir()) == []
    assert dextele.io  # the atomic writer is the project's


def test_bundled_sample_is_valid():
    import dextele

    path = Path(dextele.__file__).parent / "data" / "sample_motion.npz"
    m = load_motion(path)
    assert m.T >= 60 and m.fps == 30 and not any(m.missing(p).any() for p in PARTS)
    assert path.stat().st_size < 300_000
