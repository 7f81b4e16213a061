"""``dextele bench``: speed measurements, each against a baseline run in the same process."""

from __future__ import annotations

import time

import click
import numpy as np

from dextele.cli import echo_json, robot_path_option


@click.group("bench")
def bench_group() -> None:
    """Benchmarks (ratios against a baseline measured in the same run)."""


def _rate(fn, n_items: int, min_seconds: float = 0.5) -> float:
    """Items per second of ``fn`` (which processes ``n_items`` per call), best of repeated timing."""
    fn()
    reps, start = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return reps * n_items / elapsed


@bench_group.command("fk")
@click.option("--robot", "robot_name", required=True, help="Registered robot name or robot folder.")
@robot_path_option
@click.option("--seconds", default=0.5, show_default=True, help="Timing budget per measurement [s].")
@click.option("--threads", default=1, show_default=True, help="torch intra-op threads (Pinocchio uses one).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def bench_fk(robot_name, robot_paths, seconds, threads, as_json) -> None:
    """Torch FK configurations/s at batch 1 and 1024 vs a Python loop over Pinocchio."""
    import torch

    from dextele.robot import load_robot
    from dextele.robot.kinematics import kinematics_of

    torch.set_num_threads(threads)
    robot = load_robot(robot_name, robot_paths)
    kin = kinematics_of(robot)
    rng = np.random.default_rng(0)
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    q_np = rng.uniform(lo, hi, size=(1024, kin.n))

    def pin_loop():
        for q in q_np[:64]:
            kin.pin_fk(q)

    results = {"robot": robot.name, "frames": len(kin.frame_names), "joints": kin.n,
               "torch_threads": torch.get_num_threads()}
    results["pinocchio_loop_cfg_per_s"] = _rate(pin_loop, 64, seconds)
    with torch.no_grad():
        for batch in (1, 1024):
            q = torch.as_tensor(q_np[:batch], dtype=torch.float32)
            results[f"torch_b{batch}_cfg_per_s"] = _rate(lambda: kin.fk(q), batch, seconds)
    q = torch.as_tensor(q_np[:1], dtype=torch.float32, device="cpu").requires_grad_(True)

    def fwd_bwd():
        pos, rot = kin.fk(q)
        (pos.sum() + rot.sum()).backward()

    results["torch_b1_fwd_bwd_per_s"] = _rate(fwd_bwd, 1, seconds)

    def pin_fwd_bwd():
        pos, rot = kin.fk_pin(q)
        (pos.sum() + rot.sum()).backward()

    results["pinocchio_fk_b1_fwd_bwd_per_s"] = _rate(pin_fwd_bwd, 1, seconds)
    base = results["pinocchio_loop_cfg_per_s"]
    results["ratio_vs_pinocchio"] = {f"b{b}": results[f"torch_b{b}_cfg_per_s"] / base for b in (1, 1024)}
    if as_json:
        echo_json(results)
        return
    click.echo(f"robot {robot.name}: {kin.n} joints, {len(kin.frame_names)} frames, "
               f"torch threads {results['torch_threads']}")
    click.echo(f"  pinocchio python loop : {base:12.0f} cfg/s  (baseline)")
    for b in (1, 1024):
        r = results[f"torch_b{b}_cfg_per_s"]
        click.echo(f"  torch FK batch {b:<5}  : {r:12.0f} cfg/s  ({r / base:.2f}x)")
    click.echo(f"  torch FK+grad batch 1 : {results['torch_b1_fwd_bwd_per_s']:12.0f} cfg/s")
    click.echo(f"  Pinocchio-backed FK+grad batch 1 (fk_pin): {results['pinocchio_fk_b1_fwd_bwd_per_s']:.0f} cfg/s "
               f"({results['pinocchio_fk_b1_fwd_bwd_per_s'] / results['torch_b1_fwd_bwd_per_s']:.2f}x torch)")


@bench_group.command("retarget")
@click.option("--robot", "robot_name", required=True, help="Registered robot name or robot folder.")
@robot_path_option
@click.option("--method", "methods", multiple=True, help="Methods (repeatable; default all registered).")
@click.option("--seconds", default=4.0, show_default=True, help="Length of the synthetic clip [s].")
@click.option("--untrained", is_flag=True, help="Also time the learned methods without a checkpoint.")
@click.option("--lookahead", "lookahead", multiple=True, type=click.IntRange(min=1), metavar="FRAMES",
              help="Also time each method that looks ahead with this lookahead (repeatable; its streaming row "
                   "only: offline is the same).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def bench_retarget_cmd(robot_name, robot_paths, methods, seconds, untrained, lookahead, as_json) -> None:
    """Streaming p50/p95 ms per frame (both arms + both hands, motion limiter included; its own cost apart) and
    offline frames/s per method, one core."""
    from dextele.plugins import default, get_registry
    from dextele.retarget.benchmark import bench_retarget
    from dextele.robot import load_robot

    robot = load_robot(robot_name, robot_paths)
    methods = list(methods) or get_registry(robot_paths).names("retarget_method")
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="blas"):  # one core: numpy's BLAS too (a lookahead's window solve)
        res = bench_retarget(robot, methods, seconds, untrained=untrained, lookahead=lookahead)
    baseline = default("retarget_baseline")
    base = res["methods"].get(baseline)
    for row in res["methods"].values():
        if base:
            row[f"stream_p50_vs_{baseline}"] = row["stream_p50_ms"] / base["stream_p50_ms"]
    if as_json:
        echo_json(res)
        return
    click.echo(f"robot {res['robot']}: {res['frames']} frames, torch threads {res['torch_threads']}")
    for name, row in res["methods"].items():
        ratio = f"  ({row[f'stream_p50_vs_{baseline}']:.2f}x {baseline})" if base else ""
        click.echo(f"  {name:<18} stream p50 {row['stream_p50_ms']:7.2f} ms  p95 {row['stream_p95_ms']:7.2f} ms"
                   f"{ratio}   limiter p50 {row['limiter_p50_ms']:.3f} ms   offline {row['offline_frames_per_s']:8.1f} "
                   f"frames/s" + {True: "  (compiled)", False: "  (interpreted)"}.get(row.get("compiled"), ""))
