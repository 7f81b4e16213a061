"""What a clip holds: frames, rate, missing frames per part, position ranges and posture coverage."""

from __future__ import annotations

import numpy as np

from dextele.motion.format import PARTS, SIDES, Motion
from dextele.motion.mapping import human_arm_length, human_hand_length
from dextele.motion.skeleton import finger_angles


def _range(values: np.ndarray) -> list | None:
    v = values[np.isfinite(values).all(axis=-1)] if values.ndim > 1 else values[np.isfinite(values)]
    if len(v) == 0:
        return None
    return [np.round(v.min(axis=0), 4).tolist(), np.round(v.max(axis=0), 4).tolist()]


def summarise(motion: Motion) -> dict:
    """A JSON-ready summary of a clip.

    Returns:
        ``frames``, ``fps``, ``duration_s``, ``missing`` frames per part, and per side: ``arm_length_m``,
        ``hand_length_m`` (medians), ``wrist_range_m`` ([min xyz], [max xyz] in the torso frame),
        ``wrist_from_shoulder_range_m``, ``reach_range`` (wrist distance from the shoulder / arm length,
        min/max), ``hand_range_m`` (all 21 points) and ``finger_angle_deg`` (per finger min, p5, p50, p95,
        max of the three-point angle; 180 = straight); ``conditioning``: frames repaired per reason and side
        (``counts``) and the One-Euro parameters, from ``meta`` when the clip was conditioned
        (``recorded: true``), else what :func:`~dextele.motion.conditioning.condition_motion` would repair.
    """
    out = {
        "frames": motion.T, "fps": round(float(motion.fps), 4), "duration_s": round(motion.duration, 3),
        "missing": {p: int(motion.missing(p).sum()) for p in PARTS},
        "source": motion.meta.get("source"),
        "conditioning": _conditioning(motion),
    }
    for side in SIDES:
        arm = motion.arm_pos(side)
        hand = motion.hand_pos(side)
        length = human_arm_length(arm)
        rel = arm[:, 2] - arm[:, 0]
        reach = np.linalg.norm(rel, axis=-1) / length if np.isfinite(length) else np.full(motion.T, np.nan)
        angles = {}
        for f, a in finger_angles(hand).items():
            a = np.degrees(a[np.isfinite(a)])
            angles[f] = np.round(np.percentile(a, [0, 5, 50, 95, 100]), 1).tolist() if len(a) else None
        out[side] = {
            "arm_length_m": None if np.isnan(length) else round(length, 4),
            "hand_length_m": _none(human_hand_length(hand, ("middle",))),
            "wrist_range_m": _range(arm[:, 2]),
            "wrist_from_shoulder_range_m": _range(rel),
            "reach_range": None if not np.isfinite(reach).any() else
            [round(float(np.nanmin(reach)), 3), round(float(np.nanmax(reach)), 3)],
            "hand_range_m": _range(hand.reshape(-1, 3)),
            "finger_angle_deg": angles,
        }
    return out


def _none(x: float):
    return None if not np.isfinite(x) else round(float(x), 4)


def _conditioning(motion: Motion) -> dict:
    from dextele.motion.conditioning import condition_motion

    recorded = "conditioning" in motion.meta
    record = (motion if recorded else condition_motion(motion)).meta["conditioning"]
    return {"recorded": recorded, "counts": record["counts"], "one_euro": record["one_euro"]}
