"""``teleop --scripted`` with a grasp policy: both of the robot's own hands reach, grasp, lift and put down their
objects in one MuJoCo scene, and the session tells each hand's outcome (held, slipped, damaged, placed) in its
text output, its --json and the session file."""

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One scripted session on yumi with the paper's policy, recorded to a file."""
    from dextele.capture.teleop import run_teleop

    out = tmp_path_factory.mktemp("verdict") / "scripted.npz"
    return run_teleop(scripted=True, robot="yumi", grasp_policy="mpc-rf", output=str(out))


def test_both_hands_hold_their_objects(session):
    from dextele.grasp.hand_control import LIFT_MIN_M
    from dextele.grasp.trial import TrialConfig

    hands = session["grasp"]["hands"]
    assert set(hands) == {"left", "right"}
    for side, v in hands.items():
        assert v["engaged"] and v["first_contact_frame"] > 0
        assert v["slip_limit_mm"] == TrialConfig().slip_mm
        assert v["lift_m"] >= LIFT_MIN_M                      # the arm lifted the hand ...
        assert v["held"] == (v["lifted"] and v["slip_mm"] < v["slip_limit_mm"])
        assert v["damaged"] == (v["peak_true_force_g"] > v["damage_force_g"])
        assert v["success"] == (v["held"] and not v["damaged"])
        assert v["verdict"] == "held" and v["success"], (side, v)
        # the force-controlled policy stays near the VLM's target
        assert v["peak_true_force_g"] < 1.5 * v["target_force_g"]
        assert v["released"] and v["placed"] is not None


def test_session_file_keeps_both_hands(session):
    with np.load(session["output"]) as f:
        saved = json.loads(str(f["session"]))
        assert saved["grasp"]["hands"]["left"]["verdict"] == session["grasp"]["hands"]["left"]["verdict"]
        q, measured, force = f["q"], f["q_measured"], f["hand_force"]
    assert force.shape == (len(q), 2, 6)
    # the arms are position servos: the measured joints follow the command closely once it has settled
    from dextele.robot import load_robot

    robot = load_robot("yumi")
    names = robot.descriptor.actuated_joints
    arms = [names.index(j) for side in ("left", "right") for j in robot.descriptor.arm_joints(side)]
    assert np.abs(measured[-1] - q[-1])[arms].max() < 0.02
    # the grasp force shows on both hands while they hold
    assert force[:, :, :5].max(axis=(0, 2)).min() > 100.0


def test_text_output_has_a_verdict_per_hand(session):
    from dextele.capture.commands import grasp_lines

    lines = grasp_lines(session["grasp"])
    assert lines[0] == "grasp: water bottle with mpc-rf"
    assert lines[1].startswith("  left hand: first contact at frame ")
    assert lines[2].startswith("    verdict: HELD (lifted ") and "<= damage 900 g" in lines[2]
    assert lines[3].startswith("  right hand: first contact at frame ")
    assert grasp_lines({"object": "egg", "policy": "mpc-rf", "hands": {"right": {"engaged": False}}}) == [
        "grasp: egg with mpc-rf",
        "  right hand: no contact (the hand never touched its object; nothing to lift)"]


def test_cli_scripted_one_hand(tmp_path):
    from click.testing import CliRunner

    from dextele.cli import cli

    result = CliRunner().invoke(cli, ["teleop", "--scripted", "--robot", "yumi", "--grasp-policy", "position",
                                      "--hands", "right", "--max-frames", "40", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output[result.output.index("{"):])
    assert set(report["grasp"]["hands"]) == {"right"}
    assert report["input"] == "scripted reach-grasp-lift-place" and report["method"] == "scripted"


def test_cli_scripted_is_an_input(tmp_path):
    from click.testing import CliRunner

    from dextele.cli import cli

    result = CliRunner().invoke(cli, ["teleop", "--scripted", "--motion", "x.npz", "--robot", "yumi"])
    assert result.exit_code == 2
    assert "give exactly one input: --video FILE, --camera N, --motion FILE or --scripted" in result.output
