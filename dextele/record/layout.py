"""The LeRobot dataset layout, version 3.0, as DexTele writes and reads it (docs/formats.md, "Recorded
demonstrations").

A dataset is a folder::

    meta/info.json                                   schema (features), fps, counts, path templates
    meta/stats.json                                  per-feature statistics over the whole dataset
    meta/tasks.parquet                               task text (index ``task``) -> ``task_index``
    meta/episodes/chunk-CCC/file-FFF.parquet         one row per episode: length, tasks, where its rows and
                                                     video frames lie, its own statistics (``stats/...``)
    data/chunk-CCC/file-FFF.parquet                  one row per frame, a column per non-video feature
    videos/observation.images.scene/chunk-CCC/file-FFF.mp4   the scene camera (H.264, yuv420p)

LeRobot packs many episodes into one file; a writer that resumes an existing dataset starts a new file, so
every session DexTele appends is one episode in files of its own (file index = episode index, up to
:data:`CHUNKS_SIZE` files per chunk folder). The feature names and types below are facts of the published
layout (``lerobot.datasets``: ``CODEBASE_VERSION``, ``DEFAULT_FEATURES``, the path templates, the
``datasets`` feature types a feature's ``dtype`` and ``shape`` map to), not LeRobot code: LeRobot itself
cannot be installed beside DexTele (its torch and numpy pins), so the files are written with pyarrow.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from dextele.errors import InputError, require

CODEBASE_VERSION = "v3.0"
"""``meta/info.json`` ``codebase_version`` of the layout (LeRobot >= 0.4 reads it)."""
CHUNKS_SIZE = 1000
"""Files per ``chunk-CCC`` folder before the next chunk (LeRobot's default)."""
DATA_FILES_SIZE_IN_MB, VIDEO_FILES_SIZE_IN_MB = 100, 200
"""LeRobot's size targets for one data / video file [MB], recorded in ``info.json``."""

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"

SCENE_KEY = "observation.images.scene"
"""The video feature: the robot scene camera."""
SIDES = ("left", "right")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
"""The quantiles kept in the statistics (``q01`` ... ``q99``), as LeRobot keeps them."""

INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
"""The five columns every LeRobot dataset has (its ``DEFAULT_FEATURES``)."""


class DatasetError(InputError):
    """A recorded dataset folder is missing, corrupt, or does not fit the session appended to it."""


def chunk_file(episode_index: int) -> tuple[int, int]:
    """``(chunk_index, file_index)`` of the files of an episode (one episode per file)."""
    return divmod(int(episode_index), CHUNKS_SIZE)


def episode_paths(episode_index: int, video: bool) -> dict[str, str]:
    """Paths, relative to the dataset root, of the episode's files: ``data``, ``episodes`` and ``video``."""
    chunk, file = chunk_file(episode_index)
    paths = {"data": DATA_PATH.format(chunk_index=chunk, file_index=file),
             "episodes": EPISODES_PATH.format(chunk_index=chunk, file_index=file)}
    if video:
        paths["video"] = VIDEO_PATH.format(video_key=SCENE_KEY, chunk_index=chunk, file_index=file)
    return paths


def frame_features(joint_names: list[str], hand_names: list[str]) -> dict[str, dict]:
    """The per-frame features DexTele records, before the video and the index columns.

    Args:
        joint_names: The robot's actuated joints [N].
        hand_names: The hand's actuators, in the force readings' order (``hand_model.actuators``).

    Returns:
        ``{key: {"dtype", "shape", "names"}}`` in column order.
    """
    n = len(joint_names)
    joints = {"dtype": "float32", "shape": [n], "names": list(joint_names)}
    features = {
        "observation.state": dict(joints),
        "action": dict(joints),
        "teleop.retarget": dict(joints),
        "teleop.t": {"dtype": "float64", "shape": [1], "names": None},
        "teleop.latency_ms": {"dtype": "float32", "shape": [1], "names": None},
    }
    for side in SIDES:
        a = len(hand_names)
        features[f"observation.force.{side}"] = {"dtype": "float32", "shape": [a], "names": list(hand_names)}
        features[f"observation.contact.{side}"] = {"dtype": "bool", "shape": [a], "names": list(hand_names)}
        features[f"grasp.engaged.{side}"] = {"dtype": "bool", "shape": [1], "names": None}
        features[f"grasp.target_force_g.{side}"] = {"dtype": "float32", "shape": [1], "names": None}
    features["grasp.events"] = {"dtype": "string", "shape": [1], "names": None}
    return features


def video_feature(height: int, width: int, fps: int) -> dict:
    """The scene camera's feature entry, with the stream facts LeRobot records under ``info``."""
    return {"dtype": "video", "shape": [int(height), int(width), 3], "names": ["height", "width", "channels"],
            "info": {"video.height": int(height), "video.width": int(width), "video.codec": "h264",
                     "video.pix_fmt": "yuv420p", "video.fps": int(fps),
                     "video.channels": 3, "has_audio": False, "is_depth_map": False}}


def new_info(features: dict[str, dict], fps: int, robot_type: str) -> dict:
    """``meta/info.json`` of an empty dataset."""
    video = any(f["dtype"] == "video" for f in features.values())
    return {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "fps": int(fps),
            "features": features, "total_episodes": 0, "total_frames": 0, "total_tasks": 0,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video else None, "splits": {}}


def arrow_type(feature: dict):
    """The arrow type of a non-video feature's column: a scalar for shape ``[1]``, a fixed-size list for
    ``[n]`` (what the ``datasets`` types ``Value`` and ``List(length=n)`` are in arrow)."""
    pa = require("pyarrow", "record")
    scalar = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_(),
              "string": pa.string()}[feature["dtype"]]
    shape = list(feature["shape"])
    return scalar if shape == [1] else pa.list_(scalar, shape[0])


def column_array(values: np.ndarray, feature: dict):
    """``values`` ([T] or [T, n]) as the arrow array of ``feature``'s column."""
    pa = require("pyarrow", "record")
    kind = arrow_type(feature)
    if feature["dtype"] == "string":
        return pa.array([str(v) for v in values], type=kind)
    flat = np.ascontiguousarray(values, dtype=np.dtype(feature["dtype"]))
    if list(feature["shape"]) == [1]:
        return pa.array(flat.reshape(-1), type=kind)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), type=kind.value_type), feature["shape"][0])


def column_values(column, feature: dict) -> np.ndarray:
    """An arrow column back as numpy: [T] for shape ``[1]`` (str objects for strings), [T, n] for ``[n]``."""
    if feature["dtype"] == "string":
        return np.asarray(column.to_pylist(), dtype=object)
    dtype = np.dtype(feature["dtype"])
    if list(feature["shape"]) == [1]:
        return column.to_numpy(zero_copy_only=False).astype(dtype)
    flat = column.combine_chunks().flatten().to_numpy(zero_copy_only=False).astype(dtype)
    return flat.reshape(len(column), feature["shape"][0])


# --------------------------------------------------------------------------------------------------
# statistics (meta/stats.json and the episodes' stats/... columns)
# --------------------------------------------------------------------------------------------------
def array_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Per-element statistics over frames of a [T] or [T, n] feature, NaN (not measured) left out.

    Returns:
        ``{"min", "max", "mean", "std", "count", "q01", ..., "q99"}``, each [n] ([1] for a scalar feature),
        ``count`` [1] = T; an element never measured has NaN statistics.
    """
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: NaN statistics, said in the doc
        stats = {"min": np.nanmin(x, axis=0), "max": np.nanmax(x, axis=0), "mean": np.nanmean(x, axis=0),
                 "std": np.nanstd(x, axis=0), "count": np.array([len(x)])}
        for q in QUANTILES:
            stats[quantile_key(q)] = np.nanquantile(x, q, axis=0)
    return stats


def quantile_key(q: float) -> str:
    """``0.01`` -> ``"q01"``."""
    return f"q{int(round(q * 100)):02d}"


class ImageStats:
    """Per-channel statistics of a stream of RGB frames, exact and in constant memory (uint8 histograms).

    Values are scaled to [0, 1] and shaped [3, 1, 1], as LeRobot keeps image statistics.
    """

    def __init__(self):
        self.histogram = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def add(self, image: np.ndarray) -> None:
        """Count one [H, W, 3] uint8 frame."""
        for c in range(3):
            self.histogram[c] += np.bincount(image[..., c].reshape(-1), minlength=256)
        self.frames += 1

    def stats(self) -> dict[str, np.ndarray]:
        """``{"min", "max", "mean", "std", "count", "q01", ...}``; quantiles are the smallest level whose
        cumulative pixel count reaches the fraction."""
        levels = np.arange(256) / 255.0
        total = self.histogram.sum(axis=1)
        mean = self.histogram @ levels / total
        var = self.histogram @ levels ** 2 / total - mean ** 2
        cdf = np.cumsum(self.histogram, axis=1)
        out = {"min": np.array([levels[np.nonzero(h)[0][0]] for h in self.histogram]),
               "max": np.array([levels[np.nonzero(h)[0][-1]] for h in self.histogram]),
               "mean": mean, "std": np.sqrt(np.maximum(var, 0.0))}
        for q in QUANTILES:
            out[quantile_key(q)] = np.array([levels[np.searchsorted(c, q * c[-1])] for c in cdf])
        out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
        out["count"] = np.array([self.frames])
        return out


def pool_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Statistics of the union of episodes from each episode's statistics: exact ``min``, ``max``, ``mean``,
    ``std`` and ``count`` (the parallel-variance formula, frame-weighted); the quantiles are bounds across
    the episodes (the lowest for q <= 50, the highest above), as LeRobot aggregates them."""
    counts = np.array([float(p["count"][0]) for p in parts])
    means = np.stack([p["mean"] for p in parts])
    weights = counts.reshape((-1,) + (1,) * (means.ndim - 1))
    mean = (means * weights).sum(axis=0) / counts.sum()
    var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * weights).sum(axis=0) / counts.sum()
    out = {"min": np.min(np.stack([p["min"] for p in parts]), axis=0),
           "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(counts.sum())])}
    for q in QUANTILES:
        key = quantile_key(q)
        values = np.stack([p[key] for p in parts])
        out[key] = values.min(axis=0) if q <= 0.5 else values.max(axis=0)
    return out


def stats_json(stats: dict[str, dict[str, np.ndarray]]) -> str:
    """``meta/stats.json`` text (NaN written as JSON's ``NaN``, which Python's and LeRobot's readers take)."""
    return json.dumps({key: {name: np.asarray(v).tolist() for name, v in s.items()} for key, s in stats.items()},
                      indent=2)


def read_json(path: Path, what: str) -> dict:
    """A JSON object file, or a :class:`DatasetError` naming it."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing; expected the {what} of a LeRobot dataset "
                           f"(record one with dextele teleop --record DIR)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({str(exc).splitlines()[0]}); expected the {what}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: a JSON {type(data).__name__}; expected an object (the {what})")
    return data
