"""Hostile and broken robot folders: every one is refused by ``dextele robots validate`` with exit status 2
and exactly one ``Error:`` line naming robot.yaml or the URDF, never a traceback, a hang or a wrong accept.

Each case starts from a copy of the ``twoarm`` test robot and applies one mutation of its robot.yaml or
URDF. Named classes (issue 13) check the exact message; hypothesis then mutates numbers, keys and URDF
attributes at random and checks the contract. Hang cases run in a subprocess with a timeout. Plugins that
fail to load are switched off with ``DEXTELE_DISABLE_PLUGINS``.
"""

import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dextele.cli import cli
from dextele.robot import load_descriptor

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "twoarm"
YAML_TEXT = (FIXTURE / "robot.yaml").read_text()
URDF_TEXT = (FIXTURE / "twoarm.urdf").read_text()
LIMIT = '<limit lower="-2.0" upper="2.0" effort="10" velocity="2"/>'  # head_yaw's, the first revolute limit
HYPOTHESIS = settings(max_examples=100, deadline=None, derandomize=True,
                      suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# ---- helpers ----------------------------------------------------------------------------------------
def _robot(root: Path, yaml_text: str = YAML_TEXT, urdf_text: str = URDF_TEXT) -> Path:
    """A twoarm robot folder under ``root`` with the given robot.yaml and URDF texts."""
    folder = root / "robot"
    shutil.copytree(FIXTURE, folder)
    (folder / "robot.yaml").write_text(yaml_text)
    (folder / "twoarm.urdf").write_text(urdf_text)
    return folder


def _sub(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def _validate(folder: Path, capfd) -> tuple[int, str]:
    """Exit status and all output (click's, plus anything C code wrote to the process's stdout/stderr)."""
    result = CliRunner().invoke(cli, ["robots", "validate", str(folder)])
    native = capfd.readouterr()
    return result.exit_code, result.output + native.out + native.err


def _refused(folder: Path, capfd, file: str) -> str:
    """Assert the one-line refusal naming ``file`` (robot.yaml or twoarm.urdf); returns what follows it."""
    code, output = _validate(folder, capfd)
    lines = output.strip().splitlines()
    assert code == 2, output
    assert len(lines) == 1 and "Traceback" not in output, output
    prefix = f"Error: {folder / file}: "
    assert lines[0].startswith(prefix), output
    return lines[0][len(prefix):]


def _accepted_or_refused(folder: Path, capfd) -> int:
    """The contract for random mutations: ``ok: twoarm`` (and then a sane robot), or one refusal line."""
    code, output = _validate(folder, capfd)
    lines = output.strip().splitlines()
    assert "Traceback" not in output and len(lines) == 1, output
    if code == 0:
        assert lines[0] == "ok: twoarm", output
        robot = load_descriptor(folder)
        assert np.isfinite(robot.limits).all() and np.isfinite(robot.neutral).all()
        assert (robot.limits[:, 0] <= robot.neutral).all() and (robot.neutral <= robot.limits[:, 1]).all()
    else:
        assert code == 2 and lines[0].startswith("Error: "), output
        assert "robot.yaml: " in lines[0] or "twoarm.urdf: " in lines[0], output
    return code


def test_fixture_validates(capfd):
    assert _validate(FIXTURE, capfd) == (0, "ok: twoarm\n")


def test_validate_json(tmp_path):
    result = CliRunner().invoke(cli, ["robots", "validate", str(FIXTURE), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["name"] == "twoarm" and report["valid"] is True and report["folder"] == str(FIXTURE)
    assert report["dof"] == {"left_arm": 4, "right_arm": 4, "left_hand": 2, "right_hand": 2, "total": 12}
    assert report["mimic"] == 4 and report["collision_capsules"] == 2
    inverted = '<limit lower="2.0" upper="-2.0" effort="10" velocity="2"/>'
    folder = _robot(tmp_path, urdf_text=_sub(URDF_TEXT, LIMIT, inverted))
    result = CliRunner().invoke(cli, ["robots", "validate", str(folder), "--json"])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert lines[0].startswith(f"Error: {folder / 'twoarm.urdf'}: "), result.output


# ---- robot.yaml: named classes ------------------------------------------------------------------------
MOVABLE = ("l_sh_pitch, l_sh_roll, l_el_pitch, l_wr_yaw, r_sh_pitch, r_sh_roll, r_el_pitch, r_wr_yaw, l_thumb_j1, "
           "l_index_j1, r_thumb_j1, r_index_j1, ... (4 more)")  # the first 12 actuated or mimic joints
NEUTRAL = "limits:"  # robot.yaml's `neutral:` goes just before its `limits:`
YAML_CASES = {
    "nan neutral": ((NEUTRAL, "neutral: {l_sh_pitch: .nan}\nlimits:"),
                    "neutral.l_sh_pitch: nan is not a finite number; expected a finite number"),
    "-inf neutral": ((NEUTRAL, "neutral: {l_sh_pitch: -.inf}\nlimits:"),
                     "neutral.l_sh_pitch: -inf is not a finite number; expected a finite number"),
    "nan hand rotation": (("hand_rotation_rpy: [0, 1.5708, 0]", "hand_rotation_rpy: [0, .nan, 0]"),
                          "arms.left.hand_rotation_rpy.1: nan is not a finite number; expected a finite number"),
    "inf capsule point": (("a: [0, 0, 0]", "a: [0, .inf, 0]"),
                          "collision.capsules.0.a.1: inf is not a finite number; expected a finite number"),
    "nan capsule radius": (("radius: 0.03, group: left_arm", "radius: .nan, group: left_arm"),
                           "collision.capsules.0.radius: nan is not a finite number; expected a finite number"),
    "inf limit": (("l_el_pitch: [-2.0, 0.0]", "l_el_pitch: [-.inf, 0.0]"),
                  "limits.l_el_pitch.0: -inf is not a finite number; expected a finite number"),
    "neutral outside robot.yaml limits": ((NEUTRAL, "neutral: {l_el_pitch: 0.05}\nlimits:"),
                                          "neutral.l_el_pitch: 0.05 is outside the joint's range [-2.0, 0.0] "
                                          "(limits); expected a value within it"),
    "neutral outside URDF limits": ((NEUTRAL, "neutral: {r_sh_pitch: 2.5}\nlimits:"),
                                    "neutral.r_sh_pitch: 2.5 is outside the joint's range [-2.0, 2.0] "
                                    "(twoarm.urdf limits); expected a value within it"),
    "duplicate top-level key": (("name: twoarm", "name: twoarm\nname: other"),
                                "line 4: name: key given twice (first at line 3); expected each key once per mapping"),
    "duplicate key in a flow mapping": (("frames: {shoulder: l_shoulder,", "frames: {shoulder: l_shoulder, shoulder: x,"),
                                        "line 9: shoulder: key given twice (first at line 9); expected each key "
                                        "once per mapping"),
    "arm chain without its last joint": (("[l_sh_pitch, l_sh_roll, l_el_pitch, l_wr_yaw]",
                                          "[l_sh_pitch, l_sh_roll, l_el_pitch]"),
                                         "arms.left.joints: movable joint 'l_wr_yaw' lies between the last listed "
                                         "joint 'l_el_pitch' and the wrist frame 'l_wrist' but is not listed; "
                                         "expected every movable joint up to the flange"),
    "explicit mimic past its joint's limits": (
        ("    joints: [l_thumb_j1, l_index_j1]\n",
         "    joints: [l_thumb_j1, l_index_j1]\n    mimic: [{joint: l_thumb_j2, source: l_thumb_j1, multiplier: 3}]\n"),
        "hands.left.mimic: mimic joint 'l_thumb_j2' = 3 * 'l_thumb_j1' + 0 reaches [0, 4.5] over the range [0, 1.5] "
        "of 'l_thumb_j1', outside its own limits [0, 2] in twoarm.urdf; expected a coupling that stays within them "
        "(or tighter limits for 'l_thumb_j1')"),
    # one sentence each: the value, what was expected, a did-you-mean when there is one, the names once
    "rate limit of an unknown joint": (
        (NEUTRAL, "max_velocity: {joints: {l_sh_pich: 2.0}}\nlimits:"),
        "max_velocity.joints.l_sh_pich: 'l_sh_pich' matches no actuated or mimic joint; expected one of their names "
        "or a pattern matching one; did you mean 'l_sh_pitch', 'r_sh_pitch', 'l_el_pitch'? available: " + MOVABLE),
    "rate limit pattern matching nothing": (
        (NEUTRAL, "max_acceleration: {joints: {'*_zz*': 2.0}}\nlimits:"),
        "max_acceleration.joints.*_zz*: '*_zz*' matches no actuated or mimic joint; expected one of their names "
        "or a pattern matching one; available: " + MOVABLE),
    # each link exists, but the arm is folded: shoulder, elbow and wrist must come in this order down one chain
    "shoulder and elbow frames swapped": (
        ("frames: {shoulder: l_shoulder, elbow: l_elbow,", "frames: {shoulder: l_elbow, elbow: l_shoulder,"),
        "arms.left.frames.shoulder: 'l_elbow' is below the elbow frame 'l_shoulder' in twoarm.urdf; expected a "
        "link above it (the shoulder, elbow and wrist frames in this order down the arm's chain)"),
    "elbow frame on the wrist": (
        ("elbow: l_elbow, wrist: l_wrist", "elbow: l_wrist, wrist: l_wrist"),
        "arms.left.frames.elbow: 'l_wrist' is also the wrist frame; expected a link above it (the shoulder, "
        "elbow and wrist frames in this order down the arm's chain)"),
    "shoulder frame on the other arm": (
        ("frames: {shoulder: l_shoulder,", "frames: {shoulder: r_shoulder,"),
        "arms.left.frames.shoulder: 'r_shoulder' is not above the elbow frame 'l_elbow' in twoarm.urdf (another "
        "branch); expected a link above it (the shoulder, elbow and wrist frames in this order down the arm's "
        "chain)"),
    "nested too deeply": (("limits:", "extra: " + "[" * 5000 + "]" * 5000 + "\nlimits:"),
                          "line 26: not valid YAML: exceeded maximum nesting depth"),
}


@pytest.mark.parametrize("case", YAML_CASES)
def test_yaml_mutation_is_refused(case, tmp_path, capfd):
    (old, new), expected = YAML_CASES[case]
    folder = _robot(tmp_path, yaml_text=_sub(YAML_TEXT, old, new))
    assert _refused(folder, capfd, "robot.yaml") == expected


def test_invalid_utf8_is_refused(tmp_path, capfd):
    folder = _robot(tmp_path)
    (folder / "robot.yaml").write_bytes(YAML_TEXT.replace("test fixture", "test \xff fixture").encode("latin-1"))
    assert _refused(folder, capfd, "robot.yaml") == "line 4: byte 0xff is not valid UTF-8; expected a UTF-8 text file"


def test_integer_too_long_to_convert_is_refused(tmp_path, capfd):
    folder = _robot(tmp_path, yaml_text=_sub(YAML_TEXT, NEUTRAL, "neutral: {l_sh_pitch: %s}\nlimits:" % ("9" * 6000)))
    assert _refused(folder, capfd, "robot.yaml").startswith("not valid YAML: Exceeds the limit (4300 digits)")


def test_device_as_robot_yaml_is_refused_unread(tmp_path, capfd):
    folder = _robot(tmp_path)
    (folder / "robot.yaml").unlink()
    (folder / "robot.yaml").symlink_to("/dev/zero")  # endless: must not be read
    assert _refused(folder, capfd, "robot.yaml") == "not a regular file; expected a robot.yaml file"


def test_duplicate_keys_and_merge_keys(tmp_path):
    from dextele.robot.robot_yaml import read_robot_yaml

    path = tmp_path / "robot.yaml"
    path.write_text("base: &b {x: 1, y: 2}\nd:\n  <<: *b\n  x: 3\n")  # a merge key may be overridden
    assert read_robot_yaml(path) == {"base": {"x": 1, "y": 2}, "d": {"x": 3, "y": 2}}


# ---- URDF: named classes ----------------------------------------------------------------------------
L_THUMB_MIMIC = '<mimic joint="l_thumb_j1" multiplier="1.2" offset="0.05"/>'
URDF_CASES = {
    "joint cycle": (('<parent link="base"/>\n    <child link="torso"/>', '<parent link="l_wrist"/>\n    <child link="torso"/>'),
                    "joint 'torso_lift': part of a cycle (link 'torso' cannot be reached from the root link 'base'); "
                    "expected a tree"),
    "link with two parents": (('<parent link="torso"/>\n    <child link="head"/>', '<parent link="torso"/>\n    <child link="l_wrist"/>'),
                              "link 'l_wrist': child of two joints, 'head_yaw' and 'l_wr_yaw'; expected one parent "
                              "joint per link (a URDF is a tree)"),
    "two root links": (('<link name="base"></link>', '<link name="base"></link><link name="stray"></link>'),
                       "robot: 2 root links ('base', 'stray'); expected exactly one link that is no joint's child"),
    "lower above upper": ((LIMIT, '<limit lower="2.0" upper="-2.0" effort="10" velocity="2"/>'),
                          "joint 'head_yaw': <limit> lower 2.0 is above upper -2.0; expected lower <= upper"),
    "zero axis": (('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'),
                  "joint 'l_sh_pitch': <axis xyz='0 0 0'> is zero; expected a non-zero axis"),
    "nan limit": ((LIMIT, '<limit lower="nan" upper="2.0" effort="10" velocity="2"/>'),
                  "joint 'head_yaw': <limit lower='nan'> is not valid; expected 1 finite decimal number"),
    "inf origin": (('<origin xyz="0 0 0.4" rpy="0 0 0"/>', '<origin xyz="0 0 inf" rpy="0 0 0"/>'),
                   "joint 'head_yaw': <origin xyz='0 0 inf'> is not valid; expected 3 finite decimal numbers"),
    "huge origin": (('<origin xyz="0 0 0.4" rpy="0 0 0"/>', '<origin xyz="0 0 1e308" rpy="0 0 0"/>'),
                    "joint 'head_yaw': <origin xyz='0 0 1e308'> is out of range; expected magnitudes of at most 10000"),
    "two-number axis": (('<axis xyz="0 1 0"/>', '<axis xyz="0 1"/>'),
                        "joint 'l_sh_pitch': <axis xyz='0 1'> is not valid; expected 3 finite decimal numbers"),
    "revolute without limit": ((LIMIT, ""),
                               "joint 'head_yaw': revolute joint without <limit>; expected <limit lower=... upper=... "
                               "effort=... velocity=...>"),
    "limit without effort": ((LIMIT, '<limit lower="-2.0" upper="2.0" velocity="2"/>'),
                             "joint 'head_yaw': <limit> has no 'effort'; expected 1 number(s)"),
    "negative velocity": ((LIMIT, '<limit lower="-2.0" upper="2.0" effort="10" velocity="-2"/>'),
                          "joint 'head_yaw': <limit velocity='-2'> is negative; expected a value >= 0"),
    "unknown joint type": (('name="head_yaw" type="revolute"', 'name="head_yaw" type="hinge"'),
                           "joint 'head_yaw': type 'hinge'; expected one of revolute, continuous, prismatic, fixed, "
                           "floating, planar"),
    "parent link missing": (('<parent link="torso"/>\n    <child link="head"/>', '<parent link="tors"/>\n    <child link="head"/>'),
                            "joint 'head_yaw': parent link 'tors' is not a link of this URDF; expected one of its "
                            "<link> names"),
    "control character in a name": (('<link name="base"></link>', '<link name="base"></link><link name="a&#9;b"></link>'),
                                    "link 'a\\tb': name holds a control character; expected a printable name"),
    "duplicate link": (('<link name="head"></link>', '<link name="head"></link><link name="head"></link>'),
                       "link 'head': name given twice; expected unique link names"),
    "unknown geometry": (('<collision><geometry><cylinder radius="0.03" length="0.2"/>',
                          '<collision><geometry><capsule radius="0.03" length="0.2"/>'),
                         "link 'l_elbow': <collision>: geometry: <capsule>; expected one of box, cylinder, sphere, mesh "
                         "inside <geometry>"),
    "truncated XML": (("</robot>", ""),
                      "line 200: not well-formed XML: no element found; expected a URDF (XML) file"),
    "external entity": (('<?xml version="1.0"?>', '<?xml version="1.0"?>\n<!DOCTYPE robot [<!ENTITY x SYSTEM '
                                                  '"file:///etc/passwd">]>'),
                        "a <!DOCTYPE> declaration is not allowed; expected a plain URDF without DTD or entities"),
}
URDF_CASES_IN_YAML = {  # URDF defects found when the descriptor is checked against it: robot.yaml is named
    "mimic of a joint that does not exist": ((L_THUMB_MIMIC, '<mimic joint="thumb_j1" multiplier="1.2" offset="0.05"/>'),
                                             "hands.left: URDF mimic joint 'l_thumb_j2' follows 'thumb_j1', which is "
                                             "not a joint of twoarm.urdf; did you mean "),
    "mimic past its joint's limits": ((L_THUMB_MIMIC, '<mimic joint="l_thumb_j1" multiplier="2.0" offset="0.05"/>'),
                                      "hands.left: URDF mimic joint 'l_thumb_j2' = 2 * 'l_thumb_j1' + 0.05 reaches "
                                      "[0.05, 3.05] over the range [0, 1.5] of 'l_thumb_j1', outside its own limits "
                                      "[0, 2] in twoarm.urdf; expected a coupling that stays within them (or tighter "
                                      "limits for 'l_thumb_j1')"),
    # every joint fits, but the root is turned 90° (y forward): the person would be mapped rotated onto it
    "root frame not REP-103": (('<origin xyz="0 0 0.5" rpy="0 0 0"/>', '<origin xyz="0 0 0.5" rpy="0 0 1.5707963"/>'),
                               "arms.left.frames.shoulder: 'l_shoulder' is at (-0.200, 0.000, 0.800) m and the right "
                               "arm's shoulder 'r_shoulder' at (0.200, 0.000, 0.800) m at the neutral pose, in the "
                               "root frame of twoarm.urdf; expected the left shoulder at larger y than the right: the "
                               "root frame should follow REP-103, x forward, y left, z up"),
}


@pytest.mark.parametrize("case", URDF_CASES)
def test_urdf_mutation_is_refused(case, tmp_path, capfd):
    (old, new), expected = URDF_CASES[case]
    folder = _robot(tmp_path, urdf_text=_sub(URDF_TEXT, old, new))
    assert _refused(folder, capfd, "twoarm.urdf") == expected


@pytest.mark.parametrize("case", URDF_CASES_IN_YAML)
def test_urdf_defect_seen_by_the_descriptor_is_refused(case, tmp_path, capfd):
    (old, new), expected = URDF_CASES_IN_YAML[case]
    folder = _robot(tmp_path, urdf_text=_sub(URDF_TEXT, old, new))
    assert _refused(folder, capfd, "robot.yaml").startswith(expected)


def test_mimic_that_does_not_exist_says_so_and_suggests_the_joint(tmp_path, capfd):
    folder = _robot(tmp_path, urdf_text=_sub(URDF_TEXT, L_THUMB_MIMIC, L_THUMB_MIMIC.replace("l_thumb_j1", "thumb_j1")))
    message = _refused(folder, capfd, "robot.yaml")
    assert "not actuated" not in message and "under hands.*.joints" not in message
    assert "did you mean 'r_thumb_j1', 'l_thumb_j1'" in message


# ---- meshes -------------------------------------------------------------------------------------------
MESH_LINK = '<link name="l_wrist"><visual><geometry><mesh filename="package://twoarm_description/meshes/wrist.stl"/>' \
            '</geometry></visual></link>'


def _mesh_robot(root: Path) -> Path:
    return _robot(root, urdf_text=_sub(URDF_TEXT, '<link name="l_wrist"></link>', MESH_LINK))


def test_missing_mesh_names_the_link_and_the_paths_tried(tmp_path, capfd, monkeypatch):
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    folder = _mesh_robot(tmp_path)
    message = _refused(folder, capfd, "twoarm.urdf")
    assert message.startswith(f"link 'l_wrist': <visual> mesh 'package://twoarm_description/meshes/wrist.stl' not "
                              f"found (tried {folder / 'meshes/wrist.stl'}, ")
    assert message.endswith("; expected the file there, or its package folder on ROS_PACKAGE_PATH")


@pytest.mark.parametrize("layout", ["robot folder", "package folder above", "ROS_PACKAGE_PATH"])
def test_package_mesh_resolves_the_usual_ways(layout, tmp_path, capfd, monkeypatch):
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    if layout == "robot folder":  # package://twoarm_description/meshes/x -> <robot folder>/meshes/x
        folder = _mesh_robot(tmp_path)
        mesh = folder / "meshes" / "wrist.stl"
    elif layout == "package folder above":  # <...>/twoarm_description/{robot/, meshes/}
        folder = _mesh_robot(tmp_path / "twoarm_description")
        mesh = tmp_path / "twoarm_description" / "meshes" / "wrist.stl"
    else:
        folder = _mesh_robot(tmp_path / "elsewhere")
        mesh = tmp_path / "share" / "twoarm_description" / "meshes" / "wrist.stl"
        monkeypatch.setenv("ROS_PACKAGE_PATH", f"/nonexistent{os.pathsep}{tmp_path / 'share'}")
    mesh.parent.mkdir(parents=True)
    mesh.write_text("solid wrist\nendsolid wrist\n")
    assert _validate(folder, capfd) == (0, "ok: twoarm\n")


def test_ik_needs_no_mesh(tmp_path):
    pytest.importorskip("placo")
    from dextele.retarget.ik import IKRetargeter

    retargeter = IKRetargeter(load_descriptor(_mesh_robot(tmp_path)))  # the mesh file does not exist
    assert retargeter.neutral.shape == (12,)


# ---- hangs and sizes (subprocess, bounded time) --------------------------------------------------------
def _cli_in_subprocess(folder: Path, timeout: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dextele.cli", "robots", "validate", str(folder)],
                          capture_output=True, text=True, timeout=timeout)


def _one_line_refusal(out: subprocess.CompletedProcess, file: Path) -> str:
    assert out.returncode == 2 and out.stdout == "", (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {file}: "), out.stderr
    return lines[0][len(f"Error: {file}: "):]


def test_hang_cases_end_in_time(tmp_path):
    cycle = _robot(tmp_path / "cycle", urdf_text=_sub(URDF_TEXT, '<parent link="base"/>\n    <child link="torso"/>',
                                                      '<parent link="l_wrist"/>\n    <child link="torso"/>'))
    mimic_cycle = _robot(tmp_path / "mimic", urdf_text=_sub(
        _sub(URDF_TEXT, L_THUMB_MIMIC, '<mimic joint="l_index_j2"/>'),
        '<mimic joint="l_index_j1" multiplier="1.2" offset="0.05"/>', '<mimic joint="l_thumb_j2"/>'))
    big_yaml = _robot(tmp_path / "big_yaml")  # 11 MB of capsules: 5 minutes for the pure-Python loader
    capsule = "    - {link: l_forearm, a: [0, 0, 0], b: [0, 0, -0.22], radius: 0.03, group: left_arm}\n"
    (big_yaml / "robot.yaml").write_text(YAML_TEXT + capsule * 130_000)
    fifo = _robot(tmp_path / "fifo")  # opening a pipe for reading blocks until someone writes
    (fifo / "robot.yaml").unlink()
    os.mkfifo(fifo / "robot.yaml")
    big_urdf = _robot(tmp_path / "big_urdf")
    (big_urdf / "twoarm.urdf").write_text(_sub(URDF_TEXT, "</robot>", "<!--" + "x" * (17 << 20) + "-->\n</robot>"))

    assert "part of a cycle" in _one_line_refusal(_cli_in_subprocess(cycle), cycle / "twoarm.urdf")
    assert _one_line_refusal(_cli_in_subprocess(mimic_cycle), mimic_cycle / "robot.yaml") == (
        "hands.left: URDF mimic joint 'l_thumb_j2' is part of a mimic cycle l_thumb_j2 -> l_index_j2 -> l_thumb_j2; "
        "expected each chain of mimics to end at an actuated joint")
    size = (big_yaml / "robot.yaml").stat().st_size
    assert _one_line_refusal(_cli_in_subprocess(big_yaml), big_yaml / "robot.yaml") == (
        f"file size: {size} bytes; expected at most 1048576 bytes (1 MiB) for a robot.yaml")
    assert _one_line_refusal(_cli_in_subprocess(fifo), fifo / "robot.yaml") == (
        "not a regular file; expected a robot.yaml file")
    size = (big_urdf / "twoarm.urdf").stat().st_size
    assert _one_line_refusal(_cli_in_subprocess(big_urdf), big_urdf / "twoarm.urdf") == (
        f"file size: {size} bytes; expected at most 16777216 bytes (16 MiB) for a URDF")


# ---- hypothesis: random values, keys and URDF attributes ---------------------------------------------
BASE = yaml.safe_load(YAML_TEXT)
HOSTILE_NUMBERS = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e300, -1.0, 0.0, 1e-300, 2.5, -2.5]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-10 ** 30, max_value=10 ** 30),
)
NUMERIC_FIELDS = (
    [("arms", side, "hand_rotation_rpy", i) for side in ("left", "right") for i in range(3)]
    + [("limits", "l_el_pitch", i) for i in range(2)]
    + [("collision", "capsules", k, p, i) for k in range(2) for p in ("a", "b") for i in range(3)]
    + [("collision", "capsules", k, "radius") for k in range(2)]
    + [("neutral", joint) for joint in ("l_sh_pitch", "l_el_pitch", "r_wr_yaw", "l_thumb_j1")]
    + [("max_velocity", "scale"), ("max_velocity", "default"), ("max_acceleration", "joints", "l_sh_roll")]
)


def _set(data, path, value) -> None:
    """``data[path[0]][path[1]]... = value``, creating missing mappings on the way."""
    for key in path[:-1]:
        data = data.setdefault(key, {}) if isinstance(data, dict) else data[key]
    data[path[-1]] = value


def _listify(data):
    """Tuples (hand_rotation_rpy and the like) back to lists, so that yaml.safe_dump writes plain YAML."""
    if isinstance(data, dict):
        return {k: _listify(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_listify(v) for v in data]
    return data


def _key_paths(data, prefix=()):
    """Every path to a mapping key in the descriptor data."""
    out = []
    if isinstance(data, dict):
        for key, value in data.items():
            out.append(prefix + (key,))
            out += _key_paths(value, prefix + (key,))
    elif isinstance(data, list):
        for i, value in enumerate(data):
            out += _key_paths(value, prefix + (i,))
    return out


def _fresh(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("case")


@HYPOTHESIS
@given(field=st.sampled_from(NUMERIC_FIELDS), value=HOSTILE_NUMBERS)
def test_random_numbers_in_robot_yaml(field, value, tmp_path_factory, capfd):
    data = _listify(BASE)
    data.setdefault("neutral", {})
    _set(data, field, value)
    folder = _robot(_fresh(tmp_path_factory), yaml_text=yaml.safe_dump(data, sort_keys=False))
    code = _accepted_or_refused(folder, capfd)
    if isinstance(value, float) and not math.isfinite(value):
        assert code == 2


@HYPOTHESIS
@given(path=st.sampled_from(_key_paths(BASE)), action=st.sampled_from(["delete", "rename"]),
       suffix=st.text(alphabet="abcxyz_-0123456789", min_size=1, max_size=4))
def test_random_key_deletions_and_renames(path, action, suffix, tmp_path_factory, capfd):
    data = _listify(BASE)
    parent = data
    for key in path[:-1]:
        parent = parent[key]
    value = parent.pop(path[-1])
    if action == "rename":
        parent[f"{path[-1]}{suffix}"] = value
    folder = _robot(_fresh(tmp_path_factory), yaml_text=yaml.safe_dump(data, sort_keys=False))
    code = _accepted_or_refused(folder, capfd)
    if action == "rename" and path[0] not in ("neutral", "limits"):  # a renamed field is an unknown field
        assert code == 2


NUMERIC_ATTRIBUTE = re.compile(r'\b(xyz|rpy|lower|upper|effort|velocity|multiplier|offset|radius|length)="([^"]*)"')
ATTRIBUTES = [(m.start(2), m.end(2)) for m in NUMERIC_ATTRIBUTE.finditer(URDF_TEXT)]


@HYPOTHESIS
@given(where=st.sampled_from(ATTRIBUTES),
       text=st.one_of(st.sampled_from(["nan", "inf", "-inf", "1e400", "1e308", "-1e308", "", "abc", "1 2", "0 0 0",
                                       "1_0", "0x10", "-0", "1e-320", "1 0 0 0", "  3  ", "0\t0 1", "+.5e-1"]),
                      HOSTILE_NUMBERS.map(repr)))
def test_random_urdf_attributes(where, text, tmp_path_factory, capfd):
    start, end = where
    folder = _robot(_fresh(tmp_path_factory), urdf_text=URDF_TEXT[:start] + text + URDF_TEXT[end:])
    _accepted_or_refused(folder, capfd)


# ---- plugins: one broken plugin, switched off -------------------------------------------------------
def _distribution(site: Path, name: str, init: str) -> None:
    """An installed distribution ``dextele-<name>`` whose entry point is the module ``<name>_dextele``."""
    (site / f"{name}_dextele").mkdir(parents=True)
    (site / f"{name}_dextele" / "__init__.py").write_text(textwrap.dedent(init))
    info = site / f"dextele_{name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: dextele-{name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[dextele]\n{name} = {name}_dextele\n")
    (info / "RECORD").write_text("")


@pytest.fixture
def plugin_env(tmp_path, monkeypatch):
    """A folder to install distributions into (on sys.path), no robot path, nothing switched off."""
    from dextele.plugins import clear_cache

    monkeypatch.delenv("DEXTELE_ROBOT_PATH", raising=False)
    monkeypatch.delenv("DEXTELE_DISABLE_PLUGINS", raising=False)
    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    clear_cache()
    yield site
    clear_cache()


def _cli(*args) -> tuple[int, str]:
    result = CliRunner().invoke(cli, list(args))
    return result.exit_code, result.output


def test_broken_plugin_names_the_switch_and_the_switch_works(plugin_env, monkeypatch):
    _distribution(plugin_env, "broken", 'raise RuntimeError("boom")\n')
    assert _cli("robots", "list") == (2, "Error: entry point 'broken' of dextele-broken: cannot load 'broken_dextele': "
                                         "boom; to run without it, set DEXTELE_DISABLE_PLUGINS=dextele-broken\n")
    monkeypatch.setenv("DEXTELE_DISABLE_PLUGINS", "dextele-broken")
    code, output = _cli("robots", "list")
    assert code == 0 and "yumi" in output, output


def test_plugin_hook_that_raises_names_the_switch(plugin_env, monkeypatch):
    _distribution(plugin_env, "raising", '''
        from dextele import hookimpl

        @hookimpl
        def dextele_grasp_policies():
            raise KeyError("no config")
        ''')
    assert _cli("plugins") == (2, "Error: entry point dextele-raising: dextele_grasp_policies failed: 'no config'; to "
                                  "run without it, set DEXTELE_DISABLE_PLUGINS=dextele-raising\n")
    monkeypatch.setenv("DEXTELE_DISABLE_PLUGINS", "raising")  # the entry point's name works too
    assert _cli("plugins")[0] == 0


def test_plugin_hook_with_parameters_its_spec_lacks_names_the_switch(plugin_env):
    """pluggy refuses the implementation when the plugin is registered; the registry says which plugin and how to
    switch it off, in one line."""
    _distribution(plugin_env, "argy", '''
        from dextele import hookimpl

        @hookimpl
        def dextele_grasp_policies(hand):
            return {}
        ''')
    code, output = _cli("plugins")
    assert code == 2 and output.count("\n") == 1, output
    assert output.startswith("Error: entry point dextele-argy: "), output
    assert "dextele_grasp_policies(hand) Argument(s) {'hand'} are declared in the hookimpl" in output, output
    assert output.endswith("; to run without it, set DEXTELE_DISABLE_PLUGINS=dextele-argy\n"), output


def test_unreadable_robot_folder_and_invalid_robot_can_be_switched_off(plugin_env, tmp_path, monkeypatch):
    from dextele.errors import PluginError
    from dextele.plugins import build_registry

    unreadable = _robot(tmp_path / "a")
    (unreadable / "robot.yaml").write_bytes(b"name: \xff\n")
    with pytest.raises(PluginError) as info:
        build_registry([unreadable])
    assert str(info.value) == (f"{unreadable / 'robot.yaml'}: line 1: byte 0xff is not valid UTF-8; expected a "
                               f"UTF-8 text file; to run without it, set DEXTELE_DISABLE_PLUGINS=robot")
    monkeypatch.setenv("DEXTELE_DISABLE_PLUGINS", "robot, mpc-casadi")
    registry = build_registry([unreadable])
    assert "twoarm" not in registry.names("robot") and "yumi" in registry.names("robot")
    assert "mpc-casadi" not in registry.names("grasp_policy") and "mpc-rf" in registry.names("grasp_policy")

    invalid = _robot(tmp_path / "b", yaml_text=_sub(YAML_TEXT, NEUTRAL, "neutral: {l_sh_pitch: 9}\nlimits:"))
    monkeypatch.delenv("DEXTELE_DISABLE_PLUGINS")
    code, output = _cli("robots", "list", "--robot-path", str(invalid))
    assert code == 2 and output.endswith("; to list the other robots, set DEXTELE_DISABLE_PLUGINS=twoarm\n")
    monkeypatch.setenv("DEXTELE_DISABLE_PLUGINS", "twoarm")
    code, output = _cli("robots", "list", "--robot-path", str(invalid))
    assert code == 0 and "twoarm" not in output and "yumi" in output
