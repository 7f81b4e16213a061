"""The human → robot mapping that metrics and losses compare robot FK against.

Human motion is in the torso frame (x forward, y left, z up) and a robot's root frame follows the same
convention, so no rotation is applied. Per side:

* arm: ``p_robot = p_shoulder_robot + k_arm (p_human - p_shoulder_human)`` with ``p_shoulder_robot`` the
  robot's shoulder frame from FK at its neutral pose and ``k_arm`` = robot arm length / human arm length
  (shoulder→elbow + elbow→wrist; the human's is the median over the clip's valid frames, or, frame by frame
  in a live stream, over the frames seen so far: :class:`HumanLengths`);
* hand orientation: the human hand frame (``*_arm_quat[:, 2]``), unchanged;
* hand points: ``p_robot = w_robot + k_hand (p_human - p0_human)``, placed at the mapped wrist ``w_robot``,
  with ``k_hand`` = robot hand length / human hand length, both summed over the fingers the robot has:
  wrist→base + base→middle + middle→tip (human points :data:`~dextele.motion.skeleton.FINGER_ANGLE_POINTS`,
  robot finger frames of ``robot.yaml`` at the neutral pose). A robot without hands uses ``k_arm``.
"""

from __future__ import annotations

import bisect
import weakref
from collections import deque
from dataclasses import dataclass

import numpy as np

from dextele.motion.format import SIDES, Motion
from dextele.motion.skeleton import FINGER_ANGLE_POINTS, FINGERS


@dataclass
class RobotTargets:
    """Human motion mapped into a robot's root frame (dicts keyed by ``left``/``right``).

    Attributes:
        fps: Frame rate [Hz].
        arm_pos: [T, 3, 3] shoulder, elbow, wrist targets [m].
        hand_quat: [T, 4] hand orientation targets ``x, y, z, w`` (the human hand frame).
        hand_pos: [T, 21, 3] hand point targets [m], wrist at the mapped wrist.
        arm_valid: bool [T], frames with the arm present (also validity of ``hand_quat``).
        hand_valid: bool [T], frames with the hand points present.
        arm_scale: robot/human arm-length ratio.
        hand_scale: robot/human hand-length ratio.
        shoulder: [3] robot shoulder position at the neutral pose [m].
    """

    fps: float
    arm_pos: dict
    hand_quat: dict
    hand_pos: dict
    arm_valid: dict
    hand_valid: dict
    arm_scale: dict
    hand_scale: dict
    shoulder: dict

    @property
    def T(self) -> int:
        """Number of frames."""
        return int(self.arm_pos["left"].shape[0])


def human_arm_length(arm_pos: np.ndarray) -> float:
    """Median shoulder→elbow + elbow→wrist length [m] over the finite frames of ``arm_pos`` [T, 3, 3] (NaN if none)."""
    seg = _arm_lengths(arm_pos)
    seg = seg[np.isfinite(seg)]
    return float(np.median(seg)) if len(seg) else float("nan")


def human_hand_length(hand_pos: np.ndarray, fingers=FINGERS) -> float:
    """Median over finite frames of the summed wrist→base→middle→tip chains [m] of ``fingers`` in [T, 21, 3]."""
    fingers = list(fingers)
    if not fingers:
        return 0.0
    total = _hand_lengths(hand_pos, fingers)
    total = total[np.isfinite(total)]
    return float(np.median(total)) if len(total) else float("nan")


_LENGTHS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def robot_lengths(kin) -> dict:
    """Robot shoulder position [3], arm length and hand length [m] per side at the neutral pose.

    Computed once per kinematics object (cached; they depend on the robot only). Do not mutate the result.

    Returns:
        ``{side: {"shoulder": [3], "arm": float, "hand": float | None, "fingers": [names]}}``.
    """
    if kin not in _LENGTHS:
        _LENGTHS[kin] = _robot_lengths(kin)
    return _LENGTHS[kin]


def _robot_lengths(kin) -> dict:
    robot = kin.robot
    d = robot.descriptor
    pos, _ = kin.pin_fk(robot.neutral)
    at = {name: pos[i] for i, name in enumerate(kin.frame_names)}
    out = {}
    for side in SIDES:
        fr = d.arms[side].frames
        s, e, w = at[fr.shoulder], at[fr.elbow], at[fr.wrist]
        entry = {"shoulder": s, "arm": float(np.linalg.norm(e - s) + np.linalg.norm(w - e)),
                 "hand": None, "fingers": []}
        if d.hands:
            fingers = [f for f in FINGERS if f in d.hands[side].fingers]
            total = 0.0
            for f in fingers:
                ff = d.hands[side].fingers[f]
                chain = np.stack([w, at[ff.base], at[ff.middle], at[ff.tip]])
                total += float(np.linalg.norm(np.diff(chain, axis=0), axis=-1).sum())
            entry["hand"], entry["fingers"] = total, fingers
        out[side] = entry
    return out


class HumanLengths:
    """The human's arm and hand lengths over a stream, for :func:`map_to_robot` frame by frame.

    Offline, a clip is scaled by the median length over its frames; a stream that scaled each frame by its
    own lengths would shrink and stretch the targets with every noisy keypoint (a camera's depth error
    changes an arm's apparent length by centimetres from one frame to the next). This keeps the median of
    the last ``window`` frames' finite lengths per side instead, so a stream converges to the offline scale.

    Args:
        window: Frames the median runs over (default 900: 30 s at 30 fps).
    """

    def __init__(self, window: int = 900):
        self.window = int(window)
        self._order: dict[tuple[str, str], deque] = {}  # the window's values, oldest first
        self._sorted: dict[tuple[str, str], list] = {}  # the same values, sorted (the median in O(1))

    def update(self, motion: Motion, kin) -> dict:
        """Add the frames of ``motion`` (usually one) and return ``{side: {"arm": m, "hand": m}}`` for
        :func:`map_to_robot` (NaN where that side has had no finite length yet)."""
        lengths = robot_lengths(kin)
        out = {}
        for side in SIDES:
            per_frame = {"arm": _arm_lengths(motion.arm_pos(side)),
                         "hand": _hand_lengths(motion.hand_pos(side), lengths[side]["fingers"])}
            out[side] = {}
            for kind, values in per_frame.items():
                order = self._order.setdefault((side, kind), deque())
                ranked = self._sorted.setdefault((side, kind), [])
                for value in values[np.isfinite(values)].tolist():
                    bisect.insort(ranked, value)
                    order.append(value)
                    if len(order) > self.window:
                        del ranked[bisect.bisect_left(ranked, order.popleft())]
                n = len(ranked)
                out[side][kind] = (0.5 * (ranked[(n - 1) // 2] + ranked[n // 2])) if n else float("nan")
        return out


def _arm_lengths(arm_pos: np.ndarray) -> np.ndarray:
    """[T] shoulder→elbow + elbow→wrist [m] of ``arm_pos`` [T, 3, 3]."""
    return np.linalg.norm(np.diff(arm_pos, axis=1), axis=-1).sum(-1)


def _hand_lengths(hand_pos: np.ndarray, fingers) -> np.ndarray:
    """[T] summed wrist→base→middle→tip chains [m] of ``fingers`` in ``hand_pos`` [T, 21, 3]."""
    fingers = list(fingers)
    if not fingers:
        return np.zeros(len(hand_pos))
    chains = np.array([[0, *FINGER_ANGLE_POINTS[f]] for f in fingers])  # [F, 4] wrist, base, middle, tip
    return np.linalg.norm(np.diff(hand_pos[:, chains], axis=2), axis=-1).sum(axis=(1, 2))


def map_to_robot(motion: Motion, kin, human_lengths: dict | None = None) -> RobotTargets:
    """Map a human clip into a robot's root frame (see the module docstring).

    Args:
        motion: Human motion (torso frame).
        kin: The robot's :class:`~dextele.robot.kinematics.RobotKinematics`.
        human_lengths: ``{side: {"arm": m, "hand": m}}`` to scale by instead of the clip's own median
            lengths (:meth:`HumanLengths.update` in a stream); a NaN entry falls back to the clip's.

    Returns:
        The targets, with NaN in missing frames.
    """
    lengths = robot_lengths(kin)
    fields = {k: {} for k in ("arm_pos", "hand_quat", "hand_pos", "arm_valid", "hand_valid", "arm_scale",
                              "hand_scale", "shoulder")}
    for side in SIDES:
        rl = lengths[side]
        human = motion.arm_pos(side)
        given = (human_lengths or {}).get(side, {})
        h_arm = given.get("arm", float("nan"))
        h_arm = h_arm if np.isfinite(h_arm) else human_arm_length(human)
        k_arm = rl["arm"] / h_arm if np.isfinite(h_arm) and h_arm > 0 else 1.0
        arm = rl["shoulder"] + k_arm * (human - human[:, :1])
        hand = motion.hand_pos(side)
        if rl["hand"] is not None:
            h_hand = given.get("hand", float("nan"))
            h_hand = h_hand if np.isfinite(h_hand) else human_hand_length(hand, rl["fingers"])
            k_hand = rl["hand"] / h_hand if np.isfinite(h_hand) and h_hand > 0 else k_arm
        else:
            k_hand = k_arm
        fields["arm_pos"][side] = arm
        fields["hand_quat"][side] = motion.arm_quat(side)[:, 2].copy()
        fields["hand_pos"][side] = arm[:, 2:3] + k_hand * (hand - hand[:, :1])
        fields["arm_valid"][side] = motion.valid(f"{side}_arm")
        fields["hand_valid"][side] = motion.valid(f"{side}_hand") & motion.valid(f"{side}_arm")
        fields["arm_scale"][side] = float(k_arm)
        fields["hand_scale"][side] = float(k_hand)
        fields["shoulder"][side] = np.array(rl["shoulder"], dtype=float)
    return RobotTargets(fps=motion.fps, **fields)
