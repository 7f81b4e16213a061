"""``dextele batch``: retarget folders of motion files onto several robots and methods (docs/batch.md)."""

from __future__ import annotations

from pathlib import Path

import click

from dextele.cli import axes_option, echo_json, no_limit_option, robot_path_option
from dextele.errors import InputError

#: defaults of the chunking options [frames]
CHUNK_FRAMES = 1800
OVERLAP = 120


def jobs_option(func):
    """``--jobs N`` and ``--ray ADDRESS``: where the tasks run (docs/batch.md, "Executors")."""
    func = click.option("--ray", "ray_address", default=None, metavar="auto|HOST:PORT|local",
                        help="Run the tasks on a Ray cluster: 'auto' (this node's cluster), the head's HOST:PORT, "
                             "or 'local' (a private instance of --jobs CPUs). Needs the ray extra.")(func)
    return click.option("--jobs", type=int, default=None,
                        help="Local worker processes (default: the CPU cores; 1: in this process).")(func)


@click.command("batch")
@click.argument("inputs", nargs=-1, required=True)
@axes_option
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder: OUT/<robot>/<method>/<input path>.npz, and the manifest.")
@click.option("--robot", "robot_names", multiple=True, required=True,
              help="Registered robot name or robot folder (repeatable).")
@robot_path_option
@click.option("--method", "methods", multiple=True,
              help="Retargeting method (repeatable; default from registry.yaml: sag-gcn).")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Checkpoint for the learned method (one robot, one learned method; default: the bundled ones).")
@jobs_option
@click.option("--chunk-frames", default="auto", show_default=True,
              help="Split DexTele motion files longer than 1.5x this into chunks of about this many frames, "
                   f"retargeted by different workers; 0: never; auto: {CHUNK_FRAMES} when there are fewer "
                   "items than workers, else never (docs/batch.md, 'Long files').")
@click.option("--overlap", default=OVERLAP, show_default=True,
              help="Frames each chunk is run with on both sides, then dropped (warm-up of the trackers).")
@click.option("--threads", type=int, default=1, show_default=True, help="torch CPU threads per worker.")
@click.option("--manifest", "manifest_path", type=click.Path(dir_okay=False), default=None,
              help="Manifest to write (JSON Lines; default OUT/manifest.jsonl).")
@click.option("--force", is_flag=True, help="Redo every item, even those whose output is up to date.")
@no_limit_option
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable summary.")
def batch_cmd(inputs, axes, out_dir, robot_names, robot_paths, methods, checkpoint, jobs, ray_address, chunk_frames,
              overlap, threads, manifest_path, force, no_limit, quiet, as_json) -> None:
    """Retarget every motion file under INPUTS (files, folders, globs) onto every --robot with every --method.

    Outputs mirror the inputs' paths; a rerun skips items whose output is up to date (content hash) and redoes
    the rest. A file that cannot be read is recorded in the manifest and skipped; the command then exits with
    status 2 after finishing the others.
    """
    from dextele.batch.context import init_worker, method_setup
    from dextele.batch.executor import make_executor
    from dextele.batch.manifest import summarise, write_manifest
    from dextele.batch.run import find_inputs, plan, run_items
    from dextele.plugins import default
    from dextele.retarget.api import trainable_methods
    from dextele.retarget.runner import resolve_robot

    if chunk_frames != "auto" and not (chunk_frames.isdigit() and overlap >= 0):
        raise InputError(f"--chunk-frames/--overlap: {chunk_frames}/{overlap}; expected whole numbers >= 0 "
                         f"(--chunk-frames also 'auto')")
    files = find_inputs(inputs)
    methods = list(dict.fromkeys(methods)) or [default("retarget_method")]
    learned = [m for m in methods if m in trainable_methods()]
    if checkpoint and (len(learned) != 1 or len(robot_names) != 1):
        raise InputError("--checkpoint: given with several robots or learned methods; expected one --robot and "
                         "one learned --method with it")
    robots = [resolve_robot(name, robot_paths) for name in dict.fromkeys(robot_names)]
    setups = [method_setup(robot, m, checkpoint if m in learned else None, not no_limit)
              for robot in robots for m in methods]
    out = Path(out_dir)
    if no_limit:
        click.echo("Warning: the motion limiter is off (research only): commands may exceed the robots' joint "
                   "velocity and acceleration limits", err=True)
    executor = make_executor(jobs, ray_address, init_worker, (setups, threads))
    try:
        if chunk_frames == "auto":  # split only when whole files cannot keep every worker busy
            chunk_frames = CHUNK_FRAMES if len(files) * len(setups) < executor.workers else 0
        items = plan(files, setups, out, int(chunk_frames), overlap, axes=axes)
        result = run_items(items, executor, overlap, resume=not force, progress=not quiet and not as_json)
    finally:
        executor.shutdown()
    manifest_path = Path(manifest_path) if manifest_path else out / "manifest.jsonl"
    write_manifest(manifest_path, result.rows)
    errors = [r for r in result.rows if r["status"] != "ok"]
    code = 0 if not errors else (2 if any(r.get("error_kind") == "input" for r in errors) else 1)
    table = summarise(result.rows)
    if as_json:
        echo_json({"manifest": str(manifest_path), "items": len(items), "reused": result.reused,
                   "done": result.done, "failed": result.failed, "wall_s": result.wall_s,
                   "workers": executor.workers, "summary": table, "errors": [
                       {"input": r["input"], "robot": r["robot"], "method": r["method"], "error": r["error"]}
                       for r in errors]})
    else:
        click.echo(f"{len(files)} files x {len(setups)} robot/method: {len(items)} items, {result.done} done, "
                   f"{result.reused} up to date (skipped), {result.failed} failed; {result.wall_s:.1f} s on "
                   f"{executor.workers} worker(s)")
        print_summary(table)
        click.echo(f"manifest: {manifest_path}")
        for r in errors:
            click.echo(f"Error: {r['error']} ({r['robot']}, {r['method']})", err=True)
    if code:
        raise SystemExit(code)  # after the summary: the batch went on past its failures


def print_summary(table: dict) -> None:
    """One line per robot and method: clips, failures, frames, throughput and the main metrics."""
    heads = ["clips", "failed", "frames", "worker-s", "frames/s", "MPJPE[m]", "Quat[rad]", "VE[m/s]", "AE[m/s2]",
             "fing.mean", "cmd v>lim", "cmd a>lim"]
    click.echo(f"{'robot':<12}{'method':<9}" + "".join(f"{h:>10}" for h in heads))
    nan = float("nan")
    for robot, methods in table.items():
        for method, row in methods.items():
            cells = [f"{row['clips']:>10d}", f"{row['failed']:>10d}", f"{row['frames']:>10d}",
                     f"{row['wall_s']:>10.1f}", f"{row['frames_per_s']:>10.1f}"]
            cells += [f"{row.get(k, nan):>10.4f}" for k in ("mpjpe", "quat", "ve", "ae", "finger_mean")]
            cells += [f"{row.get(k, 0):>10d}" for k in ("velocity_violations", "acceleration_violations")]
            click.echo(f"{robot:<12}{method:<9}" + "".join(cells))
