"""``dextele capture`` and ``dextele teleop``: option errors and missing inputs (no MediaPipe needed)."""

import importlib.util
import subprocess
import sys

import pytest

HAS_CV2 = importlib.util.find_spec("cv2") is not None
HAS_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None


def dextele(*args):
    return subprocess.run([sys.executable, "-m", "dextele.cli", *args], capture_output=True, text=True)


@pytest.mark.parametrize("args, message", [
    (["capture", "-o", "m.npz"], "Error: capture: give exactly one input: a VIDEO file or --camera N"),
    (["capture", "a.mp4", "--camera", "0", "-o", "m.npz"], "Error: capture: give exactly one input"),
    (["capture", "missing.mp4", "-o", "m.npz"], "Error: missing.mp4: video: no such file"),
    (["teleop", "--robot", "twoarm"], "Error: teleop: give exactly one input: --video FILE, --camera N, --motion FILE or --scripted"),
    (["teleop", "--robot", "twoarm", "--motion", "a.npz", "--camera", "0"], "Error: teleop: give exactly one input"),
    (["teleop", "--robot", "twoarm", "--motion", "a.npz", "--vlm", "catalog"],
     "Error: teleop: --vlm and --object need --grasp-policy NAME"),
    (["teleop", "--robot", "twoarm", "--motion", "a.npz", "--no-sim", "--video-out", "x.mp4"],
     "Error: teleop: --video-out renders the simulation; drop --no-sim"),
    (["teleop", "--robot", "twoarm", "--motion", "a.npz", "--capture-quality", "fast"],
     "Error: teleop: --capture-quality sets MediaPipe for --video/--camera; --motion has none"),
    (["teleop", "--robot", "twoarm", "--video", "a.mp4", "--realtime", "--capture-quality", "fast",
      "--split-mediapipe"],
     "Error: teleop: --split-mediapipe splits the in-process MediaPipe stages; it needs --capture-quality full"),
    (["capture", "a.mp4", "-o", "m.npz", "--capture-quality", "fast", "--split-mediapipe"],
     "Error: capture: --split-mediapipe splits the in-process MediaPipe stages; it needs --capture-quality full"),
])
def test_bad_options_exit_2_with_one_line(tmp_path, args, message):
    result = subprocess.run([sys.executable, "-m", "dextele.cli", *args], capture_output=True, text=True,
                            cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), result.stderr
    assert not (tmp_path / "m.npz").exists()


def test_teleop_missing_motion_file_names_it(tmp_path, twoarm_dir):
    result = dextele("teleop", "--robot", str(twoarm_dir), "--motion", str(tmp_path / "nope.npz"), "--no-sim")
    assert result.returncode == 2
    assert "nope.npz: no such file" in result.stderr


def test_capture_without_the_extra_names_it(tmp_path):
    """Without OpenCV (here: an installed one hidden by a module that refuses to import)."""
    import os

    blocker = tmp_path / "blocked"
    (blocker / "cv2").mkdir(parents=True)
    (blocker / "cv2" / "__init__.py").write_text("raise ImportError('hidden for this test')\n")
    video = tmp_path / "v.mp4"
    video.write_bytes(b"not really a video")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(blocker), *filter(None, [os.environ.get("PYTHONPATH")])]))
    result = subprocess.run([sys.executable, "-m", "dextele.cli", "capture", str(video), "-o", str(tmp_path / "m.npz")],
                            capture_output=True, text=True, env=env)
    assert result.returncode == 1
    assert "pip install 'dextele[capture]'" in result.stderr
    assert not (tmp_path / "m.npz").exists()


@pytest.mark.skipif(not HAS_CV2, reason="needs OpenCV (the 'capture' extra) to try decoding")
def test_capture_refuses_an_undecodable_file(tmp_path):
    video = tmp_path / "v.mp4"
    video.write_bytes(b"not really a video")
    result = dextele("capture", str(video), "-o", str(tmp_path / "m.npz"))
    assert result.returncode == 2
    assert "v.mp4: video:" in result.stderr
    assert not (tmp_path / "m.npz").exists()


def test_help_lists_both_commands():
    out = dextele("--help").stdout
    assert "capture" in out and "teleop" in out
    assert "--grasp-policy" in dextele("teleop", "--help").stdout
