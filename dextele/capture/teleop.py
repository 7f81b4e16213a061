"""The live teleoperation loop: capture -> streaming retarget -> grasp policy -> robot simulation -> record.

Every step is a :class:`~dextele.capture.pipeline.Stage`; :func:`build_stages` chains them for the chosen
input, and :class:`SessionRecorder` is the sink that keeps what the session produced and writes it as a
trajectory file (docs/retargeting.md: ``robot``, ``method``, ``fps``, ``joint_names``, ``q``, ``metrics``, plus
the session's own keys, see :meth:`SessionRecorder.save`); with ``record``, a second sink
(:class:`dextele.record.writer.EpisodeRecorder`) appends the session to a LeRobot dataset.

Inputs: a video file or a camera (through MediaPipe, the ``capture`` extra), or a motion file replayed
frame by frame as if it were live (``--motion``; no MediaPipe needed).
"""

from __future__ import annotations

import collections
import json
import threading
import time
import warnings
from typing import Any, Iterator

import numpy as np

from dextele.capture.pipeline import Packet, RunResult, Stage
from dextele.errors import InputError, RetargetError
from dextele.motion.conditioning import OneEuroParams, StreamingConditioner
from dextele.trajectory import Trajectory


class MotionReplaySource:
    """Frames of a motion clip, one at a time, as a live source would give them.

    Args:
        motion: The clip (:class:`dextele.motion.Motion`).
        max_frames: Stop after this many frames (None: the whole clip).
        realtime: Release frame k at ``k / fps`` seconds after the first, time-stamped then, like a camera
            (a live source: the loop drops what it cannot keep up with); False releases frames as fast as
            the loop takes them (throughput measurement).
        loops: Play the clip this many times in a row (a longer session from a short clip).
    """

    def __init__(self, motion, max_frames: int | None = None, realtime: bool = False, loops: int = 1):
        self.motion = motion
        self.fps = float(motion.fps)
        self.max_frames = max_frames
        self.realtime = realtime
        self.loops = max(1, int(loops))
        self.live = bool(realtime)

    def __len__(self) -> int:
        n = self.motion.T * self.loops
        return n if self.max_frames is None else min(n, self.max_frames)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        t0 = time.perf_counter()
        for k in range(len(self)):
            frame = {"motion": self.motion.frame(k % self.motion.T), "t": k / self.fps}
            if self.realtime:  # frame k is due k / fps after the first, as from a camera
                frame["t_capture"] = t0 + k / self.fps
                time.sleep(max(0.0, frame["t_capture"] - time.perf_counter()))
            yield frame


class ScriptedSource:
    """The scripted reach-grasp-lift-place session (:mod:`dextele.grasp.scripted`) as a live source: each
    frame carries the script's joint targets (``q_target`` [N]) instead of a human motion.

    Args:
        robot: The robot.
        sides: The hands that reach and grasp (the others stay neutral).
        fps: Frame rate [1/s].
        seed: Draws the operator's grasp posture of each hand (as ``dextele grasp sim`` draws it).
        object_name: The catalog object each hand reaches for (None: the catalog's first; the way in goes
            over its table when the straight one would not).
        realtime: Release frame k no earlier than ``k / fps`` seconds after the first.
        max_frames: Stop after this many frames (None: the whole script).
    """

    def __init__(self, robot, sides, fps: float = 30.0, seed: int = 0, realtime: bool = False,
                 max_frames: int | None = None, object_name: str | None = None):
        from dextele.grasp.objects import load_catalog
        from dextele.grasp.robot_scene import grasp_hands, plan_grasp
        from dextele.grasp.scripted import ScriptTiming, script, waypoints
        from dextele.grasp.trial import sample_setup

        catalog = load_catalog()
        obj = catalog.get(object_name or catalog.names()[0])
        hands = grasp_hands(robot)
        plans = {side: plan_grasp(robot, side) for side in sides}
        postures = {side: sample_setup(catalog, catalog.id_of(obj.label), seed * 2 + (side == "right"),
                                       hand=hands[side]).operator_posture for side in sides}
        ways = {side: waypoints(robot, plans[side], ScriptTiming(), obj) for side in sides}
        self.targets, self.phases = script(robot, plans, postures, fps, arm_waypoints=ways)
        self.fps, self.realtime, self.max_frames = float(fps), realtime, max_frames
        self.live = bool(realtime)

    def __len__(self) -> int:
        n = len(self.targets)
        return n if self.max_frames is None else min(n, self.max_frames)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        t0 = time.perf_counter()
        for k in range(len(self)):
            if self.realtime:
                delay = t0 + k / self.fps - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            yield {"q_target": self.targets[k], "t": k / self.fps}


class LimitStage(Stage):
    """``data["q_target"]`` [N] -> ``data["q_retarget"]`` [N] through the robot's motion limiter
    (:class:`dextele.retarget.limiter.MotionLimiter`, from the neutral pose), for sources of joint targets."""

    name = "limit"

    def __init__(self, robot, fps: float, limit: bool = True):
        from dextele.retarget.limiter import MotionLimiter, MotionLimits

        self.robot, self.fps, self.limit = robot, float(fps), limit
        self._limits = MotionLimits.from_robot(robot)
        self._make = MotionLimiter

    def open(self) -> None:
        self.limiter = self._make(self._limits, self.fps, start=self.robot.neutral)

    def process(self, packet: Packet) -> Packet:
        target = np.asarray(packet.data.pop("q_target"), dtype=float)
        packet.data["q_retarget"] = self.limiter.step(target) if self.limit else target
        return packet


class RetargetStage(Stage):
    """``data["motion"]`` (one frame) -> ``data["q_retarget"]`` [N] through ``retargeter.step``.

    A retargeter with a ``lag`` of K frames (SAG-GCN's ``lookahead``) gives frame ``i − K``'s command at
    frame i: the packet's ``t_source`` becomes that frame's (the latency is counted from the frame the command
    is for) and ``data["lag"]`` is K. Its first K commands hold the robot where it starts.

    Args:
        retargeter: A :class:`dextele.retarget.base.Retargeter` (or anything with ``step(frame)`` and
            ``reset()``).
        n_joints: Expected length of the result (the robot's actuated joints).
    """

    name = "retarget"

    def __init__(self, retargeter, n_joints: int):
        self.retargeter = retargeter
        self.n_joints = n_joints
        self._sources: collections.deque = collections.deque()  # with a lag: the waiting frames' t_source
        self._lag = 0

    def open(self) -> None:
        from dextele.retarget.base import lag_of

        self.retargeter.reset()
        self._sources.clear()
        self._lag = lag_of(self.retargeter)  # fixed for the session (a method option)
        warm = getattr(self.retargeter, "warm_up", None)  # before the source starts (Retargeter.warm_up)
        if warm is not None:
            warm()

    def process(self, packet: Packet) -> Packet:
        q = np.asarray(self.retargeter.step(packet.data["motion"]), dtype=float).reshape(-1)
        if q.shape != (self.n_joints,):
            raise RetargetError(f"retargeter {type(self.retargeter).__name__}.step returned shape {q.shape}; "
                                f"expected ({self.n_joints},)")
        packet.data["q_retarget"] = q
        lag = self._lag
        if lag:
            self._sources.append(packet.t_source)
            if len(self._sources) > lag:
                packet.t_source = self._sources.popleft()  # the frame this command is for
            packet.data["lag"] = lag
        return packet


class TeleopInputError(InputError):
    """A teleop option does not fit (no input, two inputs, unknown method, ...)."""


def make_retargeter(robot, method: str | None, robot_paths=(), fallback: str | None = None, **options):
    """A streaming retargeter from the plugin registry (kind ``retarget_method``).

    Args:
        robot: The :class:`~dextele.robot.Robot`.
        method: Method name (None: the registry default, ``sag-gcn``).
        robot_paths: Extra robot folders (for the registry).
        fallback: Method used, with a warning, when ``method`` cannot be constructed for this robot (e.g.
            no checkpoint); None: registry.yaml's ``defaults.retarget_baseline``; an empty string: no fallback.
        options: Passed to :func:`dextele.retarget.api.make_retargeter` (``limit``, ``start``) and the
            method's constructor.

    Returns:
        ``(retargeter, method_name)``.

    Raises:
        PluginError: the method (and the fallback) is not registered.
    """
    from dextele.plugins import default, get_registry
    from dextele.retarget.api import make_retargeter as build

    name = method or default("retarget_method")
    fallback = default("retarget_baseline") if fallback is None else fallback
    try:
        return build(name, robot, **options), name
    except InputError as exc:
        if not fallback or fallback == name or method is not None:
            raise
        if fallback not in get_registry(robot_paths).names("retarget_method"):
            raise
        warnings.warn(f"retarget method {name!r} unavailable for {robot.name} ({exc}); using {fallback!r}",
                      stacklevel=2)
        options.pop("checkpoint", None)
        options.pop("lookahead", None)  # the fallback's own timing
        return build(fallback, robot, **options), fallback


class SessionRecorder:
    """The sink of the loop: keeps every frame's results and writes the session as a trajectory file.

    Args:
        robot: The :class:`~dextele.robot.Robot` (joint names and the file's ``robot`` key).
        method: Retargeting method name.
        fps: Frame rate of the input [1/s].
    """

    def __init__(self, robot, method: str, fps: float):
        self.robot = robot
        self.method = method
        self.fps = float(fps)
        self.q_retarget: list[np.ndarray] = []
        self.q_command: list[np.ndarray] = []
        self.q_measured: list[np.ndarray] = []
        self.hand_force: list[np.ndarray] = []
        self.t: list[float] = []
        self.index: list[int] = []
        self.latency_ms: list[float] = []
        self.motion_frames: list = []
        self.images: list[np.ndarray] = []
        self.lag = 0  # frames between a packet's motion and its command's (the retargeter's lag)

    def __call__(self, packet: Packet) -> None:
        data = packet.data
        q = data["q_retarget"]
        self.q_retarget.append(q)
        self.q_command.append(data.get("q_command", q))
        if "q_measured" in data:
            self.q_measured.append(data["q_measured"])
        if "hands" in data:
            n = max(len(h["force"]) for h in data["hands"].values())
            self.hand_force.append(np.stack([data["hands"][side]["force"] if side in data["hands"]
                                             else np.full(n, np.nan) for side in ("left", "right")]))
        if "motion" in data:
            self.motion_frames.append(data["motion"])
        self.lag = int(data.get("lag", 0))
        self.t.append(float(data["t"]))
        self.index.append(packet.index)
        self.latency_ms.append((packet.t_done - packet.t_source) * 1e3)

    def __len__(self) -> int:
        return len(self.q_command)

    def motion(self):
        """The human motion the loop saw, as one clip (None when no frame carried one)."""
        if not self.motion_frames:
            return None
        from dextele.motion import Motion

        first = self.motion_frames[0]
        arrays = {k: np.concatenate([m.arrays()[k] for m in self.motion_frames]) for k in first.arrays()}
        return Motion(fps=self.fps, meta=dict(first.meta), **arrays)

    def save(self, path, result: RunResult, metrics: dict | None = None, extra_meta: dict | None = None) -> None:
        """Write the session atomically.

        Keys: ``robot``, ``method``, ``fps``, ``joint_names`` [N], ``q`` [T, N] (the command sent to the
        robot: retargeted arms, hands after the grasp policy), ``metrics`` (JSON), and
        ``q_retarget`` [T, N] (before the grasp policy), ``t`` [T] input time stamps [s], ``frame_index``
        [T], ``latency_ms`` [T] (input to command), ``session`` (JSON: stage timings, fps, options);
        when a simulation ran also ``q_measured`` [T, N], and with a grasp policy ``hand_force`` [T, 2, A] [g]
        (the left and right hands' six force readings, Inspire actuator order; NaN for a hand that does not
        grasp).

        Raises:
            TeleopInputError: nothing was recorded.
        """
        if not self.q_command:
            raise TeleopInputError(f"{path}: session: no frame reached the robot; nothing to record")
        extra = {
            "q_retarget": np.stack(self.q_retarget),
            "t": np.asarray(self.t),
            "frame_index": np.asarray(self.index, dtype=np.int64),
            "latency_ms": np.asarray(self.latency_ms),
            "session": np.str_(json.dumps({**result.summary(), **(extra_meta or {})})),
        }
        if len(self.q_measured) == len(self.q_command):
            extra["q_measured"] = np.stack(self.q_measured)
        if len(self.hand_force) == len(self.q_command):
            extra["hand_force"] = np.stack(self.hand_force)
        Trajectory(robot=self.robot.name, method=self.method, fps=self.fps,
                   joint_names=self.robot.descriptor.actuated_joints, q=np.stack(self.q_command),
                   metrics=metrics or {}, extra=extra).save(path)


class LandmarksToMotionStage(Stage):
    """``data["landmarks"]`` (a :class:`~dextele.capture.landmarks.LandmarkFrame`) -> ``data["motion"]`` (T = 1),
    conditioned causally (:class:`~dextele.motion.conditioning.StreamingConditioner`: flips, outliers, then
    the One-Euro filter, so that a flip is repaired before it can be smoothed into its neighbours).

    Args:
        fps: Frame rate of the input [1/s].
        image_wh: Image width, height [px].
        source: Name of the input (for messages and the motion's meta).
        one_euro: Filter parameters, None for no filtering (default: on, with
            :class:`~dextele.motion.conditioning.OneEuroParams`).
    """

    name = "to_motion"

    def __init__(self, fps: float, image_wh: tuple[int, int], source: str,
                 one_euro: OneEuroParams | None = OneEuroParams()):
        from dextele.capture.landmarks import LandmarkSequence

        self._sequence_type = LandmarkSequence
        self.fps, self.image_wh, self.source = fps, image_wh, source
        self.conditioner = StreamingConditioner(fps, one_euro=one_euro)

    def open(self) -> None:
        self.conditioner.reset()

    def process(self, packet: Packet) -> Packet:
        from dextele.capture.capture import landmarks_to_motion

        one = self._sequence_type(self.fps, self.image_wh)
        one.append(packet.data.pop("landmarks"))
        # conditioned here, causally: the whole-clip conditioning of a one-frame clip would only cost time
        packet.data["motion"] = self.conditioner.step(landmarks_to_motion(one.arrays(), source=self.source,
                                                                          condition=False))
        return packet


def run_teleop(video=None, camera=None, motion_path=None, robot="yumi", robot_paths=(), method=None,
               checkpoint=None, grasp_policy=None, vlm=None, object_name=None, sim=True, output=None,
               video_out=None, realtime=False, loops=1, filter_params: dict | None = None,
               max_frames: int | None = None, pipelined: bool = True, queue_size: int = 2,
               retargeter=None, split_mediapipe: bool = False, limit: bool = True, viewer=None,
               capture_quality: str | None = None, scripted: bool = False, hands=("left", "right"),
               seed: int = 0, record=None, task: str | None = None, lookahead: int = 0) -> dict:
    """Assemble and run one teleoperation session (see ``dextele teleop --help`` for the options).

    ``retargeter`` (an object with ``step(frame)`` and ``reset()``) replaces the registry lookup of
    ``method`` (API use: a retargeter already built, or one that is not a registered plugin).
    ``split_mediapipe`` runs MediaPipe Pose and Hands as two pipelined stages instead of one.
    ``capture_quality`` names the MediaPipe settings (:data:`~dextele.capture.mediapipe_stages.QUALITIES`;
    None: ``fast`` for a live source, ``full`` otherwise). A live source (a camera, ``realtime``) feeds the
    loop through a newest-frame slot: frames the loop cannot keep up with are dropped and counted.
    Every command passes the motion limiter (:mod:`dextele.retarget.limiter`), starting from the robot's
    neutral pose, so the first frames ramp there; ``limit=False`` is for research only.
    ``viewer`` (a :class:`dextele.viewer.Viewer` of the same robot) shows every frame live (:class:`ViewerStage`)
    and, once the loop ends, holds the recorded session on a timeline (:func:`replay_session`).
    ``scripted`` replaces the human input by the scripted reach-grasp-lift-place session of ``hands``
    (:class:`ScriptedSource`, ``seed`` draws the operator's grasp postures); with a grasp policy each hand in
    ``hands`` grasps its own object in the robot's scene.
    ``record`` (a folder) appends the session, with the scene camera when the robot is simulated, as the next
    episode of a LeRobot dataset there (:class:`dextele.record.writer.EpisodeRecorder`, task text ``task``).
    ``lookahead`` (frames) is the method's option of that name (:attr:`Retargeter.looks_ahead`): each command
    waits for that many frames after its own, and the latency grows by ``lookahead / fps``.

    Returns:
        ``{"input", "robot", "method", "grasp_policy", "timings", "metrics", "output", "video_out", "record"}``;
        ``timings`` is :meth:`RunResult.summary` (fps, per-stage p50/p95/mean [ms], bottleneck, latency).
    """
    from dextele.capture.pipeline import Pipeline
    from dextele.robot import load_robot

    stages: list[Stage] = []
    robot_obj = load_robot(robot, robot_paths)
    if scripted:
        source = ScriptedSource(robot_obj, hands, fps=30.0, seed=seed, realtime=realtime, max_frames=max_frames,
                                object_name=object_name)
        input_name, source_name, fps = "scripted reach-grasp-lift-place", "script", source.fps
    elif motion_path is not None:
        from dextele.motion import load_motion

        source = MotionReplaySource(load_motion(motion_path), max_frames=max_frames, realtime=realtime, loops=loops)
        input_name, source_name, fps = str(motion_path), "replay", source.fps
    else:
        from dextele.capture.mediapipe_stages import AssembleStage, FrameSource, capture_settings, mediapipe_stages

        source = FrameSource(video=video, camera=camera, max_frames=max_frames, realtime=realtime, loops=loops)
        input_name, source_name, fps = source.name, "read", source.fps
        one_euro = OneEuroParams(**filter_params) if filter_params is not None else None
        settings = capture_settings(capture_quality or ("full" if split_mediapipe else None), source.live)
        if split_mediapipe and settings.parallel:
            raise TeleopInputError("teleop: --split-mediapipe splits the in-process MediaPipe stages; "
                                   "it needs --capture-quality full")
        stages += [*mediapipe_stages(split_mediapipe, settings), AssembleStage(source.image_wh, None),
                   LandmarksToMotionStage(fps, source.image_wh, source.name, one_euro=one_euro)]
    options = {"checkpoint": checkpoint} if checkpoint else {}
    if lookahead:
        from dextele.plugins import default
        from dextele.retarget.api import looks_ahead

        name = method or default("retarget_method")
        if scripted or retargeter is not None or not looks_ahead(name) or not limit:
            raise TeleopInputError(f"teleop: --lookahead {lookahead}: "
                                   + ("--scripted has no retargeting method" if scripted else
                                      "set it on the retargeter given" if retargeter is not None else
                                      "--no-limit: its first commands wait, and only the limiter holds the "
                                      "robot meanwhile" if not limit else
                                      f"method {name!r} does not look ahead") + "; expected a method that "
                                   "does (sag-gcn), with the motion limiter")
        options["lookahead"] = lookahead
    if scripted:
        method_name = "scripted"
    elif retargeter is None:
        retargeter, method_name = make_retargeter(robot_obj, method, robot_paths, limit=limit,
                                                  start=robot_obj.neutral, **options)
    else:
        from dextele.retarget.limiter import LimitedRetargeter

        method_name = method or getattr(retargeter, "name", "") or type(retargeter).__name__
        if limit and not isinstance(retargeter, LimitedRetargeter):
            retargeter = LimitedRetargeter(retargeter, start=robot_obj.neutral, robot=robot_obj)
    n = len(robot_obj.descriptor.actuated_joints)
    stages.append(LimitStage(robot_obj, fps, limit) if scripted else RetargetStage(retargeter, n))
    if sim or grasp_policy or video_out:
        from dextele.capture.robot_stage import make_robot_stages

        stages += make_robot_stages(robot_obj, fps=fps, grasp_policy=grasp_policy, vlm=vlm,
                                    object_name=object_name, video_out=video_out, sides=hands,
                                    render=record is not None)

    if viewer is not None:
        if viewer.robot.name != robot_obj.name:
            raise TeleopInputError(f"teleop: the viewer shows {viewer.robot.name}; expected a viewer of "
                                   f"{robot_obj.name}, the robot of this session")
        stages.append(ViewerStage(viewer))
    recorder = SessionRecorder(robot_obj, method_name, fps)
    episode = None
    if record is not None:
        from dextele.record.writer import EpisodeRecorder

        episode = EpisodeRecorder(record, robot_obj, fps, task=task)
    from dextele.capture.native_logs import native_log_filter
    from dextele.progress import advance, progress_bar

    def sink(packet: Packet) -> None:
        recorder(packet)
        if episode is not None:
            episode(packet)
        advance()

    total = len(source) if motion_path is not None or scripted else source.frame_count
    try:
        with progress_bar(total, "teleop"), native_log_filter(None if motion_path is None else False):
            result = Pipeline(stages, queue_size=queue_size, pipelined=pipelined, live=source.live).run(
                source, sink=sink, source_name=source_name)
    except BaseException:
        if episode is not None:
            episode.discard()
        raise
    for stage in stages:
        finish = getattr(stage, "finish", None)
        if finish is not None:
            finish()

    metrics = _session_metrics(recorder, robot_obj)
    grasp = next((s.report() for s in stages if getattr(s, "name", "") == "grasp"), None)
    if viewer is not None and len(recorder):
        replay_session(viewer, recorder)
    if output:
        recorder.save(output, result, metrics=metrics, extra_meta={
            "input": input_name, "grasp": grasp, "vlm": vlm})
    recorded = None
    if episode is not None:
        recorded = episode.save({"input": input_name, "method": method_name, "grasp_policy": grasp_policy,
                                 "grasp": grasp, "vlm": vlm, "metrics": metrics, "timings": result.summary()})
    return {"input": input_name, "robot": robot_obj.name, "method": method_name, "grasp_policy": grasp_policy,
            "grasp": grasp, "timings": result.summary(), "metrics": metrics, "output": output,
            "video_out": video_out, "record": recorded}


class ViewerStage(Stage):
    """Shows the loop in a :class:`dextele.viewer.Viewer`: the command (``q_command``, else ``q_retarget``), the
    human frame mapped onto the robot, its wrist and finger errors, and the grasp force readings
    (``hand_force``) when a grasp policy runs.

    The stage only hands each frame to a drawing thread and returns, so the loop does not wait for drawing:
    the thread draws at most :attr:`MAX_DRAW_HZ` frames a second, the newest one each time (``drawn`` and
    ``skipped`` count them); it still shares the CPU with the loop (docs/viewer.md has the measured cost).
    The live figures map each frame with the stream's running arm and hand lengths
    (:class:`~dextele.motion.mapping.HumanLengths`, as the retargeter does), so they can differ slightly from
    the session's metrics, which map the whole clip.
    """

    name = "view"
    #: [Hz] most frames drawn per second (a browser shows no more; drawing less leaves the CPU to the loop)
    MAX_DRAW_HZ = 30.0

    def __init__(self, viewer):
        self.viewer = viewer
        self.drawn = self.skipped = 0
        self._latest = None
        from dextele.motion.mapping import HumanLengths

        self._lengths = HumanLengths()  # the skeleton scaled like the retargeter's stream, not frame by frame
        self._ready = threading.Condition()
        self._open = False
        self._error: BaseException | None = None

    def open(self) -> None:
        self._open = True
        self._thread = threading.Thread(target=self._draw_loop, name="dextele-view", daemon=True)
        self._thread.start()

    def process(self, packet: Packet) -> Packet:
        data = packet.data
        frame = (packet.index, float(data["t"]), np.array(data.get("q_command", data["q_retarget"])),
                 data.get("motion"), data.get("hand_force"))
        with self._ready:
            if self._latest is not None:
                self.skipped += 1
            self._latest = frame
            self._ready.notify()
        return packet

    def close(self) -> None:
        with self._ready:
            self._open = False
            self._ready.notify()
        self._thread.join()
        if self._error is not None:
            raise self._error

    def _draw_loop(self) -> None:
        last = -np.inf
        while True:
            time.sleep(max(0.0, last + 1.0 / self.MAX_DRAW_HZ - time.perf_counter()))
            last = time.perf_counter()
            with self._ready:
                while self._latest is None and self._open:
                    self._ready.wait()
                frame, self._latest = self._latest, None
            if frame is None:  # closed with nothing left to draw
                return
            try:
                self._draw(*frame)
            except BaseException as exc:  # raised again by close(), in the loop's thread
                self._error = exc
                return
            self.drawn += 1

    def _draw(self, index: int, t: float, q: np.ndarray, motion_frame, hand_force) -> None:
        from dextele.metrics import per_frame
        from dextele.motion.mapping import map_to_robot
        from dextele.viewer import Skeleton

        info: dict = {"frame": index, "t [s]": round(t, 3)}
        human = None
        if motion_frame is not None:
            kin = self.viewer.kin
            targets = map_to_robot(motion_frame, kin, self._lengths.update(motion_frame, kin))
            human = Skeleton.from_targets(targets, 0)
            m = per_frame(motion_frame, kin, q[None], targets)
            for side in ("left", "right"):
                info[f"{side} wrist error [m]"] = m["wrist"][side][0]
                info[f"{side} finger error [rad]"] = m["finger"][side][0]
        if hand_force is not None:
            info["hand_force"] = hand_force
        self.viewer.show_frame(q, human, info)


def replay_session(viewer, recorder: SessionRecorder):
    """Put the recorded session on the viewer's timeline (slider, play, per-frame figures).

    Returns:
        The :class:`dextele.viewer.TrajectoryPlayer`.
    """
    from dextele.motion.mapping import map_to_robot
    from dextele.robot.kinematics import kinematics_of
    from dextele.viewer import Skeleton, TrajectoryPlayer, frame_figures

    q = np.stack(recorder.q_command)
    motion = recorder.motion()
    targets = skeletons = None
    if motion is not None:
        targets = map_to_robot(motion, kinematics_of(recorder.robot))
        skeletons = [Skeleton.from_targets(targets, t) for t in range(len(q))]
    extra = {"latency_ms": np.asarray(recorder.latency_ms)}
    if len(recorder.hand_force) == len(q):
        extra["hand_force"] = np.stack(recorder.hand_force)[:, 1]   # the viewer draws the right hand's
    figures = frame_figures(recorder.robot, q, recorder.fps, motion, targets, extra)
    return TrajectoryPlayer(viewer, q, recorder.fps, skeletons, figures)


def _session_metrics(recorder: SessionRecorder, robot) -> dict:
    """The paper's metrics of the commanded trajectory against the motion the loop saw ({} if unavailable)."""
    try:
        from dextele.metrics import evaluate
        from dextele.robot.kinematics import kinematics_of
    except ImportError:
        return {}
    motion = recorder.motion()
    lag = recorder.lag  # each command against the frame it is for
    if motion is None or len(recorder) - lag < 3 or motion.T != len(recorder):
        return {}
    return evaluate(motion.slice(0, motion.T - lag), kinematics_of(robot), np.stack(recorder.q_command)[lag:])
