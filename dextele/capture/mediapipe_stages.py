"""Frames and MediaPipe as pipeline stages: read a video or camera, find the pose, find the hands, assemble.

Uses the legacy ``solutions`` API of mediapipe 0.10.21 (the ``capture`` extra), whose bundled models run
offline at ``model_complexity=1``. Pose and Hands are separate stages so that, pipelined, the pose of
frame k+1 is estimated while the hands of frame k are (the two graphs run on different cores). Pose is
used rather than Holistic: Holistic adds a face model and still gives no hand *world* landmarks.
MediaPipe's own landmark smoothing is off; :class:`~dextele.capture.landmarks.LandmarkFilter` (One-Euro)
does the temporal filtering, so it is the same with every source.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dextele.capture.landmarks import HandDetection, LandmarkFilter, LandmarkFrame
from dextele.capture.pipeline import Packet, Stage
from dextele.errors import InputError, MissingExtraError, require


class CaptureInputError(InputError):
    """A video file or camera cannot be opened or read."""


class FrameSource:
    """RGB frames of a video file or a camera (OpenCV, from the ``capture`` extra).

    Args:
        video: Path of a video file, or None.
        camera: Camera index (``/dev/videoN``), used when ``video`` is None.
        max_frames: Stop after this many frames (None: all).

    Raises:
        CaptureInputError: the file does not exist or cannot be decoded, or the camera does not open.
    """

    def __init__(self, video: str | Path | None = None, camera: int | None = None, max_frames: int | None = None):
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
        self.live = video is None
        count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if video is not None else 0
        limits = [n for n in (count if count > 0 else None, max_frames) if n is not None]
        self.frame_count: int | None = min(limits) if limits else None
        """Frames this source will give, as far as known (the container's count; None for a camera)."""

    def __iter__(self) -> Iterator[dict[str, Any]]:
        count = 0
        try:
            while self.max_frames is None or count < self.max_frames:
                ok, bgr = self._cap.read()
                if not ok:
                    break
                rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
                yield {"image": rgb, "t": count / self.fps}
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


class PoseStage(Stage):
    """MediaPipe Pose: ``data["image"]`` -> ``data["pose"] = (world [33,3], visibility [33], image [33,3])``."""

    name = "pose"

    def open(self) -> None:
        mp = _mediapipe()
        self._pose = mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1, smooth_landmarks=False,
                                            enable_segmentation=False, min_detection_confidence=0.5,
                                            min_tracking_confidence=0.5)

    def process(self, packet: Packet) -> Packet:
        result = self._pose.process(packet.data["image"])
        world = np.full((33, 3), np.nan)
        vis = np.full(33, np.nan)
        image = np.full((33, 3), np.nan)
        if result.pose_world_landmarks is not None:
            world = np.array([[p.x, p.y, p.z] for p in result.pose_world_landmarks.landmark])
            vis = np.array([p.visibility for p in result.pose_world_landmarks.landmark])
        if result.pose_landmarks is not None:
            image = np.array([[p.x, p.y, p.z] for p in result.pose_landmarks.landmark])
        packet.data["pose"] = (world, vis, image)
        return packet

    def close(self) -> None:
        self._pose.close()


class HandsStage(Stage):
    """MediaPipe Hands (up to two): ``data["image"]`` -> ``data["hands"]`` a list of :class:`HandDetection`."""

    name = "hands"

    def open(self) -> None:
        mp = _mediapipe()
        self._hands = mp.solutions.hands.Hands(static_image_mode=False, max_num_hands=2, model_complexity=1,
                                               min_detection_confidence=0.5, min_tracking_confidence=0.5)

    def process(self, packet: Packet) -> Packet:
        result = self._hands.process(packet.data["image"])
        detections = []
        if result.multi_hand_world_landmarks:
            for world, image, handed in zip(result.multi_hand_world_landmarks, result.multi_hand_landmarks,
                                            result.multi_handedness):
                label = handed.classification[0]
                detections.append(HandDetection(
                    world=np.array([[p.x, p.y, p.z] for p in world.landmark]),
                    image=np.array([[p.x, p.y, p.z] for p in image.landmark]),
                    label=label.label, score=float(label.score)))
        packet.data["hands"] = detections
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

    Measured on the 2-core machine: two MediaPipe graphs in parallel threads slow each other down by
    more than they overlap (each graph's inference already uses the cores), so the default pipeline runs
    them together and overlaps them with the rest of the loop instead (see docs/capture-and-teleop.md).
    """

    name = "mediapipe"

    def __init__(self):
        self._pose, self._hands = PoseStage(), HandsStage()

    def open(self) -> None:
        self._pose.open()
        self._hands.open()

    def process(self, packet: Packet) -> Packet:
        return self._hands.process(self._pose.process(packet))

    def close(self) -> None:
        self._pose.close()
        self._hands.close()


def mediapipe_stages(split: bool = False) -> list[Stage]:
    """The MediaPipe stages: ``[PoseStage(), HandsStage()]`` when ``split``, else ``[PoseHandsStage()]``."""
    return [PoseStage(), HandsStage()] if split else [PoseHandsStage()]
