"""The robot descriptor (``robot.yaml``) as pydantic models, checked against the URDF by :mod:`.validate`.

A robot is declared, not programmed. The descriptor names the URDF, the actuated joint chain of each
arm, the robot frames matched to the human shoulder, elbow and wrist, how the robot's wrist frame is
rotated relative to the human hand frame, and per hand the actuated joints, mimic couplings and
per-finger frames. Example (see ``plugins/robots/*/robot.yaml`` for complete, commented ones)::

    name: my-robot
    description: two 6-DOF arms, no hands
    urdf: my_robot.urdf
    arms:
      left:
        joints: [l_j1, l_j2, l_j3, l_j4, l_j5, l_j6]
        frames: {shoulder: l_link1, elbow: l_link3, wrist: l_link6}
        hand_rotation_rpy: [0, 0, 0]
      right: {...}

The models check what needs no URDF (field names, types, both sides given, ordered limits); each error
becomes one line ``<file>: <field path>: <problem>; <valid choices or expected>``.
"""

from __future__ import annotations

import fnmatch
from functools import cached_property
from typing import Literal, Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from dextele.geometry import rpy_to_matrix

SIDES = ("left", "right")
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
ARM_POINTS = ("shoulder", "elbow", "wrist")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # no NaN/inf in any number


class ArmFrames(_Strict):
    """Robot frames (URDF link names) matched to the human arm's keypoints."""

    shoulder: str
    elbow: str
    wrist: str


class ArmSpec(_Strict):
    """One arm.

    Attributes:
        joints: Actuated joints from the torso to the flange, in chain order.
        frames: Links matched to the human shoulder, elbow and wrist.
        hand_rotation_rpy: Fixed rotation ``R_wrist_hand`` (roll, pitch, yaw about x, y, z in [rad]) from
            the robot's ``wrist`` frame to a frame oriented like the human hand frame of the motion format
            (x from the wrist to the middle-finger MCP, y from the pinky MCP towards the index MCP,
            z = x × y, for both hands; see ``docs/frames.md``).
    """

    joints: list[str] = Field(min_length=1)
    frames: ArmFrames
    hand_rotation_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @cached_property
    def R_wrist_hand(self) -> np.ndarray:
        """[3, 3] rotation of the human-hand-aligned frame expressed in the robot wrist frame."""
        return rpy_to_matrix(self.hand_rotation_rpy)


class MimicSpec(_Strict):
    """A coupled joint: ``q[joint] = multiplier * q[source] + offset``."""

    joint: str
    source: str
    multiplier: float = 1.0
    offset: float = 0.0


class FingerFrames(_Strict):
    """Links along one finger: base (knuckle), middle (the three-point angle's vertex) and tip."""

    base: str
    middle: str
    tip: str


class HandSpec(_Strict):
    """One dexterous hand, mounted at the end of the arm of the same side.

    Attributes:
        joints: Actuated joints, in the hand's actuator order.
        mimic: Coupled joints. ``None`` (the default) takes the URDF's ``<mimic>`` tags of the joints
            below the arm's flange; a list replaces them (for URDFs without mimic tags).
        fingers: Per finger, the base, middle and tip links.
    """

    joints: list[str] = Field(min_length=1)
    mimic: Optional[list[MimicSpec]] = None
    fingers: dict[Literal["thumb", "index", "middle", "ring", "pinky"], FingerFrames] = Field(min_length=1)


class GraspPose(_Strict):
    """Where the grasp scene stands the catalog object relative to the hand, in the hand frame of the
    descriptor (``hand_rotation_rpy``: x wrist -> middle knuckle, y little finger -> index side, the palm
    facing along -z for the right hand and +z for the left), measured from the hand base link's origin (the
    link all fingers hang from) [m]. The scene: the palm faces the object, the fingers run parallel to the
    table top, the index side up.

    Attributes:
        palm_offset: The palm face's distance from the base origin along the palm normal: the object's
            near side touches the palm face.
        reach: The object's centre from the base origin along the fingers.
        table: The table top's distance below the base origin (towards the little-finger side).
        rotation_rpy: The right hand's turn away from that pose: roll, pitch, yaw [rad] about the hand
            frame's own x, y, z (URDF convention), e.g. to keep a hand whose knuckle line is tilted against
            its mounting face level; the left hand's is the mirror image.
    """

    palm_offset: float = Field(ge=0.0, le=0.5)
    reach: float = Field(gt=0.0, le=0.5)
    table: float = Field(gt=0.0, le=0.5)
    rotation_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


class HandModelSpec(_Strict):
    """The hand as the grasp simulation, the force model and the grasp policies see it (both hands).

    Attributes:
        name: The hand model's name (e.g. ``inspire-rh56``), shown in reports.
        actuators: One name per actuated joint of ``hands.<side>.joints``, in that order (the order of
            every joint, force and command vector a grasp policy sees).
        grip: The actuators that press on the object: force-controlled, and the ones first contact is
            detected on. The others only place fingers (e.g. a thumb's rotation) and follow the operator.
        preshape: The open pose the hand approaches an object with [rad] by actuator; actuators not named
            are at 0 clipped into their limits.
        force_limit_g: The hand's force limit per actuator [g] (its firmware force stop).
        force_lever_m: The force reading's scale: reading [g] = joint torque / lever / g x 1000, as the
            hand's own drivers report it [m].
        squeeze_at_limit_rad: Servo stiffness in reading units: the reading reaches ``force_limit_g`` at
            this much command beyond the measured angle [rad].
        grasp_pose: Where the grasp scene puts objects relative to the hand.
        force_model: The fitted force model (``dextele grasp fit``), a file relative to the robot folder;
            None: the robot has none (policies built on one need ``--model``).
    """

    name: str = Field(min_length=1)
    actuators: list[str] = Field(min_length=1)
    grip: list[str] = Field(min_length=1)
    preshape: dict[str, float] = Field(default_factory=dict)
    force_limit_g: float = Field(gt=0.0)
    force_lever_m: float = Field(gt=0.0)
    squeeze_at_limit_rad: float = Field(gt=0.0)
    grasp_pose: GraspPose
    force_model: Optional[str] = None

    @model_validator(mode="after")
    def _names(self) -> "HandModelSpec":
        if len(set(self.actuators)) != len(self.actuators):
            twice = sorted({a for a in self.actuators if self.actuators.count(a) > 1})
            raise ValueError(f"actuators: {twice[0]!r} is listed twice; expected one name per actuated joint")
        for field, names in (("grip", self.grip), ("preshape", list(self.preshape))):
            for name in names:
                if name not in self.actuators:
                    raise ValueError(f"{field}: {name!r} is not an actuator; expected one of {', '.join(self.actuators)}")
        return self


class Capsule(_Strict):
    """A collision capsule fixed to a link: segment ``a``-``b`` in the link frame [m] and ``radius`` [m]."""

    link: str
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float = Field(gt=0)
    group: str = Field(
        default="",
        description="capsules of one group never collide with each other (e.g. 'left_arm'); "
        "empty means the group of the side/part inferred from the link",
    )


class CollisionSpec(_Strict):
    """Self-collision model: capsules, and the groups that may not touch each other.

    Attributes:
        capsules: Capsules given explicitly.
        from_urdf: Also derive capsules from the URDF's ``<collision>`` primitives of the arm and hand
            links (cylinder and capsule along their z axis, sphere as a point, box along its longest side).
        pairs: Group pairs checked for collision.
    """

    capsules: list[Capsule] = Field(default_factory=list)
    from_urdf: bool = False
    pairs: list[tuple[str, str]] = Field(
        default_factory=lambda: [("left_arm", "right_arm"), ("left_hand", "right_hand"),
                                 ("left_arm", "right_hand"), ("left_hand", "right_arm")],
    )


class RateLimits(_Strict):
    """Joint rate limits of ``max_velocity`` [rad/s or m/s] or ``max_acceleration`` [rad/s² or m/s²].

    ``joints`` maps actuated joint names, or ``fnmatch`` patterns (``"R_*_proximal_joint"``), to a value
    (an exact name wins over a pattern; among patterns the first listed). ``default`` applies to joints no
    key matches (for velocity: instead of the URDF's ``<limit velocity>``). ``scale`` multiplies the result.
    """

    joints: dict[str, float] = Field(default_factory=dict)
    default: Optional[float] = None
    scale: float = 1.0

    @model_validator(mode="after")
    def _positive(self) -> "RateLimits":
        values = {**{f"joints.{k}": v for k, v in self.joints.items()}, "default": self.default, "scale": self.scale}
        for field, value in values.items():
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ValueError(f"{field}: {value}; expected a finite value > 0")
        return self

    def value_for(self, joint: str, fallback: float) -> float:
        """The limit of one joint: its own entry, else the first matching pattern, else ``default``, else
        ``fallback``; times ``scale``."""
        if joint in self.joints:
            return self.joints[joint] * self.scale
        for pattern, value in self.joints.items():
            if fnmatch.fnmatchcase(joint, pattern):
                return value * self.scale
        return (self.default if self.default is not None else fallback) * self.scale


class RobotDescriptor(_Strict):
    """A robot: a URDF plus what DexTele needs to know to retarget onto it."""

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$")
    description: str = ""
    urdf: str
    arms: dict[Literal["left", "right"], ArmSpec]
    hands: Optional[dict[Literal["left", "right"], HandSpec]] = None
    hand_model: Optional[HandModelSpec] = None
    limits: dict[str, tuple[float, float]] = Field(default_factory=dict)
    neutral: dict[str, float] = Field(default_factory=dict)
    collision: CollisionSpec = Field(default_factory=CollisionSpec)
    max_velocity: RateLimits = Field(default_factory=RateLimits)
    max_acceleration: RateLimits = Field(default_factory=RateLimits)
    checkpoints: dict[str, str] = Field(
        default_factory=dict,
        description="the robot's own retargeting checkpoints: method name ('sag-gcn', 'nlo') -> a .pt file "
        "relative to the robot folder, loaded when no --checkpoint is given",
    )

    @model_validator(mode="after")
    def _both_sides(self) -> "RobotDescriptor":
        if set(self.arms) != set(SIDES):
            raise ValueError("arms: expected both 'left' and 'right'")
        if self.hands is not None and set(self.hands) != set(SIDES):
            raise ValueError("hands: expected both 'left' and 'right' (or no hands at all)")
        if self.hand_model is not None:
            if self.hands is None:
                raise ValueError("hand_model: given without hands; expected a hands section it describes")
            for side in SIDES:
                n, m = len(self.hands[side].joints), len(self.hand_model.actuators)
                if n != m:
                    raise ValueError(f"hand_model.actuators: {m} names for the {n} joints of hands.{side}.joints; "
                                     f"expected one name per joint, in that order")
        return self

    @field_validator("limits")
    @classmethod
    def _ordered(cls, limits: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        for joint, (lo, hi) in limits.items():
            if not lo < hi:
                raise ValueError(f"{joint}: lower {lo} is not below upper {hi}; expected [lower, upper]")
        return limits

    # ---- derived views ---------------------------------------------------------------------------
    @property
    def has_hands(self) -> bool:
        """Whether the robot declares hands."""
        return self.hands is not None

    def arm_joints(self, side: str) -> list[str]:
        """Actuated joints of one arm."""
        return list(self.arms[side].joints)

    def hand_joints(self, side: str) -> list[str]:
        """Actuated joints of one hand (empty without hands)."""
        return list(self.hands[side].joints) if self.hands else []

    @property
    def actuated_joints(self) -> list[str]:
        """All actuated joints: left arm, right arm, left hand, right hand."""
        names: list[str] = []
        for side in SIDES:
            names += self.arm_joints(side)
        for side in SIDES:
            names += self.hand_joints(side)
        return names

    def joint_slices(self) -> dict[str, slice]:
        """Index ranges of each part in :attr:`actuated_joints` (keys ``left_arm``... ``right_hand``)."""
        out, start = {}, 0
        for part, joints in (("left_arm", self.arm_joints("left")), ("right_arm", self.arm_joints("right")),
                             ("left_hand", self.hand_joints("left")), ("right_hand", self.hand_joints("right"))):
            out[part] = slice(start, start + len(joints))
            start += len(joints)
        return out
