"""What a worker needs to retarget: a robot, a method and its checkpoint, shipped once per worker as bytes.

A :class:`MethodSetup` holds the robot's folder (``robot.yaml``, URDF, meshes) and the checkpoint as bytes,
so a worker on another machine needs DexTele installed but neither the robot folder nor the checkpoint
file. The worker writes them once into content-addressed files under the temporary folder and builds the
retargeter once (:func:`init_worker`); tasks then name the setup by :attr:`MethodSetup.key`.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from dextele.errors import InputError
from dextele.io import atomic_write_bytes

#: a robot folder larger than this is not shipped (it would be sent to every worker) [bytes]
MAX_ROBOT_BYTES = 256 << 20


def _digest(*parts: bytes) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()


@dataclass(frozen=True)
class MethodSetup:
    """One (robot, method, checkpoint, limiter) combination, self-contained.

    Attributes:
        robot_name: The robot's name.
        robot_files: ``((path relative to the robot folder, bytes), ...)``: ``robot.yaml`` and every file
            beside it.
        method: Registered method name.
        checkpoint: Checkpoint bytes for a learned method (None: none, untrained or not a learned method).
        limit: Follow the method with the motion limiter.
        options: The method's own options, ``((key, value), ...)`` (e.g. ``(("lookahead", 2),)``).
    """

    robot_name: str
    robot_files: tuple[tuple[str, bytes], ...]
    method: str
    checkpoint: bytes | None
    limit: bool
    options: tuple[tuple[str, object], ...] = ()

    @property
    def robot_digest(self) -> str:
        """Hash of the robot folder's paths and bytes (descriptor, URDF, meshes)."""
        return _digest(*(p.encode() + b"\0" + data for p, data in self.robot_files))

    @property
    def checkpoint_digest(self) -> str:
        """Hash of the checkpoint bytes (``none`` without one)."""
        return _digest(self.checkpoint) if self.checkpoint is not None else "none"

    @property
    def key(self) -> str:
        """Names the setup in tasks: robot, method, checkpoint, limiter and options."""
        options = "".join(f":{k}={v!r}" for k, v in self.options)
        return (f"{self.robot_name}:{self.method}:{self.robot_digest[:16]}:{self.checkpoint_digest[:16]}:"
                f"{int(self.limit)}{options}")


def robot_files(robot) -> tuple[tuple[str, bytes], ...]:
    """The files of a robot's folder as ``(relative path, bytes)``, sorted; the URDF must lie inside it."""
    folder = robot.folder.resolve()
    try:
        robot.urdf_path.relative_to(folder)
    except ValueError:
        raise InputError(f"{robot.yaml_path}: urdf: {robot.descriptor.urdf!r} lies outside the robot folder; "
                         f"expected it inside {folder} (the folder is what is sent to the workers)") from None
    files, total = [], 0
    for path in sorted(folder.rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts and path.suffix not in (".png", ".md"):
            data = path.read_bytes()
            total += len(data)
            files.append((path.relative_to(folder).as_posix(), data))
    if total > MAX_ROBOT_BYTES:
        raise InputError(f"{folder}: robot folder of {total} bytes; expected at most {MAX_ROBOT_BYTES} bytes to "
                         f"send to every worker")
    return tuple(files)


def checkpoint_path(method: str, robot, checkpoint) -> Path | None:
    """The checkpoint a method will load for ``robot``: ``checkpoint`` if given, else the one the robot ships
    for a learned method (None for a method without checkpoints, a robot that ships none for it, or
    ``checkpoint=False``: explicitly untrained)."""
    from dextele.retarget.api import trainable_methods

    learned = trainable_methods()
    if method not in learned:
        return None
    if checkpoint not in (None, False) and not Path(checkpoint).is_file():
        raise InputError(f"--checkpoint: {checkpoint}: no such file; expected a checkpoint from 'dextele train'")
    path = learned[method].resolve_checkpoint(robot, checkpoint)
    return None if path is None else Path(path)


def method_setup(robot, method: str, checkpoint=None, limit: bool = True, options: dict | None = None) -> MethodSetup:
    """The :class:`MethodSetup` of a loaded robot and a method name (the checkpoint resolved and read;
    ``options``: the method's own)."""
    from dextele.plugins import get_registry

    get_registry().get("retarget_method", method)  # an unknown method fails here, in the parent
    path = checkpoint_path(method, robot, checkpoint)
    return MethodSetup(robot.name, robot_files(robot), method, path.read_bytes() if path else None, limit,
                       tuple(sorted((options or {}).items())))


# --------------------------------------------------------------------------------------------------
# worker side
# --------------------------------------------------------------------------------------------------
#: per worker process: setup key -> (robot, retargeter)
_loaded: dict[str, tuple] = {}


def _materialise(setup: MethodSetup) -> tuple[Path, Path | None]:
    """The robot folder and checkpoint written under the temporary folder, once per content."""
    base = Path(tempfile.gettempdir()) / f"dextele-{os.getuid() if hasattr(os, 'getuid') else 0}"
    folder = base / f"robot-{setup.robot_digest[:20]}"
    for rel, data in setup.robot_files:
        target = folder / rel
        if not target.is_file() or target.stat().st_size != len(data):
            atomic_write_bytes(target, data)
    ckpt = None
    if setup.checkpoint is not None:
        ckpt = base / f"checkpoint-{setup.checkpoint_digest[:20]}.pt"
        if not ckpt.is_file() or ckpt.stat().st_size != len(setup.checkpoint):
            atomic_write_bytes(ckpt, setup.checkpoint)
    return folder, ckpt


def load_setup(setup: MethodSetup) -> tuple:
    """``(robot, retargeter)`` of a setup, built once per process."""
    if setup.key not in _loaded:
        import warnings

        from dextele.retarget.api import make_retargeter
        from dextele.robot import load_descriptor

        folder, ckpt = _materialise(setup)
        robot = load_descriptor(folder)
        with warnings.catch_warnings():  # --no-limit's warning is printed once by the parent
            warnings.simplefilter("ignore")
            rt = make_retargeter(setup.method, robot, ckpt, limit=setup.limit, **dict(setup.options))
        _loaded[setup.key] = (robot, rt)
    return _loaded[setup.key]


def init_worker(setups, threads: int = 1) -> None:
    """Per-worker initializer: one torch thread (the workers are the parallelism), every setup loaded."""
    import torch

    torch.set_num_threads(threads)
    for setup in setups:
        load_setup(setup)


def loaded(key: str) -> tuple:
    """``(robot, retargeter)`` of a setup :func:`init_worker` loaded in this process."""
    try:
        return _loaded[key]
    except KeyError:
        raise RuntimeError(f"setup {key} was not loaded in this worker (init_worker not run)") from None


def register(setup: MethodSetup, robot, rt) -> None:
    """Use an already built ``(robot, retargeter)`` for ``setup`` in this process (the in-process executor
    needs no copy of the robot)."""
    _loaded[setup.key] = (robot, rt)
