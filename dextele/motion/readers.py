"""Readers that convert other layouts into DexTele motion v1 (:class:`~dextele.motion.format.Motion`).

Each reader says which torso frame it builds and what it infers; ``docs/frames.md`` summarises them.
Every reader returns clips whose ``*_arm_quat`` follow the segment-frame rules of
:mod:`dextele.motion.skeleton` (upper arm and forearm from the points, the hand from its 21 points or, where
no hand points exist, from the source's own wrist orientation).
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

from typing import Mapping

import numpy as np

from dextele.errors import MotionError, require
from dextele.io import (NUMPY_BUFFER_GLOBALS, DisallowedGlobal, max_input_bytes, over_cap, read_npy, read_npz,
                        unpickle_allowed)
from dextele.geometry import quat_to_matrix, rot_x, rot_y, rot_z
from dextele.motion.axes import axes_text, is_left_handed, parse_axes, points_to_torso_axes, rotations_to_torso_axes
from dextele.motion.conditioning import condition_motion, fill_gaps as _fill_gaps
from dextele.motion.format import FPS_RANGE, MIN_EXTENT_M, SIDES, Motion, check_coordinates, part_extent
from dextele.motion.skeleton import arm_quats, hand_frames, unit as unit_vector

#: where hand-only inputs put the wrist in the torso frame [m] (in front of the chest, below the shoulders)
NOMINAL_WRIST = {"left": np.array([0.35, 0.15, -0.2]), "right": np.array([0.35, -0.15, -0.2])}


def _torso_rotation(left_shoulder: np.ndarray, right_shoulder: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[T, 3, 3] ``R_src_torso`` (columns: torso x, y, z in source coordinates) from the shoulder line and an up."""
    y = unit_vector(left_shoulder - right_shoulder)
    z = unit_vector(up - np.sum(up * y, -1, keepdims=True) * y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def _to_torso(points: np.ndarray, origin: np.ndarray, R_src_torso: np.ndarray) -> np.ndarray:
    """Points [T, P, 3] in source coordinates → torso frame."""
    return np.einsum("tji,tpj->tpi", R_src_torso, points - origin[:, None])


def _coincide(points: np.ndarray) -> np.ndarray:
    """[T] bool: frames of a part [T, K, 3] whose points coincide (:func:`~dextele.motion.format.part_extent`
    below ``MIN_EXTENT_M``: a source's zero fill for "not detected"), which the readers make missing."""
    with np.errstate(invalid="ignore"):
        return part_extent(points) < MIN_EXTENT_M


def _assemble(fps: float, meta: dict, arm: dict, hand: dict, R_hand: dict | None = None,
              view_axis: np.ndarray | None = None, condition: bool = True) -> Motion:
    """Build a Motion: quats from points, whole-frame NaN where anything of a part is missing or its points
    coincide (a zero fill), then conditioned
    (:func:`~dextele.motion.conditioning.condition_motion`; ``view_axis`` [T, 3]: the camera's in the torso
    frame, where known; ``condition=False``: not, for a caller that conditions frame by frame itself)."""
    fields = {}
    for side in SIDES:
        a = np.asarray(arm[side], dtype=float).copy()
        h = np.asarray(hand[side], dtype=float).copy()
        a[~np.isfinite(a).all(axis=(1, 2)) | _coincide(a)] = np.nan
        h[~np.isfinite(h).all(axis=(1, 2)) | _coincide(h)] = np.nan
        Rh = hand_frames(h)
        if R_hand is not None and R_hand.get(side) is not None:
            missing = ~np.isfinite(Rh).all(axis=(1, 2))
            Rh[missing] = R_hand[side][missing]
        q = arm_quats(a, R_hand=Rh)
        lost = ~np.isfinite(q).all(axis=(1, 2))
        a[lost] = np.nan
        q[lost] = np.nan
        fields[f"{side}_arm_pos"], fields[f"{side}_arm_quat"], fields[f"{side}_hand_pos"] = a, q, h
    motion = Motion(fps=float(fps), meta=meta, **fields)
    return condition_motion(motion, view_axis=view_axis) if condition else motion


# --------------------------------------------------------------------------------------------------
# Sign dataset HDF5 (NLO, Zhang et al. 2022)
# --------------------------------------------------------------------------------------------------
SIGN_PARTS = {"up": 0, "fr": 1, "hd": 2}
#: metres per Sign-dataset unit (centimetres)
SIGN_UNIT_M = 0.01


def read_sign_h5(path: os.PathLike | str, fps: float = 30.0, glove_frame: str = "hd",
                 axes: np.ndarray | None = None) -> dict[str, Motion]:
    """Read a Sign-dataset HDF5 file: one clip per sign word (HDF5 group).

    Layout per group: ``{l,r}_{up,fr,hd}_pos`` [T, 3] shoulder, elbow, wrist [cm]; ``{l,r}_{up,fr,hd}_quat``
    [T, 4] ``x, y, z, w``; ``{l,r}_glove_pos`` [T, 16, 3] hand joints [cm] relative to the hand root: four
    fingers × 3 points (knuckle, middle joint, tip) then the thumb × 4 points. Conversion:

    * centimetres → metres; the source axes are taken as x forward, y left, z up (NLO compares them with
      YuMi's base frame directly); each frame is re-centred on the shoulder midpoint and turned about z so
      that the shoulder line is the torso y axis;
    * glove points are expressed in the ``hd`` (hand) sensor frame (``glove_frame="hd"``) and placed at the
      wrist ``hd_pos``; ``glove_frame="torso"`` takes them as already torso-aligned;
    * 16 → 21 points: wrist = the glove root (0); thumb → 1–4; per finger knuckle → MCP, middle → PIP,
      tip → tip, and the DIP, which the glove lacks, is **inferred** on the PIP→tip segment at 0.6 of its
      length (the middle/(middle+distal) phalanx ratio). Which glove finger is which is inferred from the
      geometry: the finger whose knuckle is nearest the thumb base is the index, the farthest the pinky;
    * the sensors' orientations ``*_quat`` are not copied: segment frames are recomputed from the points
      (``docs/frames.md``), so they follow DexTele's convention.
    * ``axes`` (``--axes``) replaces the assumed source axes: the arm points and the placed glove points are
      re-expressed in DexTele's axes first (:mod:`dextele.motion.axes`), then turned as above.

    Args:
        path: The HDF5 file.
        fps: Frame rate [Hz] (the files do not record one; recorded in ``meta.fps_assumed``).
        glove_frame: ``hd`` or ``torso`` (see above).
        axes: [3, 3] ``R_torso_src`` of the source's axes, or None for x forward, y left, z up.

    Returns:
        ``{word: Motion}`` in file order.
    """
    h5py = require("h5py", "io")
    path = Path(path)
    out = {}
    try:
        f = h5py.File(path, "r")
    except (OSError, FileNotFoundError) as exc:
        raise MotionError(f"{path}: cannot open as HDF5 ({exc}); expected a Sign-dataset .h5") from None
    with f:
        for word in f.keys():
            g = f[word]
            if not isinstance(g, h5py.Group):
                continue
            need = [f"{s}_{p}_pos" for s in "lr" for p in SIGN_PARTS] + [f"{s}_glove_pos" for s in "lr"]
            lacking = [k for k in need if k not in g]
            if lacking:
                raise MotionError(f"{path}: {word}/{lacking[0]}: missing dataset; expected {', '.join(need)}")
            keys = [k for k in g.keys() if k in need or k.endswith("_quat")]
            for k in keys:
                if not isinstance(g[k], h5py.Dataset) or g[k].dtype.kind not in "iuf":
                    raise MotionError(f"{path}: {word}/{k}: not a dataset of real numbers; expected float positions")
            nbytes = sum(g[k].size for k in keys) * 8
            if nbytes > max_input_bytes(MotionError):
                raise MotionError(over_cap(f"{path}: {word}", "datasets", nbytes, max_input_bytes(MotionError)))
            data = {k: np.asarray(g[k], dtype=float) for k in keys}
            for k in need:
                expected = (16, 3) if "glove" in k else (3,)
                if data[k].ndim != len(expected) + 1 or data[k].shape[1:] != expected:
                    raise MotionError(f"{path}: {word}/{k}: shape {list(data[k].shape)}; expected "
                                      f"[T, {', '.join(map(str, expected))}]")
                T = len(data[need[0]])
                if len(data[k]) != T or T == 0:
                    raise MotionError(f"{path}: {word}/{k}: {len(data[k])} frames, {need[0]} {T}; expected the "
                                      f"same T >= 1 in every dataset")
                check_coordinates(data[k] * SIGN_UNIT_M, f"{path}: {word}", k)
            out[word] = _sign_clip(path, word, data, _fps(fps, path), glove_frame, axes)
    if not out:
        raise MotionError(f"{path}: no sign-word groups; expected one HDF5 group per word")
    return out


def _sign_clip(path: Path, word: str, data: dict, fps: float, glove_frame: str,
               axes: np.ndarray | None) -> Motion:
    cm = SIGN_UNIT_M
    M = np.eye(3) if axes is None else axes
    arm_src = {s: np.stack([data[f"{s[0]}_{p}_pos"] for p in SIGN_PARTS], axis=1) * cm for s in SIDES}
    arm = {s: points_to_torso_axes(arm_src[s], M) for s in SIDES}
    mid = (arm["left"][:, 0] + arm["right"][:, 0]) / 2
    line = arm["left"][:, 0] - arm["right"][:, 0]
    yaw = np.arctan2(-line[:, 0], line[:, 1])  # turns the shoulder line onto +y
    R_src_torso = rot_z(yaw)
    arm_t, hand_t = {}, {}
    for side in SIDES:
        arm_t[side] = _to_torso(arm[side], mid, R_src_torso)
        glove = data[f"{side[0]}_glove_pos"] * cm
        if glove_frame == "hd":
            key = f"{side[0]}_hd_quat"
            if key not in data:
                raise MotionError(f"{path}: {word}/{key}: missing dataset; expected it with glove_frame='hd'")
            R_src_hd = quat_to_matrix(data[key])
            glove = np.einsum("tij,tpj->tpi", R_src_hd, glove)
        elif glove_frame != "torso":
            raise MotionError(f"{path}: glove_frame: {glove_frame!r}; expected 'hd' or 'torso'")
        hand_src = arm_src[side][:, 2:3] + _glove_to_21(glove)
        hand_t[side] = _to_torso(points_to_torso_axes(hand_src, M), mid, R_src_torso)
    meta = {"source": "sign-h5", "file": str(path), "word": word, "fps_assumed": fps, "axes": axes_text(M),
            "inferred": "DIP joints at 0.6 of PIP->tip; glove finger order from geometry"}
    return _assemble(fps, meta, arm_t, hand_t)


def _glove_to_21(glove: np.ndarray) -> np.ndarray:
    """[T, 16, 3] glove points (relative to the root) → [T, 21, 3] MediaPipe order (see :func:`read_sign_h5`)."""
    T = glove.shape[0]
    fingers = [glove[:, 3 * i: 3 * i + 3] for i in range(4)]
    thumb = glove[:, 12:16]
    d = [float(np.nanmedian(np.linalg.norm(f[:, 0] - thumb[:, 0], axis=-1))) for f in fingers]
    order = np.argsort(d)  # nearest the thumb first: index, middle, ring, pinky
    out = np.zeros((T, 21, 3))
    out[:, 1:5] = thumb
    for k, i in enumerate(order):
        mcp, pip, tip = fingers[i][:, 0], fingers[i][:, 1], fingers[i][:, 2]
        base = 5 + 4 * k
        out[:, base] = mcp
        out[:, base + 1] = pip
        out[:, base + 2] = pip + 0.6 * (tip - pip)
        out[:, base + 3] = tip
    return out


# --------------------------------------------------------------------------------------------------
# MediaPipe landmarks
# --------------------------------------------------------------------------------------------------
POSE = {"left": (11, 13, 15), "right": (12, 14, 16)}
POSE_HAND = {"left": (15, 17, 19, 21), "right": (16, 18, 20, 22)}  # wrist, pinky, index, thumb


def read_mediapipe(path: os.PathLike | str, max_gap: int = 5, min_visibility: float = 0.5) -> Motion:
    """Read MediaPipe world landmarks (the layout of ``dextele capture --landmarks-out``).

    Keys: ``pose_world_landmarks`` [T, 33, 3], ``pose_world_visibility`` [T, 33],
    ``left_/right_hand_world_landmarks`` [T, 21, 3] (hand-centred), ``fps``; NaN where nothing was detected.

    * Torso frame per frame from the landmarks themselves: y = left shoulder (11) − right shoulder (12),
      z = up (shoulder midpoint − hip midpoint when both hips are visible, else the camera's up, −y of
      MediaPipe's y-down axes), x = y × z (out of the chest); origin at the shoulder midpoint. This needs no
      assumption on the sign of MediaPipe's z (on the test video the chest normal comes out as −z_mp).
    * Arms: shoulder/elbow/wrist from the pose; an arm is missing where one of its landmarks has
      visibility < ``min_visibility``.
    * Hands: the hand world landmarks rotated by the same torso rotation and translated so the hand wrist
      sits on the pose wrist. Hand orientation from the 21 points; where the hand is missing but the arm is
      present, from the pose's hand points (wrist, pinky 17/18, index 19/20).
    * Gaps of at most ``max_gap`` frames are linearly interpolated; longer gaps stay missing.

    Args:
        path: The ``.npz``.
        max_gap: Longest gap [frames] that is interpolated.
        min_visibility: Pose visibility below which an arm landmark counts as missing.
    """
    path = Path(path)
    arrays = read_npz(path, MotionError, "MediaPipe landmarks (.npz)")
    return mediapipe_to_motion(arrays, str(path), max_gap=max_gap, min_visibility=min_visibility)


def mediapipe_to_motion(d: Mapping[str, np.ndarray], source: str, max_gap: int = 5,
                        min_visibility: float = 0.5, condition: bool = True) -> Motion:
    """MediaPipe landmark arrays (the keys of :func:`read_mediapipe`) -> Motion, without a file.

    Args:
        d: The arrays by key.
        source: Where they came from (error messages and ``meta["file"]``).
        max_gap: Longest gap [frames] that is interpolated.
        min_visibility: Pose visibility below which an arm landmark counts as missing.
        condition: Condition the clip (:func:`~dextele.motion.conditioning.condition_motion`); False for
            one live frame at a time, which a :class:`~dextele.motion.conditioning.StreamingConditioner`
            conditions causally instead.
    """
    path = source
    need = ("pose_world_landmarks", "left_hand_world_landmarks", "right_hand_world_landmarks")
    for key in need:
        if key not in d:
            raise MotionError(f"{path}: {key}: missing key; expected {', '.join(need)} (+ fps, pose_world_visibility)")
    pose = _numbers(d["pose_world_landmarks"], path, "pose_world_landmarks")
    if pose.ndim != 3 or pose.shape[1:] != (33, 3) or len(pose) == 0:
        raise MotionError(f"{path}: pose_world_landmarks: shape {list(pose.shape)}; expected [T, 33, 3], T >= 1")
    check_coordinates(pose, path, "pose_world_landmarks")
    T = len(pose)
    vis = _numbers(d["pose_world_visibility"], path, "pose_world_visibility") if "pose_world_visibility" in d \
        else np.ones((T, 33))
    if vis.shape != (T, 33):
        raise MotionError(f"{path}: pose_world_visibility: shape {list(vis.shape)}; expected [{T}, 33]")
    hand_raw = {}
    for side in SIDES:
        key = f"{side}_hand_world_landmarks"
        hand_raw[side] = _numbers(d[key], path, key)
        if hand_raw[side].shape != (T, 21, 3):
            raise MotionError(f"{path}: {key}: shape {list(hand_raw[side].shape)}; expected [{T}, 21, 3]")
        check_coordinates(hand_raw[side], path, key)
    fps = _fps(d["fps"], path) if "fps" in d else 30.0
    hips_ok = (vis[:, 23] > min_visibility) & (vis[:, 24] > min_visibility)
    up = np.where(hips_ok[:, None], (pose[:, 11] + pose[:, 12]) / 2 - (pose[:, 23] + pose[:, 24]) / 2,
                  np.array([0.0, -1.0, 0.0]))
    R = _torso_rotation(pose[:, 11], pose[:, 12], up)
    R = _fill_gaps(R, max_gap)
    mid = _fill_gaps((pose[:, 11] + pose[:, 12]) / 2, max_gap)
    arm, hand, R_hand = {}, {}, {}
    for side in SIDES:
        pts = pose[:, list(POSE[side])].copy()
        pts[(vis[:, list(POSE[side])] < min_visibility).any(-1)] = np.nan
        a = _fill_gaps(_to_torso(pts, mid, R), max_gap)
        hp = pose[:, list(POSE_HAND[side])].copy()
        hp[(vis[:, list(POSE_HAND[side])] < min_visibility).any(-1)] = np.nan
        hp = _fill_gaps(_to_torso(hp, mid, R), max_gap)
        x = unit_vector((hp[:, 1] + hp[:, 2]) / 2 - hp[:, 0])
        across = hp[:, 2] - hp[:, 1]
        y = unit_vector(across - np.sum(across * x, -1, keepdims=True) * x)
        R_hand[side] = np.stack([x, y, np.cross(x, y)], axis=-1)
        raw = hand_raw[side]
        local = np.einsum("tji,tpj->tpi", R, raw - raw[:, :1])  # torso axes, wrist at 0
        local = _fill_gaps(local, max_gap)
        arm[side] = a
        hand[side] = a[:, 2:3] + local
    meta = {"source": "mediapipe", "file": str(path), "max_gap": max_gap, "min_visibility": min_visibility}
    return _assemble(fps, meta, arm, hand, R_hand, view_axis=R[:, 2],  # MediaPipe z (depth) in torso axes
                     condition=condition)


# --------------------------------------------------------------------------------------------------
# BVH
# --------------------------------------------------------------------------------------------------
#: joint names of each arm point (compared without case and without a ``namespace:`` prefix such as Mixamo's
#: ``mixamorig:``); ``{side}``/``{s}`` stand for Left/Right and l/r
_BVH_ALIASES = {"shoulder": ("{side}Shoulder", "{side}Arm", "{side}UpperArm", "{s}_shoulder", "upperarm_{s}"),
                "elbow": ("{side}Elbow", "{side}ForeArm", "{side}LowerArm", "{s}_elbow", "lowerarm_{s}",
                          "forearm_{s}"),
                "wrist": ("{side}Wrist", "{side}Hand", "{s}_wrist", "hand_{s}")}


def _bvh_arm_joints(names: list[str], parents: list[int], path: Path) -> dict[str, list[int]]:
    """Indices of each side's shoulder, elbow and wrist joints in a BVH hierarchy.

    The elbow is the first of its names found; the shoulder is the nearest joint above the elbow with a
    shoulder name, the wrist the nearest below it with a wrist name. Names alone are ambiguous: in Mixamo,
    CMU and Xsens MVN skeletons ``LeftShoulder`` is the clavicle, above ``LeftArm``/``LeftUpperArm``, whose
    joint is the shoulder; in others (``LeftCollar`` → ``LeftShoulder``) it is the shoulder itself. A twist
    joint between (``LeftArmRoll``) is skipped."""
    key = [n.rsplit(":", 1)[-1].lower() for n in names]

    def chain(j: int, up: bool) -> list[int]:  # the joints above j, nearest first; or below it, breadth first
        if up:
            out = []
            while parents[j] >= 0:
                j = parents[j]
                out.append(j)
            return out
        out, level = [], [j]
        while level:
            level = [c for c in range(len(names)) if parents[c] in level]
            out += level
        return out

    joints = {}
    for side in SIDES:
        alias = {point: [a.format(side=side.capitalize(), s=side[0]).lower() for a in options]
                 for point, options in _BVH_ALIASES.items()}
        elbows = [key.index(a) for a in alias["elbow"] if a in key]
        if not elbows:
            raise MotionError(f"{path}: {side} elbow joint: none of {', '.join(alias['elbow'])} in the hierarchy; "
                              f"joints: {', '.join(names)}")
        elbow = elbows[0]
        found = []
        for point, up in (("shoulder", True), ("wrist", False)):
            near = [j for j in chain(elbow, up) if key[j] in alias[point]]
            if not near:
                raise MotionError(f"{path}: {side} {point} joint: none of {', '.join(alias[point])} "
                                  f"{'above' if up else 'below'} {names[elbow]} in the hierarchy; joints: "
                                  f"{', '.join(names)}")
            found.append(near[0])
        joints[side] = [found[0], elbow, found[1]]
    return joints


def read_bvh(path: os.PathLike | str, unit: float = 0.01, up_axis: str = "y",
             axes: np.ndarray | None = None) -> Motion:
    """Read arm joints from a BVH file (hands missing).

    The source axes have ``up_axis`` up; the torso frame per frame: y = left shoulder − right shoulder, z =
    the source up (orthogonalised), origin at the shoulder midpoint. The hand orientation comes from the
    wrist joint's rotation and the skeleton's rest pose (every channel 0): at rest the fingers continue the
    forearm and the palm faces down as far as the arm allows (:func:`_bvh_rest_hand`: palms down in a
    T-pose, towards the body in an A-pose), whichever way the person faces in the frames. Joint names
    (:func:`_bvh_arm_joints`): Xsens, Mixamo (``mixamorig:`` or any ``namespace:`` prefix), CMU, Unreal or SMPL
    style: ``LeftArm``/``LeftUpperArm``/
    ``LeftShoulder``/``upperarm_l``/``L_Shoulder``, ``LeftForeArm``/``LeftElbow``/``lowerarm_l``/``L_Elbow``,
    ``LeftHand``/``LeftWrist``/``hand_l``/``L_Wrist``, any case; where ``LeftShoulder`` is the clavicle above
    ``LeftArm``, the shoulder is ``LeftArm``.

    ``axes`` (``--axes``) replaces ``up_axis``: the joint positions and rotations are re-expressed in DexTele's
    axes (:mod:`dextele.motion.axes`) and z is up. As the torso faces where the shoulders say, only the up axis
    of the map changes the result (and its handedness, for a left-handed source).

    Args:
        path: The ``.bvh``.
        unit: Metres per BVH unit (default centimetres).
        up_axis: ``x``, ``y`` or ``z``.
        axes: [3, 3] ``R_torso_src`` of the source's axes, or None for ``up_axis``.
    """
    path = Path(path)
    names, parents, offsets, channels, frame_time, motion = _parse_bvh(path)
    fps = _fps(1.0 / frame_time, path, "MOTION: Frame Time (as fps)")
    with np.errstate(over="ignore", invalid="ignore"):  # absurd offsets are refused just below
        pos, rot = _bvh_fk(parents, offsets, channels, motion)
        pos = pos * unit
    check_coordinates(pos, str(path), "joint positions")
    if axes is not None:
        pos, rot, up_axis = points_to_torso_axes(pos, axes), rotations_to_torso_axes(rot, axes), "z"
    joints = _bvh_arm_joints(names, parents, path)
    up = np.zeros(3)
    up["xyz".index(up_axis)] = 1.0
    ls, rs = pos[:, joints["left"][0]], pos[:, joints["right"][0]]
    R = _torso_rotation(ls, rs, np.broadcast_to(up, ls.shape))
    mid = (ls + rs) / 2
    # the rest pose (every channel 0), in whose axes the joints' local frames lie
    rest = _bvh_fk(parents, offsets, channels, np.zeros((1, motion.shape[1])))[0][0]
    if axes is not None:
        rest = points_to_torso_axes(rest, axes)
    arm, hand, R_hand = {}, {}, {}
    T = len(pos)
    for side in SIDES:
        ids = joints[side]
        arm[side] = _to_torso(pos[:, ids], mid, R)
        R_world_hand = rot[:, ids[2]] @ _bvh_rest_hand(rest, joints, side, up)
        R_hand[side] = np.einsum("tji,tjk->tik", R, R_world_hand)
        hand[side] = np.full((T, 21, 3), np.nan)
    meta = {"source": "bvh", "file": str(path), "unit_m": unit,
            "joints": {s: [names[j] for j in joints[s]] for s in SIDES},
            "up": up_axis if axes is None else f"axes {axes_text(axes)}"}
    return _assemble(fps, meta, arm, hand, R_hand)


def _bvh_rest_hand(rest: np.ndarray, joints: dict, side: str, up: np.ndarray) -> np.ndarray:
    """[3, 3] the hand frame in the rest pose's axes (the wrist joint's local frame): x along the rest forearm
    (the fingers continue it), z the source's down (left hand: palmar) or up (right hand: dorsal) made
    orthogonal to it. A T-pose rest gives the palms down; an A-pose rest, palms towards the body. A forearm
    of zero length, or along the up axis, at rest falls back to a T-pose's: x away from the body along the
    shoulders."""
    z = -up if side == "left" else up
    x = rest[joints[side][2]] - rest[joints[side][1]]
    n = np.linalg.norm(x)
    z_perp = z - (z @ x) * x / n ** 2 if n > 0 else z
    if n == 0 or np.linalg.norm(z_perp) < 0.1:
        x = rest[joints[side][0]] - rest[joints["right" if side == "left" else "left"][0]]
        x, z_perp = x - (x @ up) * up, z
    x, z = unit_vector(x), unit_vector(z_perp)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def _parse_bvh(path: Path):
    cap = max_input_bytes(MotionError)
    try:
        if path.stat().st_size > cap:
            raise MotionError(over_cap(str(path), "BVH text", path.stat().st_size, cap))
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MotionError(f"{path}: cannot read ({exc}); expected a BVH text file") from None
    tokens = text.split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise MotionError(f"{path}: first word {tokens[0] if tokens else ''!r}; expected HIERARCHY (a BVH file)")
    names, parents, offsets, channels = [], [], [], []
    stack, i, last = [], 1, -1
    try:
        while tokens[i] != "MOTION":
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                names.append(tokens[i + 1])
                parents.append(stack[-1] if stack else -1)
                last = len(names) - 1
                channels.append([])
                offsets.append(np.zeros(3))
                i += 2
            elif tok == "End":
                names.append(f"{names[stack[-1]]}_end")
                parents.append(stack[-1])
                last = len(names) - 1
                channels.append([])
                offsets.append(np.zeros(3))
                i += 2
            elif tok == "{":
                stack.append(last)
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                offsets[last] = np.array([float(t) for t in tokens[i + 1:i + 4]])
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                channels[last] = tokens[i + 2:i + 2 + n]
                i += 2 + n
            else:
                raise MotionError(f"{path}: unexpected word {tok!r} in HIERARCHY")
        n_frames = int(tokens[i + 2])
        frame_time = float(tokens[i + 5])
        if not 0 < frame_time < np.inf:
            raise ValueError(f"Frame Time {tokens[i + 5]!r} is not a positive number of seconds")
        values = np.array(tokens[i + 6:], dtype=float)
    except (IndexError, ValueError) as exc:
        raise MotionError(f"{path}: malformed BVH ({exc}); expected HIERARCHY ... MOTION Frames: N Frame Time: dt") from None
    if not (np.isfinite(values).all() and all(np.isfinite(o).all() for o in offsets)):
        raise MotionError(f"{path}: non-finite number (nan or inf) in OFFSET or MOTION; expected finite values")
    width = sum(len(c) for c in channels)
    if values.size != n_frames * width or n_frames == 0:
        raise MotionError(f"{path}: MOTION: {values.size} values for {n_frames} frames × {width} channels; "
                          f"expected {n_frames * width}")
    return names, parents, np.stack(offsets), channels, frame_time, values.reshape(n_frames, width)


def _bvh_fk(parents, offsets, channels, motion):
    """Global joint positions [T, J, 3] and rotations [T, J, 3, 3] (rotations applied in channel order)."""
    T, J = motion.shape[0], len(parents)
    pos = np.zeros((T, J, 3))
    rot = np.zeros((T, J, 3, 3))
    col = 0
    fn = {"Xrotation": rot_x, "Yrotation": rot_y, "Zrotation": rot_z}
    for j in range(J):
        R = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        trans = np.zeros((T, 3))
        for ch in channels[j]:
            v = motion[:, col]
            col += 1
            if ch in fn:
                R = R @ fn[ch](np.deg2rad(v))
            else:
                trans[:, "XYZ".index(ch[0])] = v
        p = parents[j]
        if p < 0:
            pos[:, j] = offsets[j] + trans
            rot[:, j] = R
        else:
            pos[:, j] = pos[:, p] + np.einsum("tij,j->ti", rot[:, p], offsets[j]) + \
                np.einsum("tij,tj->ti", rot[:, p], trans)
            rot[:, j] = rot[:, p] @ R
    return pos, rot


# --------------------------------------------------------------------------------------------------
# 21-joint hand sequences (MANO / MediaPipe order)
# --------------------------------------------------------------------------------------------------
#: source axes → torso axes for a camera looking at the subject (x right, y down, z away from the camera)
CAMERA_TO_TORSO = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def motion_from_hand_joints(joints: np.ndarray, fps: float, side: str = "right",
                            R_torso_src: np.ndarray | None = None, source: str = "hand-joints") -> Motion:
    """A hand-only clip from 21-joint sequences (MANO/MediaPipe order, metres).

    The arms are missing. The hand keeps its motion relative to its first valid wrist position, rotated into
    torso axes by ``R_torso_src`` (default :data:`CAMERA_TO_TORSO`, camera-facing capture), and is placed
    with that first wrist at :data:`NOMINAL_WRIST`. The other hand is missing. Frames with any non-finite
    point, or whose points coincide (a zero fill for "not detected"), are missing.

    Args:
        joints: [T, 21, 3] points [m].
        fps: Frame rate [Hz].
        side: Which hand.
        R_torso_src: [3, 3] signed permutation or rotation from source to torso axes (``--axes``).
        source: ``meta.source``.
    """
    j = np.asarray(joints, dtype=float)
    if j.ndim != 3 or j.shape[1:] != (21, 3):
        raise MotionError(f"{source}: joints: shape {list(j.shape)}; expected [T, 21, 3]")
    check_coordinates(j, source, "joints")
    R = CAMERA_TO_TORSO if R_torso_src is None else np.asarray(R_torso_src, dtype=float)
    meta = {"source": source, "side": side, "R_torso_src": R.tolist(), "axes": axes_text(R)}
    # palm-flip repair looks along the camera's depth axis; torso x (the default) for other sources
    return hands_only_motion({side: j}, fps, R, meta, source, view_axis=R[:, 2] if R_torso_src is None else None)


def hands_only_motion(hands: dict[str, np.ndarray], fps: float, R_torso_src: np.ndarray, meta: dict,
                      source: str, view_axis: np.ndarray | None = None) -> Motion:
    """A clip of one or two hands without arms, from 21-point sequences in source coordinates.

    The hands keep their motion relative to an anchor: the mean of each given hand's first valid wrist,
    which is placed at the mean of those hands' :data:`NOMINAL_WRIST` (one hand: its first wrist at its
    nominal wrist; two hands: their distance and relative pose are kept). Points are rotated into torso axes
    by ``R_torso_src``. A hand not in ``hands`` is missing, and so is any frame with a non-finite point or
    whose points coincide.

    Args:
        hands: ``{side: [T, 21, 3]}`` points [m] in MediaPipe order, same T.
        fps: Frame rate [Hz].
        R_torso_src: [3, 3] source → torso axes.
        meta: The clip's ``meta``.
        source: The file, for error messages.
        view_axis: [3] viewing axis for palm-flip repair (:func:`~dextele.motion.conditioning.condition_motion`).
    """
    T = len(next(iter(hands.values())))
    clean, starts, nominal, fields = {}, [], [], {}
    for side, j in hands.items():
        j = np.asarray(j, dtype=float).copy()
        j[~np.isfinite(j).all(axis=(1, 2)) | _coincide(j)] = np.nan
        ok = np.flatnonzero(np.isfinite(j).all(axis=(1, 2)))
        if len(ok) == 0:
            raise MotionError(f"{source}: {side} hand joints: no finite frame; expected at least one")
        clean[side] = j
        starts.append(j[ok[0], 0])
        nominal.append(NOMINAL_WRIST[side])
    anchor, target = np.mean(starts, axis=0), np.mean(nominal, axis=0)
    for s in SIDES:
        fields[f"{s}_arm_pos"] = np.full((T, 3, 3), np.nan)
        fields[f"{s}_arm_quat"] = np.full((T, 3, 4), np.nan)
        fields[f"{s}_hand_pos"] = ((clean[s] - anchor) @ np.asarray(R_torso_src, dtype=float).T + target
                                   if s in clean else np.full((T, 21, 3), np.nan))
    return condition_motion(Motion(fps=fps, meta=meta, **fields), view_axis=view_axis)


def read_hand_pickle(path: os.PathLike | str, fps: float = 30.0, side: str = "right",
                     axes: np.ndarray | None = None) -> Motion:
    """A pickle or ``.npy`` holding 21-joint hand points: an array [T, 21, 3] or a list of [21, 3] arrays
    (e.g. dex-retargeting's MediaPipe ``human_joint_right.pkl``; camera axes unless ``axes`` [3, 3]
    ``R_torso_src`` says otherwise, see :func:`motion_from_hand_joints`). Pickles are read by
    :func:`load_data_pickle`."""
    path = Path(path)
    data = read_npy(path, MotionError, "hand joints [T, 21, 3]") if path.suffix.lower() == ".npy" \
        else load_data_pickle(path)
    return _hand_joints_motion(path, data, fps, side, axes)


def read_dexycb_pickle(path: os.PathLike | str, fps: float = 30.0, side: str = "right",
                       axes: np.ndarray | None = None) -> Motion:
    """The DexYCB sample pickle (``world_hand_joints`` [T, 21, 3] metres, MANO order).

    DexYCB's world frame is its calibrated camera rig's, not a body frame; its axes are taken as camera axes
    (:data:`CAMERA_TO_TORSO`) unless ``axes`` [3, 3] ``R_torso_src`` says otherwise. The file records no frame
    rate (DexYCB records at 30 fps). The pickle is read by :func:`load_data_pickle`.
    """
    path = Path(path)
    return _dexycb_motion(path, load_data_pickle(path), fps, side, axes)


def _hand_joints_motion(path: Path, data, fps: float, side: str, axes: np.ndarray | None = None) -> Motion:
    """:func:`read_hand_pickle` on already loaded ``data`` (an array or a list of [21, 3] arrays)."""
    expected = "expected [T, 21, 3] numbers or a list of [21, 3] arrays"
    if isinstance(data, (list, tuple)):
        if not data:
            raise MotionError(f"{path}: hand joints: an empty {type(data).__name__}; {expected}")
        frames = []
        for i, item in enumerate(data):
            try:
                frame = np.asarray(item)
            except ValueError:  # ragged nested lists
                frame = None
            if frame is None or frame.shape != (21, 3):
                got = f"shape {list(frame.shape)}" if frame is not None else "ragged"
                raise MotionError(f"{path}: hand joints: item {i} has {got}; {expected}")
            frames.append(frame)
        data = np.stack(frames)
    if not isinstance(data, np.ndarray):
        raise MotionError(f"{path}: hand joints: a {type(data).__name__}; {expected}")
    return motion_from_hand_joints(_numbers(data, str(path), "hand joints"), _fps(fps, path), side,
                                   R_torso_src=axes, source=str(path))


def _dexycb_motion(path: Path, data, fps: float, side: str, axes: np.ndarray | None = None) -> Motion:
    """:func:`read_dexycb_pickle` on already loaded ``data``."""
    if not isinstance(data, dict) or "world_hand_joints" not in data:
        keys = ", ".join(map(str, data.keys())) if isinstance(data, dict) else type(data).__name__
        raise MotionError(f"{path}: world_hand_joints: missing; expected the DexYCB sample layout (got {keys})")
    joints = data["world_hand_joints"]
    if not isinstance(joints, np.ndarray):
        raise MotionError(f"{path}: world_hand_joints: a {type(joints).__name__}; expected an array [T, 21, 3]")
    m = motion_from_hand_joints(_numbers(joints, str(path), "world_hand_joints"), _fps(fps, path), side,
                                R_torso_src=axes, source=str(path))
    return m.replace(meta=m.meta | {"source": "dexycb", "file": str(path), "fps_assumed": fps})


def _numbers(value, source: str, key: str) -> np.ndarray:
    """``value`` as a float array, or a MotionError unless it holds real numbers (ints or floats)."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise MotionError(f"{source}: {key}: dtype {arr.dtype}; expected real numbers")
    return arr.astype(float)


def _fps(value, path: Path | str, key: str = "fps") -> float:
    """A frame rate [Hz] within :data:`~dextele.motion.format.FPS_RANGE`, or a MotionError naming ``path``."""
    arr = np.asarray(value)
    if arr.ndim != 0 or arr.dtype.kind not in "iuf":
        raise MotionError(f"{path}: {key}: got shape {list(arr.shape)} dtype {arr.dtype}; expected a real scalar [Hz]")
    fps = float(arr)
    if not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise MotionError(f"{path}: {key}: got {fps:g}; expected {FPS_RANGE[0]:g} <= fps <= {FPS_RANGE[1]:g} [Hz]")
    return fps


# --------------------------------------------------------------------------------------------------
# GRAB-style MANO pickles
# --------------------------------------------------------------------------------------------------
#: MANO's 16 joints in its own order (wrist; index, middle, pinky, ring, thumb × 3, base first: the order of
#: its joint regressor, which smplx's MANO layer returns) followed by the 5 fingertips in the order smplx and
#: manopth add them (thumb, index, middle, ring, pinky): the source index of each MediaPipe/MANO-21 slot
MANO16_TIPS_TO_21 = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
#: SMPL-X body joints of the arms: shoulder, elbow, wrist (SMPL-X's joint order: 16/17 shoulders,
#: 18/19 elbows, 20/21 wrists, left first)
SMPLX_ARM = {"left": (16, 18, 20), "right": (17, 19, 21)}
#: frame rate assumed when a GRAB-style file records no ``framerate`` [Hz] (GRAB's motion capture rate)
GRAB_FPS = 120.0
GRAB_HANDS = {"left": "lhand", "right": "rhand"}


def read_grab_pickle(path: os.PathLike | str, fps: float | None = None, axes: np.ndarray | None = None) -> Motion:
    """A GRAB-style pickle: MANO hand joints of ``lhand`` / ``rhand``, optionally SMPL-X body joints.

    GRAB (Taheri et al., ECCV 2020) stores per sequence the MANO parameters of each hand under
    ``lhand`` / ``rhand`` → ``params`` (``global_orient`` [T, 3] axis-angle, ``hand_pose``, ``transl`` [T, 3],
    ``fullpose`` [T, 45]), the SMPL-X body under ``body``, and the capture rate as ``framerate``; its world
    frame has z up. The joints come from running the MANO (and SMPL-X) model on those parameters, which
    DexTele does not ship, so this reader takes the exported joints:

    * ``lhand`` / ``rhand`` (at least one): a dict with ``joints`` [T, 21, 3] in MANO-21 order (what manopth
      and manotorch return, the same as DexTele's: 0 wrist, 1–4 thumb CMC…tip, 5–8 index MCP…tip, 9–12
      middle, 13–16 ring, 17–20 pinky), or ``joints`` [T, 16, 3] in MANO's own order (what smplx's MANO layer
      returns: wrist, then index, middle, pinky, ring, thumb, three joints each, base first) with ``tips``
      [T, 5, 3] (thumb, index, middle, ring, pinky tips), reordered by :data:`MANO16_TIPS_TO_21`. Metres,
      world frame. ``params`` may be there too; it is not needed, as the hand frame comes from the points
      (``docs/frames.md``) and MANO's ``transl`` is not the wrist's position.
    * ``body`` (optional): a dict with ``joints`` [T, J >= 22, 3], SMPL-X joint order (:data:`SMPLX_ARM`).
      With it the torso frame is the usual one (y = left − right shoulder, z = up made orthogonal, origin at
      the shoulder midpoint) and the hands keep their place; an arm is present only in frames where its hand
      is (the hand slot of ``*_arm_quat`` needs the hand frame). Without it the arms are missing and the hands
      keep their motion and their relative pose, placed as :func:`hands_only_motion` says.
    * ``framerate`` [Hz] (optional): the frame rate; missing, ``fps`` or :data:`GRAB_FPS` (in
      ``meta.fps_assumed``).
    * Axes: GRAB's world is z up; its forward depends on where the subject stood, so without a body the
      hands keep the world's x as forward. ``axes`` [3, 3] ``R_torso_src`` (``--axes``) says otherwise.

    Args:
        path: The pickle (read by :func:`load_data_pickle`).
        fps: Frame rate [Hz]; overrides ``framerate``.
        axes: [3, 3] ``R_torso_src`` of the source's axes, or None for x, y, z (z up).
    """
    path = Path(path)
    return _grab_motion(path, load_data_pickle(path), fps, axes)


def _grab_motion(path: Path, data, fps: float | None, axes: np.ndarray | None) -> Motion:
    """:func:`read_grab_pickle` on already loaded ``data``."""
    if not isinstance(data, dict) or not any(k in data for k in GRAB_HANDS.values()):
        got = ", ".join(map(str, data)) if isinstance(data, dict) else type(data).__name__
        raise MotionError(f"{path}: lhand/rhand: missing; expected the GRAB layout, a dict with lhand and/or "
                          f"rhand (got {got})")
    M = np.eye(3) if axes is None else axes
    hands, layouts = {}, {}
    for side, key in GRAB_HANDS.items():
        if key in data:
            hands[side], layouts[side] = _grab_hand(path, data[key], key)
    body = None
    if "body" in data:
        body = _grab_array(path, data["body"], "body", "joints")
        if body.ndim != 3 or body.shape[1] < 22 or body.shape[2] != 3:
            raise MotionError(f"{path}: body/joints: shape {list(body.shape)}; expected [T, J >= 22, 3] "
                              f"(SMPL-X joint order)")
    lengths = {f"{GRAB_HANDS[s]}/joints": len(h) for s, h in hands.items()} | (
        {"body/joints": len(body)} if body is not None else {})
    if len(set(lengths.values())) != 1 or 0 in lengths.values():
        listed = ", ".join(f"{k} {n}" for k, n in lengths.items())
        raise MotionError(f"{path}: frames: {listed}; expected the same T >= 1 in every array")
    recorded = "framerate" in data
    rate = _fps(data["framerate"], path, "framerate") if recorded and fps is None else _fps(fps or GRAB_FPS, path)
    meta = {"source": "grab", "file": str(path), "axes": axes_text(M),
            "hands": {s: layouts.get(s) for s in SIDES}, "body": body is not None}
    if fps is None and not recorded:
        meta["fps_assumed"] = rate
    if body is None:
        return hands_only_motion(hands, rate, M, meta, str(path))
    pts = points_to_torso_axes(body, M)
    ls, rs = pts[:, SMPLX_ARM["left"][0]], pts[:, SMPLX_ARM["right"][0]]
    R = _torso_rotation(ls, rs, np.broadcast_to(np.array([0.0, 0.0, 1.0]), ls.shape))
    mid = (ls + rs) / 2
    T = len(pts)
    arm = {s: _to_torso(pts[:, list(SMPLX_ARM[s])], mid, R) for s in SIDES}
    hand = {s: _to_torso(points_to_torso_axes(hands[s], M), mid, R) if s in hands
            else np.full((T, 21, 3), np.nan) for s in SIDES}
    return _assemble(rate, meta, arm, hand)


def _grab_hand(path: Path, hand, key: str) -> tuple[np.ndarray, str]:
    """``([T, 21, 3] points in MediaPipe order, layout name)`` of one GRAB-style hand dict."""
    joints = _grab_array(path, hand, key, "joints")
    if joints.ndim == 3 and joints.shape[1:] == (21, 3):
        return joints, "mano21"
    if joints.ndim == 3 and joints.shape[1:] == (16, 3):
        if "tips" not in hand:
            raise MotionError(f"{path}: {key}/tips: missing; expected the 5 fingertips [T, 5, 3] (thumb, index, "
                              f"middle, ring, pinky) with 16 MANO joints")
        tips = _grab_array(path, hand, key, "tips")
        if tips.shape != (len(joints), 5, 3):
            raise MotionError(f"{path}: {key}/tips: shape {list(tips.shape)}; expected [{len(joints)}, 5, 3] "
                              f"(thumb, index, middle, ring, pinky)")
        return np.concatenate([joints, tips], axis=1)[:, list(MANO16_TIPS_TO_21)], "mano16+tips"
    raise MotionError(f"{path}: {key}/joints: shape {list(joints.shape)}; expected [T, 21, 3] (MANO-21 order) "
                      f"or [T, 16, 3] (MANO's order) with {key}/tips [T, 5, 3]")


def _grab_array(path: Path, parent, key: str, name: str) -> np.ndarray:
    """``parent[name]`` as a float array of checked coordinates, or a MotionError naming ``key/name``."""
    if not isinstance(parent, dict):
        raise MotionError(f"{path}: {key}: a {type(parent).__name__}; expected a dict with {name}")
    if name not in parent:
        hint = (" (GRAB's own sequences hold MANO parameters only: export the joints with the MANO model first)"
                if name == "joints" else "")
        raise MotionError(f"{path}: {key}/{name}: missing; expected an array of points [m]{hint}")
    if not isinstance(parent[name], np.ndarray):
        raise MotionError(f"{path}: {key}/{name}: a {type(parent[name]).__name__}; expected a numpy array")
    arr = _numbers(parent[name], str(path), f"{key}/{name}")
    check_coordinates(arr, str(path), f"{key}/{name}")
    return arr


# --------------------------------------------------------------------------------------------------
# Data-only pickles
# --------------------------------------------------------------------------------------------------
try:
    from numpy._core import multiarray as _np_multiarray
except ImportError:  # numpy < 2
    from numpy.core import multiarray as _np_multiarray

#: deepest nesting of containers accepted in a pickle (the datasets hold a dict of lists of arrays)
MAX_PICKLE_DEPTH = 16
#: an array's stand-in class: ``numpy.ndarray`` may be named only as the type that ``_reconstruct`` builds
_NDARRAY = object()


def _reconstruct(subtype, shape, dtype):
    """``numpy``'s array reconstructor, for plain arrays of at most one element (pickles ask for ``(0,)``;
    the data comes with the state that follows)."""
    if subtype is not _NDARRAY or not isinstance(shape, tuple) or len(shape) != 1 or shape[0] not in (0, 1):
        raise pickle.UnpicklingError(f"_reconstruct({shape!r}): expected a plain numpy array of shape (0,)")
    return _np_multiarray._reconstruct(np.ndarray, shape, dtype)


def _latin1(text, encoding):
    """``_codecs.encode`` as protocol-2 pickles use it for bytes (``latin1`` only)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"_codecs.encode(..., {encoding!r}): expected latin1 text")
    return text.encode("latin1")


#: every global a motion pickle may name, and what it resolves to
PICKLE_GLOBALS = {
    **NUMPY_BUFFER_GLOBALS,
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "scalar"): _np_multiarray.scalar,
    ("numpy.core.multiarray", "scalar"): _np_multiarray.scalar,
    ("_codecs", "encode"): _latin1,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("collections", "OrderedDict"): dict,
}


def load_data_pickle(path: os.PathLike | str):
    """Unpickle a motion data file, running no code from it.

    Policy (``docs/frames.md``): a pickle may hold only numpy arrays (numeric or text), numpy scalars and
    dtypes, and built-in containers and scalars (dict, list, tuple, set, str, bytes, int, float, bool,
    None). Any other global (a class, a function such as ``os.system``) is refused before it is resolved,
    with its name. Also refused: files over the input cap (:func:`dextele.io.max_input_bytes`), memo
    indices a pickle of that size cannot have (the C unpickler would allocate for them), nesting deeper than
    :data:`MAX_PICKLE_DEPTH`, reference cycles, and object arrays.

    Args:
        path: The pickle.

    Returns:
        The unpickled data.

    Raises:
        MotionError: one line naming the file and the reason.
    """
    path = Path(path)
    cap = max_input_bytes(MotionError)
    try:
        size = path.stat().st_size
        if size > cap:
            raise MotionError(over_cap(str(path), "pickle", size, cap))
        raw = path.read_bytes()
    except FileNotFoundError:
        raise MotionError(f"{path}: no such file; expected a pickle") from None
    except OSError as exc:
        raise MotionError(f"{path}: cannot read ({exc.strerror or exc}); expected a pickle") from None
    expected = "expected a pickle of numpy arrays and built-in containers"
    try:
        data = unpickle_allowed(raw, PICKLE_GLOBALS)
    except DisallowedGlobal as exc:
        raise MotionError(f"{path}: pickle: disallowed global {exc}; expected only numpy arrays, numpy scalars "
                          f"and built-in containers (see docs/frames.md)") from None
    except Exception as exc:  # noqa: BLE001 - only allow-listed callables run, so any failure means "not data"
        reason = str(exc).splitlines()[0] if str(exc) else ""
        raise MotionError(f"{path}: cannot unpickle ({type(exc).__name__}: {reason}); {expected}") from None
    _check_pickled(data, path)
    return data


def _check_pickled(root, path: Path) -> None:
    """Refuse unpickled data that nests too deeply, contains itself, holds object arrays, or would expand
    past the input cap when turned into arrays (shared references count once per use, as numpy copies
    them)."""
    cap = max_input_bytes(MotionError)
    numbers: dict[int, int] = {}  # id -> how many numbers the object expands to
    open_ids: set[int] = set()  # containers on the current path
    stack = [(root, 0)]
    while stack:
        obj, depth = stack[-1]
        if id(obj) in numbers:
            stack.pop()
            continue
        if isinstance(obj, dict):
            children = list(obj.values())
        elif isinstance(obj, (list, tuple, set, frozenset)):
            children = list(obj)
        else:
            if isinstance(obj, np.ndarray) and obj.dtype.hasobject:
                raise MotionError(f"{path}: pickle: an array of Python objects; expected numeric arrays")
            numbers[id(obj)] = obj.size if isinstance(obj, np.ndarray) else 1
            stack.pop()
            continue
        if id(obj) not in open_ids:
            if depth >= MAX_PICKLE_DEPTH:
                raise MotionError(f"{path}: pickle: containers nested deeper than {MAX_PICKLE_DEPTH}; expected "
                                  f"a dict or list of arrays")
            open_ids.add(id(obj))
            for child in children:
                if id(child) in open_ids:
                    raise MotionError(f"{path}: pickle: a container holds itself; expected plain data")
                if id(child) not in numbers:
                    stack.append((child, depth + 1))
            continue
        open_ids.discard(id(obj))
        numbers[id(obj)] = sum(numbers[id(c)] for c in children)
        if numbers[id(obj)] * 8 > cap:
            raise MotionError(over_cap(str(path), "pickle, as float64 arrays,", numbers[id(obj)] * 8, cap))
        stack.pop()


# --------------------------------------------------------------------------------------------------
class MotionReader:
    """A human-motion file format (registered through the ``dextele_motion_readers`` hook).

    Subclasses set :attr:`suffixes` and implement :meth:`read`; :meth:`claims` decides between readers that
    share an extension (by default a reader takes every file with one of its suffixes). A reader whose source
    axes are a convention rather than a fact of the file sets :attr:`source_axes` and takes ``axes``.
    """

    suffixes: tuple[str, ...] = ()
    """File extensions it reads, lower case with the dot (``(".bvh",)``)."""

    source_axes: str | None = None
    """The source axes the reader assumes, as ``--axes`` text (:mod:`dextele.motion.axes`), when ``--axes``
    can replace them; None when the reader takes no ``--axes`` (its frame comes from the data itself)."""

    def claims(self, path: Path) -> bool:
        """Whether this reader is the one for ``path``: a cheap look at the file that raises nothing."""
        return True

    def read(self, path: Path, fps: float | None = None, side: str = "right",
             axes: np.ndarray | None = None) -> dict[str, Motion]:
        """``{clip name: Motion}`` of the file (``fps`` for formats that record none; ``side``: the hand of a
        hand-only format; ``axes``: [3, 3] ``R_torso_src`` replacing :attr:`source_axes`, passed only when
        ``--axes`` is given and :attr:`source_axes` is set). Bad input raises
        :class:`~dextele.errors.MotionError` (one line: file, field)."""
        raise NotImplementedError


class SignReader(MotionReader):
    """Sign-dataset HDF5: one clip per sign word (:func:`read_sign_h5`)."""

    suffixes = (".h5", ".hdf5")
    source_axes = "x,y,z"

    def read(self, path, fps=None, side="right", axes=None):
        return read_sign_h5(path, fps=fps or 30.0, axes=axes)


class MediaPipeReader(MotionReader):
    """MediaPipe world landmarks ``.npz`` (:func:`read_mediapipe`; ``capture --landmarks-out``). Takes no
    ``--axes``: the torso frame comes from the landmarks."""

    suffixes = (".npz",)

    def read(self, path, fps=None, side="right", axes=None):
        m = read_mediapipe(path)
        return {Path(path).stem: m if fps is None else m.replace(fps=fps)}


class BvhReader(MotionReader):
    """BVH arm joints (:func:`read_bvh`); y up (Mixamo: z out of the chest, x to the left)."""

    suffixes = (".bvh",)
    source_axes = "z,x,y"

    def read(self, path, fps=None, side="right", axes=None):
        m = read_bvh(path, axes=axes)
        return {Path(path).stem: m if fps is None else m.replace(fps=fps)}


class HandJointsReader(MotionReader):
    """21-joint hand points [T, 21, 3] in a pickle or ``.npy`` (:func:`read_hand_pickle`); camera axes."""

    suffixes = (".pkl", ".pickle", ".npy")
    source_axes = "-z,x,-y"

    def claims(self, path: Path) -> bool:
        if Path(path).suffix.lower() == ".npy":
            return True
        try:
            return not isinstance(_pickle_once(path), dict)
        except MotionError:
            return True  # a broken pickle: this reader (the last for .pkl) says why

    def read(self, path, fps=None, side="right", axes=None):
        path = Path(path)
        if path.suffix.lower() == ".npy":
            return {path.stem: read_hand_pickle(path, fps=fps or 30.0, side=side, axes=axes)}
        return {path.stem: _hand_joints_motion(path, _pickle_once(path, keep=False), fps or 30.0, side, axes)}


class DexYCBReader(MotionReader):
    """The DexYCB sample pickle, a dict with ``world_hand_joints`` (:func:`read_dexycb_pickle`); camera axes."""

    suffixes = (".pkl", ".pickle")
    source_axes = "-z,x,-y"

    def claims(self, path: Path) -> bool:
        try:
            return isinstance(_pickle_once(path), dict)
        except MotionError:
            return False

    def read(self, path, fps=None, side="right", axes=None):
        path = Path(path)
        return {path.stem: _dexycb_motion(path, _pickle_once(path, keep=False), fps or 30.0, side, axes)}


class GrabReader(MotionReader):
    """A GRAB-style pickle, a dict with ``lhand`` / ``rhand`` MANO joints (:func:`read_grab_pickle`); z up."""

    suffixes = (".pkl", ".pickle")
    source_axes = "x,y,z"

    def claims(self, path: Path) -> bool:
        try:
            data = _pickle_once(path)
        except MotionError:
            return False
        return isinstance(data, dict) and any(k in data for k in GRAB_HANDS.values())

    def read(self, path, fps=None, side="right", axes=None):
        path = Path(path)
        return {path.stem: _grab_motion(path, _pickle_once(path, keep=False), fps, axes)}


_PICKLE_CACHE: dict = {}


def _pickle_once(path, keep: bool = True) -> object:
    """:func:`load_data_pickle` of ``path``, kept (``keep``) for the next call on the same unchanged file, so
    a reader's ``claims`` and ``read`` unpickle it once; ``read`` takes it out (``keep=False``), so no file's
    data outlives its reading."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return load_data_pickle(path)  # its own one-line error
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    data = _PICKLE_CACHE.pop(key) if key in _PICKLE_CACHE else load_data_pickle(path)
    _PICKLE_CACHE.clear()
    if keep:
        _PICKLE_CACHE[key] = data
    return data


def motion_readers() -> dict[str, MotionReader]:
    """Every registered reader, by name: third parties' first (a plugin's reader of a shared extension is
    asked before the built-ins), then the built-ins in registration order (the most general last)."""
    from dextele.plugins import get_registry

    entries = list(get_registry().entries["motion_reader"].items())
    ordered = [e for e in entries if e[1].origin != "builtin"] + [e for e in entries if e[1].origin == "builtin"]
    return {name: info.value() for name, info in ordered}  # ``value`` is the class: one instance each


def reader_for(path: os.PathLike | str, kind: str = "auto") -> MotionReader:
    """The reader of ``path``: the one named ``kind``, or (``auto``) the first reader of
    :func:`motion_readers` with the file's extension that claims it (the last such reader without asking).

    Raises:
        MotionError: no such reader, or none has this extension (the line lists what is registered).
    """
    path = Path(path)
    readers = motion_readers()
    if kind != "auto":
        if kind not in readers:
            raise MotionError(f"{path}: --from {kind!r}: unknown; expected auto, {', '.join(readers)}")
        return readers[kind]
    suffix = path.suffix.lower()
    candidates = [r for r in readers.values() if suffix in r.suffixes]
    if not candidates:
        known = sorted({x for r in readers.values() for x in r.suffixes})
        raise MotionError(f"{path}: cannot tell the layout from the extension {suffix!r}; expected one of "
                          f"{', '.join(known)}, or pass --from {'|'.join(readers)}")
    for reader in candidates[:-1]:
        if reader.claims(path):
            return reader
    return candidates[-1]  # the last candidate reads the file, or says in its own words why it cannot


def read_any(path: os.PathLike | str, kind: str = "auto", fps: float | None = None, side: str = "right",
             axes: str | None = None) -> dict[str, Motion]:
    """Read any registered layout into ``{name: Motion}``.

    Args:
        path: The file.
        kind: A reader's name, or ``auto`` to pick by extension and content (``dextele plugins`` lists them).
        fps: Frame rate [Hz] for formats that record none (or to override theirs).
        side: The hand of a hand-only format.
        axes: ``--axes`` text (:mod:`dextele.motion.axes`) replacing the reader's assumed source axes.

    Raises:
        MotionError: bad input, or ``axes`` given for a reader that takes none.
    """
    path = Path(path)
    reader = reader_for(path, kind)
    if axes is None:
        return reader.read(path, fps=fps, side=side)
    R_torso_src = parse_axes(axes)
    if reader.source_axes is None:
        name = next((n for n, r in motion_readers().items() if type(r) is type(reader)), type(reader).__name__)
        raise MotionError(f"{path}: --axes {axes}: the {name} reader builds its frame from the data and takes "
                          f"no source axes; expected no --axes for this file")
    clips = reader.read(path, fps=fps, side=side, axes=R_torso_src)
    if is_left_handed(R_torso_src):
        clips = {n: m.replace(meta=m.meta | {"source_handedness": "left"}) for n, m in clips.items()}
    return clips
