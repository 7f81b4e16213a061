"""Hand-frame angular rate of real recordings before and after input conditioning (docs/conditioning.md).

``python bench/conditioning_real.py FILE ...``: any files the readers take (MediaPipe landmark ``.npz``,
hand pickles, BVH, ...). "Before" reads each file with the readers' conditioning replaced by the identity.
"""

import sys
from pathlib import Path
from unittest import mock

import numpy as np

import dextele.motion.readers as readers
from dextele.geometry import quat_to_matrix
from dextele.motion.conditioning import hand_angular_rate
from dextele.motion.skeleton import hand_frames



def rates(motion, side):
    """Angular rate [rad/s] between consecutive hand frames (points where present, else the arm quaternion)."""
    q = motion.arm_quat(side)[:, 2]
    R = quat_to_matrix(np.where(np.isfinite(q), q, [0.0, 0, 0, 1]))
    R[~np.isfinite(q).all(-1)] = np.nan
    R_points = hand_frames(motion.hand_pos(side))
    R = np.where(np.isfinite(R_points).all(axis=(1, 2), keepdims=True), R_points, R)
    r = hand_angular_rate(R, motion.fps)
    return r[np.isfinite(r)]


for clip in sys.argv[1:]:
    with mock.patch.object(readers, "condition_motion", lambda m, **_: m):
        (before,) = readers.read_any(Path(clip)).values()
    (after,) = readers.read_any(Path(clip)).values()
    record = after.meta["conditioning"]
    for side in ("left", "right"):
        a, b = rates(before, side), rates(after, side)
        if len(a) == 0:
            continue
        repaired = {r: f for r, f in ((r, record["frames"][r][side]) for r in record["frames"]) if f}
        print(f"{Path(clip).name:40s} {side:5s} p99 {np.percentile(a, 99):5.1f} -> {np.percentile(b, 99):5.1f}  "
              f"max {a.max():5.1f} -> {b.max():5.1f} rad/s  repaired {repaired or '-'}")
