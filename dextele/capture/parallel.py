"""MediaPipe Pose and Hands at the same time, each in a worker process of its own.

Two MediaPipe graphs in two *threads* of one process slow each other down on this project's 2-core
machine (the landmark conversion runs in Python under the GIL, and each graph's own threads compete), so
:class:`ParallelPoseHandsStage` starts two processes (``spawn``: MediaPipe's threads do not survive a
fork) that each hold one graph. The frame goes to both through one block of shared memory (no pickling of
a 2.7 MB image), each worker sends back its small landmark arrays, and the stage waits for both.

The hand worker's crops (:attr:`~dextele.capture.mediapipe_stages.CaptureSettings.hand_roi`) follow the
pose of the previous frame, the newest known when the frame arrives; the in-process
:class:`~dextele.capture.mediapipe_stages.PoseHandsStage` does the same, so the two give the same landmarks.
"""

from __future__ import annotations

import multiprocessing
import time
from multiprocessing import shared_memory

import numpy as np

from dextele.capture.mediapipe_stages import CaptureSettings, HandEstimator, PoseEstimator, PoseResult
from dextele.capture.pipeline import Packet, Stage
from dextele.errors import DexTeleError

START_TIMEOUT_S = 120.0  # a worker imports mediapipe and builds its graph within this [s]
FRAME_TIMEOUT_S = 30.0  # a worker answers a frame within this [s]


class WorkerError(DexTeleError):
    """A MediaPipe worker process failed, died, or did not answer in time."""


def mediapipe_estimator(kind: str, settings: CaptureSettings):
    """The estimator a worker runs: a :class:`PoseEstimator` (``kind == "pose"``, called as
    ``estimator(image)``) or a :class:`HandEstimator` (``"hands"``, called as ``estimator(image, pose)``)."""
    return PoseEstimator(settings) if kind == "pose" else HandEstimator(settings)


def _worker_main(kind: str, settings: CaptureSettings, make_estimator, conn) -> None:
    """A worker's loop: build the estimator, then answer ``(shm_name, shape, pose)`` messages until None.

    Answers ``("ready",)`` once, then per frame ``("ok", result, compute_ms, cpu_ms)`` (wall time, and CPU
    time of the whole worker process, all MediaPipe's threads, [ms]); on an error
    ``("error", "Type: message")`` and stops.
    """
    blocks: dict[str, shared_memory.SharedMemory] = {}
    try:
        estimator = make_estimator(kind, settings)
        conn.send(("ready",))
        while True:
            message = conn.recv()
            if message is None:
                break
            name, shape, pose = message
            if name not in blocks:
                blocks[name] = shared_memory.SharedMemory(name=name)
            image = np.ndarray(shape, dtype=np.uint8, buffer=blocks[name].buf)
            t0, c0 = time.perf_counter(), time.process_time()
            result = estimator(image) if kind == "pose" else estimator(image, pose)
            del image
            conn.send(("ok", result, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3))
        close = getattr(estimator, "close", None)
        if close is not None:
            close()
    except Exception as exc:  # reported to the stage, which raises it in the loop's thread
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        for block in blocks.values():
            block.close()


class ParallelPoseHandsStage(Stage):
    """``data["image"]`` -> ``data["pose"]`` and ``data["hands"]`` with Pose and Hands in two processes.

    Args:
        settings: The MediaPipe settings both workers use.
        estimator: ``(kind, settings) -> estimator`` that each worker calls once (kind ``"pose"`` or
            ``"hands"``; a module-level function, as it is sent to the worker process): default
            :func:`mediapipe_estimator`.

    Attributes:
        worker_ms: Per worker (``"pose"``, ``"hands"``), its compute time of every frame [ms].
        worker_cpu_ms: Per worker, its process's CPU time of every frame (all threads) [ms].
    """

    name = "mediapipe"

    def __init__(self, settings: CaptureSettings = CaptureSettings(parallel=True), estimator=mediapipe_estimator):
        self.settings = settings
        self.make_estimator = estimator
        self.worker_ms: dict[str, list[float]] = {"pose": [], "hands": []}
        self.worker_cpu_ms: dict[str, list[float]] = {"pose": [], "hands": []}
        self._procs: dict = {}
        self._conns: dict = {}
        self._block: shared_memory.SharedMemory | None = None

    def open(self) -> None:
        context = multiprocessing.get_context("spawn")
        for kind in ("pose", "hands"):
            parent, child = context.Pipe()
            proc = context.Process(target=_worker_main, args=(kind, self.settings, self.make_estimator, child),
                                   name=f"dextele-{kind}", daemon=True)
            proc.start()
            child.close()
            self._procs[kind], self._conns[kind] = proc, parent
        for kind in self._conns:
            self._receive(kind, START_TIMEOUT_S)
        self._last_pose: PoseResult | None = None

    def process(self, packet: Packet) -> Packet:
        image = np.ascontiguousarray(packet.data["image"], dtype=np.uint8)
        if self._block is None or self._block.size < image.nbytes:
            self._release_block()
            self._block = shared_memory.SharedMemory(create=True, size=image.nbytes)
        np.ndarray(image.shape, dtype=np.uint8, buffer=self._block.buf)[...] = image
        self._conns["pose"].send((self._block.name, image.shape, None))
        self._conns["hands"].send((self._block.name, image.shape, self._last_pose))
        packet.data["pose"] = self._last_pose = self._receive("pose", FRAME_TIMEOUT_S)
        packet.data["hands"] = self._receive("hands", FRAME_TIMEOUT_S)
        return packet

    def _receive(self, kind: str, timeout_s: float):
        conn = self._conns[kind]
        if not conn.poll(timeout_s):
            alive = self._procs[kind].is_alive()
            raise WorkerError(f"mediapipe {kind} worker: no answer in {timeout_s:.0f} s"
                              + ("" if alive else f" (exited with status {self._procs[kind].exitcode})"))
        try:
            message = conn.recv()
        except EOFError:
            raise WorkerError(f"mediapipe {kind} worker exited with status {self._procs[kind].exitcode}") from None
        if message[0] == "error":
            raise WorkerError(f"mediapipe {kind} worker: {message[1]}")
        if message[0] == "ok":
            self.worker_ms[kind].append(message[2])
            self.worker_cpu_ms[kind].append(message[3])
            return message[1]
        return None

    def _release_block(self) -> None:
        if self._block is not None:
            self._block.close()
            self._block.unlink()
            self._block = None

    def close(self) -> None:
        for kind, conn in self._conns.items():
            try:
                conn.send(None)
            except OSError:  # the worker is gone already
                pass
        for kind, proc in self._procs.items():
            proc.join(timeout=10.0)
            if proc.is_alive():
                proc.terminate()
                proc.join()
            self._conns[kind].close()
        self._procs, self._conns = {}, {}
        self._release_block()
