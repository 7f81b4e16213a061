"""SAG-GCN modules (:mod:`dextele.retarget.model`) against a plain per-edge reference of the layer, written
here from its definition: outputs at batch 1 and in batches, gradients to the decoder's input (reference
autograd and finite differences) and to the weights, the bundled checkpoints, the weight-derived tensors
kept between calls, graphs with isolated nodes or no edges."""

import math

import pytest
import torch
import torch.nn.functional as F

from dextele.motion.synth import synthesize
from dextele.retarget.checkpoint import load_checkpoint
from dextele.retarget.graphs import ROBOT_NODE_DIM, RobotGraph, human_edges, human_graphs, robot_graph
from dextele.retarget.model import NeighbourTable, SAGDecoder, SAGEncoder
from dextele.robot import load_robot
from dextele.robot.kinematics import kinematics_of

TINY = {"hidden": 16, "latent": 8}


def _build(graph, neutral, hidden=64, latent=32):
    """The SAG-GCN encoder and decoder for one robot graph."""
    return SAGEncoder(hidden, latent), SAGDecoder(graph, neutral, hidden, latent)


# ---- reference: batch-major [B, n, F], one edge at a time, one softmax per node ---------------------------
def _typed(lins, x, split):
    """Stream weights: nodes ``:split`` use ``lins[0]``, the others ``lins[1]``."""
    if len(lins) == 1 or split is None or split >= x.shape[1]:
        return lins[0](x)
    if split <= 0:
        return lins[1](x)
    return torch.cat([lins[0](x[:, :split]), lins[1](x[:, split:])], dim=1)


def ref_layer(layer, x, edge_index, edge_attr, split):
    """SBB + GRB: ``x`` [B, n, F], ``edge_index`` [2, E] (source j, target i), ``edge_attr`` [B, E, 3]."""
    sbb, grb = layer.sbb, layer.grb
    B, n, _ = x.shape
    src, dst = edge_index
    hi, hj = _typed(sbb.w_i.lins, x, split), _typed(sbb.w_j.lins, x, split)
    q, k = _typed(sbb.att_q.lins, x, split), _typed(sbb.att_k.lins, x, split)
    H = hi.shape[-1]
    agg = torch.zeros(B, n, H, dtype=x.dtype)
    for i in range(n):
        into = (dst == i).nonzero().flatten().tolist()
        if not into:
            continue  # no in-neighbour: no message
        w_e = sbb.w_e[0 if len(sbb.w_e) == 1 or split is None or i < split else 1]  # the target's stream
        msgs, scores = [], []
        for e in into:
            j = int(src[e])
            pe = w_e(edge_attr[:, e])  # [B, H + 1]
            msgs.append(F.silu(hi[:, i] + hj[:, j] + pe[:, :H]))
            scores.append((q[:, i] * k[:, j]).sum(-1) / math.sqrt(q.shape[-1]) + pe[:, H])
        alpha = torch.softmax(torch.stack(scores, 1), dim=1)  # [B, deg]
        agg[:, i] = (alpha[..., None] * torch.stack(msgs, 1)).sum(1)
    m = _typed(sbb.phi2.lins, agg, split)
    g = torch.sigmoid(_typed(grb.gate.lins, x, split))
    return g * m + (1 - g) * _typed(grb.U.lins, x, split)


def ref_encoder(enc, arm, hand):
    """Human graph: 3 arm nodes per side (6), then 21 per hand (48 in all)."""
    x = torch.cat([arm, hand], dim=1)
    p = x[..., :3]
    e = human_edges()
    streams, fused = torch.cat([e["arm"], e["hand"] + 6], dim=1), e["fused"]
    a_s = p[:, streams[1]] - p[:, streams[0]]
    cross = (fused[0] < 6) != (fused[1] < 6)  # arm ↔ hand edges carry no position difference
    a_f = (p[:, fused[1]] - p[:, fused[0]]) * ~cross[None, :, None]
    h = ref_layer(enc.stream1, x, streams, a_s, 6)
    h = ref_layer(enc.stream2, h, streams, a_s, 6)
    h = ref_layer(enc.fuse, h, fused, a_f, None)
    parts = (h[:, 0:3], h[:, 3:6], h[:, 6:27], h[:, 27:48])  # left arm, right arm, left hand, right hand
    return enc.head(torch.stack([t.mean(1) for t in parts], dim=1))


def ref_decoder(dec, graph, z, per_joint=False):
    B = z.shape[0]
    zj = z if per_joint else z[:, graph.part]
    h = dec.inp(torch.cat([graph.x.to(z.dtype).expand(B, -1, -1), zj], dim=-1))
    n_arm = int((graph.part < 2).sum())
    streams = torch.cat([graph.edges["arm"], graph.edges["hand"]], dim=1)
    attrs = torch.cat([graph.edge_attr["arm"], graph.edge_attr["hand"]]).to(z.dtype).expand(B, -1, -1)
    h = ref_layer(dec.fuse, h, graph.edges["fused"], graph.edge_attr["fused"].to(z.dtype).expand(B, -1, -1), None)
    h = ref_layer(dec.stream1, h, streams, attrs, n_arm)
    h = ref_layer(dec.stream2, h, streams, attrs, n_arm)
    lo, hi = graph.limits[:, 0].to(z.dtype), graph.limits[:, 1].to(z.dtype)
    return lo + (hi - lo) * torch.sigmoid(dec.out(h)[..., 0] + dec.u0)


# ---- fixtures -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def frames():
    return human_graphs(synthesize(2.0, 30.0, seed=1))  # 60 real frames


@pytest.fixture(scope="module")
def tiny(twoarm):
    torch.manual_seed(0)
    graph = robot_graph(kinematics_of(twoarm))
    enc, dec = _build(graph, torch.as_tensor(twoarm.neutral, dtype=torch.float32), **TINY)
    return enc, dec, graph


def _freeze(*mods):
    for m in mods:
        for p in m.parameters():
            p.requires_grad_(False)
        m.eval()


# ---- tests --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("frozen", [False, True])
def test_modules_match_reference_at_batch_1_and_in_batches(tiny, frames, frozen):
    enc, dec, graph = tiny
    if frozen:
        _freeze(enc, dec)
    torch.manual_seed(1)
    for B in (1, 7):
        arm, hand = frames.arm[:B], frames.hand[:B]
        with torch.no_grad():
            z = enc(arm, hand)
            torch.testing.assert_close(z, ref_encoder(enc, arm, hand), atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(dec(z), ref_decoder(dec, graph, z), atol=1e-5, rtol=1e-5)
            zj = dec.node_codes(z) + torch.randn(B, dec.n, z.shape[-1])
            torch.testing.assert_close(dec(zj, per_joint=True), ref_decoder(dec, graph, zj, per_joint=True),
                                       atol=1e-5, rtol=1e-5)
    for p in (*enc.parameters(), *dec.parameters()):
        p.requires_grad_(True)


@pytest.mark.parametrize("robot", ["yumi", "unitree-h1", "rmc-da"])
def test_bundled_checkpoints_give_the_reference_outputs(robot, frames):
    """The state dicts of the bundled checkpoints load unchanged (names, shapes, order) and the modules give
    what the per-edge reference gives with them, on real frames."""
    r = load_robot(robot)
    kin = kinematics_of(r)
    state = load_checkpoint(r.checkpoint_path("sag-gcn"), kin, "sag-gcn")  # the one its robot.yaml names
    graph = robot_graph(kin)
    enc, dec = _build(graph, torch.as_tensor(r.neutral, dtype=torch.float32), **state["config"])
    for mod, key in ((enc, "encoder"), (dec, "decoder")):
        assert list(mod.state_dict()) == list(state[key])  # same keys, same order
        assert [k for k, _ in mod.named_parameters()] == [k for k in state[key] if k in dict(mod.named_parameters())]
        mod.load_state_dict(state[key])
    _freeze(enc, dec)
    with torch.no_grad():
        z = enc(frames.arm, frames.hand)
        assert (z - ref_encoder(enc, frames.arm, frames.hand)).abs().max() < 1e-5
        assert (dec(z) - ref_decoder(dec, graph, z)).abs().max() < 1e-5
        zj = dec.node_codes(z)
        assert (dec(zj, per_joint=True) - ref_decoder(dec, graph, zj, per_joint=True)).abs().max() < 1e-5
        # one frame at a time (streaming) gives the batch's rows
        q1 = torch.cat([dec(dec.node_codes(enc(frames.arm[t:t + 1], frames.hand[t:t + 1])), per_joint=True)
                        for t in range(0, frames.T, 20)])
        assert (q1 - dec(zj, per_joint=True)[::20]).abs().max() < 1e-5


def test_gradients_to_the_decoder_input_match_reference_and_finite_differences(tiny, frames):
    enc, dec, graph = tiny
    with torch.no_grad():
        zj = dec.node_codes(enc(frames.arm[:3], frames.hand[:3]))
    w = torch.linspace(-1.0, 1.0, dec.n)
    for frozen in (False, True):  # weights trainable (derived per call) or frozen (derived once)
        for p in dec.parameters():
            p.requires_grad_(not frozen)
        for B in (1, 3):
            a = zj[:B].clone().requires_grad_(True)
            b = zj[:B].clone().requires_grad_(True)
            (dec(a, per_joint=True) * w).sum().backward()
            (ref_decoder(dec, graph, b, per_joint=True) * w).sum().backward()
            torch.testing.assert_close(a.grad, b.grad, atol=1e-5, rtol=1e-4)
    dec.zero_grad(set_to_none=True)
    # Finite differences, in float64, on the frozen module (latent optimisation's case).
    dec64 = dec.double()
    try:
        _freeze(dec64)
        z64 = zj[:1].double().clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda z: dec64(z, per_joint=True), (z64,), eps=1e-6, atol=1e-6)
    finally:
        dec.float()
        for p in dec.parameters():
            p.requires_grad_(True)
        dec.train()


def test_weight_gradients_match_reference(tiny, frames):
    enc, dec, graph = tiny
    arm, hand = frames.arm[:4], frames.hand[:4]
    w = torch.linspace(-1.0, 1.0, dec.n)
    grads = []
    for fn in (lambda: dec(enc(arm, hand)), lambda: ref_decoder(dec, graph, ref_encoder(enc, arm, hand))):
        enc.zero_grad(set_to_none=True)
        dec.zero_grad(set_to_none=True)
        (fn() * w).sum().backward()
        grads.append([p.grad.clone() for p in (*enc.parameters(), *dec.parameters())])
    for g_mod, g_ref in zip(*grads):
        torch.testing.assert_close(g_mod, g_ref, atol=1e-5, rtol=1e-4)
    enc.zero_grad(set_to_none=True)
    dec.zero_grad(set_to_none=True)


def test_frozen_modules_follow_weight_changes(twoarm, frames):
    """Weight-derived tensors are kept between calls only while the weights stay the same."""
    torch.manual_seed(2)
    graph = robot_graph(kinematics_of(twoarm))
    neutral = torch.as_tensor(twoarm.neutral, dtype=torch.float32)
    enc, dec = _build(graph, neutral, **TINY)
    _freeze(enc, dec)
    arm, hand = frames.arm[:2], frames.hand[:2]

    def check():
        with torch.no_grad():
            z = enc(arm, hand)
            torch.testing.assert_close(z, ref_encoder(enc, arm, hand), atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(dec(z), ref_decoder(dec, graph, z), atol=1e-5, rtol=1e-5)
            return dec(z)

    q0 = check()
    with torch.no_grad():  # in place (an optimiser step)
        dec.stream2.sbb.w_e[1].weight.mul_(3.0)
        enc.fuse.sbb.phi2.lins[0].bias.add_(0.5)
    q1 = check()
    assert (q1 - q0).abs().max() > 1e-4
    other_enc, other_dec = _build(graph, neutral, **TINY)
    enc.load_state_dict(other_enc.state_dict())
    dec.load_state_dict(other_dec.state_dict(), assign=True)  # new parameter objects
    _freeze(enc, dec)
    check()
    with torch.inference_mode():  # kept tensors made here serve autograd later (latent optimisation)
        dec.forget_derived()
        dec(dec.node_codes(enc(arm, hand)))
    zj = torch.zeros(1, dec.n, TINY["latent"], requires_grad=True)
    dec(zj, per_joint=True).sum().backward()
    assert torch.isfinite(zj.grad).all()
    dec.double()
    enc.double()
    with torch.no_grad():
        z = enc(arm.double(), hand.double())
        assert dec(z).dtype == torch.float64
        torch.testing.assert_close(dec(z), ref_decoder(dec, graph, z), atol=1e-6, rtol=1e-6)  # (float32 buffers)


def _handmade_graph(n_arm, n_hand, edges):
    """A robot graph with ``n_arm`` arm joints (half per side) then ``n_hand`` hand joints, given edges."""
    g = torch.Generator().manual_seed(3)
    n = n_arm + n_hand
    part = torch.tensor([0] * (n_arm // 2) + [1] * (n_arm - n_arm // 2) + [2] * (n_hand // 2)
                        + [3] * (n_hand - n_hand // 2))
    ei = {k: torch.tensor(v, dtype=torch.long).reshape(2, -1) for k, v in edges.items()}
    attrs = {k: torch.randn(v.shape[1], 3, generator=g) for k, v in ei.items()}
    limits = torch.stack([-torch.rand(n, generator=g) - 0.5, torch.rand(n, generator=g) + 0.5], dim=1)
    return RobotGraph(torch.randn(n, ROBOT_NODE_DIM, generator=g), part, ei, attrs, limits)


@pytest.mark.parametrize("edges", [
    # node 5 (a hand joint) has no stream edge, node 3 no edge at all
    {"fused": [[0, 1, 1, 2, 4], [1, 0, 2, 1, 6]], "arm": [[0, 1, 1, 2], [1, 0, 2, 1]], "hand": [[4], [6]]},
    # no hand edges at all; a node with four in-edges
    {"fused": [[1, 2, 3, 4, 0], [0, 0, 0, 0, 5]], "arm": [[1, 2, 3], [0, 0, 0]], "hand": [[], []]},
])
def test_graphs_with_isolated_nodes_or_no_edges(edges, frames):
    graph = _handmade_graph(4, 3, edges)
    torch.manual_seed(4)
    dec = SAGDecoder(graph, graph.limits.mean(1), **TINY)
    z = torch.randn(3, 4, TINY["latent"])
    torch.testing.assert_close(dec(z), ref_decoder(dec, graph, z), atol=1e-5, rtol=1e-5)
    zj = torch.randn(2, graph.n, TINY["latent"], requires_grad=True)
    zr = zj.detach().clone().requires_grad_(True)
    dec(zj, per_joint=True).sum().backward()
    ref_decoder(dec, graph, zr, per_joint=True).sum().backward()
    torch.testing.assert_close(zj.grad, zr.grad, atol=1e-5, rtol=1e-4)
    assert torch.isfinite(zj.grad).all()


def test_neighbour_table_layouts():
    edge_index = torch.tensor([[1, 2, 0, 3, 2], [0, 0, 1, 1, 3]])
    t = NeighbourTable(edge_index, 5)
    assert (t.n, t.K, t.E) == (5, 2, 5)
    assert sorted(zip(t.src.tolist(), t.dst.tolist())) == sorted(zip(*edge_index.tolist()))
    assert t.incidence.sum(1).tolist() == [2, 2, 0, 1, 0]
    vals = torch.arange(5.0)[:, None]
    slots = t.slots(vals)  # [5, 2, 1] in edge_index order
    assert slots[0, :, 0].tolist() == [0.0, 1.0] and slots[2, :, 0].tolist() == [0.0, 0.0]
    # each edge's slot value comes back per edge (target order)
    back = t.edges(slots)[:, 0]
    order = {(int(s), int(d)): float(v) for s, d, v in zip(*edge_index, vals[:, 0])}
    assert back.tolist() == [order[(int(s), int(d))] for s, d in zip(t.src, t.dst)]
    assert torch.isinf(t.neg[3, 1, 0]) and t.neg[2].eq(0).all()  # padded slot; a node without in-edges
