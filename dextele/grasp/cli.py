"""``dextele grasp``: simulate a grasp, benchmark policies, collect force data, fit the force models."""

from __future__ import annotations

import logging
import shlex
import sys
import time

import click

from dextele.cli import echo_json, robot_path_option
from dextele.errors import InputError
from dextele.progress import quiet_option


@click.group("grasp")
def grasp_group() -> None:
    """Adaptive grasping in simulation: sim, bench, collect, fit."""


def _objects_option(func):
    return click.option("--catalog", "catalog_path", type=click.Path(dir_okay=False),
                        help="Object catalog YAML (default: the built-in one).")(func)


def _model_option(func):
    return click.option("--model", "model_path", type=click.Path(dir_okay=False),
                        help="Force-model file from `grasp fit` (default: the hand's own, robot.yaml "
                             "hand_model.force_model).")(func)


def _hand_options(func):
    """``--robot``, ``--side`` and ``--robot-path``: whose hand grasps."""
    func = robot_path_option(func)
    func = click.option("--side", type=click.Choice(["right", "left"]), default="right", show_default=True,
                        help="Which of the robot's hands.")(func)
    return click.option("--robot", default=None,
                        help="Robot whose hand grasps: a name (dextele robots list) or a robot folder whose "
                             "robot.yaml declares a hand_model (default: registry.yaml's default robot).")(func)


@grasp_group.command("sim")
@click.option("--object", "object_name", required=True, help="Catalog object id or label, e.g. water-bottle.")
@click.option("--policy", "policy_name", default=None, help="Grasp policy (default: registry.yaml defaults).")
@click.option("--vlm", "vlm_name", default=None, help="VLM backend (default: registry.yaml / DEXTELE_VLM_BACKEND).")
@click.option("--seed", default=0, show_default=True, help="Randomisation seed of the trial.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), help="Write the finger force curves (PNG).")
@_objects_option
@_model_option
@_hand_options
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def sim_cmd(object_name, policy_name, vlm_name, seed, plot_path, catalog_path, model_path, robot, side, robot_paths,
            as_json) -> None:
    """Run one grasp trial and report target, force deviation, oscillation, slip and success."""
    from dextele.grasp.run import plot_forces, simulate_one

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    result, obj, policy = simulate_one(object_name, policy_name, vlm_name, seed, catalog_path, model_path,
                                       robot, side, robot_paths)
    summary = result.summary()
    if plot_path:
        plot_forces(result, policy.hand, obj.label, plot_path)
        summary["plot"] = str(plot_path)
    if as_json:
        echo_json(summary)
        return
    click.echo(f"{obj.label} with {policy.name} on {policy.hand.name}: target {result.target_g} g ({result.vlm_category}"
               f"{', FALLBACK' if result.vlm_fallback else ''}), contact at {result.contact_time_s} s")
    click.echo(f"  Dev {result.dev_pct:.1f} %  Osc {result.osc_pct:.1f} %  peak {result.peak_force_g:.0f} g "
               f"(damage {obj.damage_force_g:.0f} g)  slip {result.slip_mm:.1f} mm  lifted {result.lifted}")
    click.echo(f"  {'SUCCESS' if result.success else 'FAILED'} (secure {result.secure}, damaged {result.damaged}); "
               f"policy step p50 {summary['step_ms_p50'] or 0:.2f} ms")


@grasp_group.command("bench")
@click.option("--trials", default=10, show_default=True, help="Trials per object and policy.")
@click.option("--policies", default=None,
              help="Comma-separated policy names (default: every registered policy, third parties' included).")
@click.option("--objects", "object_names", default=None, help="Comma-separated object ids (default: all).")
@click.option("--vlm", "vlm_name", default=None, help="VLM backend.")
@click.option("--jobs", default=2, show_default=True,
              help="Worker processes, one (policy, object) per task; the tables are the same as with 1.")
@click.option("--ray", "ray_address", default=None, metavar="auto|HOST:PORT|local",
              help="Run the (policy, object) tasks on Ray instead (ray extra; docs/batch.md).")
@_objects_option
@_model_option
@_hand_options
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@quiet_option
def bench_cmd(trials, policies, object_names, vlm_name, jobs, ray_address, catalog_path, model_path, robot, side,
              robot_paths, as_json) -> None:
    """The paper's two tables for every policy, plus policy step latency p50/p95 and wall time."""
    from dextele.grasp.objects import load_catalog
    from dextele.grasp.run import bench_policies
    from dextele.plugins import get_registry

    catalog = load_catalog(catalog_path)
    objects = [catalog.id_of(n) for n in object_names.split(",")] if object_names else catalog.names()
    names = [p.strip() for p in policies.split(",") if p.strip()] if policies else \
        get_registry(robot_paths).names("grasp_policy")
    report = bench_policies(names, objects, trials, catalog_path, model_path, vlm_name, jobs, ray_address,
                            robot, side, robot_paths)
    if as_json:
        echo_json(report)
        return
    click.echo(f"hand: {report['hand']}")
    for p, rep in report["policies"].items():
        click.echo(f"\n{p}: mean success {rep['mean_success']:.2f}/{trials}, Dev {rep['mean_dev_pct']:.1f} %, "
                   f"Osc {rep['mean_osc_pct']:.1f} %, step p50 {rep['step_ms_p50'] or 0:.2f} ms "
                   f"p95 {rep['step_ms_p95'] or 0:.2f} ms")
        click.echo(f"  {'object':<15}{'VLM target g':>13}{'Dev %':>8}{'Osc %':>8}{'secure':>8}{'success':>9}{'crushed':>9}"
                   f"{'2ms>dmg':>9}")
        for oid, r in rep["objects"].items():
            tgt = f"{r['target_g']:.0f}" if r["target_g"] is not None else "-"
            click.echo(f"  {oid:<15}{tgt:>13}{r['dev_pct']:>8.1f}{r['osc_pct']:>8.1f}"
                       f"{r['secure']:>5}/{r['trials']:<2}{r['success']:>6}/{r['trials']:<2}{r['damaged']:>6}"
                       f"{r['spike_over_damage']:>9}")
    click.echo(f"\nwall time {report['wall_s']:.1f} s with {jobs} worker(s)")


@grasp_group.command("collect")
@click.option("--episodes", default=400, show_default=True, help="Randomised episodes.")
@click.option("--seed", default=0, show_default=True)
@_objects_option
@_hand_options
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output .npz.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def collect_cmd(episodes, seed, catalog_path, robot, side, robot_paths, output, as_json) -> None:
    """Log (theta1 commanded, theta2 measured, F measured) of a robot's hand from randomised episodes into an .npz."""
    from dextele.grasp.collect import collect_force_data
    from dextele.grasp.hand import grasp_hand
    from dextele.grasp.objects import load_catalog
    from dextele.io import atomic_savez

    if episodes < 2:
        raise InputError(f"--episodes: {episodes}; expected at least 2")
    start = time.perf_counter()
    hand = grasp_hand(robot, side, tuple(robot_paths))
    data = collect_force_data(load_catalog(catalog_path), episodes, seed=seed, hand=hand)
    atomic_savez(output, **data)
    info = {"output": str(output), "hand": hand.name, "samples": int(len(data["episode"])), "episodes": episodes,
            "seconds": time.perf_counter() - start}
    if as_json:
        echo_json(info)
    else:
        click.echo(f"wrote {info['samples']} samples of {hand.name} from {episodes} episodes to {output} in "
                   f"{info['seconds']:.1f} s")


@grasp_group.command("fit")
@click.argument("data_path", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output force-model file.")
@click.option("--trees", default=8, show_default=True, help="Trees per actuator forest.")
@click.option("--max-depth", default=10, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def fit_cmd(data_path, output, trees, max_depth, seed, as_json) -> None:
    """Fit the random forest (and the smooth model for mpc-casadi); report held-out R^2 per finger."""
    from dextele.grasp.forcemodel import ForceModelError, fit_force_models
    from dextele.io import read_npz

    data = read_npz(data_path, ForceModelError, "force data from `dextele grasp collect` (.npz)")
    command = "dextele grasp fit " + " ".join(shlex.quote(a) for a in sys.argv[3:]) if len(sys.argv) > 3 else ""
    models = fit_force_models(data, seed=seed, n_trees=trees, max_depth=max_depth, command=command)
    models.save(output)
    info = {"output": str(output), **models.meta}
    if as_json:
        echo_json(info)
        return
    click.echo(f"wrote {output}: {models.meta['n_train']} training / {models.meta['n_test']} held-out samples"
               f"{' of ' + models.meta['hand'] if models.meta['hand'] else ''}")
    click.echo("  held-out R^2 " + " ".join(f"{a:>12}" for a in models.meta["actuators"]))
    for kind in ("rf", "smooth"):
        click.echo(f"  {kind:<12} " + " ".join(f"{v:>12.3f}" for v in models.meta["r2"][kind]))


@grasp_group.command("scene")
@click.option("--robot", required=True, help="Robot name (dextele robots list) or robot folder whose robot.yaml declares a hand_model.")
@robot_path_option
@click.option("--policy", "policy_name", default=None, help="Grasp policy (default: registry.yaml defaults).")
@click.option("--objects", "object_names", default=None, help="Comma-separated object ids (default: all).")
@click.option("--hands", type=click.Choice(["both", "left", "right"]), default="both", show_default=True,
              help="Hands that grasp in each trial (each its own copy of the object, at once).")
@click.option("--trials", default=10, show_default=True, type=click.IntRange(min=1),
              help="Seeded trials per object.")
@click.option("--vlm", "vlm_name", default=None, help="VLM backend.")
@click.option("--jobs", default=2, show_default=True,
              help="Worker processes (objects in parallel; 1 = in this process).")
@_objects_option
@_model_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@quiet_option
def scene_cmd(robot, robot_paths, policy_name, object_names, hands, trials, vlm_name, jobs, catalog_path, model_path,
              as_json) -> None:
    """The scripted reach-grasp-lift-place session with the robot's own hands, seeded trials per object.

    Success per hand = held (the object rose with the hand and slipped less than 10 mm relative to it)
    and not damaged, as `grasp sim` judges; `placed` counts objects standing upright on their table after
    the release.
    """
    from dextele.grasp.objects import load_catalog
    from dextele.grasp.scripted import scene_bench

    catalog = load_catalog(catalog_path)
    objects = [catalog.id_of(n) for n in object_names.split(",")] if object_names else catalog.names()
    sides = ("left", "right") if hands == "both" else (hands,)
    report = scene_bench(robot, tuple(robot_paths), policy_name, objects, sides, trials, catalog_path=catalog_path,
                         model_path=model_path, vlm_name=vlm_name, jobs=jobs)
    if as_json:
        echo_json(report)
        return
    click.echo(f"{robot} with {report['policy']}: scripted reach-grasp-lift-place, {trials} trials per object")
    click.echo(f"  {'object':<15}" + "".join(f"{side + ' success':>15}{'placed':>8}" for side in sides))
    for oid, row in report["objects"].items():
        click.echo(f"  {oid:<15}" + "".join(f"{row[s]['success']:>12}/{trials:<2}{row[s]['placed']:>6}/{trials:<2}"
                                           for s in sides))
    click.echo(f"\nwall time {report['wall_s']:.1f} s with {jobs} worker(s)")
