"""The built-in robots (yumi, unitree-h1, rmc-da) and the shared Inspire hand description."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch
from click.testing import CliRunner

from dextele.robot import load_descriptor
from dextele.robot.kinematics import kinematics_of
from dextele_plugins.robots import generate as builtin
from dextele_plugins.robots import inspire_hand as ih
from dextele.robot.schema import SIDES

NAMES = ("yumi", "unitree-h1", "rmc-da")
URDF_FILE = {"yumi": "yumi.urdf", "unitree-h1": "unitree_h1.urdf", "rmc-da": "rmc_da.urdf"}

# Published figures the models are checked against (sources in each robot's README.md).
# measure: "reach" = max |wrist - shoulder| over the joint space [m]; "upper_arm" = |elbow - shoulder| [m].
PUBLISHED_ARM = {
    "yumi": ("reach", 0.559),        # ABB IRB 14000 YuMi data sheet: reach 559 mm
    "unitree-h1": ("upper_arm", 0.338),  # Unitree H1 specification: arm 338 mm x 2 (upper arm + forearm)
    "rmc-da": ("reach", 0.610),      # Realman RM65 parameters: working radius 610 mm (standard version)
}
# Wrist mounting face -> middle fingertip, fingers straight [m]: dex-urdf's Inspire hand model (see README).
PUBLISHED_HAND_LENGTH = 0.217


def _repo_robots_dir() -> Path:
    here = Path(__file__).resolve().parents[1] / "plugins" / "robots"
    if here.is_dir():
        return here
    from dextele_plugins.robots import ROBOTS_DIR

    return ROBOTS_DIR


@pytest.fixture(scope="module", params=NAMES)
def robot(request):
    return load_descriptor(_repo_robots_dir() / request.param)


def _random_q(robot, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lim = robot.limits
    return lim[:, 0] + (lim[:, 1] - lim[:, 0]) * rng.random((n, len(lim)))


# ---- the Inspire hand -------------------------------------------------------------------------------
@pytest.mark.parametrize("side", ih.SIDES)
def test_inspire_hand_urdf_loads_with_its_couplings(side, tmp_path):
    text = ih.inspire_hand_urdf(side)
    path = tmp_path / "hand.urdf"
    path.write_text(text)
    model = pin.buildModelFromUrdf(str(path))
    assert model.nq == 12
    assert set(model.names[1:]) == set(ih.joint_limits(side))
    assert ih.actuated_joints(side) == [ih.PREFIX[side] + j for j in (
        "pinky_proximal_joint", "ring_proximal_joint", "middle_proximal_joint", "index_proximal_joint",
        "thumb_proximal_pitch_joint", "thumb_proximal_yaw_joint")]
    mimics = ih.mimic_joints(side)
    assert len(mimics) == 6 and text.count("<mimic ") == 6
    assert not set(m[0] for m in mimics) & set(ih.actuated_joints(side))
    mujoco = pytest.importorskip("mujoco")
    mj = mujoco.MjModel.from_xml_string(text)
    assert mj.njnt == 12 and mj.neq == 6  # MuJoCo turns the mimic tags into joint equalities


@pytest.mark.parametrize("side", ih.SIDES)
def test_hand_frame_from_knuckles(side, tmp_path):
    """R_BASE_HAND equals the human-hand definition applied to the knuckle positions Pinocchio computes."""
    path = tmp_path / "hand.urdf"
    path.write_text(ih.inspire_hand_urdf(side))
    model = pin.buildModelFromUrdf(str(path))
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    pin.updateFramePlacements(model, data)
    at = {f: data.oMf[model.getFrameId(ih.finger_frames(side)[f]["base"])].translation for f in ih.LONG_FINGERS}
    x = at["middle"] / np.linalg.norm(at["middle"])
    y = at["index"] - at["pinky"]
    y -= x * (x @ y)
    y /= np.linalg.norm(y)
    np.testing.assert_allclose(ih.R_BASE_HAND[side], np.stack([x, y, np.cross(x, y)], 1), atol=1e-12)
    # Fingers point along -y of the base; the palm faces -x, so closing a finger moves its tip to -x.
    assert ih.R_BASE_HAND[side][:, 0] @ np.array([0, -1, 0]) > 0.99
    q = pin.neutral(model)
    q[model.joints[model.getJointId(ih.PREFIX[side] + "index_proximal_joint")].idx_q] = 1.2
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    tip = data.oMf[model.getFrameId(ih.finger_frames(side)["index"]["tip"])].translation
    assert tip[0] < -0.03


def test_hand_described_once():
    """Every robot's hands carry exactly the shared description's joints, limits and couplings."""
    for name in NAMES:
        r = load_descriptor(_repo_robots_dir() / name)
        for side in SIDES:
            assert r.descriptor.hand_joints(side) == ih.actuated_joints(side)
            for joint, (lo, hi) in ih.joint_limits(side).items():
                assert r.urdf_info.limits[joint] == pytest.approx((lo, hi))
        assert sorted((m.joint, m.source, m.multiplier, m.offset) for m in r.mimic) == sorted(
            m for side in SIDES for m in ih.mimic_joints(side))


# ---- folders and generation -------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_folder_has_exactly_the_fixed_file_list(name):
    folder = _repo_robots_dir() / name
    checkpoints = list(builtin.builtin_checkpoints(name).values())
    assert sorted(p.name for p in folder.iterdir()) == sorted(["robot.yaml", URDF_FILE[name], "README.md", "preview.png",
                                                                "force_model.pkl", *checkpoints])
    png = (folder / "preview.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", png[16:24])
    assert width == 2 * height  # neutral and reaching pose side by side
    readme = (folder / "README.md").read_text()
    for needed in ("Licence", "urdf:", "Published figures", "approximat"):
        assert needed.lower() in readme.lower(), f"{name}/README.md lacks {needed!r}"


@pytest.mark.parametrize("name", NAMES)
def test_generated_files_are_up_to_date(name):
    """Regenerating the URDF and robot.yaml from the facts gives the committed bytes."""
    for file, text in builtin.generated_files(name).items():
        assert (_repo_robots_dir() / name / file).read_text() == text, (
            f"{name}/{file} is stale; run python -m dextele_plugins.robots.generate")


def test_regenerate_check_mode_reports_stale_files(tmp_path):
    assert len(builtin.regenerate(tmp_path, check=True)) == 2 * len(NAMES)
    assert not list(tmp_path.iterdir())
    builtin.regenerate(tmp_path)
    assert builtin.regenerate(tmp_path, check=True) == []


def test_builtin_robots_are_registered():
    from dextele.plugins import get_registry

    registry = get_registry()
    for name in NAMES:
        assert registry.get("robot", name) is not None


# ---- per robot --------------------------------------------------------------------------------------
def test_validates_with_the_cli(robot):
    from dextele.cli import cli

    result = CliRunner().invoke(cli, ["robots", "validate", str(robot.folder)])
    assert result.exit_code == 0, result.output
    assert result.output.strip() == f"ok: {robot.name}"


def test_loads_in_pinocchio_and_mujoco(robot):
    mujoco = pytest.importorskip("mujoco")
    model = pin.buildModelFromUrdf(str(robot.urdf_path))
    movable = [j for j in robot.urdf_info.joints if robot.urdf_info.movable(j)]
    assert model.nq == len(movable)
    mj = mujoco.MjModel.from_xml_path(str(robot.urdf_path))
    assert mj.njnt == len(movable)
    assert mj.neq == 12  # 6 mimic joints per hand
    for joint in movable:
        assert mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint) >= 0
    n_arm = {"yumi": 7, "unitree-h1": 5, "rmc-da": 6}[robot.name]
    assert robot.summary()["dof"] == {"left_arm": n_arm, "right_arm": n_arm, "left_hand": 6, "right_hand": 6,
                                      "total": 2 * n_arm + 12}


def test_torch_fk_matches_pinocchio(robot):
    kin = kinematics_of(robot, dtype=torch.float64)
    qs = _random_q(robot, 100, seed=1)
    pos, rot = kin.fk(torch.as_tensor(qs))
    worst = 0.0
    for i, q in enumerate(qs):
        p_ref, R_ref = kin.pin_fk(q)
        worst = max(worst, float(np.abs(pos[i].numpy() - p_ref).max()), float(np.abs(rot[i].numpy() - R_ref).max()))
    assert worst < 1e-6


def _hand_frame_from_landmarks(kin, robot, side, q):
    """[3, 3] the human hand frame computed from the robot's own wrist mount and knuckle positions."""
    fingers = robot.descriptor.hands[side].fingers
    names = [ih.base_link(side)] + [fingers[f].base for f in ("middle", "index", "pinky")]
    pos, _ = kin.pin_fk(q, names)
    x = pos[1] - pos[0]
    x /= np.linalg.norm(x)
    y = pos[2] - pos[3]
    y -= x * (x @ y)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], 1)


def test_hand_rotation_gives_the_human_hand_frame(robot):
    """R_root_wrist @ R_wrist_hand equals the human hand frame built from the robot hand's landmarks."""
    kin = kinematics_of(robot, dtype=torch.float64)
    d = robot.descriptor
    for q in _random_q(robot, 20, seed=2):
        for side in SIDES:
            _, R = kin.pin_fk(q, [d.arms[side].frames.wrist])
            np.testing.assert_allclose(R[0] @ d.arms[side].R_wrist_hand, _hand_frame_from_landmarks(kin, robot, side, q),
                                       atol=1e-6)
    # Where the fingers point is known in the neutral pose: down along the hanging forearm, palms towards
    # the body (left palm to -y; right back of the hand to -y, i.e. z = x cross y is -y for both).
    for side in SIDES:
        _, R = kin.pin_fk(robot.neutral, [d.arms[side].frames.wrist])
        H = R[0] @ d.arms[side].R_wrist_hand
        assert H[:, 0] @ np.array([0.0, 0.0, -1.0]) > 0.8
        assert H[:, 2] @ np.array([0.0, -1.0, 0.0]) > 0.8
        palm_normal = -H[:, 2] if side == "right" else H[:, 2]
        assert palm_normal[1] * (1 if side == "left" else -1) < -0.8  # the palm faces the torso


def test_root_frame_and_neutral_pose(robot):
    kin = kinematics_of(robot, dtype=torch.float64)
    d = robot.descriptor
    lim = robot.limits
    assert np.all(robot.neutral >= lim[:, 0]) and np.all(robot.neutral <= lim[:, 1])
    assert np.all(robot.neutral[np.r_[tuple(d.joint_slices()[f"{s}_hand"] for s in SIDES)]] == 0.0)  # hands open
    pos, _ = kin.pin_fk(robot.neutral)
    sh = {s: pos[kin.frame_index(d.arms[s].frames.shoulder)] for s in SIDES}
    assert sh["left"][1] > 0.1 and sh["right"][1] < -0.1  # y left
    np.testing.assert_allclose(sh["left"] * [1, -1, 1], sh["right"], atol=0.01)  # symmetric in y
    for s in SIDES:
        wrist = pos[kin.frame_index(d.arms[s].frames.wrist)]
        assert sh[s][2] - wrist[2] > 0.8 * 0.45  # arm hanging: wrist well below the shoulder (z up)


def _max_reach(kin, robot, side) -> float:
    f = robot.descriptor.arms[side].frames
    si, wi = kin.frame_index(f.shoulder), kin.frame_index(f.wrist)
    lim = torch.as_tensor(robot.limits)
    q = torch.as_tensor(_random_q(robot, 48, seed=3)).requires_grad_(True)
    opt = torch.optim.Adam([q], lr=0.05)
    for _ in range(80):
        pos, _ = kin.fk(q)
        dist = (pos[:, wi] - pos[:, si]).norm(dim=-1)
        opt.zero_grad()
        (-dist.sum()).backward()
        opt.step()
        with torch.no_grad():
            q.copy_(torch.maximum(torch.minimum(q, lim[:, 1]), lim[:, 0]))
    with torch.no_grad():
        pos, _ = kin.fk(q)
    return float((pos[:, wi] - pos[:, si]).norm(dim=-1).max())


def test_arm_and_hand_size_match_published_figures(robot):
    torch.set_num_threads(1)
    kin = kinematics_of(robot, dtype=torch.float64)
    d = robot.descriptor
    measure, published = PUBLISHED_ARM[robot.name]
    for side in SIDES:
        if measure == "reach":
            value = _max_reach(kin, robot, side)
        else:
            pos, _ = kin.pin_fk(robot.neutral, [d.arms[side].frames.shoulder, d.arms[side].frames.elbow])
            value = float(np.linalg.norm(pos[1] - pos[0]))
        assert abs(value / published - 1) < 0.10, f"{side} {measure} {value:.4f} m vs published {published} m"
        pos, _ = kin.pin_fk(robot.neutral, [ih.base_link(side), d.hands[side].fingers["middle"].tip])  # open hand
        hand = float(np.linalg.norm(pos[1] - pos[0]))
        assert abs(hand / PUBLISHED_HAND_LENGTH - 1) < 0.10


def _segment_distance(a0, a1, b0, b1, n: int = 24) -> float:
    t = np.linspace(0.0, 1.0, n)[:, None]
    pa, pb = a0 + t * (a1 - a0), b0 + t * (b1 - b0)
    return float(np.min(np.linalg.norm(pa[:, None] - pb[None], axis=-1)))


def _capsules_world(kin, robot, q):
    caps = robot.descriptor.collision.capsules
    pos, rot = kin.pin_fk(q, [c.link for c in caps])
    return [(c.group, pos[i] + rot[i] @ np.asarray(c.a), pos[i] + rot[i] @ np.asarray(c.b), c.radius)
            for i, c in enumerate(caps)]


def test_collision_capsules_cover_arms_and_hands(robot):
    kin = kinematics_of(robot, dtype=torch.float64)
    d = robot.descriptor
    groups = {c.group for c in d.collision.capsules}
    assert groups == {"left_arm", "right_arm", "left_hand", "right_hand"}
    for side in SIDES:
        covered = {c.link for c in d.collision.capsules if c.group == f"{side}_arm"}
        assert {robot.urdf_info.joints[j].child for j in d.arm_joints(side)} <= covered
        assert {ff.base for ff in d.hands[side].fingers.values()} <= {c.link for c in d.collision.capsules}

    def min_gap(q):
        caps = _capsules_world(kin, robot, q)
        gaps = [_segment_distance(a0, a1, b0, b1) - ra - rb
                for ga, a0, a1, ra in caps for gb, b0, b1, rb in caps
                if (ga, gb) in {tuple(p) for p in d.collision.pairs}]
        return min(gaps)

    assert min_gap(robot.neutral) > 0.05  # the safe pose is collision-free
    # Both wrists brought to the same point in front of the chest: the capsules must report contact.
    from dextele.robot.parts.preview import reaching_pose

    q = reaching_pose(robot, steps=150, spread=0.0)
    assert min_gap(q) < 0.0
