"""The README's demo command runs the chain on bundled data and writes what it says it wrote."""

import json
import subprocess
import sys

import numpy as np


def test_demo_retargets_the_bundled_clip_and_grasps(tmp_path):
    out = subprocess.run([sys.executable, "-m", "dextele.cli", "demo", "--methods", "ik", "--no-render",
                          "--out", str(tmp_path), "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["robot"] == "yumi"
    row = report["metrics"]["ik"]
    assert 0 < row["mpjpe"] < 0.1 and 0 <= row["quat"] < 0.5  # a real retargeting, not standing still
    traj = np.load(report["outputs"]["trajectory_ik"])
    assert traj["q"].shape == (150, 26) and str(traj["robot"]) == "yumi"
    assert report["grasp"]["target_g"] == 300.0 and report["grasp"]["object"] == "water bottle"
    assert (tmp_path / "grasp_water-bottle.png").stat().st_size > 0
    assert json.loads((tmp_path / "yumi_metrics.json").read_text())["methods"]["ik"]["mpjpe"] == row["mpjpe"]


def test_demo_output_option_takes_o_output_and_out(tmp_path):
    from dextele.demo import demo_cmd

    for flag in ("-o", "--output", "--out"):
        ctx = demo_cmd.make_context("demo", [flag, str(tmp_path), "--no-render"])
        assert ctx.params["out_dir"] == str(tmp_path), flag
    assert demo_cmd.make_context("demo", []).params["out_dir"] == "out/demo"
