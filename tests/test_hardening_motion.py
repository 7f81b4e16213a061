"""Hostile and broken motion files (issue 13): every case must end in exit status 2 with exactly one
``Error:`` line, never a traceback, and no code in a file may run.

Most cases go through ``dextele motion info`` (the motion v1 reader) or ``dextele motion convert`` (the
other layouts), which cost no retargeting; the pickle and coordinate cases also go through ``retarget``,
``eval`` and ``train``. A few run the real ``dextele`` executable, so that warnings printed by libraries
would count against the one line too.
"""

import contextlib
import io
import json
import os
import pickle
import re
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dextele.cli import main
from dextele.io import MAX_INPUT_BYTES, MAX_JSON_DEPTH
from dextele.motion import Motion, load_motion, save_motion
from dextele.motion.readers import read_any

FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
DEXTELE = str(Path(sys.executable).with_name("dextele"))


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------
def run(*args) -> tuple[int, str]:
    """``dextele ARGS`` in this process: (exit status, stdout + stderr)."""
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main([str(a) for a in args])
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue() + err.getvalue()


def assert_refused(code: int, output: str, path: Path | None) -> None:
    """Exit 2, one line ``Error: <path>: ...`` (``path`` None: any ``Error:`` line), no traceback, no numpy
    hint."""
    assert code == 2, output
    assert output.count("\n") == 1 and output.startswith(f"Error: {path}: " if path else "Error: "), output
    assert "Traceback" not in output and "allow_pickle" not in output, output


def refused_by_info(path: Path) -> None:
    assert_refused(*run("motion", "info", path), path)


def _arrays(T: int = 4) -> dict:
    rng = np.random.default_rng(0)
    quat = rng.normal(size=(T, 3, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    return {"left_arm_pos": rng.normal(size=(T, 3, 3)), "right_arm_pos": rng.normal(size=(T, 3, 3)),
            "left_arm_quat": quat, "right_arm_quat": quat.copy(),
            "left_hand_pos": rng.normal(size=(T, 21, 3)), "right_hand_pos": rng.normal(size=(T, 21, 3))}


def write_v1(path: Path, **override) -> Path:
    """A motion v1 .npz with some members replaced (``None`` drops one)."""
    data = {"fps": np.float64(30.0), "meta": np.str_("{}")} | _arrays() | override
    np.savez(path, **{k: v for k, v in data.items() if v is not None})
    return path


def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def npy_header(shape: tuple, dtype: str = "<f8", version: tuple = (1, 0)) -> bytes:
    """An .npy header alone (no data) claiming ``shape``."""
    buf = io.BytesIO()
    d = {"descr": dtype, "fortran_order": False, "shape": shape}
    if version == (1, 0):
        np.lib.format.write_array_header_1_0(buf, d)
    else:
        np.lib.format.write_array_header_2_0(buf, d)
    return buf.getvalue()


def write_zip(path: Path, members: dict, method: int = zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", method) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def valid_npz_bytes(tmp_path: Path) -> bytes:
    return write_v1(tmp_path / "valid.npz").read_bytes()


class Marker:
    """A pickle that, when loaded by plain ``pickle``, creates the file ``path``."""

    def __init__(self, path: Path, how: str):
        self.path, self.how = path, how

    def __reduce__(self):
        if self.how == "system":
            return os.system, (f"touch {self.path}",)
        if self.how == "exec":
            return exec, (f"open({str(self.path)!r}, 'w').close()",)
        return subprocess.call, (["touch", str(self.path)],)


def evil_pickles(tmp_path: Path) -> list[tuple[Path, Path]]:
    """``(pickle file, marker file)`` for several ways of running code, alone and inside real layouts."""
    cases = []
    hand = np.zeros((5, 21, 3))
    for i, how in enumerate(("system", "exec", "subprocess")):
        marker = tmp_path / f"marker{i}"
        layouts = [Marker(marker, how), {"world_hand_joints": hand, "x": Marker(marker, how)},
                   [hand[0], Marker(marker, how)]]
        for j, obj in enumerate(layouts):
            path = tmp_path / f"evil{i}{j}.pkl"
            path.write_bytes(pickle.dumps(obj, protocol=[2, 4, 5][j]))
            cases.append((path, marker))
    return cases


# --------------------------------------------------------------------------------------------------
# code execution
# --------------------------------------------------------------------------------------------------
def test_evil_pickles_are_refused_by_every_command(tmp_path):
    cases = evil_pickles(tmp_path)
    for path, marker in cases:
        code, out = run("motion", "convert", path, "-o", tmp_path / "x.npz")
        assert_refused(code, out, path)
        assert re.search(r"pickle: disallowed global (posix\.system|builtins\.exec|(subprocess|commands)\.call);",
                         out), out
    path, marker = cases[1]
    assert_refused(*run("retarget", path, "--robot", "yumi", "--method", "ik", "-o", tmp_path / "x.npz"), path)
    assert_refused(*run("eval", "--robot", "yumi", "--method", "ik", "--data", path), path)
    assert_refused(*run("train", "--robot", "yumi", "--data", path, "-o", tmp_path / "m.pt", "--quiet"), path)
    assert not any(m.exists() for _, m in cases)
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "m.pt").exists()


def test_evil_pickle_through_the_executable(tmp_path):
    path, marker = evil_pickles(tmp_path)[0]
    proc = subprocess.run([DEXTELE, "retarget", str(path), "--robot", "yumi", "-o", str(tmp_path / "x.npz")],
                          capture_output=True, text=True, timeout=120)
    assert_refused(proc.returncode, proc.stdout + proc.stderr, path)
    assert not marker.exists()


def test_pickle_bombs_are_refused(tmp_path):
    # numpy's own reconstructor asked for a 1e12-element array
    path = tmp_path / "alloc.pkl"
    shape = b"\x8a\x06" + (10**12).to_bytes(6, "little") + b"\x85"  # LONG1 1e12, TUPLE1
    path.write_bytes(b"\x80\x02cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\n" + shape + b"C\x01b\x87R.")
    code, out = run("motion", "convert", path, "-o", tmp_path / "x.npz")
    assert_refused(code, out, path)
    assert "_reconstruct((1000000000000,))" in out, out
    # "billion laughs": 2**40 hand frames by shared references, in a few hundred bytes
    frames = [np.zeros((21, 3))]
    for _ in range(40):
        frames = [frames, frames]
    path = tmp_path / "laughs.pkl"
    path.write_bytes(pickle.dumps(frames))
    assert len(path.read_bytes()) < 2000
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)
    # a list that contains itself
    loop = []
    loop.append(loop)
    path = tmp_path / "loop.pkl"
    path.write_bytes(pickle.dumps(loop))
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


def test_real_pickle_layouts_still_load(tmp_path):
    from dextele.motion.synth import synthesize

    rng = np.random.default_rng(1)
    joints = synthesize(1, 7, seed=1).right_hand_pos.astype(np.float32)
    dexycb = {"world_hand_joints": joints, "world_hand_vertices": rng.normal(size=(7, 778, 3)).astype(np.float32),
              "hand_mesh_faces": np.arange(30).reshape(10, 3), "object_poses": np.tile(np.eye(4), (7, 1, 1)),
              "contact_joint_indices": [1, 2, 3], "world2wrist": [np.eye(4)] * 2, "name": "s0"}
    for protocol in (2, 4, 5):
        (tmp_path / f"d{protocol}.pkl").write_bytes(pickle.dumps(dexycb, protocol=protocol))
        (tmp_path / f"h{protocol}.pkl").write_bytes(pickle.dumps(list(joints.astype(float)), protocol=protocol))
        (clip,) = read_any(tmp_path / f"d{protocol}.pkl").values()
        assert clip.meta["source"] == "dexycb" and clip.T == 7 and not clip.missing("right_hand").any()
        (hand,) = read_any(tmp_path / f"h{protocol}.pkl").values()
        np.testing.assert_allclose(hand.right_hand_pos, clip.right_hand_pos, atol=1e-6)
    code, out = run("motion", "convert", tmp_path / "d4.pkl", "-o", tmp_path / "d.npz")
    assert code == 0 and load_motion(tmp_path / "d.npz").T == 7, out


def test_pickle_is_unpickled_once(tmp_path, monkeypatch):
    import dextele.motion.readers as readers

    calls = []
    real = readers.load_data_pickle
    monkeypatch.setattr(readers, "load_data_pickle", lambda p: calls.append(p) or real(p))
    from dextele.motion.synth import synthesize

    (tmp_path / "h.pkl").write_bytes(pickle.dumps(synthesize(0.2, 30, seed=0).right_hand_pos))
    read_any(tmp_path / "h.pkl")
    assert len(calls) == 1


# --------------------------------------------------------------------------------------------------
# parser bombs
# --------------------------------------------------------------------------------------------------
def test_deep_meta_json_is_refused(tmp_path):
    for depth in (MAX_JSON_DEPTH + 1, 200_000):
        for opener, closer in (("[", "]"), ('{"a":', "}")):
            path = write_v1(tmp_path / f"deep{depth}.npz", meta=np.str_(opener * depth + closer * depth))
            code, out = run("motion", "info", path)
            assert_refused(code, out, path)
            assert "meta" in out and "nested" in out, out
    ok = write_v1(tmp_path / "ok.npz", meta=np.str_('{"a": ' + "[" * (MAX_JSON_DEPTH - 2) + '"[[[["'
                                                    + "]" * (MAX_JSON_DEPTH - 2) + "}"))
    assert run("motion", "info", ok)[0] == 0


@pytest.mark.parametrize("raw", [b"\x00\xd8\x00\x00", b"\x00\x00\x11\x00", b"\xff\xff\xff\xff"])
def test_meta_with_invalid_code_points(tmp_path, raw):
    refused_by_info(write_v1(tmp_path / "m.npz", meta=np.frombuffer(raw * 2, dtype="<U2").reshape(())))


def test_meta_as_utf8_bytes_reads(tmp_path):
    assert load_motion(write_v1(tmp_path / "m.npz", meta=np.bytes_('{"a": "\u00e9"}'.encode()))).meta == {"a": "é"}


def test_zip_bomb_is_refused_before_inflating(tmp_path, monkeypatch):
    monkeypatch.setenv("DEXTELE_MAX_INPUT_BYTES", str(1 << 20))
    path = write_zip(tmp_path / "bomb.npz", {"left_arm_pos.npy": npy_header((2 << 20, 1)) + bytes(16 << 20)},
                     zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 100_000
    code, out = run("motion", "info", path)
    assert_refused(code, out, path)
    assert "DEXTELE_MAX_INPUT_BYTES" in out, out


def test_declared_member_size_over_the_default_cap(tmp_path):
    path = write_zip(tmp_path / "claims.npz", {"left_arm_pos.npy": npy_bytes(np.zeros((2, 3, 3)))})
    raw = bytearray(path.read_bytes())
    central = raw.rindex(b"PK\x01\x02")
    raw[central + 24:central + 28] = struct.pack("<I", 0xFFFFFFF0)  # uncompressed size in the central directory
    path.write_bytes(bytes(raw))
    assert zipfile.ZipFile(path).infolist()[0].file_size > MAX_INPUT_BYTES
    refused_by_info(path)


@pytest.mark.parametrize("shape", [(10**10, 3, 3), (10**10, 10**10), (2**62, 2**62), (5, 3, 3)])
def test_npy_header_claiming_more_than_it_holds(tmp_path, shape):
    member = npy_header(shape) + bytes(64)
    refused_by_info(write_zip(tmp_path / "h.npz", {"left_arm_pos.npy": member}))
    (tmp_path / "h.npy").write_bytes(member)
    path = tmp_path / "h.npy"
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


# --------------------------------------------------------------------------------------------------
# broken files, generated
# --------------------------------------------------------------------------------------------------
def broken_npz_cases(tmp_path: Path) -> dict[str, bytes]:
    """Named byte strings, each a broken ``.npz``."""
    valid = valid_npz_bytes(tmp_path)
    good_member = npy_bytes(np.zeros((4, 3, 3)))
    cases = {
        "empty": b"",
        "text": b"hello, this is not an archive\n",
        "npy": npy_bytes(np.zeros((4, 3, 3))),
        "only zip magic": b"PK\x03\x04",
        "txt member": _zip_bytes(tmp_path, {"fps.txt": b"30"}),
        "dir member": _zip_bytes(tmp_path, {"sub/": b""}),
        "garbage member": _zip_bytes(tmp_path, {"left_arm_pos.npy": b"\x93NUMPY garbage"}),
        "npy version 9": _zip_bytes(tmp_path, {"left_arm_pos.npy": b"\x93NUMPY\x09\x00" + good_member[8:]}),
        "bad header dict": _zip_bytes(tmp_path, {"left_arm_pos.npy": good_member.replace(b"'descr'", b"'dexcr'")}),
        "bad descr": _zip_bytes(tmp_path, {"left_arm_pos.npy": good_member.replace(b"<f8", b"<q9")}),
        "object member": _zip_bytes(tmp_path, {"left_arm_pos.npy": _object_npy()}),
        "short data": _zip_bytes(tmp_path, {"left_arm_pos.npy": good_member[:-8]}),
        "truncated half": valid[: len(valid) // 2],
        "truncated tail": valid[:-10],
        "bad crc": _flip_crc(valid),
    }
    return cases


def _zip_bytes(tmp_path: Path, members: dict, method: int = zipfile.ZIP_STORED) -> bytes:
    return write_zip(tmp_path / "tmp.zip", members, method).read_bytes()


def _object_npy() -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.array([None, 1], dtype=object), allow_pickle=True)
    return buf.getvalue()


def _flip_crc(valid: bytes) -> bytes:
    raw = bytearray(valid)
    central = raw.index(b"PK\x01\x02")
    raw[central + 16] ^= 0xFF
    local = raw.index(b"PK\x03\x04")
    raw[local + 14] ^= 0xFF
    return bytes(raw)


def test_broken_npz_files(tmp_path):
    cases = broken_npz_cases(tmp_path)
    for name, data in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.npz"
        path.write_bytes(data)
        refused_by_info(path)
        assert_refused(*run("retarget", path, "--robot", "yumi", "-o", tmp_path / "x.npz"), path)
    assert len(cases) == 15


def test_zip_format_oddities(tmp_path):
    valid = valid_npz_bytes(tmp_path)
    local = valid.index(b"PK\x03\x04")
    central = valid.index(b"PK\x01\x02")
    for name, patches in {"encrypted": [(local + 6, 1), (central + 8, 1)],
                          "method 99": [(local + 8, 99), (central + 10, 99)]}.items():
        raw = bytearray(valid)
        for offset, value in patches:
            raw[offset] |= value
        path = tmp_path / f"{name.replace(' ', '_')}.npz"
        path.write_bytes(bytes(raw))
        refused_by_info(path)
    for method in (zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA):
        raw = bytearray(write_zip(tmp_path / "c.npz", {"left_arm_pos.npy": npy_bytes(np.zeros((40, 3, 3)))},
                                  method).read_bytes())
        raw[60:80] = bytes(20)  # corrupt the compressed stream
        path = tmp_path / f"corrupt{method}.npz"
        path.write_bytes(bytes(raw))
        refused_by_info(path)


@FUZZ
@given(data=st.binary(max_size=600))
def test_random_bytes(tmp_path, data):
    path = tmp_path / "random.npz"
    path.write_bytes(data)
    refused_by_info(path)


@FUZZ
@given(cut=st.floats(0.0, 0.999), flips=st.lists(st.tuples(st.floats(0, 0.999), st.integers(1, 255)),
                                                 max_size=4))
def test_truncated_and_flipped(tmp_path, cut, flips):
    raw = bytearray(valid_npz_bytes(tmp_path))
    for where, mask in flips:
        raw[int(where * len(raw))] ^= mask
    raw = raw[: max(1, int(cut * len(raw)))] if cut > 0 else raw
    path = tmp_path / "mutated.npz"
    path.write_bytes(bytes(raw))
    code, out = run("motion", "info", path)
    if code != 0:
        assert_refused(code, out, path)


def test_zip_version_this_reader_lacks_is_refused(tmp_path):
    """A directory entry naming a zip version above what Python's zipfile reads (one flipped byte, found by
    the fuzz test above) raises NotImplementedError inside zipfile: refused in one line like any bad zip."""
    raw = bytearray(valid_npz_bytes(tmp_path))
    entry = raw.find(b"PK\x01\x02")  # the first central-directory entry; its "version needed" at +6
    assert entry > 0
    raw[entry + 6] = 100  # version 10.0
    path = tmp_path / "version.npz"
    path.write_bytes(bytes(raw))
    code, out = run("motion", "info", path)
    assert_refused(code, out, path)
    assert "not a readable .npz" in out


KEYS = ["fps", "meta", "left_arm_pos", "right_arm_pos", "left_arm_quat", "right_arm_quat", "left_hand_pos",
        "right_hand_pos"]
DTYPES = ["<f8", ">f4", "<i8", "|b1", "<c16", "<U3", "|S4", "<m8[s]", "<M8[D]", "|V8", "<f2"]


@FUZZ
@given(key=st.sampled_from(KEYS), dtype=st.sampled_from(DTYPES),
       shape=st.lists(st.integers(0, 5), max_size=4).map(tuple))
def test_wrong_dtypes_and_shapes(tmp_path, key, dtype, shape):
    path = write_v1(tmp_path / "typed.npz", **{key: np.zeros(shape, dtype=dtype)})
    code, out = run("motion", "info", path)
    if code != 0:
        assert_refused(code, out, path)


def _from_bytes(raw: bytes, dtype: str, shape: tuple) -> np.ndarray:
    """An array of ``shape`` and ``dtype`` whose bytes are ``raw``, repeated or cut to fit."""
    dt = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dt.itemsize
    data = (raw or b"\0") * (nbytes // max(len(raw), 1) + 1)
    return np.frombuffer(data[:nbytes], dtype=dt).reshape(shape)


TAILS = {"fps": None, "meta": None, "left_arm_pos": (3, 3), "right_arm_pos": (3, 3), "left_arm_quat": (3, 4),
         "right_arm_quat": (3, 4), "left_hand_pos": (21, 3), "right_hand_pos": (21, 3),
         "pose_world_landmarks": (33, 3), "pose_world_visibility": (33,), "left_hand_world_landmarks": (21, 3),
         "right_hand_world_landmarks": (21, 3)}


def _shape(key: str, frames: int) -> tuple:
    return () if TAILS[key] is None else (frames, *TAILS[key])


@FUZZ
@given(key=st.sampled_from(KEYS), dtype=st.sampled_from(["<f8", "<f8", ">f4", "<i2", "<U4", "|S3"]),
       raw=st.binary(max_size=600), frames=st.just(4))
def test_random_member_contents(tmp_path, key, dtype, raw, frames):
    path = write_v1(tmp_path / "raw.npz", **{key: _from_bytes(raw, dtype, _shape(key, frames))})
    code, out = run("motion", "info", path)
    if code != 0:  # conditioning's own check of the clip it made names no file ("Motion: ...")
        assert_refused(code, out, None)


MP_KEYS = ["pose_world_landmarks", "pose_world_visibility", "left_hand_world_landmarks",
           "right_hand_world_landmarks", "fps"]


@FUZZ
@given(key=st.sampled_from(MP_KEYS), dtype=st.sampled_from(["<f8", "<f4", "<i4", "<U2", "|b1"]),
       raw=st.binary(max_size=600), frames=st.sampled_from([1, 6]))
def test_random_mediapipe_contents(tmp_path, key, dtype, raw, frames):
    path = tmp_path / "mp.npz"
    np.savez(path, **_mediapipe(T=frames, **{key: _from_bytes(raw, dtype, _shape(key, frames))}))
    code, out = run("motion", "convert", path, "-o", tmp_path / "x.npz")
    if code != 0:
        assert_refused(code, out, None)


@pytest.mark.parametrize("fps", [1e300, 1e5, 0.0, -1.0, -np.inf, np.inf, np.nan, 1e-300])
def test_absurd_fps(tmp_path, fps):
    refused_by_info(write_v1(tmp_path / "fps.npz", fps=np.float64(fps)))


@pytest.mark.parametrize("fps", [np.array([30.0, 30.0]), np.str_("30"), np.complex128(30), np.bool_(True)])
def test_fps_of_the_wrong_kind(tmp_path, fps):
    refused_by_info(write_v1(tmp_path / "fps.npz", fps=fps))


def test_absurd_coordinates_refused_by_every_path(tmp_path):
    big = write_v1(tmp_path / "big.npz", right_hand_pos=_arrays()["right_hand_pos"] * 1e200)
    refused_by_info(big)
    assert_refused(*run("retarget", big, "--robot", "yumi", "--method", "ik", "-o", tmp_path / "x.npz"), big)
    assert_refused(*run("eval", "--robot", "yumi", "--method", "ik", "--data", big), big)
    assert not (tmp_path / "x.npz").exists()
    for scale in (1e4, 1e200):
        path = tmp_path / f"h{scale:g}.npy"
        np.save(path, np.random.default_rng(0).normal(size=(4, 21, 3)) * scale)
        assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


def test_ik_solver_failure_is_one_line(tmp_path, monkeypatch):
    """A QP the solver cannot solve (placo raises) ends as one line, not a traceback."""
    pytest.importorskip("placo")
    import placo

    from dextele.errors import RetargetError
    from dextele.retarget.api import make_retargeter
    from dextele.robot import load_robot
    from dextele.motion.synth import synthesize

    rt = make_retargeter("ik", load_robot("yumi"))

    def infeasible(self, *args):
        raise RuntimeError("QP problem is infeasible")

    monkeypatch.setattr(placo.KinematicsSolver, "solve", infeasible)
    with pytest.raises(RetargetError, match=r"^ik: .*infeasible") as err:
        rt.retarget(synthesize(0.2, 30, seed=0))
    assert "\n" not in str(err.value)


# --------------------------------------------------------------------------------------------------
# MediaPipe-layout .npz and hand-joint files (motion convert)
# --------------------------------------------------------------------------------------------------
def _mediapipe(T=6, **override):
    rng = np.random.default_rng(2)
    d = {"pose_world_landmarks": rng.normal(scale=0.3, size=(T, 33, 3)),
         "pose_world_visibility": np.ones((T, 33)), "left_hand_world_landmarks": rng.normal(scale=0.05, size=(T, 21, 3)),
         "right_hand_world_landmarks": rng.normal(scale=0.05, size=(T, 21, 3)), "fps": np.float64(30)}
    return {k: v for k, v in (d | override).items() if v is not None}


MEDIAPIPE_BAD = {
    "visibility shape": {"pose_world_visibility": np.ones((6, 5))},
    "visibility frames": {"pose_world_visibility": np.ones((3, 33))},
    "fps array": {"fps": np.array([30.0, 31.0])},
    "fps text": {"fps": np.str_("fast")},
    "fps nan": {"fps": np.float64(np.nan)},
    "fps huge": {"fps": np.float64(1e300)},
    "pose text": {"pose_world_landmarks": np.full((6, 33, 3), "x")},
    "pose complex": {"pose_world_landmarks": np.zeros((6, 33, 3), complex)},
    "hand frames": {"left_hand_world_landmarks": np.zeros((4, 21, 3))},
    "no frames": {"pose_world_landmarks": np.zeros((0, 33, 3)), "pose_world_visibility": np.ones((0, 33)),
                  "left_hand_world_landmarks": np.zeros((0, 21, 3)),
                  "right_hand_world_landmarks": np.zeros((0, 21, 3))},
    "coordinates": {"pose_world_landmarks": np.full((6, 33, 3), 1e200)},
    "missing key": {"right_hand_world_landmarks": None},
}


@pytest.mark.parametrize("name", list(MEDIAPIPE_BAD))
def test_bad_mediapipe_files(tmp_path, name):
    path = tmp_path / "mp.npz"
    np.savez(path, **_mediapipe(**MEDIAPIPE_BAD[name]))
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


HAND_BAD = {
    "scalar": 3.0, "string": "hello", "dict without joints": {"a": 1}, "wrong shape": np.zeros((4, 16, 3)),
    "ragged list": [np.zeros((21, 3)), np.zeros((20, 3))], "list of strings": ["a", "b"],
    "nan only": np.full((3, 21, 3), np.nan), "joints not array": {"world_hand_joints": "x"},
    "empty list": [], "deep list": [[[[[[1.0]]]]]], "set": {1, 2}, "complex": np.zeros((3, 21, 3), complex),
}


@pytest.mark.parametrize("name", list(HAND_BAD))
def test_bad_hand_pickles(tmp_path, name):
    path = tmp_path / "h.pkl"
    path.write_bytes(pickle.dumps(HAND_BAD[name]))
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


@FUZZ
@given(data=st.binary(max_size=300))
def test_random_pickle_bytes(tmp_path, data):
    path = tmp_path / "random.pkl"
    path.write_bytes(b"\x80\x04" + data)
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


# --------------------------------------------------------------------------------------------------
# the real executable (library warnings would show up here)
# --------------------------------------------------------------------------------------------------
def test_one_line_from_the_executable(tmp_path):
    cases = [write_v1(tmp_path / "fps.npz", fps=np.float64(1e300)),
             write_v1(tmp_path / "deep.npz", meta=np.str_("[" * 200_000 + "]" * 200_000)),
             write_v1(tmp_path / "big.npz", left_arm_pos=_arrays()["left_arm_pos"] * 1e200)]
    (tmp_path / "text.npz").write_text("just text\n")
    cases.append(tmp_path / "text.npz")
    for path in cases:
        proc = subprocess.run([DEXTELE, "motion", "info", str(path)], capture_output=True, text=True, timeout=60)
        assert_refused(proc.returncode, proc.stdout + proc.stderr, path)
    # all points coincide: no measurement (a zero fill), refused in one line, no library warning
    flat = write_v1(tmp_path / "flat.npz", left_hand_pos=np.zeros((4, 21, 3)))
    proc = subprocess.run([DEXTELE, "motion", "info", str(flat)], capture_output=True, text=True, timeout=60)
    assert_refused(proc.returncode, proc.stdout + proc.stderr, flat)
    assert "left_hand_pos: frame 0: its points' largest distance from the wrist is 0 m" in proc.stderr


# --------------------------------------------------------------------------------------------------
# long inputs
# --------------------------------------------------------------------------------------------------
def test_long_clip_round_trip_is_bounded(tmp_path, monkeypatch):
    """A 20 000-frame clip reads back exactly; with a cap below its size it is refused, naming the cap."""
    T = 20_000
    arr = {k: np.repeat(v[:1], T, axis=0) for k, v in _arrays().items()}
    m = Motion(fps=30, meta={"note": "long"}, **arr)
    save_motion(m, tmp_path / "long.npz")
    back = load_motion(tmp_path / "long.npz")
    assert back.T == T and json.dumps(back.meta)
    np.testing.assert_array_equal(back.right_hand_pos, m.right_hand_pos)
    monkeypatch.setenv("DEXTELE_MAX_INPUT_BYTES", str(T * 21 * 3 * 8 - 1))
    code, out = run("motion", "info", tmp_path / "long.npz")
    assert_refused(code, out, tmp_path / "long.npz")
    assert "DEXTELE_MAX_INPUT_BYTES" in out


def test_progress_counts_every_frame(monkeypatch, twoarm_dir):
    """Offline ik and sag-gcn report each frame to the open progress bar (shown on a terminal only)."""
    pytest.importorskip("placo")
    import dextele.progress as progress
    from dextele.motion.synth import synthesize
    from dextele.retarget.api import make_retargeter
    from dextele.robot import load_robot

    class Counter:
        n = 0

        def update(self, frames):
            self.n += frames

    motion, robot = synthesize(0.2, 30, seed=1), load_robot(twoarm_dir)
    for method in ("ik", "sag-gcn"):
        counter = Counter()
        monkeypatch.setattr(progress, "_bars", [counter])
        make_retargeter(method, robot).retarget(motion)
        assert counter.n == motion.T, method
    progress.advance(5)  # no bar open: nothing happens


# --------------------------------------------------------------------------------------------------
# BVH and Sign HDF5
# --------------------------------------------------------------------------------------------------
BVH = """HIERARCHY
ROOT Hips
{{
  OFFSET 0 0 0
  CHANNELS 3 Xposition Yposition Zposition
  JOINT LeftShoulder
  {{
    OFFSET {off} 140 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT LeftElbow {{ OFFSET 30 0 0 CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT LeftWrist {{ OFFSET 25 0 0 CHANNELS 3 Zrotation Xrotation Yrotation End Site {{ OFFSET 5 0 0 }} }} }}
  }}
  JOINT RightShoulder
  {{
    OFFSET -20 140 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT RightElbow {{ OFFSET -30 0 0 CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT RightWrist {{ OFFSET -25 0 0 CHANNELS 3 Zrotation Xrotation Yrotation End Site {{ OFFSET -5 0 0 }} }} }}
  }}
}}
MOTION
Frames: 2
Frame Time: {dt}
{values}
"""


@pytest.mark.parametrize("off, dt, value", [(20, "0", "0"), (20, "nan", "0"), (20, "-0.1", "0"), (20, "1e-300", "0"),
                                            (20, "0.03", "nan"), (20, "0.03", "1e300"), ("1e300", "0.03", "0"),
                                            (20, "0.03", "x")])
def test_bad_bvh(tmp_path, off, dt, value):
    path = tmp_path / "m.bvh"
    path.write_text(BVH.format(off=off, dt=dt, values="\n".join([" ".join([value] * 21)] * 2)))
    assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


def test_good_bvh_still_reads(tmp_path):
    path = tmp_path / "m.bvh"
    path.write_text(BVH.format(off=20, dt="0.03", values="\n".join([" ".join(["0"] * 21)] * 2)))
    (clip,) = read_any(path).values()
    assert clip.T == 2 and clip.fps == pytest.approx(1 / 0.03)


def test_bad_sign_h5(tmp_path):
    h5py = pytest.importorskip("h5py")
    parts = [f"{s}_{p}_pos" for s in "lr" for p in ("up", "fr", "hd")]
    for name, change in {"text": ("l_up_pos", np.array([b"a"] * 4)), "frames": ("l_fr_pos", np.zeros((5, 3))),
                         "empty": (None, None), "units": ("r_hd_pos", np.full((4, 3), 1e200))}.items():
        path = tmp_path / f"{name}.h5"
        with h5py.File(path, "w") as f:
            g = f.create_group("word")
            for k in parts:
                g[k] = np.zeros((0 if name == "empty" else 4, 3))
            for s in "lr":
                g[f"{s}_glove_pos"] = np.zeros((0 if name == "empty" else 4, 16, 3))
            if change[0]:
                del g[change[0]]
                g[change[0]] = change[1]
        assert_refused(*run("motion", "convert", path, "-o", tmp_path / "x.npz"), path)


@pytest.mark.parametrize("option", [["--window", "0"], ["--batch", "0"], ["--lr", "nan"], ["--epochs", "0"],
                                    ["--window", "500"]])
def test_bad_training_settings(tmp_path, option):
    clip = write_v1(tmp_path / "c.npz")
    code, out = run("train", "--robot", "yumi", "--data", clip, "-o", tmp_path / "m.pt", "--quiet", *option)
    assert code == 2 and out.count("\n") == 1 and out.startswith("Error: "), out
    assert option[0] in out and not (tmp_path / "m.pt").exists()


def test_training_data_without_a_present_arm_or_hand_is_refused(tmp_path):
    """A clip with every part missing leaves only the collision term: it was trained on with "loss 0.00 ->
    0.00" and a checkpoint written. Now refused, naming the files, nothing written."""
    missing = {k: np.full_like(v, np.nan) for k, v in _arrays(12).items()}
    a, b = write_v1(tmp_path / "a.npz", **missing), write_v1(tmp_path / "b.npz", **missing)
    code, out = run("train", "--robot", "yumi", "--data", a, "--data", b, "-o", tmp_path / "m.pt", "--quiet",
                    "--window", "4", "--epochs", "1", "--steps-per-epoch", "1")
    assert_refused(code, out, f"{a},{b}")
    assert "no frame has a present arm or hand to train on" in out, out
    assert not (tmp_path / "m.pt").exists()


def test_deep_trajectory_metrics_are_refused(tmp_path):
    """Trajectory files embed JSON too (``metrics``); it goes through the same depth check."""
    from dextele.trajectory import Trajectory, TrajectoryError, load_trajectory

    path = tmp_path / "t.npz"
    Trajectory(robot="r", method="ik", fps=30.0, joint_names=["a"], q=np.zeros((2, 1)), metrics={}).save(path)
    data = dict(np.load(path))
    np.savez(path, **(data | {"metrics": np.str_("[" * 100_000 + "]" * 100_000)}))
    with pytest.raises(TrajectoryError, match=r"t.npz: metrics: JSON nested 100000 levels deep; expected at most"):
        load_trajectory(path)
