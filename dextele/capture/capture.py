"""Offline capture: a video (or camera) -> MediaPipe landmarks -> DexTele motion v1."""

from __future__ import annotations

from dextele.capture.landmarks import LandmarkFilter, LandmarkSequence
from dextele.capture.mediapipe_stages import AssembleStage, FrameSource, capture_settings, mediapipe_stages
from dextele.capture.native_logs import native_log_filter
from dextele.capture.pipeline import Pipeline
from dextele.progress import advance, progress_bar


def landmarks_to_motion(arrays: dict, source: str, condition: bool = True):
    """Landmark arrays (layout of :mod:`dextele.capture.landmarks`) -> a :class:`dextele.motion.Motion`.

    The motion package's MediaPipe conversion (:func:`dextele.motion.readers.mediapipe_to_motion`) does the
    work, so captured and pre-extracted landmarks convert the same way.

    Args:
        arrays: The landmark arrays [T, ...].
        source: Where they came from (recorded in the motion's ``meta["file"]``).
        condition: Condition the clip as a whole (False: one live frame, conditioned by the caller).
    """
    from dextele.motion.readers import mediapipe_to_motion

    return mediapipe_to_motion(arrays, str(source), condition=condition)


def run_capture(video=None, camera=None, output=None, landmarks_out=None, filter_params: dict | None = None,
                max_frames: int | None = None, pipelined: bool = True, queue_size: int = 2,
                split_mediapipe: bool = False, capture_quality: str | None = None) -> dict:
    """Capture a clip and write it as motion v1 (and optionally the landmark arrays).

    Args:
        video: Video file, or None for ``camera``.
        camera: Camera index.
        output: Motion v1 ``.npz`` to write (None: do not write).
        landmarks_out: Landmark arrays ``.npz`` to write (None: do not write).
        filter_params: ``OneEuroFilter`` parameters, None for no filtering.
        max_frames: Stop after this many frames.
        pipelined: Pose and hands stages in their own threads.
        queue_size: Queue capacity between stages.
        split_mediapipe: Pose and Hands as two pipelined stages instead of one.
        capture_quality: MediaPipe settings by name (:data:`~dextele.capture.mediapipe_stages.QUALITIES`;
            None: ``full``). A capture reads every frame (no frame is dropped, also from a camera).

    Returns:
        ``{"input", "counts", "timings", "output", "landmarks_out"}``: detections per part (frames with
        arms, with each hand) and the per-stage timing summary [ms].
    """
    from dextele.motion import save_motion

    source = FrameSource(video=video, camera=camera, max_frames=max_frames)
    landmark_filter = LandmarkFilter(**filter_params) if filter_params is not None else None
    settings = capture_settings(capture_quality or "full", live=False)
    stages = [*mediapipe_stages(split_mediapipe, settings), AssembleStage(source.image_wh, landmark_filter)]
    sequence = LandmarkSequence(source.fps, source.image_wh)

    def sink(packet) -> None:
        sequence.append(packet.data["landmarks"])
        advance()

    with progress_bar(source.frame_count, "capture"), native_log_filter():
        result = Pipeline(stages, queue_size=queue_size, pipelined=pipelined).run(source, sink=sink,
                                                                                  source_name="read")
    meta = {"input": source.name, "filter": filter_params}
    if landmarks_out:
        sequence.save(landmarks_out, meta=meta)
    if output:
        motion = landmarks_to_motion(sequence.arrays(), source=source.name)
        motion = motion.replace(meta={**motion.meta, "capture": meta})
        save_motion(motion, output)
    return {"input": source.name, "counts": sequence.counts(), "timings": result.summary(),
            "output": output, "landmarks_out": landmarks_out}
