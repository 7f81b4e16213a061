"""Inference by latent optimisation: encode → optimise the latent code (Adam) → decode.

:class:`LatentRetargeter` is shared by SAG-GCN and the NLO baseline (they differ in architecture and
loss terms). Offline (:meth:`~LatentRetargeter.retarget`) optimises the latent codes of a whole clip at
once (in chunks of ``chunk`` frames), with the dynamics term across frames; streaming
(:meth:`~LatentRetargeter.step`) runs a few iterations per frame, warm-started from the previous frame's
optimised latent: ``z_init = E(x_t) + (z_{t−1} − E(x_{t−1}))``. The optimised latent is one code per robot
joint (:meth:`~dextele.retarget.model.SAGDecoder.node_codes`: the encoder's code of the joint's part, then
moved independently), which conditions the optimisation far better than one code per part (the encoder gives the motion, the previous
optimisation its correction), with the dynamics term against the previous frame.

Missing data: a part missing in a frame (NaN in the motion) is retargeted from what is present (its loss
terms are masked out; fingers only need the hand points, so a hand whose arm is missing still moves its
fingers) and its joints are held at the robot's neutral pose (``robot.neutral``, the descriptor's
``neutral:`` values, else 0 clipped into the limits).

Without a checkpoint (a robot never trained for), the encoder and decoder are randomly initialised (seed
0); the decoder starts at the neutral pose and latent optimisation alone moves the robot, with more
iterations (``untrained_iters``).
"""

from __future__ import annotations

import numpy as np
import torch

from dextele.errors import MotionError, RetargetError
from dextele.progress import advance
from dextele.retarget.base import Retargeter
from dextele.retarget.checkpoint import bundled_checkpoint, load_checkpoint
from dextele.retarget.graphs import human_graphs, robot_graph
from dextele.retarget.losses import LOSS_WEIGHTS, RetargetLoss, make_targets, weighted_total
from dextele.retarget.model import build_model

DEFAULTS = {
    "iters": 300,           # offline latent iterations
    "lr": 0.1,              # Adam step on the latent (offline)
    "patience": 20,         # early stop: iterations without a relative gain > tol
    "tol": 1e-4,
    "stream_iters": 1,      # latent iterations per streaming frame
    "stream_lr": 0.05,
    "stream_encoder_delta": True,  # warm start z_{t-1} + E(x_t) - E(x_{t-1}) (False: z_{t-1} alone, no encoder)
    "stream_decode_after": True,   # decode again after the Adam step (False: return the step's own q)
    "untrained_iters": 200,  # offline iterations when no checkpoint exists
    "chunk": 256,           # frames optimised together offline
    "collision": True,
    "rate_weight": 1.0,     # offline: weight of the joint-rate term (squared relative excess over max_velocity)
}


class LatentRetargeter(Retargeter):
    """Encoder–decoder retargeting with latent optimisation (subclasses fix the method).

    Args:
        robot: The robot.
        checkpoint: A checkpoint path; default the bundled one for this robot, else an untrained model.
        **options: Any key of :data:`DEFAULTS`.
    """

    method = ""

    def __init__(self, robot, checkpoint=None, **options):
        unknown = set(options) - set(DEFAULTS)
        if unknown:
            raise RetargetError(f"{self.method}: unknown option {sorted(unknown)[0]!r}; available: {', '.join(DEFAULTS)}")
        super().__init__(robot, checkpoint=checkpoint, **options)
        self.cfg = DEFAULTS | options
        self.kin = robot.kinematics()
        path = checkpoint if checkpoint is not None else bundled_checkpoint(robot.name, self.method)
        state = load_checkpoint(path, self.kin, self.method) if path is not None else None
        self.checkpoint_path = path
        self.trained = state is not None
        config = state["config"] if state else {"hidden": 64, "latent": 32}
        self.encoder, self.decoder, self.loss = build_networks(robot, self.method, config, self.cfg["collision"])
        if state:
            self.encoder.load_state_dict(state["encoder"])
            self.decoder.load_state_dict(state["decoder"])
        self.weights = LOSS_WEIGHTS[self.method]
        for p in (*self.encoder.parameters(), *self.decoder.parameters()):
            p.requires_grad_(False)
        self.encoder.eval()
        self.decoder.eval()
        self._kernels = None
        self.neutral = torch.as_tensor(robot.neutral, dtype=torch.float32)
        self.max_velocity = torch.as_tensor(robot.max_velocity, dtype=torch.float32)
        self.slices = robot.descriptor.joint_slices()
        self.reset()

    # ---- helpers ------------------------------------------------------------------------------------
    def _hold_missing(self, q: torch.Tensor, tg) -> torch.Tensor:
        """Joints of parts missing in a frame set to the neutral pose (q [B, N])."""
        q = q.clone()
        present = {"left_arm": tg.arm_valid[:, 0], "right_arm": tg.arm_valid[:, 1],
                   "left_hand": tg.finger_valid[:, 0], "right_hand": tg.finger_valid[:, 1]}
        for part, sl in self.slices.items():
            if sl.stop > sl.start:
                miss = ~present[part]
                q[miss, sl] = self.neutral[sl]
        return q

    def _finish(self, q: torch.Tensor) -> np.ndarray:
        lim = self.robot.limits
        return np.clip(q.detach().double().numpy(), lim[:, 0], lim[:, 1])

    def _loss(self, q, tg, prev=None, state=None):
        terms = self.loss.terms(q, tg, prev=prev, method=self.method, state=state)
        return weighted_total(terms, self.weights), terms

    # ---- offline -----------------------------------------------------------------------------------
    def retarget(self, motion) -> np.ndarray:
        """Retarget a whole clip (see the module docstring); returns q [T, N] within the limits."""
        if motion.T < 1:
            raise MotionError("retarget: motion has no frames; expected T >= 1")
        graphs, tg = human_graphs(motion), make_targets(motion, self.kin)
        iters = self.cfg["iters"] if self.trained else max(self.cfg["iters"], self.cfg["untrained_iters"])
        out, prev, prev_q = [], None, None
        for a in range(0, motion.T, self.cfg["chunk"]):
            b = min(a + self.cfg["chunk"], motion.T)
            g, t = graphs[a:b], tg[a:b]
            with torch.no_grad():
                z0 = self.decoder.node_codes(self.encoder(g.arm, g.hand))
            z = self.optimise(z0, t, iters, self.cfg["lr"], prev, rate=(motion.fps, prev_q))
            with torch.no_grad():
                q = self.decoder(z, per_joint=True)
                last = {k: v[-1:] for k, v in self.loss.robot_state(q[-1:]).items()}
            prev, prev_q = (last, t[-1:]), q[-1:]
            out.append(self._hold_missing(q, t))
            advance(b - a)
        return self._finish(torch.cat(out))

    def optimise(self, z0: torch.Tensor, tg, iters: int, lr: float, prev=None, rate=None) -> torch.Tensor:
        """Adam on the latent codes ``z0`` [B, N, Z] (per joint) or [B, 4, Z] (per part) for at most ``iters`` iterations (early stop after
        ``patience`` iterations without a relative gain above ``tol``); returns the best codes.

        ``rate = (fps, q_before)`` adds ``rate_weight`` × the joint-rate term (:meth:`rate_penalty`) over the
        B consecutive frames, ``q_before`` [1, N] (or None) being the frame before them."""
        z = z0.clone().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=lr)
        best, best_z, stall = float("inf"), z0.clone(), 0

        def objective(z):
            q = self.decoder(z, per_joint=True)
            loss, _ = self._loss(q, tg, prev)
            if rate is not None and self.cfg["rate_weight"] > 0:
                loss = loss + self.cfg["rate_weight"] * self.rate_penalty(q, *rate)
            return loss

        for _ in range(iters):
            loss = objective(z)
            value = float(loss.detach())
            if value < best * (1 - self.cfg["tol"]):
                best, best_z, stall = value, z.detach().clone(), 0
            else:
                stall += 1
                if stall >= self.cfg["patience"]:
                    break
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            final = float(objective(z))
        return z.detach() if final < best else best_z

    def rate_penalty(self, q: torch.Tensor, fps: float, q_before: torch.Tensor | None = None) -> torch.Tensor:
        """Joint-rate term of q [B, N] (consecutive frames; ``q_before`` [1, N] the frame before them, or None):
        ``Σ_joints max(0, |Δq| fps / v_max − 1)²`` averaged over the steps. Zero while every joint stays
        within its velocity limit, so the optimiser spends the limit instead of the motion limiter clipping
        it later. (An acceleration term of the same form stalled the optimiser on noisy input.)"""
        if q_before is not None:
            q = torch.cat([q_before, q])
        if len(q) < 2:
            return q.new_zeros(())
        ratio = (q[1:] - q[:-1]).abs() * (float(fps) / self.max_velocity)
        return (torch.relu(ratio - 1.0) ** 2).sum(-1).mean()

    # ---- streaming ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous frame (the next :meth:`step` starts from the encoder alone)."""
        self._z_prev = self._e_prev = self._prev = self._z = self._opt = None

    def _stream_kernels(self):
        """Encoder ``(arm, hand) -> z`` and per-joint decoder ``z -> q`` used at batch 1: the dense frozen
        kernels of :mod:`dextele.retarget.fast` for SAG-GCN (same outputs, a third of the ops), else the
        modules."""
        if self._kernels is None:
            if self.method == "sag-gcn":
                from dextele.retarget.fast import FrozenSAGDecoder, FrozenSAGEncoder

                self._kernels = (FrozenSAGEncoder(self.encoder), FrozenSAGDecoder(self.decoder))
            else:
                self._kernels = (self.encoder, lambda z: self.decoder(z, per_joint=True))
        return self._kernels

    def step(self, frame) -> np.ndarray:
        """Retarget one frame (a one-frame Motion), warm-started from the previous call; returns q [N]."""
        if frame.T != 1:
            raise MotionError(f"step: frame has {frame.T} frames; expected a one-frame Motion (motion.frame(t))")
        tg = make_targets(frame, self.kin)
        encode, decode = self._stream_kernels()
        e = None
        if self._z_prev is None or self.cfg["stream_encoder_delta"]:
            g = human_graphs(frame)
            with torch.no_grad():
                e = self.decoder.node_codes(encode(g.arm, g.hand))
        z0 = e if self._z_prev is None else (e + (self._z_prev - self._e_prev) if e is not None else self._z_prev)
        if self._z is None:  # one latent tensor and one Adam for the whole stream: its moments carry over
            self._z = z0.clone().requires_grad_(True)
            self._opt = torch.optim.Adam([self._z], lr=self.cfg["stream_lr"])
        z = self._z
        with torch.no_grad():
            z.copy_(z0)
        for i in range(self.cfg["stream_iters"]):
            q = decode(z)
            state = self.loss.robot_state(q)
            loss, _ = self._loss(q, tg, self._prev, state)
            self._opt.zero_grad(set_to_none=True)
            loss.backward()
            self._opt.step()
        if self.cfg["stream_decode_after"]:
            with torch.no_grad():
                q = decode(z)
                state = self.loss.robot_state(q)
        else:  # the last iteration's q (before its Adam step): no extra decode; the step carries to t + 1
            q, state = q.detach(), {k: v.detach() for k, v in state.items()}
        self._z_prev, self._e_prev = z.detach().clone(), e
        self._prev = ({"arm": state["arm"]}, tg)
        return self._finish(self._hold_missing(q, tg))[0]


def build_networks(robot, method: str, config: dict, collision: bool = True):
    """Encoder, decoder and loss module of ``method`` for ``robot`` (architecture from ``config``)."""
    kin = robot.kinematics()
    graph = robot_graph(kin)
    enc, dec = build_model(method, graph, torch.as_tensor(robot.neutral, dtype=torch.float32),
                           hidden=config["hidden"], latent=config["latent"])
    return enc, dec, RetargetLoss(kin, collision=collision)


class SAGGCNRetargeter(LatentRetargeter):
    """SAG-GCN: dual-stream spatial attention gated GCN with latent optimisation (the paper's method)."""

    name = method = "sag-gcn"


class NLORetargeter(LatentRetargeter):
    """NLO baseline (Zhang et al. 2022): plain GCN encoder–decoder with latent optimisation."""

    name = method = "nlo"

    def __init__(self, robot, checkpoint=None, **options):
        # the baseline as published: no joint-rate term in its latent optimisation
        super().__init__(robot, checkpoint=checkpoint, **({"rate_weight": 0.0} | options))
