"""A third-party distribution adding a robot with its own hand model, force model and checkpoint (the example
robot with three-finger hands), a grasp policy and a motion reader, all from docs/plugins.md, used through the
CLI exactly as the built-ins are: ``retarget``, ``grasp bench``, ``motion info``."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from test_plugins_create import _dextele, _docs_example, _install

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "robots" / "threefinger"
ORIGIN = "entry point acme-dextele"


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """``acme_dextele`` installed: the docs' robot hook (the example robot folder copied into the package), the
    docs' grasp policy and the docs' motion reader."""
    site = tmp_path_factory.mktemp("site")
    _install(site, "acme_dextele", "\n\n\n".join(_docs_example(hook) for hook in (
        "dextele_robot_dirs", "dextele_grasp_policies", "dextele_motion_readers")))
    shutil.copytree(EXAMPLE, site / "acme_dextele" / "threefinger")
    return site


def test_the_package_contributes_a_robot_a_policy_and_a_reader(site):
    out = _dextele("plugins", "--json", site=site)
    assert out.returncode == 0, out.stderr
    mine = {(p["kind"], p["name"]) for p in json.loads(out.stdout) if p["origin"] == ORIGIN}
    assert mine == {("robot", "threefinger"), ("grasp_policy", "gentle"), ("motion_reader", "hand-csv")}


def test_its_robot_retargets_with_its_own_checkpoint(site, tmp_path):
    out_path = tmp_path / "traj.npz"
    out = _dextele("retarget", str(REPO / "dextele" / "data" / "sample_motion.npz"), "--robot", "threefinger",
                   "--method", "sag-gcn", "-o", str(out_path), "--json", site=site)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["robot"] == "threefinger"
    assert summary["checkpoint"] == str(site / "acme_dextele" / "threefinger" / "threefinger.pt")
    with np.load(out_path) as f:
        assert f["q"].shape[1] == 18 and np.isfinite(f["q"]).all()


def test_grasp_bench_drives_its_hand_with_its_own_force_model(site):
    out = _dextele("grasp", "bench", "--robot", "threefinger", "--policies", "gentle,mpc-rf", "--objects", "beer-can",
                   "--trials", "1", "--jobs", "1", "--json", "--quiet", site=site)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["hand"] == "threefinger-hand (threefinger right)"
    rows = {p: r["objects"]["beer-can"] for p, r in report["policies"].items()}
    assert set(rows) == {"gentle", "mpc-rf"} and all(r["trials"] == 1 for r in rows.values())
    assert rows["mpc-rf"]["target_g"] is not None   # the trial reached first contact and asked the VLM
    # an Inspire model (six actuators) does not fit this hand: one line, exit status 2
    inspire = REPO / "plugins" / "robots" / "yumi" / "force_model.pkl"
    bad = _dextele("grasp", "bench", "--robot", "threefinger", "--policies", "mpc-rf", "--objects", "beer-can",
                   "--trials", "1", "--jobs", "1", "--model", str(inspire), "--quiet", site=site)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines()[-1] == (
        f"Error: {inspire}: forest.roots: a model of 6 actuators; threefinger-hand (threefinger right) has 3 "
        f"(thumb, index, middle); expected a model fitted for this hand")


def test_motion_info_reads_its_format(site, tmp_path):
    rng = np.random.default_rng(0)
    data = tmp_path / "grasp.handcsv"
    np.savetxt(data, rng.uniform(-0.1, 0.1, (12, 63)), delimiter=",")
    out = _dextele("motion", "info", str(data), "--json", site=site)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["frames"] == 12 and info["source"] == "right-hand csv"
    assert info["missing"]["right_hand"] == 0 and info["missing"]["left_hand"] == 12   # a right-hand-only format
