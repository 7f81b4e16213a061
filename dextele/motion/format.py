"""The DexTele motion v1 format: a typed, validated in-memory clip and its ``.npz`` file.

Units are metres; positions are in the torso frame (origin at the midpoint of the shoulders, x forward out
of the chest, y to the person's left, z up); quaternions are ``x, y, z, w``. A part-frame that is entirely
NaN (e.g. ``left_hand_pos[t]``) marks that part as missing in that frame; any other non-finite value is an
error, and so is a present part whose points coincide (:func:`check_extent`). The segment frames behind
``*_arm_quat`` are defined in ``docs/frames.md``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dextele.errors import MotionError
from dextele.io import atomic_savez, loads_json, read_npz

FORMAT = "dextele-motion-v1"
PARTS = ("left_arm", "right_arm", "left_hand", "right_hand")
SIDES = ("left", "right")
#: key -> shape after the frame axis
ARRAY_KEYS = {
    "left_arm_pos": (3, 3), "right_arm_pos": (3, 3),
    "left_arm_quat": (3, 4), "right_arm_quat": (3, 4),
    "left_hand_pos": (21, 3), "right_hand_pos": (21, 3),
}
KEYS = ("fps", *ARRAY_KEYS, "meta")
#: a quaternion whose norm is further than this from 1 is rejected
QUAT_NORM_TOLERANCE = 1e-3
#: accepted frame rates [Hz] (slowest, fastest), bounds included
FPS_RANGE = (1e-3, 1e4)
#: a position coordinate further than this from the torso origin [m] is rejected (no body is that big;
#: such values come from wrong units or corrupt files, and make solvers fail)
MAX_COORDINATE_M = 1e3
#: a present arm segment (shoulder-elbow, elbow-wrist) or hand (its points' spread about the wrist) shorter
#: than this [m] is rejected: its points coincide (a human forearm is ~0.25 m, a hand ~0.18 m)
MIN_EXTENT_M = 1e-3
_SHAPE_TEXT = {(3, 3): "[T, 3, 3]", (3, 4): "[T, 3, 4]", (21, 3): "[T, 21, 3]"}


@dataclass
class Motion:
    """A human motion clip (DexTele motion v1). Validated on construction.

    Attributes:
        fps: Frames per second [Hz], > 0.
        left_arm_pos: [T, 3, 3] shoulder, elbow, wrist positions [m].
        right_arm_pos: [T, 3, 3].
        left_arm_quat: [T, 3, 4] orientation (``x, y, z, w``) of upper arm, forearm, hand in the torso frame.
        right_arm_quat: [T, 3, 4].
        left_hand_pos: [T, 21, 3] hand joints in MediaPipe order [m], torso frame.
        right_hand_pos: [T, 21, 3].
        meta: JSON-serialisable facts (source, subject, ...).
    """

    fps: float
    left_arm_pos: np.ndarray
    right_arm_pos: np.ndarray
    left_arm_quat: np.ndarray
    right_arm_quat: np.ndarray
    left_hand_pos: np.ndarray
    right_hand_pos: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ARRAY_KEYS:
            setattr(self, key, np.asarray(getattr(self, key), dtype=float))
        self.fps = float(self.fps) if np.ndim(self.fps) == 0 else self.fps
        self.meta = dict(self.meta)
        validate_arrays(self.arrays() | {"fps": self.fps}, source="Motion")
        try:
            json.dumps(self.meta)
        except (TypeError, ValueError) as exc:
            raise MotionError(f"Motion: meta: not JSON-serialisable ({exc}); expected a JSON object") from None

    # ---- views -----------------------------------------------------------------------------------
    @property
    def T(self) -> int:
        """Number of frames."""
        return int(self.left_arm_pos.shape[0])

    @property
    def duration(self) -> float:
        """Clip length [s] (``T / fps``)."""
        return self.T / self.fps

    def arrays(self) -> dict[str, np.ndarray]:
        """The six arrays by file key."""
        return {key: getattr(self, key) for key in ARRAY_KEYS}

    def arm_pos(self, side: str) -> np.ndarray:
        """[T, 3, 3] shoulder/elbow/wrist of ``side`` (``left`` or ``right``)."""
        return getattr(self, f"{_side(side)}_arm_pos")

    def arm_quat(self, side: str) -> np.ndarray:
        """[T, 3, 4] upper arm/forearm/hand orientation of ``side``."""
        return getattr(self, f"{_side(side)}_arm_quat")

    def hand_pos(self, side: str) -> np.ndarray:
        """[T, 21, 3] hand joints of ``side``."""
        return getattr(self, f"{_side(side)}_hand_pos")

    def missing(self, part: str) -> np.ndarray:
        """bool [T]: frames in which ``part`` (one of :data:`PARTS`) is missing (all NaN)."""
        if part not in PARTS:
            raise MotionError(f"Motion.missing: part {part!r} is unknown; expected one of {', '.join(PARTS)}")
        key = f"{part}_pos"
        return np.isnan(getattr(self, key)).all(axis=(1, 2))

    def valid(self, part: str) -> np.ndarray:
        """bool [T]: frames in which ``part`` is present (``~missing(part)``)."""
        return ~self.missing(part)

    # ---- editing -----------------------------------------------------------------------------------
    def slice(self, a: int, b: int) -> "Motion":
        """Frames ``a`` up to (not including) ``b`` as a new clip (Python slice semantics, non-empty)."""
        idx = range(self.T)[a:b]
        if len(idx) == 0:
            raise MotionError(f"Motion.slice: frames [{a}:{b}] of a {self.T}-frame clip are empty; "
                              f"expected at least one frame")
        return self._take(slice(idx.start, idx.stop, idx.step))

    def frame(self, t: int) -> "Motion":
        """Frame ``t`` as a one-frame clip (negative ``t`` counts from the end)."""
        if not -self.T <= t < self.T:
            raise MotionError(f"Motion.frame: frame {t} is out of range; expected -{self.T} <= t < {self.T}")
        t = t % self.T
        return self._take(slice(t, t + 1))

    def _take(self, sel) -> "Motion":
        return Motion(fps=self.fps, meta=dict(self.meta), **{k: v[sel].copy() for k, v in self.arrays().items()})

    def replace(self, **changes) -> "Motion":
        """A copy with some fields replaced (validated again)."""
        fields = {"fps": self.fps, "meta": dict(self.meta)} | {k: v.copy() for k, v in self.arrays().items()}
        return Motion(**(fields | changes))


def _side(side: str) -> str:
    if side not in SIDES:
        raise MotionError(f"Motion: side {side!r} is unknown; expected 'left' or 'right'")
    return side


def validate_arrays(data: dict, source: str) -> None:
    """Check fps and the six arrays of a motion v1 clip.

    Args:
        data: ``fps`` and the keys of :data:`ARRAY_KEYS` (numpy arrays).
        source: File name (or ``"Motion"``) that error messages start with.

    Raises:
        MotionError: one line ``<source>: <key>: <problem>; expected ...``.
    """
    fps = np.asarray(data["fps"])
    if fps.ndim != 0 or fps.dtype.kind not in "iuf":
        raise MotionError(f"{source}: fps: got shape {list(fps.shape)} dtype {fps.dtype}; expected a real scalar > 0")
    if not np.isfinite(fps) or fps <= 0:
        raise MotionError(f"{source}: fps: got {float(fps)}; expected a finite number > 0")
    if not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise MotionError(f"{source}: fps: got {float(fps):g}; expected {FPS_RANGE[0]:g} <= fps <= "
                          f"{FPS_RANGE[1]:g} [Hz]")

    T = None
    for key, tail in ARRAY_KEYS.items():
        arr = np.asarray(data[key])
        if arr.dtype.kind not in "iuf":
            raise MotionError(f"{source}: {key}: dtype {arr.dtype}; expected real numbers")
        if arr.ndim != 3 or arr.shape[1:] != tail:
            raise MotionError(f"{source}: {key}: shape {list(arr.shape)}; expected {_SHAPE_TEXT[tail]}")
        if T is None:
            T = arr.shape[0]
            if T == 0:
                raise MotionError(f"{source}: {key}: 0 frames; expected T >= 1")
        elif arr.shape[0] != T:
            raise MotionError(f"{source}: {key}: {arr.shape[0]} frames but left_arm_pos has {T}; "
                              f"expected the same T in every array")
        arr = arr.astype(float, copy=False)
        nan = np.isnan(arr)
        if np.isinf(arr).any():
            t = int(np.argwhere(np.isinf(arr))[0][0])
            raise MotionError(f"{source}: {key}: infinite value in frame {t}; expected finite values "
                              f"(or a whole frame of NaN for a missing frame)")
        if key.endswith("_pos"):
            check_coordinates(arr, source, key)
        whole = nan.all(axis=(1, 2))
        partial = nan.any(axis=(1, 2)) & ~whole
        if partial.any():
            t = int(np.argmax(partial))
            raise MotionError(f"{source}: {key}: frame {t} is partly NaN; expected finite values or a whole "
                              f"frame of NaN (an explicit missing frame)")
        if key.endswith("_pos"):
            check_extent(arr, ~whole, source, key)
        if key.endswith("_quat"):
            with np.errstate(over="ignore"):  # a huge component is a bad norm (inf), not a warning
                norms = np.linalg.norm(arr[~whole], axis=-1)
            bad = np.abs(norms - 1) > QUAT_NORM_TOLERANCE
            if bad.any():
                t = int(np.flatnonzero(~whole)[np.argwhere(bad)[0][0]])
                raise MotionError(f"{source}: {key}: quaternion in frame {t} has norm {norms[bad][0]:.6g}; "
                                  f"expected unit quaternions (x, y, z, w), |norm - 1| <= {QUAT_NORM_TOLERANCE}")
    for side in SIDES:
        pos_missing = np.isnan(np.asarray(data[f"{side}_arm_pos"], dtype=float)).all(axis=(1, 2))
        quat_missing = np.isnan(np.asarray(data[f"{side}_arm_quat"], dtype=float)).all(axis=(1, 2))
        if (pos_missing != quat_missing).any():
            t = int(np.argmax(pos_missing != quat_missing))
            raise MotionError(f"{source}: {side}_arm_quat: frame {t} is "
                              f"{'missing' if quat_missing[t] else 'present'} but {side}_arm_pos is not; "
                              f"expected an arm's positions and orientations to be missing together")


def part_extent(points: np.ndarray) -> np.ndarray:
    """[T] the size of a part in each frame [m]: an arm's ([T, 3, 3]) shorter segment (shoulder–elbow,
    elbow–wrist), a hand's ([T, 21, 3]) largest distance of a point from the wrist; NaN in a missing frame.
    Below :data:`MIN_EXTENT_M` the points coincide: no measurement."""
    p = np.asarray(points, dtype=float)
    if p.shape[1] == 3:
        return np.linalg.norm(np.diff(p, axis=1), axis=-1).min(axis=1)
    return np.linalg.norm(p - p[:, :1], axis=-1).max(axis=1)


def check_extent(points: np.ndarray, present: np.ndarray, source: str, key: str) -> None:
    """Refuse a present part smaller than :data:`MIN_EXTENT_M` (:func:`part_extent`): points that coincide are
    no measurement (a tracker's zero fill for "not detected", a placeholder), yet they would be retargeted,
    into an arbitrary arm pose or a closed fist. A part not seen in a frame is a frame of NaN (the readers
    turn a source's coinciding points into that).

    Args:
        points: [T, 3, 3] arm or [T, 21, 3] hand positions [m].
        present: [T] bool, the frames to check (not NaN).
        source: File name (or ``"Motion"``) that the message starts with.
        key: The field, for the message.

    Raises:
        MotionError: one line naming the frame and the extent.
    """
    p = np.asarray(points, dtype=float)[present]
    if not len(p):
        return
    extent = part_extent(p)
    short = extent < MIN_EXTENT_M
    if short.any():
        i = int(np.argmax(short))
        t = int(np.flatnonzero(present)[i])
        what = ("its shorter segment (shoulder-elbow, elbow-wrist)" if p.shape[1] == 3 else
                "its points' largest distance from the wrist")
        raise MotionError(f"{source}: {key}: frame {t}: {what} is {extent[i]:.3g} m; expected at least "
                          f"{MIN_EXTENT_M:g} m (points that coincide are no measurement; a part not seen in a "
                          f"frame is a whole frame of NaN)")


def check_coordinates(points: np.ndarray, source: str, key: str) -> None:
    """Refuse positions further than :data:`MAX_COORDINATE_M` from the origin (NaN is ignored).

    Args:
        points: [T, ...] positions [m].
        source: File name (or ``"Motion"``) that the message starts with.
        key: The field, for the message.

    Raises:
        MotionError: one line naming the frame and the value.
    """
    with np.errstate(invalid="ignore"):
        far = np.abs(np.asarray(points, dtype=float)) > MAX_COORDINATE_M
    if far.any():
        where = tuple(np.argwhere(far)[0])
        raise MotionError(f"{source}: {key}: coordinate {float(points[where]):.3g} m in frame {where[0]}; "
                          f"expected |x| <= {MAX_COORDINATE_M:g} m (positions in metres)")


def load_motion(path: os.PathLike | str) -> Motion:
    """Read and validate a DexTele motion v1 ``.npz``.

    Args:
        path: The file.

    Returns:
        The clip.

    Raises:
        MotionError: one line naming the file, the key and the problem.
    """
    path = Path(path)
    data = read_npz(path, MotionError, "a DexTele motion v1 .npz")
    missing = [k for k in KEYS if k not in data]
    if missing:
        raise MotionError(f"{path}: {missing[0]}: missing key; expected keys {', '.join(KEYS)}")
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise MotionError(f"{path}: {unknown[0]}: unknown key; expected only {', '.join(KEYS)}")
    validate_arrays(data, source=str(path))
    meta_raw = data["meta"]
    if meta_raw.ndim != 0 or meta_raw.dtype.kind not in "US":
        raise MotionError(f"{path}: meta: dtype {meta_raw.dtype} shape {list(meta_raw.shape)}; "
                          f"expected a JSON string")
    meta = loads_json(_meta_text(meta_raw, path), MotionError, f"{path}: meta")
    if not isinstance(meta, dict):
        raise MotionError(f"{path}: meta: a JSON {type(meta).__name__}; expected a JSON object")
    return Motion(fps=float(data["fps"]), meta=meta, **{k: data[k] for k in ARRAY_KEYS})


def _meta_text(meta_raw: np.ndarray, path: Path) -> str:
    """The text of a 0-d ``U`` (UTF-32) or ``S`` (UTF-8) array, or a MotionError for invalid code points."""
    if meta_raw.dtype.kind == "U":
        raw, encoding = meta_raw.astype(f"<U{meta_raw.dtype.itemsize // 4}").tobytes(), "utf-32-le"
    else:
        raw, encoding = meta_raw.tobytes(), "utf-8"
    try:
        return raw.decode(encoding).rstrip("\0")
    except UnicodeDecodeError as exc:
        raise MotionError(f"{path}: meta: not valid text ({exc.reason} at byte {exc.start}); expected a JSON "
                          f"string") from None


def save_motion(motion: Motion, path: os.PathLike | str) -> None:
    """Write ``motion`` as a DexTele motion v1 ``.npz`` (atomically, float64 arrays).

    Args:
        motion: The clip (already validated by construction).
        path: Destination; written exactly as named.
    """
    meta = dict(motion.meta)
    meta.setdefault("format", FORMAT)
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in motion.arrays().items()}
    atomic_savez(path, fps=np.float64(motion.fps), meta=np.str_(json.dumps(meta)), **arrays)
