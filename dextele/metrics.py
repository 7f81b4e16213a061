"""The paper's retargeting metrics, computed between a robot trajectory's FK and the mapped human motion.

Every method (SAG-GCN, IK, NLO, ...) is scored by :func:`evaluate`; the per-metric functions take plain
arrays and a validity mask, so they are reusable and testable on hand-computed cases. Frames where the
human part is missing are excluded (for VE/AE a difference needs all its frames valid). A metric with no
valid frame is NaN.

* MPJPE [m]: mean ‖p_robot − p_target‖ over shoulder, elbow, wrist of both arms and the valid frames.
* Quat [rad]: mean geodesic angle ``2 acos(|⟨q1, q2⟩|)`` between the robot hand frame
  ``R_root_wrist @ R_wrist_hand`` (``R_wrist_hand`` from ``arms.<side>.hand_rotation_rpy``) and the human
  hand frame.
* VE [m/s], AE [m/s²]: mean ‖Δp_robot − Δp_target‖ of first differences × fps, second differences × fps²,
  same joints as MPJPE.
* finger [rad], per finger: mean |θ_robot − θ_human| of the three-point angle at the middle point of
  base–middle–tip (robot: the finger frames of ``robot.yaml``; human: thumb CMC–MCP–tip (1–2–4), fingers
  MCP–PIP–tip (5–6–8, 9–10–12, 13–14–16, 17–18–20)), both hands; only the fingers the robot has. Frames
  count where the hand points are present, whether or not the arm is (angles need the hand alone).
"""

from __future__ import annotations

import warnings

import numpy as np

from dextele.errors import RetargetError
from dextele.geometry import matrix_to_quat, quat_angle
from dextele.motion.format import SIDES, Motion
from dextele.motion.mapping import RobotTargets, map_to_robot
from dextele.motion.skeleton import FINGER_ANGLE_POINTS, FINGERS, three_point_angle


def _mask(valid, T: int) -> np.ndarray:
    return np.ones(T, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if values.size else float("nan")


def mpjpe(pred: np.ndarray, target: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean per-joint position error [m].

    Args:
        pred: [T, J, 3] robot joint positions [m].
        target: [T, J, 3] target positions [m].
        valid: bool [T] frames to use (default all).
    """
    m = _mask(valid, len(pred))
    return _mean(np.linalg.norm(pred[m] - target[m], axis=-1))


def quat_error(q_pred: np.ndarray, q_target: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean geodesic angle [rad] ``2 acos(|<q1, q2>|)`` between [T, 4] quaternions (``x, y, z, w``)."""
    m = _mask(valid, len(q_pred))
    return _mean(quat_angle(q_pred[m], q_target[m]))


def _difference_errors(pred: np.ndarray, target: np.ndarray, fps: float, order: int) -> np.ndarray:
    """[T − order, J] norms of the ``order``-th differences × fps^order of [T, J, 3] positions, robot − target."""
    return np.linalg.norm((np.diff(pred, n=order, axis=0) - np.diff(target, n=order, axis=0)) * fps ** order,
                          axis=-1)


def velocity_error(pred: np.ndarray, target: np.ndarray, fps: float, valid: np.ndarray | None = None) -> float:
    """Mean error [m/s] of first differences × fps of [T, J, 3] positions; pairs with both frames valid."""
    m = _mask(valid, len(pred))
    return _mean(_difference_errors(pred, target, fps, 1)[m[1:] & m[:-1]])


def acceleration_error(pred: np.ndarray, target: np.ndarray, fps: float,
                       valid: np.ndarray | None = None) -> float:
    """Mean error [m/s²] of second differences × fps² of [T, J, 3] positions; triples all valid."""
    m = _mask(valid, len(pred))
    return _mean(_difference_errors(pred, target, fps, 2)[m[2:] & m[1:-1] & m[:-2]])


def _finger_angle_errors(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[T] |Δ| [rad] of the three-point angles of [T, 3, 3] finger points (base, middle, tip)."""
    return np.abs(three_point_angle(pred[:, 0], pred[:, 1], pred[:, 2])
                  - three_point_angle(target[:, 0], target[:, 1], target[:, 2]))


def finger_angle_error(pred: np.ndarray, target: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean |Δ| [rad] of three-point angles at the middle point.

    Args:
        pred: [T, 3, 3] robot finger points base, middle, tip [m].
        target: [T, 3, 3] human finger points base, middle, tip [m].
        valid: bool [T].
    """
    m = _mask(valid, len(pred))
    return _mean(_finger_angle_errors(pred[m], target[m]))


def robot_points(kin, q: np.ndarray) -> dict:
    """Robot arm points, hand frames and finger points along a trajectory (Pinocchio FK).

    Args:
        kin: :class:`~dextele.robot.kinematics.RobotKinematics`.
        q: [T, N] actuated joint values [rad].

    Returns:
        ``{"arm_pos": {side: [T, 3, 3]}, "hand_rot": {side: [T, 3, 3]} (R_root_hand),
        "fingers": {side: {finger: [T, 3, 3]}}}``.
    """
    d = kin.robot.descriptor
    q = np.asarray(q, dtype=float)
    pos, rot = kin.fk_pin.poses(q)  # [T, F, 3], [T, F, 3, 3] of kin.frame_names
    idx = {name: i for i, name in enumerate(kin.frame_names)}
    out = {"arm_pos": {}, "hand_rot": {}, "fingers": {}}
    for side in SIDES:
        fr = d.arms[side].frames
        out["arm_pos"][side] = pos[:, [idx[fr.shoulder], idx[fr.elbow], idx[fr.wrist]]]
        out["hand_rot"][side] = rot[:, idx[fr.wrist]] @ d.arms[side].R_wrist_hand
        out["fingers"][side] = {}
        if d.hands:
            for f, ff in d.hands[side].fingers.items():
                out["fingers"][side][f] = pos[:, [idx[ff.base], idx[ff.middle], idx[ff.tip]]]
    return out


def evaluate(motion: Motion, kin, q: np.ndarray, targets: RobotTargets | None = None) -> dict:
    """All metrics of a robot trajectory against a human clip.

    Args:
        motion: The human clip (T frames).
        kin: The robot's kinematics.
        q: [T, N] the retargeted trajectory [rad].
        targets: ``map_to_robot(motion, kin)`` when already computed.

    Returns:
        ``{"mpjpe": m, "quat": rad, "ve": m/s, "ae": m/s², "finger": {finger: rad}, "frames": T, "counts":
        {"mpjpe", "quat", "ve", "ae": n, "finger": {finger: n}}}``: ``counts`` holds how many samples each
        mean is over (MPJPE and Quat: the (frame, side) pairs with the arm present; VE / AE: the pairs /
        triples of such frames; a finger: the (frame, side) pairs with the hand present), so that means
        over several clips weigh each clip by what it measured (:func:`dextele.retarget.runner.aggregate_rows`).
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape != (motion.T, kin.n):
        raise RetargetError(f"evaluate: q has shape {list(q.shape)}; expected [{motion.T}, {kin.n}] (a retargeting "
                            f"method returned the wrong shape)")
    targets = map_to_robot(motion, kin) if targets is None else targets
    robot = robot_points(kin, q)
    cat = lambda key, src: np.concatenate([src[key][s] for s in SIDES])  # noqa: E731
    pred_arm = np.stack([robot["arm_pos"][s] for s in SIDES], axis=1)  # [T, 2, 3, 3]
    tgt_arm = np.stack([targets.arm_pos[s] for s in SIDES], axis=1)
    arm_valid = np.stack([targets.arm_valid[s] for s in SIDES], axis=1)  # [T, 2]
    result = {
        "mpjpe": mpjpe(pred_arm.reshape(-1, 3, 3), tgt_arm.reshape(-1, 3, 3), arm_valid.reshape(-1)),
        "quat": quat_error(np.concatenate([matrix_to_quat(robot["hand_rot"][s]) for s in SIDES]),
                           cat("hand_quat", targets.__dict__), cat("arm_valid", targets.__dict__)),
    }
    n_arm = int(arm_valid.sum())  # the (frame, side) samples MPJPE and Quat average over
    ve, ae, nv, na = [], [], [], []
    for i, s in enumerate(SIDES):
        m = targets.arm_valid[s]
        ve.append(velocity_error(robot["arm_pos"][s], targets.arm_pos[s], motion.fps, m))
        ae.append(acceleration_error(robot["arm_pos"][s], targets.arm_pos[s], motion.fps, m))
        nv.append(int((m[1:] & m[:-1]).sum()))
        na.append(int((m[2:] & m[1:-1] & m[:-2]).sum()))
    result["ve"] = _weighted(ve, nv)
    result["ae"] = _weighted(ae, na)
    fingers, finger_counts = {}, {}
    for f in FINGERS:
        errs, counts = [], []
        for s in SIDES:
            if f not in robot["fingers"][s]:
                continue
            # Finger angles need the hand points only (not the arm, unlike the placed hand targets), so
            # hand-only recordings (MANO / DexYCB) are scored too.
            hv = motion.valid(f"{s}_hand")
            human = motion.hand_pos(s)[:, list(FINGER_ANGLE_POINTS[f])]
            errs.append(finger_angle_error(robot["fingers"][s][f], human, hv))
            counts.append(int(hv.sum()))
        if errs:
            fingers[f] = _weighted(errs, counts)
            finger_counts[f] = sum(counts)
    result["finger"] = fingers
    result["frames"] = motion.T
    result["counts"] = {"mpjpe": n_arm, "quat": n_arm, "ve": sum(nv), "ae": sum(na), "finger": finger_counts}
    return result


def _weighted(values: list[float], counts: list[int]) -> float:
    """Mean of per-side means weighted by their sample counts (NaN when no samples)."""
    total = sum(counts)
    if total == 0:
        return float("nan")
    return float(sum(v * c for v, c in zip(values, counts) if c) / total)


def per_frame(motion: Motion, kin, q: np.ndarray, targets: RobotTargets | None = None) -> dict:
    """The paper's metrics frame by frame, for inspecting a trajectory (``dextele view``).

    Each entry is a [T] array, NaN where the frame has no valid sample; over frames where every part is
    present, the mean of ``mpjpe`` is :func:`evaluate`'s MPJPE, the mean over sides of ``hand_angle`` its
    Quat, and the mean of ``finger`` the mean of its per-finger errors (each finger weighted alike).

    Args:
        motion: The human clip (T frames).
        kin: The robot's kinematics.
        q: [T, N] the trajectory [rad].
        targets: ``map_to_robot(motion, kin)`` when already computed.

    Returns:
        ``{"mpjpe": [T] m (shoulder, elbow, wrist of the present arms), "wrist": {side: [T] m},
        "hand_angle": {side: [T] rad}, "finger": {side: [T] rad (mean over the robot's fingers)},
        "ve": [T] m/s, "ae": [T] m/s² (NaN for the first one / two frames)}``.
    """
    q = np.asarray(q, dtype=float)
    targets = map_to_robot(motion, kin) if targets is None else targets
    robot = robot_points(kin, q)
    T = len(q)
    point_err, ve, ae = [], [], []
    out = {"wrist": {}, "hand_angle": {}, "finger": {}}
    for s in SIDES:
        valid = targets.arm_valid[s]
        err = np.linalg.norm(robot["arm_pos"][s] - targets.arm_pos[s], axis=-1)  # [T, 3]
        err[~valid] = np.nan
        point_err.append(err)
        out["wrist"][s] = err[:, 2]
        angle = quat_angle(matrix_to_quat(robot["hand_rot"][s]), targets.hand_quat[s])
        out["hand_angle"][s] = np.where(valid, angle, np.nan)
        v = np.full((T, 3), np.nan)
        a = np.full((T, 3), np.nan)
        v[1:] = np.where((valid[1:] & valid[:-1])[:, None],
                         _difference_errors(robot["arm_pos"][s], targets.arm_pos[s], motion.fps, 1), np.nan)
        a[2:] = np.where((valid[2:] & valid[1:-1] & valid[:-2])[:, None],
                         _difference_errors(robot["arm_pos"][s], targets.arm_pos[s], motion.fps, 2), np.nan)
        ve.append(v)
        ae.append(a)
        hand_valid = motion.valid(f"{s}_hand")
        errs = [_finger_angle_errors(points, motion.hand_pos(s)[:, list(FINGER_ANGLE_POINTS[f])])
                for f, points in robot["fingers"][s].items()]
        finger = np.mean(errs, axis=0) if errs else np.full(T, np.nan)
        out["finger"][s] = np.where(hand_valid, finger, np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames stay NaN
        out["mpjpe"] = np.nanmean(np.concatenate(point_err, axis=1), axis=1)
        out["ve"] = np.nanmean(np.concatenate(ve, axis=1), axis=1)
        out["ae"] = np.nanmean(np.concatenate(ae, axis=1), axis=1)
    return out
