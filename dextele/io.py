"""Atomic file output: write to a temporary file in the target folder, then rename over the target.

A crash or an error half-way leaves the previous file (or nothing) in place, never a partial file.
"""

from __future__ import annotations

import contextlib
import io
import json
import lzma
import os
import pickle
import pickletools
import re
import tempfile
import time
import zipfile
import zlib
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from dextele.errors import first_line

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


# --------------------------------------------------------------------------------------------------
# Bounded reading of input files (docs/frames.md, "Reading untrusted files")
# --------------------------------------------------------------------------------------------------
#: Default cap on the memory one input file may expand to [bytes]: the members of an ``.npz`` after
#: inflating (as their zip entries declare them, checked before inflating), one ``.npy`` array (as its
#: header declares it, checked before allocating), a pickle file. ``DEXTELE_MAX_INPUT_BYTES`` overrides it.
MAX_INPUT_BYTES = 1 << 30
#: Deepest nesting of JSON arrays and objects accepted in input files (e.g. a motion's ``meta``).
MAX_JSON_DEPTH = 64
_READ_CHUNK = 1 << 24
#: a JSON string literal, or an unterminated one up to the end (so a failed match never rescans the text)
_JSON_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"?', re.DOTALL)
_BRACKET_STEP = np.zeros(256, dtype=np.int8)  # +1 for [ and {, -1 for ] and }
_BRACKET_STEP[[ord("["), ord("{")]] = 1
_BRACKET_STEP[[ord("]"), ord("}")]] = -1
#: what inflating a damaged or unsupported zip member raises (and opening a damaged archive:
#: :class:`zipfile.BadZipFile`, :class:`NotImplementedError` for a zip version this reader lacks)
INFLATE_ERRORS = (zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, OSError, RuntimeError,
                   NotImplementedError, ValueError)


try:
    from numpy._core import numeric as _np_numeric
except ImportError:  # numpy < 2
    from numpy.core import numeric as _np_numeric

#: the globals a pickled numpy array needs with pickle protocol 5 (numpy 2 and 1.x module names)
NUMPY_BUFFER_GLOBALS = {
    ("numpy", "dtype"): np.dtype,
    ("numpy._core.numeric", "_frombuffer"): _np_numeric._frombuffer,
    ("numpy.core.numeric", "_frombuffer"): _np_numeric._frombuffer,
}


class DisallowedGlobal(Exception):
    """A pickle named a global outside its allow-list; the message is ``module.name``."""


class _AllowListUnpickler(pickle.Unpickler):
    """Resolves only the globals of an allow-list; anything else stops the load before it is called."""

    def __init__(self, file, allowed: Mapping[tuple[str, str], object]):
        super().__init__(file)
        self._allowed = allowed

    def find_class(self, module: str, name: str):
        module = "builtins" if module == "__builtin__" else module  # protocol 0-2 pickles use Python 2's name
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise DisallowedGlobal(f"{module}.{name}") from None


def unpickle_allowed(raw: bytes, allowed: Mapping[tuple[str, str], object]) -> object:
    """Unpickle ``raw`` running no code from it: a global the pickle names resolves only through ``allowed``
    (``(module, name) -> object``), so nothing else is imported or called. Memo indices a pickle of this
    size cannot have are refused before loading (the C unpickler would allocate memory for them).

    Raises:
        DisallowedGlobal: a global outside ``allowed`` (its ``module.name``).
        Exception: whatever a broken pickle raises (``pickle.UnpicklingError``, ``EOFError``, ...).
    """
    for n_ops, (op, arg, _) in enumerate(pickletools.genops(raw)):
        if op.name in ("PUT", "BINPUT", "LONG_BINPUT") and int(arg) > n_ops:
            raise pickle.UnpicklingError(f"memo index {arg} at opcode {n_ops}")
    return _AllowListUnpickler(io.BytesIO(raw), allowed).load()


def max_input_bytes(error: type[Exception]) -> int:
    """The input cap [bytes]: ``DEXTELE_MAX_INPUT_BYTES`` if set, else :data:`MAX_INPUT_BYTES`.

    Args:
        error: Exception class raised when the variable is not a positive integer.
    """
    raw = os.environ.get("DEXTELE_MAX_INPUT_BYTES")
    if raw is None:
        return MAX_INPUT_BYTES
    if not raw.strip().isdigit() or int(raw) <= 0:
        raise error(f"DEXTELE_MAX_INPUT_BYTES: {raw!r}; expected a positive whole number of bytes")
    return int(raw)


def over_cap(where: str, what: str, nbytes: int, cap: int) -> str:
    """The message for input larger than the cap (``where``: file and field; ``what``: what is that big)."""
    return (f"{where}: {what} of {nbytes} bytes exceeds the input cap of {cap} bytes; expected a smaller "
            f"file (raise the cap with DEXTELE_MAX_INPUT_BYTES)")


def read_npz(path: os.PathLike | str, error: type[Exception], expected: str) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` (no pickles), read within the input cap, or one-line ``error``.

    Every member must be an ``.npy`` array. The sizes the zip entries declare are checked against
    :func:`max_input_bytes` before anything is inflated, and each array's header against its entry before
    the array is allocated (see :func:`read_npy_stream`).

    Args:
        path: The file.
        error: Exception class to raise (an :class:`~dextele.errors.InputError` subclass).
        expected: What the file should be, for the message (e.g. ``"a DexTele motion v1 .npz"``).

    Returns:
        ``{member name without .npy: array}`` in archive order.
    """
    path = Path(path)
    cap = max_input_bytes(error)
    arrays = {}
    with _open_zip(path, error, expected) as archive:
        infos = archive.infolist()
        total = sum(info.file_size for info in infos)
        if total > cap:
            raise error(over_cap(str(path), f"{len(infos)} members, inflated", total, cap))
        for info in infos:
            if info.is_dir() or not info.filename.endswith(".npy"):
                raise error(f"{path}: {info.filename}: not an .npy member; expected {expected} holding only "
                            f".npy arrays")
            key = info.filename[:-len(".npy")]
            try:
                with archive.open(info) as stream:
                    arrays[key] = read_npy_stream(stream, info.file_size, f"{path}: {key}", error, cap)
            except INFLATE_ERRORS as exc:
                raise error(f"{path}: {key}: cannot inflate ({first_line(exc)}); expected {expected}") from None
    return arrays


def npz_keys(path: os.PathLike | str, error: type[Exception], expected: str) -> list[str]:
    """The array names of an ``.npz`` without inflating anything (from its zip directory), or ``error``.

    Args:
        path: The file.
        error: Exception class to raise.
        expected: What the file should be, for the message.
    """
    with _open_zip(Path(path), error, expected) as archive:
        return [name[:-len(".npy")] if name.endswith(".npy") else name for name in archive.namelist()]


def read_npy(path: os.PathLike | str, error: type[Exception], expected: str) -> np.ndarray:
    """The array of an ``.npy`` file (no pickles), read within the input cap, or one-line ``error``.

    Args:
        path: The file.
        error: Exception class to raise.
        expected: What the file should be, for the message.
    """
    path = Path(path)
    cap = max_input_bytes(error)
    try:
        with open(path, "rb") as stream:
            return read_npy_stream(stream, os.fstat(stream.fileno()).st_size, str(path), error, cap)
    except FileNotFoundError:
        raise error(f"{path}: no such file; expected {expected}") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({first_line(exc)}); expected {expected}") from None


def read_npy_stream(stream, size: int, where: str, error: type[Exception], cap: int) -> np.ndarray:
    """One ``.npy`` array from a binary stream of ``size`` bytes, checked before it is allocated.

    The header (format 1.0 or 2.0) is parsed by ``numpy.lib.format``; arrays of Python objects are
    refused (they would need unpickling), and so is a shape whose bytes exceed ``cap`` or what the stream
    holds after the header. The data is then read in chunks straight into the array.

    Args:
        stream: Positioned at the start of the ``.npy`` bytes.
        size: Bytes in the stream [bytes].
        where: File (and member) for messages.
        error: Exception class to raise.
        cap: Largest array accepted [bytes].
    """
    fmt = np.lib.format
    try:
        version = fmt.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(stream)
        else:
            raise ValueError(f"format version {version[0]}.{version[1]}; only 1.0 and 2.0 are read")
    except (ValueError, TypeError) as exc:
        raise error(f"{where}: not a readable .npy array ({first_line(exc)}); expected an array written by "
                    f"numpy.save") from None
    if dtype.hasobject:
        raise error(f"{where}: dtype {dtype} holds Python objects (pickled); expected numbers or text")
    count = 1
    for n in shape:
        count *= n
    nbytes = count * dtype.itemsize
    if max(count, nbytes) > cap:
        raise error(over_cap(where, f"shape {list(shape)} {dtype}", max(count, nbytes), cap))
    held = size - stream.tell()
    if nbytes > held:
        raise error(f"{where}: header claims shape {list(shape)} {dtype} ({nbytes} bytes) but {held} bytes "
                    f"follow it; expected a complete array")
    flat = np.empty(count, dtype)
    if nbytes:
        view = memoryview(flat.view(np.uint8))
        done = 0
        while done < nbytes:
            got = stream.readinto(view[done:done + _READ_CHUNK])
            if not got:
                raise error(f"{where}: data ends after {done} of {nbytes} bytes; expected a complete array")
            done += got
    return flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)


def loads_json(text: str, error: type[Exception], where: str) -> object:
    """Parse JSON from an input file, refusing nesting deeper than :data:`MAX_JSON_DEPTH` before parsing.

    Args:
        text: The JSON text.
        error: Exception class to raise.
        where: File and field for messages (e.g. ``"clip.npz: meta"``).
    """
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise error(f"{where}: JSON nested {depth} levels deep; expected at most {MAX_JSON_DEPTH}")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{where}: not valid JSON ({exc.msg} at char {exc.pos}); expected a JSON object") from None


def json_depth(text: str) -> int:
    """How deep ``[`` and ``{`` nest in ``text``, outside JSON strings, from its shallowest point, without
    parsing it (the VLM reply parser and the file readers share it).

    Strings are skipped as JSON reads them from the start of ``text``; the depth counts from the lowest
    running level, so stray closing brackets (e.g. in prose before an object) cannot hide the depth. Linear
    in ``len(text)``. On malformed text it may over-count, never under-count, the depth a parser would reach.

    Args:
        text: JSON, or prose holding JSON.

    Returns:
        The largest nesting depth (0 without brackets).
    """
    skeleton = _JSON_STRING.sub("", text).encode("utf-8", "surrogatepass")
    level = np.cumsum(_BRACKET_STEP[np.frombuffer(skeleton, dtype=np.uint8)], dtype=np.int64)
    if level.size == 0:
        return 0
    floor = np.minimum.accumulate(np.minimum(level, 0))
    return int((level - floor).max())


def _open_zip(path: Path, error: type[Exception], expected: str) -> zipfile.ZipFile:
    """``zipfile.ZipFile(path)`` (its directory only), or one-line ``error`` saying what the file is."""
    try:
        return zipfile.ZipFile(path)
    except FileNotFoundError:
        raise error(f"{path}: no such file; expected {expected}") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, NotImplementedError) as exc:
        # (NotImplementedError: a directory entry naming a zip version this reader lacks, e.g. a flipped byte)
        raise error(f"{path}: not a readable .npz ({_not_a_zip(path, exc)}); expected {expected}") from None


def _not_a_zip(path: Path, exc: Exception) -> str:
    """What a file that is not a zip archive seems to be."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(6)
    except OSError:
        return first_line(exc)
    if not head:
        return "the file is empty"
    if head == b"\x93NUMPY":
        return "it is a single .npy array, not a zip archive of them"
    return "not a zip archive"
