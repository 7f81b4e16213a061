"""The robot descriptor (``robot.yaml``): a pydantic model, and its validation against the URDF.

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

Every error is one line: ``<file>: <field path>: <problem>; <valid choices or expected>``.
"""

from __future__ import annotations

import difflib
import fnmatch
from functools import cached_property
from pathlib import Path
from typing import Literal, Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from dextele.errors import DescriptorError, first_line
from dextele.robot.robot_yaml import read_robot_yaml
from dextele.robot.urdf_file import check_urdf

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


#: [rad/s] velocity limit of a joint whose URDF gives none (or 0) and robot.yaml sets none
DEFAULT_MAX_VELOCITY = 1.0
#: [1/s] acceleration limit per unit of velocity limit where robot.yaml sets none: full speed in 0.1 s (for
#: YuMi's 3.14 rad/s joints 31 rad/s², about 9 m/s² at a 0.3 m lever; ABB gives 11 m/s² at the TCP)
DEFAULT_ACCELERATION_PER_VELOCITY = 10.0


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
    limits: dict[str, tuple[float, float]] = Field(default_factory=dict)
    neutral: dict[str, float] = Field(default_factory=dict)
    collision: CollisionSpec = Field(default_factory=CollisionSpec)
    max_velocity: RateLimits = Field(default_factory=RateLimits)
    max_acceleration: RateLimits = Field(default_factory=RateLimits)

    @model_validator(mode="after")
    def _both_sides(self) -> "RobotDescriptor":
        if set(self.arms) != set(SIDES):
            raise ValueError("arms: expected both 'left' and 'right'")
        if self.hands is not None and set(self.hands) != set(SIDES):
            raise ValueError("hands: expected both 'left' and 'right' (or no hands at all)")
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


class Robot:
    """A validated descriptor with its resolved paths. Build kinematics with :meth:`kinematics`."""

    def __init__(self, descriptor: RobotDescriptor, yaml_path: Path, urdf_info: "UrdfInfo"):
        self.descriptor = descriptor
        self.yaml_path = yaml_path
        self.urdf_info = urdf_info

    @property
    def name(self) -> str:
        """The robot's name."""
        return self.descriptor.name

    @property
    def joint_names(self) -> list[str]:
        """The actuated joints, in the column order of every ``q`` (left arm, right arm, left hand, right hand)."""
        return self.descriptor.actuated_joints

    @property
    def folder(self) -> Path:
        """The folder holding ``robot.yaml``."""
        return self.yaml_path.parent

    @property
    def urdf_path(self) -> Path:
        """Absolute path of the URDF."""
        return (self.folder / self.descriptor.urdf).resolve()

    @cached_property
    def mimic(self) -> list[MimicSpec]:
        """Effective mimic couplings of both hands (descriptor's list, or the URDF's tags)."""
        return self.urdf_info.effective_mimic(self.descriptor)

    @cached_property
    def limits(self) -> np.ndarray:
        """[N, 2] lower/upper limits [rad or m] of the actuated joints, tightened by the descriptor."""
        out = []
        for joint in self.descriptor.actuated_joints:
            lo, hi = self.urdf_info.limits[joint]
            if joint in self.descriptor.limits:
                lo, hi = self.descriptor.limits[joint]
            out.append((lo, hi))
        return np.asarray(out, dtype=float)

    @cached_property
    def max_velocity(self) -> np.ndarray:
        """[N] velocity limits [rad/s or m/s] of the actuated joints.

        Per joint: ``robot.yaml``'s ``max_velocity`` (a joint's entry or pattern, else its ``default``), else
        the URDF's ``<limit velocity>`` (:data:`DEFAULT_MAX_VELOCITY` where that is missing or 0); times
        ``max_velocity.scale``. A mimic joint ``m = k q_s + c`` tightens its source to ``v_m / |k|``.
        """
        d, info = self.descriptor, self.urdf_info

        def limit(joint: str) -> float:
            urdf = info.velocity.get(joint)
            return d.max_velocity.value_for(joint, urdf if urdf else DEFAULT_MAX_VELOCITY)

        index = {j: i for i, j in enumerate(d.actuated_joints)}
        v = np.array([limit(j) for j in d.actuated_joints], dtype=float)
        for m in self.mimic:
            if m.source in index and m.multiplier != 0:
                v[index[m.source]] = min(v[index[m.source]], limit(m.joint) / abs(m.multiplier))
        return v

    @cached_property
    def max_acceleration(self) -> np.ndarray:
        """[N] acceleration limits [rad/s² or m/s²] of the actuated joints: ``robot.yaml``'s
        ``max_acceleration``, else :data:`DEFAULT_ACCELERATION_PER_VELOCITY` × :attr:`max_velocity` (full
        speed reached in 0.1 s)."""
        d = self.descriptor
        return np.array([d.max_acceleration.value_for(j, DEFAULT_ACCELERATION_PER_VELOCITY * v)
                         for j, v in zip(d.actuated_joints, self.max_velocity)], dtype=float)

    @cached_property
    def neutral(self) -> np.ndarray:
        """[N] the safe pose: the descriptor's ``neutral`` values, else 0 clipped into the limits."""
        q = np.clip(np.zeros(len(self.descriptor.actuated_joints)), self.limits[:, 0], self.limits[:, 1])
        for i, joint in enumerate(self.descriptor.actuated_joints):
            if joint in self.descriptor.neutral:
                q[i] = self.descriptor.neutral[joint]
        return q

    @cached_property
    def collision_capsules(self) -> list[Capsule]:
        """Every collision capsule (explicit, plus URDF-derived with ``from_urdf``), each with its group.

        A capsule without a group gets the part its link belongs to: ``left_arm``, ``right_arm``,
        ``left_hand``, ``right_hand`` (links moved by a hand joint or one of its mimics), or ``torso``.
        """
        caps = list(self.descriptor.collision.capsules)
        if self.descriptor.collision.from_urdf:
            known = {c.link for c in caps}
            caps += [c for c in self.urdf_info.collision_capsules() if c.link not in known]
        return [c if c.group else c.model_copy(update={"group": self.part_of_link(c.link)}) for c in caps]

    def part_of_link(self, link: str) -> str:
        """``left_arm`` ... ``right_hand`` for a link moved by that part's joints, else ``torso``."""
        above = set(self.urdf_info.ancestors_of_link(link))
        d = self.descriptor
        for side in SIDES:
            hand = set(d.hand_joints(side))
            if above & (hand | {m.joint for m in self.mimic if m.source in hand}):
                return f"{side}_hand"
        for side in SIDES:
            if above & set(d.arm_joints(side)):
                return f"{side}_arm"
        return "torso"

    def kinematics(self, dtype=None):
        """The :class:`~dextele.robot.kinematics.RobotKinematics` of this robot (cached per dtype)."""
        from dextele.robot.kinematics import RobotKinematics

        key = str(dtype)
        cache = self.__dict__.setdefault("_kin_cache", {})
        if key not in cache:
            cache[key] = RobotKinematics(self, dtype=dtype)
        return cache[key]

    def summary(self) -> dict:
        """A JSON-ready summary: DOF per part, joints with limits, frames."""
        d = self.descriptor
        parts = {part: d.actuated_joints[s] for part, s in d.joint_slices().items()}
        lim = dict(zip(d.actuated_joints, self.limits.tolist()))
        vel = dict(zip(d.actuated_joints, self.max_velocity.tolist()))
        acc = dict(zip(d.actuated_joints, self.max_acceleration.tolist()))
        return {
            "name": d.name,
            "description": d.description,
            "folder": str(self.folder),
            "urdf": str(self.urdf_path),
            "dof": {part: len(j) for part, j in parts.items()} | {"total": len(d.actuated_joints)},
            "joints": {part: [{"name": j, "lower": lim[j][0], "upper": lim[j][1], "max_velocity": vel[j],
                               "max_acceleration": acc[j]} for j in js]
                       for part, js in parts.items()},
            "mimic": [m.model_dump() for m in self.mimic],
            "frames": {
                "arms": {s: d.arms[s].frames.model_dump() | {"hand_rotation_rpy": list(d.arms[s].hand_rotation_rpy)}
                         for s in SIDES},
                "hands": {s: {f: ff.model_dump() for f, ff in d.hands[s].fingers.items()} for s in SIDES}
                if d.hands else None,
            },
            "collision_capsules": len(self.collision_capsules),
        }


# --------------------------------------------------------------------------------------------------
# URDF facts used by validation
# --------------------------------------------------------------------------------------------------
class UrdfInfo:
    """The joint tree of a URDF, checked by :func:`~dextele.robot.urdf_file.check_urdf`, then read with
    yourdfpy (no meshes loaded; its log lines silenced, the error is ours)."""

    def __init__(self, path: Path):
        import logging

        import yourdfpy

        self.path = path
        check_urdf(path)
        log = logging.getLogger("yourdfpy.urdf")  # the logger yourdfpy's parser writes to
        was_disabled, log.disabled = log.disabled, True
        try:
            urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                      build_collision_scene_graph=False, load_collision_meshes=False)
        except Exception as exc:
            raise DescriptorError(f"{path}: cannot parse URDF: {first_line(exc)}") from None
        finally:
            log.disabled = was_disabled
        self._urdf = urdf
        self.links = [link.name for link in urdf.robot.links]
        self.joints = {j.name: j for j in urdf.robot.joints}
        self.parent_joint_of_link = {j.child: j.name for j in urdf.robot.joints}
        self.limits: dict[str, tuple[float, float]] = {}
        for j in urdf.robot.joints:
            if j.type == "continuous" or j.limit is None:
                self.limits[j.name] = (-np.pi, np.pi) if j.type in ("continuous", "revolute") else (-1.0, 1.0)
            else:
                self.limits[j.name] = (float(j.limit.lower), float(j.limit.upper))
        self.velocity: dict[str, float | None] = {
            j.name: (float(j.limit.velocity) if j.limit is not None and j.limit.velocity else None)
            for j in urdf.robot.joints}
        self.urdf_mimic = {
            j.name: MimicSpec(joint=j.name, source=j.mimic.joint,
                              multiplier=float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0),
                              offset=float(j.mimic.offset or 0.0))
            for j in urdf.robot.joints if j.mimic is not None
        }

    def collision_capsules(self) -> list[Capsule]:
        """Capsules approximating the URDF's collision primitives (meshes are skipped)."""
        out = []
        for link in self._urdf.robot.links:
            for col in link.collisions:
                g = col.geometry
                T = np.eye(4) if col.origin is None else np.asarray(col.origin)
                if g.cylinder is not None or g.capsule is not None:
                    prim = g.cylinder or g.capsule
                    half, radius = prim.length / 2, prim.radius
                    a, b = T @ [0, 0, -half, 1], T @ [0, 0, half, 1]
                elif g.sphere is not None:
                    radius = g.sphere.radius
                    a = b = T @ [0, 0, 0, 1]
                elif g.box is not None:
                    size = np.asarray(g.box.size, dtype=float)
                    k = int(np.argmax(size))
                    radius = float(np.delete(size, k).max() / 2)
                    axis = np.zeros(4)
                    axis[k] = max(size[k] / 2 - radius, 0.0)
                    a, b = T @ (np.r_[0, 0, 0, 1] - axis), T @ (np.r_[0, 0, 0, 1] + axis)
                else:
                    continue
                out.append(Capsule(link=link.name, a=tuple(a[:3]), b=tuple(b[:3]), radius=float(radius)))
        return out

    def movable(self, joint: str) -> bool:
        """Whether a joint moves (revolute, continuous or prismatic)."""
        return self.joints[joint].type in ("revolute", "continuous", "prismatic")

    def ancestors_of_link(self, link: str) -> list[str]:
        """Joints from ``link`` up to the root, nearest first."""
        out = []
        while link in self.parent_joint_of_link:
            joint = self.parent_joint_of_link[link]
            out.append(joint)
            link = self.joints[joint].parent
        return out

    def effective_mimic(self, d: RobotDescriptor) -> list[MimicSpec]:
        """Mimic couplings of the hands: explicit lists, else the URDF tags below each flange."""
        if not d.hands:
            return []
        out: list[MimicSpec] = []
        for side in SIDES:
            hand = d.hands[side]
            if hand.mimic is not None:
                out += hand.mimic
                continue
            flange = d.arms[side].joints[-1]
            for name, spec in self.urdf_mimic.items():
                if flange in self.ancestors_of_link(self.joints[name].child):
                    out.append(spec)
        return out


def _choices(value: str, options: list[str], limit: int = 12) -> str:
    close = difflib.get_close_matches(value, options, n=3, cutoff=0.5)
    shown = ", ".join(options[:limit]) + (f", ... ({len(options) - limit} more)" if len(options) > limit else "")
    hint = f"did you mean {', '.join(map(repr, close))}? " if close else ""
    return f"{hint}available: {shown}"


def _format_validation_error(file: Path, exc: ValidationError, model: type[BaseModel]) -> str:
    # An unknown field is usually a typo of a missing one; report it first, it says more.
    err = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")[0]
    loc = ".".join(str(p) for p in err["loc"])
    if err["type"] == "extra_forbidden":
        parent = _model_at(model, err["loc"][:-1])
        allowed = ", ".join(parent.model_fields) if parent else ""
        return f"{file}: {loc}: unknown field; expected one of: {allowed}"
    msg = err["msg"].removeprefix("Value error, ")
    got = err.get("input")
    if err["type"] == "finite_number":
        return f"{file}: {loc}: {got!r} is not a finite number; expected a finite number"
    shown = "" if isinstance(got, (dict, list)) or got is None else f" (got {got!r})"
    return f"{file}: {loc or 'top level'}: {msg}{shown}"


def _model_at(model: type[BaseModel], loc: tuple) -> Optional[type[BaseModel]]:
    """The pydantic model class at a location path (for 'expected one of' messages), if any."""
    import typing

    def unwrap(tp: object) -> object:
        while not (isinstance(tp, type) and issubclass(tp, BaseModel)):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if not args:
                return tp
            tp = args[-1]
        return tp

    current: object = model
    for part in loc:
        current = unwrap(current)
        if isinstance(current, type) and issubclass(current, BaseModel) and part in current.model_fields:
            current = current.model_fields[part].annotation
    current = unwrap(current)
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def peek_robot_name(folder: Path) -> str:
    """The ``name`` field of ``folder/robot.yaml`` without full validation (for plugin listing)."""
    path = Path(folder) / "robot.yaml"
    data = read_robot_yaml(path)
    if not isinstance(data, dict) or not isinstance(data.get("name"), str):
        raise DescriptorError(f"{path}: name: missing; expected the robot's name as a string")
    return data["name"]


def load_descriptor(path: Path | str) -> Robot:
    """Read and validate a ``robot.yaml`` (or a folder holding one) against its URDF.

    Args:
        path: ``robot.yaml`` or its folder.

    Returns:
        The validated :class:`Robot`.

    Raises:
        DescriptorError: one line naming the file, the field path, the problem and the choices.
    """
    path = Path(path).expanduser().resolve()
    if path.is_dir():
        path = path / "robot.yaml"
    data = read_robot_yaml(path)
    if not isinstance(data, dict):
        raise DescriptorError(f"{path}: top level: expected a mapping of fields")
    try:
        descriptor = RobotDescriptor.model_validate(data)
    except ValidationError as exc:
        raise DescriptorError(_format_validation_error(path, exc, RobotDescriptor)) from None
    urdf_path = (path.parent / descriptor.urdf).resolve()
    if not urdf_path.is_file():
        raise DescriptorError(f"{path}: urdf: {descriptor.urdf!r} does not exist; expected a path relative to {path.parent}")
    info = UrdfInfo(urdf_path)
    _validate_against_urdf(path, descriptor, info)
    return Robot(descriptor, path, info)


def _validate_against_urdf(file: Path, d: RobotDescriptor, info: UrdfInfo) -> None:
    urdf_name = info.path.name
    movable = sorted(j for j in info.joints if info.movable(j))

    def fail(field: str, problem: str) -> None:
        raise DescriptorError(f"{file}: {field}: {problem}")

    def check_joint(field: str, joint: str) -> None:
        if joint not in info.joints:
            fail(field, f"{joint!r} is not a joint of {urdf_name}; {_choices(joint, movable)}")
        if not info.movable(joint):
            fail(field, f"{joint!r} is a {info.joints[joint].type} joint; expected a revolute, continuous "
                        f"or prismatic one")

    def check_link(field: str, link: str) -> None:
        if link not in info.links:
            fail(field, f"{link!r} is not a link of {urdf_name}; {_choices(link, info.links)}")

    seen: dict[str, str] = {}
    for side in SIDES:
        arm = d.arms[side]
        for i, joint in enumerate(arm.joints):
            field = f"arms.{side}.joints[{i}]"
            check_joint(field, joint)
            if joint in seen:
                fail(field, f"{joint!r} is already used by {seen[joint]}; each joint belongs to one part")
            seen[joint] = field
        for prev, nxt in zip(arm.joints, arm.joints[1:]):
            above = info.ancestors_of_link(info.joints[nxt].parent)
            if prev not in above:
                fail(f"arms.{side}.joints", f"chain is broken between {prev!r} and {nxt!r}; expected each "
                                            f"joint to be below the previous one in {urdf_name}")
            skipped = [j for j in above[:above.index(prev)] if info.movable(j)]
            if skipped:
                fail(f"arms.{side}.joints", f"movable joint {skipped[0]!r} lies between {prev!r} and {nxt!r} "
                                            f"but is not listed; expected every movable joint of the chain")
        for point in ARM_POINTS:
            check_link(f"arms.{side}.frames.{point}", getattr(arm.frames, point))
        wrist = arm.frames.wrist
        above_wrist = info.ancestors_of_link(wrist)
        if arm.joints[-1] not in above_wrist:
            fail(f"arms.{side}.frames.wrist", f"{wrist!r} is not below the last arm joint {arm.joints[-1]!r}; "
                                              f"expected the flange or a link attached to it")
        skipped = [j for j in above_wrist[:above_wrist.index(arm.joints[-1])] if info.movable(j)]
        if skipped:
            fail(f"arms.{side}.joints", f"movable joint {skipped[-1]!r} lies between the last listed joint "
                                        f"{arm.joints[-1]!r} and the wrist frame {wrist!r} but is not listed; "
                                        f"expected every movable joint up to the flange")

    if d.hands:
        for side in SIDES:
            hand = d.hands[side]
            flange = d.arms[side].joints[-1]
            for i, joint in enumerate(hand.joints):
                field = f"hands.{side}.joints[{i}]"
                check_joint(field, joint)
                if joint in seen:
                    fail(field, f"{joint!r} is already used by {seen[joint]}; each joint belongs to one part")
                seen[joint] = field
                if flange not in info.ancestors_of_link(info.joints[joint].child):
                    fail(field, f"{joint!r} is not below the {side} arm's flange {flange!r}; expected the {side} "
                                f"hand's joints")
            for finger, ff in hand.fingers.items():
                for key in ("base", "middle", "tip"):
                    link = getattr(ff, key)
                    check_link(f"hands.{side}.fingers.{finger}.{key}", link)
                    if flange not in info.ancestors_of_link(link):
                        fail(f"hands.{side}.fingers.{finger}.{key}",
                             f"{link!r} is not below the {side} arm's flange {flange!r}")
            for i, m in enumerate(hand.mimic or []):
                field = f"hands.{side}.mimic[{i}]"
                check_joint(f"{field}.joint", m.joint)
                if m.source not in hand.joints:
                    fail(f"{field}.source", f"{m.source!r} is not an actuated joint of the {side} hand; "
                                            f"available: {', '.join(hand.joints)}")
                if m.joint in seen:
                    fail(f"{field}.joint", f"{m.joint!r} is already used by {seen[m.joint]}")
                if flange not in info.ancestors_of_link(info.joints[m.joint].child):
                    fail(f"{field}.joint", f"{m.joint!r} is not below the {side} arm's flange {flange!r}; expected "
                                           f"a joint of the {side} hand")
                seen[m.joint] = f"{field}.joint"
        _check_mimic(fail, d, info)

    for joint, (lo, hi) in d.limits.items():
        field = f"limits.{joint}"
        if joint not in d.actuated_joints:
            fail(field, f"{joint!r} is not an actuated joint; available: {', '.join(d.actuated_joints)}")
        ulo, uhi = info.limits[joint]
        if lo < ulo - 1e-9 or hi > uhi + 1e-9:
            fail(field, f"[{lo}, {hi}] is outside the URDF's limits [{ulo}, {uhi}]; expected a range within them")
    for joint, value in d.neutral.items():
        field = f"neutral.{joint}"
        if joint not in d.actuated_joints:
            fail(field, f"{joint!r} is not an actuated joint; available: {', '.join(d.actuated_joints)}")
        lo, hi = d.limits.get(joint, info.limits[joint])
        if not lo <= value <= hi:
            source = "limits" if joint in d.limits else f"{urdf_name} limits"
            fail(field, f"{value} is outside the joint's range [{lo}, {hi}] ({source}); expected a value within it")
    for i, cap in enumerate(d.collision.capsules):
        check_link(f"collision.capsules[{i}].link", cap.link)
    _check_rate_limits(fail, d, info)


#: how far a mimic joint driven over its source's whole range may pass its own URDF limits, as a fraction of
#: the mimic joint's range (covers URDF numbers rounded to a few digits)
MIMIC_RANGE_TOLERANCE = 1e-3


def _check_mimic(fail, d: RobotDescriptor, info: "UrdfInfo") -> None:
    """Each effective mimic coupling leads (possibly through other mimics, without a cycle) to an actuated
    joint, and maps that joint's range into the mimic joint's URDF limits (within
    :data:`MIMIC_RANGE_TOLERANCE` of that range)."""
    urdf_name = info.path.name
    actuated = set(d.actuated_joints)
    mimic = {m.joint: m for m in info.effective_mimic(d)}
    for m in mimic.values():
        explicit = m.joint not in info.urdf_mimic or info.urdf_mimic[m.joint] != m
        what = f"mimic joint {m.joint!r}" if explicit else f"URDF mimic joint {m.joint!r}"
        above = info.ancestors_of_link(info.joints[m.joint].child)
        field = "hands." + next(side for side in SIDES if d.arms[side].joints[-1] in above)
        field += ".mimic" if explicit else ""
        if m.joint in actuated:
            fail(field, f"{what} is also listed as an actuated hand joint; expected it either actuated or "
                          f"following {m.source!r}, not both")
        chain, source, gain, offset = [m.joint], m.source, m.multiplier, m.offset
        while source in mimic and source not in actuated:
            if source in chain:
                fail(field, f"{what} is part of a mimic cycle {' -> '.join(chain + [source])}; expected each "
                              f"chain of mimics to end at an actuated joint")
            chain.append(source)
            gain, offset = gain * mimic[source].multiplier, gain * mimic[source].offset + offset
            source = mimic[source].source
        if source not in info.joints:
            movable = sorted(j for j in info.joints if info.movable(j))
            fail(field, f"{what} follows {source!r}, which is not a joint of {urdf_name}; "
                          f"{_choices(source, movable)}; expected its <mimic joint> to name an existing joint, "
                          f"or an explicit hands.*.mimic list")
        if source not in actuated:
            fail(field, f"{what} follows {source!r}, which is not actuated; list {source!r} under "
                          f"hands.*.joints or give an explicit mimic list")
        if info.joints[m.joint].type == "continuous":
            continue
        lo, hi = d.limits.get(source, info.limits[source])
        reach = sorted((gain * lo + offset, gain * hi + offset))
        mlo, mhi = info.limits[m.joint]
        tolerance = MIMIC_RANGE_TOLERANCE * (mhi - mlo)
        if reach[0] < mlo - tolerance or reach[1] > mhi + tolerance:
            fail(field, f"{what} = {gain:g} * {source!r} + {offset:g} reaches [{reach[0]:.6g}, {reach[1]:.6g}] "
                          f"over the range [{lo:g}, {hi:g}] of {source!r}, outside its own limits [{mlo:g}, {mhi:g}] in "
                          f"{urdf_name}; expected a coupling that stays within them (or tighter limits for "
                          f"{source!r})")


def _check_rate_limits(fail, d: RobotDescriptor, info: "UrdfInfo") -> None:
    """``max_velocity`` / ``max_acceleration`` keys name actuated or mimic joints, or patterns matching one."""
    movable = d.actuated_joints + [m.joint for m in info.effective_mimic(d)]
    for key in ("max_velocity", "max_acceleration"):
        for name in getattr(d, key).joints:
            if name in movable or any(fnmatch.fnmatchcase(j, name) for j in movable):
                continue
            fail(f"{key}.joints.{name}", f"{name!r} matches no actuated or mimic joint; available: "
                                         f"{_choices(name, movable)}")


def rpy_to_matrix(rpy) -> np.ndarray:
    """[3, 3] rotation from URDF roll-pitch-yaw [rad]: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw [rad] of a rotation [3, 3] (the inverse of :func:`rpy_to_matrix`)."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(np.cos(pitch)) < 1e-9:
        return (float(np.arctan2(-R[1, 2], R[1, 1])), pitch, 0.0)
    return (float(np.arctan2(R[2, 1], R[2, 2])), pitch, float(np.arctan2(R[1, 0], R[0, 0])))
