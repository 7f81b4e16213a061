"""Streaming with a lookahead (fixed lag): SAG-GCN's ``lookahead`` option, the ``lag`` contract of a
retargeter (the first commands "not yet", the last ones from ``flush``), its alignment in ``eval`` and the
limiter, and the live loop's latency and metrics. Uses the twoarm fixture robot and a tiny model."""

import collections

import numpy as np
import pytest
import torch

from dextele.errors import RetargetError
from dextele.motion.synth import synthesize
from dextele.retarget.base import Retargeter
from dextele.retarget.latent import NLORetargeter, SAGGCNRetargeter
from dextele.retarget.limiter import LimitedRetargeter, MotionLimits, rate_violations
from dextele.retarget.runner import run_method
from dextele.retarget.train import synthetic_corpus, train


@pytest.fixture(scope="module")
def tiny_ckpt(twoarm, tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("ckpt") / "twoarm.pt"
    train(twoarm, SAGGCNRetargeter, synthetic_corpus(20, 0), path, epochs=2, seed=0, lr=3e-3, batch=8, window=4,
          progress=False, max_steps_per_epoch=6, hidden=16, latent=8)
    return path


@pytest.fixture(scope="module")
def fast_clip():
    """6 s of motion played in 2 s: faster than the robot, so the limits bind."""
    return synthesize(6.0, 10.0, seed=9, noise=0.002).replace(fps=30.0)


def test_the_first_commands_wait_and_flush_gives_the_last(twoarm, tiny_ckpt, fast_clip):
    """With lookahead K, step t returns frame t - K's command: NaN ("no command yet") for the first K frames,
    then finite ones; flush gives the last K; reset forgets the queue."""
    rt = SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt, lookahead=3)
    assert rt.lag == 3 and SAGGCNRetargeter.looks_ahead and not NLORetargeter.looks_ahead
    out = [rt.step(fast_clip.frame(t)) for t in range(20)]
    assert all(np.isnan(q).all() for q in out[:3]) and all(np.isfinite(q).all() for q in out[3:])
    tail = rt.flush()
    assert tail.shape == (3, len(twoarm.joint_names)) and np.isfinite(tail).all()
    assert rt.flush().shape == (0, len(twoarm.joint_names))  # nothing left
    rt.step(fast_clip.frame(0))
    rt.reset()
    assert len(rt._ahead) == 0 and rt._sent is None
    # a stream shorter than the lag: every command comes from flush
    short = [rt.step(fast_clip.frame(t)) for t in range(2)]
    assert all(np.isnan(q).all() for q in short) and rt.flush().shape == (2, len(twoarm.joint_names))


def test_commands_are_within_the_limits_so_the_limiter_passes_them(twoarm, tiny_ckpt, fast_clip):
    """Each window is planned from the last command sent (its pose and velocity fixed): the aligned stream is
    within every bound on a clip faster than the robot, and the causal limiter after it changes nothing but
    float round-off (measured: 2e-7 rad, one step at a position limit)."""
    rt = LimitedRetargeter(SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt, lookahead=2))
    q, raw = run_method(rt, fast_clip, stream=True)
    assert q.shape == raw.shape == (fast_clip.T, len(twoarm.joint_names))
    v = rate_violations(q, MotionLimits.from_robot(twoarm), fast_clip.fps)
    assert v["velocity"] == 0 and v["acceleration"] == 0, v
    np.testing.assert_allclose(q, raw, atol=1e-5)


def test_lookahead_costs_less_than_the_causal_box_and_tends_to_the_offline_plan(twoarm, tiny_ckpt, fast_clip,
                                                                                  clip_cost):
    """On a clip faster than the robot, each frame's cost (its loss terms and the prior, in the refiner's
    metric) summed over the clip: the causal stream (rate box) > lookahead 3 > the offline plan, which sees
    the whole clip (measured: 176k, 133k, 86k)."""
    causal = SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt)
    ahead = SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt, lookahead=3)
    q_causal, _ = run_method(causal, fast_clip, stream=True)
    q_ahead, _ = run_method(ahead, fast_clip, stream=True)
    q_plan = SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt).retarget(fast_clip)
    total = clip_cost(causal, fast_clip)
    assert total(q_plan) < total(q_ahead) < 0.9 * total(q_causal), (total(q_plan), total(q_ahead), total(q_causal))


def test_a_missing_part_is_held_in_the_window(twoarm, tiny_ckpt, fast_clip):
    """The left arm lost for 15 frames: its joints brake within the limits and hold over the frames its
    commands are for (not those K frames later), then ramp back; the right arm goes on moving."""
    arm = fast_clip.left_arm_pos.copy(), fast_clip.left_arm_quat.copy()
    arm[0][20:35] = np.nan
    arm[1][20:35] = np.nan
    clip = fast_clip.replace(left_arm_pos=arm[0], left_arm_quat=arm[1])
    rt = LimitedRetargeter(SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt, lookahead=2))
    q, raw = run_method(rt, clip, stream=True)
    left, right = twoarm.descriptor.joint_slices()["left_arm"], twoarm.descriptor.joint_slices()["right_arm"]
    held = q[26:35, left]
    assert np.ptp(held, axis=0).max() < 1e-9  # braked by frame 26, then still
    assert np.ptp(q[20:35, right], axis=0).max() > 1e-2  # the tracked arm moves
    assert np.abs(q[36:, left] - q[34, left]).max() > 1e-3  # back on its targets
    v = rate_violations(q, MotionLimits.from_robot(twoarm), clip.fps)
    assert v["velocity"] == 0 and v["acceleration"] == 0, v


def test_warm_up_with_a_lookahead_leaves_no_state(twoarm, tiny_ckpt, fast_clip):
    """warm_up runs a frame through the window and flushes it; the stream after it is the one without it."""
    cold = SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt, lookahead=2)
    warm = SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt, lookahead=2)
    warm.warm_up()
    assert len(warm._ahead) == 0 and warm._sent is None and warm._warm == {}
    frames = [fast_clip.frame(t) for t in range(12)]
    np.testing.assert_array_equal(np.stack([warm.step(f) for f in frames]), np.stack([cold.step(f) for f in frames]))


@pytest.mark.parametrize("options, match", [
    ({"lookahead": -1}, "lookahead: got -1; expected an integer >= 0"),
    ({"lookahead": 1.5}, "lookahead: got 1.5"),
    ({"lookahead": True}, "lookahead: got True"),
    ({"lookahead_iters": 0}, "lookahead_iters: got 0; expected an integer >= 1"),
    ({"lookahead": 2, "refine": "latent-adam"}, "expected lookahead 0 or refine='gauss-newton'"),
])
def test_lookahead_options_are_checked(twoarm, options, match):
    with pytest.raises(RetargetError, match=match):
        SAGGCNRetargeter(twoarm, checkpoint=False, **options)


class _Lagging(Retargeter):
    """A stand-in method with a lag: frame t's command is the middle of each joint's range + t * 1e-3, given
    K steps later."""

    name = "lagging"

    def __init__(self, robot, lag):
        super().__init__(robot)
        self.lag, self.n = lag, len(robot.joint_names)
        self.mid = robot.limits.mean(axis=1)
        self.reset()

    def reset(self):
        self._queue, self._t = collections.deque(), 0

    def retarget(self, motion):
        return np.arange(motion.T)[:, None] * 1e-3 + self.mid

    def step(self, frame):
        self._queue.append(self._t * 1e-3)
        self._t += 1
        return self.mid + (self._queue.popleft() if len(self._queue) > self.lag else np.nan)

    def flush(self):
        out = np.array([self.mid + v for v in self._queue]).reshape(-1, self.n)
        self._queue.clear()
        return out


@pytest.mark.parametrize("limited", [False, True])
def test_a_lagging_method_is_aligned_with_its_frames(twoarm, fast_clip, limited):
    """run_method (eval --streaming) puts each command at the frame it is for, the last ones from flush; the
    limiter holds a part by the missing parts of that frame, not of the frame being stepped."""
    clip = fast_clip.slice(0, 40)
    gone = clip.right_arm_pos.copy(), clip.right_arm_quat.copy()
    gone[0][10:20] = np.nan
    gone[1][10:20] = np.nan
    clip = clip.replace(right_arm_pos=gone[0], right_arm_quat=gone[1])
    method = _Lagging(twoarm, lag=3)
    rt = LimitedRetargeter(method) if limited else method
    q, _ = run_method(rt, clip, stream=True)
    expected = np.arange(clip.T)[:, None] * 1e-3 + method.mid
    right = twoarm.descriptor.joint_slices()["right_arm"]
    left = twoarm.descriptor.joint_slices()["left_arm"]
    np.testing.assert_allclose(q[:, left], expected[:, left], atol=1e-12)
    if limited:  # held over frames 10-19 at frame 9's command (it was moving slowly: one step to stop)
        assert np.abs(q[11:20, right] - q[10, right]).max() < 1e-12
        assert np.abs(q[10, right] - expected[9, right]).max() < 2e-3
        np.testing.assert_allclose(q[:10, right], expected[:10, right], atol=1e-12)
    else:
        np.testing.assert_allclose(q[:, right], expected[:, right])


def test_the_live_loop_counts_latency_from_the_frame_a_command_is_for(twoarm):
    """RetargetStage with a lagging retargeter: each packet's t_source is that of the frame its command is
    for, ``data["lag"]`` says K, and the session's metrics pair each command with that frame."""
    from dextele.capture.pipeline import Packet
    from dextele.capture.teleop import RetargetStage, SessionRecorder, _session_metrics

    clip = synthesize(1.0, 30.0, seed=3)
    stage = RetargetStage(_Lagging(twoarm, lag=2), len(twoarm.joint_names))
    stage.open()
    recorder = SessionRecorder(twoarm, "lagging", 30.0)
    sources = []
    for t in range(clip.T):
        packet = Packet(index=t, t_source=100.0 + t, data={"motion": clip.frame(t), "t": t / 30.0})
        packet = stage.process(packet)
        packet.t_done = packet.t_source + 0.01
        sources.append(packet.t_source)
        recorder(packet)
    assert sources[:2] == [100.0, 101.0] and sources[2:] == [100.0 + t for t in range(clip.T - 2)]
    assert recorder.lag == 2
    metrics = _session_metrics(recorder, twoarm)
    from dextele.metrics import evaluate
    from dextele.robot.kinematics import kinematics_of

    q = np.stack(recorder.q_command)
    expected = evaluate(clip.slice(0, clip.T - 2), kinematics_of(twoarm), q[2:])
    assert metrics["mpjpe"] == pytest.approx(expected["mpjpe"]) and metrics["quat"] == pytest.approx(expected["quat"])


@pytest.mark.parametrize("args, match", [
    (["eval", "--robot", "TWOARM", "--lookahead", "2"], "--lookahead: 2; expected a whole number >= 0, with --streaming"),
    (["eval", "--robot", "TWOARM", "--streaming", "--lookahead", "-1"], "--lookahead: -1"),
    (["eval", "--robot", "TWOARM", "--streaming", "--lookahead", "2", "--method", "nlo"],
     "none of the methods .nlo. looks ahead"),
    (["teleop", "--motion", "MOTION", "--robot", "TWOARM", "--method", "nlo", "--no-sim", "--lookahead", "2"],
     "method 'nlo' does not look ahead"),
    (["teleop", "--motion", "MOTION", "--robot", "TWOARM", "--no-sim", "--no-limit", "--lookahead", "2"],
     "--no-limit: its first commands wait"),
])
def test_a_lookahead_the_command_cannot_use_is_refused(twoarm_dir, tmp_path, capsys, args, match):
    """One line, exit status 2: offline already sees the clip, a method that does not look ahead, and a
    live loop without the limiter (nothing would hold the robot while the first commands wait)."""
    import re

    from dextele.cli import main
    from dextele.motion import save_motion

    save_motion(synthesize(0.5, 30.0, seed=1), tmp_path / "m.npz")
    args = [str(twoarm_dir) if a == "TWOARM" else str(tmp_path / "m.npz") if a == "MOTION" else a for a in args]
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and re.search(match, err), err
    assert len(err.strip().splitlines()) == 1, err


def test_bench_times_each_lookahead_as_its_own_row(twoarm, monkeypatch):
    """bench retarget --lookahead K: a row per method that looks ahead and per K, timed like the others
    (streaming and offline); a method that does not look ahead gets none."""
    from dextele.retarget.benchmark import bench_retarget

    monkeypatch.setenv("DEXTELE_CODEGEN", "0")  # the interpreted refiner: nothing to compile here
    res = bench_retarget(twoarm, ["sag-gcn", "nlo"], seconds=0.5, warmup=3, rounds=1, lookahead=(2,))
    assert set(res["methods"]) == {"sag-gcn", "nlo", "sag-gcn/lookahead=2"}
    for row in res["methods"].values():
        assert 0 < row["stream_p50_ms"] <= row["stream_p95_ms"] and row["offline_frames_per_s"] > 0
