"""Atomic file output: write to a temporary file in the target folder, then rename over the target.

A crash or an error half-way leaves the previous file (or nothing) in place, never a partial file.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np


STALE_TEMP_AGE_S = 24 * 3600.0
"""A temporary file of an atomic write older than this [s] is a leftover even when its owner's pid is alive
(the pid was reused by another process)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    except OverflowError:
        return False
    return True


def remove_stale_temps(path: os.PathLike | str, suffix: str | None = None) -> list[Path]:
    """Delete temporary files that killed atomic writes to ``path`` left behind.

    A temporary file is named ``.<name>.tmp-<pid>-<8 random chars><suffix>``; it is stale when process
    ``<pid>`` no longer exists, or when it has not been modified for :data:`STALE_TEMP_AGE_S`. Files of the
    format before the pid was recorded (``.<name>.<8 random chars><suffix>``) are stale by age only.

    Args:
        path: The target of the atomic writes.
        suffix: The temporary files' suffix (default: that of ``path``).

    Returns:
        The files removed.
    """
    path = Path(path)
    suffix = suffix if suffix is not None else path.suffix
    name, tail = re.escape(path.name), re.escape(suffix)
    with_pid = re.compile(rf"\.{name}\.tmp-(\d+)-[a-z0-9_]{{8}}{tail}")
    legacy = re.compile(rf"\.{name}\.[a-z0-9_]{{8}}{tail}")
    removed = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        match = with_pid.fullmatch(entry.name)
        if match is None and legacy.fullmatch(entry.name) is None:
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            old = now - entry.stat(follow_symlinks=False).st_mtime > STALE_TEMP_AGE_S
            if old or (match is not None and not _pid_alive(int(match.group(1)))):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:  # another writer removed or renamed it first
            continue
    return removed


@contextlib.contextmanager
def atomic_path(path: os.PathLike | str, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it to ``path``, on error delete it.

    The temporary file is ``.<name>.tmp-<pid>-XXXXXXXX<suffix>`` in the target's folder. A process killed
    half-way (``kill -9``) cannot delete it; the next atomic write to the same target does
    (:func:`remove_stale_temps`).

    Args:
        path: Final destination.
        suffix: Suffix of the temporary file (default: that of ``path``, so tools that look at the
            extension, e.g. video writers, still work).
    """
    path = Path(path)
    suffix = suffix if suffix is not None else path.suffix
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path, suffix)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(path: os.PathLike | str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: os.PathLike | str, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savez(path: os.PathLike | str, **arrays) -> None:
    """``np.savez_compressed`` to ``path`` atomically (the name is kept exactly, no ``.npz`` appended)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def read_npz(path: os.PathLike | str, error: type[Exception], expected: str) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` (no pickles), or one-line ``error`` naming the file and what was expected.

    Args:
        path: The file.
        error: Exception class to raise (an :class:`~dextele.errors.InputError` subclass).
        expected: What the file should be, for the message (e.g. ``"a DexTele motion v1 .npz"``).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except FileNotFoundError:
        raise error(f"{path}: no such file; expected {expected}") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise error(f"{path}: not a readable .npz ({reason}); expected {expected}") from None
