"""``dextele train``, ``dextele retarget`` and ``dextele eval``."""

from __future__ import annotations

import time
from pathlib import Path

import click

from dextele.cli import axes_option, echo_json, no_limit_option, robot_path_option
from dextele.errors import InputError, MotionError
from dextele.progress import progress_bar, quiet_option
from dextele.retarget.api import looks_ahead, make_retargeter, trainable_methods
from dextele.retarget.runner import (evaluate_methods, load_clips, metric_text, resolve_robot, run_method,
                                     table_lines, trajectory_metrics)


# --------------------------------------------------------------------------------------------------
# train
# --------------------------------------------------------------------------------------------------
@click.command("train")
@click.option("--robot", "robot_name", help="Registered robot name or robot folder.")
@robot_path_option
@click.option("--data", "data", multiple=True, type=click.Path(dir_okay=False),
              help="Human motion files (repeatable); default: a synthetic corpus.")
@axes_option
@click.option("--synth-seconds", type=float, default=None,
              help="Seconds of synthetic motion to train on (default 600 when --data is omitted).")
@click.option("--method", default=None,
              help="A trainable registered method (sag-gcn, nlo or a third party's encoder-decoder; default: "
                   "registry.yaml's defaults.retarget_method).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Checkpoint to write (.pt).")
@click.option("--epochs", default=20, show_default=True, help="Epochs (passes over the data).")
@click.option("--seed", default=0, show_default=True, help="Random seed (initialisation, shuffling, synthetic data).")
@click.option("--lr", default=1e-3, show_default=True, help="Adam learning rate.")
@click.option("--batch", default=16, show_default=True, help="Windows per step.")
@click.option("--window", default=8, show_default=True, help="Consecutive frames per window (dynamics term).")
@click.option("--hidden", default=64, show_default=True, help="Node state size.")
@click.option("--latent", default=32, show_default=True, help="Latent size per part.")
@click.option("--steps-per-epoch", type=int, default=None, help="Cap on optimiser steps per epoch.")
@click.option("--threads", type=int, default=2, show_default=True, help="torch CPU threads.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run from its checkpoint.")
@click.option("--encoder-from", type=click.Path(dir_okay=False), default=None,
              help="Start the encoder from another robot's checkpoint (the encoder is robot-agnostic).")
@quiet_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable summary.")
def train_cmd(robot_name, robot_paths, data, axes, synth_seconds, method, output, epochs, seed, lr, batch, window,
              hidden, latent, steps_per_epoch, threads, resume, encoder_from, as_json) -> None:
    """Train a retargeting model for one robot on human motion alone (no paired robot data)."""
    import torch

    from dextele.plugins import default
    from dextele.retarget.api import trainable_method
    from dextele.retarget.train import synthetic_corpus, train

    torch.set_num_threads(threads)
    method = method or default("retarget_method")
    method_cls = trainable_method(method)
    if axes and not data:
        raise InputError(f"--axes {axes}: given without --data; expected it with the motion files it describes")
    motions, labels = [], []
    if data:
        clips = load_clips(data, axes=axes)  # before the robot: bad data is refused without loading it
        motions += [m for _, m in clips]
        labels.append(",".join(str(p) for p in data))
    robot = resolve_robot(robot_name, robot_paths)
    if synth_seconds or not data:
        seconds = synth_seconds or 600.0
        motions += synthetic_corpus(seconds, seed)
        labels.append(f"synthetic {seconds:g} s seed {seed}")
    start = time.perf_counter()
    state = train(robot, method_cls, motions, Path(output), epochs=epochs, seed=seed, lr=lr, window=window,
                  batch=batch, hidden=hidden, latent=latent, resume=resume,
                  encoder_from=Path(encoder_from) if encoder_from else None, data_label="; ".join(labels),
                  max_steps_per_epoch=steps_per_epoch)
    summary = {"checkpoint": str(output), "robot": robot.name, "method": method,
               "epochs": state["train"]["epoch"], "frames": state["train"]["frames"],
               "loss_first": state["train"]["history"][0], "loss_last": state["train"]["history"][-1],
               "seconds": time.perf_counter() - start, "bytes": Path(output).stat().st_size}
    if as_json:
        echo_json(summary)
        return
    click.echo(f"{method} for {robot.name}: {summary['epochs']} epochs on {summary['frames']} frames, loss "
               f"{summary['loss_first']:.2f} -> {summary['loss_last']:.2f}, {summary['seconds']:.0f} s; "
               f"wrote {output} ({summary['bytes'] / 1e6:.2f} MB)")


# --------------------------------------------------------------------------------------------------
# retarget
# --------------------------------------------------------------------------------------------------
def format_safety(s: dict) -> str:
    """One line: what the motion limiter did and the rate figures of the commands."""
    head = (f"limiter: changed {s['binds_pct']:.1f}% of joint steps, lag {s['lag_frames']} frames; "
            if s["limited"] else "limiter OFF (research only); ")
    return (head + f"method output: {s['raw_velocity_violations']} velocity / {s['raw_acceleration_violations']} "
            f"acceleration limit violations in {s['steps']} joint steps, max jump {s['raw_max_jump']:.3f} rad; "
            f"commands: {s['velocity_violations']} / {s['acceleration_violations']}, max jump {s['max_jump']:.3f} rad, "
            f"jerk {s['jerk']:.0f} rad/s^3")


def format_metrics(m: dict) -> str:
    """One line: MPJPE, Quat, VE, AE and the finger errors; "—" for a metric with nothing to score (no hand
    points in the clip, say; :func:`~dextele.retarget.runner.metric_text`), and a note saying so."""
    fingers = " ".join(f"{f} {metric_text(v, 3)}" for f, v in m.get("finger", {}).items())
    line = (f"MPJPE {metric_text(m['mpjpe'], 4)} m  Quat {metric_text(m['quat'], 4)} rad  "
            f"VE {metric_text(m['ve'], 4)} m/s  AE {metric_text(m['ae'], 3)} m/s^2"
            + (f"  fingers [rad]: {fingers}" if fingers else ""))
    return line + ("  (—: nothing to score, the part is in no frame)" if "—" in line else "")


@click.command("retarget")
@click.argument("motion_path", metavar="MOTION", type=click.Path(dir_okay=False))
@axes_option
@click.option("--robot", "robot_name", help="Registered robot name or robot folder.")
@robot_path_option
@click.option("--method", default=None, help="Retargeting method (default from registry.yaml: sag-gcn; also ik, nlo).")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Model checkpoint (default: the one the robot ships for the method, in its robot.yaml).")
@click.option("--stream", is_flag=True, help="Retarget frame by frame with step() (as live teleoperation does).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Trajectory file (.npz).")
@click.option("--threads", type=int, default=1, show_default=True, help="torch CPU threads.")
@no_limit_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable summary.")
@quiet_option
def retarget_cmd(motion_path, axes, robot_name, robot_paths, method, checkpoint, stream, output, threads, no_limit,
                 as_json) -> None:
    """Retarget a human motion file onto a robot; writes q [T, N] with the metrics embedded."""
    import torch

    from dextele.plugins import default
    from dextele.trajectory import Trajectory

    torch.set_num_threads(threads)
    clips = load_clips([motion_path], axes=axes)
    if len(clips) != 1:
        raise MotionError(f"{motion_path}: holds {len(clips)} clips; expected one (convert a single clip first "
                          f"with 'dextele motion convert')")
    motion = clips[0][1]
    robot = resolve_robot(robot_name, robot_paths)
    method = method or default("retarget_method")
    rt = make_retargeter(method, robot, checkpoint, limit=not no_limit)
    start = time.perf_counter()
    with progress_bar(motion.T, f"retarget {method}"):
        q, raw = run_method(rt, motion, stream)
    seconds = time.perf_counter() - start
    metrics = trajectory_metrics(motion, robot, q, raw)
    Trajectory(robot=robot.name, method=method, fps=float(motion.fps), joint_names=robot.descriptor.actuated_joints,
               q=q, metrics=metrics).save(output)
    used = getattr(getattr(rt, "method", rt), "checkpoint_path", None)   # a learned method's file (None: untrained)
    summary = {"output": str(output), "robot": robot.name, "method": method, "frames": int(motion.T),
               "joints": int(q.shape[1]), "seconds": seconds, "mode": "stream" if stream else "offline",
               "checkpoint": str(used) if used is not None else None, "metrics": metrics}
    if as_json:
        echo_json(summary)
        return
    click.echo(f"{method} -> {robot.name}: {motion.T} frames, {q.shape[1]} joints, {seconds:.2f} s "
               f"({summary['mode']}{', checkpoint ' + summary['checkpoint'] if used is not None else ''}); "
               f"wrote {output}")
    click.echo("  " + format_metrics(metrics))
    click.echo("  " + format_safety(metrics["safety"]))


# --------------------------------------------------------------------------------------------------
# eval
# --------------------------------------------------------------------------------------------------
def print_table(table: dict) -> None:
    """The paper's table (one row per method), then the motion-safety table."""
    for line in table_lines(table):
        click.echo(line)


@click.command("eval")
@click.option("--robot", "robot_name", help="Registered robot name or robot folder.")
@robot_path_option
@click.option("--data", "data", multiple=True, type=click.Path(dir_okay=False),
              help="Human motion files (repeatable); default: held-out synthetic clips.")
@axes_option
@click.option("--method", "methods", multiple=True, help="Methods to compare (repeatable; default all registered).")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Checkpoint for a learned method (default: the ones the robot ships, in its robot.yaml).")
@click.option("--clips", default=4, show_default=True, help="Held-out synthetic clips when --data is omitted.")
@click.option("--seconds", default=8.0, show_default=True, help="Length of each held-out clip [s].")
@click.option("--threads", type=int, default=1, show_default=True, help="torch CPU threads.")
@click.option("--streaming", is_flag=True,
              help="Run every method frame by frame (step(), the path teleop takes) instead of offline.")
@click.option("--lookahead", type=int, default=0, show_default=True, metavar="FRAMES",
              help="With --streaming: each command of a method that looks ahead (sag-gcn) waits for this many "
                   "frames after its own (latency + FRAMES/fps; teleop --lookahead).")
@click.option("--jobs", type=int, default=1, show_default=True,
              help="Worker processes, one (method, clip) per task; the table is the same as with 1.")
@click.option("--ray", "ray_address", default=None, metavar="auto|HOST:PORT|local",
              help="Run the (method, clip) tasks on Ray instead (ray extra; docs/batch.md).")
@click.option("--manifest", "manifest_path", type=click.Path(dir_okay=False), default=None,
              help="Summarise a 'dextele batch' manifest instead (per robot and method; no retargeting).")
@no_limit_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@quiet_option
def eval_cmd(robot_name, robot_paths, data, axes, methods, checkpoint, clips, seconds, threads, streaming, lookahead,
             jobs, ray_address, manifest_path, no_limit, as_json) -> None:
    """Compare retargeting methods on the paper's metrics (MPJPE, Quat, VE, AE, finger angles)."""
    if manifest_path:
        summarise_manifest(manifest_path, as_json)
        return
    import torch

    from dextele.plugins import get_registry
    from dextele.retarget.train import held_out_clips

    if jobs < 1:
        raise InputError(f"--jobs: {jobs}; expected a whole number >= 1")
    if lookahead < 0 or (lookahead and not streaming):
        raise InputError(f"--lookahead: {lookahead}; expected a whole number >= 0, with --streaming (offline "
                         f"already sees the whole clip)")
    if axes and not data:
        raise InputError(f"--axes {axes}: given without --data; expected it with the motion files it describes")
    torch.set_num_threads(threads)
    clean = None
    if data:
        motions = load_clips(data, axes=axes)  # before the robot: bad data is refused without loading it
        source = [str(p) for p in data]
    else:
        motions = [(f"heldout{i}", m) for i, m in enumerate(held_out_clips(clips, seconds))]
        clean = {f"heldout{i}": m for i, m in enumerate(held_out_clips(clips, seconds, noise=0.0))}
        source = f"{clips} held-out synthetic clips of {seconds:g} s"
    robot = resolve_robot(robot_name, robot_paths)
    methods = list(methods) or get_registry().names("retarget_method")
    if checkpoint and len(set(methods) & set(trainable_methods())) > 1:
        raise InputError("--checkpoint: given with several learned methods; expected one --method with it")
    ahead = [m for m in methods if lookahead and looks_ahead(m)]
    if lookahead and not ahead:
        raise InputError(f"--lookahead {lookahead}: none of the methods ({', '.join(methods)}) looks ahead; "
                         f"expected one that does (sag-gcn)")
    table = evaluate_methods(robot, motions, methods, checkpoint, limit=not no_limit, clean=clean, streaming=streaming,
                             jobs=jobs, ray_address=ray_address, threads=threads,
                             options={m: {"lookahead": lookahead} for m in ahead})
    mode = "streaming" if streaming else "offline"
    if ahead:
        mode += f", lookahead {lookahead} frames ({', '.join(ahead)})"
    if as_json:
        echo_json({"robot": robot.name, "data": source, "frames": int(sum(m.T for _, m in motions)),
                   "mode": mode, "methods": table})
        return
    click.echo(f"{robot.name}: {source}, {sum(m.T for _, m in motions)} frames, {mode}")
    print_table(table)


def summarise_manifest(path, as_json: bool) -> None:
    """``eval --manifest``: the metric and safety tables of a batch manifest, per robot."""
    from dextele.batch.manifest import read_manifest, summarise

    rows = read_manifest(path)
    table = summarise(rows)
    errors = [r for r in rows if r["status"] != "ok"]
    if as_json:
        echo_json({"manifest": str(path), "rows": len(rows), "failed": len(errors), "robots": table,
                   "errors": [{"input": r["input"], "robot": r["robot"], "method": r["method"], "error": r.get("error")}
                              for r in errors]})
        return
    for robot, methods in table.items():
        ok = {m: row for m, row in methods.items() if row["clips"]}
        click.echo(f"{robot}: {path}, " + ", ".join(f"{m} {row['clips']} clips / {row['frames']} frames"
                                                     + (f" ({row['failed']} failed)" if row["failed"] else "")
                                                     for m, row in methods.items()))
        if ok:
            print_table(ok)
    for r in errors:
        click.echo(f"failed: {r['input']} ({r['robot']}, {r['method']}): {r.get('error')}")
