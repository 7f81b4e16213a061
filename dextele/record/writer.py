"""Recording a teleop session as one episode of a LeRobot v3.0 dataset (:mod:`dextele.record.layout`).

:class:`EpisodeRecorder` is a sink over the loop's packets (:class:`dextele.capture.pipeline.Packet`). Per
frame it reads from ``packet.data``: ``q_retarget`` [N] and ``q_command`` [N] (the command; the
retargeted one when no grasp stage changed it), ``q_measured`` [N] (when a simulation ran; else the
command is the state), ``t`` [s], the grasp readings of both hands, either as ``hands`` =
``{"left" | "right": {"force": [A] g, "contact": [A] bool, "engaged": bool, "target_force_g": float}}``
(either side may be absent) or, from a loop with one grasping hand, ``hand_force`` [A] (the right hand's
force), ``events`` (a list of dicts, on the frame they happen) and ``scene_image`` [H, W, 3] uint8 (the
scene camera, encoded into the episode's video as the frames arrive, so a long session does not keep its
frames in memory).

:meth:`EpisodeRecorder.save` appends the episode: under an exclusive lock on the folder it writes the
episode's data, video and episode-metadata files (each to a temporary name, then renamed), then
``meta/tasks.parquet`` and ``meta/stats.json``, and ``meta/info.json`` last: the dataset holds the episode
once ``info.json`` counts it. Files of an episode that a killed session wrote but never counted are removed
by the next append; readers go by ``info.json`` and never see them.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from dextele.errors import require
from dextele.io import atomic_path, atomic_write_text, remove_stale_temps
from dextele.record import layout as L
from dextele.record.layout import DatasetError

STREAM_NAME = "recording.mp4"
"""The video streams into ``.recording.mp4.tmp-<pid>-XXXXXXXX.mp4`` in the dataset root until the episode is
appended (the temporary name of :func:`dextele.io.atomic_path`, so stale ones are found the same way)."""
DEFAULT_TASK = "teleoperation"


def load_info(root: Path) -> dict:
    """``meta/info.json`` of the dataset at ``root``, checked (counts, fps, features, version).

    Raises:
        DatasetError: missing, unreadable, another layout version, or a field of the wrong kind.
    """
    path = root / L.INFO_PATH
    info = L.read_json(path, "dataset's info (meta/info.json)")
    if info.get("codebase_version") != L.CODEBASE_VERSION:
        raise DatasetError(f"{path}: codebase_version: {info.get('codebase_version')!r}; expected "
                           f"{L.CODEBASE_VERSION!r} (the LeRobot layout DexTele writes)")
    for key in ("total_episodes", "total_frames", "total_tasks", "fps"):
        value = info.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or value < (1 if key == "fps" else 0):
            raise DatasetError(f"{path}: {key}: {value!r}; expected a {'positive' if key == 'fps' else 'non-negative'}"
                               f" integer")
    features = info.get("features")
    if not isinstance(features, dict) or any(k not in features for k in ("observation.state", "action",
                                                                         *L.INDEX_FEATURES)):
        raise DatasetError(f"{path}: features: expected observation.state, action and "
                           f"{', '.join(L.INDEX_FEATURES)}")
    return info


class EpisodeRecorder:
    """The loop's sink that records the session as the next episode of the dataset at ``root``.

    Args:
        root: The dataset folder (created when it does not exist; an existing one is appended to).
        robot: The :class:`~dextele.robot.Robot` (joint names, ``robot_type``).
        fps: Frame rate of the loop [1/s]; rounded to whole frames per second, as the layout requires.
        task: The episode's task text (LeRobot's ``task``; default :data:`DEFAULT_TASK`).

    Raises:
        DatasetError: ``root`` holds a dataset this session cannot extend (another robot, joints or fps, a
            corrupt ``meta/info.json``), checked before the session runs.
    """

    def __init__(self, root, robot, fps: float, task: str | None = None):
        require("pyarrow", "record")
        self.root = Path(root)
        self.robot_type = robot.name
        self.joint_names = list(robot.descriptor.actuated_joints)
        self.fps = int(round(float(fps)))
        if self.fps < 1 or abs(self.fps - float(fps)) > 0.01 * float(fps):
            raise DatasetError(f"{self.root}: fps {float(fps):g}: the dataset layout needs whole frames per second "
                               f"(within 1 %)")
        self.task = task or DEFAULT_TASK
        self.hand_names = hand_actuator_names(robot)
        self.features = L.frame_features(self.joint_names, self.hand_names)
        self.columns: dict[str, list] = {key: [] for key in self.features}
        self.image_stats = L.ImageStats()
        self._video = None
        self._video_path: Path | None = None
        self._video_shape: tuple[int, ...] | None = None
        existing = existing_info(self.root)
        if existing is not None:
            self._check_fits(existing, None)

    def __len__(self) -> int:
        return len(self.columns["action"])

    # ----------------------------------------------------------------------------------------------
    def __call__(self, packet) -> None:
        """Record one frame of the loop (see the module docstring for the keys read)."""
        data = packet.data
        retarget = np.asarray(data["q_retarget"], dtype=float)
        command = np.asarray(data.get("q_command", retarget), dtype=float)
        n = len(self.joint_names)
        if retarget.shape != (n,) or command.shape != (n,):
            raise DatasetError(f"{self.root}: frame {len(self)}: q_command {command.shape}, q_retarget "
                               f"{retarget.shape}; expected ({n},), the actuated joints of {self.robot_type}")
        measured = np.asarray(data.get("q_measured", command), dtype=float)
        hands = dict(data.get("hands") or {})
        if "hand_force" in data and "right" not in hands:
            hands["right"] = {"force": data["hand_force"]}
        row = {"observation.state": measured, "action": command, "teleop.retarget": retarget,
               "teleop.t": float(data.get("t", len(self) / self.fps)),
               "teleop.latency_ms": (packet.t_done - packet.t_source) * 1e3,
               "grasp.events": json.dumps(list(data.get("events") or []), default=_json_default)}
        for side in L.SIDES:
            hand = hands.get(side) or {}
            row[f"observation.force.{side}"] = _vector(hand.get("force"), np.nan, len(self.hand_names))
            row[f"observation.contact.{side}"] = _vector(hand.get("contact"), False, len(self.hand_names)).astype(bool)
            row[f"grasp.engaged.{side}"] = bool(hand.get("engaged", False))
            target = hand.get("target_force_g")
            row[f"grasp.target_force_g.{side}"] = np.nan if target is None else float(target)
        image = data.get("scene_image")
        if image is not None:
            self._add_image(np.asarray(image))
        elif self._video is not None:
            raise DatasetError(f"{self.root}: frame {len(self)}: no scene_image after {len(self)} frames with one; "
                               f"the video must have a frame for every row")
        for key, value in row.items():
            self.columns[key].append(value)

    def _add_image(self, image: np.ndarray) -> None:
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise DatasetError(f"{self.root}: frame {len(self)}: scene_image {image.dtype} {image.shape}; expected "
                               f"[H, W, 3] uint8")
        if self._video is None:
            if len(self):
                raise DatasetError(f"{self.root}: frame {len(self)}: the first scene_image came after {len(self)} "
                                   f"frames without one; the video must have a frame for every row")
            from dextele.capture.render import video_writer

            self.root.mkdir(parents=True, exist_ok=True)
            remove_stale_temps(self.root / STREAM_NAME)
            fd, name = tempfile.mkstemp(prefix=f".{STREAM_NAME}.tmp-{os.getpid()}-", suffix=".mp4", dir=self.root)
            os.close(fd)
            self._video_path, self._video_shape = Path(name), image.shape
            self._video = video_writer(self._video_path, self.fps, keyframe_interval=2)
        elif image.shape != self._video_shape:
            raise DatasetError(f"{self.root}: frame {len(self)}: scene_image {image.shape}; expected "
                               f"{self._video_shape} like the first frame")
        self._video.append_data(image)
        self.image_stats.add(image)

    def discard(self) -> None:
        """Drop the episode (the session failed): close and delete its video stream."""
        if self._video is not None:
            with contextlib.suppress(Exception):
                self._video.close()
            self._video = None
        if self._video_path is not None:
            self._video_path.unlink(missing_ok=True)
            self._video_path = None

    # ----------------------------------------------------------------------------------------------
    def save(self, session: dict | None = None) -> dict:
        """Append the recorded frames as the dataset's next episode (see the module docstring).

        Args:
            session: JSON-able facts of the session kept in the episode's row (``dextele.session``).

        Returns:
            ``{"root", "episode_index", "frames", "total_episodes", "total_frames"}``.

        Raises:
            DatasetError: no frame was recorded, or the dataset changed meanwhile so that it no longer fits.
        """
        try:
            if not len(self):
                raise DatasetError(f"{self.root}: session: no frame reached the robot; nothing to record")
            if self._video is not None:
                self._video.close()
                self._video = None
            self.root.mkdir(parents=True, exist_ok=True)
            with _locked(self.root):
                return self._append(session or {})
        finally:
            self.discard()

    def _append(self, session: dict) -> dict:
        pa = require("pyarrow", "record")
        pq = require("pyarrow.parquet", "record")
        video = self._video_path is not None
        features = dict(self.features)
        if video:
            height, width = self._video_shape[:2]
            features[L.SCENE_KEY] = L.video_feature(height, width, self.fps)
        features.update(L.INDEX_FEATURES)
        info = existing_info(self.root)
        if info is None:
            info = L.new_info(features, self.fps, self.robot_type)
        self._check_fits(info, features)
        features = info["features"]
        episode = info["total_episodes"]
        start, T = info["total_frames"], len(self)
        _remove_uncounted(self.root, episode, video)
        tasks = read_tasks(self.root)[:info["total_tasks"]] if info["total_tasks"] else []  # a killed append's left out
        if self.task not in tasks:
            tasks.append(self.task)
        frame_index = np.arange(T)
        values = {key: np.stack([np.asarray(v) for v in column]) if key != "grasp.events" else np.asarray(column)
                  for key, column in self.columns.items()}
        values.update({"timestamp": frame_index / self.fps, "frame_index": frame_index,
                       "episode_index": np.full(T, episode), "index": start + frame_index,
                       "task_index": np.full(T, tasks.index(self.task))})
        columns = [k for k, f in features.items() if f["dtype"] != "video"]
        table = pa.table({k: L.column_array(values[k], features[k]) for k in columns})
        paths = L.episode_paths(episode, video)
        episode_stats = {k: L.array_stats(values[k]) for k in columns if features[k]["dtype"] != "string"}
        if video:
            episode_stats[L.SCENE_KEY] = self.image_stats.stats()

        with atomic_path(self.root / paths["data"], suffix=".partial") as tmp:
            pq.write_table(table, tmp, compression="snappy")
        if video:
            target = self.root / paths["video"]
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(self._video_path, target)
            self._video_path = None
        row = episode_row(episode, self.task, T, start, video, T / self.fps, episode_stats, session)
        with atomic_path(self.root / paths["episodes"], suffix=".partial") as tmp:
            pq.write_table(pa.Table.from_pylist([row]), tmp, compression="snappy")
        write_tasks(self.root, tasks)
        info = dict(info, total_episodes=episode + 1, total_frames=start + T, total_tasks=len(tasks),
                    splits={"train": f"0:{episode + 1}"})
        atomic_write_text(self.root / L.STATS_PATH, L.stats_json(dataset_stats(self.root, info, episode_stats)))
        atomic_write_text(self.root / L.INFO_PATH, json.dumps(info, indent=2))
        return {"root": str(self.root), "episode_index": episode, "frames": T,
                "total_episodes": episode + 1, "total_frames": start + T}

    def _check_fits(self, info: dict, features: dict | None) -> None:
        """The session must have the dataset's robot, joints and fps, and (``features``: the session's, once
        known) its features and camera.

        Raises:
            DatasetError: the first difference, naming ``meta/info.json``.
        """
        state = info["features"]["observation.state"]
        problems = []
        if info.get("robot_type") != self.robot_type:
            problems.append(f"robot_type {info.get('robot_type')!r}; this session's robot is {self.robot_type!r}")
        elif state.get("names") != self.joint_names:
            problems.append(f"observation.state names {state.get('names')}; this session's joints are "
                            f"{self.joint_names}")
        elif info["fps"] != self.fps:
            problems.append(f"fps {info['fps']}; this session runs at {self.fps}")
        elif features is not None:
            def kinds(fs):
                return {k: (f.get("dtype"), list(f.get("shape", []))) for k, f in fs.items()}

            had, has = kinds(info["features"]), kinds(features)
            if (L.SCENE_KEY in had) != (L.SCENE_KEY in has):
                problems.append(f"{L.SCENE_KEY} {'in' if L.SCENE_KEY in had else 'not in'} its episodes; this "
                                f"session has {'none (--no-sim)' if L.SCENE_KEY in had else 'one'}")
            elif had != has:
                key = sorted(set(had) ^ set(has) or {k for k in had if had[k] != has[k]})[0]
                problems.append(f"features.{key}: {had.get(key)}; this session records {has.get(key)}")
        if problems:
            raise DatasetError(f"{self.root / L.INFO_PATH}: {problems[0]}; record this session into another folder")


def existing_info(root: Path) -> dict | None:
    """``meta/info.json`` of the dataset at ``root``; None for a missing or empty folder (a new dataset).

    Raises:
        DatasetError: ``root`` is not empty and has no (valid) ``meta/info.json``.
    """
    if (root / L.INFO_PATH).exists():
        return load_info(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root}: a file; expected a dataset folder")
    if root.exists() and any(not entry.name.startswith(".") for entry in root.iterdir()):
        raise DatasetError(f"{root / L.INFO_PATH}: missing, and {root} is not empty; expected a LeRobot dataset "
                           f"or a new folder (a first recording killed half-way leaves such a folder: remove it)")
    return None


def episode_row(episode: int, task: str, length: int, start: int, video: bool, duration_s: float,
                stats: dict[str, dict[str, np.ndarray]], session: dict) -> dict:
    """One row of ``meta/episodes/...parquet``: where the episode lies and its statistics."""
    chunk, file = L.chunk_file(episode)
    row = {"episode_index": episode, "tasks": [task], "length": length,
           "data/chunk_index": chunk, "data/file_index": file,
           "dataset_from_index": start, "dataset_to_index": start + length}
    if video:
        row.update({f"videos/{L.SCENE_KEY}/chunk_index": chunk, f"videos/{L.SCENE_KEY}/file_index": file,
                    f"videos/{L.SCENE_KEY}/from_timestamp": 0.0, f"videos/{L.SCENE_KEY}/to_timestamp": duration_s})
    row.update({"meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file})
    for key, s in stats.items():
        for name, value in s.items():
            row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
    row["dextele.session"] = json.dumps(session, default=_json_default)
    return row


def dataset_stats(root: Path, info: dict, new: dict[str, dict[str, np.ndarray]]) -> dict:
    """``meta/stats.json``: the episodes' statistics pooled (:func:`~dextele.record.layout.pool_stats`).

    Args:
        root: The dataset (its committed episodes' rows are read).
        info: ``info.json`` as it will be once the new episode is counted.
        new: The new episode's statistics.
    """
    pq = require("pyarrow.parquet", "record")
    parts = []
    for episode in range(info["total_episodes"] - 1):
        row = pq.read_table(root / L.episode_paths(episode, False)["episodes"]).to_pylist()[0]
        parts.append({key: {name: np.asarray(row[f"stats/{key}/{name}"]) for name in s} for key, s in new.items()})
    parts.append(new)
    return {key: L.pool_stats([p[key] for p in parts]) for key in new}


def read_tasks(root: Path) -> list[str]:
    """The task texts of ``meta/tasks.parquet`` in ``task_index`` order."""
    pq = require("pyarrow.parquet", "record")
    path = root / L.TASKS_PATH
    try:
        table = pq.read_table(path)
        tasks = dict(zip(table.column("task_index").to_pylist(), table.column("task").to_pylist()))
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable ({str(exc).splitlines()[0]}); expected columns task, "
                           f"task_index") from None
    if sorted(tasks) != list(range(len(tasks))):
        raise DatasetError(f"{path}: task_index {sorted(tasks)}; expected 0..{len(tasks) - 1}")
    return [tasks[i] for i in range(len(tasks))]


def write_tasks(root: Path, tasks: list[str]) -> None:
    """Write ``meta/tasks.parquet`` atomically: column ``task_index``, index ``task`` (recorded in the pandas
    schema metadata, so ``pandas.read_parquet`` returns the task texts as the index, as LeRobot reads them)."""
    pa = require("pyarrow", "record")
    pq = require("pyarrow.parquet", "record")
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    with atomic_path(root / L.TASKS_PATH, suffix=".partial") as tmp:
        pq.write_table(table, tmp)


def _remove_uncounted(root: Path, first: int, video: bool) -> None:
    """Delete episode files at or after episode ``first`` (a killed append wrote them, ``info.json`` never
    counted them), and the video streams of killed sessions."""
    remove_stale_temps(root / STREAM_NAME)
    for folder in (root / "data", root / "meta" / "episodes", root / "videos" / L.SCENE_KEY):
        for path in folder.glob("chunk-*/file-*.*"):
            try:
                chunk, file = int(path.parent.name[6:]), int(path.stem[5:])
            except ValueError:
                continue
            if chunk * L.CHUNKS_SIZE + file >= first:
                path.unlink()


@contextlib.contextmanager
def _locked(root: Path):
    """An exclusive lock on the dataset folder (two sessions appending at once take turns)."""
    import fcntl

    with open(root / ".dextele.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def hand_actuator_names(robot) -> list[str]:
    """The names of a hand's force readings: the robot's ``hand_model.actuators``; without a hand model,
    the right hand's joints (none without hands)."""
    d = robot.descriptor
    return list(d.hand_model.actuators) if d.hand_model is not None else d.hand_joints("right")


def _vector(value, fill, n: int) -> np.ndarray:
    """A hand's ``n`` readings, or ``n`` times ``fill`` when the hand gave none."""
    if value is None:
        return np.full(n, fill)
    out = np.asarray(value).reshape(-1)
    if out.shape != (n,):
        raise DatasetError(f"hand reading of shape {np.shape(value)}; expected {n} values (one per actuator)")
    return out


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
