"""The torch FK equals Pinocchio's, and its gradient equals finite differences."""

from pathlib import Path

import numpy as np
import pytest
import torch

from dextele.plugins import get_registry
from dextele.robot import load_descriptor
from dextele.robot.kinematics import kinematics_of


def _robots(twoarm_dir):
    folders = [twoarm_dir] + [get_registry().get("robot", n).value for n in get_registry().names("robot")]
    return [load_descriptor(f) for f in folders]


@pytest.fixture(scope="module")
def robots(twoarm_dir):
    return _robots(twoarm_dir)


def test_torch_fk_matches_pinocchio_on_random_configurations(robots):
    rng = np.random.default_rng(7)
    for robot in robots:
        kin = kinematics_of(robot, torch.float64)
        # sample a little outside the limits too: FK itself must not depend on them
        lo, hi = robot.limits[:, 0] - 0.2, robot.limits[:, 1] + 0.2
        q = rng.uniform(lo, hi, size=(120, kin.n))
        pos, rot = kin.fk(torch.as_tensor(q))
        assert pos.shape == (120, len(kin.frame_names), 3) and rot.shape == (120, len(kin.frame_names), 3, 3)
        worst_p = worst_r = 0.0
        for b in range(len(q)):
            p_ref, r_ref = kin.pin_fk(q[b])
            worst_p = max(worst_p, np.abs(pos[b].numpy() - p_ref).max())
            worst_r = max(worst_r, np.abs(rot[b].numpy() - r_ref).max())
        assert worst_p < 1e-6 and worst_r < 1e-6, (robot.name, worst_p, worst_r)


def test_kinematics_are_built_once_per_robot_and_dtype(twoarm):
    kin = kinematics_of(twoarm, torch.float64)
    assert kinematics_of(twoarm, torch.float64) is kin and kin.robot is twoarm
    assert kinematics_of(twoarm, torch.float32) is not kin
    assert kinematics_of(twoarm, torch.float32).fk.A.dtype == torch.float32 and kin.fk.A.dtype == torch.float64


def test_mimic_joints_follow_their_sources(twoarm):
    kin = kinematics_of(twoarm, torch.float64)
    q = np.zeros(kin.n)
    i = twoarm.descriptor.actuated_joints.index("l_index_j1")
    q[i] = 0.7
    theta = kin.model_angles(q)
    j2 = kin.model.getJointId("l_index_j2") - 1
    assert theta[j2] == pytest.approx(1.2 * 0.7 + 0.05)


def test_locked_joints_are_not_in_the_model(twoarm):
    kin = kinematics_of(twoarm)
    names = list(kin.model.names)
    assert "head_yaw" not in names and "torso_lift" not in names
    assert kin.model.nv == 12 + 4  # actuated + mimic


def test_fk_gradient_matches_finite_differences(robots):
    rng = np.random.default_rng(3)
    for robot in robots:
        kin = kinematics_of(robot, torch.float64)
        q0 = torch.as_tensor(rng.uniform(robot.limits[:, 0], robot.limits[:, 1], size=(2, kin.n)))
        w_p = torch.as_tensor(rng.normal(size=(2, len(kin.frame_names), 3)))
        w_r = torch.as_tensor(rng.normal(size=(2, len(kin.frame_names), 3, 3)))

        def scalar(q):
            pos, rot = kin.fk(q)
            return (pos * w_p).sum() + (rot * w_r).sum()

        q = q0.clone().requires_grad_(True)
        scalar(q).backward()
        eps = 1e-6
        fd = torch.zeros_like(q0)
        for b in range(q0.shape[0]):
            for j in range(kin.n):
                dq = torch.zeros_like(q0)
                dq[b, j] = eps
                fd[b, j] = (scalar(q0 + dq) - scalar(q0 - dq)) / (2 * eps)
        assert torch.allclose(q.grad, fd, atol=1e-6, rtol=1e-5), robot.name


def test_fk_rejects_wrong_shape(twoarm):
    from dextele.errors import KinematicsError

    with pytest.raises(KinematicsError, match=r"expected \[B, 12\]"):
        kinematics_of(twoarm).fk(torch.zeros(3, 5))


def test_bench_fk_json(twoarm_dir):
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "dextele.cli", "bench", "fk", "--robot", str(twoarm_dir),
                          "--seconds", "0.05", "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["joints"] == 12 and data["pinocchio_loop_cfg_per_s"] > 0
    assert set(data["ratio_vs_pinocchio"]) == {"b1", "b1024"}


def test_pinocchio_backed_fk_matches_torch_fk_values_and_gradients(robots):
    rng = np.random.default_rng(11)
    for robot in robots:
        kin = kinematics_of(robot, torch.float64)
        q0 = torch.as_tensor(rng.uniform(robot.limits[:, 0], robot.limits[:, 1], size=(3, kin.n)))
        w_p = torch.as_tensor(rng.normal(size=(3, len(kin.frame_names), 3)))
        w_r = torch.as_tensor(rng.normal(size=(3, len(kin.frame_names), 3, 3)))
        grads, outs = [], []
        for fk in (kin.fk, kin.fk_pin):
            q = q0.clone().requires_grad_(True)
            pos, rot = fk(q)
            ((pos * w_p).sum() + (rot * w_r).sum()).backward()
            grads.append(q.grad)
            outs.append((pos.detach(), rot.detach()))
        assert torch.allclose(outs[0][0], outs[1][0], atol=1e-9) and torch.allclose(outs[0][1], outs[1][1], atol=1e-9)
        assert torch.allclose(grads[0], grads[1], atol=1e-8), robot.name


def test_hand_frame_estimate_agrees_with_the_built_in_descriptors():
    from dextele.robot.kinematics import estimate_hand_rotation

    registry = get_registry()
    for name in registry.names("robot"):
        robot = load_descriptor(registry.get("robot", name).value)
        kin = kinematics_of(robot)
        for side in ("left", "right"):
            R = estimate_hand_rotation(kin, side)
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
            angle = np.arccos(np.clip((np.trace(robot.descriptor.arms[side].R_wrist_hand.T @ R) - 1) / 2, -1, 1))
            assert angle < 0.02, (name, side, angle)  # independent of how the descriptor's value was derived
            # and it does not depend on the hand's joint values
            q = robot.neutral.copy()
            q[robot.descriptor.joint_slices()[f"{side}_hand"]] = robot.limits[robot.descriptor.joint_slices()[f"{side}_hand"], 1]
            assert np.allclose(estimate_hand_rotation(kin, side, q), R, atol=1e-9)


def test_hand_frame_command_rpy_round_trip_and_bad_hand(twoarm_dir):
    import subprocess
    import sys

    from dextele.geometry import matrix_to_rpy, rpy_to_matrix

    rng = np.random.default_rng(0)
    for rpy in rng.uniform(-1.5, 1.5, size=(20, 3)):
        assert np.allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy, atol=1e-9)
    out = subprocess.run([sys.executable, "-m", "dextele.cli", "robots", "hand-frame", str(twoarm_dir)],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().endswith("hands.left.fingers: the hand frame needs two of index, middle, ring, pinky "
                                       "(besides the thumb); found thumb, index")


@pytest.mark.parametrize("keep", [("index", "middle"), ("index", "pinky"), ("middle", "ring"), ("index", "ring")])
def test_hand_frame_of_a_thumb_and_two_finger_hand(tmp_path, keep):
    """A 3-finger hand (thumb + any two): the Inspire hand with the other fingers left out of robot.yaml gives
    the 5-finger hand frame within 0.08 rad (its knuckles lie on one line; the x axis aims at the middle knuckle
    or, without one, at the mean of the knuckles)."""
    import re
    import shutil

    from dextele.robot.kinematics import estimate_hand_rotation

    src = Path(get_registry().get("robot", "yumi").value)
    full = kinematics_of(load_descriptor(src))
    folder = tmp_path / "yumi3"
    shutil.copytree(src, folder)
    drop = [f for f in ("index", "middle", "ring", "pinky") if f not in keep]
    text = (folder / "robot.yaml").read_text()
    text = "\n".join(line for line in text.splitlines() if not any(re.match(rf"\s+{f}: {{base", line) for f in drop))
    (folder / "robot.yaml").write_text(text)
    robot = load_descriptor(folder)
    assert set(robot.descriptor.hands["right"].fingers) == {"thumb", *keep}
    for side in ("left", "right"):
        R3, R5 = estimate_hand_rotation(kinematics_of(robot), side), estimate_hand_rotation(full, side)
        assert np.allclose(R3.T @ R3, np.eye(3), atol=1e-9)
        angle = np.arccos(np.clip((np.trace(R5.T @ R3) - 1) / 2, -1, 1))
        assert angle < 0.08, (keep, side, angle)


def test_hand_frame_command_gives_the_hand_it_can(tmp_path):
    """One hand with thumb and index only (no hand frame from its knuckles), the other whole: the whole one's
    value is printed and the other says why it has none; exit 0."""
    import json
    import re
    import shutil
    import subprocess
    import sys

    src = Path(get_registry().get("robot", "yumi").value)
    folder = tmp_path / "yumi_r2"
    shutil.copytree(src, folder)
    text = (folder / "robot.yaml").read_text()
    text = "\n".join(line for line in text.splitlines() if not re.match(r"\s+(middle|ring|pinky): {base: R_", line))
    (folder / "robot.yaml").write_text(text)
    cmd = [sys.executable, "-m", "dextele.cli", "robots", "hand-frame", str(folder)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    left, right = out.stdout.splitlines()
    assert left.startswith("arms.left.hand_rotation_rpy: [") and "rad away" in left
    assert right.startswith("arms.right.hand_rotation_rpy: not estimated: ") and "found thumb, index" in right
    data = json.loads(subprocess.run(cmd + ["--json"], capture_output=True, text=True, check=True).stdout)
    assert len(data["arms"]["left"]["hand_rotation_rpy"]) == 3 and "found thumb, index" in data["arms"]["right"]["error"]


@pytest.mark.parametrize("name", ["yumi", "unitree-h1", "rmc-da"])
def test_urdf_link_pose_matches_pinocchio(name):
    """UrdfInfo.link_pose (the plain-URDF FK the root-frame check uses before any kinematics exist) against
    Pinocchio, at random arm poses (the arms' links: no mimic joint above them)."""
    robot = load_descriptor(Path(get_registry().get("robot", name).value))
    kin = kinematics_of(robot)
    rng = np.random.default_rng(1)
    links = [getattr(robot.descriptor.arms[s].frames, p) for s in ("left", "right") for p in ("shoulder", "elbow", "wrist")]
    for _ in range(5):
        q = rng.uniform(robot.limits[:, 0], robot.limits[:, 1])
        pos, rot = kin.pin_fk(q, links)
        values = dict(zip(robot.descriptor.actuated_joints, q))
        for i, link in enumerate(links):
            T = robot.urdf_info.link_pose(link, values)
            np.testing.assert_allclose(T[:3, 3], pos[i], atol=1e-9)
            np.testing.assert_allclose(T[:3, :3], rot[i], atol=1e-9)


def test_pinocchio_fk_of_chosen_frames_without_gradient(twoarm):
    from dextele.robot.kinematics import PinocchioFK

    kin = kinematics_of(twoarm, torch.float64)
    fk = PinocchioFK(kin, ["r_index_tip", "head"])
    q = torch.as_tensor(np.random.default_rng(2).uniform(twoarm.limits[:, 0], twoarm.limits[:, 1], size=(2, kin.n)))
    with torch.no_grad():
        pos, rot = fk(q)
    for b in range(2):
        p_ref, r_ref = kin.pin_fk(q[b].numpy(), ["r_index_tip", "head"])
        assert np.allclose(pos[b].numpy(), p_ref, atol=1e-12) and np.allclose(rot[b].numpy(), r_ref, atol=1e-12)
