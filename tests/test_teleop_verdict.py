"""``teleop`` with a grasp policy tells the grasp's outcome (held, slipped, damaged) as ``grasp sim`` judges it,
in its text output, its --json and the session file; metrics print as a table."""

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")

from dextele.demo import SAMPLE_MOTION as SAMPLE  # noqa: E402  (after the mujoco skip)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """One replayed session per policy on unitree-h1 (Inspire hands), recorded to a file."""
    from dextele.capture.teleop import run_teleop

    folder = tmp_path_factory.mktemp("verdict")
    out = {}
    for policy in ("mpc-rf", "position"):
        out[policy] = run_teleop(motion_path=str(SAMPLE), robot="unitree-h1", method="ik", grasp_policy=policy,
                                 output=str(folder / f"{policy}.npz"))
    return out


@pytest.mark.parametrize("policy, verdict", [("mpc-rf", "held"), ("position", "damaged")])
def test_verdict_follows_the_grasp_sim_criteria(sessions, policy, verdict):
    from dextele.grasp.trial import TrialConfig

    grasp = sessions[policy]["grasp"]
    assert grasp["verdict"] == verdict
    assert grasp["slip_limit_mm"] == TrialConfig().slip_mm
    assert grasp["held"] == (grasp["lifted"] and grasp["slip_mm"] < grasp["slip_limit_mm"])
    assert grasp["damaged"] == (grasp["peak_true_force_g"] > grasp["damage_force_g"])
    assert grasp["success"] == (grasp["held"] and not grasp["damaged"])
    # the force-controlled policy stays near its target; the position policy squeezes past the damage force
    if policy == "mpc-rf":
        assert grasp["peak_true_force_g"] < 1.5 * grasp["target_force_g"] and grasp["success"]
    saved = json.loads(str(np.load(sessions[policy]["output"])["session"]))
    assert saved["grasp"]["verdict"] == verdict  # and the session file keeps it


def test_text_output_has_verdict_and_metric_table(sessions):
    from dextele.capture.commands import grasp_lines, metric_lines

    lines = grasp_lines(sessions["position"]["grasp"])
    assert lines[0].startswith("grasp: water bottle with position: first contact at frame")
    assert lines[1].startswith("  verdict: DAMAGED (lift test:") and "> damage 900 g" in lines[1]
    assert "verdict: HELD" in grasp_lines(sessions["mpc-rf"]["grasp"])[1]
    table = metric_lines(sessions["mpc-rf"]["metrics"])
    assert table[1].split() == ["metric", "value", "unit"]
    rows = {line[:16].strip(): line[16:].split() for line in table[2:]}
    assert set(rows) >= {"MPJPE", "Quat", "VE", "AE", "thumb finger", "pinky finger"}
    assert float(rows["MPJPE"][0]) == pytest.approx(sessions["mpc-rf"]["metrics"]["mpjpe"], abs=1e-4)
    assert not any("{" in line for line in table)  # not a raw dict
    assert grasp_lines({"object": "egg", "policy": "mpc-rf", "verdict": "no contact"}) == [
        "grasp: egg with mpc-rf: no contact (the hand never touched the object; nothing to lift)"]


def test_cli_prints_the_verdict(tmp_path):
    from click.testing import CliRunner

    from dextele.cli import cli

    result = CliRunner().invoke(cli, ["teleop", "--motion", str(SAMPLE), "--robot", "unitree-h1", "--method", "ik",
                                      "--grasp-policy", "position", "--max-frames", "30"])
    assert result.exit_code == 0, result.output
    assert "  verdict: " in result.output and "metrics (commands vs the human motion, 30 frames)" in result.output
    assert "metrics: {" not in result.output
