"""The checkpoints shipped in dextele/data/checkpoints load for the built-in robots (same kinematics)."""

import pytest

from dextele.retarget.checkpoint import bundled_checkpoint, load_checkpoint
from dextele.retarget.latent import NLORetargeter, SAGGCNRetargeter
from dextele.robot import load_robot
from dextele.robot.kinematics import kinematics_of


@pytest.mark.parametrize("robot_name", ["yumi", "unitree-h1", "rmc-da"])
@pytest.mark.parametrize("method", [SAGGCNRetargeter, NLORetargeter])
def test_bundled_checkpoint_fits_its_robot(robot_name, method):
    path = bundled_checkpoint(method.checkpoint_file(robot_name))
    assert path is not None, f"no bundled {method.name} checkpoint for {robot_name}"
    assert path.stat().st_size < 3e6
    state = load_checkpoint(path, kinematics_of(load_robot(robot_name)), method.name)  # raises when stale
    assert state["train"]["epoch"] == state["train"]["epochs"]
