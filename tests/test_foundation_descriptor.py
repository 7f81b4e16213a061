"""Robot descriptor validation: every error is one line naming the file, the field and the choices."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dextele.errors import DescriptorError
from dextele.robot import load_descriptor
from dextele.robot.kinematics import kinematics_of


def _variant(tmp_path: Path, twoarm_dir: Path, edit) -> Path:
    """A copy of the twoarm robot folder with ``edit(data)`` applied to its robot.yaml."""
    folder = tmp_path / "robot"
    shutil.copytree(twoarm_dir, folder)
    data = yaml.safe_load((folder / "robot.yaml").read_text())
    edit(data)
    (folder / "robot.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return folder


def _error(tmp_path, twoarm_dir, edit) -> str:
    folder = _variant(tmp_path, twoarm_dir, edit)
    with pytest.raises(DescriptorError) as info:
        load_descriptor(folder)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(folder / "robot.yaml") + ": ")
    return message.split(": ", 1)[1]


def test_fixture_is_valid(twoarm):
    d = twoarm.descriptor
    assert d.actuated_joints[:4] == ["l_sh_pitch", "l_sh_roll", "l_el_pitch", "l_wr_yaw"]
    assert len(d.actuated_joints) == 12
    assert {m.joint for m in twoarm.mimic} == {"l_thumb_j2", "l_index_j2", "r_thumb_j2", "r_index_j2"}
    # the descriptor's tighter limit wins over the URDF's
    i = d.actuated_joints.index("l_el_pitch")
    assert tuple(twoarm.limits[i]) == (-2.0, 0.0)


def test_typo_in_field_name_lists_the_valid_fields(tmp_path, twoarm_dir):
    def edit(data):
        data["arms"]["left"]["frames"]["wirst"] = data["arms"]["left"]["frames"].pop("wrist")

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg.startswith("arms.left.frames.wirst: unknown field; expected one of: shoulder, elbow, wrist")


def test_unknown_joint_names_the_choices(tmp_path, twoarm_dir):
    def edit(data):
        data["arms"]["right"]["joints"][2] = "r_elbow_pitch"

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg.startswith("arms.right.joints[2]: 'r_elbow_pitch' is not a joint of twoarm.urdf; ")
    assert "available: " in msg and "r_el_pitch" in msg


def test_unknown_frame(tmp_path, twoarm_dir):
    def edit(data):
        data["hands"]["left"]["fingers"]["index"]["tip"] = "l_index_nail"

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg.startswith("hands.left.fingers.index.tip: 'l_index_nail' is not a link of twoarm.urdf;")


def test_broken_chain(tmp_path, twoarm_dir):
    def edit(data):
        data["arms"]["left"]["joints"][1] = "r_sh_roll"

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg.startswith("arms.left.joints: chain is broken between 'l_sh_pitch' and 'r_sh_roll'")


def test_skipped_movable_joint_in_chain(tmp_path, twoarm_dir):
    def edit(data):
        del data["arms"]["left"]["joints"][1]

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg.startswith("arms.left.joints: movable joint 'l_sh_roll' lies between 'l_sh_pitch' and 'l_el_pitch'")


def test_fixed_joint_is_not_actuated(tmp_path, twoarm_dir):
    def edit(data):
        data["hands"]["left"]["joints"].append("l_palm_fixed")

    msg = _error(tmp_path, twoarm_dir, edit)
    assert "'l_palm_fixed' is a fixed joint" in msg


def test_limits_outside_urdf(tmp_path, twoarm_dir):
    def edit(data):
        data["limits"] = {"l_sh_pitch": [-3.0, 1.0]}

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg == "limits.l_sh_pitch: [-3.0, 1.0] is outside the URDF's limits [-2.0, 2.0]; expected a range within them"


def test_limits_must_be_ordered(tmp_path, twoarm_dir):
    def edit(data):
        data["limits"] = {"l_sh_pitch": [1.0, 0.5]}

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg.startswith("limits: l_sh_pitch: lower 1.0 is not below upper 0.5")


def test_mimic_source_must_be_actuated(tmp_path, twoarm_dir):
    def edit(data):
        data["hands"]["left"]["mimic"] = [{"joint": "l_index_j2", "source": "l_index_jx", "multiplier": 1.0}]

    msg = _error(tmp_path, twoarm_dir, edit)
    assert msg.startswith("hands.left.mimic[0].source: 'l_index_jx' is not an actuated joint of the left hand")


def test_hand_joint_must_sit_below_its_arm(tmp_path, twoarm_dir):
    def edit(data):
        data["hands"]["left"]["joints"][0], data["hands"]["right"]["joints"][0] = (
            data["hands"]["right"]["joints"][0], data["hands"]["left"]["joints"][0])

    msg = _error(tmp_path, twoarm_dir, edit)
    assert "is not below the left arm's flange 'l_wr_yaw'" in msg


def test_explicit_mimic_replaces_urdf_tags(tmp_path, twoarm_dir):
    def edit(data):
        data["hands"]["left"]["mimic"] = [{"joint": "l_index_j2", "source": "l_index_j1", "multiplier": 0.5},
                                          {"joint": "l_thumb_j2", "source": "l_thumb_j1"}]

    robot = load_descriptor(_variant(tmp_path, twoarm_dir, edit))
    by_joint = {m.joint: m for m in robot.mimic}
    assert by_joint["l_index_j2"].multiplier == 0.5 and by_joint["l_thumb_j2"].offset == 0.0
    assert by_joint["r_index_j2"].multiplier == 1.2  # right hand still from the URDF


def test_arm_only_robot_is_valid(tmp_path, twoarm_dir):
    robot = load_descriptor(_variant(tmp_path, twoarm_dir, lambda data: data.pop("hands")))
    assert not robot.descriptor.has_hands
    assert len(robot.descriptor.actuated_joints) == 8
    kin = kinematics_of(robot)
    assert kin.n == 8 and len(kin.frame_names) == 6


def test_missing_urdf(tmp_path, twoarm_dir):
    msg = _error(tmp_path, twoarm_dir, lambda data: data.update(urdf="nope.urdf"))
    assert msg.startswith("urdf: 'nope.urdf' does not exist")


def test_bad_name_pattern(tmp_path, twoarm_dir):
    msg = _error(tmp_path, twoarm_dir, lambda data: data.update(name="Two Arm"))
    assert msg.startswith("name: String should match pattern")


def _dextele(*args, env=None):
    return subprocess.run([sys.executable, "-m", "dextele.cli", *args], capture_output=True, text=True, env=env)


def test_cli_validate_ok_and_error(tmp_path, twoarm_dir):
    ok = _dextele("robots", "validate", str(twoarm_dir))
    assert ok.returncode == 0 and ok.stdout.strip() == "ok: twoarm"
    folder = _variant(tmp_path, twoarm_dir, lambda d: d["arms"]["left"].update(joints=["l_sh_pitch", "bogus"]))
    bad = _dextele("robots", "validate", str(folder))
    assert bad.returncode == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {folder / 'robot.yaml'}: arms.left.joints[1]: 'bogus'")


def test_cli_show_json(twoarm_dir):
    import json

    out = _dextele("robots", "show", str(twoarm_dir), "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["dof"] == {"left_arm": 4, "right_arm": 4, "left_hand": 2, "right_hand": 2, "total": 12}
    assert data["joints"]["left_arm"][2] == {"name": "l_el_pitch", "lower": -2.0, "upper": 0.0,
                                             "max_velocity": 2.0, "max_acceleration": 20.0}  # URDF velocity, 10x
    assert data["frames"]["arms"]["left"]["wrist"] == "l_wrist"


def test_collision_capsules_from_urdf_and_groups(tmp_path, twoarm_dir):
    robot = load_descriptor(_variant(tmp_path, twoarm_dir, lambda d: d["collision"].update(from_urdf=True)))
    caps = {c.link: c for c in robot.collision_capsules}
    # explicit capsules win for their link; the URDF's cylinders (radius 0.03, length 0.2) add the elbows
    assert caps["l_forearm"].b == (0, 0, -0.22)
    elbow = caps["r_elbow"]
    assert elbow.radius == pytest.approx(0.03) and elbow.group == "right_arm"
    assert elbow.a == pytest.approx((0, 0, -0.1)) and elbow.b == pytest.approx((0, 0, 0.1))
    assert robot.part_of_link("l_index_tip") == "left_hand"
    assert robot.part_of_link("head") == "torso"
    plain = load_descriptor(twoarm_dir)
    assert [c.link for c in plain.collision_capsules] == ["l_forearm", "r_forearm"]
