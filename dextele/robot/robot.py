"""The :class:`Robot`: a validated descriptor, its URDF facts and the arrays derived from them.

:func:`load_descriptor` reads ``robot.yaml`` (:mod:`~dextele.robot.robot_yaml`), parses it into the
models of :mod:`~dextele.robot.schema`, reads the URDF (:class:`~dextele.robot.urdf_file.UrdfInfo`) and
checks the two against each other (:mod:`~dextele.robot.validate`). Kinematics are built from a robot by
:func:`dextele.robot.kinematics.kinematics_of`.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from dextele.errors import DescriptorError
from dextele.robot.robot_yaml import read_robot_yaml
from dextele.robot.schema import SIDES, Capsule, MimicSpec, RobotDescriptor
from dextele.robot.urdf_file import UrdfInfo
from dextele.robot.validate import check_against_urdf, check_root_frame, format_validation_error

#: [rad/s] velocity limit of a joint whose URDF gives none (or 0) and robot.yaml sets none
DEFAULT_MAX_VELOCITY = 1.0
#: [1/s] acceleration limit per unit of velocity limit where robot.yaml sets none: full speed in 0.1 s (for
#: YuMi's 3.14 rad/s joints 31 rad/s², about 9 m/s² at a 0.3 m lever; ABB gives 11 m/s² at the TCP)
DEFAULT_ACCELERATION_PER_VELOCITY = 10.0


class Robot:
    """A validated descriptor with its resolved paths.

    Attributes:
        descriptor: The parsed ``robot.yaml``.
        yaml_path: Absolute path of ``robot.yaml``.
        urdf_info: The URDF's joint tree.
        derived: Objects other modules build from the robot once and keep with it (the kinematics per
            dtype, by :func:`~dextele.robot.kinematics.kinematics_of`).
    """

    def __init__(self, descriptor: RobotDescriptor, yaml_path: Path, urdf_info: UrdfInfo):
        self.descriptor = descriptor
        self.yaml_path = yaml_path
        self.urdf_info = urdf_info
        self.derived: dict = {}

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

    def checkpoint_path(self, method: str) -> Path | None:
        """The checkpoint this robot ships for a retargeting method (``robot.yaml``'s ``checkpoints:``), or None.

        Args:
            method: A registered retargeting method's name (``"sag-gcn"``).
        """
        file = self.descriptor.checkpoints.get(method)
        return None if file is None else (self.folder / file).resolve()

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

    def summary(self) -> dict:
        """A JSON-ready summary: DOF per part, joints with limits, frames, the checkpoints it ships."""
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
            "checkpoints": {method: str(self.checkpoint_path(method)) for method in d.checkpoints},
        }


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
        raise DescriptorError(format_validation_error(path, exc, RobotDescriptor)) from None
    urdf_path = (path.parent / descriptor.urdf).resolve()
    if not urdf_path.is_file():
        raise DescriptorError(f"{path}: urdf: {descriptor.urdf!r} does not exist; expected a path relative to {path.parent}")
    for method, file in descriptor.checkpoints.items():
        target = (path.parent / file).resolve()
        if not target.is_relative_to(path.parent) or not target.is_file():
            problem = "lies outside the robot folder" if target.is_file() else "does not exist"
            raise DescriptorError(f"{path}: checkpoints.{method}: {file!r} {problem}; expected a checkpoint file "
                                  f"inside {path.parent} (written by 'dextele train --method {method} -o FILE')")
    info = UrdfInfo(urdf_path)
    check_against_urdf(path, descriptor, info)
    robot = Robot(descriptor, path, info)
    check_root_frame(path, robot)
    return robot
