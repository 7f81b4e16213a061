"""Throughput of ``dextele batch`` (docs/batch.md, "Throughput"): the executors on the same clips, back to back.

``python bench/batch_throughput.py [--clips 20] [--seconds 10] [--robot yumi] [--method ik] [--jobs 2] [--ray]``

Writes ``--clips`` synthetic clips of ``--seconds`` (seeds 0..), then retargets them with ``--jobs 1`` (in this
process), ``--jobs N`` (local processes) and, with ``--ray``, a private local Ray instance of N CPUs, each into
its own folder, every item redone. For each executor it reports the wall time of the first run (start-up of
the workers included) and the fastest of ``--rounds`` further runs on the already started workers (steady
state; the executors take turns, so a machine shared with other work disturbs them alike), and the speedups
against ``--jobs 1`` measured in the same process. The per-file overhead is the steady-state wall time of
``--jobs 1`` over the files minus the workers' own per-file time (reading, retargeting, scoring, writing):
what planning, hashing, resume checks and bookkeeping add per file.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--robot", default="yumi")
    ap.add_argument("--method", default="ik")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--ray", action="store_true")
    ap.add_argument("--rounds", type=int, default=3, help="Steady-state runs per executor (the fastest counts).")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from dextele.batch.context import init_worker, method_setup
    from dextele.batch.executor import make_executor
    from dextele.batch.run import find_inputs, plan, run_items
    from dextele.motion import save_motion
    from dextele.motion.synth import synthesize
    from dextele.robot import load_robot

    root = Path(tempfile.mkdtemp(prefix="dextele-batch-bench-"))
    for i in range(args.clips):
        save_motion(synthesize(args.seconds, 30.0, seed=i, noise=0.002), root / "in" / f"clip{i:03d}.npz")
    files = find_inputs([root / "in"])
    setups = [method_setup(load_robot(args.robot), args.method)]
    frames = int(args.clips * round(args.seconds * 30))
    runs = {"jobs 1": (1, None), f"jobs {args.jobs}": (args.jobs, None)}
    if args.ray:
        runs[f"ray {args.jobs} CPUs"] = (args.jobs, "local")
    report = {"clips": args.clips, "frames": frames, "robot": args.robot, "method": args.method,
              "rounds": args.rounds, "runs": {}}
    executors = {}
    try:
        for name, (jobs, ray) in runs.items():  # start-up included: the first run on fresh workers
            start = time.perf_counter()
            executors[name] = make_executor(jobs, ray, init_worker, (setups, 1))
            items = plan(files, setups, root / name.replace(" ", "-"), 0, 0)
            first = run_items(items, executors[name], 0, resume=False, progress=False)
            assert first.failed == 0
            report["runs"][name] = {"total_s": time.perf_counter() - start, "steady": []}
        for _ in range(args.rounds):  # then the executors in turn, so that they share the machine's load alike
            for name, executor in executors.items():
                items = plan(files, setups, root / name.replace(" ", "-"), 0, 0)
                steady = run_items(items, executor, 0, resume=False, progress=False)
                assert steady.failed == 0
                report["runs"][name]["steady"].append((steady.wall_s, sum(r["wall_s"] for r in steady.rows)))
    finally:
        for executor in executors.values():
            executor.shutdown()
    for row in report["runs"].values():
        row["steady_s"], row["worker_s"] = min(row.pop("steady"))  # the least disturbed round
        row["frames_per_s"] = frames / row["steady_s"]
    base = report["runs"]["jobs 1"]
    for row in report["runs"].values():
        row["speedup_total"] = base["total_s"] / row["total_s"]
        row["speedup_steady"] = base["steady_s"] / row["steady_s"]
    report["overhead_ms_per_file"] = 1000.0 * (base["steady_s"] - base["worker_s"]) / args.clips
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{args.clips} clips x {args.seconds:g} s ({frames} frames), {args.method} -> {args.robot}")
    for name, row in report["runs"].items():
        print(f"  {name:<12} total {row['total_s']:6.1f} s (x{row['speedup_total']:.2f})  steady {row['steady_s']:6.1f} s "
              f"(x{row['speedup_steady']:.2f}, {row['frames_per_s']:.0f} frames/s)")
    print(f"  per-file overhead (jobs 1, steady): {report['overhead_ms_per_file']:.1f} ms")


if __name__ == "__main__":
    main()
