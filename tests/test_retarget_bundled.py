"""Checkpoints are found through the robot: each robot folder names its own under ``checkpoints:`` in
robot.yaml; the built-in ones load for their robots (same kinematics), and a robot folder a user writes
ships its own the same way."""

import json
import shutil

import pytest
import torch
import yaml

from dextele.errors import DescriptorError
from dextele.retarget.api import make_retargeter
from dextele.retarget.checkpoint import load_checkpoint
from dextele.retarget.latent import NLORetargeter, SAGGCNRetargeter
from dextele.retarget.train import synthetic_corpus, train
from dextele.robot import load_descriptor, load_robot
from dextele.robot.kinematics import kinematics_of


@pytest.mark.parametrize("robot_name", ["yumi", "unitree-h1", "rmc-da"])
@pytest.mark.parametrize("method", [SAGGCNRetargeter, NLORetargeter])
def test_bundled_checkpoint_fits_its_robot(robot_name, method):
    robot = load_robot(robot_name)
    path = robot.checkpoint_path(method.name)
    assert path is not None, f"{robot_name}'s robot.yaml names no {method.name} checkpoint"
    assert path.parent == robot.folder and path.stat().st_size < 3e6
    state = load_checkpoint(path, kinematics_of(robot), method.name)  # raises when stale
    assert state["train"]["epoch"] == state["train"]["epochs"]


def _with_checkpoints(folder, checkpoints):
    data = yaml.safe_load((folder / "robot.yaml").read_text())
    data["checkpoints"] = checkpoints
    (folder / "robot.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return folder


@pytest.fixture(scope="module")
def twoarm_checkpoint(tmp_path_factory, twoarm_dir):
    """A sag-gcn checkpoint trained (one step) for the two-arm fixture robot."""
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    train(load_descriptor(twoarm_dir), SAGGCNRetargeter, synthetic_corpus(5, 0), path, epochs=1, batch=2, window=4,
          hidden=8, latent=4, progress=False, max_steps_per_epoch=1)
    return path


def test_a_robot_folder_ships_its_own_checkpoint(tmp_path, twoarm_dir, twoarm_checkpoint):
    """A checkpoint trained for a user's robot and named in its robot.yaml is what make_retargeter loads
    without a path; without the entry the same robot gets the untrained model."""
    folder = shutil.copytree(twoarm_dir, tmp_path / "twoarm")
    shutil.copy(twoarm_checkpoint, folder / "model.pt")
    untrained = make_retargeter("sag-gcn", load_descriptor(folder))
    robot = load_descriptor(_with_checkpoints(folder, {"sag-gcn": "model.pt"}))
    assert robot.checkpoint_path("sag-gcn") == folder / "model.pt" and robot.checkpoint_path("nlo") is None
    rt = make_retargeter("sag-gcn", robot)
    assert rt.trained and rt.checkpoint_path == folder / "model.pt"
    assert not untrained.trained and untrained.checkpoint_path is None
    state = torch.load(folder / "model.pt", map_location="cpu", weights_only=True)
    for key, value in state["decoder"].items():
        assert torch.equal(rt.method.decoder.state_dict()[key], value), key
    assert not make_retargeter("nlo", robot).trained  # no entry for nlo: untrained


def test_missing_checkpoint_file_is_one_line(tmp_path, twoarm_dir):
    folder = _with_checkpoints(shutil.copytree(twoarm_dir, tmp_path / "twoarm"), {"nlo": "gone.pt"})
    with pytest.raises(DescriptorError) as err:
        load_descriptor(folder)
    assert str(err.value) == (f"{folder / 'robot.yaml'}: checkpoints.nlo: 'gone.pt' does not exist; expected a "
                              f"checkpoint file inside {folder} (written by 'dextele train --method nlo -o FILE')")
    (tmp_path / "outside.pt").write_bytes(b"x")
    _with_checkpoints(folder, {"nlo": "../outside.pt"})
    with pytest.raises(DescriptorError, match=r"checkpoints\.nlo: '\.\./outside\.pt' lies outside the robot folder"):
        load_descriptor(folder)


def test_robots_validate_loads_every_checkpoint_the_folder_ships(tmp_path, twoarm_dir, twoarm_checkpoint):
    """``robots validate`` reports the shipped checkpoints, and refuses one that does not fit the robot (here
    a sag-gcn checkpoint named as the nlo one) in one line naming robot.yaml, the entry and the problem."""
    from click.testing import CliRunner

    from dextele.cli import cli

    folder = shutil.copytree(twoarm_dir, tmp_path / "twoarm")
    shutil.copy(twoarm_checkpoint, folder / "model.pt")
    _with_checkpoints(folder, {"sag-gcn": "model.pt"})
    ok = CliRunner().invoke(cli, ["robots", "validate", str(folder), "--json"])
    assert ok.exit_code == 0 and json.loads(ok.output)["checkpoints"] == ["sag-gcn"], ok.output
    _with_checkpoints(folder, {"nlo": "model.pt"})
    bad = CliRunner().invoke(cli, ["robots", "validate", str(folder)])
    assert bad.exit_code == 2 and bad.output.count("\n") == 1, bad.output
    assert bad.output.startswith(f"Error: {folder / 'robot.yaml'}: checkpoints.nlo: {folder / 'model.pt'}: method: "
                                 f"checkpoint holds 'sag-gcn'; expected 'nlo'"), bad.output


def test_batch_setup_resolves_the_robots_checkpoint_given_or_none():
    """What a batch worker gets: the robot's own file, a given one, or none for ``checkpoint=False`` (untrained)
    and for a method without checkpoints."""
    from dextele.batch.context import checkpoint_path

    yumi = load_robot("yumi")
    assert checkpoint_path("sag-gcn", yumi, None) == yumi.folder / "yumi.pt"
    assert checkpoint_path("sag-gcn", yumi, False) is None
    assert checkpoint_path("nlo", yumi, str(yumi.folder / "yumi-nlo.pt")) == yumi.folder / "yumi-nlo.pt"
    assert checkpoint_path("ik", yumi, None) is None
