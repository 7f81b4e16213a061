"""Robots: descriptors (``robot.yaml``), URDF validation and kinematics.

Modules, each depending only on those above it: :mod:`.robot_yaml` (reading ``robot.yaml``),
:mod:`.schema` (its pydantic models), :mod:`.urdf_file` (reading the URDF), :mod:`.validate` (the
descriptor against the URDF), :mod:`.robot` (the :class:`Robot` and :func:`load_descriptor`),
:mod:`.kinematics` (Pinocchio and torch FK of a robot, :func:`~.kinematics.kinematics_of`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from dextele.robot.robot import Robot, load_descriptor
from dextele.robot.schema import RobotDescriptor

__all__ = ["Robot", "RobotDescriptor", "load_descriptor", "load_robot"]


def load_robot(name_or_path: str | os.PathLike, robot_paths: Iterable[str | os.PathLike] = ()) -> Robot:
    """A robot by registered name, or by folder / ``robot.yaml`` path.

    Args:
        name_or_path: A name from ``dextele robots list``, or a path to a robot folder or its yaml.
        robot_paths: Extra robot folders to search (as ``--robot-path``).

    Raises:
        PluginError: unknown name (the message lists the available robots).
        DescriptorError: the descriptor is invalid.
    """
    from dextele.errors import PluginError
    from dextele.plugins import ROBOT_PATH_ENV, get_registry

    candidate = Path(name_or_path).expanduser()
    if candidate.is_dir() or candidate.suffix in (".yaml", ".yml"):
        return load_descriptor(candidate)
    registry = get_registry(robot_paths)
    try:
        info = registry.get("robot", str(name_or_path))
    except PluginError as exc:  # an unknown name: say where a robot of one's own comes from
        raise PluginError(f"{exc}; for a robot folder of your own, pass --robot-path DIR "
                          f"(or set {ROBOT_PATH_ENV})") from None
    return load_descriptor(info.value)
