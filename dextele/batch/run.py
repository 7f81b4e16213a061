"""Dataset-scale retargeting (``dextele batch``): a tree of motion files onto several robots and methods.

One *item* is (input file, robot, method). Its output mirrors the input's path under
``OUT/<robot>/<method>/``; a Sign HDF5 file (several clips) becomes a folder of one trajectory per clip.
Each item has a *key*, a hash of everything its output depends on (the input's bytes, the robot folder,
the method, the checkpoint's bytes, the options, the DexTele version); the key and the item's manifest row
are stored inside the output, so a rerun skips items whose output carries the same key and redoes the rest.
Outputs are written atomically, so a killed run leaves finished outputs or none.

Long DexTele motion files are split into chunks of ``chunk_frames`` that different workers retarget; every
chunk is retargeted with ``overlap`` extra frames on both sides (the methods are trackers with state and
``ik`` filters forwards and backwards) and only its own frames are kept. The method outputs are joined and
the motion limiter runs once over the whole clip, so the commands respect every limit exactly as unsplit;
the join differs from an unsplit run within the tolerance stated in docs/batch.md.
"""

from __future__ import annotations

import glob
import hashlib
import json
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dextele import __version__
from dextele.batch.context import MethodSetup, loaded
from dextele.errors import DexTeleError, InputError, first_line
from dextele.io import INFLATE_ERRORS

def motion_suffixes() -> tuple[str, ...]:
    """File extensions a folder is searched for: motion v1 ``.npz`` and every registered reader's."""
    from dextele.motion.readers import motion_readers

    return tuple(sorted({".npz", *(x for r in motion_readers().values() for x in r.suffixes)}))
#: inputs that hold several clips: one output folder per file
MULTI_CLIP_SUFFIXES = (".h5", ".hdf5")
#: the member of a trajectory file holding its manifest row (with the key)
ROW_MEMBER = "batch"
#: the file in a multi-clip output folder holding its manifest rows, written last
MULTI_MARKER = ".batch.json"


@dataclass
class Item:
    """One (input file, robot, method) of a batch.

    Attributes:
        source: The input file.
        rel: Its path relative to the folder or glob root it was found under (mirrored in the output).
        setup: The robot and method.
        output: Trajectory file, or output folder for a multi-clip input.
        key: Hash of everything the output depends on.
        frames: Frames of a DexTele motion file (from its header), None for other formats.
        axes: The ``--axes`` source axes of a non-DexTele input, or None.
    """

    source: Path
    rel: Path
    setup: MethodSetup
    output: Path
    key: str
    frames: int | None = None
    chunks: list[tuple[int, int]] = field(default_factory=list)
    axes: str | None = None

    @property
    def multi(self) -> bool:
        return self.source.suffix.lower() in MULTI_CLIP_SUFFIXES

    def row(self) -> dict:
        """The manifest fields known before the item runs."""
        return {"input": str(self.source), "rel": self.rel.as_posix(), "robot": self.setup.robot_name,
                "method": self.setup.method, "key": self.key, "version": __version__} | (
                    {"axes": self.axes} if self.axes else {})


# --------------------------------------------------------------------------------------------------
# planning (parent)
# --------------------------------------------------------------------------------------------------
def find_inputs(patterns) -> list[tuple[Path, Path]]:
    """``(file, path relative to its root)`` of every motion file the arguments name: a folder (searched
    recursively), a glob (``**`` allowed; relative to the part before the first wildcard) or a file.
    Sorted, each file once."""
    found: dict[Path, Path] = {}
    for pattern in map(str, patterns):
        path = Path(pattern)
        if glob.has_magic(pattern):
            root = Path(*[p for p in _prefix_parts(path)]) if _prefix_parts(path) else Path(".")
            files = [Path(f) for f in glob.glob(pattern, recursive=True) if Path(f).is_file()]
            if not files:
                raise InputError(f"{pattern}: matches no file; expected a glob of motion files")
        elif path.is_dir():
            root = path
            suffixes = motion_suffixes()
            files = [f for f in path.rglob("*") if f.is_file() and f.suffix.lower() in suffixes
                     and not f.name.startswith(".")]
            if not files:
                raise InputError(f"{path}: holds no motion file; expected files ending in {', '.join(suffixes)}")
        elif path.is_file():
            root, files = path.parent, [path]
        else:
            raise InputError(f"{pattern}: no such file or folder; expected motion files, folders or globs")
        for f in files:
            found.setdefault(f, f.relative_to(root))
    return sorted(found.items())


def _prefix_parts(path: Path) -> list[str]:
    parts = []
    for part in path.parts:
        if glob.has_magic(part):
            break
        parts.append(part)
    return parts


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def item_key(digest: str, setup: MethodSetup, options: dict) -> str:
    """The item's key: input bytes, robot folder, method, checkpoint bytes, options, DexTele version."""
    text = json.dumps({"input": digest, "robot": setup.robot_digest, "method": setup.method,
                       "checkpoint": setup.checkpoint_digest, "limit": setup.limit, "options": options,
                       "version": __version__}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def motion_frames(path: Path) -> int | None:
    """Frames of a DexTele motion ``.npz`` read from its ``left_arm_pos`` header (nothing inflated past
    it); None for any other file."""
    if path.suffix.lower() != ".npz":
        return None
    try:
        with zipfile.ZipFile(path) as archive, archive.open("left_arm_pos.npy") as stream:
            fmt = np.lib.format
            version = fmt.read_magic(stream)
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape = read(stream)[0]
        return int(shape[0]) if shape else None
    except (KeyError, *INFLATE_ERRORS):  # (a missing member; a damaged, encrypted or unsupported archive)
        return None  # the worker's reader reports what is wrong with it


def chunk_spans(frames: int, chunk_frames: int) -> list[tuple[int, int]]:
    """``[(a, b)]`` spans of at most ``chunk_frames`` covering ``frames`` (one span when it fits; the last
    span absorbs a remainder shorter than half a chunk)."""
    if chunk_frames <= 0 or frames <= chunk_frames * 1.5:
        return [(0, frames)]
    n = max(1, round(frames / chunk_frames))
    edges = np.linspace(0, frames, n + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def plan(files: list[tuple[Path, Path]], setups: list[MethodSetup], out: Path, chunk_frames: int = 0,
         overlap: int = 0, axes: str | None = None) -> list[Item]:
    """Every (file, setup) item with its output path, key and chunks (``chunk_frames`` 0: none; ``axes``: the
    inputs' ``--axes``, part of the key).

    Raises:
        InputError: two inputs would write the same output.
    """
    items, owners = [], {}
    for source, rel in files:
        digest = file_digest(source)
        frames = motion_frames(source)
        for setup in setups:
            multi = source.suffix.lower() in MULTI_CLIP_SUFFIXES
            output = out / setup.robot_name / setup.method / (rel.with_suffix("") if multi else rel.with_suffix(".npz"))
            if output in owners:
                raise InputError(f"{source}: writes {output}, as {owners[output]} does; expected inputs whose paths "
                                 f"differ in more than the extension")
            owners[output] = source
            chunks = chunk_spans(frames, chunk_frames) if frames else [(0, 0)]
            split = len(chunks) > 1  # an unsplit output does not depend on the chunking options
            options = {"chunks": chunks if split else None, "overlap": overlap if split else None} | (
                {"axes": axes} if axes else {})  # keys of runs without --axes stay as they were
            items.append(Item(source, rel, setup, output, item_key(digest, setup, options), frames, chunks, axes))
    return items


def finished_rows(item: Item) -> list[dict] | None:
    """The manifest rows stored in an item's output when it carries the item's key, else None."""
    try:
        if item.multi:
            rows = json.loads((item.output / MULTI_MARKER).read_text())
        else:
            with zipfile.ZipFile(item.output) as archive, archive.open(f"{ROW_MEMBER}.npy") as stream:
                rows = [json.loads(str(np.lib.format.read_array(stream, allow_pickle=False)))]
    except (KeyError, *INFLATE_ERRORS):
        return None  # (an unreadable output is redone)
    if not rows or any(not isinstance(r, dict) or r.get("key") != item.key for r in rows):
        return None
    return rows


# --------------------------------------------------------------------------------------------------
# tasks (workers)
# --------------------------------------------------------------------------------------------------
#: per worker: the last input read, so the chunks and the finish of one file read it once
_last_clips: tuple[tuple, list] | None = None


def _clips(source: Path, axes: str | None) -> list:
    global _last_clips
    from dextele.retarget.runner import load_clips

    stat = source.stat()
    tag = (str(source), stat.st_size, stat.st_mtime_ns, axes)
    if _last_clips is None or _last_clips[0] != tag:
        _last_clips = (tag, load_clips([source], axes=axes))
    return _last_clips[1]


def _save(robot, method: str, motion, q: np.ndarray, metrics: dict, path: Path, row: dict) -> dict:
    from dextele.trajectory import Trajectory, _json_safe

    row = _json_safe(row | {"output": str(path), "frames": int(motion.T), "metrics": metrics})
    Trajectory(robot=robot.name, method=method, fps=float(motion.fps), joint_names=robot.descriptor.actuated_joints,
               q=q, metrics=metrics, extra={ROW_MEMBER: np.array(json.dumps(row, allow_nan=False))}).save(path)
    return row


def _error_row(item_row: dict, exc: BaseException) -> dict:
    return item_row | {"status": "error", "error": first_line(exc), "error_kind":
                       "input" if isinstance(exc, InputError) else "internal", "frames": 0, "wall_s": 0.0}


def run_file(setup_key: str, source: str, output: str, multi: bool, item_row: dict) -> list[dict]:
    """Retarget every clip of one input file, write the outputs, return their manifest rows (an error row
    when the file cannot be read or retargeted)."""
    from dextele.io import atomic_write_text
    from dextele.progress import progress_bar
    from dextele.retarget.runner import run_method, trajectory_metrics

    start = time.perf_counter()
    try:
        robot, rt = loaded(setup_key)
        clips = _clips(Path(source), item_row.get("axes"))
        if not multi and len(clips) != 1:
            raise InputError(f"{source}: holds {len(clips)} clips; expected one")
        rows = []
        for name, motion in clips:
            t0 = time.perf_counter()
            with progress_bar(motion.T, f"{item_row['rel']} {item_row['method']}"):  # drawn by --jobs 1 only
                q, raw = run_method(rt, motion, stream=False)
            metrics = trajectory_metrics(motion, robot, q, raw)
            path = Path(output) / f"{name}.npz" if multi else Path(output)
            row = item_row | {"clip": name, "status": "ok", "error": None, "chunks": 1}
            wall = (time.perf_counter() - start) if not multi else (time.perf_counter() - t0)
            rows.append(_save(robot, item_row["method"], motion, q, metrics, path, row | {"wall_s": wall}))
        if multi:
            atomic_write_text(Path(output) / MULTI_MARKER, json.dumps(rows, allow_nan=False))
        return rows
    except (DexTeleError, OSError, ValueError) as exc:
        return [_error_row(item_row | {"clip": None}, exc)]


def run_chunk(setup_key: str, source: str, a: int, b: int, overlap: int,
              axes: str | None = None) -> tuple[np.ndarray, float]:
    """The method's output (before the motion limiter) for frames ``[a, b)`` of a one-clip file (read with
    ``axes``), from a run over ``[a - overlap, b + overlap)``; and the seconds it took."""
    from dextele.retarget.limiter import LimitedRetargeter

    start = time.perf_counter()
    _, rt = loaded(setup_key)
    (_, motion), = _clips(Path(source), axes)
    lo, hi = max(0, a - overlap), min(motion.T, b + overlap)
    method = rt.method if isinstance(rt, LimitedRetargeter) else rt
    raw = np.asarray(method.retarget(motion.slice(lo, hi)), dtype=float)
    return raw[a - lo:b - lo], time.perf_counter() - start


def finish_chunks(setup_key: str, source: str, output: str, item_row: dict, raws: list[np.ndarray],
                  seconds: float) -> list[dict]:
    """Join a file's chunk outputs, run the motion limiter over the whole clip, score and write it."""
    from dextele.retarget.limiter import LimitedRetargeter
    from dextele.retarget.runner import trajectory_metrics

    start = time.perf_counter()
    try:
        robot, rt = loaded(setup_key)
        (name, motion), = _clips(Path(source), item_row.get("axes"))
        raw = np.vstack(raws)
        if raw.shape[0] != motion.T:
            raise DexTeleError(f"{source}: chunks hold {raw.shape[0]} frames; expected {motion.T}")
        limited = isinstance(rt, LimitedRetargeter)
        q = rt.limit(motion, raw) if limited else raw
        metrics = trajectory_metrics(motion, robot, q, raw if limited else None)
        row = item_row | {"clip": name, "status": "ok", "error": None, "chunks": len(raws),
                          "wall_s": seconds + time.perf_counter() - start}
        return [_save(robot, item_row["method"], motion, q, metrics, Path(output), row)]
    except (DexTeleError, OSError, ValueError) as exc:
        return [_error_row(item_row | {"clip": None}, exc)]


# --------------------------------------------------------------------------------------------------
# the run (parent)
# --------------------------------------------------------------------------------------------------
@dataclass
class BatchResult:
    """What a batch did: every manifest row (sorted) and how many items were reused or redone."""

    rows: list[dict]
    reused: int
    done: int
    failed: int
    wall_s: float


def row_order(row: dict) -> tuple:
    """Manifest order: input, clip, robot, method."""
    return (row["input"], row.get("clip") or "", row["robot"], row["method"])


def run_items(items: list[Item], executor, overlap: int, resume: bool = True, progress: bool = True) -> BatchResult:
    """Run every item whose output is missing or stale on ``executor``; reuse the rest.

    Chunked items run as one task per chunk, then one task that joins and limits them; other items as one
    task. A task that raises (or whose worker is lost for good) becomes the item's error row.
    """
    import concurrent.futures as cf

    from tqdm import tqdm

    start = time.perf_counter()
    rows, pending = [], []
    for item in items:
        old = finished_rows(item) if resume else None
        if old is not None:  # the paths as this run names them (the key does not depend on them)
            rows.extend(r | {"input": str(item.source), "rel": item.rel.as_posix(), "output": str(
                item.output / f"{r['clip']}.npz" if item.multi else item.output)} for r in old)
        else:
            pending.append(item)
    reused = len(items) - len(pending)
    show = None if progress else True  # tqdm disable: None draws only on a terminal, True never
    job = tqdm(total=len(pending), desc="batch", unit="file", disable=show, dynamic_ncols=True)
    bars: dict[int, tqdm] = {}
    futures: dict[cf.Future, tuple] = {}
    chunk_out: dict[int, list] = {}

    def submit_item(i: int, item: Item) -> None:
        if len(item.chunks) > 1:
            chunk_out[i] = [None] * len(item.chunks)
            bars[i] = tqdm(total=item.frames, desc=f"{item.rel} {item.setup.method}", unit="frame", leave=False,
                           disable=show, dynamic_ncols=True)
            for c, (a, b) in enumerate(item.chunks):
                futures[executor.submit(run_chunk, item.setup.key, str(item.source), a, b, overlap,
                                        item.axes)] = ("chunk", i, c)
        else:
            futures[executor.submit(run_file, item.setup.key, str(item.source), str(item.output), item.multi,
                                    item.row())] = ("file", i, None)

    for i, item in enumerate(pending):
        submit_item(i, item)
    failed = 0
    while futures:
        finished, _ = cf.wait(list(futures), return_when=cf.FIRST_COMPLETED)
        for future in finished:
            kind, i, c = futures.pop(future)
            item = pending[i]
            try:
                result = future.result()
            except Exception as exc:  # noqa: BLE001 (a task failed for good: its item's error row)
                result = exc
            if kind == "chunk":
                if chunk_out.get(i) is None:
                    continue  # an earlier chunk of this item failed
                if isinstance(result, Exception):
                    chunk_out[i] = None
                    result = [_error_row(item.row() | {"clip": None}, result)]
                else:
                    chunk_out[i][c] = result
                    a, b = item.chunks[c]
                    bars[i].update(b - a)
                    if any(r is None for r in chunk_out[i]):
                        continue
                    raws, seconds = zip(*chunk_out.pop(i))
                    try:
                        futures[executor.submit(finish_chunks, item.setup.key, str(item.source), str(item.output),
                                                item.row(), list(raws), float(sum(seconds)))] = ("finish", i, None)
                        continue
                    except Exception as exc:  # noqa: BLE001 (the executor is gone, e.g. a local worker crashed)
                        result = [_error_row(item.row() | {"clip": None}, exc)]
            elif isinstance(result, Exception):
                result = [_error_row(item.row() | {"clip": None}, result)]
            if i in bars:
                bars.pop(i).close()
            rows.extend(result)
            failed += any(r["status"] != "ok" for r in result)
            job.update(1)
            job.set_postfix(failed=failed, refresh=False)
    job.close()
    rows.sort(key=row_order)
    return BatchResult(rows, reused, len(pending) - failed, failed, time.perf_counter() - start)
