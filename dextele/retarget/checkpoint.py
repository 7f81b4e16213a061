"""Retargeting checkpoints: one file per robot and method, tied to the robot's kinematics.

A checkpoint is a ``torch.save`` dictionary (loaded with ``weights_only=True``)::

    format      "dextele-retarget-checkpoint-v1"
    method      the method's registered name ("sag-gcn", "nlo")
    robot       robot name
    robot_hash  sha256 of the kinematic description (see :func:`kinematic_hash`)
    config      {"hidden": int, "latent": int}
    encoder, decoder            state dicts
    train       {"epoch": done, "epochs": planned, "seed", "lr", "window", "batch", "data", "history"}
    optimizer   Adam state (so that a run resumes exactly, also to extend it with more --epochs)

Files are written atomically (:func:`dextele.io.atomic_path`). Loading one made for another robot, another
method, or a robot whose kinematics changed since, raises :class:`~dextele.errors.CheckpointError`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from dextele.errors import CheckpointError, first_line
from dextele.io import atomic_path

FORMAT = "dextele-retarget-checkpoint-v1"


def kinematic_hash(kin) -> str:
    """sha256 (hex) of what the retargeting model depends on: joints, limits, mimic map, joint placements and
    axes, the descriptor's frames and hand rotations (values rounded to 1e-6)."""
    d = kin.robot.descriptor
    fk = kin.fk
    r = lambda a: np.round(np.asarray(a, dtype=float), 6).tolist()  # noqa: E731
    desc = {
        "joints": list(kin.joint_names), "limits": r(kin.robot.limits), "A": r(kin.A), "b": r(kin.b),
        "axes": r(fk.axes), "R_place": r(fk.R_place), "p_place": r(fk.p_place), "prismatic": fk.prismatic.tolist(),
        "frames": list(kin.frame_names), "f_R": r(fk.f_R), "f_p": r(fk.f_p),
        "hand_rpy": [list(d.arms[s].hand_rotation_rpy) for s in ("left", "right")],
        "capsules": [c.model_dump() for c in kin.robot.collision_capsules],  # what the loss uses
    }
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()


def save_checkpoint(path, state: dict) -> None:
    """Write a checkpoint dictionary atomically."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def train_command(robot, method: str | None = None) -> str:
    """The ``dextele train`` command that trains a checkpoint for ``robot`` (the hint of a mismatch).

    ``--robot NAME`` only when the name is registered for this very robot.yaml (built in, a plugin, or
    ``DEXTELE_ROBOT_PATH``); a robot loaded from a folder is named by that folder (``--robot-path DIR``),
    since its name alone is unknown to a plain ``dextele train``. ``--method`` when not the default.
    """
    import shlex

    from dextele.errors import PluginError
    from dextele.plugins import default, get_registry

    try:
        info = get_registry().get("robot", robot.name)
        registered = Path(info.value).expanduser().resolve() in (robot.folder, robot.yaml_path)
    except PluginError:
        registered = False
    where = f"--robot {shlex.quote(robot.name)}" if registered else f"--robot-path {shlex.quote(str(robot.folder))}"
    how = f" --method {method}" if method is not None and method != default("retarget_method") else ""
    return f"dextele train {where}{how} -o CKPT"


def load_checkpoint(path, kin=None, method: str | None = None) -> dict:
    """Read a checkpoint and check that it fits.

    Args:
        path: The ``.pt`` file.
        kin: The robot's kinematics it must match (skip the check when None).
        method: The method it must hold (skip when None).

    Returns:
        The checkpoint dictionary.

    Raises:
        CheckpointError: one line naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file; expected a .pt written by 'dextele train'")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unreadable file is the same user error
        raise CheckpointError(f"{path}: not a readable checkpoint ({first_line(exc)}); expected a .pt written by "
                              f"'dextele train'") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: format: {got!r}; expected {FORMAT!r} (a file written by 'dextele train')")
    if method is not None and state.get("method") != method:
        raise CheckpointError(f"{path}: method: checkpoint holds {state.get('method')!r}; expected {method!r} "
                              f"(train one with: dextele train --method {method} ...)")
    if kin is not None:
        name, h = kin.robot.name, kinematic_hash(kin)
        if state.get("robot") != name:
            raise CheckpointError(f"{path}: robot: checkpoint is for {state.get('robot')!r}; expected one for "
                                  f"{name!r} (train one with: {train_command(kin.robot, method)})")
        if state.get("robot_hash") != h:
            raise CheckpointError(f"{path}: robot_hash: {str(state.get('robot_hash'))[:12]} does not match the "
                                  f"kinematics of {name!r} ({h[:12]}); the robot changed since training, "
                                  f"retrain with: {train_command(kin.robot, method)}")
    return state
