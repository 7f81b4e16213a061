"""``dextele batch`` and the shared executors: outputs, resume, bad files, chunking, Ray, eval / grasp --jobs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dextele.cli import main
from dextele.motion import save_motion
from dextele.motion.synth import synthesize
from dextele.trajectory import load_trajectory


def run(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def make_folder(root: Path, n: int, seconds: float = 1.0) -> Path:
    """``n`` synthetic clips, one of them in a subfolder."""
    for i in range(n):
        path = root / ("sub" if i == n - 1 else "") / f"clip{i}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        save_motion(synthesize(seconds, 30.0, seed=20 + i), path)
    return root


def rows_of(manifest: Path) -> list[dict]:
    return [json.loads(line) for line in manifest.read_text().splitlines()]


def outputs(out: Path) -> list[Path]:
    """The trajectory files under ``out`` (not the temporary files of a write in progress)."""
    return [p for p in out.rglob("*.npz") if not p.name.startswith(".")]


def comparable(rows: list[dict]) -> list[dict]:
    """Manifest rows without what depends on the run (time spent, output folder)."""
    return [{k: v for k, v in r.items() if k not in ("wall_s", "output")} for r in rows]


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    return make_folder(tmp_path_factory.mktemp("clips"), 3)


def batch_args(inputs, out, robot, *extra):
    return ["batch", *map(str, inputs), "--robot", str(robot), "--method", "ik", "-o", str(out), "--quiet", *extra]


def test_batch_mirrors_paths_writes_manifest_and_resumes(clips, twoarm_dir, tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, err = run(batch_args([clips], out, twoarm_dir, "--jobs", "1"), capsys)
    assert code is None or code == 0, err
    outputs = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.npz"))
    assert outputs == ["twoarm/ik/clip0.npz", "twoarm/ik/clip1.npz", "twoarm/ik/sub/clip2.npz"]
    rows = rows_of(out / "manifest.jsonl")
    assert [r["rel"] for r in rows] == ["clip0.npz", "clip1.npz", "sub/clip2.npz"]
    for r in rows:
        traj = load_trajectory(r["output"])
        assert r["status"] == "ok" and r["frames"] == traj.T == 30 and r["error"] is None
        assert r["metrics"]["mpjpe"] == pytest.approx(traj.metrics["mpjpe"])  # what retarget embeds
        assert set(r["metrics"]["safety"]) >= {"velocity_violations", "binds_pct", "lag_frames"}
    assert "3 done, 0 up to date" in stdout
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")}
    code, stdout, _ = run(batch_args([clips], out, twoarm_dir, "--jobs", "1"), capsys)
    assert "0 done, 3 up to date" in stdout
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")} == stamps  # nothing rewritten
    assert comparable(rows_of(out / "manifest.jsonl")) == comparable(rows)
    # a changed input (new bytes, new key) is redone, the others are not
    save_motion(synthesize(1.0, 30.0, seed=99), clips / "clip1.npz")
    try:
        code, stdout, _ = run(batch_args([clips], out, twoarm_dir, "--jobs", "1"), capsys)
        assert "1 done, 2 up to date" in stdout
        changed = [p for p in out.rglob("*.npz") if p.stat().st_mtime_ns != stamps[p]]
        assert [p.name for p in changed] == ["clip1.npz"]
    finally:
        save_motion(synthesize(1.0, 30.0, seed=21), clips / "clip1.npz")


def test_bad_file_is_recorded_and_the_others_finish(clips, twoarm_dir, tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    for p in clips.rglob("*.npz"):
        (folder / p.name).write_bytes(p.read_bytes())
    (folder / "broken.npz").write_bytes(b"not a zip archive at all")
    out = tmp_path / "out"
    code, stdout, err = run(batch_args([folder], out, twoarm_dir, "--jobs", "1"), capsys)
    assert code == 2
    rows = rows_of(out / "manifest.jsonl")
    bad = [r for r in rows if r["status"] != "ok"]
    assert len(rows) == 4 and len(bad) == 1
    assert "broken.npz" in bad[0]["error"] and "\n" not in bad[0]["error"] and bad[0]["error_kind"] == "input"
    assert len(list(out.rglob("*.npz"))) == 3 and not (out / "twoarm/ik/broken.npz").exists()
    assert [line for line in err.splitlines() if "broken.npz" in line][0].startswith("Error: ")


def test_jobs_2_gives_the_outputs_of_jobs_1(clips, twoarm_dir, tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run(batch_args([clips], a, twoarm_dir, "--jobs", "1"), capsys)[0] in (None, 0)
    assert run(batch_args([clips], b, twoarm_dir, "--jobs", "2"), capsys)[0] in (None, 0)
    assert comparable(rows_of(a / "manifest.jsonl")) == comparable(rows_of(b / "manifest.jsonl"))
    for p in a.rglob("*.npz"):
        np.testing.assert_array_equal(load_trajectory(p).q, load_trajectory(b / p.relative_to(a)).q)


def test_glob_input_and_collision_refused(clips, twoarm_dir, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = run(batch_args([f"{clips}/**/*.npz"], out, twoarm_dir, "--jobs", "1"), capsys)
    assert code in (None, 0), err
    assert (out / "twoarm/ik/sub/clip2.npz").is_file()
    (tmp_path / "twin").mkdir()
    save_motion(synthesize(0.5, 30.0, seed=1), tmp_path / "twin" / "a.npz")
    (tmp_path / "twin" / "a.bvh").write_text("HIERARCHY\n")
    code, _, err = run(batch_args([tmp_path / "twin"], tmp_path / "o2", twoarm_dir), capsys)
    assert code == 2 and "a.npz" in err and "writes" in err
    code, _, err = run(batch_args([tmp_path / "nothing-here"], tmp_path / "o3", twoarm_dir), capsys)
    assert code == 2 and "nothing-here" in err


def test_chunked_run_matches_unsplit_within_the_stated_tolerance(twoarm_dir, tmp_path):
    """docs/batch.md, "Long files": the paper's metrics of a chunked run within 0.005 m (MPJPE), 0.02 rad
    (Quat), 0.01 rad (fingers) of the unsplit run, the commands within every limit; and one chunk is the
    unsplit run exactly."""
    from dextele.batch.context import init_worker, method_setup
    from dextele.batch.executor import InlineExecutor
    from dextele.batch.run import plan, run_items
    from dextele.robot import load_descriptor

    src = tmp_path / "long.npz"
    save_motion(synthesize(8.0, 30.0, seed=5, noise=0.002), src)
    robot = load_descriptor(twoarm_dir)
    setups = [method_setup(robot, "ik"), method_setup(robot, "sag-gcn")]
    init_worker(setups)
    files = [(src, Path(src.name))]
    runs = {}
    for chunk, overlap in [(0, 0), (80, 60), (240, 0)]:
        items = plan(files, setups, tmp_path / f"o{chunk}", chunk, overlap)
        res = run_items(items, InlineExecutor(), overlap, progress=False)
        runs[chunk] = {r["method"]: r for r in res.rows}
    for method in ("ik", "sag-gcn"):
        whole, split = runs[0][method]["metrics"], runs[80][method]
        assert split["chunks"] == 3 and runs[0][method]["chunks"] == 1
        m = split["metrics"]
        assert abs(m["mpjpe"] - whole["mpjpe"]) <= 0.005
        assert abs(m["quat"] - whole["quat"]) <= 0.02
        assert max(abs(m["finger"][f] - whole["finger"][f]) for f in whole["finger"]) <= 0.01
        assert m["safety"]["velocity_violations"] == 0 and m["safety"]["acceleration_violations"] == 0
        np.testing.assert_array_equal(load_trajectory(runs[240][method]["output"]).q,
                                      load_trajectory(runs[0][method]["output"]).q)


def test_kill_9_then_resume_gives_the_uninterrupted_manifest(twoarm_dir, tmp_path):
    n = 8
    folder = make_folder(tmp_path / "in", n, seconds=2.0)
    ref, out = tmp_path / "ref", tmp_path / "out"
    cmd = [sys.executable, "-m", "dextele.cli", *batch_args([folder], out, twoarm_dir, "--jobs", "1")]
    env = os.environ | {"PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while proc.poll() is None and len(outputs(out)) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in outputs(out)}
    assert 2 <= len(finished) < n, "the run was not interrupted half-way"
    for p in finished:
        load_trajectory(p)  # whole files only
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert f"{n - len(finished)} done, {len(finished)} up to date" in done.stdout
    assert {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in finished} == finished  # none redone
    assert not [p for p in out.rglob(".*") if ".tmp-" in p.name]  # no temporary left
    uninterrupted = [sys.executable, "-m", "dextele.cli", *batch_args([folder], ref, twoarm_dir, "--jobs", "1")]
    subprocess.run(uninterrupted, env=env, check=True, capture_output=True)
    assert comparable(rows_of(out / "manifest.jsonl")) == comparable(rows_of(ref / "manifest.jsonl"))


def test_manifest_summary_and_bad_manifest(clips, twoarm_dir, tmp_path, capsys):
    out = tmp_path / "out"
    run(batch_args([clips], out, twoarm_dir, "--jobs", "1"), capsys)
    rows = rows_of(out / "manifest.jsonl")
    code, stdout, err = run(["eval", "--manifest", str(out / "manifest.jsonl"), "--json"], capsys)
    assert code in (None, 0), err
    row = json.loads(stdout)["robots"]["twoarm"]["ik"]
    frames = np.array([r["frames"] for r in rows])
    assert row["clips"] == 3 and row["frames"] == frames.sum()
    assert row["mpjpe"] == pytest.approx(np.sum([r["metrics"]["mpjpe"] for r in rows] * frames) / frames.sum())
    assert row["velocity_violations"] == sum(r["metrics"]["safety"]["velocity_violations"] for r in rows)
    code, stdout, _ = run(["eval", "--manifest", str(out / "manifest.jsonl")], capsys)
    assert "MPJPE" in stdout and "motion safety" in stdout
    # batch stores no pre-limiter output: its MPJPE-raw / Quat-raw are shown as not stored, not as nan
    lines = stdout.splitlines()
    safety = lines[next(i for i, line in enumerate(lines) if "MPJPE-raw" in line) + 1]
    assert safety.split()[-2:] == ["—", "—"] and "nan" not in safety, stdout
    assert "MPJPE-raw / Quat-raw —: not stored" in stdout
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"input": "a"}\n')
    code, _, err = run(["eval", "--manifest", str(bad)], capsys)
    assert code == 2 and "bad.jsonl: line 1: robot: missing" in err


def test_eval_jobs_2_equals_jobs_1(twoarm_dir, capsys):
    tables = []
    for jobs in ("1", "2"):
        code, out, err = run(["eval", "--robot", str(twoarm_dir), "--method", "ik", "--clips", "2", "--seconds", "1",
                              "--jobs", jobs, "--json"], capsys)
        assert code in (None, 0), err
        methods = json.loads(out)["methods"]
        tables.append({m: {k: v for k, v in row.items() if k != "frames_per_s"} for m, row in methods.items()})
    assert tables[0] == tables[1]


def test_grasp_bench_jobs_2_equals_jobs_1(capsys):
    pytest.importorskip("mujoco")
    reports = []
    for jobs in ("1", "2"):
        code, out, err = run(["grasp", "bench", "--trials", "1", "--policies", "fixed-threshold,position",
                              "--objects", "water-bottle,sponge-block", "--jobs", jobs, "--json"], capsys)
        assert code in (None, 0), err
        report = json.loads(out)
        for p in report["policies"].values():
            p.pop("step_ms_p50"), p.pop("step_ms_p95")
        reports.append(report["policies"])
    assert reports[0] == reports[1]


# --------------------------------------------------------------------------------------------------
# Ray (skipped when the ray extra is not installed)
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
             configure_logging=False)
    yield ray
    ray.shutdown()


def _kill_first_attempt(marker: str, after: bool, fn, *args):
    """Runs ``fn``; the first time for ``marker`` its worker process is killed (SIGKILL) before ``fn`` starts
    or, with ``after``, once ``fn`` has done its work (written its output) but before the result is returned."""
    first = not os.path.exists(marker)
    if first and not after:
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    result = fn(*args)
    if first and after:
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return result


def test_ray_gives_the_local_outputs_and_retries_a_killed_worker(ray_local, twoarm_dir, tmp_path):
    from ray import cloudpickle  # what Ray pickles tasks with

    from dextele.batch.context import init_worker, method_setup
    from dextele.batch.executor import InlineExecutor, RayExecutor
    from dextele.batch.run import find_inputs, plan, run_items
    from dextele.robot import load_descriptor

    folder = make_folder(tmp_path / "in", 3, seconds=2.0)
    setups = [method_setup(load_descriptor(twoarm_dir), "ik")]
    init_worker(setups)

    class KillingExecutor(RayExecutor):
        """Kills the worker of the first attempt at one whole file (after it wrote its output) and at one chunk
        of another (before it starts)."""

        def submit(self, fn, *args):
            source = Path(args[1]).name
            if (fn.__name__, source) in (("run_file", "clip0.npz"), ("run_chunk", "clip1.npz")):
                marker = tmp_path / f"killed-{fn.__name__}-{source}"
                return super().submit(_kill_first_attempt, str(marker), fn.__name__ == "run_file", fn, *args)
            return super().submit(fn, *args)

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test file
    executor = KillingExecutor("auto", init_worker, (setups,))
    try:
        # clip0 and sub/clip2 run whole (60 frames <= 1.5 x 40), clip1 is made longer to be chunked
        save_motion(synthesize(4.0, 30.0, seed=7), folder / "clip1.npz")
        files = find_inputs([folder])
        local = run_items(plan(files, setups, tmp_path / "local", 40, 5), InlineExecutor(), 5, progress=False)
        remote = run_items(plan(files, setups, tmp_path / "ray", 40, 5), executor, 5, progress=False)
    finally:
        executor.shutdown()
    assert len(list(tmp_path.glob("killed-*"))) >= 2  # the workers were killed, and the tasks ran again
    assert [r["chunks"] for r in remote.rows] == [1, 3, 1]
    assert remote.failed == 0 and len(remote.rows) == 3  # nothing lost, nothing twice
    assert comparable(remote.rows) == comparable(local.rows)
    for r, l in zip(remote.rows, local.rows):
        np.testing.assert_array_equal(load_trajectory(r["output"]).q, load_trajectory(l["output"]).q)


def test_multi_clip_file_becomes_a_folder_and_resumes(twoarm_dir, tmp_path, capsys):
    h5py = pytest.importorskip("h5py")
    from dextele.geometry import matrix_to_quat, quat_to_matrix

    slots = {"index": (5, 6, 8), "middle": (9, 10, 12), "ring": (13, 14, 16), "pinky": (17, 18, 20)}  # glove

    ref = synthesize(1.0, 30, seed=4)
    (tmp_path / "in").mkdir()
    with h5py.File(tmp_path / "in" / "signs.h5", "w") as f:  # the Sign layout (cm, glove points in the hand frame)
        for word in ("hello", "thanks"):
            g = f.create_group(word)
            for side in ("left", "right"):
                s = side[0]
                R_hand = quat_to_matrix(ref.arm_quat(side)[:, 2])
                for k, part in enumerate(("up", "fr", "hd")):
                    g[f"{s}_{part}_pos"] = ref.arm_pos(side)[:, k] * 100
                    g[f"{s}_{part}_quat"] = matrix_to_quat(R_hand) if part == "hd" else np.tile([0.0, 0, 0, 1], (ref.T, 1))
                local = np.einsum("tji,tpj->tpi", R_hand, ref.hand_pos(side) - ref.hand_pos(side)[:, :1])
                fingers = [local[:, list(slots[f])] for f in ("pinky", "ring", "middle", "index")]
                g[f"{s}_glove_pos"] = np.concatenate(fingers + [local[:, 1:5]], axis=1) * 100
                g[f"{s}_glove_angle"] = np.zeros((ref.T, 14))
    out = tmp_path / "out"
    code, stdout, err = run(batch_args([tmp_path / "in"], out, twoarm_dir, "--jobs", "1"), capsys)
    assert code in (None, 0), err
    rows = rows_of(out / "manifest.jsonl")
    assert [r["clip"] for r in rows] == ["hello", "thanks"]
    assert sorted(p.name for p in outputs(out)) == ["hello.npz", "thanks.npz"]
    assert (out / "twoarm/ik/signs/.batch.json").is_file()
    code, stdout, _ = run(batch_args([tmp_path / "in"], out, twoarm_dir, "--jobs", "1"), capsys)
    assert "0 done, 1 up to date" in stdout and comparable(rows_of(out / "manifest.jsonl")) == comparable(rows)


def test_motion_frames_of_unreadable_archives_is_none(tmp_path):
    """The planner's frame count reads only an archive's header; an archive zipfile cannot read (an unknown
    zip version, an encrypted member, a bad deflate stream) gives None, left for the worker to report."""
    from dextele.batch.run import motion_frames

    path = tmp_path / "clip.npz"
    save_motion(synthesize(0.5, 30.0, seed=1), path)
    assert motion_frames(path) == 15
    raw = bytearray(path.read_bytes())
    entry = raw.find(b"PK\x01\x02")  # the first central-directory entry; its "version needed" at +6
    raw[entry + 6] = 100
    path.write_bytes(bytes(raw))
    assert motion_frames(path) is None
