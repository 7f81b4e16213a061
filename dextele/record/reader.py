"""Reading a recorded LeRobot v3.0 dataset back (what ``dextele replay`` shows), checked against its meta.

Only what ``meta/info.json`` counts is read: episode files a killed session left behind are not seen.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np

from dextele.errors import require
from dextele.record import layout as L
from dextele.record.layout import DatasetError
from dextele.record.writer import load_info, read_tasks


class RecordedDataset:
    """A dataset folder opened for reading.

    Args:
        root: The folder (``meta/info.json`` at its top).

    Attributes:
        info: ``meta/info.json``.
        tasks: Task texts by ``task_index``.
        episodes: One dict per episode (its ``meta/episodes`` row without the ``stats/...`` columns).

    Raises:
        DatasetError: the meta is missing, corrupt or inconsistent (one line naming the file and field).
    """

    def __init__(self, root):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such folder; expected a LeRobot dataset (dextele teleop --record DIR)")
        self.info = load_info(self.root)
        self.features: dict[str, dict] = self.info["features"]
        self.fps = int(self.info["fps"])
        self.tasks = read_tasks(self.root)[:self.info["total_tasks"]] if self.info["total_tasks"] else []
        if len(self.tasks) != self.info["total_tasks"]:
            raise DatasetError(f"{self.root / L.TASKS_PATH}: {len(self.tasks)} tasks; info.json total_tasks is "
                               f"{self.info['total_tasks']}")
        self.episodes: list[dict] = []
        frames = 0
        for k in range(self.info["total_episodes"]):
            self.episodes.append(self._episode_row(k, frames))
            frames += self.episodes[-1]["length"]
        if frames != self.info["total_frames"]:
            raise DatasetError(f"{self.root / L.INFO_PATH}: total_frames {self.info['total_frames']}; the episodes "
                               f"hold {frames}")

    @property
    def joint_names(self) -> list[str]:
        return list(self.features["observation.state"]["names"])

    @property
    def has_video(self) -> bool:
        return L.SCENE_KEY in self.features

    def _episode_row(self, k: int, start: int) -> dict:
        """Episode ``k``'s row, which must start at dataset index ``start``."""
        pq = require("pyarrow.parquet", "record")
        path = self.root / L.episode_paths(k, False)["episodes"]
        try:
            table = pq.read_table(path)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{path}: unreadable ({str(exc).splitlines()[0]}); expected episode {k}'s row") from None
        rows = [r for r in table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist()
                if r.get("episode_index") == k]
        if len(rows) != 1:
            raise DatasetError(f"{path}: episode_index: {len(rows)} rows for episode {k}; expected 1")
        row = rows[0]
        for key in ("length", "dataset_from_index", "dataset_to_index"):
            if not isinstance(row.get(key), int):
                raise DatasetError(f"{path}: {key}: {row.get(key)!r}; expected an integer")
        if row["dataset_to_index"] - row["dataset_from_index"] != row["length"] or row["dataset_from_index"] != start:
            raise DatasetError(f"{path}: dataset_from_index {row['dataset_from_index']}, dataset_to_index "
                               f"{row['dataset_to_index']}, length {row['length']}: not where episode {k} lies")
        return row

    def episode(self, k: int) -> dict[str, np.ndarray]:
        """The frames of episode ``k``: ``{feature: [T] or [T, n]}`` for every non-video feature.

        Raises:
            DatasetError: no such episode, or its data file does not match the meta.
        """
        pq = require("pyarrow.parquet", "record")
        if not 0 <= k < len(self.episodes):
            raise DatasetError(f"{self.root}: episode {k}: no such episode; the dataset has "
                               f"{len(self.episodes)} (0..{len(self.episodes) - 1})")
        path = self.root / L.episode_paths(k, False)["data"]
        keys = [key for key, f in self.features.items() if f["dtype"] != "video"]
        try:
            table = pq.read_table(path)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{path}: unreadable ({str(exc).splitlines()[0]}); expected episode {k}'s frames") from None
        for key in keys:
            if key not in table.column_names:
                raise DatasetError(f"{path}: no column {key!r}; meta/info.json lists it as a feature")
            if table.schema.field(key).type != L.arrow_type(self.features[key]):
                raise DatasetError(f"{path}: column {key!r} is {table.schema.field(key).type}; meta/info.json says "
                                   f"{L.arrow_type(self.features[key])}")
        out = {key: L.column_values(table.column(key), self.features[key]) for key in keys}
        row = self.episodes[k]
        T = row["length"]
        if len(table) != T or np.any(out["episode_index"] != k) or \
                np.any(out["index"] != np.arange(row["dataset_from_index"], row["dataset_to_index"])):
            raise DatasetError(f"{path}: {len(table)} frames, episode_index/index not those of episode {k} "
                               f"({T} frames from index {row['dataset_from_index']})")
        return out

    def video_path(self, k: int) -> Path | None:
        """The scene video of episode ``k`` (None: the dataset has no camera)."""
        return self.root / L.episode_paths(k, True)["video"] if self.has_video else None

    def video_frames(self, k: int) -> Iterator[np.ndarray]:
        """The decoded scene frames of episode ``k``, [H, W, 3] uint8 each (H.264: lossy)."""
        iio = require("imageio.v2", "sim")
        path = self.video_path(k)
        if path is None:
            return
        try:
            reader = iio.get_reader(path, format="FFMPEG")
        except (OSError, RuntimeError, ValueError) as exc:
            raise DatasetError(f"{path}: unreadable video ({str(exc).splitlines()[0]})") from None
        with reader:
            yield from reader

    def events(self, k: int) -> list[dict]:
        """Episode ``k``'s grasp events in frame order, each with its ``frame_index``."""
        frames = self.episode(k)
        out = []
        for index, text in zip(frames["frame_index"], frames["grasp.events"]):
            out += [dict(event, frame_index=int(index)) for event in json.loads(text or "[]")]
        return out

    def session(self, k: int) -> dict:
        """The facts the session kept in its row (``dextele.session``: input, method, grasp verdict, timings)."""
        return json.loads(self.episodes[k].get("dextele.session") or "{}")

    def summary(self) -> dict:
        """``{"root", "codebase_version", "robot_type", "fps", "joints", "total_episodes", "total_frames", "video",
        "features", "episodes": [{"episode_index", "frames", "seconds", "task", "events", "verdict",
        "first_contact_frame"}]}`` (the grasp's verdict and first contact from the session's row, None without one)."""
        episodes = []
        for k, row in enumerate(self.episodes):
            grasp = self.session(k).get("grasp") or {}
            episodes.append({"episode_index": k, "frames": row["length"], "seconds": row["length"] / self.fps,
                             "task": (row.get("tasks") or [""])[0], "events": self.events(k),
                             "verdict": grasp.get("verdict"), "first_contact_frame": grasp.get("first_contact_frame")})
        video = self.features.get(L.SCENE_KEY)
        return {"root": str(self.root), "codebase_version": self.info["codebase_version"],
                "robot_type": self.info.get("robot_type"), "fps": self.fps, "joints": self.joint_names,
                "total_episodes": len(self.episodes), "total_frames": self.info["total_frames"],
                "video": None if video is None else {"key": L.SCENE_KEY, "shape": video["shape"],
                                                     "codec": video["info"]["video.codec"]},
                "features": list(self.features), "episodes": episodes}


def open_dataset(root) -> RecordedDataset:
    """Open the dataset at ``root`` (see :class:`RecordedDataset`)."""
    return RecordedDataset(root)
