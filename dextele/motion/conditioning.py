"""Input conditioning of human motion: hand-frame continuity, keypoint outliers, short gaps, One-Euro.

Every reader (:mod:`dextele.motion.readers`) passes its clip through :func:`condition_motion`; live capture
runs :class:`StreamingConditioner` one frame at a time. Both share one causal detector per side, so a frame
is judged only against the frames before it; they differ in how they repair (offline: interpolation across
the rejected frames; streaming: the last accepted values held). ``docs/conditioning.md`` describes the steps,
thresholds and what ``dextele motion info`` reports.

Steps, per side and frame:

1. **Hand-frame continuity.** The hand frame (``skeleton.hand_frames``, or ``*_arm_quat[:, 2]`` where the
   hand points are missing) is compared with the last accepted one; its angular rate is the rotation angle
   between the two divided by their time apart. Above ``max_hand_rate`` [rad/s] the frame is implausible.
   MediaPipe's hand world landmarks are estimated from one image and their depth is ambiguous: the hand
   mirrored through the plane through the wrist perpendicular to the viewing axis projects to the same
   image. That mirror image is the *flip candidate*; if its hand frame is within ``max_hand_rate`` of the
   reference and its fingers point no further than ``max_wrist_angle`` from the forearm, the hand points
   are replaced by it (reason ``hand_flip``). Otherwise the whole hand frame is rejected (``hand_jump``)
   and filled like a gap.
2. **Keypoint outliers.** Each bone (parent → child of the hand's 20 bones and the arm's upper arm and
   forearm) is compared with its last accepted vector; a bone whose vector moved by more than
   ``(outlier_speed + rate * length) * age / fps`` [m] is violated (``rate``: ``outlier_bone_rate`` for
   fingers, ``outlier_arm_rate`` for the arm). A point is an outlier
   (``keypoint_outlier``) when every bone at it is violated (a leaf: its one bone, unless its parent is the
   outlier). The shoulder is never one: it defines the torso frame.
3. **Gap filling.** Rejected points and frames, and missing part-frames of at most ``max_gap`` frames
   between two valid ones, are linearly interpolated (:func:`fill_gaps`; ``gap_filled`` counts the filled
   part-frames that were missing in the input). Longer runs stay missing.
4. **One-Euro filter** (optional, off for files, on for live capture): :class:`~dextele.motion.filters.
   OneEuroFilter` on every point, after the repairs so that a flip is not smeared into its neighbours.

A reference is trusted only after two consecutive consistent frames (so a wrong first frame after a gap
is not enforced on the correct ones that follow), and it expires after ``max_gap + 1`` frames without an
accepted one (the next frame is then accepted as it is).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dextele.geometry import matrix_to_quat, quat_to_matrix, rotation_angle
from dextele.motion.filters import OneEuroFilter
from dextele.motion.format import SIDES, Motion
from dextele.motion.skeleton import arm_frames, hand_frames, unit

#: parent of each of the 21 hand points (MediaPipe order; the wrist 0 is the root)
HAND_PARENT = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)
#: parent of shoulder, elbow, wrist
ARM_PARENT = (-1, 0, 1)
#: the viewing axis in the torso frame when the source does not give one: a camera in front of the subject
DEFAULT_VIEW_AXIS = np.array([1.0, 0.0, 0.0])
#: reasons counted in ``meta["conditioning"]["counts"]``
REASONS = ("hand_flip", "hand_jump", "keypoint_outlier", "gap_filled")
_TRUSTED = 2  # consecutive consistent frames before a reference is enforced


@dataclass(frozen=True)
class OneEuroParams:
    """One-Euro filter parameters for positions in metres (see :class:`~dextele.motion.filters.OneEuroFilter`).

    The defaults (1 Hz, 40 Hz per m/s, 1 Hz) at 30 fps: a still point is smoothed with a 160 ms time
    constant; at 0.1 m/s the cutoff is 5 Hz and the lag 1.0 frame (3 mm); at 1 m/s 41 Hz and 0.1 frame.
    On synthetic clips with 6 / 10 mm of white noise they cut the hand-point error from 6.0 / 10.0 to
    4.9 / 7.4 mm RMS; beta = 10 (the earlier capture default) lags so much on hand motion that the error
    grows at low noise (3 mm: 3.0 -> 6.5 mm).

    Attributes:
        min_cutoff: Cutoff at rest [Hz].
        beta: Speed coefficient [Hz per m/s].
        d_cutoff: Cutoff of the speed estimate [Hz].
    """

    min_cutoff: float = 1.0
    beta: float = 40.0
    d_cutoff: float = 1.0

    def make(self) -> OneEuroFilter:
        """A fresh filter with these parameters."""
        return OneEuroFilter(self.min_cutoff, self.beta, self.d_cutoff)


@dataclass(frozen=True)
class ConditioningParams:
    """Thresholds of the conditioning steps (module docstring).

    Attributes:
        max_hand_rate: Hand-frame angular rate above which a frame is implausible [rad/s]. 25 rad/s is
            1.6x the fastest hand rotation measured on the real clips (14 rad/s, MediaPipe at 30 fps) and
            above fast human wrist pronation; 0.83 rad (48 deg) per frame at 30 fps.
        max_wrist_angle: Largest angle between the forearm and wrist → middle MCP for a flip candidate [rad]
            (wrist flexion/extension is at most about 80 deg; 100 deg leaves margin for estimation error).
        outlier_speed: Speed of a point relative to its parent always allowed [m/s].
        outlier_bone_rate: Finger bone angular rate always allowed, times the bone length [rad/s].
        outlier_arm_rate: The same for the upper arm and forearm [rad/s] (fast reaching stays under 10).
        max_gap: Longest run of missing frames that is interpolated [frames]; also the age after which a
            reference expires.
    """

    max_hand_rate: float = 25.0
    max_wrist_angle: float = np.deg2rad(100.0)
    outlier_speed: float = 0.9
    outlier_bone_rate: float = 30.0
    outlier_arm_rate: float = 15.0
    max_gap: int = 5


def fill_gaps(x: np.ndarray, max_gap: int) -> np.ndarray:
    """Linearly interpolate short runs of missing frames.

    Args:
        x: [T, ...] values; a frame with any non-finite value is missing.
        max_gap: Longest run [frames] between two valid frames that is filled.

    Returns:
        [T, ...] copy: runs of at most ``max_gap`` frames filled; longer runs and runs at the ends whole-frame
        NaN.
    """
    x = np.array(x, dtype=float)
    ok = np.isfinite(x).reshape(len(x), -1).all(-1)
    idx = np.flatnonzero(ok)
    for a, b in zip(idx[:-1], idx[1:]):
        gap = b - a - 1
        if 0 < gap <= max_gap:
            w = (np.arange(1, gap + 1) / (gap + 1)).reshape((-1,) + (1,) * (x.ndim - 1))
            x[a + 1:b] = x[a] * (1 - w) + x[b] * w
    x[~np.isfinite(x).reshape(len(x), -1).all(-1)] = np.nan
    return x


def hand_angular_rate(R_torso_hand: np.ndarray, fps: float) -> np.ndarray:
    """Angular rate [rad/s] [T - 1] between consecutive hand frames [T, 3, 3] (NaN across missing frames)."""
    return rotation_angle(R_torso_hand[:-1], R_torso_hand[1:]) * fps


def mirror_hand(hand_pos: np.ndarray, view_axis: np.ndarray) -> np.ndarray:
    """The hand mirrored through the plane through its wrist perpendicular to the viewing axis.

    Args:
        hand_pos: [..., 21, 3] points [m].
        view_axis: [..., 3] viewing axis (any length, any sign).

    Returns:
        [..., 21, 3] mirrored points (the wrist stays where it is).
    """
    c = unit(np.asarray(view_axis, dtype=float))[..., None, :]
    rel = hand_pos - hand_pos[..., :1, :]
    return hand_pos - 2.0 * np.sum(rel * c, axis=-1, keepdims=True) * c


class _Reference:
    """Last accepted values of a set of vectors [N, ...], their age [frames] and trust (consecutive hits)."""

    def __init__(self, shape: tuple[int, ...]):
        self.value = np.full(shape, np.nan)
        self.age = np.zeros(shape[0], dtype=int)
        self.run = np.zeros(shape[0], dtype=int)

    def active(self, max_age: int) -> np.ndarray:
        """bool [N]: references that are enforced (trusted and not expired)."""
        return (self.run >= _TRUSTED) & (self.age <= max_age)

    def update(self, new: np.ndarray, accepted: np.ndarray, consistent: np.ndarray) -> None:
        """Accept ``new`` where ``accepted`` (a consistent one extends the trust, another restarts it)."""
        self.age += 1
        self.run = np.where(accepted, np.where(consistent, self.run + 1, 1), self.run)
        self.value[accepted] = new[accepted]
        self.age[accepted] = 1


class _SideDetector:
    """The causal detector of one side: hand-frame continuity and keypoint outliers, frame by frame."""

    def __init__(self, params: ConditioningParams, fps: float):
        self.p, self.fps = params, float(fps)
        self.hand_frame = _Reference((1, 3, 3))
        self.hand_bones = _Reference((20, 3))
        self.arm_bones = _Reference((2, 3))

    def step(self, arm: np.ndarray, R_hand: np.ndarray, hand: np.ndarray, view_axis: np.ndarray):
        """Judge one frame.

        Args:
            arm: [3, 3] shoulder, elbow, wrist (NaN: missing).
            R_hand: [3, 3] hand frame of the source (used where ``hand`` is missing; NaN: none).
            hand: [21, 3] hand points (NaN: missing).
            view_axis: [3] viewing axis in the torso frame.

        Returns:
            ``(hand, arm, reason)``: the points with a flip undone, rejected points (or the whole hand of a
            rejected hand frame) NaN, and per reason a bool / bool [21] / bool [3] of what was found:
            ``{"hand_flip": bool, "hand_jump": bool, "hand_outliers": [21], "arm_outliers": [3]}``.
        """
        hand, arm = hand.copy(), arm.copy()
        have_hand = bool(np.isfinite(hand).all())
        have_arm = bool(np.isfinite(arm).all())
        R = hand_frames(hand[None])[0] if have_hand else R_hand
        flip = jump = False
        if np.isfinite(R).all():
            ref = self.hand_frame
            limit = self.p.max_hand_rate * ref.age[0] / self.fps
            enforced = bool(ref.active(self.p.max_gap + 1)[0])
            consistent = bool(rotation_angle(ref.value[0], R) <= limit) if ref.run[0] else False
            forearm = unit(arm[2] - arm[1]) if have_arm else None
            if enforced and not consistent and have_hand:
                mirrored = mirror_hand(hand, view_axis)
                R_m = hand_frames(mirrored[None])[0]
                if rotation_angle(ref.value[0], R_m) <= limit and self._wrist_ok(R_m, forearm):
                    hand, R, flip, consistent = mirrored, R_m, True, True
            jump = enforced and not consistent
            if jump:
                hand[:] = np.nan
                have_hand = False
            ref.update(R[None], np.array([not jump]), np.array([consistent]))
        hand_out = self._outliers(hand, HAND_PARENT, self.hand_bones, have_hand, self.p.outlier_bone_rate,
                                  root_can_fail=True)
        arm_out = self._outliers(arm, ARM_PARENT, self.arm_bones, have_arm, self.p.outlier_arm_rate,
                                 root_can_fail=False)
        hand[hand_out] = np.nan
        arm[arm_out] = np.nan
        return hand, arm, {"hand_flip": flip, "hand_jump": jump, "hand_outliers": hand_out,
                           "arm_outliers": arm_out}

    def _wrist_ok(self, R: np.ndarray, forearm: np.ndarray | None) -> bool:
        return forearm is None or float(np.arccos(np.clip(R[:, 0] @ forearm, -1, 1))) <= self.p.max_wrist_angle

    def _outliers(self, pts: np.ndarray, parent: tuple[int, ...], ref: _Reference, present: bool,
                  bone_rate: float, root_can_fail: bool) -> np.ndarray:
        """bool [P]: points of a tree that are outliers (module docstring, step 2); updates ``ref``."""
        n = len(parent)
        flagged = np.zeros(n, dtype=bool)
        if not present:
            ref.update(ref.value, np.zeros(n - 1, dtype=bool), np.zeros(n - 1, dtype=bool))
            return flagged
        child = np.arange(1, n)
        par = np.array(parent[1:])
        bones = pts[child] - pts[par]
        length = np.linalg.norm(ref.value, axis=-1)
        allowed = (self.p.outlier_speed + bone_rate * length) * ref.age / self.fps
        moved = np.linalg.norm(bones - ref.value, axis=-1)
        violated = ref.active(self.p.max_gap + 1) & (moved > allowed)
        incident = [[] for _ in range(n)]  # bone indices at each point
        for b, (c, p) in enumerate(zip(child, par)):
            incident[c].append(b)
            incident[p].append(b)
        leaves = [k for k in range(n) if len(incident[k]) == 1 and parent[k] >= 0]
        for k in range(n):
            if k not in leaves and (parent[k] >= 0 or root_can_fail):
                flagged[k] = all(violated[b] for b in incident[k])
        for k in leaves:
            flagged[k] = violated[k - 1] and not flagged[parent[k]]
        ok = ~(flagged[child] | flagged[par])
        consistent = ok & ~violated
        ref.update(bones, ok, consistent)
        return flagged


def _view_axes(view_axis: np.ndarray | None, T: int) -> np.ndarray:
    """[T, 3] unit viewing axes: the given [3] or [T, 3], :data:`DEFAULT_VIEW_AXIS` where none or not finite."""
    v = np.broadcast_to(DEFAULT_VIEW_AXIS if view_axis is None else np.asarray(view_axis, dtype=float), (T, 3))
    v = np.where(np.isfinite(v).all(-1, keepdims=True) & (np.linalg.norm(v, axis=-1, keepdims=True) > 0),
                 v, DEFAULT_VIEW_AXIS)
    return unit(v)


def condition_motion(motion: Motion, params: ConditioningParams | None = None,
                     one_euro: OneEuroParams | None = None, view_axis: np.ndarray | None = None,
                     force: bool = False) -> Motion:
    """Condition a whole clip (module docstring): flips, implausible hand frames, keypoint outliers, gaps.

    Detection is causal (the same as :class:`StreamingConditioner`); repair interpolates across rejected
    frames. Frames where nothing changed keep their values exactly (quaternions included), so a clean clip
    comes back unchanged apart from ``meta["conditioning"]``.

    Args:
        motion: The clip.
        params: Thresholds (default :class:`ConditioningParams`).
        one_euro: One-Euro parameters, or None for no filtering (the default for files).
        view_axis: [3] or [T, 3] viewing axis of the camera in the torso frame (default torso x).
        force: Condition again even if ``meta`` says it was done.

    Returns:
        The conditioned clip; ``meta["conditioning"]`` holds the parameters, ``counts`` per reason
        (:data:`REASONS`) and side, and ``frames``: per reason and side the frame indices concerned.
    """
    if "conditioning" in motion.meta and not force:
        return motion
    p = params or ConditioningParams()
    T = motion.T
    axes = _view_axes(view_axis, T)
    fields, counts, frames = {}, {r: {} for r in REASONS}, {r: {} for r in REASONS}
    for side in SIDES:
        arm0, quat0, hand0 = motion.arm_pos(side), motion.arm_quat(side), motion.hand_pos(side)
        R0 = quat_to_matrix(np.where(np.isfinite(quat0[:, 2]), quat0[:, 2], [0.0, 0, 0, 1]))
        R0[~np.isfinite(quat0[:, 2]).all(-1)] = np.nan
        det = _SideDetector(p, motion.fps)
        arm, hand = arm0.copy(), hand0.copy()
        flip, jump = np.zeros(T, bool), np.zeros(T, bool)
        outlier = np.zeros(T, bool)
        for t in range(T):
            hand[t], arm[t], found = det.step(arm0[t], R0[t], hand0[t], axes[t])
            flip[t], jump[t] = found["hand_flip"], found["hand_jump"]
            outlier[t] = found["hand_outliers"].any() or found["arm_outliers"].any()
        wrist_rejected = ~np.isfinite(arm[:, 2]).all(-1) & np.isfinite(arm0[:, 2]).all(-1)
        arm = _fill_points(arm, p.max_gap)
        hand = _fill_points(hand, p.max_gap)
        shift = np.where(wrist_rejected[:, None], arm[:, 2] - arm0[:, 2], 0.0)
        hand = hand + np.nan_to_num(shift)[:, None]  # the hand rides on a repaired arm wrist
        if one_euro is not None:
            arm = one_euro.make().filter_sequence(arm, motion.fps)
            hand = one_euro.make().filter_sequence(hand, motion.fps)
        quat = _requat(arm0, quat0, hand0, arm, hand, R0, jump, p.max_gap)
        # An arm whose points were filled across a gap but whose orientation could not be (the hand frame
        # missing for longer than max_gap) stays missing: positions and orientations go together.
        arm[~np.isfinite(quat).all(axis=(1, 2))] = np.nan
        missing_before = {"arm": ~np.isfinite(arm0).all(axis=(1, 2)), "hand": ~np.isfinite(hand0).all(axis=(1, 2))}
        filled = (missing_before["arm"] & np.isfinite(arm).all(axis=(1, 2))) | \
                 (missing_before["hand"] & np.isfinite(hand).all(axis=(1, 2)))
        fields |= {f"{side}_arm_pos": arm, f"{side}_arm_quat": quat, f"{side}_hand_pos": hand}
        for reason, mask in zip(REASONS, (flip, jump, outlier, filled)):
            counts[reason][side] = int(mask.sum())
            frames[reason][side] = np.flatnonzero(mask).tolist()
    record = {"params": asdict(p), "one_euro": None if one_euro is None else asdict(one_euro),
              "view_axis": "torso x (default)" if view_axis is None else "from the source",
              "counts": counts, "frames": frames}
    return motion.replace(meta={**motion.meta, "conditioning": record}, **fields)


def _fill_points(x: np.ndarray, max_gap: int) -> np.ndarray:
    """[T, P, 3] points: every point's track gap-filled, then frames still partly missing made all NaN."""
    out = np.stack([fill_gaps(x[:, k], max_gap) for k in range(x.shape[1])], axis=1)
    out[~np.isfinite(out).all(axis=(1, 2))] = np.nan
    return out


def _requat(arm0, quat0, hand0, arm, hand, R0, jump, max_gap) -> np.ndarray:
    """``*_arm_quat`` [T, 3, 4]: the input's where nothing changed, else from the conditioned points.

    Where the hand points are missing the hand frame is the source's; one rejected there (``jump``) is
    interpolated from its neighbours (nlerp, gaps of at most ``max_gap``), else the last accepted one held.
    """
    T = len(arm)
    changed_arm = ~_same(arm, arm0)
    changed_hand = ~_same(hand, hand0)
    quat = quat0.copy()
    if not (changed_arm | changed_hand | jump).any():
        return quat
    R_hand = hand_frames(hand)
    src = R0.copy()
    src[jump] = np.nan
    q_src = matrix_to_quat(np.where(np.isfinite(src), src, np.eye(3)))
    q_src[~np.isfinite(src).all(axis=(1, 2))] = np.nan
    last = None
    for t in np.flatnonzero(np.isfinite(q_src).all(-1)):  # one sign along the track: interpolate the short way
        if last is not None and q_src[t] @ last < 0:
            q_src[t] = -q_src[t]
        last = q_src[t]
    q_fill = fill_gaps(q_src, max_gap)
    for t in range(T):
        if not np.isfinite(q_fill[t]).all() and np.isfinite(R0[t]).all():
            q_fill[t] = q_fill[t - 1] if t and np.isfinite(q_fill[t - 1]).all() else matrix_to_quat(R0[t])
    R_src = quat_to_matrix(np.where(np.isfinite(q_fill), q_fill, [0.0, 0, 0, 1]))
    R_src[~np.isfinite(q_fill).all(-1)] = np.nan
    R = np.where(np.isfinite(R_hand).all(axis=(1, 2), keepdims=True), R_hand, R_src)
    redo = changed_arm | changed_hand | jump
    R_arm = arm_frames(arm, fallback_axis=R[:, :, 1])
    new = np.full((T, 3, 4), np.nan)
    full = np.concatenate([R_arm, R[:, None]], axis=1)
    finite = np.isfinite(full).all(axis=(-1, -2))
    new[finite] = matrix_to_quat(full[finite])
    quat[redo] = new[redo]
    lost = ~np.isfinite(quat).all(axis=(1, 2)) | ~np.isfinite(arm).all(axis=(1, 2))
    quat[lost] = np.nan
    return quat


def _same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """bool [T]: frames whose values are equal (NaN equal to NaN)."""
    return ((a == b) | (np.isnan(a) & np.isnan(b))).reshape(len(a), -1).all(-1)


class StreamingConditioner:
    """Causal conditioning for live capture: one frame in, one frame out, no look-ahead, bounded state.

    The detector is :func:`condition_motion`'s; the repairs use only the past: a flip is undone by the
    mirror image, an outlier point is put back at its parent plus the bone's last accepted vector, and a
    rejected hand frame is output as missing (the motion limiter then holds the hand). Input gaps are passed
    on as missing. The One-Euro filter is on by default.

    Args:
        fps: Frame rate [Hz] (time stamps are ``frame index / fps``).
        params: Thresholds (default :class:`ConditioningParams`).
        one_euro: Filter parameters (default :class:`OneEuroParams`), None for no filtering.
        view_axis: [3] viewing axis of the camera in the torso frame (default torso x).
    """

    def __init__(self, fps: float, params: ConditioningParams | None = None,
                 one_euro: OneEuroParams | None = OneEuroParams(), view_axis: np.ndarray | None = None):
        self.fps = float(fps)
        self.params = params or ConditioningParams()
        self.one_euro = one_euro
        self.view_axis = _view_axes(view_axis, 1)[0]
        self.reset()

    def reset(self) -> None:
        """Forget every reference and filter state (the next frame passes as it is)."""
        self._detectors = {s: _SideDetector(self.params, self.fps) for s in SIDES}
        self._filters = {(s, part): self.one_euro.make() for s in SIDES for part in ("arm", "hand")} \
            if self.one_euro is not None else {}
        self._last_R = {s: np.full((3, 3), np.nan) for s in SIDES}
        self._t = 0
        self.counts = {r: {s: 0 for s in SIDES} for r in REASONS if r != "gap_filled"}

    def step(self, frame: Motion, view_axis: np.ndarray | None = None) -> Motion:
        """Condition the next frame.

        Args:
            frame: A one-frame clip (``T == 1``).
            view_axis: [3] viewing axis for this frame (default: the constructor's).

        Returns:
            The conditioned one-frame clip (``meta`` unchanged); :attr:`counts` adds what was found.
        """
        axis = self.view_axis if view_axis is None else _view_axes(view_axis, 1)[0]
        fields = {}
        for side in SIDES:
            arm0, quat0, hand0 = frame.arm_pos(side)[0], frame.arm_quat(side)[0], frame.hand_pos(side)[0]
            R0 = quat_to_matrix(quat0[2]) if np.isfinite(quat0).all() else np.full((3, 3), np.nan)
            det = self._detectors[side]
            hand, arm, found = det.step(arm0, R0, hand0, axis)
            self.counts["hand_flip"][side] += found["hand_flip"]
            self.counts["hand_jump"][side] += found["hand_jump"]
            self.counts["keypoint_outlier"][side] += found["hand_outliers"].any() or found["arm_outliers"].any()
            arm = _hold_bones(arm, ARM_PARENT, det.arm_bones.value, found["arm_outliers"])
            if found["arm_outliers"][2] and np.isfinite(arm[2]).all():
                hand = hand + (arm[2] - arm0[2])  # the hand rides on the repaired wrist
            hand = _hold_bones(hand, HAND_PARENT, det.hand_bones.value, found["hand_outliers"])
            if self._filters:
                arm = self._filters[(side, "arm")](arm, self._t / self.fps)
                hand = self._filters[(side, "hand")](hand, self._t / self.fps)
            changed = not (_same(arm[None], arm0[None])[0] and _same(hand[None], hand0[None])[0])
            R = R0
            if found["hand_jump"] and not np.isfinite(hand).all():
                R = self._last_R[side] if np.isfinite(self._last_R[side]).all() else R0
            quat = quat0.copy()
            if changed or found["hand_jump"]:
                R_hand = hand_frames(hand[None])[0]
                R_hand = R_hand if np.isfinite(R_hand).all() else R
                R_arm = arm_frames(arm[None], fallback_axis=R_hand[None, :, 1])[0]
                full = np.concatenate([R_arm, R_hand[None]], axis=0)
                quat = matrix_to_quat(full) if np.isfinite(full).all() else np.full((3, 4), np.nan)
            if not np.isfinite(arm).all() or not np.isfinite(quat).all():
                arm, quat = np.full((3, 3), np.nan), np.full((3, 4), np.nan)
            if not np.isfinite(hand).all():
                hand = np.full((21, 3), np.nan)
            if np.isfinite(quat).all():
                self._last_R[side] = quat_to_matrix(quat[2])
            fields |= {f"{side}_arm_pos": arm[None], f"{side}_arm_quat": quat[None], f"{side}_hand_pos": hand[None]}
        self._t += 1
        return frame.replace(**fields)


def _hold_bones(pts: np.ndarray, parent: tuple[int, ...], bones: np.ndarray, rejected: np.ndarray) -> np.ndarray:
    """Rejected points [P, 3] put at their parent plus the bone's last accepted vector (parents first)."""
    out = pts.copy()
    for k in np.flatnonzero(rejected):
        out[k] = out[parent[k]] + bones[k - 1] if parent[k] >= 0 else np.nan
    return out
