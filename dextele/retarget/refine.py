"""Gauss–Newton refinement of the decoded pose: the SAG-GCN loss minimised in joint coordinates.

SAG-GCN v2 inference is amortised: the encoder–decoder maps a frame to a pose in one pass, and a few damped
Gauss–Newton (Levenberg–Marquardt) steps then minimise the loss the network was trained on
(:mod:`dextele.retarget.losses`), starting from that pose. The v1 inference (hundreds of Adam steps on the
latent code per clip, one per streaming frame) reached a similar optimum at ~7 frames/s offline and a much
worse one in streaming; a Gauss–Newton step uses the least-squares structure of every term, so a few steps
suffice (docs/retargeting.md has the measurements).

Per frame the cost is ``Σ_k w_k ‖r_k(q)‖² + Σ_j μ_j (q_j − q_dec,j)²``: the loss terms as residuals ``r_k``
with the method's weights, per valid side, and a prior ``μ`` towards the decoded pose ``q_dec`` (one weight,
or one per joint). The prior keeps the network's answer where the loss does not decide: on a redundant arm
(7-DOF YuMi) it picks, among poses of equal loss, the one next to the network's. Residuals (a missing arm or
hand drops its terms; the finger terms need the hand points only):

* ``ee``: ``p_wrist − p̂_wrist``; ``ori``: the nine entries of ``R_hand − R̂_hand``, × a per-arm scale
  that is a parameter of the frame (:meth:`GaussNewtonRefiner.scale_orientation`; 1 by default);
* ``norm``: the arm-plane normal ``n(s, e, w) − n̂``; ``shoulder``: ``p_shoulder − p̂_shoulder``; ``elbow_pos``:
  ``p_elbow − p̂_elbow`` (the metric's third point; not a training-loss term); ``elbow``: the upper-arm
  direction ``(e − s)/‖e − s‖`` against the human's (zero weight unless given);
* ``d``: ``(x_t − x_{t−1}) − (x̂_t − x̂_{t−1})`` for the elbow and the wrist against the previous frame
  (weight halved: the loss averages the two points);
* ``fin1``: middle→tip unit direction in the hand frame; ``fin2``: the base–middle–tip angle (weights
  divided by the number of fingers, as the loss averages them);
* ``col``: ``max(0, r_a + r_b + margin − d_ab)`` per capsule pair of the descriptor's colliding groups.

The residuals, the robot's forward kinematics (from the Pinocchio model: joint placements, axes, the mimic
map) and the normal equations ``JᵀJ``, ``Jᵀr`` are one CasADi expression graph, differentiated exactly by
CasADi and evaluated by its virtual machine (no Python per operation): ~0.15 ms per frame and step on one
core, and ~4x less once the same graph, generated as C, has been compiled in the background
(:mod:`dextele.retarget.codegen`; cached per machine). The finger terms are written in the wrist's joint
frame, so they do not depend on the arm joints even in the graph's structure, and the graph's common
subexpressions are merged. The collision hinge is the exception: its value and gradient vanish for pairs
apart by more than their radii + margin, so the graph only gives each pair's penetration and closest
points' parameters, and the pairs that touch are differentiated with the capsule end points' Jacobians, a
second function of the same library evaluated only for those frames (the closest points' sliding along
the segments is second order).

Each step solves ``(JᵀJ + (μ + λ) I) δ = −(Jᵀr + μ (q − q_dec))`` over the joints not held at a limit (a
joint at a limit that the gradient pushes outward is held), clips into the limits and keeps the step only
where the cost fell (``λ`` shrinks there and grows elsewhere).
"""

from __future__ import annotations

import numpy as np

from dextele.retarget.codegen import BackgroundCompiler
from dextele.retarget.losses import COLLISION_MARGIN, segment_parameters

TERMS = ("ee", "ori", "norm", "elbow", "elbow_pos", "shoulder", "d", "fin1", "fin2", "col")


def _casadi():
    import casadi

    return casadi


def _per_joint(prior, shape: tuple) -> np.ndarray:
    """A prior weight given as a number, per row [B] or per row and joint [B, N], as [B, N]."""
    mu = np.asarray(prior, dtype=float)
    return np.broadcast_to(mu[:, None] if mu.ndim == 1 else mu, shape)


def _rodrigues(ca, axis: np.ndarray, theta):
    """SX rotation about a unit ``axis`` by ``theta``."""
    K = ca.SX(np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]))
    return ca.SX.eye(3) + ca.sin(theta) * K + (1 - ca.cos(theta)) * ca.mtimes(K, K)


def _fk(ca, kin, q, frames: list[str], base: int = 0, tree=None):
    """SX positions and rotations of ``frames`` for actuated joints ``q``: the map of
    :class:`~dextele.robot.kinematics.TorchFK` (its joint axes, placements and mimic map) written in CasADi.

    With ``base`` (a joint of the model), in that joint's frame, through the joints below it only, for
    frames below it (None for the others): expressions free of the joints above ``base``. ``tree``:
    :func:`_tree` of ``frames`` when the caller has it."""
    tf = _tree(kin, frames) if tree is None else tree
    axes, prismatic = tf.axes.numpy(), tf.prismatic.numpy()
    R_place, p_place = tf.R_place.numpy(), tf.p_place.numpy()
    theta = ca.mtimes(ca.DM(tf.A.numpy()), q) + ca.DM(tf.b.numpy())
    R, p = {base: ca.SX.eye(3)}, {base: ca.SX.zeros(3)}
    for j in range(1, len(tf.parents)):
        par, i = tf.parents[j], j - 1
        if par not in R or j == base:
            continue  # not below base (joints come after their parents)
        R_loc, p_loc = ca.DM(R_place[i]), ca.DM(p_place[i])
        if prismatic[i]:
            p_loc = p_loc + ca.mtimes(ca.DM(R_place[i]), ca.DM(axes[i]) * theta[i])
        else:
            R_loc = ca.mtimes(R_loc, _rodrigues(ca, axes[i], theta[i]))
        R[j] = ca.mtimes(R[par], R_loc)
        p[j] = p[par] + ca.mtimes(R[par], p_loc)
    f_R, f_p = tf.f_R.numpy(), tf.f_p.numpy()
    pos = [p[j] + ca.mtimes(R[j], ca.DM(f_p[k])) if j in R else None for k, j in enumerate(tf.frame_joints)]
    rot = [ca.mtimes(R[j], ca.DM(f_R[k])) if j in R else None for k, j in enumerate(tf.frame_joints)]
    return pos, rot


def _tree(kin, frames: list[str]):
    """The :class:`~dextele.robot.kinematics.TorchFK` of ``frames`` (float64 buffers): the joint tree
    :func:`_fk` writes out."""
    from dextele.robot.kinematics import TorchFK

    return TorchFK(kin.model, kin.A, kin.b, frames)


def _bind(f, inputs: list, out: np.ndarray):
    """``(run, buffer)``: CasADi function ``f`` bound to numpy arrays, its inputs ``inputs`` and its output
    ``out`` (fill them, call ``run()``, read ``out``; no CasADi matrices in between). Keep ``buffer``: it keeps
    the bindings alive."""
    buffer, run = f.buffer()
    for i, x in enumerate(inputs):
        buffer.set_arg(i, x)
    buffer.set_res(0, out.reshape(-1))
    return run, buffer


def _norm(ca, v):
    return ca.sqrt(ca.sumsqr(v) + 1e-18)


def _plane_normal(ca, s, e, w):
    a, b = e - s, w - e
    return ca.cross(a, b) / ca.fmax(_norm(ca, a) * _norm(ca, b), 1e-9)


def _segment_distance(ca, p1, q1, p2, q2):
    """SX distance of two segments (3-vectors) and the closest points' parameters ``s``, ``t``
    (:func:`~dextele.retarget.losses.segment_parameters` in CasADi)."""
    d1, d2 = q1 - p1, q2 - p2
    s, t = segment_parameters(d1, d2, p1 - p2, ca.dot, lambda x: ca.fmin(ca.fmax(x, 0.0), 1.0), ca.fmax)
    return ca.sqrt(ca.sumsqr((p1 + d1 * s) - (p2 + d2 * t)) + 1e-12), s, t


def segment_closest(p1, q1, p2, q2):
    """Closest points ``c1 = p1 + s (q1 − p1)`` and ``c2 = p2 + t (q2 − p2)`` of two segments (points
    [..., 3]), their distance, ``s`` and ``t`` (:func:`~dextele.retarget.losses.segment_parameters` in numpy)."""
    d1, d2 = q1 - p1, q2 - p2
    s, t = segment_parameters(d1, d2, p1 - p2, lambda x, y: (x * y).sum(-1), lambda x: np.clip(x, 0.0, 1.0),
                              np.maximum)
    c1, c2 = p1 + d1 * s[..., None], p2 + d2 * t[..., None]
    return c1, c2, np.sqrt(((c1 - c2) ** 2).sum(-1) + 1e-12), s, t


class GaussNewtonRefiner:
    """Damped Gauss–Newton on the SAG-GCN loss terms from a starting pose (see the module docstring).

    Args:
        loss: The method's :class:`~dextele.retarget.losses.RetargetLoss` (frames, indices, capsules).
        kin: The robot's kinematics.
        weights: Loss-term weights (keys of :data:`TERMS`; a missing key: 0).
        prior: ``μ``, the pull towards the decoded pose [1/rad²].
        damping: Initial ``λ``.
        max_step: Largest change of a joint in one step [rad | m].
    """

    def __init__(self, loss, kin, weights: dict, prior: float = 0.1, damping: float = 1e-3, max_step: float = 0.5):
        self.n = kin.n
        lim = kin.robot.limits
        self.lo, self.hi = lim[:, 0].astype(float), lim[:, 1].astype(float)
        self.w = {k: float(weights.get(k, 0.0)) for k in TERMS}
        self.prior, self.damping, self.max_step = float(prior), float(damping), float(max_step)
        self.last_iters = 0  # steps the last :meth:`refine` took
        self.n_fingers = len(loss.fingers)
        self._build(loss, kin)
        self._mapped: dict[int, object] = {}

    # ---- the expression graph --------------------------------------------------------------------
    def _build(self, loss, kin) -> None:
        ca = _casadi()
        F = self.n_fingers
        frames = list(loss.fk_small.frame_names)
        q = ca.SX.sym("q", self.n)
        # parameters of one frame, in the order of :meth:`pack`; the previous frame's entries come last
        sizes = {"arm": 18, "arm_valid": 2, "hand_rot": 18, "finger_dir": 6 * F, "finger_angle": 2 * F,
                 "finger_valid": 2, "ori_scale": 2, "prev_arm": 12, "prev_hat": 12, "prev_valid": 2}
        ends = np.cumsum(list(sizes.values()))
        self._layout = {name: slice(int(e) - size, int(e)) for (name, size), e in zip(sizes.items(), ends)}
        self.prev_slice = slice(self._layout["prev_arm"].start, int(ends[-1]))  # the previous frame's entries
        par = ca.SX.sym("p", int(ends[-1]))
        P = {name: par[sl] for name, sl in self._layout.items()}
        tree = _tree(kin, frames)
        pos, rot = _fk(ca, kin, q, frames, tree=tree)
        ai = loss.arm_idx.tolist()
        R_wh = loss.R_wrist_hand.double().numpy()
        # The finger terms are the same in any frame fixed to the hand. Written in the wrist's joint frame,
        # through the hand's own joints, they do not depend on the arm's joints: the graph then has no arm
        # columns for them (whose entries are zero in value but not in CasADi's structure), and its JᵀJ no
        # arm-hand blocks. That took yumi's graph from 65.8k to 46.8k operations.
        local = {}
        for s in range(2):
            wrist = tree.frame_joints[ai[s][2]]
            p_loc, _ = _fk(ca, kin, q, frames, base=wrist, tree=tree)
            if F and all(p_loc[i] is not None for i in loss.finger_idx[s].reshape(-1).tolist()):
                # the hand frame in that joint frame: the wrist frame's placement, then R_wrist_hand
                R_h_loc = ca.DM(tree.f_R.numpy()[ai[s][2]] @ R_wh[s])
                local[s] = (p_loc, R_h_loc)
        sq = {t: float(np.sqrt(self.w[t])) for t in TERMS}
        if not any(sq[t] for t in TERMS if t != "col"):
            raise ValueError("GaussNewtonRefiner: every loss-term weight is 0; expected a weight for ee, ori, ...")
        res, arm_out = [], []
        for s in range(2):
            sh, el, wr = (pos[i] for i in ai[s])
            arm_out += [sh, el, wr]
            tgt = [P["arm"][s * 9 + 3 * i:s * 9 + 3 * i + 3] for i in range(3)]
            av = P["arm_valid"][s]
            R_h = ca.mtimes(rot[ai[s][2]], ca.DM(R_wh[s]))
            if sq["ee"]:
                res.append(sq["ee"] * av * (wr - tgt[2]))
            if sq["ori"]:
                Rt = ca.reshape(P["hand_rot"][s * 9:(s + 1) * 9], 3, 3).T  # row-major target
                res.append(sq["ori"] * av * P["ori_scale"][s] * ca.reshape(R_h - Rt, 9, 1))
            if sq["norm"]:
                res.append(sq["norm"] * av * (_plane_normal(ca, sh, el, wr) - _plane_normal(ca, *tgt)))
            if sq["shoulder"]:
                res.append(sq["shoulder"] * av * (sh - tgt[0]))
            if sq["elbow_pos"]:
                res.append(sq["elbow_pos"] * av * (el - tgt[1]))
            if sq["elbow"]:
                u, uh = el - sh, tgt[1] - tgt[0]
                res.append(sq["elbow"] * av * (u / _norm(ca, u) - uh / _norm(ca, uh)))
            if sq["d"]:
                pv = av * P["prev_valid"][s] * np.sqrt(0.5) * sq["d"]
                for i, x in ((0, el), (1, wr)):
                    x_prev = P["prev_arm"][s * 6 + 3 * i:s * 6 + 3 * i + 3]
                    h_prev = P["prev_hat"][s * 6 + 3 * i:s * 6 + 3 * i + 3]
                    res.append(pv * ((x - x_prev) - (tgt[i + 1] - h_prev)))
            if F and (sq["fin1"] or sq["fin2"]):
                fv = P["finger_valid"][s]
                fpos, R_h = local.get(s, (pos, R_h))
                for f in range(F):
                    b, m, t = (fpos[i] for i in loss.finger_idx[s, f].tolist())
                    if sq["fin1"]:
                        u = (t - m) / _norm(ca, t - m)
                        target = P["finger_dir"][(s * F + f) * 3:(s * F + f) * 3 + 3]
                        res.append(sq["fin1"] / np.sqrt(F) * fv * (ca.mtimes(R_h.T, u) - target))
                    if sq["fin2"]:
                        u, v = b - m, t - m
                        cos = ca.dot(u, v) / ca.fmax(_norm(ca, u) * _norm(ca, v), 1e-9)
                        ang = ca.acos(ca.fmin(ca.fmax(cos, -1 + 1e-6), 1 - 1e-6))
                        res.append(sq["fin2"] / np.sqrt(F) * fv * (ang - P["finger_angle"][s * F + f]))
        caps, pens = [], []
        self.has_collision = bool(sq["col"] and loss.has_collision)
        if self.has_collision:  # capsule end points out; the hinge is added per active pair (_collision)
            for f, a, b in zip(loss.cap_frame.tolist(), loss.cap_a.double().numpy(), loss.cap_b.double().numpy()):
                caps += [pos[f] + ca.mtimes(rot[f], ca.DM(a)), pos[f] + ca.mtimes(rot[f], ca.DM(b))]
            # the end points' Jacobians, a second function of the same library, evaluated only for the
            # frames with a touching pair: their nonzeros, scattered into [C, 2, 3, N] by _cap_jacobians
            # (the closest point's Jacobian is its end points' interpolated: the point is fixed to the link)
            Jc = ca.jacobian(ca.vertcat(*caps), q)
            rows, cols = Jc.sparsity().get_triplet()
            self._cap_nz = np.asarray(rows, dtype=np.intp) * self.n + np.asarray(cols, dtype=np.intp)
            nz = ca.vertcat(*Jc.nonzeros()) if Jc.nnz() else ca.SX.zeros(1)
            self._cap_f = ca.Function("capsule_jacobians", [q], [ca.densify(ca.cse(nz) if hasattr(ca, "cse") else nz)])
            self._pairs = loss.pairs.numpy()
            self._radius = loss.cap_r.double().numpy()
            # every pair's penetration r_a + r_b + margin − d_ab out, then its closest points' parameters s
            # and t (values only: no derivatives in the graph)
            params = []
            for a, b in self._pairs.tolist():
                dist, s_ab, t_ab = _segment_distance(ca, caps[2 * a], caps[2 * a + 1], caps[2 * b], caps[2 * b + 1])
                pens.append(self._radius[a] + self._radius[b] + COLLISION_MARGIN - dist)
                params += [s_ab, t_ab]
            pens += params
        r = ca.vertcat(*res)
        J = ca.jacobian(r, q)
        # one output column (one conversion per call): JᵀJ (column-major), Jᵀr, cost, arm and capsule points
        out = ca.vertcat(ca.reshape(ca.mtimes(J.T, J), -1, 1), ca.mtimes(J.T, r), ca.sumsqr(r), *arm_out, *caps,
                         *pens)
        # Common subexpressions merged (the same operations on the same inputs, so the same numbers): on yumi
        # 46.6k -> 40.8k operations, and the compiled kernel a third faster (the C compiler does not find
        # them itself); 0.2 s more to build.
        out = ca.cse(out) if hasattr(ca, "cse") else out
        self._f = ca.Function("gauss_newton", [q, par], [ca.densify(out)])  # dense: evaluated into a buffer
        # native code swapped in when ready (codegen.py); the capsule Jacobians in the same library
        self.compiler = BackgroundCompiler(self._f, more=(self._cap_f,) if self.has_collision else ())

    def _collision(self, q: np.ndarray, ends: np.ndarray, pen: np.ndarray):
        """Normal equations and cost [B] of the capsule hinge from the graph's end points ``ends``
        [B, C, 2, 3] and its pair outputs ``pen`` [B, 3 · pairs] (penetrations, then each pair's closest
        points' parameters s, t). Only pairs closer than their radii + margin count (value and gradient are
        zero for the others; most frames have none), so only they are differentiated, through the capsule
        end points' Jacobians (:meth:`_cap_jacobians`), all touching pairs of all frames at once."""
        B, n_pairs = q.shape[0], len(self._pairs)
        H, g, cost = np.zeros((B, self.n, self.n)), np.zeros((B, self.n)), np.zeros(B)
        rows, act = np.nonzero(pen[:, :n_pairs] > 0)
        if not len(rows):
            return H, g, cost
        # np.nonzero lists rows in order: each frame's touching pairs are one run of them
        first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        frames, bounds = rows[first], np.r_[first, len(rows)]
        row_of = np.repeat(np.arange(len(frames)), np.diff(bounds))
        J = np.stack([self._cap_jacobians(q[b]) for b in frames])  # [F, C, 2, 3, N]
        ia, ja = self._pairs[act, 0], self._pairs[act, 1]
        st = pen[:, n_pairs:].reshape(B, n_pairs, 2)[rows, act]  # [A, 2]
        s, t = st[:, 0, None], st[:, 1, None]
        a0, a1, b0, b1 = ends[rows, ia, 0], ends[rows, ia, 1], ends[rows, ja, 0], ends[rows, ja, 1]  # [A, 3]
        c1, c2 = a0 + s * (a1 - a0), b0 + t * (b1 - b0)  # the closest points
        nrm = (c1 - c2) / np.sqrt(((c1 - c2) ** 2).sum(-1) + 1e-12)[:, None]  # [A, 3], from pair j towards i
        s, t = s[:, :, None], t[:, :, None]
        # the closest points' Jacobians [A, 3, N]: their end points' interpolated (fixed to the links)
        dc1 = (1.0 - s) * J[row_of, ia, 0] + s * J[row_of, ia, 1]
        dc2 = (1.0 - t) * J[row_of, ja, 0] + t * J[row_of, ja, 1]
        Jr = -(nrm[:, :, None] * (dc1 - dc2)).sum(1)  # [A, N]: d pen / d q
        r, w = pen[rows, act], self.w["col"]
        for u, b in enumerate(frames):  # (np.add.at is slower than these few products)
            Ju, ru = Jr[bounds[u]:bounds[u + 1]], r[bounds[u]:bounds[u + 1]]
            H[b], g[b], cost[b] = w * (Ju.T @ Ju), w * (Ju.T @ ru), w * (ru @ ru)
        return H, g, cost

    def _cap_jacobians(self, q: np.ndarray) -> np.ndarray:
        """[C, 2, 3, N] the Jacobians of every capsule's end points at one pose ``q`` [N] (the compiled
        function once the background compile is done, the virtual machine's until then)."""
        others = self.compiler.others
        compiled = others[0] if others and self.compiler.function is not None else None
        key = ("capsules", compiled is not None)
        if key not in self._mapped:
            f = self._cap_f if compiled is None else compiled
            q_in, out = np.zeros(self.n), np.zeros(f.size1_out(0))
            run, buffer = _bind(f, [q_in], out)
            self._mapped[key] = (run, q_in, out, buffer)
        run, q_in, out, _ = self._mapped[key]
        q_in[:] = q
        run()
        J = np.zeros(len(self._radius) * 6 * self.n)
        J[self._cap_nz] = out[:len(self._cap_nz)]
        return J.reshape(len(self._radius), 2, 3, self.n)

    def _function(self, B: int):
        """The normal-equation function over B frames (CasADi map, cached per B) bound to numpy buffers:
        ``(run, q [B * N], params [B * P], out [B, M])`` — fill the inputs frame after frame, ``run()``, read
        ``out`` (no CasADi matrices in between). The compiled function once the background compile is done,
        the virtual machine's until then."""
        compiled = self.compiler.function
        key = (compiled is not None, B)
        if key not in self._mapped:
            if len(self._mapped) > 8:
                self._mapped.pop(next(iter(self._mapped)))
            f = self._f if compiled is None else compiled
            f = f if B == 1 else f.map(B)
            q, params, out = np.zeros(B * self.n), np.zeros(B * f.size1_in(1)), np.zeros((B, f.size1_out(0)))
            run, buffer = _bind(f, [q, params], out)
            self._mapped[key] = (run, q, params, out, buffer)
        return self._mapped[key][:4]

    # ---- parameters ------------------------------------------------------------------------------
    def pack(self, tg) -> np.ndarray:
        """Parameter columns [P, B] of B frames' :class:`~dextele.retarget.losses.Targets` (tensors, or numpy
        from ``make_targets(..., as_numpy=True)``); the previous frame's entries (:attr:`prev_slice`, set with
        :meth:`prev_columns`) are zero: no dynamics term."""
        B = tg.T

        def f(x):  # [B, ...] tensor or array (bool included) -> [B, k] float64
            return (x.detach().double().numpy() if hasattr(x, "detach") else np.asarray(x, float)).reshape(B, -1)

        cols = [f(tg.arm), f(tg.arm_valid), f(tg.hand_rot), f(tg.finger_dir), f(tg.finger_angle),
                f(tg.finger_valid), np.ones((B, 2)), np.zeros((B, self.prev_slice.stop - self.prev_slice.start))]
        return np.concatenate(cols, axis=1).T

    def scale_orientation(self, params: np.ndarray, scale) -> np.ndarray:
        """A copy of the parameter vectors ``params`` [P] or [P, B] with each arm's hand-orientation weight ×
        ``scale`` [2] (left, right; :meth:`pack` gives 1)."""
        out = np.array(params, dtype=float, copy=True)
        out[self._layout["ori_scale"]] = np.asarray(scale, dtype=float).reshape((2,) + (1,) * (out.ndim - 1))
        return out

    def part_valid(self, params: np.ndarray) -> dict[str, np.ndarray]:
        """Which parts frames have, from their parameter vectors [P] or columns [P, T]: ``{"left_arm",
        "right_arm", "left_hand", "right_hand"}`` → bool (or [T] bool); a hand counts when its finger points
        are present."""
        arm, fingers = params[self._layout["arm_valid"]] > 0, params[self._layout["finger_valid"]] > 0
        return {"left_arm": arm[0], "right_arm": arm[1], "left_hand": fingers[0], "right_hand": fingers[1]}

    def arm_only(self, params: np.ndarray, side: int) -> np.ndarray:
        """A copy of the parameter vectors ``params`` [P] or [P, B] with only arm ``side``'s terms (0 left, 1
        right): the other arm and both hands marked missing, so that a cost is that arm's alone."""
        out = np.array(params, dtype=float, copy=True)
        av, fv = self._layout["arm_valid"], self._layout["finger_valid"]
        out[av.start + 1 - side] = 0.0
        out[fv] = 0.0
        return out

    def prev_columns(self, arm: np.ndarray, params: np.ndarray) -> np.ndarray:
        """The :attr:`prev_slice` entries for the frame after one whose robot arm points are ``arm``
        [2, 3, 3] and whose parameter vector is ``params`` [P]: its elbow/wrist, their targets, validity."""
        hat = params[self._layout["arm"]].reshape(2, 3, 3)[:, 1:]
        return np.concatenate([arm[:, 1:].reshape(-1), hat.reshape(-1), params[self._layout["arm_valid"]]])

    def evaluate(self, q: np.ndarray, params: np.ndarray):
        """``(JᵀJ [B, N, N], Jᵀr [B, N], cost [B] (data terms), arm points [B, 2, 3, 3])`` at ``q`` [B, N]."""
        H, g, c, arm, ends, pen = self._outputs(q, params)
        if self.has_collision and (pen[:, :len(self._pairs)] > 0).any():  # most evaluations have no touching pair
            Hc, gc, cc = self._collision(q, ends, pen)
            H, g, c = H + Hc, g + gc, c + cc
        return H, g, c, arm

    def _outputs(self, q: np.ndarray, params: np.ndarray):
        """The CasADi function's outputs at ``q`` [B, N]: JᵀJ, Jᵀr and cost of the terms in the graph, the arm
        points and (with collisions) the capsule end points [B, C, 2, 3]."""
        B, n = q.shape[0], self.n
        run, q_in, p_in, result = self._function(B)
        q_in[:] = q.reshape(-1)
        p_in.reshape(B, -1)[:] = params.T
        run()
        out = result.copy()  # [B, n² + n + 1 + 18 (+ 6 C)]; the buffer is reused by the next call
        H = out[:, :n * n].reshape(B, n, n)  # symmetric: column-major = row-major
        g, c, arm = out[:, n * n:n * n + n], out[:, n * n + n], out[:, n * n + n + 1:n * n + n + 19]
        ends = pen = None
        if self.has_collision:
            C = 6 * len(self._radius)
            ends = out[:, n * n + n + 19:n * n + n + 19 + C].reshape(B, -1, 2, 3)
            pen = out[:, n * n + n + 19 + C:]  # [B, 3 · pairs]: penetrations, then (s, t) per pair
        return H, g, c, arm.reshape(B, 2, 3, 3), ends, pen

    # ---- the solve -------------------------------------------------------------------------------
    def refine(self, q0: np.ndarray, params: np.ndarray, iters: int, q_start: np.ndarray | None = None,
               start: dict | None = None, lo: np.ndarray | None = None, hi: np.ndarray | None = None,
               prior: np.ndarray | None = None, max_iters: int | None = None, tol: float = 0.0):
        """Refined poses [B, N] and their costs [B] from decoded poses ``q0`` [B, N] (the prior's anchor).

        Args:
            q0: Decoded poses.
            params: :meth:`pack` of the B frames.
            iters: Gauss–Newton steps (at least, with ``max_iters``).
            max_iters: Go on after ``iters`` steps, up to this many, while a step still lowers some row's cost
                by more than ``tol`` × its cost (a target that jumped needs more steps than a smooth one).
            tol: The relative gain that counts as progress (with ``max_iters``).
            q_start: Starting poses (default ``q0``).
            start: :meth:`state` of the starting poses when already evaluated (then ``q_start`` is ignored;
                they must lie within ``lo``/``hi``).
            lo, hi: Bounds [N] or [B, N] within the joint limits (default the joint limits), e.g. what the
                robot can reach in one frame.
            prior: The pull towards ``q0`` per row [B] or per row and joint [B, N] (default ``prior`` of the
                constructor); the same as the ``start`` state's.
        """
        q0 = np.asarray(q0, dtype=float)
        mu = _per_joint(self.prior if prior is None else prior, q0.shape)
        lo = self.lo if lo is None else lo
        hi = self.hi if hi is None else hi
        if start is None:
            q = np.clip(q0 if q_start is None else np.asarray(q_start, dtype=float), lo, hi)
            start = self.state(q, q0, params, mu)
        B, N = q0.shape
        eye = np.eye(N)
        lam = np.full(B, self.damping)
        best = {k: v.copy() for k, v in start.items()}
        self.last_iters, progress = 0, True
        for it in range(max(iters, max_iters or 0)):
            if it >= iters and not progress:
                break
            qb = best["q"]
            H = best["H"] + (mu + lam[:, None])[:, :, None] * eye
            g = best["g"] + mu * (qb - q0)
            held = ((qb <= lo + 1e-9) & (g > 0)) | ((qb >= hi - 1e-9) & (g < 0))
            if held.any():
                free = (~held).astype(float)
                H = H * free[:, :, None] * free[:, None, :] + eye * held[:, :, None]
                g = g * free
            step = np.clip(-np.linalg.solve(H, g[..., None])[..., 0], -self.max_step, self.max_step)
            new = self.state(np.clip(qb + step, lo, hi), q0, params, mu)
            better = new["cost"] <= best["cost"]
            progress = bool(np.any(best["cost"] - new["cost"] > tol * best["cost"]))
            self.last_iters = it + 1
            lam = np.where(better, lam / 3.0, lam * 4.0)
            for k in best:
                best[k][better] = new[k][better]
        self.last_arm = best["arm"]
        return best["q"], best["cost"]

    def state(self, q: np.ndarray, q0: np.ndarray, params: np.ndarray, prior: np.ndarray | None = None) -> dict:
        """Poses ``q`` [B, N] (within the limits) evaluated: ``{"q", "H", "g", "cost", "arm"}`` (cost with the
        prior towards ``q0``, weight ``prior`` per row [B], per row and joint [B, N], or the constructor's)."""
        H, g, c, arm = self.evaluate(q, params)
        dq = q - q0
        mu = _per_joint(self.prior if prior is None else prior, q.shape)
        return {"q": q.copy(), "H": H, "g": g, "cost": c + (mu * dq * dq).sum(1), "arm": arm}
