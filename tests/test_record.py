"""teleop --record: sessions as episodes of a LeRobot v3.0 dataset, checked against the published layout;
dextele replay reads back what teleop recorded; appends are atomic; bad meta is one line, exit 2.

The expected keys and types are facts of LeRobot's dataset code (lerobot.datasets, codebase v3.0:
``DEFAULT_FEATURES``, the path templates, ``DatasetInfo``'s fields, the episode rows' columns, the
``datasets`` types of a feature's dtype/shape), written out here so the test does not need LeRobot.
"""

import hashlib
import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from dextele.cli import cli  # noqa: E402
from dextele.record import layout as L  # noqa: E402
from dextele.record.reader import open_dataset  # noqa: E402
from dextele.record.writer import EpisodeRecorder  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "dextele" / "data" / "sample_motion.npz"
LENGTHS = (20, 10)
"""Frames of the two recorded sessions (the second shorter, so the append is not a copy of the first)."""
STARTS = (0, 20)
TOTAL = sum(LENGTHS)

# --- the published v3.0 layout (facts, see the module docstring) ---------------------------------------
LEROBOT_DEFAULT_FEATURES = {
    "timestamp": ("float32", [1]), "frame_index": ("int64", [1]), "episode_index": ("int64", [1]),
    "index": ("int64", [1]), "task_index": ("int64", [1]),
}
INFO_FIELDS = {"codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks",
               "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path",
               "robot_type", "splits"}
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODE_COLUMNS = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                   "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"}
VIDEO_COLUMNS = {"chunk_index", "file_index", "from_timestamp", "to_timestamp"}
STAT_NAMES = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_(),
         "string": pa.string()}


def teleop(*args, frames=LENGTHS[0]):
    return CliRunner().invoke(cli, ["teleop", "--motion", str(SAMPLE), "--robot", "yumi", "--method", "ik",
                                    "--max-frames", str(frames), "--quiet", *args])


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two teleop sessions recorded into one folder (each also written as a session .npz to compare with)."""
    from dextele.plugins import get_registry

    if "ik" not in get_registry().names("retarget_method"):
        pytest.skip("no 'ik' retarget method registered")
    base = tmp_path_factory.mktemp("record")
    root = base / "demos"
    first = teleop("--record", str(root), "-o", str(base / "s0.npz"))
    assert first.exit_code == 0, first.output
    assert f"recorded episode 0 ({LENGTHS[0]} frames) into {root}: 1 episodes, {LENGTHS[0]} frames" in first.output
    hashes = {p: sha(p) for p in root.rglob("*") if p.is_file() and "file-000" in p.name}
    second = teleop("--record", str(root), "-o", str(base / "s1.npz"), "--task", "wave at the camera",
                    frames=LENGTHS[1])
    assert second.exit_code == 0, second.output
    return {"root": root, "sessions": [base / "s0.npz", base / "s1.npz"], "episode0_hashes": hashes}


def test_info_json_has_the_published_fields(recorded):
    info = json.loads((recorded["root"] / "meta/info.json").read_text())
    assert set(info) == INFO_FIELDS
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 and info["robot_type"] == "yumi"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, TOTAL, 2)
    assert info["data_path"] == DATA_PATH and info["video_path"] == VIDEO_PATH and info["chunks_size"] == 1000
    assert info["splits"] == {"train": "0:2"}
    features = info["features"]
    for key, (dtype, shape) in LEROBOT_DEFAULT_FEATURES.items():
        assert features[key] == {"dtype": dtype, "shape": shape, "names": None}
    from dextele.robot import load_robot

    joints = load_robot("yumi").descriptor.actuated_joints
    for key in ("observation.state", "action"):
        assert features[key] == {"dtype": "float32", "shape": [len(joints)], "names": list(joints)}
    video = features[L.SCENE_KEY]
    assert video["dtype"] == "video" and video["shape"] == [240, 320, 3]
    assert video["names"] == ["height", "width", "channels"]
    assert video["info"] == {"video.height": 240, "video.width": 320, "video.codec": "h264",
                             "video.pix_fmt": "yuv420p", "video.fps": 30, "video.channels": 3,
                             "has_audio": False, "is_depth_map": False}


def test_parquet_columns_match_the_features(recorded):
    root = recorded["root"]
    features = json.loads((root / "meta/info.json").read_text())["features"]
    tabular = {k: f for k, f in features.items() if f["dtype"] != "video"}
    for k, T in enumerate(LENGTHS):
        table = pq.read_table(root / DATA_PATH.format(chunk_index=0, file_index=k))
        assert set(table.column_names) == set(tabular)
        for key, f in tabular.items():
            scalar = ARROW[f["dtype"]]
            expected = scalar if f["shape"] == [1] else pa.list_(scalar, f["shape"][0])  # datasets Value / List
            assert table.schema.field(key).type == expected, key
        assert len(table) == T
        frame_index = table.column("frame_index").to_numpy()
        np.testing.assert_array_equal(frame_index, np.arange(T))
        np.testing.assert_array_equal(table.column("timestamp").to_numpy(), (frame_index / 30).astype(np.float32))
        np.testing.assert_array_equal(table.column("episode_index").to_numpy(), np.full(T, k))
        np.testing.assert_array_equal(table.column("index").to_numpy(), STARTS[k] + np.arange(T))
        np.testing.assert_array_equal(table.column("task_index").to_numpy(), np.full(T, k))


def test_episode_rows_tasks_and_stats(recorded):
    root = recorded["root"]
    features = json.loads((root / "meta/info.json").read_text())["features"]
    for k, T in enumerate(LENGTHS):
        rows = pq.read_table(root / f"meta/episodes/chunk-000/file-{k:03d}.parquet").to_pylist()
        assert len(rows) == 1
        row = rows[0]
        stats = {c for c in row if c.startswith("stats/")}
        assert EPISODE_COLUMNS | {f"videos/{L.SCENE_KEY}/{c}" for c in VIDEO_COLUMNS} <= set(row)
        assert (row["episode_index"], row["length"], row["dataset_from_index"], row["dataset_to_index"]) == \
            (k, T, STARTS[k], STARTS[k] + T)
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, k)
        assert row[f"videos/{L.SCENE_KEY}/from_timestamp"] == 0.0
        assert row[f"videos/{L.SCENE_KEY}/to_timestamp"] == pytest.approx(T / 30)
        numeric = {key for key, f in features.items() if f["dtype"] != "string"}
        assert stats == {f"stats/{key}/{name}" for key in numeric for name in STAT_NAMES}
        assert np.shape(row[f"stats/{L.SCENE_KEY}/mean"]) == (3, 1, 1)
    assert rows[0]["tasks"] == ["wave at the camera"]
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["teleoperation", "wave at the camera"]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas reads task as index

    stats = json.loads((root / "meta/stats.json").read_text())
    actions = np.concatenate([open_dataset(root).episode(k)["action"] for k in range(2)]).astype(float)
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(axis=0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(stats["action"]["std"], actions.std(axis=0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(stats["action"]["min"], actions.min(axis=0))
    assert stats["action"]["count"] == [TOTAL] and stats["index"]["max"] == [TOTAL - 1]
    assert set(stats) == {key for key, f in features.items() if f["dtype"] != "string"}
    image = np.asarray(stats[L.SCENE_KEY]["mean"])
    assert image.shape == (3, 1, 1) and np.all((0 < image) & (image < 1))


def test_video_has_a_frame_per_row_at_its_timestamp(recorded):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    for k, T in enumerate(LENGTHS):
        path = recorded["root"] / VIDEO_PATH.format(video_key=L.SCENE_KEY, chunk_index=0, file_index=k)
        frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
        assert frames == T
        meta = next(imageio_ffmpeg.read_frames(str(path)))
        assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p") and meta["size"] == (320, 240)
        log = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path), "-vf", "showinfo",
                              "-f", "null", "-"], capture_output=True, text=True).stderr
        times = np.array([float(t) for t in re.findall(r"pts_time:\s*([0-9.]+)", log)])
        # LeRobot finds frame k at timestamp k / fps within tolerance_s = 1e-4
        np.testing.assert_allclose(times, np.arange(T) / 30, atol=1e-4)


def test_second_session_appends_episode_1(recorded):
    for path, digest in recorded["episode0_hashes"].items():
        assert sha(path) == digest, f"{path} changed when episode 1 was appended"
    summary = open_dataset(recorded["root"]).summary()
    assert [e["frames"] for e in summary["episodes"]] == list(LENGTHS)
    assert [e["task"] for e in summary["episodes"]] == ["teleoperation", "wave at the camera"]


def test_replay_reads_what_teleop_recorded(recorded):
    dataset = open_dataset(recorded["root"])
    for k, session in enumerate(recorded["sessions"]):
        frames = dataset.episode(k)
        with np.load(session) as s:
            np.testing.assert_array_equal(frames["action"], s["q"].astype(np.float32))
            measured = s["q_measured"] if "q_measured" in s.files else s["q"]
            np.testing.assert_array_equal(frames["observation.state"], measured.astype(np.float32))
            np.testing.assert_array_equal(frames["teleop.retarget"], s["q_retarget"].astype(np.float32))
            np.testing.assert_array_equal(frames["teleop.t"], s["t"])
            np.testing.assert_array_equal(frames["teleop.latency_ms"], s["latency_ms"].astype(np.float32))
        assert np.isnan(frames["observation.force.right"]).all()  # no grasp policy: no hand was simulated
        assert not frames["grasp.engaged.left"].any() and list(frames["grasp.events"]) == ["[]"] * len(frames["action"])
        images = list(dataset.video_frames(k))
        assert len(images) == len(frames["action"]) == LENGTHS[k] and images[0].shape == (240, 320, 3)

    result = CliRunner().invoke(cli, ["replay", str(recorded["root"]), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert (summary["total_episodes"], summary["total_frames"], summary["fps"]) == (2, TOTAL, 30)
    assert summary["joints"] == dataset.joint_names and summary["video"]["codec"] == "h264"
    text = CliRunner().invoke(cli, ["replay", str(recorded["root"])]).output
    assert f"robot yumi, 2 episodes, {TOTAL} frames at 30 fps" in text
    assert f"episode 1: {LENGTHS[1]} frames (0.33 s), task 'wave at the camera', 0 events" in text


def test_replay_renders_an_episode(recorded, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "ep1.mp4"
    result = CliRunner().invoke(cli, ["replay", str(recorded["root"]), "--episode", "1", "--video-out", str(out),
                                      "--quiet"])
    assert result.exit_code == 0, result.output
    assert imageio_ffmpeg.count_frames_and_secs(str(out))[0] == LENGTHS[1]


# --- the sink on its own: the packets of the rewritten grasp loop, atomic appends, bad input -------------
class _Packet:
    def __init__(self, index, data):
        self.index, self.data, self.t_source, self.t_done = index, data, 0.0, 0.002


@pytest.fixture(scope="module")
def yumi():
    from dextele.robot import load_robot

    return load_robot("yumi")


def _packets(robot, T, seed=0):
    """Frames as the two-hand grasp loop gives them: ``hands`` for both sides, events, a scene image."""
    rng = np.random.default_rng(seed)
    n = len(robot.descriptor.actuated_joints)
    out = []
    for k in range(T):
        engaged = k >= 2
        hands = {side: {"force": rng.uniform(0, 300, 6), "theta": rng.uniform(0, 1, 6), "command": rng.uniform(0, 1, 6),
                        "contact": rng.uniform(size=6) > 0.5, "engaged": engaged and side == "right",
                        "target_force_g": 270.0 if engaged and side == "right" else float("nan")}
                 for side in ("left", "right")}
        events = [{"side": "right", "event": "first_contact", "target_force_g": 270.0}] if k == 2 else []
        out.append(_Packet(k, {"q_retarget": rng.normal(size=n), "q_command": rng.normal(size=n),
                               "q_measured": rng.normal(size=n), "t": k / 30, "hands": hands, "events": events,
                               "scene_image": rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)}))
    return out


def _record(root, robot, packets, session=None, **kw):
    recorder = EpisodeRecorder(root, robot, 30.0, **kw)
    for p in packets:
        recorder(p)
    return recorder.save(session or {"method": "test"})


def test_two_hand_packets_round_trip(tmp_path, yumi):
    packets = _packets(yumi, 5)
    session = {"method": "test", "grasp": {"verdict": "held", "first_contact_frame": 2}}
    report = _record(tmp_path / "d", yumi, packets, session)
    assert report == {"root": str(tmp_path / "d"), "episode_index": 0, "frames": 5, "total_episodes": 1,
                      "total_frames": 5}
    dataset = open_dataset(tmp_path / "d")
    frames = dataset.episode(0)
    for key, name in (("action", "q_command"), ("observation.state", "q_measured"), ("teleop.retarget", "q_retarget")):
        np.testing.assert_array_equal(frames[key], np.stack([p.data[name] for p in packets]).astype(np.float32))
    for side in ("left", "right"):
        hands = [p.data["hands"][side] for p in packets]
        np.testing.assert_array_equal(frames[f"observation.force.{side}"],
                                      np.stack([h["force"] for h in hands]).astype(np.float32))
        np.testing.assert_array_equal(frames[f"observation.contact.{side}"], np.stack([h["contact"] for h in hands]))
        np.testing.assert_array_equal(frames[f"grasp.engaged.{side}"], [h["engaged"] for h in hands])
        np.testing.assert_array_equal(frames[f"grasp.target_force_g.{side}"],
                                      np.array([h["target_force_g"] for h in hands], dtype=np.float32))
    assert dataset.events(0) == [{"side": "right", "event": "first_contact", "target_force_g": 270.0,
                                  "frame_index": 2}]
    assert dataset.session(0) == session
    text = CliRunner().invoke(cli, ["replay", str(tmp_path / "d")]).output.splitlines()
    assert text[-2:] == ["  episode 0: 5 frames (0.17 s), task 'teleoperation', 1 events, grasp held (first contact "
                         "at frame 2)", "    frame 2: right first_contact (target_force_g=270.0)"]
    stats = json.loads((tmp_path / "d/meta/stats.json").read_text())
    # target force measured on frames 2-4 of the right hand only: NaN frames are left out of its statistics
    assert stats["grasp.target_force_g.right"]["mean"] == [270.0]
    assert np.isnan(stats["grasp.target_force_g.left"]["mean"][0])


def test_todays_hand_force_is_the_right_hand(tmp_path, yumi):
    packets = _packets(yumi, 3)
    for p in packets:
        p.data["hand_force"] = p.data.pop("hands")["right"]["force"]
        del p.data["scene_image"]
    _record(tmp_path / "d", yumi, packets)
    frames = open_dataset(tmp_path / "d").episode(0)
    np.testing.assert_array_equal(frames["observation.force.right"],
                                  np.stack([p.data["hand_force"] for p in packets]).astype(np.float32))
    assert np.isnan(frames["observation.force.left"]).all() and not frames["observation.contact.right"].any()
    assert L.SCENE_KEY not in open_dataset(tmp_path / "d").features


def test_an_append_killed_before_the_meta_leaves_the_dataset_as_it_was(tmp_path, yumi, monkeypatch):
    import dextele.record.writer as writer

    root = tmp_path / "d"
    _record(root, yumi, _packets(yumi, 4))
    before = {p: sha(p) for p in (root / "meta").rglob("*.json")}

    def killed(path, text):
        raise KeyboardInterrupt  # the session dies after its data, video and episode files, before the meta

    monkeypatch.setattr(writer, "atomic_write_text", killed)
    with pytest.raises(KeyboardInterrupt):
        _record(root, yumi, _packets(yumi, 3, seed=1), task="a new task")
    monkeypatch.undo()
    assert (root / "data/chunk-000/file-001.parquet").exists()  # written, never counted
    assert writer.read_tasks(root) == ["teleoperation", "a new task"]  # written, never counted
    assert {p: sha(p) for p in (root / "meta").rglob("*.json")} == before
    dataset = open_dataset(root)
    assert dataset.info["total_episodes"] == 1 and len(dataset.episode(0)["action"]) == 4
    assert dataset.tasks == ["teleoperation"]

    _record(root, yumi, _packets(yumi, 6, seed=2))  # the next session replaces the uncounted files
    dataset = open_dataset(root)
    assert [e["length"] for e in dataset.episodes] == [4, 6] and len(dataset.episode(1)["action"]) == 6
    assert dataset.tasks == ["teleoperation"] and writer.read_tasks(root) == ["teleoperation"]
    assert not [p for p in root.rglob(".*") if p.name != ".dextele.lock"]  # no temporary file left


def test_a_failed_session_leaves_no_stream(tmp_path, yumi):
    recorder = EpisodeRecorder(tmp_path / "d", yumi, 30.0)
    recorder(_packets(yumi, 1)[0])
    recorder.discard()
    assert not list((tmp_path / "d").glob(".recording*"))
    assert not (tmp_path / "d/meta").exists()


def _error_line(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


def test_bad_meta_is_one_line_exit_2(tmp_path, yumi):
    root = tmp_path / "d"
    _record(root, yumi, _packets(yumi, 3))
    replay = lambda: CliRunner().invoke(cli, ["replay", str(root)])  # noqa: E731
    info = root / "meta/info.json"
    good = info.read_text()
    info.write_text(good[:40])
    assert re.fullmatch(rf"Error: {re.escape(str(info))}: not valid JSON \(.*\); expected the dataset's info "
                        rf"\(meta/info.json\)", _error_line(replay()))
    info.write_text(good.replace('"total_frames": 3', '"total_frames": 4'))
    assert _error_line(replay()) == f"Error: {info}: total_frames 4; the episodes hold 3"
    info.write_text(good.replace('"v3.0"', '"v2.1"'))
    assert _error_line(replay()) == (f"Error: {info}: codebase_version: 'v2.1'; expected 'v3.0' (the LeRobot "
                                     f"layout DexTele writes)")
    info.unlink()
    assert _error_line(replay()).startswith(f"Error: {info}: missing; expected the dataset's info")
    assert _error_line(teleop("--record", str(root))) == (
        f"Error: {info}: missing, and {root} is not empty; expected a LeRobot dataset or a new folder (a first "
        f"recording killed half-way leaves such a folder: remove it)")
    info.write_text(good)
    (root / "meta/episodes/chunk-000/file-000.parquet").write_bytes(b"not parquet")
    assert _error_line(replay()).startswith(f"Error: {root / 'meta/episodes/chunk-000/file-000.parquet'}: "
                                            f"unreadable (")


def test_a_session_that_does_not_fit_is_refused_before_it_runs(tmp_path, yumi):
    root = tmp_path / "d"
    _record(root, yumi, _packets(yumi, 3))
    with pytest.raises(L.DatasetError, match=r"meta/info.json: fps 30; this session runs at 25; record this "
                                             r"session into another folder"):
        EpisodeRecorder(root, yumi, 25.0)
    with pytest.raises(L.DatasetError, match=r"observation.images.scene in its episodes; this session has none"):
        recorder = EpisodeRecorder(root, yumi, 30.0)
        packet = _packets(yumi, 1)[0]
        del packet.data["scene_image"]
        recorder(packet)
        recorder.save()
    with pytest.raises(L.DatasetError, match=r"fps 29.5: the dataset layout needs whole frames per second "
                                             r"\(within 1 %\)"):
        EpisodeRecorder(tmp_path / "e", yumi, 29.5)


def test_replay_of_a_missing_folder(tmp_path):
    line = _error_line(CliRunner().invoke(cli, ["replay", str(tmp_path / "none")]))
    assert line == f"Error: {tmp_path / 'none'}: no such folder; expected a LeRobot dataset (dextele teleop --record DIR)"


def test_rounded_fps_is_within_one_percent(tmp_path, yumi):
    assert EpisodeRecorder(tmp_path / "f", yumi, 30.2).fps == 30


def test_replay_view_puts_the_episode_on_the_timeline(tmp_path, yumi, monkeypatch):
    import dextele.viewer as viewer_module

    packets = _packets(yumi, 4)
    _record(tmp_path / "d", yumi, packets)
    shown = {}

    class FakeViewer:
        url = "http://127.0.0.1:0"

        def __init__(self, robot, port, title):
            shown.update(robot=robot.name, port=port, title=title)

        def close(self):
            shown["closed"] = True

    class FakePlayer:
        def __init__(self, viewer, q, fps, figures):
            self.T, self.fps = len(q), fps
            shown.update(q=q, fps=fps, figures=figures)

        def stop(self):
            pass

    monkeypatch.setattr(viewer_module, "Viewer", FakeViewer)
    monkeypatch.setattr(viewer_module, "TrajectoryPlayer", FakePlayer)
    monkeypatch.setattr(viewer_module, "serve_until_interrupted", lambda close: close())
    result = CliRunner().invoke(cli, ["replay", str(tmp_path / "d"), "--view", "--port", "8123"])
    assert result.exit_code == 0, result.output
    assert "viewer: http://127.0.0.1:0  (episode 0: 4 frames at 30 fps; Ctrl-C to stop)" in result.output
    assert (shown["robot"], shown["port"], shown["fps"], shown["closed"]) == ("yumi", 8123, 30.0, True)
    np.testing.assert_array_equal(shown["q"], np.stack([p.data["q_command"] for p in packets]).astype(np.float32))
    np.testing.assert_array_equal(shown["figures"]["hand_force"],
                                  np.stack([p.data["hands"]["right"]["force"] for p in packets]).astype(np.float32))
