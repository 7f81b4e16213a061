"""The human skeleton: joint indices and the segment frames of ``docs/frames.md``, computed from points.

Segment frames (columns of ``R_torso_segment`` are the segment's x, y, z axes in the torso frame):

* upper arm: x = unit(elbow - shoulder); y = unit(x_upper × x_forearm), the elbow's flexion axis (normal of
  the shoulder–elbow–wrist plane); z = x × y.
* forearm: x = unit(wrist - elbow); y = the same elbow axis; z = x × y. Elbow flexion is then a positive
  rotation about the shared y axis.
* hand (docs/frames.md): origin p0; x = unit(p9 - p0); y = unit(p5 - p17 without its x component);
  z = x × y (back of the hand for the right hand, the palm side for the left hand).
"""

from __future__ import annotations

import numpy as np

from dextele.geometry import cross, matrix_to_quat

#: MediaPipe hand joint names, index = position in the 21-point arrays
HAND_JOINTS = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
#: per finger, its four points (base of the chain to the tip)
FINGER_CHAINS = {f: (1 + 4 * i, 2 + 4 * i, 3 + 4 * i, 4 + 4 * i) for i, f in enumerate(FINGERS)}
#: per finger, the human points (base, middle, tip) of the three-point finger angle: the first two joints of
#: the chain and the tip (thumb CMC–MCP–tip, fingers MCP–PIP–tip); matched to a robot's finger frames
#: ``base``/``middle``/``tip`` in ``robot.yaml``
FINGER_ANGLE_POINTS = {f: (c[0], c[1], c[3]) for f, c in FINGER_CHAINS.items()}
#: the longest allowed straight-arm degeneracy: |x_upper × x_forearm| below this uses a fallback axis
_DEGENERATE = 1e-3


def unit(v: np.ndarray) -> np.ndarray:
    """Vectors [..., 3] scaled to unit length."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def hand_frames(hand_pos: np.ndarray) -> np.ndarray:
    """Hand frames from the 21 points.

    Args:
        hand_pos: [T, 21, 3] points (MediaPipe order).

    Returns:
        [T, 3, 3] ``R_torso_hand`` (NaN where the frame is missing or degenerate).
    """
    p = np.asarray(hand_pos, dtype=float)
    x = unit(p[:, 9] - p[:, 0])
    across = p[:, 5] - p[:, 17]
    y = unit(across - np.sum(across * x, axis=-1, keepdims=True) * x)
    z = cross(x, y)
    return np.stack([x, y, z], axis=-1)


def arm_frames(arm_pos: np.ndarray, fallback_axis: np.ndarray | None = None) -> np.ndarray:
    """Upper-arm and forearm frames from shoulder/elbow/wrist points.

    When the arm is straight (elbow axis undefined), the elbow axis of the nearest frame with a bent arm is
    used; when no frame of the clip is bent, ``fallback_axis`` [T, 3] (e.g. the hand's y axis) or, without
    one, the torso's −y axis (made orthogonal to the upper arm).

    Args:
        arm_pos: [T, 3, 3] shoulder, elbow, wrist.
        fallback_axis: [T, 3] axis used for straight arms in clips with no bent frame.

    Returns:
        [T, 2, 3, 3] ``R_torso_upperarm``, ``R_torso_forearm`` (NaN for missing frames).
    """
    p = np.asarray(arm_pos, dtype=float)
    xu = unit(p[:, 1] - p[:, 0])
    xf = unit(p[:, 2] - p[:, 1])
    n = cross(xu, xf)
    norm = np.linalg.norm(n, axis=-1)
    ok = norm > _DEGENERATE
    n = n / np.where(ok, norm, 1.0)[:, None]
    bad = ~ok & np.isfinite(norm)
    if bad.any():
        good = np.flatnonzero(ok)
        if len(good):
            nearest = good[np.abs(good[None, :] - np.flatnonzero(bad)[:, None]).argmin(axis=1)]
            n[bad] = n[nearest]
        elif fallback_axis is not None and np.isfinite(fallback_axis[bad]).all():
            n[bad] = fallback_axis[bad]
        else:
            n[bad] = np.array([0.0, -1.0, 0.0])
    frames = []
    for x in (xu, xf):
        y = unit(n - np.sum(n * x, axis=-1, keepdims=True) * x)
        frames.append(np.stack([x, y, cross(x, y)], axis=-1))
    return np.stack(frames, axis=1)


def arm_quats(arm_pos: np.ndarray, hand_pos: np.ndarray | None = None,
              R_hand: np.ndarray | None = None) -> np.ndarray:
    """``*_arm_quat`` [T, 3, 4] from points: upper arm and forearm from the arm, hand from the hand points.

    Args:
        arm_pos: [T, 3, 3] shoulder, elbow, wrist.
        hand_pos: [T, 21, 3] hand points (used when ``R_hand`` is not given).
        R_hand: [T, 3, 3] hand orientation from another source (e.g. a mocap wrist joint).

    Returns:
        [T, 3, 4] quaternions ``x, y, z, w``; NaN where the arm or the hand frame is unavailable.
    """
    if R_hand is None:
        R_hand = hand_frames(hand_pos)
    R_arm = arm_frames(arm_pos, fallback_axis=R_hand[:, :, 1])
    R = np.concatenate([R_arm, R_hand[:, None]], axis=1)
    out = np.full(R.shape[:2] + (4,), np.nan)
    finite = np.isfinite(R).all(axis=(-1, -2))
    out[finite] = matrix_to_quat(R[finite])
    return out


def three_point_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Angle at ``b`` [rad] of points a–b–c [..., 3]: ``acos((a-b)·(c-b) / (|a-b||c-b|))``."""
    u, v = a - b, c - b
    cos = np.sum(u * v, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.arccos(np.clip(cos, -1.0, 1.0))


def finger_angles(hand_pos: np.ndarray) -> dict[str, np.ndarray]:
    """Per finger the three-point angle [rad] [T] at its middle point (see :data:`FINGER_ANGLE_POINTS`)."""
    p = np.asarray(hand_pos, dtype=float)
    return {f: three_point_angle(p[:, i], p[:, j], p[:, k]) for f, (i, j, k) in FINGER_ANGLE_POINTS.items()}
