"""Chunked against unsplit retargeting of one long clip (docs/batch.md, "Long files").

``python bench/batch_chunks.py [--seconds 40] [--robot yumi] [--methods ik,sag-gcn] [--chunk 300]``

Retargets one synthetic clip unsplit, then in chunks of ``--chunk`` frames with several overlaps, in this
process, and prints for each the largest and mean joint difference (angles of continuous joints compared
modulo 2 pi) and the differences of the paper's metrics (chunked - unsplit), and the limit violations of the
chunked commands.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--robot", default="yumi")
    ap.add_argument("--methods", default="ik,sag-gcn")
    ap.add_argument("--chunk", type=int, default=300)
    ap.add_argument("--overlaps", default="0,30,60,120,240")
    args = ap.parse_args()

    import torch

    from dextele.batch.context import init_worker, method_setup
    from dextele.batch.executor import InlineExecutor
    from dextele.batch.run import plan, run_items
    from dextele.motion import save_motion
    from dextele.motion.synth import synthesize
    from dextele.retarget.limiter import MotionLimits, angle_difference
    from dextele.robot import load_robot
    from dextele.trajectory import load_trajectory

    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="dextele-chunks-"))
    src = root / "long.npz"
    save_motion(synthesize(args.seconds, 30.0, seed=5, noise=0.002), src)
    robot = load_robot(args.robot)
    limits = MotionLimits.from_robot(robot)
    setups = [method_setup(robot, m) for m in args.methods.split(",")]
    init_worker(setups)
    files = [(src, Path(src.name))]
    ref = {}
    for chunk, overlap in [(0, 0)] + [(args.chunk, int(o)) for o in args.overlaps.split(",")]:
        items = plan(files, setups, root / f"out-{chunk}-{overlap}", chunk, overlap)
        for r in run_items(items, InlineExecutor(), overlap, resume=False, progress=False).rows:
            q, m = load_trajectory(r["output"]).q, r["metrics"]
            fingers = float(np.mean(list(m["finger"].values())))
            if chunk == 0:
                ref[r["method"]] = (q, m, fingers)
                print(f"{r['method']:<8} unsplit: MPJPE {m['mpjpe']:.4f} m  Quat {m['quat']:.4f} rad  "
                      f"VE {m['ve']:.4f} m/s  finger mean {fingers:.4f} rad")
                continue
            q0, m0, f0 = ref[r["method"]]
            d = np.abs(angle_difference(q, q0, limits))
            print(f"{r['method']:<8} {r['chunks']} chunks of {chunk}, overlap {overlap:>3}: max|dq| {d.max():.3f} "
                  f"mean|dq| {d.mean():.3f} rad; dMPJPE {m['mpjpe'] - m0['mpjpe']:+.4f}  dQuat "
                  f"{m['quat'] - m0['quat']:+.4f}  dVE {m['ve'] - m0['ve']:+.4f}  dfinger {fingers - f0:+.4f}; "
                  f"violations v {m['safety']['velocity_violations']} a {m['safety']['acceleration_violations']}")


if __name__ == "__main__":
    main()
