"""Retargeting losses through the differentiable FK.

SAG-GCN (the paper's weights, :data:`SAG_WEIGHTS`)::

    L = 1000 L_ee + 100 L_ori + 1000 L_norm + 1000 L_d + 100 L_fin1 + 100 L_fin2 (+ 1000 L_col)

with, per valid side and frame (targets from :func:`dextele.motion.mapping.map_to_robot`, robot root frame):

* ``L_ee``   = ‖p_wrist − p̂_wrist‖² [m²], the end effector;
* ``L_ori``  = ‖R_hand − R̂_hand‖²_F (the sum over the nine entries, = 4 (1 − cos θ) for a rotation
  error θ), robot hand frame ``R_root_wrist @ R_wrist_hand`` vs the human hand frame. (Until 2026-12-12
  this was the mean over the entries, which divided the term's weight by 9 and let the arm-plane term win
  on 5–6-DOF arms; see docs/retargeting.md);
* ``L_norm`` = ‖n − n̂‖² with the arm-plane normal ``n = (e − s) × (w − e) / (‖e − s‖ ‖w − e‖)`` (its length
  is the sine of the elbow bend, so a straight arm, whose plane is undefined, weighs nothing);
* ``L_d``    = ‖(x_t − x_{t−1}) − (x̂_t − x̂_{t−1})‖² over the elbow and wrist, between consecutive frames
  (dynamics: the robot moves like the human; in streaming, against the previous frame);
* ``L_fin1`` = ‖u − û‖² with ``u`` the unit middle→tip direction of each finger in its hand frame
  (fingertip orientation);
* ``L_fin2`` = (θ − θ̂)² with ``θ`` the three-point angle base–middle–tip of each finger
  (:data:`dextele.motion.skeleton.FINGER_ANGLE_POINTS` on the human side, the descriptor's finger frames
  on the robot side);
* ``L_col``  = Σ relu(r_a + r_b + margin − d_ab)² over capsule pairs of the descriptor's colliding groups
  (arm/hand self-collision avoidance), **on by default** whenever the descriptor declares capsules.

Finger terms use the human hand points directly (they are invariant to the hand's placement and scale), so
a hand whose arm is missing is still retargeted. Joint limits are not a loss: the decoder squashes into them.

NLO (Zhang et al. 2022, :data:`NLO_WEIGHTS`): end-effector position divided by the arm chain length ×1000,
elbow→wrist vector ×100, hand rotation-matrix MSE ×100, finger tip−base vectors ×100, collision ×1000.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dextele.geometry import quat_to_matrix
from dextele.motion.skeleton import FINGER_ANGLE_POINTS, FINGERS, hand_frames
from dextele.robot.kinematics import PinocchioFK, TorchFK
from dextele.robot.schema import SIDES

SAG_WEIGHTS = {"ee": 1000.0, "ori": 100.0, "norm": 1000.0, "d": 1000.0, "fin1": 100.0, "fin2": 100.0,
               "col": 1000.0}
NLO_WEIGHTS = {"nlo_ee": 1000.0, "nlo_vec": 100.0, "nlo_rot": 100.0, "nlo_fin": 100.0, "col": 1000.0}
COLLISION_MARGIN = 0.01  # [m]
SMALL_BATCH = 2  # batches up to this size run the FK with Pinocchio (PinocchioFK), larger ones with TorchFK


@dataclass
class Targets:
    """Loss targets of T frames in the robot's root frame (float32 tensors, side axis = left, right).

    Attributes:
        arm: [T, 2, 3, 3] shoulder, elbow, wrist [m].
        arm_valid: [T, 2] bool.
        hand_rot: [T, 2, 3, 3] human hand frame ``R_root_hand``.
        hand_pos: [T, 2, 21, 3] hand points placed at the mapped wrist [m].
        hand_valid: [T, 2] bool, hand points and wrist present.
        finger_dir: [T, 2, F, 3] unit middle→tip direction per robot finger, in the human hand frame.
        finger_angle: [T, 2, F] three-point finger angles [rad].
        finger_valid: [T, 2] bool, hand points present (the arm may be missing).
    """

    arm: torch.Tensor
    arm_valid: torch.Tensor
    hand_rot: torch.Tensor
    hand_pos: torch.Tensor
    hand_valid: torch.Tensor
    finger_dir: torch.Tensor
    finger_angle: torch.Tensor
    finger_valid: torch.Tensor

    def __getitem__(self, idx) -> "Targets":
        return Targets(**{k: v[idx] for k, v in self.__dict__.items()})

    @property
    def T(self) -> int:
        """Number of frames."""
        return self.arm.shape[0]

    @staticmethod
    def cat(items: list["Targets"]) -> "Targets":
        """Frames of several target sets, concatenated."""
        return Targets(**{k: torch.cat([getattr(t, k) for t in items]) for k in items[0].__dict__})


def robot_fingers(robot) -> list[str]:
    """Fingers the robot's hands declare (in :data:`FINGERS` order; both hands must agree)."""
    d = robot.descriptor
    if not d.hands:
        return []
    return [f for f in FINGERS if all(f in d.hands[s].fingers for s in SIDES)]


def make_targets(motion, kin, human_lengths: dict | None = None, as_numpy: bool = False) -> Targets:
    """Loss targets of a motion for a robot (through :func:`dextele.motion.mapping.map_to_robot`).

    Args:
        motion: A :class:`dextele.motion.Motion`.
        kin: The robot's kinematics.
        human_lengths: Passed to ``map_to_robot`` (a stream's running lengths).
        as_numpy: Numpy arrays (float32 values, as float64, and bool) instead of tensors, for a consumer that
            works in numpy (the Gauss–Newton refiner, per streaming frame): the same numbers, no torch.

    Returns:
        The :class:`Targets` (NaN, and any infinite value, replaced by 0 where invalid).
    """
    from dextele.motion.mapping import map_to_robot

    mt = map_to_robot(motion, kin, human_lengths)
    fingers = robot_fingers(kin.robot)
    T = motion.T
    arm = np.stack([mt.arm_pos[s] for s in SIDES], axis=1)
    arm_valid = np.stack([mt.arm_valid[s] for s in SIDES], axis=1) & np.isfinite(arm).all(axis=(2, 3))
    quat = np.stack([mt.hand_quat[s] for s in SIDES], axis=1)
    quat_ok = np.isfinite(quat).all(-1)
    hand_rot = np.tile(np.eye(3), (T, 2, 1, 1))
    hand_rot[quat_ok] = quat_to_matrix(quat[quat_ok])
    hand_pos = np.stack([mt.hand_pos[s] for s in SIDES], axis=1)
    hand_valid = np.stack([mt.hand_valid[s] for s in SIDES], axis=1) & np.isfinite(hand_pos).all(axis=(2, 3))
    finger_dir = np.zeros((T * 2, len(fingers), 3))  # both sides at once: rows (frame, side)
    finger_angle = np.zeros((T * 2, len(fingers)))
    bmt = np.array([FINGER_ANGLE_POINTS[f] for f in fingers], dtype=int).reshape(-1, 3)  # [F, 3]
    pts = np.stack([motion.hand_pos(side) for side in SIDES], axis=1).reshape(T * 2, 21, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        R = hand_frames(pts)  # [2T, 3, 3] R_torso_hand
        ok = np.isfinite(pts).all(axis=(1, 2)) & np.isfinite(R).all(axis=(1, 2))
        if fingers:  # all fingers at once: base b, middle m, tip t points [2T, F, 3]
            b, m, t = pts[:, bmt[:, 0]], pts[:, bmt[:, 1]], pts[:, bmt[:, 2]]
            a, c = b - m, t - m
            na, nc = np.linalg.norm(a, axis=-1), np.linalg.norm(c, axis=-1)
            finger_dir = np.einsum("tji,tfj->tfi", R, c / nc[..., None])
            cos = (a * c).sum(-1) / (na * nc)
            finger_angle = np.arccos(np.clip(cos, -1.0, 1.0))
    ok &= np.isfinite(finger_dir).all(axis=(1, 2)) & np.isfinite(finger_angle).all(axis=1)
    finger_valid = ok.reshape(T, 2)
    finger_dir, finger_angle = finger_dir.reshape(T, 2, len(fingers), 3), finger_angle.reshape(T, 2, len(fingers))
    finite = lambda a: np.where(np.isfinite(a), a, 0.0)  # noqa: E731  (np.nan_to_num, 4x faster on one frame)
    if as_numpy:
        f = lambda a: finite(a).astype(np.float32).astype(float)  # noqa: E731
        b = lambda a: np.asarray(a, dtype=bool)  # noqa: E731
    else:
        f = lambda a: torch.as_tensor(finite(a), dtype=torch.float32)  # noqa: E731
        b = lambda a: torch.as_tensor(a, dtype=torch.bool)  # noqa: E731
    return Targets(f(arm), b(arm_valid), f(hand_rot), f(hand_pos), b(hand_valid), f(finger_dir),
                   f(finger_angle), b(finger_valid))


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` [...] over entries where ``mask`` (same leading shape) is true; 0 when none."""
    mask = mask.to(values.dtype)
    while mask.dim() < values.dim():
        mask = mask.unsqueeze(-1)
    mask = mask.expand_as(values)
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def _mean_weights(mask: torch.Tensor) -> torch.Tensor:
    """Weights [...] with ``(values * w).sum()`` = the mean of ``values`` where ``mask`` (0 when none)."""
    m = mask.to(torch.float32)
    return m / m.sum().clamp(min=1.0)


def segment_parameters(d1, d2, r, dot, unit_clip, at_least):
    """``(s, t)`` of the closest points ``p1 + s d1`` and ``p2 + t d2`` of two segments (``r = p1 − p2``):
    the clamped solution, written once for every backend that needs it (torch here, numpy and CasADi in
    :mod:`dextele.retarget.refine`), given that backend's ``dot(x, y)`` (over the last axis),
    ``unit_clip(x)`` (into [0, 1]) and ``at_least(x, eps)``."""
    a, e = at_least(dot(d1, d1), 1e-12), at_least(dot(d2, d2), 1e-12)
    b, c, f = dot(d1, d2), dot(d1, r), dot(d2, r)
    s = unit_clip((b * f - c * e) / at_least(a * e - b * b, 1e-12))
    t = unit_clip((b * s + f) / e)
    s = unit_clip((b * t - c) / a)
    return s, t


def segment_distance(p1, q1, p2, q2) -> torch.Tensor:
    """Closest distance [...] between segments ``p1``–``q1`` and ``p2``–``q2`` (points [..., 3])."""
    d1, d2 = q1 - p1, q2 - p2
    s, t = segment_parameters(d1, d2, p1 - p2, lambda x, y: (x * y).sum(-1), lambda x: x.clamp(0.0, 1.0),
                              lambda x, eps: x.clamp(min=eps))
    diff = (p1 + d1 * s[..., None]) - (p2 + d2 * t[..., None])
    return torch.sqrt((diff * diff).sum(-1) + 1e-12)


class RetargetLoss(nn.Module):
    """Robot FK of the frames the losses need, and the loss terms against :class:`Targets`.

    Args:
        kin: The robot's kinematics.
        collision: Include the capsule self-collision term (default on; it is zero without capsules).
    """

    def __init__(self, kin, collision: bool = True):
        super().__init__()
        robot = kin.robot
        d = robot.descriptor
        self.fingers = robot_fingers(robot)
        caps = robot.collision_capsules if collision else []  # each with its group
        frames = list(kin.frame_names) + [c.link for c in caps if c.link not in kin.frame_names]
        frames = list(dict.fromkeys(frames))
        self.fk = TorchFK(kin.model, kin.A, kin.b, frames).to(torch.float32)
        self.fk_small = PinocchioFK(kin, frames)  # same map, faster for a frame or two (streaming)
        ix = frames.index
        self.register_buffer("arm_idx", torch.tensor([[ix(getattr(d.arms[s].frames, p)) for p in
                                                       ("shoulder", "elbow", "wrist")] for s in SIDES]))
        self.register_buffer("R_wrist_hand", torch.tensor(np.stack([d.arms[s].R_wrist_hand for s in SIDES]),
                                                          dtype=torch.float32))
        if self.fingers:
            fi = [[[ix(getattr(d.hands[s].fingers[f], k)) for k in ("base", "middle", "tip")] for f in self.fingers]
                  for s in SIDES]
            self.register_buffer("finger_idx", torch.tensor(fi))  # [2, F, 3]
        groups = [c.group for c in caps]
        pairs = [(i, j) for i in range(len(caps)) for j in range(i + 1, len(caps))
                 if (groups[i], groups[j]) in d.collision.pairs or (groups[j], groups[i]) in d.collision.pairs]
        self.has_collision = bool(pairs)
        if pairs:
            self.register_buffer("cap_frame", torch.tensor([ix(c.link) for c in caps]))
            self.register_buffer("cap_a", torch.tensor([c.a for c in caps], dtype=torch.float32))
            self.register_buffer("cap_b", torch.tensor([c.b for c in caps], dtype=torch.float32))
            self.register_buffer("cap_r", torch.tensor([c.radius for c in caps], dtype=torch.float32))
            self.register_buffer("pairs", torch.tensor(pairs))

    # ---- robot-side quantities ---------------------------------------------------------------------
    def robot_state(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """FK-derived quantities of configurations ``q`` [B, N].

        Returns:
            ``arm`` [B, 2, 3, 3], ``hand_rot`` [B, 2, 3, 3], and with hands ``finger`` [B, 2, F, 3, 3]
            (base, middle, tip positions), plus ``pos``/``rot`` of all FK frames.
        """
        pos, rot = self.fk(q) if q.shape[0] > SMALL_BATCH else self.fk_small(q)  # fk_small skips Jacobians without grad
        out = {"pos": pos, "rot": rot, "arm": pos[:, self.arm_idx]}
        out["hand_rot"] = rot[:, self.arm_idx[:, 2]] @ self.R_wrist_hand
        if self.fingers:
            out["finger"] = pos[:, self.finger_idx]
        return out

    def collision(self, st: dict[str, torch.Tensor]) -> torch.Tensor:
        """[B] capsule penetration penalty Σ relu(r_a + r_b + margin − d)² [m²]."""
        if not self.has_collision:
            return st["pos"].new_zeros(st["pos"].shape[0])
        def penalty(pairs):
            p, R = st["pos"][:, self.cap_frame], st["rot"][:, self.cap_frame]
            a = p + (R @ self.cap_a[:, :, None])[..., 0]
            b = p + (R @ self.cap_b[:, :, None])[..., 0]
            i, j = pairs[:, 0], pairs[:, 1]
            dist = segment_distance(a[:, i], b[:, i], a[:, j], b[:, j])
            pen = torch.relu(self.cap_r[i] + self.cap_r[j] + COLLISION_MARGIN - dist)
            return (pen * pen).sum(-1)

        if not torch.is_grad_enabled() or not st["pos"].requires_grad:
            return penalty(self.pairs)
        # Pairs apart by more than their radii + margin in every frame contribute 0 and no gradient: find
        # the others without building a graph, then differentiate those only (same value and gradient).
        with torch.no_grad():
            p, R = st["pos"][:, self.cap_frame], st["rot"][:, self.cap_frame]
            a = p + (R @ self.cap_a[:, :, None])[..., 0]
            b = p + (R @ self.cap_b[:, :, None])[..., 0]
            i, j = self.pairs[:, 0], self.pairs[:, 1]
            dist = segment_distance(a[:, i], b[:, i], a[:, j], b[:, j])
            active = ((self.cap_r[i] + self.cap_r[j] + COLLISION_MARGIN - dist) > 0).any(0)
        if not bool(active.any()):
            return st["pos"].new_zeros(st["pos"].shape[0])
        return penalty(self.pairs[active])

    # ---- the terms ------------------------------------------------------------------------------
    def terms(self, q: torch.Tensor, tg: Targets, seq: tuple[int, int] | None = None,
              prev: tuple[dict, Targets] | None = None, state: dict[str, torch.Tensor] | None = None
              ) -> dict[str, torch.Tensor]:
        """SAG-GCN loss terms of ``q`` [B, N] against targets of the same B frames.

        Args:
            q: Joint values [B, N].
            tg: Targets of the B frames.
            seq: ``(S, W)`` when the B = S·W frames are S windows of W consecutive frames (dynamics term
                within each window); None: the B frames are consecutive frames of one clip.
            prev: Robot state and targets of the frame before the first one (streaming dynamics term).
            state: ``robot_state(q)`` when the caller already has it (it is computed otherwise).

        Returns:
            ``{name: scalar}`` unweighted terms: those of the module docstring, and ``shoulder``
            (‖p_shoulder − p̂_shoulder‖², zero weight in the paper's loss).
        """
        st = self.robot_state(q) if state is None else state
        arm, av = st["arm"], tg.arm_valid
        wa = _mean_weights(av)  # [B, 2]: masked means as weighted sums (fewer ops than _masked_mean)
        out = {"ee": (((arm[:, :, 2] - tg.arm[:, :, 2]) ** 2).sum(-1) * wa).sum(),
               "shoulder": (((arm[:, :, 0] - tg.arm[:, :, 0]) ** 2).sum(-1) * wa).sum()}
        out["ori"] = (((st["hand_rot"] - tg.hand_rot) ** 2).sum((-1, -2)) * wa).sum()
        out["norm"] = (((_plane_normal(arm) - _plane_normal(tg.arm)) ** 2).sum(-1) * wa).sum()
        out["d"] = self._dynamics(arm, tg, seq, prev)
        if self.fingers:
            fp = st["finger"]  # [B, 2, F, 3, 3]
            v = fp[..., 2, :] - fp[..., 1, :]
            u = v / v.norm(dim=-1, keepdim=True).clamp(min=1e-9)
            u_hand = u @ st["hand_rot"]  # R^T u per finger: the direction in the hand frame
            wf = _mean_weights(tg.finger_valid)
            out["fin1"] = (((u_hand - tg.finger_dir) ** 2).sum(-1).mean(-1) * wf).sum()
            ang = _three_point_angle(fp[..., 0, :], fp[..., 1, :], fp[..., 2, :])
            out["fin2"] = (((ang - tg.finger_angle) ** 2).mean(-1) * wf).sum()
        out["col"] = self.collision(st).mean()
        return out

    def _dynamics(self, arm, tg: Targets, seq, prev) -> torch.Tensor:
        x, xh, ok = arm[:, :, 1:], tg.arm[:, :, 1:], tg.arm_valid
        if prev is not None:
            pst, ptg = prev
            x = torch.cat([pst["arm"][:, :, 1:], x])
            xh = torch.cat([ptg.arm[:, :, 1:], xh])
            ok = torch.cat([ptg.arm_valid, ok])
        if seq is not None:
            S, W = seq
            x, xh, ok = (a.reshape(S, W, *a.shape[1:]) for a in (x, xh, ok))
            dv = (x[:, 1:] - x[:, :-1]) - (xh[:, 1:] - xh[:, :-1])
            both = ok[:, 1:] & ok[:, :-1]
        else:
            if x.shape[0] < 2:
                return x.new_zeros(())
            dv = (x[1:] - x[:-1]) - (xh[1:] - xh[:-1])
            both = ok[1:] & ok[:-1]
        return _masked_mean((dv ** 2).sum(-1).mean(-1), both)

    def nlo_terms(self, q: torch.Tensor, tg: Targets, seq=None, prev=None,
                  state: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """NLO baseline terms of ``q`` [B, N] (``seq`` and ``prev`` are accepted and unused: NLO has no
        dynamics term)."""
        st = self.robot_state(q) if state is None else state
        arm, av = st["arm"], tg.arm_valid
        length = (tg.arm[:, :, 1] - tg.arm[:, :, 0]).norm(dim=-1) + (tg.arm[:, :, 2] - tg.arm[:, :, 1]).norm(dim=-1)
        err = (arm[:, :, 2] - tg.arm[:, :, 2]) / length.clamp(min=1e-3)[..., None]
        out = {"nlo_ee": _masked_mean((err ** 2).sum(-1), av)}
        vec = (arm[:, :, 2] - arm[:, :, 1]) - (tg.arm[:, :, 2] - tg.arm[:, :, 1])
        out["nlo_vec"] = _masked_mean((vec ** 2).sum(-1), av)
        out["nlo_rot"] = _masked_mean(((st["hand_rot"] - tg.hand_rot) ** 2).mean((-1, -2)), av)
        if self.fingers:
            fp = st["finger"]
            from dextele.motion.skeleton import FINGER_ANGLE_POINTS as P

            base = torch.tensor([P[f][0] for f in self.fingers])
            tip = torch.tensor([P[f][2] for f in self.fingers])
            human = tg.hand_pos[:, :, tip] - tg.hand_pos[:, :, base]  # [B, 2, F, 3]
            robot_v = fp[..., 2, :] - fp[..., 0, :]
            out["nlo_fin"] = _masked_mean(((robot_v - human) ** 2).sum(-1).mean(-1), tg.hand_valid)
        out["col"] = self.collision(st).mean()
        return out


def weighted_total(terms: dict[str, torch.Tensor], weights: dict[str, float]) -> torch.Tensor:
    """Σ weight · term over the terms present."""
    return sum(weights[k] * v for k, v in terms.items() if k in weights)


def _plane_normal(arm: torch.Tensor) -> torch.Tensor:
    """[..., 3] arm-plane normals ``(e − s) × (w − e) / (‖e − s‖ ‖w − e‖)`` of arms [..., 3, 3]."""
    a, b = arm[..., 1, :] - arm[..., 0, :], arm[..., 2, :] - arm[..., 1, :]
    return torch.cross(a, b, dim=-1) / (a.norm(dim=-1, keepdim=True) * b.norm(dim=-1, keepdim=True)).clamp(min=1e-9)


def _three_point_angle(a, b, c) -> torch.Tensor:
    """Angle [rad] at ``b`` between ``a − b`` and ``c − b`` (points [..., 3])."""
    u, v = a - b, c - b
    cos = (u * v).sum(-1) / (u.norm(dim=-1) * v.norm(dim=-1)).clamp(min=1e-9)
    return torch.acos(cos.clamp(-1 + 1e-6, 1 - 1e-6))
