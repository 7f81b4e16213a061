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


# --------------------------------------------------------------------------------------------------
# hand regions of interest: where to run MediaPipe Hands on a crop instead of the whole image

POSE_HAND_POINTS = {"left": (15, 17, 19, 21), "right": (16, 18, 20, 22)}  # wrist, pinky, index, thumb
ROI_FROM_POSE = 4.0  # crop side = this x the largest wrist-to-hand-point distance of the pose
ROI_FROM_HAND = 2.0  # crop side = this x the larger side of the hand landmarks' bounding box
ROI_MIN_FRACTION = 0.2  # a crop is at least this x the image's shorter side


@dataclass(frozen=True)
class Box:
    """An axis-aligned crop of an image, in whole pixels.

    Attributes:
        x0, y0: Top-left corner [px].
        w, h: Width and height [px] (>= 1).
    """

    x0: int
    y0: int
    w: int
    h: int

    def crop(self, image: np.ndarray) -> np.ndarray:
        """The box's pixels of ``image`` [H, W, C] -> [h, w, C] (a contiguous copy, as MediaPipe needs)."""
        return np.ascontiguousarray(image[self.y0:self.y0 + self.h, self.x0:self.x0 + self.w])

    def to_image(self, points: np.ndarray, image_wh: tuple[int, int]) -> np.ndarray:
        """Landmarks normalised to the crop -> normalised to the whole image.

        MediaPipe's image landmarks are x, y in [0, 1] of the image they were found in and a depth z on
        the scale of x; so ``x_image = (x0 + x * w) / W``, ``y_image = (y0 + y * h) / H``,
        ``z_image = z * w / W``.

        Args:
            points: [N, 3] normalised to the crop.
            image_wh: Width and height of the whole image [px].

        Returns:
            [N, 3] normalised to the whole image.
        """
        W, H = image_wh
        points = np.asarray(points, dtype=float)
        return np.stack([(self.x0 + points[:, 0] * self.w) / W, (self.y0 + points[:, 1] * self.h) / H,
                         points[:, 2] * self.w / W], axis=1)


def square_box(center_px: np.ndarray, side_px: float, image_wh: tuple[int, int]) -> Box | None:
    """A square of side ``side_px`` around ``center_px``, moved (not shrunk) to lie inside the image.

    The side is at least :data:`ROI_MIN_FRACTION` of the image's shorter side and at most that side.

    Returns:
        The :class:`Box`, or None when the centre or side is not finite.
    """
    W, H = image_wh
    if not (np.isfinite(center_px).all() and np.isfinite(side_px)):
        return None
    side = int(round(np.clip(side_px, ROI_MIN_FRACTION * min(W, H), min(W, H))))
    x0 = int(np.clip(round(center_px[0] - side / 2), 0, W - side))
    y0 = int(np.clip(round(center_px[1] - side / 2), 0, H - side))
    return Box(x0, y0, side, side)


def hand_box_from_pose(pose_image: np.ndarray, pose_visibility: np.ndarray, side: str,
                       image_wh: tuple[int, int]) -> Box | None:
    """Where a hand should be, from the pose: a square around the pose's wrist, pinky, index and thumb points.

    Args:
        pose_image: Pose image landmarks [33, 3] (normalised; NaN when no pose).
        pose_visibility: [33].
        side: ``"left"`` or ``"right"`` (the subject's).
        image_wh: Image width and height [px].

    Returns:
        The crop, or None when the pose's wrist is not visible (<= 0.5) or outside the image.
    """
    wrist = POSE_HAND_POINTS[side][0]
    if not np.nan_to_num(pose_visibility[wrist]) > VISIBLE:
        return None
    scale = np.array(image_wh, dtype=float)
    pts = np.asarray(pose_image, dtype=float)[list(POSE_HAND_POINTS[side]), :2] * scale
    if not np.isfinite(pts).all() or not (0 <= pts[0, 0] < scale[0] and 0 <= pts[0, 1] < scale[1]):
        return None
    reach = float(np.max(np.linalg.norm(pts[1:] - pts[0], axis=1)))
    return square_box(pts.mean(axis=0), ROI_FROM_POSE * reach, image_wh)


def hand_box_from_landmarks(hand_image: np.ndarray, image_wh: tuple[int, int]) -> Box | None:
    """A square around a hand found in the previous frame: :data:`ROI_FROM_HAND` x its bounding box.

    Args:
        hand_image: Hand image landmarks [21, 3] normalised to the whole image.
        image_wh: Image width and height [px].
    """
    pts = np.asarray(hand_image, dtype=float)[:, :2] * np.array(image_wh, dtype=float)
    if not np.isfinite(pts).all():
        return None
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return square_box((lo + hi) / 2, ROI_FROM_HAND * float(np.max(hi - lo)), image_wh)
