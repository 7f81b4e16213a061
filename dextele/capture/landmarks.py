"""MediaPipe landmark frames: left/right hand assignment, filtering, and the landmark array layout.

The layout is that of ``dextele capture --landmarks-out`` (MediaPipe Holistic + Hands world landmarks),
which the motion package's MediaPipe reader turns into DexTele motion v1:

| key | shape | meaning |
|---|---|---|
| ``pose_world_landmarks`` | [T, 33, 3] | pose world landmarks [m], hip-centred, MediaPipe axes (x right in the image, y down, z away from the camera) |
| ``pose_world_visibility`` | [T, 33] | visibility in [0, 1] |
| ``pose_image_landmarks`` | [T, 33, 3] | normalised image x, y in [0, 1], relative depth z |
| ``left_hand_world_landmarks``, ``right_hand_world_landmarks`` | [T, 21, 3] | hand world landmarks [m], hand-centred |
| ``left_hand_image_landmarks``, ``right_hand_image_landmarks`` | [T, 21, 3] | normalised image coordinates |
| ``left_hand_score``, ``right_hand_score`` | [T] | handedness score of the detection |
| ``fps`` | scalar | frame rate [1/s] |
| ``image_size_wh`` | [2] | image width, height [px] |

NaN where nothing was detected. Left and right are the subject's own hands.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass, field

import numpy as np

from dextele.motion.filters import OneEuroFilter
from dextele.io import atomic_savez

POSE_LEFT_WRIST = 15
POSE_RIGHT_WRIST = 16
POSE_ARM_POINTS = (11, 12, 13, 14, 15, 16)  # shoulders, elbows, wrists (left, right alternating)
SIDES = ("left", "right")
VISIBLE = 0.5
POSE_GATE = 0.25  # a hand farther than this x image diagonal from a pose wrist is not paired with it


@dataclass
class HandDetection:
    """One hand found by MediaPipe Hands.

    Attributes:
        world: Hand world landmarks [21, 3] [m].
        image: Normalised image landmarks [21, 3].
        label: MediaPipe's handedness label, ``"Left"`` or ``"Right"`` (for a mirrored selfie image,
            so on a plain camera image ``"Left"`` is the subject's right hand).
        score: Handedness score in [0, 1].
    """

    world: np.ndarray
    image: np.ndarray
    label: str
    score: float


@dataclass
class LandmarkFrame:
    """Everything MediaPipe found in one image; NaN arrays where nothing was found.

    Attributes:
        pose_world: [33, 3] [m].
        pose_visibility: [33].
        pose_image: [33, 3] normalised.
        hand_world: Per side ``"left"``/``"right"``: [21, 3] [m].
        hand_image: Per side: [21, 3] normalised.
        hand_score: Per side: score, NaN when missing.
        assigned_by: Per side: ``"pose"`` (nearest pose wrist), ``"label"`` (flipped handedness label)
            or ``""`` (missing).
    """

    pose_world: np.ndarray = field(default_factory=lambda: np.full((33, 3), np.nan))
    pose_visibility: np.ndarray = field(default_factory=lambda: np.full(33, np.nan))
    pose_image: np.ndarray = field(default_factory=lambda: np.full((33, 3), np.nan))
    hand_world: dict = field(default_factory=lambda: {s: np.full((21, 3), np.nan) for s in SIDES})
    hand_image: dict = field(default_factory=lambda: {s: np.full((21, 3), np.nan) for s in SIDES})
    hand_score: dict = field(default_factory=lambda: {s: np.nan for s in SIDES})
    assigned_by: dict = field(default_factory=lambda: {s: "" for s in SIDES})

    @property
    def has_arms(self) -> bool:
        """Both shoulders, elbows and wrists of the pose are present."""
        return bool(np.isfinite(self.pose_world[list(POSE_ARM_POINTS)]).all())

    def has_hand(self, side: str) -> bool:
        """A hand was assigned to ``side``."""
        return bool(np.isfinite(self.hand_world[side]).all())

    def set_hands(self, detections: list[HandDetection], image_wh: tuple[int, int]) -> None:
        """Assign hand detections to the subject's left/right hand (see :func:`assign_hands`)."""
        for side, (det, how) in assign_hands(detections, self.pose_image, self.pose_visibility, image_wh).items():
            if det is not None:
                self.hand_world[side] = np.asarray(det.world, dtype=float)
                self.hand_image[side] = np.asarray(det.image, dtype=float)
                self.hand_score[side] = float(det.score)
                self.assigned_by[side] = how


def assign_hands(detections: list[HandDetection], pose_image: np.ndarray, pose_visibility: np.ndarray,
                 image_wh: tuple[int, int]) -> dict[str, tuple[HandDetection | None, str]]:
    """Decide which detected hand is the subject's left and which the right.

    With the pose's wrists (image landmarks 15 = left, 16 = right) visible (> 0.5), detections go to the
    nearest pose wrist in pixels (the pairing that places the most detections, then of least total
    distance; at most one per side; none farther than a quarter of the image diagonal). A side whose pose
    wrist is not visible takes a remaining detection by its handedness label flipped (MediaPipe labels assume a mirrored selfie image; camera frames here are not
    mirrored). Of two detections claiming the same side, the higher score wins.

    Args:
        detections: Up to two (or more) hands, any order.
        pose_image: Pose image landmarks [33, 3] (NaN when no pose).
        pose_visibility: [33].
        image_wh: Image width and height [px] (distances are measured in pixels).

    Returns:
        ``{"left": (detection or None, how), "right": ...}`` with ``how`` ``"pose"``, ``"label"`` or ``""``.
    """
    out: dict[str, tuple[HandDetection | None, str]] = {s: (None, "") for s in SIDES}
    if not detections:
        return out
    scale = np.array([image_wh[0], image_wh[1]], dtype=float)
    wrist_index = {"left": POSE_LEFT_WRIST, "right": POSE_RIGHT_WRIST}
    visible = {s: bool(np.isfinite(pose_image[wrist_index[s], :2]).all()
                       and np.nan_to_num(pose_visibility[wrist_index[s]]) > VISIBLE) for s in SIDES}
    remaining = list(range(len(detections)))

    pose_sides = [s for s in SIDES if visible[s]]
    gate = POSE_GATE * float(np.hypot(*scale))
    best: tuple[int, float, tuple] = (0, 0.0, ())
    # every injective partial pairing of detections to visible pose wrists (a few at most: brute force)
    for choice in itertools.product([None, *pose_sides], repeat=len(detections)):
        taken = [s for s in choice if s is not None]
        if len(taken) != len(set(taken)):
            continue
        costs = [float(np.linalg.norm((detections[k].image[0, :2] - pose_image[wrist_index[s], :2]) * scale))
                 for k, s in enumerate(choice) if s is not None]
        if any(c > gate for c in costs):
            continue
        if (len(costs), -sum(costs)) > (best[0], -best[1]):
            best = (len(costs), sum(costs), choice)
    for k, side in enumerate(best[2]):
        if side is not None:
            out[side] = (detections[k], "pose")
            remaining.remove(k)

    flipped = {"Left": "right", "Right": "left"}
    for k in sorted(remaining, key=lambda k: -detections[k].score):
        side = flipped.get(detections[k].label)
        if side is not None and not visible[side] and out[side][0] is None:
            out[side] = (detections[k], "label")
    return out


class LandmarkFilter:
    """One-Euro filters for the pose world landmarks and each hand's world landmarks.

    A hand or pose that disappears restarts its filter when it comes back (see :class:`OneEuroFilter`).

    Args:
        min_cutoff: Cutoff at rest [Hz].
        beta: Speed coefficient [Hz per m/s].
        d_cutoff: Derivative cutoff [Hz].
    """

    def __init__(self, min_cutoff: float = 1.0, beta: float = 10.0, d_cutoff: float = 1.0):
        make = lambda: OneEuroFilter(min_cutoff, beta, d_cutoff)  # noqa: E731
        self.pose = make()
        self.hands = {s: make() for s in SIDES}

    def __call__(self, frame: LandmarkFrame, t_s: float) -> LandmarkFrame:
        """Filter ``frame`` (time stamp ``t_s`` [s]) in place and return it."""
        frame.pose_world = self.pose(frame.pose_world, t_s)
        for side in SIDES:
            frame.hand_world[side] = self.hands[side](frame.hand_world[side], t_s)
        return frame


class LandmarkSequence:
    """Collects :class:`LandmarkFrame` objects into the landmark array layout (module docstring).

    Args:
        fps: Frame rate [1/s].
        image_wh: Image width and height [px].
    """

    def __init__(self, fps: float, image_wh: tuple[int, int]):
        self.fps = float(fps)
        self.image_wh = (int(image_wh[0]), int(image_wh[1]))
        self.frames: list[LandmarkFrame] = []

    def append(self, frame: LandmarkFrame) -> None:
        """Add the next frame."""
        self.frames.append(frame)

    def __len__(self) -> int:
        return len(self.frames)

    def arrays(self) -> dict[str, np.ndarray]:
        """The frames as the landmark arrays of the module docstring (float32, NaN where missing)."""
        f = self.frames
        arr = {
            "pose_world_landmarks": np.array([x.pose_world for x in f], dtype=np.float32).reshape(-1, 33, 3),
            "pose_world_visibility": np.array([x.pose_visibility for x in f], dtype=np.float32).reshape(-1, 33),
            "pose_image_landmarks": np.array([x.pose_image for x in f], dtype=np.float32).reshape(-1, 33, 3),
        }
        for side in SIDES:
            arr[f"{side}_hand_world_landmarks"] = np.array([x.hand_world[side] for x in f],
                                                           dtype=np.float32).reshape(-1, 21, 3)
            arr[f"{side}_hand_image_landmarks"] = np.array([x.hand_image[side] for x in f],
                                                           dtype=np.float32).reshape(-1, 21, 3)
            arr[f"{side}_hand_score"] = np.array([x.hand_score[side] for x in f], dtype=np.float32).reshape(-1)
        arr["fps"] = np.float32(self.fps)
        arr["image_size_wh"] = np.array(self.image_wh, dtype=np.int64)
        return arr

    def counts(self) -> dict[str, int]:
        """Frames in all, with arms (both shoulders/elbows/wrists), and with each hand."""
        return {
            "frames": len(self.frames),
            "arms": sum(x.has_arms for x in self.frames),
            "left_hand": sum(x.has_hand("left") for x in self.frames),
            "right_hand": sum(x.has_hand("right") for x in self.frames),
            "hands_by_pose_wrist": sum(x.assigned_by[s] == "pose" for x in self.frames for s in SIDES),
            "hands_by_label": sum(x.assigned_by[s] == "label" for x in self.frames for s in SIDES),
        }

    def save(self, path, meta: dict | None = None) -> None:
        """Write the arrays (plus ``stats_json``) to ``path`` atomically."""
        stats = {**self.counts(), **(meta or {})}
        atomic_savez(path, **self.arrays(), stats_json=np.array(json.dumps(stats)))
