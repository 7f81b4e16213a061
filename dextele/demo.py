"""``dextele demo``: the whole chain on bundled data, with every output written and named.

1. Human motion: the bundled synthetic clip (``dextele/data/sample_motion.npz``, made by
   ``dextele motion synth --seconds 5 --fps 30 --seed 11``), a motion file (``--motion``), or a video
   captured with MediaPipe (``--video``, the ``capture`` extra).
2. Retargeting onto the robot (default YuMi) with every registered method (SAG-GCN, ``ik``, ``nlo`` and any
   plugin's, the registry's default first), scored with the paper's metrics; one trajectory file per method.
3. A side-by-side video (robot | human skeleton) of the default method's trajectory (SAG-GCN).
4. One adaptive grasp in simulation (water bottle, the paper's policy) with its force plot.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import click

from dextele.capture.native_logs import verbose_option
from dextele.cli import echo_json, robot_path_option
from dextele.io import atomic_write_text
from dextele.progress import echo, printing, quiet_option, stages

SAMPLE_MOTION = Path(__file__).resolve().parent / "data" / "sample_motion.npz"


@click.command("demo")
@click.option("--robot", "robot_name", default="yumi", show_default=True, help="Robot name or folder.")
@robot_path_option
@click.option("--motion", "motion_path", type=click.Path(dir_okay=False), default=None,
              help="Human motion file (default: the bundled synthetic clip).")
@click.option("--video", type=click.Path(dir_okay=False), default=None,
              help="Capture the human motion from this video first (needs the capture extra).")
@click.option("-o", "--output", "--out", "out_dir", type=click.Path(file_okay=False), default="out/demo",
              show_default=True, help="Folder for the outputs.")
@click.option("--methods", default=None,
              help="Comma-separated methods (default: every registered one, registry.yaml's default first).")
@click.option("--render/--no-render", default=True, show_default=True, help="Write the side-by-side video.")
@click.option("--grasp/--no-grasp", default=True, show_default=True, help="Run the grasp simulation.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable summary.")
@quiet_option
@verbose_option
def demo_cmd(robot_name, robot_paths, motion_path, video, out_dir, methods, render, grasp, as_json) -> None:
    """Retarget the bundled clip onto YuMi with every method, print the metric table, render, grasp.

    Progress (on a terminal, on stderr): the demo's steps, and below them each method's frames and the
    video's frames; --quiet hides it.
    """
    method_list = [m for m in methods.split(",") if m] if methods else _registered_methods(robot_paths)
    steps = (["capture"] if video else []) + ["retarget"] + (["render"] if render else []) + \
        (["grasp"] if grasp else [])
    with stages(steps, "demo") as step:
        _demo(step, robot_name, robot_paths, motion_path, video, out_dir, method_list, render, grasp, as_json)


def _demo(step, robot_name, robot_paths, motion_path, video, out_dir, methods, render, grasp, as_json) -> None:
    """The body of :func:`demo_cmd`; ``step`` is its :class:`dextele.progress.Stages`."""
    import torch

    from dextele.motion import load_motion
    from dextele.plugins import default
    from dextele.retarget.runner import evaluate_methods, resolve_robot, table_lines

    torch.set_num_threads(1)
    out = Path(out_dir)
    outputs: dict[str, str] = {}
    say = (lambda *a, **k: None) if as_json else echo
    if video:
        step.start(f"capture {Path(video).name}")
        from dextele.capture.capture import run_capture

        motion_path = str(out / f"{Path(video).stem}_motion.npz")
        report = run_capture(video=video, output=motion_path)
        outputs["captured_motion"] = motion_path
        say(f"captured {video}: {report['counts']['frames']} frames -> {motion_path}")
    motion_path = motion_path or str(SAMPLE_MOTION)
    motion = load_motion(motion_path)
    robot = resolve_robot(robot_name, robot_paths)
    say(f"human motion: {motion_path} ({motion.T} frames, {motion.T / motion.fps:.1f} s at {motion.fps:g} fps)")

    trajectories = {}
    step.start("retarget " + ", ".join(methods))
    table = evaluate_methods(robot, [(Path(motion_path).stem, motion)], methods, trajectories=trajectories)
    trajectories = {method: clips[Path(motion_path).stem] for method, clips in trajectories.items()}
    for method, traj in trajectories.items():
        path = out / f"{robot.name}_{method}.npz"
        traj.save(path)
        outputs[f"trajectory_{method}"] = str(path)
    metrics_path = out / f"{robot.name}_metrics.json"
    atomic_write_text(metrics_path, json.dumps({"motion": motion_path, "robot": robot.name, "methods": table},
                                               indent=2))
    outputs["metric_table"] = str(metrics_path)
    say(f"\nretargeting onto {robot.name} (the paper's metrics; lower is better):")
    if not as_json:
        with printing():
            for line in table_lines(table):
                click.echo(line)

    first = default("retarget_method")
    video_method = first if first in trajectories else next(iter(trajectories))
    if render:
        from dextele.capture.render import render_video

        step.start("render")
        path = out / f"{robot.name}_{video_method}.mp4"
        report = render_video(trajectories[video_method], robot, path, motion=motion)
        outputs["video"] = str(path)
        say(f"\nvideo ({video_method} | human skeleton): {path}, {report['frames']} frames")

    grasp_summary = None
    if grasp:
        step.start("grasp")
        grasp_summary = _grasp(out, outputs)
        say(f"\ngrasp: {grasp_summary['object']} with {grasp_summary['policy']}: target "
            f"{grasp_summary['target_g']:.0f} g from the '{grasp_summary['vlm']}' backend; Dev "
            f"{grasp_summary['dev_pct']:.1f} %, Osc {grasp_summary['osc_pct']:.1f} %, "
            f"{'held' if grasp_summary['success'] else 'FAILED'}; plot: {outputs['grasp_plot']}")

    if as_json:
        echo_json({"motion": motion_path, "robot": robot.name, "metrics": table, "grasp": grasp_summary,
                   "outputs": outputs})
        return
    echo("\nwrote:")
    for what, path in outputs.items():
        echo(f"  {what:<22} {path}")


def _registered_methods(robot_paths) -> list[str]:
    """Every registered retargeting method, ``defaults.retarget_method`` of registry.yaml first."""
    from dextele.plugins import default, get_registry

    names = get_registry(robot_paths).names("retarget_method")
    first = default("retarget_method")
    return ([first] if first in names else []) + [n for n in names if n != first]


def _grasp(out: Path, outputs: dict) -> dict:
    """One water-bottle trial with the default policy and VLM backend; writes the force plot."""
    from dextele.grasp.run import plot_forces, simulate_one

    logging.getLogger("dextele").setLevel(logging.ERROR)
    start = time.perf_counter()
    result, obj, policy = simulate_one("water-bottle")
    path = out / "grasp_water-bottle.png"
    plot_forces(result, policy.hand, obj.label, path)
    outputs["grasp_plot"] = str(path)
    return {"object": obj.label, "policy": policy.name, "vlm": result.vlm_backend, "target_g": result.target_g,
            "dev_pct": result.dev_pct, "osc_pct": result.osc_pct, "success": bool(result.success),
            "seconds": time.perf_counter() - start}
