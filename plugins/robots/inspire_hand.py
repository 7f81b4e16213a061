"""The Inspire RH56 dexterous hand, described once for every robot that carries it.

Facts (joint origins, axes, limits, mimic couplings, fingertip offsets) are numbers read from
unitreerobotics/xr_teleoperate ``assets/inspire_hand/inspire_hand_{left,right}.urdf`` (commit d1510db,
Apache-2.0); the same joint origins appear in that repository's ``assets/h1/h1_with_hand.urdf``. Geometry
is the project's own: a palm box, and a capsule-like rod (cylinder + end spheres) per finger link.

Mimic couplings come from that same source (thumb intermediate = 1.6 x thumb pitch, thumb distal =
2.4 x thumb pitch, finger intermediate = 1.0 x proximal). The references disagree (dex-urdf: 1.334 /
0.667 / 1.06399 q - 0.04545; MuJoCo Menagerie: 1.0 / 1.13 ...); xr_teleoperate's are used because its
file is also the source of every joint origin here, its mimic limits are consistent with its actuated
limits (0.5 x 1.6 = 0.8, 0.5 x 2.4 = 1.2, 1.7 x 1.0 = 1.7), and it is the model Unitree drives the real
hand with in teleoperation.

Hand base frame (root link ``{L_|R_}hand_base_link``): origin at the wrist mounting face, fingers
along -y, palm facing -x; the index finger lies on -z for the right hand and on +z for the left.

API (what the robots and the grasp simulation use)::

    from dextele_plugins.robots import inspire_hand as ih
    ih.ACTUATORS                  # ('pinky', 'ring', 'middle', 'index', 'thumb_bend', 'thumb_rotate')
    ih.actuated_joints("right")   # ['R_pinky_proximal_joint', ..., 'R_thumb_proximal_yaw_joint'], actuator order
    ih.ACTUATOR_JOINT["index"]    # 'index_proximal_joint' (name without the side prefix)
    ih.mimic_joints("right")      # [(joint, source, multiplier, offset), ...] the 6 coupled joints
    ih.collision_capsules("right") # [(link, a, b, radius), ...] palm + finger links, link frames [m]
    ih.joint_limits("right")      # {joint: (lower, upper)} [rad], all 12 movable joints
    ih.finger_frames("right")     # {'thumb': {'base': ..., 'middle': ..., 'tip': ...}, ...} link names
    ih.base_link("right")         # 'R_hand_base_link'
    ih.inspire_hand_urdf("right") # standalone URDF text: root = hand base, mimic tags, primitive shapes
    ih.add_inspire_hand(builder, "left", parent="arm_flange", xyz=..., rpy=...)  # mount on a robot
    ih.R_BASE_HAND["right"]       # [3, 3] human hand frame (x fingers, y pinky->index) in the base frame

All angles in [rad]; 0 is the open hand, the upper limits close it. The real hand's command (0-1000,
1000 = open) maps linearly onto these ranges.
"""

from __future__ import annotations

import numpy as np

from dextele.robot.parts.urdf import Joint, Limit, Mimic, UrdfBuilder, box, rod, sphere

SIDES = ("left", "right")
PREFIX = {"left": "L_", "right": "R_"}
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
LONG_FINGERS = ("index", "middle", "ring", "pinky")

#: The hand's actuator order (Inspire RH56 drivers).
ACTUATORS = ("pinky", "ring", "middle", "index", "thumb_bend", "thumb_rotate")
#: Actuator -> joint name without the side prefix.
ACTUATOR_JOINT = {
    "pinky": "pinky_proximal_joint",
    "ring": "ring_proximal_joint",
    "middle": "middle_proximal_joint",
    "index": "index_proximal_joint",
    "thumb_bend": "thumb_proximal_pitch_joint",
    "thumb_rotate": "thumb_proximal_yaw_joint",
}

#: Joint limits [rad] (same for both sides).
LIMITS = {
    "thumb_proximal_yaw_joint": (-0.1, 1.3),
    "thumb_proximal_pitch_joint": (0.0, 0.5),
    "thumb_intermediate_joint": (0.0, 0.8),
    "thumb_distal_joint": (0.0, 1.2),
    **{f"{f}_proximal_joint": (0.0, 1.7) for f in LONG_FINGERS},
    **{f"{f}_intermediate_joint": (0.0, 1.7) for f in LONG_FINGERS},
}

#: Coupled joints: joint -> (source joint, multiplier, offset), xr_teleoperate's <mimic> tags.
MIMIC = {
    "thumb_intermediate_joint": ("thumb_proximal_pitch_joint", 1.6, 0.0),
    "thumb_distal_joint": ("thumb_proximal_pitch_joint", 2.4, 0.0),
    **{f"{f}_intermediate_joint": (f"{f}_proximal_joint", 1.0, 0.0) for f in LONG_FINGERS},
}

# Kinematic tree per side: (joint, parent link, child link, origin xyz [m], origin rpy [rad], axis).
# Names without the side prefix; "tip" joints are fixed and carry the fingertip frames.
_TREE = {
    "left": [
        ("thumb_proximal_yaw_joint", "hand_base_link", "thumb_proximal_base",
         (-0.01696, -0.0691, 0.02045), (1.5708, -1.5708, 0.0), (0, 0, 1)),
        ("thumb_proximal_pitch_joint", "thumb_proximal_base", "thumb_proximal",
         (0.0099867, 0.0098242, -0.0089), (-1.5708, 0.0, 0.16939), (0, 0, -1)),
        ("thumb_intermediate_joint", "thumb_proximal", "thumb_intermediate",
         (0.04407, -0.034553, -0.0008), (0.0, 0.0, 0.0), (0, 0, -1)),
        ("thumb_distal_joint", "thumb_intermediate", "thumb_distal",
         (0.020248, -0.010156, -0.0012), (0.0, 0.0, 0.0), (0, 0, -1)),
        ("thumb_tip_joint", "thumb_distal", "thumb_tip", (0.015, -0.013, -0.004), (0.0, 0.0, 0.0), None),
        ("index_proximal_joint", "hand_base_link", "index_proximal",
         (0.00028533, -0.13653, 0.032268), (-0.034907, 0.0, 0.0), (0, 0, -1)),
        ("index_intermediate_joint", "index_proximal", "index_intermediate",
         (-0.0024229, -0.032041, -0.001), (0.0, 0.0, 0.0), (0, 0, -1)),
        ("index_tip_joint", "index_intermediate", "index_tip", (-0.005, -0.04, -0.004), (0.0, 0.0, 0.0), None),
        ("middle_proximal_joint", "hand_base_link", "middle_proximal",
         (0.00028533, -0.1371, 0.01295), (0.0, 0.0, 0.0), (0, 0, -1)),
        ("middle_intermediate_joint", "middle_proximal", "middle_intermediate",
         (-0.0024229, -0.032041, -0.001), (0.0, 0.0, 0.0), (0, 0, -1)),
        ("middle_tip_joint", "middle_intermediate", "middle_tip", (-0.005, -0.045, -0.004), (0.0, 0.0, 0.0), None),
        ("ring_proximal_joint", "hand_base_link", "ring_proximal",
         (0.00028533, -0.13691, -0.0062872), (0.05236, 0.0, 0.0), (0, 0, -1)),
        ("ring_intermediate_joint", "ring_proximal", "ring_intermediate",
         (-0.0024229, -0.032041, -0.001), (0.0, 0.0, 0.0), (0, 0, -1)),
        ("ring_tip_joint", "ring_intermediate", "ring_tip", (-0.002, -0.04, -0.004), (0.0, 0.0, 0.0), None),
        ("pinky_proximal_joint", "hand_base_link", "pinky_proximal",
         (0.00028533, -0.13571, -0.025488), (0.10472, 0.0, 0.0), (0, 0, -1)),
        ("pinky_intermediate_joint", "pinky_proximal", "pinky_intermediate",
         (-0.0024229, -0.032041, -0.001), (0.0, 0.0, 0.0), (0, 0, -1)),
        ("pinky_tip_joint", "pinky_intermediate", "pinky_tip", (-0.002, -0.032, -0.004), (0.0, 0.0, 0.0), None),
    ],
    "right": [
        ("thumb_proximal_yaw_joint", "hand_base_link", "thumb_proximal_base",
         (-0.01696, -0.0691, -0.02045), (1.5708, -1.5708, 0.0), (0, 0, -1)),
        ("thumb_proximal_pitch_joint", "thumb_proximal_base", "thumb_proximal",
         (-0.0088099, 0.010892, -0.00925), (1.5708, 0.0, 2.8587), (0, 0, 1)),
        ("thumb_intermediate_joint", "thumb_proximal", "thumb_intermediate",
         (0.04407, 0.034553, -0.0008), (0.0, 0.0, 0.0), (0, 0, 1)),
        ("thumb_distal_joint", "thumb_intermediate", "thumb_distal",
         (0.020248, 0.010156, -0.0012), (0.0, 0.0, 0.0), (0, 0, 1)),
        ("thumb_tip_joint", "thumb_distal", "thumb_tip", (0.015, 0.013, -0.004), (0.0, 0.0, 0.0), None),
        ("index_proximal_joint", "hand_base_link", "index_proximal",
         (0.00028533, -0.13653, -0.032268), (-3.1067, 0.0, 0.0), (0, 0, 1)),
        ("index_intermediate_joint", "index_proximal", "index_intermediate",
         (-0.0026138, 0.032026, -0.001), (0.0, 0.0, 0.0), (0, 0, 1)),
        ("index_tip_joint", "index_intermediate", "index_tip", (-0.005, 0.04, -0.004), (0.0, 0.0, 0.0), None),
        ("middle_proximal_joint", "hand_base_link", "middle_proximal",
         (0.00028533, -0.1371, -0.01295), (-3.1416, 0.0, 0.0), (0, 0, 1)),
        ("middle_intermediate_joint", "middle_proximal", "middle_intermediate",
         (-0.0024229, 0.032041, -0.001), (0.0, 0.0, 0.0), (0, 0, 1)),
        ("middle_tip_joint", "middle_intermediate", "middle_tip", (-0.005, 0.045, -0.004), (0.0, 0.0, 0.0), None),
        ("ring_proximal_joint", "hand_base_link", "ring_proximal",
         (0.00028533, -0.13691, 0.0062872), (3.0892, 0.0, 0.0), (0, 0, 1)),
        ("ring_intermediate_joint", "ring_proximal", "ring_intermediate",
         (-0.0024229, 0.032041, -0.001), (0.0, 0.0, 0.0), (0, 0, 1)),
        ("ring_tip_joint", "ring_intermediate", "ring_tip", (-0.002, 0.04, -0.004), (0.0, 0.0, 0.0), None),
        ("pinky_proximal_joint", "hand_base_link", "pinky_proximal",
         (0.00028533, -0.13571, 0.025488), (3.0369, 0.0, 0.0), (0, 0, 1)),
        ("pinky_intermediate_joint", "pinky_proximal", "pinky_intermediate",
         (-0.0024229, 0.032041, -0.001), (0.0, 0.0, 0.0), (0, 0, 1)),
        ("pinky_tip_joint", "pinky_intermediate", "pinky_tip", (-0.002, 0.032, -0.004), (0.0, 0.0, 0.0), None),
    ],
}

# Geometry (the project's approximation): rod radii [m] per link, palm box in the base frame.
_ROD_RADIUS = {"thumb_proximal": 0.009, "thumb_intermediate": 0.0085, "thumb_distal": 0.008,
               **{f"{f}_proximal": 0.0085 for f in LONG_FINGERS},
               **{f"{f}_intermediate": 0.008 for f in LONG_FINGERS}}
PALM_SIZE = (0.03, 0.118, 0.078)        # thickness (x), length (y), width (z) [m]
PALM_CENTER_Y = -0.069                  # [m] palm from the wrist face (y = 0) to y = -0.128
#: [s] time of a full finger stroke at the hand's top speed setting (1000), unloaded, from Inspire's RH56
#: user manual; every joint's URDF velocity limit is its range over this time (a placeholder before)
FULL_STROKE_S = 0.8

_MASS = {"hand_base_link": 0.42, "thumb_proximal_base": 0.004, "thumb_proximal": 0.012,
         "thumb_intermediate": 0.008, "thumb_distal": 0.007,
         **{f"{f}_proximal": 0.009 for f in LONG_FINGERS}, **{f"{f}_intermediate": 0.008 for f in LONG_FINGERS}}


def _check_side(side: str) -> str:
    if side not in SIDES:
        raise ValueError(f"side {side!r}; expected 'left' or 'right'")
    return PREFIX[side]


def base_link(side: str) -> str:
    """The hand's root link, e.g. ``R_hand_base_link``."""
    return _check_side(side) + "hand_base_link"


def actuated_joints(side: str) -> list[str]:
    """The 6 actuated joints of one hand in actuator order (:data:`ACTUATORS`)."""
    p = _check_side(side)
    return [p + ACTUATOR_JOINT[a] for a in ACTUATORS]


def mimic_joints(side: str) -> list[tuple[str, str, float, float]]:
    """The 6 coupled joints: ``(joint, source, multiplier, offset)``, ``q = multiplier * q_source + offset``."""
    p = _check_side(side)
    return [(p + j, p + src, mult, off) for j, (src, mult, off) in MIMIC.items()]


def joint_limits(side: str) -> dict[str, tuple[float, float]]:
    """Limits [rad] of all 12 movable joints of one hand."""
    p = _check_side(side)
    return {p + j: lim for j, lim in LIMITS.items()}


def finger_frames(side: str) -> dict[str, dict[str, str]]:
    """Per finger the base (knuckle), middle (vertex of the three-point angle) and tip link names."""
    p = _check_side(side)
    out = {"thumb": {"base": p + "thumb_proximal", "middle": p + "thumb_intermediate", "tip": p + "thumb_tip"}}
    for f in LONG_FINGERS:
        out[f] = {"base": p + f"{f}_proximal", "middle": p + f"{f}_intermediate", "tip": p + f"{f}_tip"}
    return out


def _segment_end(side: str, link: str) -> tuple[float, float, float]:
    """Origin of the joint leaving ``link`` towards the fingertip, in ``link``'s frame [m]."""
    for joint, parent, child, xyz, rpy, axis in _TREE[side]:
        if parent == link:
            return xyz
    raise KeyError(link)


def collision_capsules(side: str) -> list[tuple[str, tuple, tuple, float]]:
    """Self-collision capsules of one hand: ``(link, a, b, radius)``, segment ends in the link frame [m].

    Two capsules side by side along the palm (together as wide and about as thick as the palm box),
    one per finger link (the same rods as the geometry).
    """
    p = _check_side(side)
    r = PALM_SIZE[0] / 2 + 0.003
    half = PALM_SIZE[1] / 2 - r
    out = [(base_link(side), (0.0, PALM_CENTER_Y + half, z), (0.0, PALM_CENTER_Y - half, z), r)
           for z in (PALM_SIZE[2] / 4, -PALM_SIZE[2] / 4)]
    for joint, parent, child, xyz, rpy, axis in _TREE[side]:
        if child in _ROD_RADIUS:
            out.append((p + child, (0.0, 0.0, 0.0), tuple(_segment_end(side, child)), _ROD_RADIUS[child]))
    return out


def add_inspire_hand(builder: UrdfBuilder, side: str, parent: str | None = None,
                     xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), mount_joint: str | None = None) -> str:
    """Add one hand's links and joints to ``builder``.

    Args:
        builder: The URDF being composed.
        side: ``left`` or ``right`` (prefix ``L_`` / ``R_``).
        parent: Link the hand is mounted on; ``None`` makes the hand base a root link.
        xyz: Mount position of the hand base in ``parent`` [m].
        rpy: Mount orientation of the hand base in ``parent`` [rad].
        mount_joint: Name of the fixed mount joint (default ``{prefix}hand_mount_joint``).

    Returns:
        The name of the hand base link.
    """
    p = _check_side(side)
    skin = builder.material("inspire_hand_grey", (0.78, 0.78, 0.80, 1.0))
    dark = builder.material("inspire_hand_dark", (0.25, 0.25, 0.28, 1.0))
    base = base_link(side)
    z_thumb = 1.0 if side == "left" else -1.0
    palm = [box(PALM_SIZE, (0.0, PALM_CENTER_Y, 0.0), material=dark),
            box((0.028, 0.045, 0.03), (-0.012, -0.062, 0.028 * z_thumb), material=dark)]
    builder.link(base, palm, mass=_MASS["hand_base_link"])
    if parent is not None:
        builder.joint(Joint(mount_joint or f"{p}hand_mount_joint", "fixed", parent, base, tuple(xyz), tuple(rpy)))
    for joint, parent_link, child, origin, orient, axis in _TREE[side]:
        if axis is None:
            builder.link(p + child)
        elif child == "thumb_proximal_base":
            builder.link(p + child, [sphere(0.011, material=skin)], mass=_MASS[child])
        else:
            end = _segment_end(side, child)
            builder.link(p + child, rod((0, 0, 0), end, _ROD_RADIUS[child], material=skin), mass=_MASS[child])
        if axis is None:
            builder.joint(Joint(p + joint, "fixed", p + parent_link, p + child, origin, orient))
            continue
        lo, hi = LIMITS[joint]
        mimic = None
        if joint in MIMIC:
            src, mult, off = MIMIC[joint]
            mimic = Mimic(p + src, mult, off)
        builder.joint(Joint(p + joint, "revolute", p + parent_link, p + child, origin, orient,
                            axis=tuple(float(a) for a in axis), limit=Limit(lo, hi, effort=1.0, velocity=round((hi - lo) / FULL_STROKE_S, 4)),
                            mimic=mimic))
    return base


def inspire_hand_urdf(side: str) -> str:
    """A standalone URDF of one Inspire hand (root link = hand base, 12 revolute joints, 6 with mimic)."""
    _check_side(side)
    builder = UrdfBuilder(f"inspire_hand_{side}", comment=(
        f"Inspire RH56 {side} hand, generated by dextele_plugins.robots.inspire_hand.\n"
        "Joint origins, axes, limits and mimic couplings: unitreerobotics/xr_teleoperate\n"
        f"assets/inspire_hand/inspire_hand_{side}.urdf (d1510db, Apache-2.0). Primitive geometry: DexTele."))
    add_inspire_hand(builder, side)
    return builder.to_string()


def _hand_frame_in_base(side: str) -> np.ndarray:
    """[3, 3] the human hand frame's axes (columns) in the hand base frame, from the knuckle positions.

    x = unit(middle knuckle - wrist origin); y = pinky knuckle -> index knuckle with its x part removed;
    z = x cross y (the definition in the motion format, applied to the robot hand's own landmarks).
    """
    knuckle = {f: np.asarray(xyz) for joint, parent, child, xyz, rpy, axis in _TREE[side]
               for f in LONG_FINGERS if joint == f"{f}_proximal_joint"}
    x = knuckle["middle"] / np.linalg.norm(knuckle["middle"])
    y = knuckle["index"] - knuckle["pinky"]
    y = y - x * (y @ x)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


#: Per side, [3, 3] the human-hand-aligned frame in the hand base frame (see :func:`_hand_frame_in_base`).
R_BASE_HAND = {side: _hand_frame_in_base(side) for side in SIDES}

#: The hand model every robot carrying this hand declares (robot.yaml ``hand_model``): the drivers' force
#: limit and lever arm, the grasp simulation's servo stiffness, the approach pre-shape (thumb turned to
#: oppose the fingers) and where the grasp scene holds the hand: the base's mounting face 18 mm behind the
#: palm face, the object centre 150 mm along the fingers, the table 55 mm below the base origin.
HAND_MODEL = {
    "name": "inspire-rh56",
    "actuators": ACTUATORS,
    "grip": ACTUATORS[:5],
    "preshape": {"thumb_rotate": 1.1},
    "force_limit_g": 1000.0,
    "force_lever_m": 0.05,
    "squeeze_at_limit_rad": 0.5,
    "grasp_pose": {"palm_offset": 0.018, "reach": 0.15, "table": 0.055},
}


def grasp_rotation_rpy() -> tuple[float, float, float]:
    """``hand_model.grasp_pose.rotation_rpy``: the grasp scene holds the right hand with its base frame's -y
    (the fingers' mounting direction) level and its palm normal (-x) horizontal, so the knuckle line's 5.4 deg
    tilt against the base shows as this turn of the hand frame from the upright pose [rad]."""
    from dextele.geometry import matrix_to_rpy

    R_scene_hand0 = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # upright: see dextele.grasp.hand
    R_scene_base = np.diag([-1.0, 1.0, -1.0])                                           # pi about y
    return tuple(float(v) for v in matrix_to_rpy(R_scene_hand0.T @ R_scene_base @ R_BASE_HAND["right"]))
