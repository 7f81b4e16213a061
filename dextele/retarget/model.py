"""SAG-GCN (spatial attention gated GCN) and the plain-GCN NLO baseline, in torch (graphs via torch-geometric).

Shapes: a batch of B frames; the human graphs have ``N_ARM_NODES`` arm + ``N_HAND_NODES`` hand nodes
(:mod:`dextele.retarget.graphs`), the robot graph N actuated-joint nodes. The latent code is one vector per
human part, ``z`` [B, 4, Z] (left arm, right arm, left hand, right hand), the variable that latent
optimisation moves.

* :class:`SBB` (spatial basic block): message ``φ([x_i, x_j, e_ij])`` with ``φ`` a two-layer MLP with
  Swish (SiLU), aggregated as ``m_i = Σ_j α_ij φ(...)`` with attention ``α_ij`` = softmax over the
  neighbours ``j`` of ``i`` of a pose similarity ``⟨W_q x_i, W_k x_j⟩ / √A`` plus a spatial term
  ``w_eᵀ e_ij``. In the encoder's first layer ``x = [p̄, q]``, so the message sees
  ``[p̄_i, q_i, p̄_j, q_j, e_ij]``.
* :class:`GRB` (gated residual block): ``g = σ(W_g x + b_g)``, ``h' = g ⊙ m + (1 − g) ⊙ U x``.
* :class:`SAGEncoder`: layers 1–2 per stream (arm graph, hand graphs, separate weights), layer 3 on the
  fused graph, mean-pooled per part into ``z``.
* :class:`SAGDecoder` (mirrored): robot nodes start from their static features and the latent of their
  part; layer 1 on the fused robot graph, layers 2–3 per stream (arm joints, hand joints); a linear head
  gives one logit per joint, squashed into the limits ``q = lo + (hi − lo) σ(u + u₀)``, where ``u₀`` is the
  logit of the neutral pose (an untrained decoder outputs about the neutral pose). Mimic joints are not
  outputs: the FK's linear map drives them from their actuated sources.

The decoder is robot-conditioned (its input is the robot graph), so the same code and architecture serve
every robot; its weights are trained per robot (a checkpoint is tied to one robot), while the encoder
depends on human motion only and can be carried from one robot's checkpoint to another's
(``dextele train --encoder-from``).

**One implementation for every batch size.** The same modules serve training (autograd to the weights),
offline latent optimisation (batches of a few hundred frames, autograd to the decoder's input) and
streaming (one frame per call); the tests check them against a plain per-edge reference. Every frame of
a batch has the same small graph (48 human nodes, 20–30 robot nodes), so each graph's index tables are
built once, as buffers (:class:`NeighbourTable`, with torch-geometric's ``sort_edge_index``,
``degree`` and ``to_dense_batch``), and a layer is a fixed, short sequence of tensor operations at any B:

* node states are node-major rows ``[n·B, F]``, so that each stream (arm, hand) is one block of rows and
  a stream's weights apply with one matrix multiply; a layer's six input projections (SBB ``W_i``,
  ``W_q``, ``W_j``, ``W_k``, GRB ``W_g``, ``U``) are one matrix multiply per stream;
* the messages are computed per edge (gathered by the edges' sources and targets, summed into the
  targets by one product with the incidence matrix), the attention softmax on the dense table of each
  node's in-edge slots (K = the largest in-degree, padded slots at −∞): the feature-sized work has no
  padding, and the softmax needs no scatter;
* tensors derived from the weights only (stacked projections, the decoder's static edge terms) are kept
  between calls while the weights are constants (:class:`_DerivedWeights`).

The SAG layers do not subclass torch-geometric's ``MessagePassing``: ``propagate`` costs a fixed amount of
Python and scatter work per call (edge-list batching, argument collection, a segment softmax with scatter
max, sum and gather), which made batch 1 several times slower than its arithmetic (3 ms against 1 ms for
an encoder and decoder call) and was why a second, frozen copy of both networks existed for streaming.

The NLO baseline keeps torch-geometric's ``GCNConv`` on batched edge lists.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.nn import GCNConv
from torch_geometric.utils import degree, sort_edge_index, to_dense_batch

from dextele.retarget.graphs import (N_ARM_NODES, N_HAND_NODES, NODE_DIM, PARTS, ROBOT_NODE_DIM, RobotGraph,
                                     human_edges)

N_HUMAN_NODES = N_ARM_NODES + N_HAND_NODES  # nodes of the fused human graph: arms first, then the hands


def _part_slices() -> list[slice]:
    """Node ranges of the human parts (``PARTS`` order) in the fused human graph: left then right arm
    (``N_ARM_NODES // 2`` nodes each), left then right hand (``N_HAND_NODES // 2`` each)."""
    arm, hand = N_ARM_NODES // 2, N_HAND_NODES // 2
    starts = {"left_arm": 0, "right_arm": arm, "left_hand": N_ARM_NODES, "right_hand": N_ARM_NODES + hand}
    sizes = {"left_arm": arm, "right_arm": arm, "left_hand": hand, "right_hand": hand}
    return [slice(starts[p], starts[p] + sizes[p]) for p in PARTS]


def _part_pool_matrix() -> torch.Tensor:
    """[4, N_HUMAN_NODES] averaging matrix: ``pool @ h`` is the mean node state of each part."""
    pool = torch.zeros(len(PARTS), N_HUMAN_NODES)
    for k, sl in enumerate(_part_slices()):
        pool[k, sl] = 1.0 / (sl.stop - sl.start)
    return pool


Params = list[tuple[torch.Tensor, torch.Tensor | None]]  # per stream: (weight [out, in], bias [out] or None)


def typed_linear(x: torch.Tensor, params: Params, split: int | None) -> torch.Tensor:
    """A linear map with one weight set per stream, on rows ``x`` [R, in] with the rows of stream 0 first.

    ``params[t]`` is stream ``t``'s (weight, bias); rows ``:split`` are stream 0, the rest stream 1
    (``split`` None or one weight set: all stream 0; ``split`` ≤ 0: all stream 1). Each stream is one block
    of rows, so this is one matrix multiply per stream.
    """
    if len(params) == 1 or split is None or split >= x.shape[0]:
        return F.linear(x, *params[0])
    if split <= 0:
        return F.linear(x, *params[1])
    x0, x1 = x.split_with_sizes([split, x.shape[0] - split])  # (not slicing: its backward is one cat)
    return torch.cat([F.linear(x0, *params[0]), F.linear(x1, *params[1])])


class TypedLinear(nn.Module):
    """A linear map with one weight set per stream (``lins[t]``: stream ``t``; see :func:`typed_linear`)."""

    def __init__(self, in_dim: int, out_dim: int, n_types: int = 1, bias: bool = True):
        super().__init__()
        self.lins = nn.ModuleList([nn.Linear(in_dim, out_dim, bias=bias) for _ in range(n_types)])

    def params(self) -> Params:
        """Per stream (weight, bias)."""
        return [(lin.weight, lin.bias) for lin in self.lins]

    def forward(self, x: torch.Tensor, split: int | None = None) -> torch.Tensor:
        """[R, out] outputs for rows ``x`` [R, in] (rows ``:split`` stream 0)."""
        return typed_linear(x, self.params(), split)


def stacked(mods: list[TypedLinear]) -> Params:
    """Per stream, the weights and biases of several :class:`TypedLinear` that share an input, concatenated
    along the output (zeros for a bias-free map): one matrix multiply computes all of them."""
    out = []
    for t in range(len(mods[0].lins)):
        lins = [m.lins[t] for m in mods]
        out.append((torch.cat([lin.weight for lin in lins]),
                    torch.cat([lin.weight.new_zeros(lin.out_features) if lin.bias is None else lin.bias
                               for lin in lins])))
    return out


def stream_onehot(n: int, split: int) -> torch.Tensor:
    """[n, 1, 1, 2, 1] one-hot of each node's stream (nodes ``:split`` stream 0), for :func:`stream_channels`."""
    onehot = torch.zeros(n, 2)
    onehot[:split, 0] = 1.0
    onehot[split:, 1] = 1.0
    return onehot[:, None, None, :, None]


def stream_channels(a: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
    """Slot features ``a`` [n, K, B, F] of a two-stream graph spread over two channel blocks [n, K, B, 2F]: the
    features of a target node's slots in its stream's block, zeros in the other (``onehot`` from
    :func:`stream_onehot`). A matrix multiply with both streams' weights side by side ([out, 2F]) then applies
    to each slot the weights of its target's stream."""
    return (a.unsqueeze(-2) * onehot).flatten(-2)


class _Index(NamedTuple):
    """Plain references to a :class:`NeighbourTable`'s buffers (a buffer attribute costs a module look-up)."""

    src: torch.Tensor
    dst: torch.Tensor
    slot: torch.Tensor
    incidence: torch.Tensor
    nbr: torch.Tensor
    neg: torch.Tensor


class NeighbourTable(nn.Module):
    """Index tables of one small graph (buffers, no weights), shared by every frame of a batch.

    Two layouts of the in-edges ``j → i``:

    * the **edges**, sorted by target: ``src``, ``dst`` [E]. Gathering node-major features ``[n, B, F]``
      by them gives per-edge features ``[E, B, F]``; ``incidence`` [n, E] sums per-edge values into their
      targets with one matrix product;
    * the **slots**: a dense table of K slots per node (K = the largest in-degree, at least 1), slot ``d``
      of node ``i`` holding its ``d``-th in-edge (``nbr``: the source; padded slots point at node 0). The
      attention softmax runs over the slots (small tensors without the feature axis), the messages over
      the edges (no padding: the largest in-degree is about three times the mean here).

    Args:
        edge_index: [2, E] edges (source j, target i), node indices ``0..n−1``.
        n: Number of nodes.

    Attributes:
        n, K, E: Sizes.
        src, dst: [E] source and target of each edge (target order).
        slot: [E] each edge's slot in the flattened [n·K] table.
        incidence: [n, E] 1 where node ``i`` is the target of edge ``e``.
        nbr: [n·K] source of each slot, flattened (0 where padded).
        neg: [n, K, 1] 0 on real slots, −∞ on padded ones (added to the attention scores; 0 on all the slots
            of a node without in-edges, whose weights no edge reads).
        idx: The same buffers as a plain tuple (per-call access without module look-ups).
    """

    def __init__(self, edge_index: torch.Tensor, n: int):
        super().__init__()
        E = edge_index.shape[1]
        ei, eid = sort_edge_index(edge_index, torch.arange(E), num_nodes=n, sort_by_row=False)  # by target
        deg = degree(ei[1], n, dtype=torch.long)
        K = max(1, int(deg.max())) if E else 1
        nbr, mask = to_dense_batch(ei[0], ei[1], fill_value=0, max_num_nodes=K, batch_size=n)
        self.n, self.K, self.E = n, K, E
        self.register_buffer("src", ei[0].clone(), persistent=False)
        self.register_buffer("dst", ei[1].clone(), persistent=False)
        first = torch.cumsum(deg, 0) - deg  # index of each node's first in-edge
        self.register_buffer("slot", ei[1] * K + torch.arange(E) - first[ei[1]], persistent=False)
        incidence = torch.zeros(n, E)
        incidence[ei[1], torch.arange(E)] = 1.0
        self.register_buffer("incidence", incidence, persistent=False)
        self.register_buffer("nbr", nbr.reshape(-1), persistent=False)
        has = mask.any(-1, keepdim=True)
        self.register_buffer("neg", torch.zeros(n, K).masked_fill(~mask & has, -math.inf)[..., None],
                             persistent=False)
        self.register_buffer("_order", eid, persistent=False)  # edge_index column of each sorted edge
        self._refs()

    def _refs(self) -> None:
        self.idx = _Index(self.src, self.dst, self.slot, self.incidence, self.nbr, self.neg)

    def _apply(self, *args, **kwargs):  # .to() and friends replace the buffers
        module = super()._apply(*args, **kwargs)
        self._refs()
        return module

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """[n, K, ...] slot features (slot ``d`` of node ``i``: node ``nbr[i, d]``) of ``x`` [n, ...]."""
        return x.index_select(0, self.idx.nbr).unflatten(0, (self.n, self.K))  # (no shape arithmetic traced)

    def edges(self, slots: torch.Tensor) -> torch.Tensor:
        """[E, ...] per-edge values (target order) of slot values [n, K, ...]."""
        return slots.flatten(0, 1).index_select(0, self.idx.slot)

    def slots(self, values: torch.Tensor) -> torch.Tensor:
        """[n, K, ...] slot values of per-edge ``values`` [E, ...] in ``edge_index`` order (0 on padded slots)."""
        out = values.new_zeros(self.n * self.K, *values.shape[1:])
        out[self.slot] = values[self._order]
        return out.view(self.n, self.K, *values.shape[1:])


class SBB(nn.Module):
    """Spatial basic block: attention-weighted Swish-MLP messages.

    ``m_i = W_2 Σ_j α_ij swish(W_i x_i + W_j x_j + W_e e_ij + b_1) + b_2``: the two-layer message MLP
    ``φ([x_i, x_j, e_ij])`` with its first layer split by input block (node projections computed once per
    node) and its second, linear, layer applied after the aggregation (the same function since
    ``Σ_j α_ij = 1``). ``α_ij`` = softmax over the neighbours ``j`` of ``i`` of
    ``⟨W_q x_i, W_k x_j⟩ / √A + w_eᵀ e_ij`` (pose similarity plus a spatial term). With ``n_types`` = 2 the
    block keeps one weight set per stream (arm, hand); streams have no edges between them, and an edge uses
    the ``w_e`` of its target's stream. A node without in-neighbours aggregates nothing (``m_i = b_2``).

    A part of :class:`SAGLayer`, which computes the node projections (in one matrix multiply with the GRB's);
    :meth:`edge_projection` and :meth:`aggregate` are the rest of the block.

    Args:
        in_dim: Node feature size.
        out_dim: Message size.
        n_types: Number of streams with separate weights.
        edge_dim: Edge feature size (3: a position difference).
        att_dim: Size of the attention projections.
    """

    def __init__(self, in_dim: int, out_dim: int, n_types: int = 1, edge_dim: int = 3, att_dim: int = 16):
        super().__init__()
        self.w_i = TypedLinear(in_dim, out_dim, n_types)
        self.w_j = TypedLinear(in_dim, out_dim, n_types, bias=False)
        self.att_q = TypedLinear(in_dim, att_dim, n_types, bias=False)
        self.att_k = TypedLinear(in_dim, att_dim, n_types, bias=False)
        self.w_e = nn.ModuleList([nn.Linear(edge_dim, out_dim + 1, bias=False) for _ in range(n_types)])
        self.phi2 = TypedLinear(out_dim, out_dim, n_types)
        self.out_dim, self.att_dim = out_dim, att_dim
        self._scale = 1.0 / math.sqrt(att_dim)

    def edge_weight(self) -> torch.Tensor:
        """[H + 1, edge_dim · n_types] the streams' ``w_e`` side by side (for :func:`stream_channels` features)."""
        if len(self.w_e) == 1:
            return self.w_e[0].weight
        return torch.cat([lin.weight for lin in self.w_e], dim=1)

    def edge_projection(self, edge_attr: torch.Tensor, table: NeighbourTable,
                        weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The edge terms.

        Args:
            edge_attr: [n, K, B or 1, edge_dim · n_types] edge features ``e_ij`` of the table's slots (slot ``d``
                of node ``i``; two streams: spread over their channel blocks, :func:`stream_channels`).
            table: The graph's tables.
            weight: :meth:`edge_weight`.

        Returns:
            ``W_e e_ij`` per edge [E, B|1, H] and the score term ``w_eᵀ e_ij`` per slot [n, K, B|1], −∞ on
            padded slots.
        """
        H = self.out_dim
        pe_h = F.linear(table.edges(edge_attr), weight[:H])
        return pe_h, F.linear(edge_attr, weight[H:]).squeeze(-1) + table.idx.neg

    def aggregate(self, hi: torch.Tensor, qi: torch.Tensor, hj: torch.Tensor, kj: torch.Tensor, table: NeighbourTable,
                  edge: tuple[torch.Tensor, torch.Tensor], phi2: Params, split: int | None) -> torch.Tensor:
        """The block's messages, on node-major rows (row ``i·B + b``: node ``i`` of frame ``b``).

        Args:
            hi: [n·B, H] ``W_i x + b_1``.
            qi: [n·B, A] ``W_q x``.
            hj: [n·B, H] ``W_j x``.
            kj: [n·B, A] ``W_k x``.
            table: The graph's tables.
            edge: :meth:`edge_projection` of the edge features.
            phi2: :attr:`phi2`'s weights (``TypedLinear.params``).
            split: Rows ``:split`` are stream 0 (None: one stream).

        Returns:
            m [n·B, H].
        """
        n, H, A = table.n, self.out_dim, self.att_dim
        pe_h, pe_s = edge
        idx = table.idx
        # (the frame axis as -1 throughout: a trace then holds no shape arithmetic for it)
        hidden = F.silu(hj.view(n, -1, H).index_select(0, idx.src)
                        + (hi.view(n, -1, H).index_select(0, idx.dst) + pe_h))  # [E, B, H]
        sim = (table.gather(kj.view(n, -1, A)) * qi.view(n, 1, -1, A)).sum(-1)  # [n, K, B]
        alpha = torch.softmax(torch.add(pe_s, sim, alpha=self._scale), dim=1)  # over each node's slots
        alpha = table.edges(alpha)  # [E, B]
        agg = torch.matmul(idx.incidence, (alpha.unsqueeze(-1) * hidden).view(table.E, -1))  # [n, B·H]
        return typed_linear(agg.view(-1, H), phi2, split)


class GRB(nn.Module):
    """Gated residual block: ``h' = g ⊙ m + (1 − g) ⊙ U x`` with ``g = σ(W_g x + b_g)``.

    A part of :class:`SAGLayer`, which computes ``W_g x + b_g`` and ``U x`` with the SBB's projections.
    """

    def __init__(self, in_dim: int, out_dim: int, n_types: int = 1):
        super().__init__()
        self.gate = TypedLinear(in_dim, out_dim, n_types)
        self.U = TypedLinear(in_dim, out_dim, n_types, bias=False)

    @staticmethod
    def combine(gate: torch.Tensor, ux: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """``σ(gate) ⊙ m + (1 − σ(gate)) ⊙ ux`` from ``gate`` = W_g x + b_g and ``ux`` = U x."""
        return torch.lerp(ux, m, torch.sigmoid(gate))


LayerWeights = tuple[Params, Params, torch.Tensor]  # SAGLayer.weights()


class SAGLayer(nn.Module):
    """One SAG-GCN layer: SBB messages, then the GRB gate (``n_types`` weight sets, one per stream).

    Node states are node-major rows ``[n·B, F]`` (row ``i·B + b``: node ``i`` of frame ``b``), so that each
    stream is one block of rows. The six projections of ``x`` (SBB's ``W_i``, ``W_q``, ``W_j``, ``W_k``, the
    GRB's ``W_g``, ``U``) are one matrix multiply per stream.
    """

    def __init__(self, in_dim: int, out_dim: int, n_types: int = 1):
        super().__init__()
        self.sbb = SBB(in_dim, out_dim, n_types)
        self.grb = GRB(in_dim, out_dim, n_types)
        H, A = out_dim, self.sbb.att_dim
        self._sizes = [H, A, H, A, H, H]  # hi, qi, hj, kj, gate, ux

    def weights(self) -> LayerWeights:
        """What :meth:`forward` uses of the weights: the stacked projections, ``phi2``, ``w_e`` side by side."""
        sbb, grb = self.sbb, self.grb
        proj = stacked([sbb.w_i, sbb.att_q, sbb.w_j, sbb.att_k, grb.gate, grb.U])
        return proj, sbb.phi2.params(), sbb.edge_weight()

    def edge_projection(self, edge_attr: torch.Tensor, table: NeighbourTable,
                        weights: LayerWeights) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`SBB.edge_projection` of slot edge features [n, K, B or 1, 3 · n_types]."""
        return self.sbb.edge_projection(edge_attr, table, weights[2])

    def forward(self, x: torch.Tensor, table: NeighbourTable, edge: tuple[torch.Tensor, torch.Tensor],
                split: int | None, weights: LayerWeights) -> torch.Tensor:
        """New node states.

        Args:
            x: [n·B, in_dim] node states, node-major rows (B frames of the same n-node graph).
            table: The graph's in-neighbour table.
            edge: :meth:`edge_projection` of the slots' edge features.
            split: Nodes ``:split`` are stream 0 (None: one stream).
            weights: :meth:`weights`.

        Returns:
            [n·B, out_dim].
        """
        proj, phi2, _ = weights
        rows = None if split is None else split * (x.shape[0] // table.n)
        hi, qi, hj, kj, gate, ux = typed_linear(x, proj, rows).split_with_sizes(self._sizes, dim=-1)
        return GRB.combine(gate, ux, self.sbb.aggregate(hi, qi, hj, kj, table, edge, phi2, rows))


class _DerivedWeights(nn.Module):
    """A module whose forward uses tensors derived from its weights (:meth:`_derive`: stacked projections,
    projections of static edge features), kept between calls while the weights are constants.

    While autograd may need the weights' gradients (grad mode on and some parameter requiring a gradient:
    training) they are derived on every call, inside the autograd graph. Otherwise (inference, latent
    optimisation: the gradient flows to the inputs only) the last derived ones are reused until some
    parameter changes: its version counter (in-place updates such as optimiser steps or ``load_state_dict``)
    or its storage. ``load_state_dict`` and ``.to()``/``.double()``/... also re-read the parameter list
    (parameters replaced by new objects); code that swaps parameter objects otherwise (plain assignment,
    ``torch.func.functional_call``) calls :meth:`forget_derived` first. At batch 1 the derivation is about
    40 % of an encoder + decoder call.
    """

    def __init__(self):
        super().__init__()
        self.forget_derived()
        self.register_load_state_dict_post_hook(_DerivedWeights.forget_derived)

    def forget_derived(self, *_) -> None:
        """Drop the kept tensors and the parameter list (the next call derives afresh)."""
        self._derived = self._derived_key = self._param_list = None

    def _apply(self, *args, **kwargs):  # .to(), .double(), .cuda(), ...
        self.forget_derived()
        return super()._apply(*args, **kwargs)

    def _derive(self):
        raise NotImplementedError

    def derived(self):
        """:meth:`_derive`, reused while the weights are constants (see the class docstring)."""
        params = self._param_list
        if params is None:
            params = self._param_list = list(self.parameters())
        if torch.is_grad_enabled() and any(p.requires_grad for p in params):
            return self._derive()
        key = [(p._version, p.data_ptr()) for p in params]
        if key != self._derived_key:
            with torch.inference_mode(False), torch.no_grad():  # plain tensors, usable in any mode
                self._derived = self._derive()
            self._derived_key = key
        return self._derived


class _Batcher:
    """Edge indices of B copies of a small graph (node offsets), cached per B (for ``GCNConv``)."""

    def __init__(self, edge_index: torch.Tensor, n_nodes: int):
        self.edge_index, self.n_nodes, self._cache = edge_index, n_nodes, {}

    def __call__(self, B: int) -> torch.Tensor:
        if B not in self._cache:
            offs = (torch.arange(B) * self.n_nodes).repeat_interleave(self.edge_index.shape[1])
            self._cache[B] = self.edge_index.repeat(1, B) + offs
            if len(self._cache) > 8:
                self._cache.pop(next(iter(self._cache)))
        return self._cache[B]


class SAGEncoder(_DerivedWeights):
    """Dual-stream SAG-GCN encoder: human graphs of B frames → latent ``z`` [B, 4, Z].

    Layers 1–2 run on the arm graph and the hand graphs as two streams with separate weights (one
    block-diagonal graph, no edge between the streams); layer 3 runs on the fused graph. Edge features are
    ``e_ij = p̄_i − p̄_j`` of the node positions (the first three features), zero on the fused edges that
    link an arm node to a hand node (their positions are normalised in different frames).

    Args:
        hidden: Node state size.
        latent: Latent size Z per part.
    """

    def __init__(self, hidden: int = 64, latent: int = 32):
        super().__init__()
        self.stream1, self.stream2 = SAGLayer(NODE_DIM, hidden, 2), SAGLayer(hidden, hidden, 2)
        self.fuse = SAGLayer(hidden, hidden)
        self.head = nn.Linear(hidden, latent)
        e = human_edges()
        self.stream_table = NeighbourTable(torch.cat([e["arm"], e["hand"] + N_ARM_NODES], dim=1), N_HUMAN_NODES)
        self.fused_table = NeighbourTable(e["fused"], N_HUMAN_NODES)
        fe = e["fused"]
        keep = ((fe[0] < N_ARM_NODES) == (fe[1] < N_ARM_NODES)).float()[:, None, None]  # [E, 1, 1]
        self.register_buffer("keep_fused", self.fused_table.slots(keep), persistent=False)  # [n, K, 1, 1]
        self.register_buffer("onehot", stream_onehot(N_HUMAN_NODES, N_ARM_NODES), persistent=False)
        self.register_buffer("pool", _part_pool_matrix(), persistent=False)

    def _derive(self):
        return [layer.weights() for layer in (self.stream1, self.stream2, self.fuse)]

    def forward(self, arm: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        """Latent codes.

        Args:
            arm: [B, N_ARM_NODES, 7] arm node features.
            hand: [B, N_HAND_NODES, 7] hand node features.

        Returns:
            z [B, 4, Z].
        """
        w1, w2, w3 = self.derived()
        st, ft = self.stream_table, self.fused_table
        x = torch.cat([arm.transpose(0, 1), hand.transpose(0, 1)])  # [n, B, 7], node-major
        p = x[..., :3]
        a_s = stream_channels(p.unsqueeze(1) - st.gather(p), self.onehot)  # [n, K, B, 6]: p_i − p_j
        a_f = (p.unsqueeze(1) - ft.gather(p)) * self.keep_fused  # [n, K, B, 3]
        h = self.stream1(x.view(-1, NODE_DIM), st, self.stream1.edge_projection(a_s, st, w1), N_ARM_NODES, w1)
        h = self.stream2(h, st, self.stream2.edge_projection(a_s, st, w2), N_ARM_NODES, w2)
        h = self.fuse(h, ft, self.fuse.edge_projection(a_f, ft, w3), None, w3)  # [n·B, H]
        pooled = torch.matmul(self.pool, h.view(N_HUMAN_NODES, -1)).view(len(PARTS), -1, self.head.in_features)
        return self.head(pooled).transpose(0, 1).contiguous()


class _RobotDecoderBase(nn.Module):
    """What both decoders share: the robot graph, the squashing head."""

    def __init__(self, graph: RobotGraph, neutral: torch.Tensor, hidden: int, latent: int):
        super().__init__()
        self.n = graph.n
        self.register_buffer("x_static", graph.x)
        self.register_buffer("part", graph.part)
        self.register_buffer("lo", graph.limits[:, 0].clone())
        self.register_buffer("span", (graph.limits[:, 1] - graph.limits[:, 0]).clone())
        frac = ((neutral - self.lo) / self.span).clamp(0.02, 0.98)
        self.register_buffer("u0", torch.log(frac / (1 - frac)))
        self.inp = nn.Linear(ROBOT_NODE_DIM + latent, hidden)
        self.out = nn.Linear(hidden, 1)
        nn.init.normal_(self.out.weight, std=0.3 / math.sqrt(hidden))
        nn.init.zeros_(self.out.bias)

    def node_codes(self, z: torch.Tensor) -> torch.Tensor:
        """[B, N, Z] per-joint latent codes: each robot joint takes the code of its part from ``z`` [B, 4, Z].

        Latent optimisation moves these per-joint codes (initialised from the encoder's part codes), which
        gives it one code per joint to adjust instead of one per part.
        """
        return z[:, self.part]

    def _node_inputs(self, z: torch.Tensor, per_joint: bool) -> torch.Tensor:
        """[N, B, hidden] initial robot node states, node-major, from part codes [B, 4, Z] or joint codes
        [B, N, Z]."""
        zp = z.transpose(0, 1)
        if not per_joint:
            zp = zp.index_select(0, self.part)  # node_codes, node-major
        static = self.x_static.unsqueeze(1).expand(-1, zp.shape[1], -1)
        return self.inp(torch.cat([static, zp], dim=-1))

    def _squash(self, u: torch.Tensor) -> torch.Tensor:
        """Joint values [B, N] within the limits from the head's logits [B, N]."""
        return torch.addcmul(self.lo, self.span, torch.sigmoid(u + self.u0)).contiguous()


class SAGDecoder(_RobotDecoderBase, _DerivedWeights):
    """Mirrored dual-stream decoder: ``z`` [B, 4, Z] → joint values ``q`` [B, N] within the limits.

    Layer 1 runs on the fused robot graph, layers 2–3 on the arm-joint and hand-joint streams (separate
    weights, no edges between the streams). Edge features are the robot graph's static ``edge_attr``.
    """

    def __init__(self, graph: RobotGraph, neutral: torch.Tensor, hidden: int = 64, latent: int = 32):
        super().__init__(graph, neutral, hidden, latent)
        self.fuse = SAGLayer(hidden, hidden)
        self.stream1, self.stream2 = SAGLayer(hidden, hidden, 2), SAGLayer(hidden, hidden, 2)
        n_arm = int((graph.part < 2).sum())
        if not bool((graph.part[:n_arm] < 2).all()):
            raise ValueError("robot graph: arm joints must come before hand joints")
        self.n_arm = n_arm
        self.fused_table = NeighbourTable(graph.edges["fused"], graph.n)
        self.stream_table = NeighbourTable(torch.cat([graph.edges["arm"], graph.edges["hand"]], dim=1), graph.n)
        attrs = torch.cat([graph.edge_attr["arm"], graph.edge_attr["hand"]], dim=0)[:, None]  # [E, 1, 3]
        self.register_buffer("attr_fused", self.fused_table.slots(graph.edge_attr["fused"][:, None]),
                             persistent=False)  # [N, K, 1, 3]
        self.register_buffer("attr_stream", stream_channels(self.stream_table.slots(attrs),
                                                            stream_onehot(graph.n, n_arm)), persistent=False)

    def _derive(self):
        out = []
        for layer, table, attr in ((self.fuse, self.fused_table, self.attr_fused),
                                   (self.stream1, self.stream_table, self.attr_stream),
                                   (self.stream2, self.stream_table, self.attr_stream)):
            w = layer.weights()
            out.append((w, layer.edge_projection(attr, table, w)))  # static edge features
        return out

    def forward(self, z: torch.Tensor, per_joint: bool = False) -> torch.Tensor:
        """Joint values [B, N] [rad | m] within the limits, for part codes ``z`` [B, 4, Z] (or joint codes
        [B, N, Z] with ``per_joint``)."""
        (w1, e1), (w2, e2), (w3, e3) = self.derived()
        h = self._node_inputs(z, per_joint)  # [N, B, H]
        h = self.fuse(h.flatten(0, 1), self.fused_table, e1, None, w1)
        h = self.stream1(h, self.stream_table, e2, self.n_arm, w2)
        h = self.stream2(h, self.stream_table, e3, self.n_arm, w3)  # [N·B, H]
        return self._squash(self.out(h).view(self.n, -1).t())


# --------------------------------------------------------------------------------------------------
# NLO baseline (Zhang et al. 2022): plain GCN layers, one stream
# --------------------------------------------------------------------------------------------------
class GCNEncoder(nn.Module):
    """Plain three-layer GCN over the fused human graph (ReLU), mean-pooled per part into ``z`` [B, 4, Z]."""

    def __init__(self, hidden: int = 64, latent: int = 32):
        super().__init__()
        self.convs = nn.ModuleList([GCNConv(NODE_DIM, hidden), GCNConv(hidden, hidden), GCNConv(hidden, hidden)])
        self.head = nn.Linear(hidden, latent)
        self._fused = _Batcher(human_edges()["fused"], N_HUMAN_NODES)
        self.register_buffer("pool", _part_pool_matrix(), persistent=False)

    def forward(self, arm: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        """Latent codes [B, 4, Z] for arm [B, N_ARM_NODES, 7] and hand [B, N_HAND_NODES, 7] features."""
        B = arm.shape[0]
        h = torch.cat([arm, hand], dim=1).reshape(B * N_HUMAN_NODES, -1)
        ei = self._fused(B)
        for conv in self.convs:
            h = torch.relu(conv(h, ei))
        return self.head(torch.matmul(self.pool, h.reshape(B, N_HUMAN_NODES, -1)))


class GCNDecoder(_RobotDecoderBase):
    """Plain three-layer GCN over the robot graph: ``z`` [B, 4, Z] → ``q`` [B, N] within the limits."""

    def __init__(self, graph: RobotGraph, neutral: torch.Tensor, hidden: int = 64, latent: int = 32):
        super().__init__(graph, neutral, hidden, latent)
        self.convs = nn.ModuleList([GCNConv(hidden, hidden) for _ in range(3)])
        self._fused = _Batcher(graph.edges["fused"], graph.n)

    def forward(self, z: torch.Tensor, per_joint: bool = False) -> torch.Tensor:
        """Joint values [B, N] within the limits (part codes [B, 4, Z] or, ``per_joint``, [B, N, Z])."""
        B = z.shape[0]
        h = self._node_inputs(z, per_joint).transpose(0, 1).reshape(B * self.n, -1)
        ei = self._fused(B)
        for conv in self.convs:
            h = torch.relu(conv(h, ei))
        return self._squash(self.out(h).view(B, self.n))
