"""SAG-GCN core: shapes, limits, loss terms against hand-computed cases, gradients, training, checkpoints,
streaming vs offline, missing data. Uses the twoarm fixture robot and tiny models."""

import shutil

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dextele.errors import CheckpointError, RetargetError
from dextele.motion.synth import synthesize
from dextele.retarget.checkpoint import load_checkpoint
from dextele.retarget.graphs import human_graphs, robot_graph
from dextele.retarget.latent import NLORetargeter, SAGGCNRetargeter
from dextele.retarget.losses import SAG_WEIGHTS, RetargetLoss, make_targets, segment_distance, weighted_total
from dextele.retarget.train import synthetic_corpus, train
from dextele.robot.kinematics import kinematics_of

TINY = {"hidden": 16, "latent": 8}
FAST = {"iters": 15, "stream_iters": 2}


@pytest.fixture(scope="module")
def clip():
    return synthesize(2.0, 30.0, seed=5, noise=0.002)


@pytest.fixture(scope="module")
def tiny_ckpt(twoarm, tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("ckpt") / "twoarm.pt"
    state = train(twoarm, SAGGCNRetargeter, synthetic_corpus(20, 0), path, epochs=3, seed=0, lr=3e-3, batch=8, window=4,
                  progress=False, max_steps_per_epoch=8, **TINY)
    return path, state


def test_model_shapes(twoarm, clip):
    kin = kinematics_of(twoarm)
    g = human_graphs(clip)
    assert g.arm.shape == (clip.T, 6, 7) and g.hand.shape == (clip.T, 42, 7) and g.valid.all()
    graph = robot_graph(kin)
    assert graph.x.shape[0] == kin.n
    for method in (SAGGCNRetargeter, NLORetargeter):
        enc, dec, _ = method.build_networks(twoarm, TINY)
        z = enc(g.arm[:7], g.hand[:7])
        assert z.shape == (7, 4, TINY["latent"])
        assert dec(z).shape == (7, kin.n)


def test_untrained_decoder_starts_at_neutral(twoarm):
    enc, dec, _ = SAGGCNRetargeter.build_networks(twoarm, TINY)
    q = dec(torch.zeros(1, 4, TINY["latent"]))[0].detach().numpy()
    span = twoarm.limits[:, 1] - twoarm.limits[:, 0]
    # Neutral 0 sits on the lower limit of the hand joints; the squash keeps 2 % of the range from it.
    assert np.all(np.abs(q - twoarm.neutral) < 0.05 * span)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 50.0))
def test_decoder_output_within_limits_for_any_latent(twoarm, seed, scale):
    torch.manual_seed(seed)
    _, dec, _ = SAGGCNRetargeter.build_networks(twoarm, TINY)
    q = dec(torch.randn(16, 4, TINY["latent"]) * scale).detach().double().numpy()
    lim = twoarm.limits
    assert np.all(q >= lim[:, 0] - 1e-6) and np.all(q <= lim[:, 1] + 1e-6)


@pytest.fixture(scope="module")
def tiny_rt(twoarm, tiny_ckpt):
    return SAGGCNRetargeter(twoarm, checkpoint=tiny_ckpt[0], iters=4, stream_iters=1)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 10_000), st.floats(0.0, 0.05), st.floats(0.0, 0.3), st.floats(0.3, 3.0))
def test_retarget_never_violates_limits(twoarm, tiny_rt, seed, noise, dropout, stretch):
    """Random clips (noise, detection gaps, bodies stretched far outside the human range) stay in the limits."""
    motion = synthesize(0.4, 30.0, seed=seed, noise=noise, dropout=dropout)
    arrays = {k: (v * stretch if k.endswith("_pos") else v) for k, v in motion.arrays().items()}
    motion = motion.replace(**arrays)
    tiny_rt.reset()
    for q in (tiny_rt.retarget(motion), np.stack([tiny_rt.step(motion.frame(t)) for t in range(3)])):
        lim = twoarm.limits
        assert np.isfinite(q).all()
        assert np.all(q >= lim[:, 0]) and np.all(q <= lim[:, 1])


# ---- loss terms against hand-computed values --------------------------------------------------------
def _self_targets(loss: RetargetLoss, q: torch.Tensor, tg):
    """Targets equal to the robot's own FK at q (so every term is 0), in a copy of ``tg``'s structure."""
    st_ = loss.robot_state(q)
    tg = tg[: q.shape[0]]
    tg.arm = st_["arm"].detach().clone()
    tg.hand_rot = st_["hand_rot"].detach().clone()
    fp = st_["finger"].detach()
    v = fp[..., 2, :] - fp[..., 1, :]
    u = v / v.norm(dim=-1, keepdim=True)
    tg.finger_dir = torch.einsum("bsji,bsfj->bsfi", tg.hand_rot, u)
    a, c = fp[..., 0, :] - fp[..., 1, :], fp[..., 2, :] - fp[..., 1, :]
    tg.finger_angle = torch.acos((a * c).sum(-1) / (a.norm(dim=-1) * c.norm(dim=-1)))
    return tg


def test_loss_terms_hand_computed(twoarm, clip):
    kin = kinematics_of(twoarm)
    loss = RetargetLoss(kin)
    q = torch.tensor(np.tile(np.clip(twoarm.neutral + 0.3, twoarm.limits[:, 0], twoarm.limits[:, 1]), (2, 1)),
                     dtype=torch.float32)
    tg = _self_targets(loss, q, make_targets(clip, kin))
    terms = loss.terms(q, tg)
    for k in ("ee", "ori", "norm", "d", "fin1", "fin2"):
        assert float(terms[k]) < 1e-8, k

    shifted = _self_targets(loss, q, make_targets(clip, kin))
    shifted.arm = shifted.arm.clone()
    shifted.arm[:, :, 2, 0] += 0.1  # every wrist target 10 cm further forward
    assert float(loss.terms(q, shifted)["ee"]) == pytest.approx(0.01, rel=1e-4)

    rotated = _self_targets(loss, q, make_targets(clip, kin))
    Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rotated.hand_rot = rotated.hand_rot @ Rz  # 90 deg about the hand z: ||I - Rz||_F^2 = 4 (1 - cos 90°) = 4
    assert float(loss.terms(q, rotated)["ori"]) == pytest.approx(4.0, rel=1e-4)

    moving = _self_targets(loss, q, make_targets(clip, kin))
    moving.arm = moving.arm.clone()
    moving.arm[1, :, :, 2] += 0.05  # the target moves 5 cm up between the frames, the robot does not
    assert float(loss.terms(q, moving)["d"]) == pytest.approx(0.05 ** 2, rel=1e-4)

    bent = _self_targets(loss, q, make_targets(clip, kin))
    bent.finger_angle = bent.finger_angle + 0.1
    assert float(loss.terms(q, bent)["fin2"]) == pytest.approx(0.01, rel=1e-3)

    masked = _self_targets(loss, q, make_targets(clip, kin))
    masked.arm = masked.arm.clone()
    masked.arm[:, 0, 2, 0] += 1.0  # a huge error on the left arm...
    masked.arm_valid = masked.arm_valid.clone()
    masked.arm_valid[:, 0] = False  # ...which is missing: it does not count
    assert float(loss.terms(q, masked)["ee"]) < 1e-8


def test_segment_distance_hand_computed():
    t = lambda *v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
    assert float(segment_distance(t(0, 0, 0), t(1, 0, 0), t(0.5, 1, 0), t(0.5, 1, 1))) == pytest.approx(1.0)
    assert float(segment_distance(t(0, 0, 0), t(1, 0, 0), t(2, 0.5, 0), t(3, 0.5, 0))) == pytest.approx(np.hypot(1, 0.5))
    assert float(segment_distance(t(0, 0, 0), t(1, 0, 0), t(0, 0.3, 0), t(1, 0.3, 0))) == pytest.approx(0.3)


def test_collision_term_penalises_crossing_forearms(twoarm):
    kin = kinematics_of(twoarm)
    loss = RetargetLoss(kin)
    assert loss.has_collision
    q_apart = torch.tensor(twoarm.neutral[None], dtype=torch.float32)
    assert float(loss.collision(loss.robot_state(q_apart))[0]) == 0.0
    # Search a grid of shoulder rolls for a configuration where the forearms meet: the term is positive.
    best = 0.0
    for a in np.linspace(-2.0, 2.0, 21):
        q = twoarm.neutral.copy()
        q[[1, 5]] = a, -a
        q[[0, 4]] = -1.5
        best = max(best, float(loss.collision(loss.robot_state(torch.tensor(q[None], dtype=torch.float32)))[0]))
    assert best > 0.0


def test_gradient_flows_to_latent(twoarm, clip):
    kin = kinematics_of(twoarm)
    enc, dec, loss = SAGGCNRetargeter.build_networks(twoarm, TINY)
    g, tg = human_graphs(clip)[:4], make_targets(clip, kin)[:4]
    z = enc(g.arm, g.hand).detach().requires_grad_(True)
    value = weighted_total(loss.terms(dec(z), tg), SAG_WEIGHTS)
    (grad,) = torch.autograd.grad(value, z)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # Directional finite difference agrees with the gradient.
    direction = grad / grad.norm()
    eps = 1e-2
    with torch.no_grad():
        f = lambda s: float(weighted_total(loss.terms(dec(z + s * direction), tg), SAG_WEIGHTS))  # noqa: E731
        fd = (f(eps) - f(-eps)) / (2 * eps)
    assert fd == pytest.approx(float(grad.norm()), rel=0.1)


def test_training_reduces_loss(twoarm, tiny_ckpt):
    from dextele.retarget.train import Corpus

    _, state = tiny_ckpt
    assert len(state["train"]["history"]) == 3
    kin = kinematics_of(twoarm)
    corpus = Corpus(synthetic_corpus(20, 0), kin, 4)
    g, tg = corpus.batch(corpus.starts[::7][:64])

    def loss_of(enc, dec, loss):
        with torch.no_grad():
            q = dec(enc(g.arm, g.hand))
            return float(weighted_total(loss.terms(q, tg, seq=(len(q) // 4, 4)), SAG_WEIGHTS))

    torch.manual_seed(0)  # the initial weights of that training run
    enc, dec, loss = SAGGCNRetargeter.build_networks(twoarm, TINY)
    before = loss_of(enc, dec, loss)
    enc.load_state_dict(state["encoder"])
    dec.load_state_dict(state["decoder"])
    assert loss_of(enc, dec, loss) < 0.9 * before


def test_training_is_deterministic_and_resumes_exactly(twoarm, tmp_path):
    data = synthetic_corpus(10, 1)
    kw = dict(seed=3, batch=4, window=4, progress=False, max_steps_per_epoch=3, **TINY)
    a = train(twoarm, NLORetargeter, data, tmp_path / "a.pt", epochs=2, **kw)
    train(twoarm, NLORetargeter, data, tmp_path / "b.pt", epochs=1, **kw)
    b = train(twoarm, NLORetargeter, data, tmp_path / "b.pt", epochs=2, resume=True, **kw)
    for part in ("encoder", "decoder"):
        for k, v in a[part].items():
            assert torch.equal(v, b[part][k]), k
    assert a["train"]["history"] == b["train"]["history"]


def test_checkpoint_round_trip(twoarm, tiny_ckpt, clip):
    path, state = tiny_ckpt
    rt = SAGGCNRetargeter(twoarm, checkpoint=path, **FAST)
    assert rt.trained
    for k, v in state["decoder"].items():
        assert torch.equal(rt.decoder.state_dict()[k], v)
    q1, q2 = rt.retarget(clip), SAGGCNRetargeter(twoarm, checkpoint=path, **FAST).retarget(clip)
    np.testing.assert_array_equal(q1, q2)


def test_checkpoint_refused_for_another_robot(twoarm_dir, tiny_ckpt, tmp_path):
    from dextele.robot import load_descriptor

    path, _ = tiny_ckpt
    other = tmp_path / "other"
    shutil.copytree(twoarm_dir, other)
    yaml_path = other / "robot.yaml"
    yaml_path.write_text(yaml_path.read_text().replace("name: twoarm", "name: twoarm-b"))
    with pytest.raises(CheckpointError, match=r"checkpoint is for 'twoarm'; expected one for 'twoarm-b'"):
        SAGGCNRetargeter(load_descriptor(other), checkpoint=path)
    # Same name, changed kinematics (a tighter limit): refused by the kinematic hash.
    yaml_path.write_text(yaml_path.read_text().replace("name: twoarm-b", "name: twoarm")
                         .replace("l_el_pitch: [-2.0, 0.0]", "l_el_pitch: [-1.5, 0.0]"))
    with pytest.raises(CheckpointError, match="robot_hash"):
        SAGGCNRetargeter(load_descriptor(other), checkpoint=path)
    with pytest.raises(CheckpointError, match="method"):
        NLORetargeter(load_descriptor(twoarm_dir), checkpoint=path)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(bad)


def test_latent_optimisation_improves_on_the_encoder(twoarm, tiny_ckpt, clip):
    path, _ = tiny_ckpt
    kin = kinematics_of(twoarm)
    rt = SAGGCNRetargeter(twoarm, checkpoint=path, iters=30)
    g, tg = human_graphs(clip), make_targets(clip, kin)
    with torch.no_grad():
        z0 = rt.decoder.node_codes(rt.encoder(g.arm, g.hand))
        before = float(rt._loss(rt.decoder(z0, per_joint=True), tg)[0])
    z = rt.optimise(z0, tg, 30, rt.cfg["lr"])
    with torch.no_grad():
        after = float(rt._loss(rt.decoder(z, per_joint=True), tg)[0])
    assert after < 0.9 * before


def test_streaming_is_the_offline_tracking_path(twoarm, tiny_ckpt, clip):
    """v2, offline="track": offline runs the same per-frame tracker as streaming (only the encoder batches);
    what differs is the human's scale, estimated per frame in streaming and over the clip offline. The two
    agree closely."""
    from dextele.metrics import evaluate

    path, _ = tiny_ckpt
    kin = kinematics_of(twoarm)
    offline = SAGGCNRetargeter(twoarm, checkpoint=path, offline="track").retarget(clip)
    rt = SAGGCNRetargeter(twoarm, checkpoint=path)
    stream = np.stack([rt.step(clip.frame(t)) for t in range(clip.T)])
    m_off, m_str = evaluate(clip, kin, offline), evaluate(clip, kin, stream)
    assert abs(m_str["mpjpe"] - m_off["mpjpe"]) < 0.15 * m_off["mpjpe"]
    assert abs(m_str["quat"] - m_off["quat"]) < 0.15 * m_off["quat"] + 0.01
    for f, v in m_off["finger"].items():
        assert abs(m_str["finger"][f] - v) < 0.15 * v + 0.01, f
    rt.reset()
    assert rt._track is None
    np.testing.assert_allclose(rt.step(clip.frame(0)), stream[0])  # a reset starts cold again


def test_a_quaternions_sign_does_not_change_the_commands(twoarm, tiny_ckpt, clip):
    """q and -q are one rotation (a valid motion file may hold either): the network sees one sign
    (canonical_quat), so offline and streaming commands are the same to the bit, here with every other frame's
    quaternions negated."""
    import dataclasses

    path, _ = tiny_ckpt
    sign = np.where(np.arange(clip.T) % 2, -1.0, 1.0)[:, None, None]
    flipped = dataclasses.replace(clip, left_arm_quat=clip.left_arm_quat * sign,
                                  right_arm_quat=clip.right_arm_quat * sign)
    assert not np.array_equal(flipped.left_arm_quat, clip.left_arm_quat)
    rt = SAGGCNRetargeter(twoarm, checkpoint=path)
    np.testing.assert_array_equal(rt.retarget(flipped), rt.retarget(clip))
    frames = range(8)
    ref = [rt.step(clip.frame(t)) for t in frames]
    rt.reset()
    np.testing.assert_array_equal([rt.step(flipped.frame(t)) for t in frames], ref)


def test_the_prior_default_is_the_modes(twoarm, tiny_ckpt, clip):
    """prior=None (the default): PRIOR_PLAN offline (the plan), PRIOR_TRACK where the tracker commands (a
    stream, offline "track"); the same commands as the option given explicitly. A given prior holds in both."""
    from dextele.retarget.latent import PRIOR_PLAN, PRIOR_TRACK

    path, _ = tiny_ckpt
    rt = SAGGCNRetargeter(twoarm, checkpoint=path)
    assert rt.cfg["prior"] is None and PRIOR_PLAN != PRIOR_TRACK
    np.testing.assert_array_equal(rt.retarget(clip), SAGGCNRetargeter(twoarm, checkpoint=path, prior=PRIOR_PLAN).retarget(clip))
    assert rt.refiner.prior == PRIOR_PLAN
    frames = range(6)
    explicit = SAGGCNRetargeter(twoarm, checkpoint=path, prior=PRIOR_TRACK)
    np.testing.assert_array_equal([rt.step(clip.frame(t)) for t in frames], [explicit.step(clip.frame(t)) for t in frames])
    assert rt.refiner.prior == PRIOR_TRACK
    track = SAGGCNRetargeter(twoarm, checkpoint=path, offline="track")
    np.testing.assert_array_equal(track.retarget(clip),
                                  SAGGCNRetargeter(twoarm, checkpoint=path, offline="track", prior=PRIOR_TRACK).retarget(clip))
    given = SAGGCNRetargeter(twoarm, checkpoint=path, prior=0.7)
    assert given._mode_prior(streaming=False) == given._mode_prior(streaming=True) == 0.7
    for bad in (-1.0, True, "x"):
        with pytest.raises((RetargetError, ValueError), match="prior"):
            SAGGCNRetargeter(twoarm, checkpoint=path, prior=bad)


def test_warm_up_traces_the_network_and_leaves_no_streaming_state(twoarm, tiny_ckpt, clip):
    """warm_up (what the live loop calls before its source starts) does the first step's one-time set-up, the
    network's trace, and the stream that follows is the one without it, to the bit; through the limiter too."""
    from dextele.retarget.limiter import LimitedRetargeter

    path, _ = tiny_ckpt
    cold = LimitedRetargeter(SAGGCNRetargeter(twoarm, checkpoint=path), start=twoarm.neutral)
    warm = LimitedRetargeter(SAGGCNRetargeter(twoarm, checkpoint=path), start=twoarm.neutral)
    warm.warm_up()
    assert getattr(warm.method, "_traced", None) is not None and getattr(cold.method, "_traced", None) is None
    assert warm.method._track is None and warm.stream_limiter is None
    frames = [clip.frame(t) for t in range(20)]
    np.testing.assert_array_equal(np.stack([warm.step(f) for f in frames]), np.stack([cold.step(f) for f in frames]))


def test_a_frame_without_any_part_is_held_without_being_solved(twoarm, tiny_ckpt, clip, monkeypatch):
    """A frame in which no part is present (the person left the picture) is not decoded or refined, in
    streaming and offline alike: every joint is held (neutral before the limiter), and the next frame starts
    cold, as after a reset."""
    path, _ = tiny_ckpt
    gone = {k: getattr(clip, k).copy() for k in ("left_arm_pos", "right_arm_pos", "left_arm_quat",
                                                 "right_arm_quat", "left_hand_pos", "right_hand_pos")}
    for v in gone.values():
        v[10:15] = np.nan
    clip = clip.replace(**gone)
    rt = SAGGCNRetargeter(twoarm, checkpoint=path)
    decoded = []
    decode = rt._decode_frame
    monkeypatch.setattr(rt, "_decode_frame", lambda g: decoded.append(1) or decode(g))
    stream = []
    for t in range(clip.T):
        stream.append(rt.step(clip.frame(t)))
        assert (rt._track is None) == (10 <= t < 15)
        if t in (9, 15, 16):  # the frame after the gap refined cold (gn_cold_iters steps), its neighbours warm
            assert (rt.refiner.last_iters == rt.cfg["gn_cold_iters"]) == (t == 15)
    assert len(decoded) == clip.T - 5
    np.testing.assert_array_equal(np.stack(stream[10:15]), np.tile(twoarm.neutral, (5, 1)))
    offline = SAGGCNRetargeter(twoarm, checkpoint=path, offline="track").retarget(clip)
    np.testing.assert_array_equal(offline[10:15], np.stack(stream[10:15]))


def test_offline_plan_is_feasible_and_costs_less_than_tracking(twoarm, tiny_ckpt, clip_cost):
    """offline="plan" (the default): the clip planned within the motion limits in the loss's metric is within
    every bound (the limiter passes it unchanged) and its total cost (loss + prior, every frame) is below the
    per-frame tracker's, which spends each frame's rate budget greedily, on a clip faster than the robot."""
    from dextele.retarget.api import make_retargeter
    from dextele.retarget.limiter import MotionLimits, rate_violations

    path, _ = tiny_ckpt
    clip = synthesize(6.0, 10.0, seed=9, noise=0.002).replace(fps=30.0)  # the motion of 6 s played in 2 s
    planner = SAGGCNRetargeter(twoarm, checkpoint=path)
    assert planner.cfg["offline"] == "plan"
    plan = planner.retarget(clip)
    track = SAGGCNRetargeter(twoarm, checkpoint=path, offline="track").retarget(clip)
    limits = MotionLimits.from_robot(twoarm)
    v = rate_violations(plan, limits, clip.fps)
    assert v["velocity"] == 0 and v["acceleration"] == 0, v
    np.testing.assert_allclose(make_retargeter("sag-gcn", twoarm, checkpoint=path).retarget(clip), plan, atol=1e-9)
    total = clip_cost(planner, clip)
    assert total(plan) < 0.8 * total(track), (total(plan), total(track))  # measured: 0.49


def test_a_plan_step_before_the_last_takes_the_fraction_of_least_cost(twoarm, tiny_ckpt, monkeypatch):
    """On the plan's searched path the first of two steps ends at the fraction of the bounded Gauss–Newton
    step whose clip cost is least (never above the full step's); the plan, the cheaper of that path and the
    full steps', is within every bound and costs no more than the full steps alone."""
    import dextele.retarget.latent as latent
    from dextele.retarget.limiter import MotionLimits, rate_violations

    path, _ = tiny_ckpt
    clip = synthesize(6.0, 10.0, seed=9, noise=0.002).replace(fps=30.0)
    rt = SAGGCNRetargeter(twoarm, checkpoint=path)
    taken = []
    step = rt._plan_step
    monkeypatch.setattr(rt, "_plan_step", lambda q, planned, *a: taken.append((q, planned, step(q, planned, *a)))
                        or taken[-1][2])
    plan = rt.retarget(clip)
    assert len(taken) == rt.cfg["plan_iters"] - 1 == 1
    graphs = human_graphs(clip)
    with torch.no_grad():
        q_dec = rt.decoder(rt.encoder(graphs.arm, graphs.hand)).double().numpy()
    params = rt.refiner.pack(make_targets(clip, rt.kin))

    def total(q):  # the plan's cost: each frame's loss terms and its (fading) prior
        return float(rt.refiner.state(q, q_dec, params, rt._prior_weights(q, q_dec))["cost"].sum())

    q, planned, chosen = taken[0]
    fractions = [np.clip(q + a * (planned - q), rt.refiner.lo, rt.refiner.hi) for a in latent.PLAN_STEPS]
    costs = [total(f) for f in fractions]
    assert total(chosen) == pytest.approx(min(costs), rel=1e-12) and total(chosen) <= total(planned) + 1e-9
    v = rate_violations(plan, MotionLimits.from_robot(twoarm), clip.fps)
    assert v["velocity"] == 0 and v["acceleration"] == 0, v
    # the plan is the cheaper of the two paths: never above full steps alone
    monkeypatch.setattr(latent, "PLAN_STEPS", (1.0,))
    assert total(plan) <= total(SAGGCNRetargeter(twoarm, checkpoint=path).retarget(clip)) + 1e-9


def test_latent_adam_streaming_matches_offline(twoarm, tiny_ckpt, clip):
    from dextele.metrics import evaluate

    path, _ = tiny_ckpt
    kin = kinematics_of(twoarm)
    offline = SAGGCNRetargeter(twoarm, checkpoint=path, refine="latent-adam", iters=30).retarget(clip)
    rt = SAGGCNRetargeter(twoarm, checkpoint=path, refine="latent-adam", stream_iters=8)
    stream = np.stack([rt.step(clip.frame(t)) for t in range(clip.T)])
    m_off, m_str = evaluate(clip, kin, offline), evaluate(clip, kin, stream)
    # The problem is redundant, so the two need not pick the same joint values; what both track must agree:
    # the same accuracy within a few cm / a tenth of a radian.
    assert m_str["mpjpe"] < m_off["mpjpe"] + 0.03
    assert m_str["quat"] < m_off["quat"] + 0.1
    for f, v in m_off["finger"].items():
        assert m_str["finger"][f] < v + 0.05, f
    rt.reset()
    assert rt._z_prev is None


@pytest.mark.parametrize("rate_box, escape", [("arms", {"rate_box_escape": 0.0}), ("all", {"rate_box_escape": 0.0}),
                                               ("arms", {"escape_mode": "goal"})])
def test_refined_arms_stay_within_one_frames_reach(twoarm, tiny_ckpt, rate_box, escape):
    """The method's own output (before the motion limiter) moves the boxed joints within their velocity and
    acceleration limits from frame to frame, even on a clip faster than the robot: with no escape from the
    box, and with the default escape towards a better pose as a goal inside the box (offline tracked frame by
    frame, as streaming is)."""
    from dextele.retarget.limiter import MotionLimits

    path, _ = tiny_ckpt
    fast = synthesize(6.0, 10.0, seed=9, noise=0.002).replace(fps=30.0)  # the motion of 6 s played in 2 s
    lim = MotionLimits.from_robot(twoarm)
    rt = SAGGCNRetargeter(twoarm, checkpoint=path, rate_box=rate_box, offline="track", **escape)
    q = rt.retarget(fast)
    v = np.diff(q, axis=0) * fast.fps
    a = np.diff(v, axis=0) * fast.fps
    boxed = rt._arm_mask if rate_box == "arms" else np.ones(q.shape[1], dtype=bool)
    assert (np.abs(v[:, boxed]) <= lim.max_velocity[boxed] * (1 + 1e-6) + 1e-9).all()
    assert (np.abs(a[1:, boxed]) <= lim.max_acceleration[boxed] * (1 + 1e-6) + 1e-6).all()
    unboxed = SAGGCNRetargeter(twoarm, checkpoint=path, rate_box="none", offline="track").retarget(fast)
    assert (np.abs(np.diff(unboxed, axis=0)[:, boxed]) * fast.fps > lim.max_velocity[boxed] * 1.01).any()


def test_gauss_newton_options_are_checked(twoarm):
    for bad in ({"rate_box": "legs"}, {"gn_starts": "all"}, {"refine": "lbfgs"}, {"rate_box_scale": 0},
                {"escape_mode": "teleport"}, {"goal_prior": 0}, {"offline": "smooth"}, {"plan_iters": 0},
                {"cold_starts": "random"}):
        with pytest.raises(RetargetError, match=list(bad)[0]):
            SAGGCNRetargeter(twoarm, checkpoint=False, **bad)
    with pytest.raises(RetargetError, match="refine_weights"):  # NLO's terms are not the refiner's
        NLORetargeter(twoarm, checkpoint=False, refine="gauss-newton")


def test_missing_parts_hold_the_neutral_pose(twoarm, tiny_ckpt, clip):
    path, _ = tiny_ckpt
    arrays = clip.arrays()
    arrays["left_hand_pos"][10:20] = np.nan
    arrays["right_arm_pos"][:] = np.nan
    arrays["right_arm_quat"][:] = np.nan
    motion = clip.replace(**arrays)
    sl = twoarm.descriptor.joint_slices()
    for rt in (SAGGCNRetargeter(twoarm, checkpoint=path, **FAST), NLORetargeter(twoarm, **FAST)):
        q = rt.retarget(motion)
        assert np.isfinite(q).all()
        np.testing.assert_allclose(q[10:20, sl["left_hand"]], np.tile(twoarm.neutral[sl["left_hand"]], (10, 1)))
        np.testing.assert_allclose(q[:, sl["right_arm"]], np.tile(twoarm.neutral[sl["right_arm"]], (clip.T, 1)))
        assert np.abs(q[:, sl["left_arm"]] - twoarm.neutral[sl["left_arm"]]).max() > 1e-3  # present: it moves
        qs = rt.step(motion.frame(12))
        np.testing.assert_allclose(qs[sl["left_hand"]], twoarm.neutral[sl["left_hand"]])


def test_untrained_robot_still_retargets_sanely(twoarm, clip):
    """No checkpoint at all: latent optimisation through a random decoder beats standing still."""
    from dextele.metrics import evaluate

    kin = kinematics_of(twoarm)
    rt = SAGGCNRetargeter(twoarm, iters=40, untrained_iters=40)
    assert not rt.trained
    q = rt.retarget(clip)
    still = evaluate(clip, kin, np.tile(twoarm.neutral, (clip.T, 1)))
    moved = evaluate(clip, kin, q)
    assert moved["mpjpe"] < 0.8 * still["mpjpe"]


def test_small_batch_loss_uses_pinocchio_with_same_value_and_gradient(twoarm, clip):
    """Batch-1 loss terms (Pinocchio FK) equal the TorchFK ones, gradients included."""
    from dextele.retarget import losses

    kin = kinematics_of(twoarm)
    loss = RetargetLoss(kin)
    tg = make_targets(clip, kin)[3:4]
    q0 = torch.as_tensor(twoarm.neutral + 0.2, dtype=torch.float32)[None]
    q0 = torch.minimum(torch.maximum(q0, torch.as_tensor(twoarm.limits[:, 0], dtype=torch.float32)),
                       torch.as_tensor(twoarm.limits[:, 1], dtype=torch.float32))
    out = []
    for small in (losses.SMALL_BATCH, 0):
        old, losses.SMALL_BATCH = losses.SMALL_BATCH, small
        try:
            q = q0.clone().requires_grad_(True)
            value = weighted_total(loss.terms(q, tg), SAG_WEIGHTS)
            value.backward()
            out.append((float(value.detach()), q.grad.clone()))
        finally:
            losses.SMALL_BATCH = old
    assert out[0][0] == pytest.approx(out[1][0], rel=1e-5, abs=1e-7)
    torch.testing.assert_close(out[0][1], out[1][1], atol=1e-4, rtol=1e-4)


def test_robot_lengths_cached_per_kinematics(twoarm):
    from dextele.motion.mapping import _robot_lengths, robot_lengths

    kin = kinematics_of(twoarm)
    first = robot_lengths(kin)
    assert robot_lengths(kin) is first
    fresh = _robot_lengths(kin)
    for side in ("left", "right"):
        np.testing.assert_allclose(first[side]["shoulder"], fresh[side]["shoulder"])
        assert first[side]["arm"] == fresh[side]["arm"] and first[side]["hand"] == fresh[side]["hand"]


def test_collision_gradient_only_from_pairs_in_reach_matches_all_pairs(twoarm):
    """The collision term differentiates only capsule pairs within reach; value and gradient equal the
    all-pairs formula (batch of a clear pose and crossing forearms, TorchFK and Pinocchio FK paths)."""
    from dextele.retarget.losses import COLLISION_MARGIN

    kin = kinematics_of(twoarm)
    loss = RetargetLoss(kin)
    rows = []
    for a in np.linspace(-2.0, 2.0, 21):
        q = twoarm.neutral.copy()
        q[[1, 5]] = a, -a
        q[[0, 4]] = -1.5
        rows.append(q)
    qs = torch.tensor(np.stack([twoarm.neutral] + rows), dtype=torch.float32)
    with torch.no_grad():
        hit = int(loss.collision(loss.robot_state(qs)).argmax())
    assert hit > 0

    def all_pairs(st):
        p, R = st["pos"][:, loss.cap_frame], st["rot"][:, loss.cap_frame]
        a = p + (R @ loss.cap_a[:, :, None])[..., 0]
        b = p + (R @ loss.cap_b[:, :, None])[..., 0]
        i, j = loss.pairs[:, 0], loss.pairs[:, 1]
        pen = torch.relu(loss.cap_r[i] + loss.cap_r[j] + COLLISION_MARGIN - segment_distance(a[:, i], b[:, i], a[:, j], b[:, j]))
        return (pen * pen).sum(-1)

    for batch in (qs[[0, hit]], qs[hit:hit + 1], qs[:1]):
        q1, q2 = batch.clone().requires_grad_(True), batch.clone().requires_grad_(True)
        v1 = loss.collision(loss.robot_state(q1))
        v2 = all_pairs(loss.robot_state(q2))
        torch.testing.assert_close(v1.detach(), v2.detach())
        (v1.sum() + q1.sum() * 0).backward()
        (v2.sum() + q2.sum() * 0).backward()
        torch.testing.assert_close(q1.grad, q2.grad)


def test_goal_escape_pulls_the_boxed_rows_towards_the_better_pose(twoarm):
    """escape_mode "goal": when the decoded pose refined outside the box beats the boxed solution, the next
    frame anchors the boxed rows' prior there (goal_prior), so the output moves towards it inside the box;
    "jump" takes it at once."""
    rt = SAGGCNRetargeter(twoarm, checkpoint=False, escape_mode="goal")
    clip = synthesize(2.0, 30.0, seed=3)
    params = rt.refiner.pack(make_targets(clip, rt.kin))
    q_dec = np.tile(twoarm.neutral, (clip.T, 1))
    q, track = rt._track_frame(q_dec[0], params[:, 0], None, clip.fps)
    far = q.copy()
    far[rt._arm_mask] = np.clip(far[rt._arm_mask] + 1.0, twoarm.limits[rt._arm_mask, 0], twoarm.limits[rt._arm_mask, 1])
    track = {**track, "q": far, "v": np.zeros_like(far)}  # as if the arms had been left far from the target
    q1, t1 = rt._track_frame(q_dec[1], params[:, 1], track, clip.fps)
    assert t1["goal"] is not None  # the free row (near the target) beat the boxed ones
    q2, t2 = rt._track_frame(q_dec[2], params[:, 2], t1, clip.fps)
    moved = np.abs(q2 - t1["goal"])[rt._arm_mask].sum() < np.abs(q1 - t1["goal"])[rt._arm_mask].sum()
    assert moved
    jump = SAGGCNRetargeter(twoarm, checkpoint=False, escape_mode="jump")
    qj, tj = jump._track_frame(q_dec[1], params[:, 1], track, clip.fps)
    assert tj["goal"] is None and np.abs(qj - far)[rt._arm_mask].max() > np.abs(q1 - far)[rt._arm_mask].max()


def test_after_a_frame_the_box_held_back_orientation_weighs_less(twoarm, monkeypatch):
    """A frame whose boxed solution costs more than bound_cost × the free one (the robot cannot follow) marks
    its boxed arms; in the next frame their hand-orientation weight is × bound_ori, in every row. A frame
    after one that was not held back is refined as with bound_ori = 1."""
    clip = synthesize(2.0, 30.0, seed=3)
    half = SAGGCNRetargeter(twoarm, checkpoint=False, bound_ori=0.5)
    full = SAGGCNRetargeter(twoarm, checkpoint=False, bound_ori=1.0)
    params = half.refiner.pack(make_targets(clip, half.kin))
    seen = []
    refine = half.refiner.refine
    monkeypatch.setattr(half.refiner, "refine", lambda q0, p, *a, **k: seen.append(p.copy()) or refine(q0, p, *a, **k))
    scale = half.refiner._layout["ori_scale"]
    q_dec = np.tile(twoarm.neutral, (clip.T, 1))
    q, track = half._track_frame(q_dec[0], params[:, 0], None, clip.fps)
    assert not track.get("bound", np.zeros(2, bool)).any()  # a cold frame holds nothing back
    arm = half._arm_mask
    far = q.copy()
    far[arm] = np.clip(far[arm] + 1.0, twoarm.limits[arm, 0], twoarm.limits[arm, 1])
    held = {**track, "q": far, "v": np.zeros_like(far)}  # the arms left far from their targets
    _, t1 = half._track_frame(q_dec[1], params[:, 1], held, clip.fps)
    assert t1["bound"].all()
    np.testing.assert_array_equal(seen[-1][scale], 1.0)  # that frame itself: full weight
    half._track_frame(q_dec[2], params[:, 2], t1, clip.fps)
    np.testing.assert_array_equal(seen[-1][scale], 0.5)  # the next: every row, both arms
    one_side = {**t1, "bound": np.array([False, True])}
    half._track_frame(q_dec[2], params[:, 2], one_side, clip.fps)
    np.testing.assert_array_equal(seen[-1][scale], [[1.0] * seen[-1].shape[1], [0.5] * seen[-1].shape[1]])
    free = {**t1, "bound": np.zeros(2, dtype=bool)}
    a, b = (r._track_frame(q_dec[2], params[:, 2], free, clip.fps)[0] for r in (half, full))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(seen[-1][scale], 1.0)
    _, t_free = half._track_frame(q_dec[1], params[:, 1], track, clip.fps)  # near its targets: not held back
    assert not t_free["bound"].any()
    for key, value in (("bound_ori", 0), ("bound_cost", 0.5)):
        with pytest.raises(RetargetError, match=f"{key}: got {value}"):
            SAGGCNRetargeter(twoarm, checkpoint=False, **{key: value})


def test_a_cold_start_also_starts_from_the_neutral_pose(twoarm):
    """A frame with no previous solution (the first, or after a frame with no part) is refined from the decoded
    pose and from the neutral pose, the prior towards the decoded pose in both, and the cheaper result taken
    (cold_starts="both"): a decoded pose in another branch of the arm, against a joint limit, no longer
    holds the tracker there. With "decoded" only the decoded pose is refined. (No random restarts here: the
    next test has them.)"""
    rt = SAGGCNRetargeter(twoarm, checkpoint=False, cold_restarts=0)
    clip = synthesize(1.0, 30.0, seed=4)
    ref = rt.refiner
    p = ref.pack(make_targets(clip, rt.kin))[:, 0]
    bad = twoarm.neutral.copy()
    bad[rt._arm_mask] = np.where(np.arange(rt._arm_mask.sum()) % 2, twoarm.limits[rt._arm_mask, 1],
                                 twoarm.limits[rt._arm_mask, 0])  # every arm joint against a limit
    iters = rt.cfg["gn_cold_iters"]
    single = {}
    for name, start in (("decoded", bad), ("neutral", twoarm.neutral)):
        q, cost = ref.refine(bad[None], p[:, None], iters, q_start=start[None])
        single[name] = (q[0], float(cost[0]))
    assert single["neutral"][1] < single["decoded"][1]          # the case the second start is for
    q_both, _ = rt._track_frame(bad, p, None, clip.fps)
    np.testing.assert_allclose(q_both, single["neutral"][0], atol=1e-9)
    q_one, _ = SAGGCNRetargeter(twoarm, checkpoint=False, cold_starts="decoded", cold_restarts=0)._track_frame(
        bad, p, None, clip.fps)
    np.testing.assert_allclose(q_one, single["decoded"][0], atol=1e-9)


def test_the_prior_fades_on_an_arm_far_from_its_decoded_pose(twoarm):
    """prior_scale s: an arm's joints are pulled with prior / (1 + d² / s²), d the arm's distance from the
    decoded pose; the hands keep the prior; s = 0 is the constant prior. The tracker uses the previous
    solution's distance, the same weights for every row."""
    rt = SAGGCNRetargeter(twoarm, checkpoint=False, prior=2.0, prior_scale=0.5)
    sl = rt.slices
    q_dec = twoarm.neutral.copy()
    q = q_dec.copy()
    q[sl["left_arm"]] += 0.3
    q[sl["right_hand"]] += 1.0   # a hand: no fading
    q = np.clip(q, twoarm.limits[:, 0], twoarm.limits[:, 1])
    mu = rt._prior_weights(q[None], q_dec[None])[0]
    d2 = float(((q - q_dec)[sl["left_arm"]] ** 2).sum())
    assert d2 > 0.1
    np.testing.assert_allclose(mu[sl["left_arm"]], 2.0 / (1.0 + d2 / 0.25))
    np.testing.assert_allclose(mu[sl["right_arm"]], 2.0)
    np.testing.assert_allclose(mu[sl["left_hand"]], 2.0)
    np.testing.assert_allclose(mu[sl["right_hand"]], 2.0)
    flat = SAGGCNRetargeter(twoarm, checkpoint=False, prior=2.0, prior_scale=0)
    np.testing.assert_allclose(flat._prior_weights(q[None], q_dec[None]), 2.0)
    with pytest.raises(RetargetError, match="prior_scale: got -1"):
        SAGGCNRetargeter(twoarm, checkpoint=False, prior_scale=-1)
    # the plan's metric: the data terms' Hessian plus these weights on the diagonal
    clip = synthesize(1.0, 30.0, seed=4)
    p = rt.refiner.pack(make_targets(clip, rt.kin))[:, :1]
    H, g = rt._plan_weights(q[None], q_dec[None], p)
    st = rt.refiner.state(q[None], q_dec[None], p, np.zeros((1, rt.kin.n)))
    np.testing.assert_allclose(H[0], st["H"][0] + np.diag(mu), rtol=1e-12)
    np.testing.assert_allclose(g[0], st["g"][0] + mu * (q - q_dec), rtol=1e-12, atol=1e-15)
    # the tracker fades it from the previous solution's distance, unless a plan follows (planned)
    _, track = rt._track_frame(q_dec, p[:, 0], None, clip.fps)
    track = {**track, "q": q}
    q_fade = rt._track_frame(q_dec, p[:, 0], track, clip.fps, rate_box="none")[0]  # no box: free to move
    q_flat = flat._track_frame(q_dec, p[:, 0], track, clip.fps, rate_box="none")[0]
    q_planned = rt._track_frame(q_dec, p[:, 0], track, clip.fps, rate_box="none", planned=True)[0]
    assert np.abs(q_fade - q_flat).max() > 1e-6
    np.testing.assert_allclose(q_planned, q_flat, atol=1e-12)


def test_accel_weight_pulls_boxed_joints_towards_the_constant_velocity_prediction(twoarm):
    """accel_weight w: a boxed joint's acceleration a = (q − q_prev − v dt) / dt² adds w a² to the frame's
    cost, so a large w holds the boxed arms at q_prev + v dt; it leaves an unboxed frame alone."""
    clip = synthesize(1.0, 30.0, seed=6)
    base = SAGGCNRetargeter(twoarm, checkpoint=False, accel_weight=0)
    p = base.refiner.pack(make_targets(clip, base.kin))
    q_dec = np.tile(twoarm.neutral, (2, 1))
    _, track = base._track_frame(q_dec[0], p[:, 0], None, clip.fps)
    arm = base._arm_mask
    v = np.where(arm, 0.05, 0.0)  # moving at 0.05 rad/s: well inside every bound
    track = {**track, "v": v, "tracked": np.ones(base.kin.n, dtype=bool)}
    pred = track["q"] + v / clip.fps
    free = base._track_frame(q_dec[1], p[:, 1], track, clip.fps)[0]
    stiff = SAGGCNRetargeter(twoarm, checkpoint=False, accel_weight=1e3)._track_frame(q_dec[1], p[:, 1], track,
                                                                                    clip.fps)[0]
    assert np.abs(free - pred)[arm].max() > 1e-4            # the loss moves the arms off the prediction
    np.testing.assert_allclose(stiff[arm], pred[arm], atol=1e-6)
    unboxed = [r._track_frame(q_dec[1], p[:, 1], track, clip.fps, rate_box="none")[0]
               for r in (base, SAGGCNRetargeter(twoarm, checkpoint=False, accel_weight=1e3))]
    np.testing.assert_array_equal(unboxed[0], unboxed[1])
    with pytest.raises(RetargetError, match="accel_weight: got -1"):
        SAGGCNRetargeter(twoarm, checkpoint=False, accel_weight=-1)


def test_a_cold_start_also_tries_random_arm_poses_judged_by_the_loss_alone(twoarm):
    """cold_restarts: the seeded random arm poses are refined without the prior and each arm takes the row
    whose own terms cost least (the hands stay at the decoded pose); that pose is a third start, refined with
    the prior like the others, and the cheapest of the three is the frame's answer."""
    rt = SAGGCNRetargeter(twoarm, checkpoint=False, cold_restarts=6)
    clip = synthesize(1.0, 30.0, seed=4)
    ref = rt.refiner
    p = ref.pack(make_targets(clip, rt.kin))[:, 0]
    q_dec = twoarm.neutral.copy()
    q_dec[rt._arm_mask] = twoarm.limits[rt._arm_mask, 0]  # every arm joint against its lower limit
    # an arm's own cost does not see the other arm
    other = q_dec.copy()
    other[rt.slices["right_arm"]] = twoarm.neutral[rt.slices["right_arm"]]
    left = ref.evaluate(np.stack([q_dec, other]), np.repeat(ref.arm_only(p, 0)[:, None], 2, 1))[2]
    assert left[0] == pytest.approx(left[1], rel=1e-12, abs=1e-12) and left[0] > 0
    task = rt._task_start(q_dec, p)
    hands = ~rt._arm_mask
    np.testing.assert_array_equal(task[hands], q_dec[hands])
    rows = np.where(rt._arm_mask, rt._cold_random, q_dec)
    q_rows, _ = ref.refine(rows, np.repeat(p[:, None], len(rows), 1), rt.cfg["gn_cold_iters"],
                           prior=np.zeros(len(rows)))
    for side in (0, 1):
        only = ref.arm_only(p, side)
        mine = ref.evaluate(task[None], only[:, None])[2][0]
        theirs = ref.evaluate(q_rows, np.repeat(only[:, None], len(rows), 1))[2]
        assert mine <= theirs.min() + 1e-12   # the best row for this arm
    costs = []
    for start in (q_dec, twoarm.neutral, task):
        q, cost = ref.refine(q_dec[None], p[:, None], rt.cfg["gn_cold_iters"], q_start=start[None])
        costs.append((float(cost[0]), q[0]))
    q_cold, _ = rt._track_frame(q_dec, p, None, clip.fps)
    np.testing.assert_allclose(q_cold, min(costs, key=lambda c: c[0])[1], atol=1e-9)
    # the same answer every time (the random poses are drawn once, seeded)
    q_again, _ = rt._track_frame(q_dec, p, None, clip.fps)
    np.testing.assert_array_equal(q_cold, q_again)
    with pytest.raises(RetargetError, match="cold_restarts: got -1"):
        SAGGCNRetargeter(twoarm, checkpoint=False, cold_restarts=-1)
