"""Frames and MediaPipe as pipeline stages: read a video or camera, find the pose, find the hands, assemble.

Uses the legacy ``solutions`` API of mediapipe 0.10.21 (the ``capture`` extra), whose bundled models run
offline at ``model_complexity=1``. Pose and Hands are separate stages so that, pipelined, the pose of
frame k+1 is estimated while the hands of frame k are (the two graphs run on different cores). Pose is
used rather than Holistic: Holistic adds a face model and still gives no hand *world* landmarks.
MediaPipe's own landmark smoothing is off; :class:`~dextele.capture.landmarks.LandmarkFilter` (One-Euro)
does the temporal filtering, so it is the same with every source.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dextele.capture.landmarks import (SIDES, Box, HandDetection, LandmarkFilter, LandmarkFrame, assign_hands,
                                       hand_box_from_landmarks, hand_box_from_pose)
from dextele.capture.models import require_pose_model
from dextele.capture.pipeline import Packet, Stage
from dextele.errors import InputError, MissingExtraError, require


class CaptureInputError(InputError):
    """A video file or camera cannot be opened or read."""


class FrameSource:
    """RGB frames of a video file or a camera (OpenCV, from the ``capture`` extra).

    Every frame is ``{"image": [H, W, 3] uint8 RGB, "t": k / fps [s], "t_capture": [s]}``, ``t_capture``
    on the ``time.perf_counter()`` clock: for a camera when ``read`` returned the frame (the exposure was
    a little earlier: the driver's delay is not known); for a video played at its own rate (``realtime``)
    the moment the frame is due, ``k / fps`` after the first, also when decoding fell behind; for a video
    read as fast as possible, when it was decoded.

    Args:
        video: Path of a video file, or None.
        camera: Camera index (``/dev/videoN``), used when ``video`` is None.
        max_frames: Stop after this many frames (None: all).
        realtime: Play the video at its own frame rate, as a camera would give it (a camera always is).
        loops: Play the video this many times in a row.

    Attributes:
        live: Frames come at their own pace (a camera, or ``realtime``): the loop reads such a source
            through a :class:`~dextele.capture.pipeline.NewestSlot` and drops what it cannot keep up with.

    Raises:
        CaptureInputError: the file does not exist or cannot be decoded, or the camera does not open.
    """

    def __init__(self, video: str | Path | None = None, camera: int | None = None, max_frames: int | None = None,
                 realtime: bool = False, loops: int = 1):
        if video is not None and not Path(video).is_file():
            raise CaptureInputError(f"{video}: video: no such file")
        cv2 = require("cv2", "capture")
        self._cv2 = cv2
        if video is not None:
            path = Path(video)
            self._cap = cv2.VideoCapture(str(path))
            self.name = str(path)
            if not self._cap.isOpened():
                raise CaptureInputError(f"{path}: video: cannot be decoded by OpenCV; expected e.g. an .mp4 file")
        elif camera is not None:
            self._cap = cv2.VideoCapture(int(camera))
            self.name = f"camera {camera}"
            if not self._cap.isOpened():
                raise CaptureInputError(f"--camera {camera}: cannot open the camera; expected the index N of /dev/videoN")
        else:
            raise CaptureInputError("capture: no input; give a video file or --camera N")
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if np.isfinite(fps) and fps > 0 else 30.0
        self.image_wh = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self.max_frames = max_frames
        self.realtime = bool(realtime) and video is not None
        self.loops = max(1, int(loops)) if video is not None else 1
        self.live = video is None or self.realtime
        count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) * self.loops if video is not None else 0
        limits = [n for n in (count if count > 0 else None, max_frames) if n is not None]
        self.frame_count: int | None = min(limits) if limits else None
        """Frames this source will give, as far as known (the container's count; None for a camera)."""

    def __iter__(self) -> Iterator[dict[str, Any]]:
        count = 0
        loop = 0
        t0 = time.perf_counter()
        try:
            while self.max_frames is None or count < self.max_frames:
                ok, bgr = self._cap.read()
                if not ok and loop + 1 < self.loops and count > 0:
                    loop += 1
                    self._cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
                    ok, bgr = self._cap.read()
                if not ok:
                    break
                rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
                t_capture = time.perf_counter()
                if self.realtime:
                    t_capture = t0 + count / self.fps
                    time.sleep(max(0.0, t_capture - time.perf_counter()))
                yield {"image": rgb, "t": count / self.fps, "t_capture": t_capture}
                count += 1
        finally:
            self._cap.release()
        if count == 0:
            raise CaptureInputError(f"{self.name}: video: no frame could be read")


def _mediapipe():
    """The ``mediapipe`` module, or a :class:`MissingExtraError` saying how to install it."""
    try:
        return require("mediapipe", "capture")
    except MissingExtraError:
        raise MissingExtraError("mediapipe is not installed; install it with: pip install 'dextele[capture]' && "
                                "pip install --no-deps mediapipe==0.10.21") from None


@dataclass(frozen=True)
class CaptureSettings:
    """How MediaPipe runs on each frame: the trade between landmark quality and time per frame.

    Attributes:
        hand_complexity: MediaPipe Hands' landmark model: 1 full, 0 lite.
        pose_complexity: MediaPipe Pose's landmark model: 1 full (bundled with mediapipe), 0 lite (not
            bundled: ``dextele fetch-models`` installs it, :mod:`dextele.capture.models`; measured in
            docs/capture-and-teleop.md, not part of ``fast``).
        max_side: Shrink the image so that its longer side is at most this [px] before the pose and the
            whole-image hand search (None: full resolution). Hand crops are cut from the full image.
        hand_roi: Run Hands on a crop around each hand (the hand of the previous frame, else the newest
            pose's wrist; :func:`~dextele.capture.landmarks.hand_box_from_landmarks`,
            :func:`~dextele.capture.landmarks.hand_box_from_pose`), one tracking graph per side that looks
            for at most one hand, instead of on the whole image looking for two. A hand graph that tracks
            as many hands as it looks for skips its palm detector. With no crop for either side, the
            whole image is searched.
        pose_every: Run the pose on every n-th frame only; the frames between keep the last pose.
        parallel: Pose and Hands each in a worker process of its own (:class:`ParallelPoseHandsStage`).
    """

    hand_complexity: int = 1
    pose_complexity: int = 1
    max_side: int | None = None
    hand_roi: bool = False
    pose_every: int = 1
    parallel: bool = False


QUALITIES = {
    "full": CaptureSettings(),
    "fast": CaptureSettings(hand_roi=True, parallel=True),
}
"""The named settings of ``--capture-quality``: ``full`` (the reference: full models on the whole image,
one process) and ``fast`` (the live default; measured against ``full`` in docs/capture-and-teleop.md)."""


def capture_settings(quality: str | None, live: bool) -> CaptureSettings:
    """The :data:`QUALITIES` entry ``quality``; None: ``fast`` for a live source, ``full`` otherwise.

    Raises:
        CaptureInputError: ``quality`` is not one of :data:`QUALITIES`.
    """
    name = quality or ("fast" if live else "full")
    if name not in QUALITIES:
        raise CaptureInputError(f"--capture-quality: {name!r} is not a capture quality; expected one of "
                                f"{', '.join(QUALITIES)}")
    return QUALITIES[name]


def _shrink(image: np.ndarray, max_side: int | None) -> np.ndarray:
    """``image`` [H, W, 3] scaled down (area interpolation) so its longer side is at most ``max_side`` [px]."""
    h, w = image.shape[:2]
    if max_side is None or max(h, w) <= max_side:
        return image
    import cv2

    f = max_side / max(h, w)
    return cv2.resize(image, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)


WARM_UP_IMAGE = np.zeros((256, 256, 3), dtype=np.uint8)
"""A black image each graph processes once when built: MediaPipe sets its models up on the first image
(hundreds of ms), which would otherwise land on the first frame of a live session. Nothing is found in it,
so no tracking state is left behind."""

PoseResult = tuple  # (world [33, 3] [m], visibility [33], image [33, 3] normalised); NaN where not found


class PoseEstimator:
    """MediaPipe Pose on one image after another (tracking mode): ``image [H, W, 3] RGB -> PoseResult``.

    Args:
        settings: :attr:`CaptureSettings.pose_complexity`, :attr:`CaptureSettings.max_side` and
            :attr:`CaptureSettings.pose_every` apply.
    """

    def __init__(self, settings: CaptureSettings = CaptureSettings()):
        mp = _mediapipe()
        self.settings = settings
        require_pose_model(settings.pose_complexity)
        self._pose = mp.solutions.pose.Pose(static_image_mode=False, model_complexity=settings.pose_complexity,
                                            smooth_landmarks=False,
                                            enable_segmentation=False, min_detection_confidence=0.5,
                                            min_tracking_confidence=0.5)
        self._pose.process(WARM_UP_IMAGE)
        self._calls = 0
        self._last: PoseResult | None = None

    def __call__(self, image: np.ndarray) -> PoseResult:
        skip = self._last is not None and self._calls % self.settings.pose_every != 0
        self._calls += 1
        if skip:
            return self._last
        result = self._pose.process(_shrink(image, self.settings.max_side))
        world = np.full((33, 3), np.nan)
        vis = np.full(33, np.nan)
        image_lm = np.full((33, 3), np.nan)
        if result.pose_world_landmarks is not None:
            world = np.array([[p.x, p.y, p.z] for p in result.pose_world_landmarks.landmark])
            vis = np.array([p.visibility for p in result.pose_world_landmarks.landmark])
        if result.pose_landmarks is not None:
            image_lm = np.array([[p.x, p.y, p.z] for p in result.pose_landmarks.landmark])
        self._last = (world, vis, image_lm)
        return self._last

    def close(self) -> None:
        self._pose.close()


class HandEstimator:
    """MediaPipe Hands on one image after another (tracking mode): ``image, pose -> [HandDetection]``.

    Whole-image mode looks for up to two hands in the (shrunk) image. ROI mode
    (:attr:`CaptureSettings.hand_roi`) keeps one crop per side: around that side's hand of the previous
    frame, else around the pose's wrist; each crop goes to that side's own graph (at most one hand); when
    neither side has a crop, a third graph searches the whole (shrunk) image for two hands and its finds
    seed the crops of the next frame. Image landmarks are mapped back to the whole image
    (:meth:`~dextele.capture.landmarks.Box.to_image`); world landmarks need no mapping (hand-centred, metric).

    Args:
        settings: :attr:`CaptureSettings.hand_complexity`, ``max_side`` and ``hand_roi`` apply.
    """

    def __init__(self, settings: CaptureSettings = CaptureSettings()):
        self.settings = settings
        self._search = self._graph(2)
        self._side_graphs = {s: self._graph(1) for s in SIDES} if settings.hand_roi else {}
        self._tracked: dict[str, Box | None] = {s: None for s in SIDES}
        self.boxes: dict[str, Box | None] = {s: None for s in SIDES}
        """The crops used on the last image, per side (None: that side was not looked for in a crop)."""

    def _graph(self, max_hands: int):
        mp = _mediapipe()
        graph = mp.solutions.hands.Hands(static_image_mode=False, max_num_hands=max_hands,
                                         model_complexity=self.settings.hand_complexity,
                                         min_detection_confidence=0.5, min_tracking_confidence=0.5)
        graph.process(WARM_UP_IMAGE)
        return graph

    def __call__(self, image: np.ndarray, pose: PoseResult | None = None) -> list[HandDetection]:
        """The hands in ``image`` [H, W, 3] RGB.

        Args:
            image: The frame.
            pose: The newest pose known (for the crops around its wrists; None: none known).
        """
        if not self.settings.hand_roi:
            return _hand_detections(self._search.process(_shrink(image, self.settings.max_side)))
        wh = (image.shape[1], image.shape[0])
        boxes = dict(self._tracked)
        if pose is not None:
            for side in SIDES:
                if boxes[side] is None:
                    boxes[side] = hand_box_from_pose(pose[2], pose[1], side, wh)
        self.boxes = boxes
        if all(b is None for b in boxes.values()):
            found = _hand_detections(self._search.process(_shrink(image, self.settings.max_side)))
            no_pose = (np.full(33, np.nan), np.full((33, 3), np.nan))
            vis, image_lm = (pose[1], pose[2]) if pose is not None else no_pose
            for side, (det, _) in assign_hands(found, image_lm, vis, wh).items():
                self._tracked[side] = None if det is None else hand_box_from_landmarks(det.image, wh)
            return found
        found = []
        for side, box in boxes.items():
            self._tracked[side] = None
            if box is None:
                continue
            hands = _hand_detections(self._side_graphs[side].process(box.crop(image)))
            if hands:
                det = hands[0]
                det.image = box.to_image(det.image, wh)
                found.append(det)
                self._tracked[side] = hand_box_from_landmarks(det.image, wh)
        return _distinct(found, wh)

    def close(self) -> None:
        self._search.close()
        for graph in self._side_graphs.values():
            graph.close()


def _hand_detections(result) -> list[HandDetection]:
    """MediaPipe Hands' result -> a list of :class:`HandDetection` (world and image landmarks, handedness)."""
    detections = []
    if result.multi_hand_world_landmarks:
        for world, image, handed in zip(result.multi_hand_world_landmarks, result.multi_hand_landmarks,
                                        result.multi_handedness):
            label = handed.classification[0]
            detections.append(HandDetection(
                world=np.array([[p.x, p.y, p.z] for p in world.landmark]),
                image=np.array([[p.x, p.y, p.z] for p in image.landmark]),
                label=label.label, score=float(label.score)))
    return detections


SAME_HAND_PX = 0.05  # two detections whose wrists are closer than this x the image diagonal are one hand


def _distinct(detections: list[HandDetection], image_wh: tuple[int, int]) -> list[HandDetection]:
    """Drop a detection that is the same hand as a higher-scored one (two side crops that overlap)."""
    scale = np.array(image_wh, dtype=float)
    limit = SAME_HAND_PX * float(np.hypot(*scale))
    kept: list[HandDetection] = []
    for det in sorted(detections, key=lambda d: -d.score):
        if all(np.linalg.norm((det.image[0, :2] - k.image[0, :2]) * scale) >= limit for k in kept):
            kept.append(det)
    return kept


class PoseStage(Stage):
    """MediaPipe Pose: ``data["image"]`` -> ``data["pose"] = (world [33,3], visibility [33], image [33,3])``."""

    name = "pose"

    def __init__(self, settings: CaptureSettings = CaptureSettings()):
        self.settings = settings

    def open(self) -> None:
        self._pose = PoseEstimator(self.settings)

    def process(self, packet: Packet) -> Packet:
        packet.data["pose"] = self._pose(packet.data["image"])
        return packet

    def close(self) -> None:
        self._pose.close()


class HandsStage(Stage):
    """MediaPipe Hands (up to two): ``data["image"]`` -> ``data["hands"]`` a list of :class:`HandDetection`.

    Its crops (ROI mode) follow this frame's ``data["pose"]`` (the pose stage ran before it).
    """

    name = "hands"

    def __init__(self, settings: CaptureSettings = CaptureSettings()):
        self.settings = settings

    def open(self) -> None:
        self._hands = HandEstimator(self.settings)

    def process(self, packet: Packet) -> Packet:
        packet.data["hands"] = self._hands(packet.data["image"], packet.data.get("pose"))
        return packet

    def close(self) -> None:
        self._hands.close()


class AssembleStage(Stage):
    """Pose + hands -> ``data["landmarks"]``: a filtered :class:`LandmarkFrame` with hands assigned to sides.

    Drops ``data["image"]`` unless ``keep_image`` (a frame is ~2.7 MB at 1280x720).

    Args:
        image_wh: Image width, height [px].
        landmark_filter: The One-Euro filters (None: unfiltered).
        keep_image: Keep the camera image in the packet (e.g. for a video of the session).
    """

    name = "assemble"

    def __init__(self, image_wh: tuple[int, int], landmark_filter: LandmarkFilter | None,
                 keep_image: bool = False):
        self.image_wh = image_wh
        self.filter = landmark_filter
        self.keep_image = keep_image

    def process(self, packet: Packet) -> Packet:
        frame = LandmarkFrame()
        frame.pose_world, frame.pose_visibility, frame.pose_image = packet.data.pop("pose")
        frame.set_hands(packet.data.pop("hands"), self.image_wh)
        if self.filter is not None:
            self.filter(frame, packet.data["t"])
        packet.data["landmarks"] = frame
        if not self.keep_image:
            packet.data.pop("image", None)
        return packet


class PoseHandsStage(Stage):
    """Pose then hands on the same frame in one stage (one thread for both MediaPipe graphs).

    The hand crops (ROI mode) follow the pose of the *previous* frame, as in
    :class:`ParallelPoseHandsStage` where the two run at the same time, so both give the same landmarks.

    Measured on the 2-core machine: two MediaPipe graphs in parallel threads slow each other down by
    more than they overlap, so the full-quality pipeline runs them together in one stage and overlaps them
    with the rest of the loop (see docs/capture-and-teleop.md); :class:`ParallelPoseHandsStage` runs them
    in two processes instead.
    """

    name = "mediapipe"

    def __init__(self, settings: CaptureSettings = CaptureSettings()):
        self.settings = settings

    def open(self) -> None:
        self._pose, self._hands = PoseEstimator(self.settings), HandEstimator(self.settings)
        self._last_pose: PoseResult | None = None

    def process(self, packet: Packet) -> Packet:
        image = packet.data["image"]
        packet.data["hands"] = self._hands(image, self._last_pose)
        packet.data["pose"] = self._last_pose = self._pose(image)
        return packet

    def close(self) -> None:
        self._pose.close()
        self._hands.close()


def mediapipe_stages(split: bool = False, settings: CaptureSettings = CaptureSettings()) -> list[Stage]:
    """The MediaPipe stages for ``settings``.

    ``[ParallelPoseHandsStage]`` when ``settings.parallel``; else ``[PoseStage, HandsStage]`` when
    ``split`` (two pipelined threads), else ``[PoseHandsStage]``.
    """
    if settings.parallel:
        from dextele.capture.parallel import ParallelPoseHandsStage

        return [ParallelPoseHandsStage(settings)]
    return [PoseStage(settings), HandsStage(settings)] if split else [PoseHandsStage(settings)]
