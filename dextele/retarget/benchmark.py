"""``dextele bench retarget``: streaming latency and offline throughput of every retargeting method.

Streaming: ``step(frame)`` on each frame of a synthetic clip (both arms and both hands), timed per call
after a warm-up; p50/p95 [ms], the motion limiter included, and the limiter's own share timed apart. Offline: ``retarget(clip)`` on the whole clip, frames/s. All methods run
in the same process, one torch thread (one CPU core), so their numbers compare.
"""

from __future__ import annotations

import copy
import time

import numpy as np


def bench_retarget(robot, methods, seconds: float = 4.0, fps: float = 30.0, warmup: int = 10, seed: int = 7,
                   untrained: bool = False) -> dict:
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
    from dextele.retarget.api import trainable_methods

    runs = [(name, name, {}) for name in methods]
    if untrained:
        runs += [(f"{name}/untrained", name, {"checkpoint": False}) for name in methods if name in trainable_methods()]
    for label, name, options in runs:
        rt = make_retargeter(name, robot, **options)
        ready = getattr(rt, "ready", None)  # a method compiling native code in the background: timed once done
        compiled = ready(timeout=600) if callable(ready) else None
        rt.reset()
        for f in frames[:warmup]:
            rt.step(f)
        rt.reset()
        times, limiter_times = [], []
        for f in frames:
            start = time.perf_counter()
            rt.step(f)
            times.append(time.perf_counter() - start)
            # the limiter alone, once more on the same input, on a copy (a step replaces its state arrays)
            raw, hold, limiter = rt.last_unlimited, hold_mask(f, rt.limits)[0], copy.copy(rt.stream_limiter)
            start = time.perf_counter()
            limiter.step(raw, hold)
            limiter_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        rt.retarget(clip)
        offline = time.perf_counter() - start
        ms, lim_ms = 1e3 * np.asarray(times), 1e3 * np.asarray(limiter_times)
        out["methods"][label] = {"stream_p50_ms": float(np.percentile(ms, 50)),
                                "stream_p95_ms": float(np.percentile(ms, 95)),
                                "limiter_p50_ms": float(np.percentile(lim_ms, 50)),
                                "limiter_p95_ms": float(np.percentile(lim_ms, 95)),
                                "offline_frames_per_s": clip.T / offline, "compiled": compiled}
    return out
