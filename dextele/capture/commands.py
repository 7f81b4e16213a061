"""``dextele capture`` (video/camera -> motion v1) and ``dextele teleop`` (the live loop)."""

from __future__ import annotations

import click

from dextele.capture.native_logs import verbose_option
from dextele.cli import echo_json, no_limit_option, robot_path_option
from dextele.errors import InputError
from dextele.progress import quiet_option


class CaptureOptionError(InputError):
    """Capture/teleop options that contradict each other or are missing."""


def _filter_options(func):
    func = click.option("--beta", type=click.FloatRange(min=0), default=40.0, show_default=True,
                        help="One-Euro speed coefficient [Hz per m/s]; higher = less lag in fast motion.")(func)
    func = click.option("--min-cutoff", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
                        help="One-Euro cutoff at rest [Hz]; lower = smoother when still.")(func)
    func = click.option("--no-filter", is_flag=True, help="No temporal filtering of the landmarks.")(func)
    return func


def _pipeline_options(func):
    func = click.option("--queue-size", type=click.IntRange(min=1), default=2, show_default=True,
                        help="Capacity of each queue between pipelined stages; for a live input also the most "
                             "frames in flight.")(func)
    func = click.option("--sequential", is_flag=True,
                        help="Run the stages one after another in one thread (the baseline) instead of pipelined.")(func)
    func = click.option("--max-frames", type=click.IntRange(min=1), default=None, help="Stop after N frames.")(func)
    func = click.option("--split-mediapipe", is_flag=True,
                        help="MediaPipe Pose and Hands as two pipelined stages (default: one stage; "
                             "--capture-quality full only).")(func)
    func = click.option("--capture-quality", type=click.Choice(["fast", "full"]), default=None,
                        help="MediaPipe settings: fast (hands on crops around each hand, pose and hands in two processes) "
                             "or full (full models on the whole image). Default: fast for a live input "
                             "(--camera, --video --realtime), full otherwise.")(func)
    return func


def _check_quality(command: str, capture_quality, split_mediapipe) -> None:
    if split_mediapipe and capture_quality == "fast":
        raise CaptureOptionError(f"{command}: --split-mediapipe splits the in-process MediaPipe stages; "
                                 "it needs --capture-quality full")


def _print_timings(summary: dict) -> None:
    click.echo(f"{summary['frames']} frames in {summary['wall_s']:.2f} s: {summary['fps']:.1f} frames/s "
               f"({'pipelined' if summary['pipelined'] else 'sequential'}; bottleneck: {summary['bottleneck']})")
    if summary.get("live"):
        click.echo(f"  live input: {summary['captured']} frames captured, {summary['frames']} processed, "
                   f"{summary['dropped_stale']} dropped as stale (the loop takes the newest frame)")
    for name, s in summary["stages_ms"].items():
        click.echo(f"  {name:<10} p50 {s['p50']:8.2f} ms  p95 {s['p95']:8.2f} ms  mean {s['mean']:8.2f} ms")
    lat = summary["latency_ms"]
    click.echo(f"  {'latency':<10} p50 {lat['p50']:8.2f} ms  p95 {lat['p95']:8.2f} ms  (frame captured -> output)")


@click.command("capture")
@click.argument("video", required=False, type=click.Path(dir_okay=False))
@click.option("--camera", type=click.IntRange(min=0), default=None, help="Capture from camera N (/dev/videoN).")
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="Motion v1 .npz to write.")
@click.option("--landmarks-out", type=click.Path(dir_okay=False), default=None,
              help="Also write the raw MediaPipe landmark arrays (filtered unless --no-filter).")
@_filter_options
@_pipeline_options
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output (counts and per-stage timings).")
@quiet_option
@verbose_option
def capture_cmd(video, camera, output, landmarks_out, no_filter, min_cutoff, beta, capture_quality, split_mediapipe,
                max_frames, sequential, queue_size, as_json) -> None:
    """Capture human arm + hand motion from VIDEO or --camera N into a DexTele motion v1 file.

    MediaPipe Pose + Hands (the 'capture' extra), One-Euro filtering, hands assigned to the subject's
    left/right by the pose wrists, missing frames kept explicit (NaN) in the motion file.
    """
    from dextele.capture.capture import run_capture

    if (video is None) == (camera is None):
        raise CaptureOptionError("capture: give exactly one input: a VIDEO file or --camera N")
    _check_quality("capture", capture_quality, split_mediapipe)
    report = run_capture(video=video, camera=camera, output=output, landmarks_out=landmarks_out,
                         filter_params=None if no_filter else {"min_cutoff": min_cutoff, "beta": beta},
                         max_frames=max_frames, pipelined=not sequential, queue_size=queue_size,
                         split_mediapipe=split_mediapipe, capture_quality=capture_quality)
    if as_json:
        echo_json(report)
        return
    counts = report["counts"]
    click.echo(f"{report['input']}: {counts['frames']} frames; arms in {counts['arms']}, left hand in "
               f"{counts['left_hand']}, right hand in {counts['right_hand']}")
    _print_timings(report["timings"])
    click.echo(f"wrote {output}" + (f" and {landmarks_out}" if landmarks_out else ""))


@click.command("teleop")
@click.option("--video", type=click.Path(dir_okay=False), default=None, help="Input: a video file (capture extra).")
@click.option("--camera", type=click.IntRange(min=0), default=None, help="Input: camera N (capture extra).")
@click.option("--motion", "motion_path", type=click.Path(dir_okay=False), default=None,
              help="Input: a motion v1 file replayed frame by frame as if live (no MediaPipe needed).")
@click.option("--scripted", is_flag=True,
              help="Input: the scripted reach-grasp-lift-place session (no camera; each hand reaches its object).")
@click.option("--robot", required=True, help="Robot name (dextele robots list) or robot folder.")
@robot_path_option
@click.option("--method", default=None, help="Retargeting method (default: registry default, falling back to ik).")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Checkpoint for the method.")
@click.option("--lookahead", type=click.IntRange(min=0), default=0, show_default=True, metavar="FRAMES",
              help="Each command of a method that looks ahead (sag-gcn) waits for this many frames after its own: "
                   "closer to the offline quality, latency + FRAMES/fps (docs/retargeting.md, 'Streaming with "
                   "a lookahead').")
@click.option("--grasp-policy", default=None, help="Grasp policy for the hands (dextele plugins); adds an object.")
@click.option("--vlm", default=None, help="VLM backend asked for the target force at first contact.")
@click.option("--object", "object_name", default=None,
              help="Object of the grasp catalog placed in front of each grasping hand (with a policy).")
@click.option("--hands", type=click.Choice(["both", "left", "right"]), default="both", show_default=True,
              help="Which hands grasp (each gets a table and the object; with a policy).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="With --scripted: draws the operator's grasp posture of each hand.")
@click.option("--no-sim", is_flag=True, help="No MuJoCo simulation (capture -> robot command only).")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None, help="Session trajectory .npz.")
@click.option("--video-out", type=click.Path(dir_okay=False), default=None, help="Video of the simulated robot.")
@click.option("--record", "record_dir", type=click.Path(file_okay=False), default=None,
              help="Append the session as an episode of the LeRobot dataset in this folder (record extra).")
@click.option("--task", default=None, help="Task text of the recorded episode (default: 'teleoperation').")
@click.option("--realtime", is_flag=True,
              help="Play --motion/--video at its own frame rate, like a camera: the loop takes the newest frame "
                   "and drops (counts) the ones it cannot keep up with.")
@click.option("--loops", type=click.IntRange(min=1), default=1, show_default=True,
              help="Play --motion/--video this many times.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="torch CPU threads (one frame at a time gains nothing from more; the capture needs the cores).")
@_filter_options
@_pipeline_options
@no_limit_option
@click.option("--view", is_flag=True,
              help="Show the loop live in the browser viewer (view extra); afterwards the session stays there on a "
                   "timeline until Ctrl-C.")
@click.option("--view-port", type=click.IntRange(1, 65535), default=8080, show_default=True,
              help="Port of the viewer (127.0.0.1).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output (per-stage breakdown).")
@quiet_option
@verbose_option
def teleop_cmd(video, camera, motion_path, scripted, robot, robot_paths, method, checkpoint, lookahead, grasp_policy,
               vlm, object_name, hands, seed, no_sim, output, video_out, record_dir, task, realtime, loops, threads,
               no_filter, min_cutoff, beta, capture_quality, split_mediapipe, max_frames, sequential, queue_size,
               no_limit, view, view_port, as_json) -> None:
    """Run the live loop: capture -> streaming retarget -> grasp policy -> simulated robot.

    Prints per-stage latency and overall frames/s; records the session (-o) and optionally a video.
    """
    from dextele.capture.teleop import run_teleop

    inputs = [x for x in (video, camera, motion_path, scripted or None) if x is not None]
    if len(inputs) != 1:
        raise CaptureOptionError("teleop: give exactly one input: --video FILE, --camera N, --motion FILE or --scripted")
    if (vlm or object_name) and not grasp_policy:
        raise CaptureOptionError("teleop: --vlm and --object need --grasp-policy NAME")
    if video_out and no_sim:
        raise CaptureOptionError("teleop: --video-out renders the simulation; drop --no-sim")
    if (motion_path is not None or scripted) and capture_quality:
        raise CaptureOptionError("teleop: --capture-quality sets MediaPipe for --video/--camera; "
                                 f"{'--motion' if motion_path is not None else '--scripted'} has none")
    _check_quality("teleop", capture_quality, split_mediapipe)
    import torch

    # A streaming method runs at batch 1, where torch's intra-op threads only spin against the MediaPipe
    # workers for the same cores (2026-12-24, sag-gcn on a live 30 fps video: 27-49 of 348 frames dropped
    # with two threads, 16-20 with one; docs/capture-and-teleop.md).
    torch.set_num_threads(threads)
    # numpy's BLAS too (a lookahead's window solve is small matrix algebra): with its default two threads
    # the retarget stage took 20-23 ms p50 in the loop instead of 14 (sag-gcn --lookahead 3, 2026-12-25)
    from threadpoolctl import threadpool_limits

    threadpool_limits(threads, user_api="blas")  # for the process (threadpoolctl restores it only when asked)
    viewer = None
    if view:
        from dextele.robot import load_robot
        from dextele.viewer import Viewer

        viewer = Viewer(load_robot(robot, robot_paths), port=view_port, title="DexTele · teleop")
        click.echo(f"viewer: {viewer.url}", err=as_json)
    report = run_teleop(
        video=video, camera=camera, motion_path=motion_path, robot=robot, robot_paths=robot_paths, method=method,
        checkpoint=checkpoint, grasp_policy=grasp_policy, vlm=vlm, object_name=object_name, sim=not no_sim,
        output=output, video_out=video_out, realtime=realtime, loops=loops,
        filter_params=None if no_filter else {"min_cutoff": min_cutoff, "beta": beta},
        max_frames=max_frames, pipelined=not sequential, queue_size=queue_size, split_mediapipe=split_mediapipe,
        limit=not no_limit, viewer=viewer, capture_quality=capture_quality, scripted=scripted,
        hands=("left", "right") if hands == "both" else (hands,), seed=seed, record=record_dir, task=task,
        lookahead=lookahead)
    if viewer is not None:  # once the report is printed, serve the session until Ctrl-C
        click.get_current_context().call_on_close(lambda: _serve_until_interrupted(viewer))
    if as_json:
        echo_json(report)
        return
    click.echo(f"{report['input']} -> {report['robot']} ({report['method']}"
               + (f", grasp {report['grasp_policy']}" if report.get("grasp_policy") else "") + ")")
    _print_timings(report["timings"])
    if report.get("grasp"):
        for line in grasp_lines(report["grasp"]):
            click.echo(line)
    if report.get("metrics"):
        for line in metric_lines(report["metrics"]):
            click.echo(line)
    for path in (output, video_out):
        if path:
            click.echo(f"wrote {path}")
    if report.get("record"):
        rec = report["record"]
        click.echo(f"recorded episode {rec['episode_index']} ({rec['frames']} frames) into {rec['root']}: "
                   f"{rec['total_episodes']} episodes, {rec['total_frames']} frames")


def _serve_until_interrupted(viewer) -> None:
    """Keep the viewer (now holding the session on its timeline) open until Ctrl-C or SIGTERM."""
    from dextele.viewer import serve_until_interrupted

    click.echo(f"viewer: the session is on the timeline at {viewer.url}; Ctrl-C to stop", err=True)
    serve_until_interrupted(viewer.close)


METRIC_ROWS = (("mpjpe", "MPJPE", "m"), ("quat", "Quat", "rad"), ("ve", "VE", "m/s"), ("ae", "AE", "m/s^2"))


def metric_lines(metrics: dict) -> list[str]:
    """The session's metrics as a table: the paper's four, then each finger's joint error [rad]."""
    rows = [(label, metrics[key], unit) for key, label, unit in METRIC_ROWS if key in metrics]
    rows += [(f"{finger} finger", value, "rad") for finger, value in metrics.get("finger", {}).items()]
    title = "metrics (commands vs the human motion" + (f", {metrics['frames']} frames)" if "frames" in metrics else ")")
    return [title, f"  {'metric':<14}{'value':>10}  unit"] + [f"  {name:<14}{value:>10.4f}  {unit}"
                                                                 for name, value, unit in rows]


def grasp_lines(grasp: dict) -> list[str]:
    """The grasp's outcome per hand: the target force at first contact and the verdict with its numbers."""
    from dextele.grasp.hand_control import LIFT_MIN_M

    lines = [f"grasp: {grasp['object']} with {grasp['policy']}"]
    for side, v in grasp.get("hands", {}).items():
        if not v.get("engaged"):
            lines.append(f"  {side} hand: no contact (the hand never touched its object; nothing to lift)")
            continue
        lines.append(f"  {side} hand: first contact at frame {v['first_contact_frame']}, target {v['target_force_g']:.0f} g "
                     f"(VLM: {v['vlm_category']}{', fallback' if v.get('vlm_fallback') else ''})")
        if v["lift_m"] < LIFT_MIN_M:
            lift = f"not lifted (hand rose {v['lift_m'] * 1000:.0f} mm)"
        else:
            rose = "rose with the hand" if v["lifted"] else "did not rise with the hand"
            slip = "<" if v["slip_mm"] < v["slip_limit_mm"] else ">="
            lift = (f"lifted {v['lift_m'] * 1000:.0f} mm, object {rose}, slip {v['slip_mm']:.1f} mm {slip} "
                    f"{v['slip_limit_mm']:.0f} mm")
        crush = ">" if v["damaged"] else "<="
        placed = {None: "", True: "; placed back upright", False: "; not placed upright"}[v.get("placed")]
        lines.append(f"    verdict: {v['verdict'].upper()} ({lift}; peak finger force {v['peak_true_force_g']:.0f} g "
                     f"{crush} damage {v['damage_force_g']:.0f} g{placed})")
    return lines
