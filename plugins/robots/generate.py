"""The built-in robots, generated from facts: arm chains, torsos, hand mounts -> URDF + robot.yaml.

Each robot folder under ``plugins/robots/<name>/`` holds files generated here (the URDF and
``robot.yaml``) next to a hand-written ``README.md`` and a rendered ``preview.png``. Regenerate with::

    python -m dextele_plugins.robots.generate            # rewrite the generated files
    python -m dextele_plugins.robots.generate --check    # exit 1 if a committed file is out of date

Where the numbers come from (each robot's README says more):

- ``yumi``: arm joint origins, axes and limits of ABB YuMi IRB 14000 from OrebroUniversity/yumi
  ``yumi_description/urdf/yumi.urdf`` (fb7f57d, BSD); hand orientation at the flange from the Inspire-hand
  YuMi of the Sign-dataset papers (Tiantiansayhi/Robust-Real-time-Motion-Retargeting-via-Neural-Latent-
  Prediction, ``yumi_with_hands.urdf``, 25fd057, MIT).
- ``unitree-h1``: torso-to-wrist chains and hand mounts of unitreerobotics/xr_teleoperate
  ``assets/h1/h1_with_hand.urdf`` (d1510db, Apache-2.0); legs left out, torso joint fixed.
- ``rmc-da``: two Realman RM65 arms (RealManRobot/ros2_rm_robot ``rm_65.urdf``, 1d34de0) on a torso whose
  shoulder placement is the project's choice.
- Hands: :mod:`dextele_plugins.robots.inspire_hand`, one description for all three.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from dextele.geometry import matrix_to_rpy, rpy_to_matrix
from dextele.robot.parts.urdf import Joint, Limit, UrdfBuilder, box, fmt, rod, sphere
from dextele_plugins.robots import ROBOTS_DIR
from dextele_plugins.robots import inspire_hand as ih

SIDES = ("left", "right")


@dataclass(frozen=True)
class ArmJoint:
    """One revolute arm joint and the link it moves.

    Attributes:
        name, parent, child: URDF names.
        xyz, rpy: Joint origin in the parent link [m], [rad].
        axis: Rotation axis in the child frame.
        limit: Lower/upper [rad], effort [N m], velocity [rad/s].
        radius: Radius [m] of the rod drawn from the child's origin to the next joint (also its capsule).
    """

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    limit: Limit
    radius: float


@dataclass(frozen=True)
class ArmMount:
    """An arm: its joints (chain order), descriptor frames, flange rod and hand mount."""

    joints: list[ArmJoint]
    shoulder: str
    elbow: str
    wrist: str
    flange_tip: tuple[float, float, float]  # end of the last link's rod, in the flange frame [m]
    hand_xyz: tuple[float, float, float]    # hand base in the flange frame [m]
    hand_rpy: tuple[float, float, float]    # [rad]
    hand_mount_joint: str


@dataclass
class RobotFacts:
    """Everything a built-in robot's files are generated from."""

    name: str
    urdf_file: str
    description: str
    urdf_comment: str
    root: str
    body: Callable[[UrdfBuilder], None]   # adds the root/torso links (and fixed joints)
    arms: dict[str, ArmMount]
    neutral: dict[str, dict[str, float]]  # side -> arm joint -> [rad]
    yaml_header: str


# --------------------------------------------------------------------------------------------------
# URDF composition
# --------------------------------------------------------------------------------------------------
def _arm_segments(arm: ArmMount) -> dict[str, tuple[tuple[float, ...], tuple[float, ...], float]]:
    """Per arm link the rod ``(a, b, radius)`` in its own frame: origin -> next joint origin."""
    out = {}
    for i, j in enumerate(arm.joints):
        end = arm.joints[i + 1].xyz if i + 1 < len(arm.joints) else arm.flange_tip
        out[j.child] = ((0.0, 0.0, 0.0), tuple(end), j.radius)
    return out


def build_urdf(facts: RobotFacts) -> str:
    """The URDF text of a built-in robot."""
    b = UrdfBuilder(facts.name, comment=facts.urdf_comment)
    facts.body(b)
    arm_colour = b.material(f"{facts.name}_arm", (0.85, 0.85, 0.87, 1.0))
    joint_colour = b.material(f"{facts.name}_joint", (0.35, 0.40, 0.48, 1.0))
    for side in SIDES:
        arm = facts.arms[side]
        segments = _arm_segments(arm)
        for j in arm.joints:
            a, e, r = segments[j.child]
            shapes = rod(a, e, r, material=arm_colour, caps=False) + [sphere(r * 1.08, a, material=joint_colour)]
            b.link(j.child, shapes, mass=round(0.3 + 4.0 * float(np.linalg.norm(e)), 3))
            b.joint(Joint(j.name, "revolute", j.parent, j.child, j.xyz, j.rpy, axis=j.axis, limit=j.limit))
        ih.add_inspire_hand(b, side, parent=arm.wrist, xyz=arm.hand_xyz, rpy=arm.hand_rpy,
                            mount_joint=arm.hand_mount_joint)
    return b.to_string()


# --------------------------------------------------------------------------------------------------
# robot.yaml composition
# --------------------------------------------------------------------------------------------------
def hand_rotation_rpy(arm: ArmMount, side: str) -> tuple[float, float, float]:
    """``R_wrist_hand`` as rpy: the hand mount rotation times the hand frame in the hand base."""
    return matrix_to_rpy(rpy_to_matrix(arm.hand_rpy) @ ih.R_BASE_HAND[side])


def _flow(values) -> str:
    return "[" + ", ".join(fmt(v) for v in values) + "]"


def build_yaml(facts: RobotFacts) -> str:
    """The ``robot.yaml`` text of a built-in robot (commented)."""
    lines = [facts.yaml_header.rstrip(), f"name: {facts.name}", f"description: {facts.description}",
             "# The URDF next to this file, generated from the same facts. To use a vendor URDF with meshes,",
             "# point this at it: every joint and link named below must exist there with the same meaning.",
             f"urdf: {facts.urdf_file}", "",
             "# Per arm: the actuated joints from the torso to the flange in chain order; the links matched to",
             "# the human shoulder, elbow and wrist (the wrist is the flange the hand is mounted on); and",
             "# hand_rotation_rpy = R_wrist_hand (roll, pitch, yaw [rad]), so that R_root_wrist @ R_wrist_hand is",
             "# the human hand frame: x wrist -> middle knuckle, y pinky knuckle -> index knuckle, z = x cross y.",
             "arms:"]
    for side in SIDES:
        arm = facts.arms[side]
        lines += [f"  {side}:",
                  f"    joints: [{', '.join(j.name for j in arm.joints)}]",
                  f"    frames: {{shoulder: {arm.shoulder}, elbow: {arm.elbow}, wrist: {arm.wrist}}}",
                  f"    hand_rotation_rpy: {_flow(hand_rotation_rpy(arm, side))}"]
    lines += ["", "# Per hand (Inspire RH56, plugins/robots/inspire_hand.py): the 6 actuated joints in the",
              "# hand's actuator order [pinky, ring, middle, index, thumb_bend, thumb_rotate]; the 6 coupled",
              "# joints follow the URDF's <mimic> tags (xr_teleoperate couplings). Per finger: base = knuckle",
              "# link, middle = link at the middle joint (vertex of the three-point angle), tip = fingertip.",
              "hands:"]
    for side in SIDES:
        lines += [f"  {side}:", f"    joints: [{', '.join(ih.actuated_joints(side))}]", "    fingers:"]
        for finger, ff in ih.finger_frames(side).items():
            lines.append(f"      {finger}: {{base: {ff['base']}, middle: {ff['middle']}, tip: {ff['tip']}}}")
    hm = ih.HAND_MODEL
    gp = {**hm["grasp_pose"], "rotation_rpy": ih.grasp_rotation_rpy()}
    lines += ["", "# The hand model the grasp simulation, the force model and the grasp policies use (both hands):",
              "# actuator names in hands.<side>.joints order, the gripping (force-controlled) ones, the approach",
              "# pre-shape [rad], the drivers' force limit [g] and lever arm [m] (reading = torque / lever / g),",
              "# the servo stiffness (limit reached this far [rad] beyond the measured angle), where the grasp",
              "# scene holds the hand [m, rad] and the fitted force model (dextele grasp collect + fit).",
              "hand_model:", f"  name: {hm['name']}", f"  actuators: [{', '.join(hm['actuators'])}]",
              f"  grip: [{', '.join(hm['grip'])}]",
              "  preshape: {" + ", ".join(f"{k}: {fmt(v)}" for k, v in hm["preshape"].items()) + "}",
              f"  force_limit_g: {fmt(hm['force_limit_g'])}", f"  force_lever_m: {fmt(hm['force_lever_m'])}",
              f"  squeeze_at_limit_rad: {fmt(hm['squeeze_at_limit_rad'])}",
              "  grasp_pose: {" + ", ".join(f"{k}: {_flow(v) if isinstance(v, tuple) else fmt(v)}"
                                           for k, v in gp.items()) + "}",
              "  force_model: force_model.pkl"]
    lines += ["", "# The safe pose [rad]: arms hanging relaxed beside the torso, elbows slightly bent, hands open",
              "# (hand joints at 0). Joints not listed are 0."]
    entries = [f"  {joint}: {fmt(value)}" for side in SIDES for joint, value in facts.neutral[side].items()]
    lines += ["neutral:"] + entries if entries else ["neutral: {}"]
    lines += ["", "# Self-collision capsules (segment a-b in the link frame [m], radius [m]). Groups: left_arm,",
              "# right_arm, left_hand, right_hand; the default pairs check each arm/hand against the other side.",
              "collision:", "  capsules:"]
    for side in SIDES:
        arm = facts.arms[side]
        for link, (a, e, r) in _arm_segments(arm).items():
            lines.append(f"    - {{link: {link}, a: {_flow(a)}, b: {_flow(e)}, radius: {fmt(r)}, group: {side}_arm}}")
        for link, a, e, r in ih.collision_capsules(side):
            lines.append(f"    - {{link: {link}, a: {_flow(a)}, b: {_flow(e)}, radius: {fmt(r)}, group: {side}_hand}}")
    lines += ["", "# Retargeting checkpoints shipped in this folder, per method (trained with the commands in",
              "# docs/retargeting.md); without an entry a method starts from an untrained model.",
              "checkpoints:"] + [f"  {method}: {file}" for method, file in builtin_checkpoints(facts.name).items()]
    return "\n".join(lines) + "\n"


def builtin_checkpoints(name: str) -> dict[str, str]:
    """Method name -> checkpoint file (in the robot's folder) of a built-in robot."""
    return {"sag-gcn": f"{name}.pt", "nlo": f"{name}-nlo.pt"}


# --------------------------------------------------------------------------------------------------
# YuMi
# --------------------------------------------------------------------------------------------------
_YUMI_J1 = {"left": ((0.05355, 0.0725, 0.41492), (0.9781, -0.5716, 2.3180)),
            "right": ((0.05355, -0.0725, 0.41492), (-0.9795, -0.5682, -2.3155))}
# (joint suffix, child link suffix, origin xyz, origin rpy, lower, upper, rod radius); joint_7 is the
# third joint of the chain, as in yumi.urdf.
_YUMI_CHAIN = [
    ("1", "1", None, None, -2.94087978961, 2.94087978961, 0.045),
    ("2", "2", (0.03, 0.0, 0.1), (1.57079632679, 0.0, 0.0), -2.50454747661, 0.759218224618, 0.043),
    ("7", "3", (-0.03, 0.17283, 0.0), (-1.57079632679, 0.0, 0.0), -2.94087978961, 2.94087978961, 0.04),
    ("3", "4", (-0.04188, 0.0, 0.07873), (1.57079632679, -1.57079632679, 0.0), -2.15548162621, 1.3962634016, 0.038),
    ("4", "5", (0.0405, 0.16461, 0.0), (-1.57079632679, 0.0, 0.0), -5.06145483078, 5.06145483078, 0.035),
    ("5", "6", (-0.027, 0.0, 0.10039), (1.57079632679, 0.0, 0.0), -1.53588974176, 2.40855436775, 0.032),
    ("6", "7", (0.027, 0.029, 0.0), (-1.57079632679, 0.0, 0.0), -3.99680398707, 3.99680398707, 0.03),
]
# The Sign-dataset YuMi hand at link_7: hand base = Rz(3.1415), palm frame ("Link111") offset and
# rotation, and knuckle origins (index = Link1, middle = Link2, pinky = Link4) in that palm frame.
_SIGN_HAND = {
    "left": {"palm": ((-0.0085, -0.019, 0.0404), (3.1415, 0.0, -1.5707)),
             "index": (0.0068852, -0.0077547, -0.08206), "middle": (-0.012436, -0.0077547, -0.082423),
             "pinky": (-0.050841, -0.0077547, -0.08041)},
    "right": {"palm": ((-0.0085, 0.018, 0.0404), (1.5707, -1.5707, 0.0)),
              "index": (0.08225, -0.0077547, -0.0040172), "middle": (0.081939, -0.0077547, 0.015305),
              "pinky": (0.078587, -0.0077547, 0.053617)},
}


def _sign_hand_frame_at_flange(side: str) -> np.ndarray:
    """[3, 3] the human hand frame of the Sign-dataset YuMi hand, in yumi_link_7 (from its knuckles)."""
    s = _SIGN_HAND[side]
    R_flange_palm = rpy_to_matrix((0.0, 0.0, 3.1415)) @ rpy_to_matrix(s["palm"][1])
    p_palm = rpy_to_matrix((0.0, 0.0, 3.1415)) @ np.asarray(s["palm"][0])
    at = {k: p_palm + R_flange_palm @ np.asarray(s[k]) for k in ("index", "middle", "pinky")}
    x = at["middle"] / np.linalg.norm(at["middle"])
    y = at["index"] - at["pinky"]
    y = y - x * (x @ y)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _yumi_hand_rpy(side: str) -> tuple[float, float, float]:
    """Mount rotation of our hand base at link_7 so that its hand frame equals the Sign-dataset hand's."""
    R = _sign_hand_frame_at_flange(side) @ ih.R_BASE_HAND[side].T
    return tuple(round(v, 6) for v in matrix_to_rpy(R))


def _yumi_arm(side: str) -> ArmMount:
    s = side[0]
    joints = []
    for jn, ln, xyz, rpy, lo, hi, r in _YUMI_CHAIN:
        if xyz is None:
            xyz, rpy = _YUMI_J1[side]
        parent = "yumi_body" if jn == "1" else joints[-1].child
        joints.append(ArmJoint(f"yumi_joint_{jn}_{s}", parent, f"yumi_link_{ln}_{s}", xyz, rpy, (0, 0, 1),
                               Limit(lo, hi, effort=300.0, velocity=3.14159265359), r))
    return ArmMount(joints, shoulder=f"yumi_link_2_{s}", elbow=f"yumi_link_4_{s}", wrist=f"yumi_link_7_{s}",
                    flange_tip=(0.0, 0.0, 0.008), hand_xyz=(0.0, 0.0, 0.0), hand_rpy=_yumi_hand_rpy(side),
                    hand_mount_joint=f"yumi_link_7_{s}_hand_joint")


def _yumi_body(b: UrdfBuilder) -> None:
    grey = b.material("yumi_body", (0.55, 0.56, 0.58, 1.0))
    dark = b.material("yumi_dark", (0.22, 0.22, 0.24, 1.0))
    b.link("yumi_base_link")
    b.link("yumi_body", [box((0.40, 0.50, 0.08), (-0.04, 0.0, 0.04), material=dark),
                         box((0.22, 0.30, 0.33), (-0.08, 0.0, 0.245), material=grey),
                         box((0.16, 0.20, 0.12), (0.0, 0.0, 0.40), rpy=(0.0, 0.35, 0.0), material=grey),
                         box((0.12, 0.16, 0.10), (-0.10, 0.0, 0.50), material=dark)], mass=20.0)
    b.joint(Joint("yumi_base_link_to_body", "fixed", "yumi_base_link", "yumi_body"))


# --------------------------------------------------------------------------------------------------
# Unitree H1 (upper body)
# --------------------------------------------------------------------------------------------------
def _h1_arm(side: str) -> ArmMount:
    m = 1.0 if side == "left" else -1.0
    roll_lim = (-0.34, 3.11) if side == "left" else (-3.11, 0.34)
    yaw_lim = (-1.3, 4.45) if side == "left" else (-4.45, 1.3)
    wrist = 3.0543261909900767
    spec = [
        ("shoulder_pitch", "torso_link", (0.0055, m * 0.15535, 0.42999), (m * 0.43633, 0.0, 0.0), (0, 1, 0),
         (-2.87, 2.87), 40.0, 9.0, 0.045),
        ("shoulder_roll", None, (-0.0055, m * 0.0565, -0.0165), (-m * 0.43633, 0.0, 0.0), (1, 0, 0),
         roll_lim, 40.0, 9.0, 0.045),
        ("shoulder_yaw", None, (0.0, 0.0, -0.1343), (0.0, 0.0, 0.0), (0, 0, 1), yaw_lim, 18.0, 20.0, 0.04),
        ("elbow", None, (0.0185, 0.0, -0.198), (0.0, 0.0, 0.0), (0, 1, 0), (-1.25, 2.61), 18.0, 20.0, 0.035),
        ("hand", None, (0.2605, 0.0, -0.0185), (0.0, 0.0, 0.0), (1, 0, 0), (-wrist, wrist), 18.0, 20.0, 0.03),
    ]
    joints = []
    for stem, parent, xyz, rpy, axis, (lo, hi), eff, vel, r in spec:
        parent = parent or joints[-1].child
        joints.append(ArmJoint(f"{side}_{stem}_joint", parent, f"{side}_{stem}_link", xyz, rpy, axis,
                               Limit(lo, hi, effort=eff, velocity=vel), r))
    hand_rpy = (0.0, 0.0, 1.5707963267948966) if side == "left" else (3.141592653589793, 0.0, -1.5707963267948966)
    return ArmMount(joints, shoulder=f"{side}_shoulder_roll_link", elbow=f"{side}_elbow_link",
                    wrist=f"{side}_hand_link", flange_tip=(0.003, 0.0, 0.0), hand_xyz=(0.003, 0.0, 0.0),
                    hand_rpy=hand_rpy, hand_mount_joint=f"{ih.PREFIX[side]}base_link_joint")


def _h1_body(b: UrdfBuilder) -> None:
    dark = b.material("h1_dark", (0.15, 0.15, 0.17, 1.0))
    grey = b.material("h1_grey", (0.60, 0.62, 0.65, 1.0))
    b.link("pelvis", [box((0.14, 0.26, 0.12), (0.0, 0.0, -0.04), material=dark)], mass=5.39)
    b.link("torso_link", [box((0.17, 0.27, 0.36), (0.0, 0.0, 0.26), material=grey),
                          box((0.12, 0.20, 0.10), (0.0, 0.0, 0.06), material=dark),
                          box((0.06, 0.06, 0.12), (0.02, 0.0, 0.50), material=grey),
                          box((0.10, 0.11, 0.14), (0.03, 0.0, 0.62), material=dark)], mass=17.8)
    b.joint(Joint("torso_joint", "fixed", "pelvis", "torso_link"))


# --------------------------------------------------------------------------------------------------
# RMC-DA: two RM65 arms on a torso
# --------------------------------------------------------------------------------------------------
RMC_SHOULDER_HEIGHT = 0.50    # [m] arm mounting plates above the root (waist) frame
RMC_PLATE_Y = 0.06            # [m] mounting plates on the sides of a 0.12 m wide torso column
_RM65 = [  # (joint, child, origin xyz, origin rpy, lower, upper, rod radius); every axis is local z
    ("joint1", "link1", (0.0, 0.0, 0.2405), (0.0, 0.0, 0.0), -3.1, 3.1, 0.05),
    ("joint2", "link2", (0.0, 0.0, 0.0), (1.5708, -1.5708, 0.0), -2.268, 2.268, 0.045),
    ("joint3", "link3", (0.256, 0.0, 0.0), (0.0, 0.0, 1.5708), -2.355, 2.355, 0.04),
    ("joint4", "link4", (0.0, -0.21, 0.0), (1.5708, 0.0, 0.0), -3.1, 3.1, 0.037),
    ("joint5", "link5", (0.0, 0.0, 0.0), (-1.5708, 0.0, 0.0), -2.233, 2.233, 0.035),
    ("joint6", "link6", (0.0, -0.144, 0.0), (1.5708, 0.0, 0.0), -6.28, 6.28, 0.032),
]


def _rmc_arm(side: str) -> ArmMount:
    s = side[0]
    joints = []
    for jn, ln, xyz, rpy, lo, hi, r in _RM65:
        parent = f"{s}_base_link" if jn == "joint1" else joints[-1].child
        joints.append(ArmJoint(f"{s}_{jn}", parent, f"{s}_{ln}", xyz, rpy, (0, 0, 1),
                               Limit(lo, hi, effort=60.0, velocity=3.14), r))
    # Hand base: fingers along the flange's z (tool axis), palm towards the flange's -x.
    return ArmMount(joints, shoulder=f"{s}_link1", elbow=f"{s}_link3", wrist=f"{s}_link6",
                    flange_tip=(0.0, 0.0, 0.01), hand_xyz=(0.0, 0.0, 0.01), hand_rpy=(-1.5707963267948966, 0.0, 0.0),
                    hand_mount_joint=f"{s}_hand_mount_joint")


def _rmc_body(b: UrdfBuilder) -> None:
    dark = b.material("rmc_dark", (0.18, 0.19, 0.22, 1.0))
    white = b.material("rmc_white", (0.92, 0.92, 0.93, 1.0))
    b.link("base_link", [box((0.22, 0.12, RMC_SHOULDER_HEIGHT + 0.08), (0.0, 0.0, RMC_SHOULDER_HEIGHT / 2 - 0.04),
                             material=dark),
                         box((0.30, 0.36, 0.10), (0.0, 0.0, -0.08), material=dark),
                         box((0.05, 0.05, 0.08), (0.0, 0.0, RMC_SHOULDER_HEIGHT + 0.06), material=dark),
                         box((0.10, 0.10, 0.12), (0.02, 0.0, RMC_SHOULDER_HEIGHT + 0.14), material=white)], mass=25.0)
    for side, m in (("left", 1.0), ("right", -1.0)):
        s = side[0]
        # The arm's base z axis points sideways out of the torso (left +y, right -y).
        b.link(f"{s}_base_link", rod((0, 0, 0), (0, 0, 0.2405 - 0.05), 0.05, material=white, caps=False), mass=1.5)
        b.joint(Joint(f"{s}_base_joint", "fixed", "base_link", f"{s}_base_link",
                      (0.0, m * RMC_PLATE_Y, RMC_SHOULDER_HEIGHT), (-m * 1.5707963267948966, 0.0, 0.0)))


# --------------------------------------------------------------------------------------------------
# The registry of built-in robots
# --------------------------------------------------------------------------------------------------
def _yumi() -> RobotFacts:
    return RobotFacts(
        name="yumi", urdf_file="yumi.urdf",
        description="ABB YuMi IRB 14000, two 7-DOF arms, an Inspire RH56 hand at each flange",
        urdf_comment=("ABB YuMi IRB 14000 with Inspire RH56 hands, generated by dextele_plugins.robots.generate.\n"
                      "Arm joints: OrebroUniversity/yumi yumi_description/urdf/yumi.urdf (fb7f57d, BSD).\n"
                      "Hand orientation at the flange: Sign-dataset yumi_with_hands.urdf (25fd057, MIT).\n"
                      "Hands: see plugins/robots/inspire_hand.py. Shapes are the project's primitives."),
        root="yumi_base_link", body=_yumi_body, arms={s: _yumi_arm(s) for s in SIDES},
        neutral=YUMI_NEUTRAL,
        yaml_header=("# ABB YuMi IRB 14000 + Inspire RH56 hands. GENERATED by "
                     "`python -m dextele_plugins.robots.generate`\n"
                     "# from the facts in plugins/robots/generate.py; edit those, not this file.\n"
                     "# Root frame: yumi_base_link, x forward, y left, z up (floor of the robot's base)."))


def _h1() -> RobotFacts:
    return RobotFacts(
        name="unitree-h1", urdf_file="unitree_h1.urdf",
        description="Unitree H1 upper body (torso fixed, legs omitted), 4-DOF arms + wrist roll, Inspire hands",
        urdf_comment=("Unitree H1 upper body with Inspire hands, generated by dextele_plugins.robots.generate.\n"
                      "Arm joints and hand mounts: unitreerobotics/xr_teleoperate assets/h1/h1_with_hand.urdf\n"
                      "(d1510db, Apache-2.0); legs omitted, torso_joint fixed. Shapes are the project's primitives."),
        root="pelvis", body=_h1_body, arms={s: _h1_arm(s) for s in SIDES}, neutral=H1_NEUTRAL,
        yaml_header=("# Unitree H1 upper body + Inspire hands. GENERATED by "
                     "`python -m dextele_plugins.robots.generate`\n"
                     "# from the facts in plugins/robots/generate.py; edit those, not this file.\n"
                     "# Root frame: pelvis, x forward, y left, z up; the torso joint is fixed at 0."))


def _rmc_da() -> RobotFacts:
    return RobotFacts(
        name="rmc-da", urdf_file="rmc_da.urdf",
        description="dual-arm robot with two 6-DOF Realman RM65 arms on a torso, Inspire RH56 hands",
        urdf_comment=("RMC-DA-like dual-arm robot, generated by dextele_plugins.robots.generate.\n"
                      "Arm joints: Realman RM65 (RealManRobot/ros2_rm_robot rm_65.urdf, 1d34de0).\n"
                      "Torso and shoulder placement: the project's choice (see README.md). Shapes are primitives."),
        root="base_link", body=_rmc_body, arms={s: _rmc_arm(s) for s in SIDES}, neutral=RMC_NEUTRAL,
        yaml_header=("# Dual-arm RM65 robot (RMC-DA) + Inspire hands. GENERATED by "
                     "`python -m dextele_plugins.robots.generate`\n"
                     "# from the facts in plugins/robots/generate.py; edit those, not this file.\n"
                     "# Root frame: base_link at the waist, x forward, y left, z up."))


# Safe poses [rad]: upper arm hanging slightly out from the torso, forearm bent a little forward, fingers
# along the forearm, palm towards the body (found once by a bounded least-squares fit of those directions,
# rounded). Tests check they lie within the limits and put the wrist well below the shoulder.
YUMI_NEUTRAL = {
    "left": {"yumi_joint_1_l": -1.857, "yumi_joint_2_l": -2.183, "yumi_joint_7_l": 0.785, "yumi_joint_3_l": -0.717,
             "yumi_joint_4_l": -0.176, "yumi_joint_5_l": -0.203, "yumi_joint_6_l": 1.477},
    "right": {"yumi_joint_1_r": 1.852, "yumi_joint_2_r": -2.182, "yumi_joint_7_r": -0.793, "yumi_joint_3_r": -0.721,
              "yumi_joint_4_r": 0.134, "yumi_joint_5_r": -0.166, "yumi_joint_6_r": -1.428},
}
H1_NEUTRAL = {
    "left": {"left_shoulder_pitch_joint": 0.053, "left_shoulder_roll_joint": 0.268, "left_shoulder_yaw_joint": -0.374,
             "left_elbow_joint": 0.989, "left_hand_joint": -0.438},
    "right": {"right_shoulder_pitch_joint": 0.053, "right_shoulder_roll_joint": -0.268,
              "right_shoulder_yaw_joint": 0.374, "right_elbow_joint": 0.989, "right_hand_joint": 0.438},
}
RMC_NEUTRAL = {
    "left": {"l_joint1": 1.388, "l_joint2": -1.319, "l_joint3": -0.116, "l_joint4": -0.969, "l_joint5": -0.211,
             "l_joint6": 0.946},
    "right": {"r_joint1": -1.388, "r_joint2": -1.319, "r_joint3": -0.116, "r_joint4": 0.969, "r_joint5": -0.211,
              "r_joint6": -0.946},
}

BUILTIN: dict[str, Callable[[], RobotFacts]] = {"yumi": _yumi, "unitree-h1": _h1, "rmc-da": _rmc_da}


def generated_files(name: str) -> dict[str, str]:
    """File name -> text of every generated file of one built-in robot."""
    facts = BUILTIN[name]()
    return {facts.urdf_file: build_urdf(facts), "robot.yaml": build_yaml(facts)}


def regenerate(robots_dir: Optional[Path] = None, check: bool = False) -> list[Path]:
    """Write (or with ``check`` only compare) every built-in robot's generated files.

    Returns:
        The files whose committed text differs from the generated one (all written unless ``check``).
    """
    from dextele.io import atomic_write_text

    robots_dir = Path(ROBOTS_DIR if robots_dir is None else robots_dir)
    stale = []
    for name in BUILTIN:
        for file, text in generated_files(name).items():
            path = robots_dir / name / file
            if not path.is_file() or path.read_text() != text:
                stale.append(path)
                if not check:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    atomic_write_text(path, text)
    return stale


def main(argv: Optional[list[str]] = None) -> int:
    """Command line: regenerate, or ``--check`` that the committed files are up to date."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 if a file is out of date")
    parser.add_argument("--robots-dir", type=Path, default=None, help="where the robot folders live")
    args = parser.parse_args(argv)
    stale = regenerate(args.robots_dir, check=args.check)
    for path in stale:
        print(("out of date: " if args.check else "wrote: ") + str(path))
    return 1 if (args.check and stale) else 0


if __name__ == "__main__":
    sys.exit(main())
