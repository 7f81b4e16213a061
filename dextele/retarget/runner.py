"""Running a retargeter over a clip and scoring the result: the library side of ``retarget``, ``eval`` and
``batch`` (the commands only parse options and print)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dextele.errors import InputError, MotionError
from dextele.progress import advance


def load_clips(paths, condition: bool = True, axes: str | None = None) -> list[tuple[str, object]]:
    """``(name, Motion)`` for every clip in the files: DexTele motion v1 ``.npz``, or any layout that
    :func:`dextele.motion.readers.read_any` reads (Sign HDF5, MediaPipe landmarks, BVH, hand pickles, a
    plugin's format); a motion v1 clip input-conditioned (:func:`dextele.motion.conditioning.condition_motion`)
    unless ``condition`` is False (the other readers condition what they convert). ``axes``: the ``--axes``
    source axes for the other layouts (a motion v1 file is already in DexTele's frame and refuses them)."""
    from dextele.io import npz_keys
    from dextele.motion import load_motion
    from dextele.motion.conditioning import condition_motion
    from dextele.motion.readers import read_any

    clips = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise MotionError(f"{p}: no such file; expected a motion file (.npz, .h5, .bvh, .pkl)")
        if p.suffix.lower() == ".npz" and "left_arm_pos" in npz_keys(p, MotionError, "a motion .npz"):
            if axes is not None:
                raise MotionError(f"{p}: --axes {axes}: a DexTele motion v1 file is already in DexTele's frame; "
                                  f"expected no --axes for it")
            motion = load_motion(p)
            clips.append((p.stem, condition_motion(motion) if condition else motion))  # no-op if conditioned
        else:
            clips.extend(read_any(p, axes=axes).items())
    return clips


def run_method(rt, motion, stream: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """``(q, unlimited)``: a retargeter's output for a clip, offline or frame by frame, and the method's own
    output before the motion limiter (None when ``rt`` is not limited)."""
    from dextele.retarget.base import lag_of
    from dextele.retarget.limiter import LimitedRetargeter

    if stream:  # each clip a new session: the method's and the limiter's state forgotten
        getattr(rt, "restart", rt.reset)()
        q, raw = [], []
        for t in range(motion.T):
            q.append(rt.step(motion.frame(t)))
            raw.append(getattr(rt, "last_unlimited", None))
            advance()
        lag = lag_of(rt)
        if lag:  # a method that looks ahead: step t gave frame t - lag's command; the last ones come at the end
            q = q[lag:] + list(rt.flush())
            raw = raw[lag:] + list(getattr(rt, "last_unlimited", None) if isinstance(rt, LimitedRetargeter) else [])
        q = np.stack(q)
        raw = np.stack(raw) if isinstance(rt, LimitedRetargeter) else None
    else:
        q = rt.retarget(motion)
        raw = rt.last_unlimited if isinstance(rt, LimitedRetargeter) else None
    return np.asarray(q, dtype=float), raw


def trajectory_metrics(motion, robot, q: np.ndarray, raw: np.ndarray | None, targets=None) -> dict:
    """What ``retarget`` embeds in a trajectory file: the paper's metrics of the commands ``q``
    (:func:`dextele.metrics.evaluate`) and, under ``safety``, the motion-limiter columns
    (:func:`dextele.retarget.limiter.safety_report`; ``raw``: the method's output before the limiter, or None).

    Args:
        motion: The human clip.
        robot: The robot.
        q: [T, N] commands.
        raw: [T, N] method output before the limiter, or None (limiter off).
        targets: ``map_to_robot(motion, kin)`` when already computed.
    """
    from dextele.metrics import evaluate
    from dextele.retarget.limiter import MotionLimits, safety_report
    from dextele.robot.kinematics import kinematics_of

    metrics = evaluate(motion, kinematics_of(robot), q, targets)
    metrics["safety"] = safety_report(q, raw, MotionLimits.from_robot(robot), motion.fps)
    return metrics


# --------------------------------------------------------------------------------------------------
# per-clip rows and their aggregate, each clip weighed by what it measured (eval, eval --manifest, batch)
# --------------------------------------------------------------------------------------------------
FINGER_COLUMNS = ("thumb", "index", "middle", "ring", "pinky")
SAFETY_COUNTS = ("steps", "raw_velocity_violations", "raw_acceleration_violations", "velocity_violations",
                 "acceleration_violations")


def flat_metrics(metrics: dict, extra: dict | None = None) -> dict:
    """The columns of one clip's :func:`trajectory_metrics` that a table averages over clips: MPJPE, Quat, VE,
    AE, one per finger (``extra`` columns next), then the limiter's lag and the commands' jerk."""
    sf = metrics["safety"]
    return ({k: metrics[k] for k in ("mpjpe", "quat", "ve", "ae")} | dict(metrics["finger"]) | (extra or {})
            | {"lag_frames": sf["lag_frames"], "jerk": sf["jerk"]})


def column_weights(metrics: dict, frames: int) -> dict:
    """What each of :func:`flat_metrics`' columns of one clip weighs in a mean over clips: the number of
    samples its mean is over (``metrics["counts"]`` of :func:`dextele.metrics.evaluate`; the ``_unlimited``
    and ``_clean`` variants of a metric as the metric), ``frames`` for the limiter's lag and jerk and for
    metrics written without counts (a manifest of an earlier version). A clip whose arms are seen in 16 of
    its 621 frames then weighs 16 in MPJPE, not 621."""
    counts = metrics.get("counts") or {}
    out = {k: counts[k] for k in ("mpjpe", "quat", "ve", "ae") if k in counts}
    out |= dict(counts.get("finger") or {})
    return {"*": frames} | out


def aggregate_rows(items: list[tuple[dict, dict, int | dict]], limit: bool = True) -> dict:
    """One table row from per-clip ``(flat columns, safety report, weights)``: each column's mean over the
    clips weighted by what it measured in each (``weights``: :func:`column_weights`, or the clip's frames for
    every column; NaN and None skipped), ``finger_mean``, the summed violation counts, ``binds_pct`` over all
    joint steps and the largest jumps."""
    sums, weights = {}, {}
    safety = {k: 0 for k in SAFETY_COUNTS} | {"binds": 0.0, "raw_max_jump": 0.0, "max_jump": 0.0}
    for flat, sf, clip_weights in items:
        if not isinstance(clip_weights, dict):
            clip_weights = {"*": clip_weights}
        for k, v in flat.items():
            w = clip_weights.get(k, clip_weights.get(k.split("_")[0], clip_weights["*"]))
            if v is not None and np.isfinite(v) and w > 0:
                sums[k] = sums.get(k, 0.0) + v * w
                weights[k] = weights.get(k, 0) + w
        for k in SAFETY_COUNTS:
            safety[k] += sf[k]
        safety["binds"] += sf["binds_pct"] / 100.0 * sf["steps"]
        safety["raw_max_jump"] = max(safety["raw_max_jump"], sf["raw_max_jump"])
        safety["max_jump"] = max(safety["max_jump"], sf["max_jump"])
    row = {k: sums[k] / weights[k] for k in sums}
    fingers = [row[f] for f in FINGER_COLUMNS if f in row]
    row["finger_mean"] = float(np.mean(fingers)) if fingers else float("nan")
    row |= {k: safety[k] for k in SAFETY_COUNTS}
    row["binds_pct"] = 100.0 * safety.pop("binds") / max(1, safety["steps"])
    row |= {"raw_max_jump": safety["raw_max_jump"], "max_jump": safety["max_jump"], "limited": limit}
    return row


def eval_clip(key: str, name: str, motion, clean_motion, streaming: bool, keep: bool) -> dict:
    """One (method, clip) of :func:`evaluate_methods`, in a worker that loaded setup ``key``
    (:func:`dextele.batch.context.init_worker`): ``{"flat", "safety", "frames", "seconds", "trajectory"}``."""
    import time

    from dextele.batch.context import loaded
    from dextele.metrics import evaluate
    from dextele.motion.mapping import map_to_robot
    from dextele.progress import progress_bar
    from dextele.robot.kinematics import kinematics_of
    from dextele.trajectory import Trajectory

    robot, rt = loaded(key)
    kin = kinematics_of(robot)
    target = map_to_robot(motion, kin)
    start = time.perf_counter()
    with progress_bar(motion.T, f"eval {rt.name or key} {name}"):
        q, raw = run_method(rt, motion, stream=streaming)
    seconds = time.perf_counter() - start
    m = trajectory_metrics(motion, robot, q, raw, target)
    m_raw = evaluate(motion, kin, raw, target) if raw is not None else m
    extra = {"mpjpe_unlimited": m_raw["mpjpe"], "quat_unlimited": m_raw["quat"]}
    if clean_motion is not None:
        clean_target = map_to_robot(clean_motion, kin)
        m_clean = evaluate(clean_motion, kin, q, clean_target)
        extra |= {"ve_clean": m_clean["ve"], "ae_clean": m_clean["ae"], "mpjpe_clean": m_clean["mpjpe"],
                  "quat_clean": m_clean["quat"]}
        if raw is not None:
            m_clean_raw = evaluate(clean_motion, kin, raw, clean_target)
            extra |= {"mpjpe_clean_unlimited": m_clean_raw["mpjpe"], "quat_clean_unlimited": m_clean_raw["quat"]}
    flat = flat_metrics(m, extra)
    traj = None
    if keep:
        traj = Trajectory(robot=robot.name, method=rt.name, fps=float(motion.fps),
                          joint_names=robot.descriptor.actuated_joints, q=q, metrics=m)
    return {"flat": flat, "safety": m["safety"], "frames": motion.T, "weights": column_weights(m, motion.T),
            "seconds": seconds, "trajectory": traj}


def evaluate_methods(robot, clips, methods, checkpoint=None, trajectories: dict | None = None, limit: bool = True,
                     clean: dict | None = None, streaming: bool = False, jobs: int = 1,
                     ray_address: str | None = None, threads: int = 1, options: dict | None = None) -> dict:
    """Mean metrics per method over clips ``[(name, Motion)]`` (each clip weighed by the samples it measured,
    :func:`column_weights`), with the motion-safety columns.

    Every (method, clip) is an independent task (each clip starts the method afresh), so ``jobs`` worker
    processes (or a Ray cluster, ``ray_address``) give the same table as one, timings aside.

    Args:
        robot: The robot.
        clips: ``[(name, Motion)]``.
        methods: Method names.
        checkpoint: Checkpoint for the learned methods.
        trajectories: When given, filled with ``{method: {clip name: Trajectory}}`` (metrics embedded).
        limit: Follow every method with the motion limiter (``False``: research only).
        clean: ``{clip name: Motion}`` noise-free versions of the clips; adds ``ve_clean``, ``ae_clean``,
            ``mpjpe_clean``, ``quat_clean`` and (limited) ``*_clean_unlimited``: the metrics against the clean
            motion (against the noisy input VE/AE mostly measure its noise).
        streaming: Run each method frame by frame (``step()``, the path ``teleop`` takes) instead of offline.
        jobs: Worker processes (1: in this process).
        ray_address: Run the tasks on Ray instead (``auto``, ``HOST:PORT`` or ``local``).
        threads: torch threads per worker.
        options: ``{method: {option: value}}``: a method's own options (e.g. ``{"sag-gcn": {"lookahead": 2}}``).

    Returns:
        ``{method: row}``; a row holds the paper's metrics of the commands, ``mpjpe_unlimited`` and
        ``quat_unlimited`` (of the method's own output), the summed limit-violation counts of the method's
        output (``raw_*``) and of the commands, ``binds_pct``, the largest jumps, mean ``lag_frames`` and
        ``jerk``, and ``frames_per_s`` (frames over the summed per-clip retargeting time).
    """
    from dextele.batch.context import init_worker, method_setup, register
    from dextele.batch.executor import make_executor, map_ordered
    from dextele.retarget.api import make_retargeter, trainable_methods

    learned = trainable_methods()
    options = options or {}
    setups = {m: method_setup(robot, m, checkpoint if m in learned else None, limit, options.get(m)) for m in methods}
    if jobs == 1 and ray_address is None:  # in this process, with the robot as given
        executor = make_executor(1)
        for method, setup in setups.items():
            register(setup, robot, make_retargeter(method, robot, checkpoint if method in learned else None,
                                                   limit=limit, **options.get(method, {})))
    else:
        executor = make_executor(jobs, ray_address, init_worker, (list(setups.values()), threads))
    tasks = [(setups[m].key, name, motion, (clean or {}).get(name), streaming, trajectories is not None)
             for m in methods for name, motion in clips]
    try:
        results = map_ordered(executor, eval_clip, tasks)
    finally:
        executor.shutdown()
    table = {}
    for k, method in enumerate(methods):
        done = results[k * len(clips):(k + 1) * len(clips)]
        row = aggregate_rows([(r["flat"], r["safety"], r["weights"]) for r in done], limit)
        seconds = sum(r["seconds"] for r in done)
        row["frames_per_s"] = sum(r["frames"] for r in done) / seconds if seconds > 0 else float("nan")
        row["mode"] = "streaming" if streaming else "offline"
        table[method] = row
        if trajectories is not None:
            for (name, _), r in zip(clips, done):
                r["trajectory"].method = method
                trajectories.setdefault(method, {})[name] = r["trajectory"]
    return table


def metric_text(value, digits: int) -> str:
    """A metric with ``digits`` decimals, or "—" where it is not finite: nothing to score (a finger the
    robot's hands do not have, a part no frame has)."""
    value = float(value)
    return f"{value:.{digits}f}" if math.isfinite(value) else "—"


def table_lines(table: dict) -> list[str]:
    """The lines of the paper's table (one row per method, from :func:`evaluate_methods`), then of the
    motion-safety table."""
    lines = []
    cols = ["mpjpe", "quat", "ve", "ae", *FINGER_COLUMNS, "finger_mean", "frames_per_s"]
    heads = ["MPJPE[m]", "Quat[rad]", "VE[m/s]", "AE[m/s2]", "thumb", "index", "middle", "ring", "pinky",
             "fing.mean", "frames/s"]
    lines.append(f"{'method':<9}" + "".join(f"{h:>10}" for h in heads))
    unscored = False
    for method, row in table.items():
        cells = [metric_text(row.get(c, float("nan")), 1 if c == "frames_per_s" else 4) for c in cols]
        unscored |= "—" in cells
        lines.append(f"{method:<9}" + "".join(f"{c:>10}" for c in cells))
    if unscored:
        lines.append("—: nothing to score (a finger the robot's hands do not have, or a part no clip has)")
    if any("ve_clean" in row for row in table.values()):
        lines.append("The metrics above compare with the held-out clips as given, 2 mm point noise included (VE/AE "
                     "mostly measure it); against the same clips without noise:")
        nan = float("nan")
        for method, row in table.items():
            lines.append(f"{method:<9}  VE {row.get('ve_clean', nan):.4f} m/s  AE {row.get('ae_clean', nan):.3f} m/s^2  "
                         f"MPJPE {row.get('mpjpe_clean', nan):.4f} m  Quat {row.get('quat_clean', nan):.4f} rad  "
                         f"(method output before the limiter: MPJPE {row.get('mpjpe_clean_unlimited', nan):.4f}, "
                         f"Quat {row.get('quat_clean_unlimited', nan):.4f})")
    limited = all(row.get("limited", True) for row in table.values())
    lines.append("motion safety (" + ("limiter on" if limited else "limiter OFF: research only") + "; counts are "
                 "joint steps above the velocity / acceleration limits):")
    heads = ["raw v>lim", "raw a>lim", "cmd v>lim", "cmd a>lim", "binds%", "rawjump", "maxjump", "lag[fr]",
             "jerk", "MPJPE-raw", "Quat-raw"]
    lines.append(f"{'method':<9}" + "".join(f"{h:>10}" for h in heads))
    for method, row in table.items():
        cells = [f"{row[k]:>10d}" for k in SAFETY_COUNTS[1:]]
        cells += [f"{row['binds_pct']:>10.1f}", f"{row['raw_max_jump']:>10.3f}", f"{row['max_jump']:>10.3f}",
                  f"{row.get('lag_frames', 0.0):>10.1f}", f"{row.get('jerk', float('nan')):>10.0f}",
                  *(f"{row[k]:>10.4f}" if k in row else f"{'—':>10}" for k in ("mpjpe_unlimited", "quat_unlimited"))]
        lines.append(f"{method:<9}" + "".join(cells))
    if any(k not in row for row in table.values() for k in ("mpjpe_unlimited", "quat_unlimited")):
        # a batch manifest (eval --manifest) stores the metrics of the commands only: the method's output
        # before the limiter is not written, so there is nothing to score, rather than a NaN
        lines.append("MPJPE-raw / Quat-raw —: not stored (a batch manifest holds the metrics of the commands only; "
                     "'dextele eval' scores the method's output before the limiter too)")
    return lines


def resolve_robot(robot_name, robot_paths):
    """The robot named by ``--robot`` (a name or folder), or the single robot under ``--robot-path``.

    Args:
        robot_name: A registered robot name or a robot folder; None to take the one robot of ``robot_paths``.
        robot_paths: Extra robot folders (``--robot-path``).

    Raises:
        InputError: no name and not exactly one robot under ``robot_paths``.
    """
    from dextele.plugins import robot_dirs_under
    from dextele.robot import load_descriptor, load_robot

    if robot_name:
        return load_robot(robot_name, robot_paths)
    dirs = [d for p in robot_paths for d in robot_dirs_under(p)]
    if len(dirs) != 1:
        raise InputError(f"--robot: missing; expected a robot name, or --robot-path naming exactly one robot "
                         f"folder (got {len(dirs)})")
    return load_descriptor(dirs[0])
