"""Live input: the newest-frame slot drops and counts stale frames, capture-stamped latency, the hold on a lost
hand with dropped frames, hand crops mapped back to the whole image, and the two-process MediaPipe stage.

The slot tests run a fake fast source and a fake slow stage in lockstep (events, not sleeps), so which
frames are dropped is decided by the test, not by the machine's speed.
"""

import importlib.util
import queue
import threading

import numpy as np
import pytest

from dextele.capture.landmarks import (Box, hand_box_from_landmarks, hand_box_from_pose, square_box,
                                       ROI_MIN_FRACTION)
from dextele.capture.pipeline import FunctionStage, NewestSlot, Pipeline, RunResult, Stage, stats

HAS_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None and importlib.util.find_spec("cv2") is not None
WAIT_S = 10.0  # a safety net against a hung test only; no result depends on it


def test_newest_slot_keeps_the_newest_and_counts_the_rest():
    slot = NewestSlot()
    with pytest.raises(queue.Empty):
        slot.get(timeout=0.0)
    for k in range(4):
        slot.put(k)
    assert slot.get() == 3 and slot.dropped == 3 and slot.put_count == 4
    slot.put(4)
    assert slot.get(timeout=0.0) == 4 and slot.dropped == 3


class Lockstep:
    """A fast source and a slow stage in lockstep.

    The source gives frame k only once the stage has taken frame k - 1, except while the stage holds a
    frame listed in ``stall``: then the source gives the next ``stall[k]`` frames at once, and only after
    the last of them is in the slot does the stage finish frame k. So exactly ``stall[k] - 1`` frames are
    replaced in the slot before the stage takes the newest.
    """

    def __init__(self, n: int, stall: dict[int, int], t_capture=None):
        self.n, self.stall = n, stall
        self.t_capture = t_capture
        self.cond = threading.Condition()
        self.taken: list[int] = []
        self.released: set[int] = set()
        self.opened = False

    def _wait_taken(self, k: int) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: k in self.taken, timeout=WAIT_S), f"frame {k} never taken"

    def frame(self, k: int) -> dict:
        data = {"t": k / 30.0, "k": k, "opened_before": self.opened}
        if self.t_capture is not None:
            data["t_capture"] = self.t_capture[k]
        return data

    def source(self):
        k = 0
        while k < self.n:
            yield self.frame(k)
            if k in self.stall:
                self._wait_taken(k)
                burst = range(k + 1, min(self.n, k + 1 + self.stall[k]))
                for j in burst:
                    yield self.frame(j)
                with self.cond:
                    self.released.add(k)
                    self.cond.notify_all()
                k = burst[-1] if len(burst) else k
            self._wait_taken(k)
            k += 1

    def stage(self) -> Stage:
        loop = self

        class Slow(Stage):
            name = "slow"

            def open(self):
                loop.opened = True

            def process(self, packet):
                k = packet.data["k"]
                with loop.cond:
                    loop.taken.append(k)
                    loop.cond.notify_all()
                    if k in loop.stall:
                        assert loop.cond.wait_for(lambda: k in loop.released, timeout=WAIT_S)
                return packet

        return Slow()


@pytest.mark.parametrize("pipelined, slow_last", [(True, False), (False, False), (True, True)])
def test_a_live_source_drops_and_counts_what_the_loop_cannot_keep_up_with(pipelined, slow_last):
    """Slow last: with one frame in flight (queue_size=1) the fast first stage takes no new frame while the
    slow stage holds one, so the same frames are dropped at the slot (none piles up between the stages)."""
    loop = Lockstep(20, stall={3: 5, 10: 2})
    seen = []
    stages = [loop.stage(), FunctionStage("other", lambda d: None)]
    stages = stages[::-1] if slow_last else stages
    result = Pipeline(stages, pipelined=pipelined, live=True, queue_size=1 if slow_last else 2).run(
        loop.source(), sink=lambda p: seen.append(p))
    expected = [0, 1, 2, 3, 8, 9, 10, 12, 13, 14, 15, 16, 17, 18, 19]
    assert [p.data["k"] for p in seen] == expected
    assert [p.index for p in seen] == expected  # the index is the source's frame number
    assert result.captured == 20 and result.frames == len(expected)
    assert result.dropped_stale == 4 + 1 and result.dropped == 0  # 4, 5, 6, 7 and 11
    assert all(p.data["opened_before"] for p in seen)  # the source starts once the stages are open
    summary = result.summary()
    assert summary["live"] is True and summary["captured"] == 20 and summary["dropped_stale"] == 5


def test_a_file_source_is_not_live_and_keeps_every_frame():
    result = Pipeline([FunctionStage("x", lambda d: None)], queue_size=1).run(({"t": k} for k in range(30)))
    assert result.frames == result.captured == 30 and result.dropped_stale == 0 and not result.live


def test_latency_runs_from_the_capture_stamp_to_the_sink():
    import time

    base = time.perf_counter()
    stamps = [base - 0.1 * k for k in range(5)][::-1]  # frame k captured 0.1 * (4 - k) s before now
    loop = Lockstep(5, stall={}, t_capture=stamps)
    seen = []
    result = Pipeline([loop.stage()], live=True).run(loop.source(), sink=lambda p: seen.append(p))
    assert [p.t_source for p in seen] == stamps
    np.testing.assert_allclose(result.latency_ms, [(p.t_done - s) * 1e3 for p, s in zip(seen, stamps)])
    assert result.latency_ms[0] >= 400.0  # stamped 0.4 s before the run began


def test_latency_statistics_by_hand():
    latency = [10.0, 20.0, 30.0, 40.0, 100.0]
    # p50 = the middle value; p95 = 40 + 0.8 * (100 - 40) (linear between the 4th and 5th order statistic)
    assert stats(latency) == {"p50": 30.0, "p95": 88.0, "mean": 40.0}
    result = RunResult(frames=5, dropped=0, wall_s=2.0, stage_ms={"a": [1.0] * 5}, latency_ms=latency,
                       pipelined=True, captured=9, dropped_stale=4, live=True)
    summary = result.summary()
    assert summary["fps"] == 2.0  # 4 intervals between 5 commands in 2 s
    assert summary["latency_ms"] == {"p50": 30.0, "p95": 88.0, "mean": 40.0}
    assert (summary["captured"], summary["frames"], summary["dropped_stale"]) == (9, 5, 4)


def test_a_lost_hand_is_held_and_ramps_back_with_frames_dropped(twoarm_dir):
    """The right hand is lost for frames 10-24 and its target jumps meanwhile; the loop drops frames during
    the loss and right at reacquisition. The hand's joints hold, then ramp within the limits."""
    from dextele.capture.teleop import MotionReplaySource, RetargetStage
    from dextele.motion.synth import synthesize
    from dextele.retarget.limiter import LimitedRetargeter, MotionLimits
    from dextele.robot import load_robot

    robot = load_robot(twoarm_dir)
    limits = MotionLimits.from_robot(robot)
    hand = limits.parts["right_hand"]
    clip = synthesize(seconds=2.0, fps=30.0, seed=1)
    pos = clip.right_hand_pos.copy()
    pos[10:25] = np.nan
    clip = clip.replace(right_hand_pos=pos)
    target = np.array(limits.neutral)
    far = np.clip(limits.upper, None, limits.lower + 0.9 * (limits.upper - limits.lower))

    class Jumping:
        """Commands the neutral pose, and from frame 15 on the right hand far away."""

        def __init__(self):
            self.k = 0

        def reset(self):
            pass

        def step(self, frame):
            q = target.copy()
            if frame.meta["k"] >= 15:
                q[hand] = far[hand]
            return q

    method = Jumping()
    retargeter = LimitedRetargeter(method, start=limits.neutral, robot=robot)
    frames = list(MotionReplaySource(clip))
    loop = Lockstep(len(frames), stall={12: 4, 24: 3})
    replay = loop.source()

    def source():
        for data in replay:
            motion = frames[data["k"]]["motion"]
            yield {**data, "motion": motion.replace(meta={**motion.meta, "k": data["k"]})}

    seen = []
    stages = [loop.stage(), RetargetStage(retargeter, limits.n)]
    result = Pipeline(stages, live=True).run(source(), sink=lambda p: seen.append(p))
    ks = [p.data["k"] for p in seen]
    assert result.dropped_stale == 3 + 2 and 13 not in ks and 25 not in ks and 27 in ks
    q = {k: p.data["q_retarget"] for k, p in zip(ks, seen)}
    lost = [k for k in ks if 10 <= k < 25]
    for k in lost:  # held where tracking left it
        np.testing.assert_array_equal(q[k][hand], q[9][hand])
    back = [k for k in ks if k >= 25]
    steps = np.abs(np.diff(np.stack([q[lost[-1]]] + [q[k] for k in back]), axis=0))[:, hand]
    dt = 1.0 / clip.fps  # the limiter steps once per processed frame
    assert (steps <= limits.max_velocity[hand] * dt * (1 + 1e-7) + 1e-12).all()
    assert steps[0].max() > 0  # it does move towards the new target
    np.testing.assert_allclose(q[back[-1]][hand], far[hand], atol=1e-6)  # and arrives


# --------------------------------------------------------------------------------------------------
def test_a_crop_maps_its_landmarks_back_to_the_whole_image():
    box = Box(x0=300, y0=100, w=200, h=200)
    crop_points = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.5], [0.25, 0.75, -0.1]])
    full = box.to_image(crop_points, (1280, 720))
    # by hand: x = (300 + u * 200) / 1280, y = (100 + v * 200) / 720, z = z_crop * 200 / 1280
    np.testing.assert_allclose(full, [[300 / 1280, 100 / 720, 0.0], [500 / 1280, 300 / 720, 0.5 * 200 / 1280],
                                      [350 / 1280, 250 / 720, -0.1 * 200 / 1280]])


def test_a_marker_found_in_the_crop_lands_where_it_is_in_the_image():
    image = np.zeros((720, 1280, 3), dtype=np.uint8)
    image[433, 917] = 255  # row 433, column 917
    box = square_box(np.array([900.0, 420.0]), 240.0, (1280, 720))
    crop = box.crop(image)
    assert crop.shape == (240, 240, 3) and crop.flags["C_CONTIGUOUS"]
    row, col = np.unravel_index(np.argmax(crop[..., 0]), crop.shape[:2])
    found = box.to_image(np.array([[col / box.w, row / box.h, 0.0]]), (1280, 720))
    np.testing.assert_allclose(found[0, :2], [917 / 1280, 433 / 720])


def test_square_boxes_stay_inside_the_image_with_a_minimum_size():
    wh = (640, 480)
    assert square_box(np.array([5.0, 470.0]), 100.0, wh) == Box(0, 380, 100, 100)  # moved inside, not shrunk
    assert square_box(np.array([320.0, 240.0]), 10.0, wh).w == round(ROI_MIN_FRACTION * 480)
    assert square_box(np.array([320.0, 240.0]), 5000.0, wh) == Box(80, 0, 480, 480)
    assert square_box(np.array([np.nan, 1.0]), 100.0, wh) is None


def test_hand_boxes_from_the_pose_and_from_a_hand():
    wh = (1000, 500)
    pose = np.full((33, 3), np.nan)
    vis = np.zeros(33)
    pose[[16, 18, 20, 22], :2] = [[0.5, 0.5], [0.52, 0.5], [0.5, 0.54], [0.48, 0.5]]  # right hand, px: 500, 250
    assert hand_box_from_pose(pose, vis, "right", wh) is None  # wrist not visible
    vis[16] = 0.9
    box = hand_box_from_pose(pose, vis, "right", wh)
    # reach = 20 px (pinky 20 px right, index 20 px down, thumb 20 px left): side max(4 x 20, 0.2 x 500) = 100;
    # centre = mean of the four points = (500, 255)
    assert box == Box(450, 205, 100, 100)
    assert hand_box_from_pose(pose, vis, "left", wh) is None
    hand = np.zeros((21, 3))
    hand[:, 0] = np.linspace(0.30, 0.36, 21)  # 300..360 px wide
    hand[:, 1] = np.linspace(0.40, 0.50, 21)  # 200..250 px high
    assert hand_box_from_landmarks(hand, wh) == Box(270, 165, 120, 120)  # 2 x 60 px around (330, 225)


# --------------------------------------------------------------------------------------------------
def _mark_estimator(kind, settings):
    """A stand-in for the MediaPipe estimators in a worker: reports the pixel sum and shape it was given, and
    (hands) the pose it was given."""

    def pose(image):
        return (float(image.astype(np.int64).sum()), image.shape)

    def hands(image, last_pose):
        return [float(image.astype(np.int64).sum()), last_pose]

    return pose if kind == "pose" else hands


def test_the_workers_see_each_frame_and_the_hands_get_the_previous_pose():
    from dextele.capture.parallel import ParallelPoseHandsStage

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, size=(48 + 8 * (k == 2), 64, 3), dtype=np.uint8) for k in range(4)]
    stage = ParallelPoseHandsStage(estimator=_mark_estimator)
    seen = []
    Pipeline([stage]).run(({"image": f, "t": k} for k, f in enumerate(frames)), sink=lambda p: seen.append(p))
    sums = [float(f.astype(np.int64).sum()) for f in frames]
    assert [p.data["pose"] for p in seen] == [(s, f.shape) for s, f in zip(sums, frames)]
    assert [p.data["hands"][0] for p in seen] == sums
    assert [p.data["hands"][1] for p in seen] == [None] + [(s, f.shape) for s, f in zip(sums[:-1], frames[:-1])]
    assert len(stage.worker_ms["pose"]) == len(stage.worker_ms["hands"]) == 4


def _failing_estimator(kind, settings):
    def fail(image, *pose):
        raise ValueError(f"no {kind} in a {image.shape} image")

    return fail


def test_a_failing_worker_is_named():
    from dextele.capture.parallel import ParallelPoseHandsStage
    from dextele.capture.pipeline import PipelineError

    frame = {"image": np.zeros((4, 5, 3), dtype=np.uint8), "t": 0.0}
    with pytest.raises(PipelineError, match=r"^stage 'mediapipe' failed on frame 0: WorkerError: mediapipe pose "
                                            r"worker: ValueError: no pose in a \(4, 5, 3\) image$"):
        Pipeline([ParallelPoseHandsStage(estimator=_failing_estimator)]).run(iter([frame]))


@pytest.mark.skipif(not HAS_MEDIAPIPE, reason="mediapipe/OpenCV not installed (the 'capture' extra)")
@pytest.mark.parametrize("quality", ["fast", "full"])
def test_the_parallel_stage_gives_the_in_process_landmarks(tmp_path, quality):
    import dataclasses

    import cv2

    from dextele.capture.mediapipe_stages import QUALITIES, AssembleStage, FrameSource, mediapipe_stages

    video = tmp_path / "gen.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (320, 240))
    rng = np.random.default_rng(1)
    for k in range(5):
        frame = np.full((240, 320, 3), 60, dtype=np.uint8)
        cv2.circle(frame, (100 + 20 * k, 120), 30, (200, 170, 150), -1)
        writer.write(frame + rng.integers(0, 20, size=frame.shape, dtype=np.uint8))
    writer.release()

    def landmarks(parallel):
        settings = dataclasses.replace(QUALITIES[quality], parallel=parallel)
        source = FrameSource(video=str(video))
        out = []
        stages = [*mediapipe_stages(settings=settings), AssembleStage(source.image_wh, None)]
        Pipeline(stages, pipelined=False).run(source, sink=lambda p: out.append(p.data["landmarks"]))
        return out

    here, there = landmarks(False), landmarks(True)
    assert len(here) == len(there) == 5
    for a, b in zip(here, there):
        for name in ("pose_world", "pose_visibility", "pose_image"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        for side in ("left", "right"):
            np.testing.assert_array_equal(a.hand_world[side], b.hand_world[side])
            np.testing.assert_array_equal(a.hand_image[side], b.hand_image[side])
