"""``dextele bench retarget``: streaming latency and offline throughput of every retargeting method.

Streaming: ``step(frame)`` on each frame of a synthetic clip (both arms and both hands), every method on the
same frame in turn, each call timed, after a warm-up; p50/p95 [ms], the motion limiter included, and the
limiter's own share timed apart. Offline: ``retarget(clip)`` on the whole clip, the methods in turns, the
fastest of three rounds, frames/s. All methods run in the same process, one torch thread (one CPU core), and
in turns, so that a machine busy with other work slows them alike and their ratios compare.
"""

from __future__ import annotations

import copy
import time

import numpy as np


def bench_retarget(robot, methods, seconds: float = 4.0, fps: float = 30.0, warmup: int = 10, seed: int = 7,
                   untrained: bool = False, rounds: int = 3, lookahead=()) -> dict:
    """Timings per method.

    Args:
        robot: The robot.
        methods: Method names (registered).
        seconds: Length of the synthetic clip [s].
        fps: Its frame rate [Hz].
        warmup: Streaming frames run before timing.
        seed: Clip seed.
        untrained: Also time every trainable method without a checkpoint (row ``<name>/untrained``): what a
            robot nobody trained for gets.
        rounds: Offline runs per method, in turns; the fastest counts.
        lookahead: Also time each method that looks ahead with each of these lookaheads [frames] (row
            ``<name>/lookahead=K``; its offline figure is the method's own, which does not look ahead).

    Returns:
        ``{"frames": T, "methods": {name: {"stream_p50_ms", "stream_p95_ms", "limiter_p50_ms",
        "limiter_p95_ms", "offline_frames_per_s", "compiled"}}}`` (``compiled``: whether a method that compiles
        native code had it, None for the others; ``DEXTELE_CODEGEN=0`` times the interpreted path).
    """
    import torch

    from dextele.motion.synth import synthesize
    from dextele.retarget.api import make_retargeter
    from dextele.retarget.limiter import hold_mask

    torch.set_num_threads(1)
    clip = synthesize(seconds, fps, seed=seed, noise=0.002)
    frames = [clip.frame(t) for t in range(clip.T)]
    out = {"robot": robot.name, "frames": clip.T, "torch_threads": torch.get_num_threads(), "methods": {}}
    from dextele.retarget.api import looks_ahead, trainable_methods

    runs = [(name, name, {}) for name in methods]
    if untrained:
        runs += [(f"{name}/untrained", name, {"checkpoint": False}) for name in methods if name in trainable_methods()]
    runs += [(f"{name}/lookahead={k}", name, {"lookahead": int(k)}) for k in lookahead for name in methods
             if looks_ahead(name)]
    rts = {}
    compiled = {}
    for label, name, options in runs:
        rt = make_retargeter(name, robot, **options)
        ready = getattr(rt, "ready", None)  # a method compiling native code in the background: timed once done
        compiled[label] = ready(timeout=600) if callable(ready) else None
        for f in frames[:warmup]:
            rt.step(f)
        getattr(rt, "restart", rt.reset)()  # a new session for the timed run
        rts[label] = rt
    # Streaming: the methods step the same frame in turn, so a busy machine slows them alike and their ratios
    # hold; each call timed on its own.
    times = {label: [] for label in rts}
    limiter_times = {label: [] for label in rts}
    for f in frames:
        for label, rt in rts.items():
            start = time.perf_counter()
            rt.step(f)
            times[label].append(time.perf_counter() - start)
            # the limiter alone, once more on the same input, on a copy (a step replaces its state arrays)
            raw, hold, limiter = rt.last_unlimited, hold_mask(f, rt.limits)[0], copy.copy(rt.stream_limiter)
            start = time.perf_counter()
            limiter.step(raw, hold)
            limiter_times[label].append(time.perf_counter() - start)
    # Offline: whole-clip runs in turns, the fastest of `rounds` per method.
    offline = {label: float("inf") for label in rts}
    for _ in range(rounds):
        for label, rt in rts.items():
            start = time.perf_counter()
            rt.retarget(clip)
            offline[label] = min(offline[label], time.perf_counter() - start)
    for label in rts:
        ms, lim_ms = 1e3 * np.asarray(times[label]), 1e3 * np.asarray(limiter_times[label])
        out["methods"][label] = {"stream_p50_ms": float(np.percentile(ms, 50)),
                                 "stream_p95_ms": float(np.percentile(ms, 95)),
                                 "limiter_p50_ms": float(np.percentile(lim_ms, 50)),
                                 "limiter_p95_ms": float(np.percentile(lim_ms, 95)),
                                 "offline_frames_per_s": clip.T / offline[label], "compiled": compiled[label]}
    return out
