"""A small streaming pipeline: a source, stages in threads, bounded queues, per-stage timing.

A live teleoperation loop is a chain ``source -> stage 1 -> ... -> stage n -> sink``. Run sequentially,
each frame waits for every stage; run as a pipeline, every stage has its own thread and the stages talk
through bounded queues, so capture of frame k+1 overlaps retargeting of frame k. The bounded queues give
back-pressure (a slow stage slows the source instead of letting frames pile up) and keep the latency
bounded.

A *live* source (a camera, or a file played at its own rate) does not wait for the loop: the frames come
when they come. ``Pipeline(..., live=True)`` reads such a source in its own thread into a
:class:`NewestSlot` in front of the first stage: the loop always takes the newest frame, a frame not taken
before the next one arrives is dropped (and counted), so the latency stays bounded by the loop's own
time per frame instead of growing with a backlog. The first stage takes a frame from the slot only while
fewer than ``queue_size`` frames are between it and the sink, so a backlog cannot build up behind a slow
later stage either.

Threads rather than processes: the heavy work of every stage (MediaPipe graphs, torch, Pinocchio, MuJoCo)
runs in C++ code that releases the GIL, so threads overlap on the machine's cores without pickling frames
between processes.

Example::

    pipeline = Pipeline([MyStage(), OtherStage()], queue_size=2)
    result = pipeline.run(source_items, sink=lambda packet: ...)
    print(result.summary())
"""

from __future__ import annotations

import abc
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from dextele.errors import DexTeleError, InputError


@dataclass
class Packet:
    """One frame travelling down the pipeline.

    Attributes:
        index: Frame number at the source (0, 1, ...).
        t_source: ``time.perf_counter()`` when the source produced it [s]: the frame's ``data["t_capture"]``
            when the source stamps one (a camera frame's arrival), else when the source returned it.
        data: What the stages read and add, by key (e.g. ``"image"``, ``"motion"``, ``"q"``).
        timings_ms: Processing time of each stage for this frame, by stage name [ms].
        t_done: ``time.perf_counter()`` when it reached the sink [s].
    """

    index: int
    t_source: float
    data: dict[str, Any] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    t_done: float = float("nan")


class Stage(abc.ABC):
    """One step of the loop. Subclasses implement :meth:`process`.

    :meth:`open` and :meth:`close` run in the thread that calls :meth:`process`, so a stage may create
    thread-bound resources (a MediaPipe graph, an OpenGL context) there.
    """

    name: str = "stage"

    def open(self) -> None:
        """Acquire resources before the first frame (default: nothing)."""

    @abc.abstractmethod
    def process(self, packet: Packet) -> Packet | None:
        """Handle one frame: read from and add to ``packet.data``.

        Returns:
            The packet to pass on, or None to drop this frame.
        """

    def close(self) -> None:
        """Release resources after the last frame (default: nothing)."""


class FunctionStage(Stage):
    """A stage made from a function ``data -> None`` that edits ``packet.data`` in place."""

    def __init__(self, name: str, fn: Callable[[dict[str, Any]], None]):
        self.name = name
        self._fn = fn

    def process(self, packet: Packet) -> Packet:
        self._fn(packet.data)
        return packet


@dataclass
class RunResult:
    """What a run measured.

    Attributes:
        frames: Frames that reached the sink.
        dropped: Frames a stage dropped.
        wall_s: From the first frame produced to the last frame at the sink [s].
        stage_ms: Per stage, the processing time of every frame [ms].
        latency_ms: Per frame, source to sink [ms] (includes queue waits).
        pipelined: Whether stages ran in their own threads.
        captured: Frames the source produced.
        dropped_stale: Frames of a live source replaced by a newer one before the loop took them.
        live: Whether the source was read as a live source (:class:`NewestSlot`).
    """

    frames: int
    dropped: int
    wall_s: float
    stage_ms: dict[str, list[float]]
    latency_ms: list[float]
    pipelined: bool
    captured: int = 0
    dropped_stale: int = 0
    live: bool = False

    @property
    def fps(self) -> float:
        """Throughput: frames at the sink per second of wall time [1/s]."""
        if self.frames < 2 or self.wall_s <= 0:
            return float("nan")
        return (self.frames - 1) / self.wall_s

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures: frames captured / at the sink / dropped, fps, and per stage and end to end
        (capture time stamp -> sink) p50, p95 and mean [ms]."""
        stage_stats = {name: stats(values) for name, values in self.stage_ms.items()}
        busiest = max(stage_stats, key=lambda n: stage_stats[n]["mean"]) if stage_stats else None
        return {
            "frames": self.frames,
            "captured": self.captured,
            "dropped": self.dropped,
            "dropped_stale": self.dropped_stale,
            "live": self.live,
            "wall_s": round(self.wall_s, 4),
            "fps": round(self.fps, 2),
            "pipelined": self.pipelined,
            "stages_ms": stage_stats,
            "sum_of_stage_means_ms": round(sum(s["mean"] for s in stage_stats.values()), 3),
            "bottleneck": busiest,
            "latency_ms": stats(self.latency_ms),
        }


def stats(values) -> dict[str, float]:
    """p50, p95 (linear interpolation between order statistics, numpy's default) and mean of ``values``,
    rounded to 3 decimals; NaN for no values."""
    if len(values) == 0:
        return {"p50": float("nan"), "p95": float("nan"), "mean": float("nan")}
    arr = np.asarray(values, dtype=float)
    return {"p50": round(float(np.percentile(arr, 50)), 3), "p95": round(float(np.percentile(arr, 95)), 3),
            "mean": round(float(arr.mean()), 3)}


class NewestSlot:
    """A mailbox for one item where the newest wins: :meth:`put` never waits and replaces an item nobody
    took yet (counted in :attr:`dropped`); :meth:`get` waits for an item.

    Attributes:
        dropped: Items replaced before anyone took them.
        put_count: Items put.
    """

    def __init__(self):
        self._ready = threading.Condition()
        self._item: Any = None
        self._full = False
        self.dropped = 0
        self.put_count = 0

    def put(self, item: Any, timeout: float | None = None) -> None:
        """Leave ``item`` for the next :meth:`get`, replacing an untaken one (``timeout`` is ignored: a
        put never waits; the argument keeps the signature of :meth:`queue.Queue.put`)."""
        with self._ready:
            if self._full:
                self.dropped += 1
            self._item, self._full = item, True
            self.put_count += 1
            self._ready.notify()

    def get(self, timeout: float | None = None) -> Any:
        """Take the item, waiting up to ``timeout`` [s] (None: forever).

        Raises:
            queue.Empty: nothing arrived in time.
        """
        with self._ready:
            if not self._ready.wait_for(lambda: self._full, timeout=timeout):
                raise queue.Empty
            item, self._item, self._full = self._item, None, False
            return item


class PipelineError(DexTeleError):
    """A stage raised; the message names the stage and the frame."""


_END = object()


class Pipeline:
    """Stages run either sequentially or each in its own thread with bounded queues between them.

    Args:
        stages: The stages, in order.
        queue_size: Capacity of each queue between two threads (>= 1). Small keeps latency low. Live,
            also the most frames between the slot and the sink: the first stage takes a new frame only
            when fewer are in flight, so a slow stage further down cannot build a backlog either.
        pipelined: False runs every stage in one thread, one frame at a time (the baseline).
        live: Read the source in a thread of its own into a :class:`NewestSlot` in front of the first
            stage (module docstring); the source starts once every stage is open. Sequential and live, the
            stages run one after another in a single thread behind the slot.
    """

    def __init__(self, stages: list[Stage], queue_size: int = 2, pipelined: bool = True, live: bool = False):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        names = [s.name for s in stages]
        if len(set(names)) != len(names):
            raise ValueError(f"stage names must be unique, got {names}")
        self.stages = stages
        self.queue_size = queue_size
        self.pipelined = pipelined
        self.live = live

    def run(self, source: Iterable[dict[str, Any]], sink: Callable[[Packet], None] | None = None,
            source_name: str = "source") -> RunResult:
        """Feed every item of ``source`` through the stages and hand each finished packet to ``sink``.

        Args:
            source: Yields the initial ``data`` dict of each frame. Time spent inside the iterator is
                reported as the stage ``source_name``.
            sink: Called in the caller's thread with every packet that went through all stages, in order.
            source_name: Name of the source in the timings.

        Returns:
            The :class:`RunResult`.

        Raises:
            PipelineError: a stage (or the source) raised; names it and the frame. Every thread is
                stopped and every stage closed before this is raised.
        """
        if sink is None:
            sink = lambda packet: None  # noqa: E731
        stage_ms: dict[str, list[float]] = {source_name: [], **{s.name: [] for s in self.stages}}
        if any(s.name == source_name for s in self.stages):
            raise ValueError(f"a stage is called {source_name!r} like the source")
        counters = {"frames": 0, "dropped": 0, "captured": 0, "stale": 0, "t_first": None, "t_last": None}
        latency: list[float] = []

        def finish(packet: Packet) -> None:
            packet.t_done = time.perf_counter()
            for name, ms in packet.timings_ms.items():
                stage_ms[name].append(ms)
            latency.append((packet.t_done - packet.t_source) * 1e3)
            counters["frames"] += 1
            counters["t_last"] = packet.t_done
            sink(packet)

        def produce() -> Iterable[Packet]:
            iterator = iter(source)
            index = 0
            while True:
                t0 = time.perf_counter()
                try:
                    data = next(iterator)
                except StopIteration:
                    return
                except Exception as exc:
                    raise _StageFailure(source_name, index, exc) from exc
                t1 = time.perf_counter()
                t_source = float(data.get("t_capture", t0))
                if counters["t_first"] is None:
                    counters["t_first"] = t_source
                counters["captured"] += 1
                packet = Packet(index=index, t_source=t_source, data=data)
                packet.timings_ms[source_name] = (t1 - t0) * 1e3
                index += 1
                yield packet

        try:
            if self.live:
                groups = [[s] for s in self.stages] if self.pipelined or not self.stages else [self.stages]
                self._run_threads(produce(), finish, counters, groups, live=True)
            elif self.pipelined:
                self._run_threads(produce(), finish, counters, [[s] for s in self.stages])
            else:
                self._run_sequential(produce(), finish, counters)
        except _StageFailure as failure:
            if isinstance(failure.cause, InputError):
                raise failure.cause  # bad input keeps its own one-line message (exit status 2)
            raise PipelineError(
                f"stage {failure.stage!r} failed on frame {failure.index}: "
                f"{type(failure.cause).__name__}: {failure.cause}"
            ) from failure.cause
        wall = 0.0
        if counters["t_first"] is not None and counters["t_last"] is not None:
            wall = counters["t_last"] - counters["t_first"]
        return RunResult(frames=counters["frames"], dropped=counters["dropped"], wall_s=wall,
                         stage_ms=stage_ms, latency_ms=latency, pipelined=self.pipelined,
                         captured=counters["captured"], dropped_stale=counters["stale"], live=self.live)

    # ------------------------------------------------------------------------------------------------
    def _run_sequential(self, packets: Iterable[Packet], finish, counters) -> None:
        opened: list[Stage] = []
        try:
            for stage in self.stages:
                stage.open()
                opened.append(stage)
            for packet in packets:
                out: Packet | None = packet
                for stage in self.stages:
                    out = _timed(stage, out)
                    if out is None:
                        counters["dropped"] += 1
                        break
                if out is not None:
                    finish(out)
        finally:
            for stage in opened:
                stage.close()

    def _run_threads(self, packets: Iterable[Packet], finish, counters, groups: list[list[Stage]],
                     live: bool = False) -> None:
        """One thread for the source and one per group of stages (a group runs its stages in order)."""
        stop = threading.Event()
        all_open = threading.Event()
        opened_groups = [0]
        failures: list[_StageFailure] = []
        lock = threading.Lock()
        first: queue.Queue | NewestSlot = NewestSlot() if live else queue.Queue(maxsize=self.queue_size)
        queues = [first] + [queue.Queue(maxsize=self.queue_size) for _ in groups]
        in_flight = threading.Semaphore(self.queue_size)  # live: frames between the slot and the sink

        def put(q, item) -> bool:
            """Blocking put that gives up when the run is being stopped."""
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.05)
                    return True
                except queue.Full:
                    continue
            return False

        def fail(failure: _StageFailure) -> None:
            with lock:
                failures.append(failure)
            stop.set()

        def source_worker() -> None:
            try:
                if live:  # a live source starts when the loop can take frames
                    while not all_open.wait(0.05):
                        if stop.is_set():
                            return
                for packet in packets:
                    if not put(queues[0], packet):
                        return
            except _StageFailure as failure:
                fail(failure)
            finally:
                put(queues[0], _END)
                if live:
                    counters["stale"] = first.dropped

        def stage_worker(i: int, group: list[Stage]) -> None:
            inbox, outbox = queues[i], queues[i + 1]
            opened: list[Stage] = []
            gated = live and i == 0
            holding = False
            try:
                for stage in group:
                    try:
                        stage.open()
                    except Exception as exc:
                        raise _StageFailure(stage.name, -1, exc) from exc
                    opened.append(stage)
                with lock:
                    opened_groups[0] += 1
                    if opened_groups[0] == len(groups):
                        all_open.set()
                while True:
                    if gated and not holding:  # a permit per frame in flight, returned at the sink
                        if not in_flight.acquire(timeout=0.05):
                            if stop.is_set():
                                return
                            continue
                        holding = True
                    try:
                        item = inbox.get(timeout=0.05)
                    except queue.Empty:
                        if stop.is_set():
                            return
                        continue
                    holding = False
                    if item is _END:
                        return
                    out = item
                    for stage in group:
                        out = _timed(stage, out)
                        if out is None:
                            with lock:
                                counters["dropped"] += 1
                            if live:
                                in_flight.release()
                            break
                    if out is not None and not put(outbox, out):
                        return
            except _StageFailure as failure:
                fail(failure)
            finally:
                for stage in opened:
                    try:
                        stage.close()
                    except Exception as exc:
                        fail(_StageFailure(stage.name, -1, exc))
                put(outbox, _END)

        if not groups:
            all_open.set()
        threads = [threading.Thread(target=source_worker, name="dextele-source", daemon=True)]
        threads += [threading.Thread(target=stage_worker, args=(i, g), name=f"dextele-{g[0].name}", daemon=True)
                    for i, g in enumerate(groups)]
        for thread in threads:
            thread.start()
        try:
            last = queues[-1]
            while True:
                try:
                    item = last.get(timeout=0.05)
                except queue.Empty:
                    if stop.is_set() and not any(t.is_alive() for t in threads[1:]):
                        break
                    continue
                if item is _END:
                    break
                try:
                    finish(item)
                except Exception as exc:
                    fail(_StageFailure("sink", item.index, exc))
                    break
                if live:
                    in_flight.release()
        finally:
            stop.set()
            for thread in threads:
                thread.join(timeout=10.0)
        if failures:
            raise failures[0]


class _StageFailure(Exception):
    def __init__(self, stage: str, index: int, cause: BaseException):
        super().__init__(stage, index)
        self.stage, self.index, self.cause = stage, index, cause


def _timed(stage: Stage, packet: Packet) -> Packet | None:
    t0 = time.perf_counter()
    try:
        out = stage.process(packet)
    except Exception as exc:
        raise _StageFailure(stage.name, packet.index, exc) from exc
    if out is not None:
        out.timings_ms[stage.name] = (time.perf_counter() - t0) * 1e3
    return out
