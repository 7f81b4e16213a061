"""A whole teleop session on a replayed motion (no MediaPipe): recording, metrics, grasp setup errors."""

import json

import numpy as np
import pytest

from dextele.grasp.robot_scene import RobotGraspError, grasp_hands
from dextele.capture.teleop import run_teleop
from dextele.motion import save_motion


class _Neutral:
    """A stand-in streaming retargeter: the robot's neutral pose with the shoulder joint following the wrist."""

    name = "stand-in"

    def __init__(self, robot):
        self.q0 = robot.neutral.copy()

    def reset(self):
        pass

    def step(self, frame):
        q = self.q0.copy()
        q[0] = np.clip(frame.left_arm_pos[0, 2, 2], -1.0, 1.0)
        return q


@pytest.fixture(scope="module")
def clip_file(tmp_path_factory):
    from dextele.motion.synth import synthesize

    path = tmp_path_factory.mktemp("teleop") / "clip.npz"
    save_motion(synthesize(seconds=0.4, fps=30.0, seed=5), path)
    return path


@pytest.mark.parametrize("pipelined", [True, False])
def test_replayed_session_is_recorded_with_metrics(tmp_path, clip_file, twoarm, twoarm_dir, pipelined):
    out = tmp_path / "session.npz"
    report = run_teleop(motion_path=clip_file, robot=str(twoarm_dir), retargeter=_Neutral(twoarm), sim=False,
                        output=str(out), pipelined=pipelined, loops=2)
    assert report["method"] == "stand-in" and report["robot"] == "twoarm"
    timings = report["timings"]
    assert timings["frames"] == 24 and set(timings["stages_ms"]) == {"replay", "retarget"}
    assert "mpjpe" in report["metrics"]
    with np.load(out) as f:
        assert f["q"].shape == (24, len(twoarm.descriptor.actuated_joints))
        np.testing.assert_array_equal(f["frame_index"], np.arange(24))
        assert json.loads(str(f["metrics"]))["mpjpe"] == pytest.approx(report["metrics"]["mpjpe"])
        assert json.loads(str(f["session"]))["input"] == str(clip_file)


def test_grasp_needs_a_hand_model(twoarm):
    with pytest.raises(RobotGraspError, match=r"twoarm/robot.yaml: hand_model: missing; the grasp tools need a robot "
                                              r"whose robot.yaml declares its hands and a hand_model"):
        grasp_hands(twoarm)


def test_session_cli_json_breakdown(tmp_path, clip_file, twoarm_dir):
    """The CLI end to end needs a registered retargeting method; skip where none is registered yet."""
    from click.testing import CliRunner

    from dextele.capture.commands import teleop_cmd
    from dextele.plugins import get_registry

    methods = get_registry().names("retarget_method")
    if "ik" not in methods:
        pytest.skip(f"no 'ik' retarget method registered (have {methods})")
    result = CliRunner().invoke(teleop_cmd, ["--motion", str(clip_file), "--robot", str(twoarm_dir), "--method", "ik",
                                             "--no-sim", "--json", "-o", str(tmp_path / "s.npz")])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["timings"]["frames"] == 12 and "retarget" in report["timings"]["stages_ms"]
