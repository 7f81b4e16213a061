"""Long commands show progress on a terminal's stderr (not in pipes, not with --quiet), and MediaPipe's native
log lines stay off stderr unless --verbose."""

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios

import numpy as np
import pytest


def run_on_terminal(args, cwd, timeout=300) -> tuple[str, str, int]:
    """Run ``python -m dextele.cli ARGS`` with stderr on a pseudo-terminal (100x40) and stdout on a pipe;
    returns (stdout, what the terminal received, exit status)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 100, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "dextele.cli", *map(str, args)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    received = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        received += chunk
    stdout = proc.stdout.read().decode()
    proc.wait(timeout=timeout)
    os.close(master)
    return stdout, received.decode(errors="replace"), proc.returncode


@pytest.fixture(scope="module")
def short_trajectory(tmp_path_factory, twoarm):
    folder = tmp_path_factory.mktemp("progress")
    np.savez(folder / "t.npz", robot=np.str_("twoarm"), method=np.str_("ik"), fps=np.float64(10.0),
             joint_names=np.array(twoarm.descriptor.actuated_joints), q=np.tile(twoarm.neutral, (5, 1)),
             metrics=np.str_("{}"))
    return folder / "t.npz"


def test_render_shows_progress_on_a_terminal_only(short_trajectory, twoarm_dir, tmp_path):
    pytest.importorskip("mujoco")
    args = ["render", short_trajectory, "--robot-path", twoarm_dir, "-o", tmp_path / "v.gif", "--size", "64x48"]
    stdout, terminal, code = run_on_terminal(args, tmp_path)
    assert code == 0, terminal
    assert "render:" in terminal and "/5 [" in terminal and "frame/s" in terminal
    assert stdout.startswith("wrote ") and "render:" not in stdout  # bars never on stdout
    piped = subprocess.run([sys.executable, "-m", "dextele.cli", *map(str, args)], capture_output=True, text=True,
                           cwd=tmp_path)
    assert piped.returncode == 0 and piped.stderr == ""  # no terminal: no bar


def test_demo_shows_its_steps_and_each_method(tmp_path):
    stdout, terminal, code = run_on_terminal(["demo", "--methods", "ik", "--no-render", "--no-grasp", "-o", tmp_path],
                                             tmp_path)
    assert code == 0, terminal
    assert "demo:" in terminal and "step/s" in terminal and "retarget ik" in terminal  # the step bar
    assert "eval ik sample_motion:" in terminal and "/150 [" in terminal             # the method's frames
    assert "MPJPE" in stdout and "demo:" not in stdout


def test_train_shows_progress_on_a_terminal_only(twoarm_dir, tmp_path):
    """train drew its bar into pipes too (its own tqdm, off only with --quiet); now the shared policy."""
    args = ["train", "--robot-path", twoarm_dir, "--synth-seconds", "5", "--epochs", "1", "--steps-per-epoch", "2",
            "--hidden", "8", "--latent", "4", "--batch", "2", "--window", "4", "-o", tmp_path / "m.pt"]
    stdout, terminal, code = run_on_terminal(args, tmp_path)
    assert code == 0, terminal
    assert "train sag-gcn twoarm:" in terminal and "/2 [" in terminal and "train sag-gcn" not in stdout
    piped = subprocess.run([sys.executable, "-m", "dextele.cli", *map(str, args)], capture_output=True, text=True,
                           cwd=tmp_path)
    assert piped.returncode == 0 and piped.stderr == "", piped.stderr  # no terminal: no bar
    stdout, terminal, code = run_on_terminal([*args, "--quiet"], tmp_path)
    assert code == 0 and "train sag-gcn twoarm:" not in terminal, terminal


def test_quiet_turns_bars_off(short_trajectory, twoarm_dir, tmp_path):
    from click.testing import CliRunner

    from dextele import progress
    from dextele.cli import cli

    args = ["render", str(short_trajectory), "--robot-path", str(twoarm_dir), "-o", str(tmp_path / "v.gif"),
            "--size", "64x48"]
    try:
        assert CliRunner().invoke(cli, [*args, "--quiet"]).exit_code == 0
        bar = progress._new_bar(3, "x", "frame")
        bar.close()
        assert bar.disable is True  # off even on a terminal
        assert CliRunner().invoke(cli, args).exit_code == 0
        assert progress._quiet is False  # each command sets it again: no --quiet, bars back on terminals
    finally:
        progress.set_quiet(False)


def test_stage_bar_is_not_advanced_by_frames(monkeypatch):
    import io

    from tqdm import tqdm

    from dextele import progress

    monkeypatch.setattr(progress, "_new_bar", lambda total, desc, unit: tqdm(total=total, desc=desc, file=io.StringIO()))

    with progress.stages(["a", "b"], "x") as step:
        step.start("a")
        progress.advance(7)  # no frame bar open: nothing counts, least of all the step bar
        assert step._bar.n == 0
        with progress.progress_bar(10, "inner") as bar:
            progress.advance(3)
            assert bar.n == 3 and step._bar.n == 0
        step.start("b")
        assert step._bar.n == 1


def test_native_log_filter_drops_mediapipe_lines_only(capfd):
    from dextele.capture.native_logs import native_log_filter

    noise = [b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n",
             b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\n",
             b"W0000 00:00:1797365202.120946   16945 inference_feedback_manager.cc:114] Feedback manager ...\n",
             b"I0000 00:00:1797365202.120946   16945 gl_context.cc:357] GL version: 3.2\n"]
    kept = [b"E0000 00:00:1797365202.1   16945 calculator_graph.cc:12] a real error\n", b"Error: bad input\n",
            b"\rcapture:  50%|#####     | 5/10\r"]
    with native_log_filter(True):
        for line in (noise[0], kept[0], noise[1], kept[1], noise[2], noise[3]):
            os.write(2, line)
        os.write(2, kept[2][:7])  # a bar redraw arriving in two pieces
        os.write(2, kept[2][7:])
    err = capfd.readouterr().err.encode()
    assert err == kept[0] + kept[1] + kept[2]
    with native_log_filter(False):
        os.write(2, noise[0])
    assert capfd.readouterr().err.encode() == noise[0]


def _blank_video(path, frames=6):
    cv2 = pytest.importorskip("cv2")
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 20.0, (160, 120))
    for i in range(frames):
        writer.write(np.full((120, 160, 3), 40 + i, np.uint8))
    writer.release()


def test_capture_stderr_has_no_mediapipe_log_lines(tmp_path):
    pytest.importorskip("mediapipe")
    from dextele.capture.native_logs import NATIVE_NOISE

    _blank_video(tmp_path / "blank.mp4")

    def capture(*extra):
        out = subprocess.run([sys.executable, "-m", "dextele.cli", "capture", str(tmp_path / "blank.mp4"),
                              "-o", str(tmp_path / "m.npz"), *extra], capture_output=True, text=True, cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        return [line for line in out.stderr.splitlines() if NATIVE_NOISE.match(line.encode())]

    assert capture() == []
    assert capture("--verbose")  # MediaPipe does print them: the filter is what keeps them off
