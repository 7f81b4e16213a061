"""Live capture -> command at the video's own rate: frames/s and latency against landmark agreement.

``python bench/live_capture.py VIDEO [VIDEO ...] [--settings full,fast,...] [--repeats 2] [--seconds 10]
[--max-frames N]``

For each video, first the reference: every frame through MediaPipe at full quality (``full``: full models,
whole image at full resolution, one process), not paced. Then each setting plays the video at its own
frame rate as a camera would give it (looped to at least ``--seconds``), through the loop of
``dextele teleop --video V --realtime --no-sim --robot yumi --method ik`` (newest frame wins; capture ->
assemble -> to_motion -> retarget; the command is the retargeter's output) and prints, per run:

* frames/s of commands, latency (frame's capture time stamp -> command) p50 / p95 [ms], frames captured
  and dropped as stale;
* the MediaPipe stage's time per frame, p50 [ms] (parallel: both workers, waited for together), and the
  CPU time per command of the whole loop (its process, all threads, plus the MediaPipe workers) [ms]: less
  sensitive to other jobs on the machine than the wall times; 2 cores give at most 2000 / that frames/s;
* agreement of the landmarks the loop used with the reference on the same video frame: hand world
  landmarks (21 points, hand-centred) mean / p95 distance [mm], hand image landmarks mean distance [px],
  pose wrist world landmarks mean distance [mm]; hands found where the reference found one (recall) and
  where it did not (extra), both per frame and side.

Then a summary per setting: medians over the repeats and frames/s as a ratio to ``full`` in the same run.
The machine's load average is printed before and after (``os.getloadavg``).
"""

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

from dextele.capture.landmarks import SIDES
from dextele.capture.mediapipe_stages import QUALITIES, AssembleStage, CaptureSettings, FrameSource, mediapipe_stages
from dextele.capture.native_logs import native_log_filter
from dextele.capture.pipeline import FunctionStage, Pipeline
from dextele.capture.teleop import LandmarksToMotionStage, RetargetStage, make_retargeter
from dextele.motion.conditioning import OneEuroParams
from dextele.robot import load_robot

SETTINGS = {
    **QUALITIES,
    "full-parallel": CaptureSettings(parallel=True),
    "lite-hands": CaptureSettings(hand_complexity=0, parallel=True),
    "lite-640": CaptureSettings(hand_complexity=0, max_side=640, parallel=True),
    "roi": CaptureSettings(hand_roi=True, parallel=True),
    "lite-roi-640": CaptureSettings(hand_complexity=0, max_side=640, hand_roi=True, parallel=True),
    "roi-pose2": CaptureSettings(hand_roi=True, parallel=True, pose_every=2),
    "roi-lite-pose": CaptureSettings(hand_roi=True, parallel=True, pose_complexity=0),
    "roi-lite-pose-hands": CaptureSettings(hand_roi=True, parallel=True, pose_complexity=0, hand_complexity=0),
}
WRISTS = (15, 16)


def reference(video: str, max_frames) -> list:
    """Every frame's :class:`LandmarkFrame` at full quality, not paced."""
    source = FrameSource(video=video, max_frames=max_frames)
    frames = []
    stages = [*mediapipe_stages(settings=QUALITIES["full"]), AssembleStage(source.image_wh, None)]
    Pipeline(stages, pipelined=True).run(source, sink=lambda p: frames.append(p.data["landmarks"]))
    return frames


def live_run(video: str, settings: CaptureSettings, loops: int, robot, max_frames,
             queue_size: int = 2) -> tuple[dict, list]:
    """One paced run: the summary of :meth:`RunResult.summary` (plus ``cpu_ms``: CPU time per command of
    the loop's process and the MediaPipe workers [ms]) and the ``(video frame, LandmarkFrame)`` used."""
    source = FrameSource(video=video, realtime=True, loops=loops, max_frames=max_frames)
    used = []
    retargeter, _ = make_retargeter(robot, "ik", limit=True, start=robot.neutral)
    stages = [*mediapipe_stages(settings=settings), AssembleStage(source.image_wh, None),
              FunctionStage("tap", lambda data: used.append(data["landmarks"])),
              LandmarksToMotionStage(source.fps, source.image_wh, source.name, one_euro=OneEuroParams()),
              RetargetStage(retargeter, len(robot.descriptor.actuated_joints))]
    indices = []
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    result = Pipeline(stages, queue_size=queue_size, pipelined=True, live=True).run(
        source, sink=lambda p: indices.append(p.index), source_name="read")
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = cpu1.ru_utime - cpu0.ru_utime + cpu1.ru_stime - cpu0.ru_stime
    workers = getattr(stages[0], "worker_cpu_ms", {})
    cpu_ms = (cpu_s * 1e3 + sum(sum(v) for v in workers.values())) / max(1, result.frames)
    return {**result.summary(), "cpu_ms": cpu_ms}, list(zip(indices, used))


def agreement(used: list, ref: list, image_wh) -> dict:
    """Landmark agreement of ``used`` ``[(frame index, LandmarkFrame)]`` with the reference frames."""
    scale = np.array(image_wh, dtype=float)
    world, image_px, wrist = [], [], []
    both = only_ref = only_used = 0
    for index, got in used:
        want = ref[index % len(ref)]
        for side in SIDES:
            g, w = got.has_hand(side), want.has_hand(side)
            both += g and w
            only_ref += w and not g
            only_used += g and not w
            if g and w:
                world += list(np.linalg.norm(got.hand_world[side] - want.hand_world[side], axis=1) * 1e3)
                image_px += list(np.linalg.norm((got.hand_image[side][:, :2] - want.hand_image[side][:, :2]) * scale,
                                                axis=1))
        for k in WRISTS:
            d = np.linalg.norm(got.pose_world[k] - want.pose_world[k]) * 1e3
            if np.isfinite(d) and np.nan_to_num(want.pose_visibility[k]) > 0.5:
                wrist.append(d)
    mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
    return {"hand_world_mm": mean(world), "hand_world_p95_mm": float(np.percentile(world, 95)) if world else np.nan,
            "hand_image_px": mean(image_px), "wrist_mm": mean(wrist),
            "recall": both / max(1, both + only_ref), "extra": only_used / max(1, both + only_used)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("videos", nargs="+")
    parser.add_argument("--settings", default="full,fast", help=f"comma-separated, of: {', '.join(SETTINGS)}")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0, help="loop a shorter video to at least this [s]")
    parser.add_argument("--max-frames", type=int, default=None, help="use the first N frames of each video")
    parser.add_argument("--queue-size", type=int, default=2, help="the most frames in flight (teleop --queue-size)")
    args = parser.parse_args()
    names = args.settings.split(",")
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        sys.exit(f"--settings: unknown {unknown}; available: {', '.join(SETTINGS)}")
    robot = load_robot("yumi")
    print(f"load average at start: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    header = (f"{'video':<28}{'setting':<14}{'fps':>6}{'lat p50':>9}{'lat p95':>9}{'capt':>6}{'drop':>6}"
              f"{'mp ms':>7}{'cpu ms':>7}{'hand mm':>9}{'p95 mm':>8}{'hand px':>9}{'wrist mm':>9}{'recall':>8}{'extra':>7}{'load':>6}")
    rows = []
    with native_log_filter():
        for video in args.videos:
            t = time.perf_counter()
            ref = reference(video, args.max_frames)
            print(f"{Path(video).name}: reference, {len(ref)} frames in {time.perf_counter() - t:.1f} s")
            probe = FrameSource(video=video)
            loops = max(1, int(np.ceil(args.seconds * probe.fps / len(ref))))
            played = min(len(ref) * loops, int(np.ceil(args.seconds * probe.fps)))
            print(header)
            for repeat in range(args.repeats):
                for name in names:
                    summary, used = live_run(video, SETTINGS[name], loops, robot, played, args.queue_size)
                    agree = agreement(used, ref, probe.image_wh)
                    row = {"video": Path(video).name, "setting": name, "repeat": repeat, **agree,
                           "fps": summary["fps"], "p50": summary["latency_ms"]["p50"],
                           "p95": summary["latency_ms"]["p95"], "captured": summary["captured"],
                           "stale": summary["dropped_stale"], "load": os.getloadavg()[0],
                           "mp_ms": summary["stages_ms"]["mediapipe"]["p50"], "cpu_ms": summary["cpu_ms"]}
                    rows.append(row)
                    print(f"{row['video'][:27]:<28}{name:<14}{row['fps']:6.1f}{row['p50']:9.1f}{row['p95']:9.1f}"
                          f"{row['captured']:6d}{row['stale']:6d}{row['mp_ms']:7.1f}{row['cpu_ms']:7.1f}"
                          f"{row['hand_world_mm']:9.1f}"
                          f"{row['hand_world_p95_mm']:8.1f}{row['hand_image_px']:9.1f}{row['wrist_mm']:9.1f}"
                          f"{row['recall']:8.2f}{row['extra']:7.2f}{row['load']:6.2f}", flush=True)
    print(f"\nmedians over {args.repeats} repeats (fps ratio: to 'full' of the same video and repeat)")
    print(f"{'video':<28}{'setting':<14}{'fps':>6}{'ratio':>7}{'lat p50':>9}{'lat p95':>9}{'drop %':>7}"
          f"{'mp ms':>7}{'cpu ms':>7}{'hand mm':>9}{'hand px':>9}{'wrist mm':>9}{'recall':>8}")
    for video in dict.fromkeys(r["video"] for r in rows):
        for name in names:
            mine = [r for r in rows if r["video"] == video and r["setting"] == name]
            ratios = [r["fps"] / b["fps"] for r in mine for b in rows
                      if b["video"] == video and b["setting"] == "full" and b["repeat"] == r["repeat"]]
            med = lambda key: float(np.median([r[key] for r in mine]))  # noqa: E731
            drop = float(np.median([100.0 * r["stale"] / max(1, r["captured"]) for r in mine]))
            ratio = float(np.median(ratios)) if ratios else float("nan")
            print(f"{video[:27]:<28}{name:<14}{med('fps'):6.1f}{ratio:7.2f}{med('p50'):9.1f}{med('p95'):9.1f}"
                  f"{drop:7.1f}{med('mp_ms'):7.1f}{med('cpu_ms'):7.1f}{med('hand_world_mm'):9.1f}{med('hand_image_px'):9.1f}{med('wrist_mm'):9.1f}"
                  f"{med('recall'):8.2f}")
    print(f"load average at end: {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()
