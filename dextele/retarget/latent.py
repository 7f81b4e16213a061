"""Encoder–decoder retargeting (SAG-GCN, NLO) and its inference.

:class:`LatentRetargeter` is shared by SAG-GCN and the NLO baseline; a subclass is one method and owns its
architecture, loss terms, weights and option defaults.

**SAG-GCN v2 inference** (``refine="gauss-newton"``, the default for sag-gcn): the encoder–decoder maps
each frame to a pose in one pass (amortised), and :class:`~dextele.retarget.refine.GaussNewtonRefiner`
minimises the loss from there in joint coordinates, frame by frame and in order
(:meth:`LatentRetargeter._track_frame`): two starts, the previous frame's solution and the decoded
pose, two damped Gauss–Newton steps each (up to six while a step still removes a fifth of the cost: a target
that jumped), a prior towards the decoded pose, the dynamics term against the previous frame. Streaming
keeps the arm joints within what the robot can reach in one frame (its velocity, acceleration and braking
bounds: the rate box). Offline (``offline="plan"``, the default) tracks without the box, then plans the
whole clip within the motion limits in the loss's metric (:meth:`LatentRetargeter._plan`), which a causal
box cannot: it looks ahead. A stream may look ahead too (``lookahead=K``, a fixed lag of K frames): each
command then waits for the K frames after it, and that window is planned the same way, from the last
command sent (:meth:`LatentRetargeter._emit`). ``offline="track"`` runs the streaming tracker offline
instead (the encoder on the whole clip at once, the zero-phase motion limiter after it).

**v1 inference** (``refine="latent-adam"``, the paper's latent optimisation; NLO's default): encode → Adam
on the latent → decode. Offline optimises the latent codes of a whole clip at once (in chunks of ``chunk``
frames) with the dynamics term across frames; streaming runs ``stream_iters`` Adam steps per frame,
warm-started ``z_init = E(x_t) + (z_{t−1} − E(x_{t−1}))``. The optimised latent is one code per robot joint
(:meth:`~dextele.retarget.model.SAGDecoder.node_codes`).

Missing data: a part missing in a frame (NaN in the motion) is retargeted from what is present (its loss
terms are masked out; fingers only need the hand points, so a hand whose arm is missing still moves its
fingers) and its joints are held at the robot's neutral pose (``robot.neutral``) in the method's output;
the motion limiter then holds the part's last command instead.

A robot ships its trained checkpoints in its own folder, named per method in ``robot.yaml``'s
``checkpoints:`` (:meth:`LatentRetargeter.resolve_checkpoint`). Without a checkpoint (a robot never trained
for) the encoder and decoder are initialised with seed 0; the decoder starts at the neutral pose, and the
refinement (v2) or latent optimisation with more iterations (``untrained_iters``, v1) moves the robot.
"""

from __future__ import annotations

import collections
import dataclasses
import numbers

import numpy as np
import torch

from dextele.errors import MotionError, RetargetError
from dextele.motion.mapping import HumanLengths
from dextele.progress import advance
from dextele.retarget import aot
from dextele.retarget.base import Retargeter
from dextele.retarget.checkpoint import load_checkpoint
from dextele.retarget.graphs import human_graphs, robot_graph
from dextele.retarget.limiter import MotionLimits, hold_mask, smooth_trajectory, velocity_bounds
from dextele.retarget.losses import NLO_WEIGHTS, SAG_WEIGHTS, RetargetLoss, make_targets, weighted_total
from dextele.retarget.model import GCNDecoder, GCNEncoder, SAGDecoder, SAGEncoder
from dextele.robot.kinematics import kinematics_of

#: the prior's default weight [1/rad^2] offline (the clip planned) and where the tracker commands (docs/
#: retargeting.md, "The prior's weight"): measured on the held-out clips and the real recordings
PRIOR_PLAN, PRIOR_TRACK = 0.1, 0.3
#: offline "plan": the step fractions a plan step before the last chooses from (:meth:`LatentRetargeter._plan_step`)
PLAN_STEPS = (1.0, 0.5, 0.25)

DEFAULTS = {
    "refine": "gauss-newton",  # after decoding: Gauss-Newton in joint space (v2), or "latent-adam" (v1, the paper's)
    "gn_iters": 2,          # gauss-newton: steps per frame (at least)
    "gn_max_iters": 6,      # gauss-newton: go on after gn_iters steps, up to this many, while a step gains > gn_tol
    "gn_tol": 0.2,          # gauss-newton: the relative cost gain that counts as progress
    "gn_cold_iters": 10,    # gauss-newton: steps on a frame without a previous solution (first frame, after reset)
    "cold_starts": "both",  # gauss-newton: such a frame refined from the decoded and the neutral pose ("decoded": one)
    "cold_restarts": 8,     # gauss-newton: and from the best of this many seeded random arm poses, each refined
                            # by the loss alone and judged per arm (0: none)
    "prior": None,          # gauss-newton: pull towards the decoded pose [1/rad^2]; None: PRIOR_PLAN offline
                            # ("plan"), PRIOR_TRACK where the tracker's output is the command (streaming,
                            # a lookahead, offline "track")
    "prior_scale": 1.5,     # gauss-newton: an arm's pull fades with its distance d [rad] from the decoded pose,
                            # x 1 / (1 + d^2 / prior_scale^2), e.g. in another branch of the arm (0: constant)
    "gn_weights": {},       # gauss-newton: loss-term weights overriding the method's
    "gn_starts": "both",    # gauss-newton: refine both starts, previous solution and decoded pose ("best": the better)
    "rate_box_scale": 1.0,  # gauss-newton: the box's velocity and acceleration bounds x this
    "rate_box_escape": 0.8,  # gauss-newton: leave the box for the decoded pose refined outside it at < this x cost
    "escape_mode": "goal",  # gauss-newton: "goal": stay in the box and pull towards that pose (the prior's anchor,
                            # weight goal_prior) while it is better; "jump": take it (the limiter smooths the jump)
    "goal_prior": 10.0,     # gauss-newton, escape_mode "goal": the pull towards that pose [1/rad^2]
    "accel_weight": 1e-8,   # gauss-newton, rate box: each boxed joint's acceleration a, weighed a^2 [s^4/rad^2] in
                            # the frame's cost; damps the arms' chatter at high frame rates (0: none)
    "bound_ori": 0.5,       # gauss-newton, rate box: the hand-orientation weight x this in a frame after one the
                            # box held back (the robot cannot follow the person: the wrist's position first)
    "bound_cost": 1.1,      # gauss-newton, rate box: held back = the boxed solution costs > this x the free one
    "rate_box": "arms",     # gauss-newton: joints kept within one frame's velocity/acceleration reach ("all", "none")
    "offline": "plan",      # gauss-newton, offline: "plan" the clip within the motion limits in the loss's metric,
                            # or "track" it frame by frame in the rate box, as streaming does
    "plan_iters": 2,        # gauss-newton, offline "plan": Gauss-Newton steps of the whole clip's cost
    "lookahead": 0,         # gauss-newton, streaming: frames each command waits for (fixed lag): the window of
                            # the frames after it planned as offline, from the last command; latency +lookahead/fps
    "lookahead_iters": 50,  # gauss-newton, streaming with lookahead: the window solver's iterations per plan step
    # latent-adam (v1) and training-time options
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
    """Encoder–decoder retargeting with latent optimisation. A subclass is one method: it owns its
    architecture, loss terms, weights and option defaults; shared code (training, checkpoints, the CLI) asks
    the class, never its name.

    Args:
        robot: The robot.
        checkpoint: A checkpoint path; default the one the robot ships for this method (``robot.yaml``'s
            ``checkpoints:``), else an untrained model (``False``: untrained even when the robot ships one).
        **options: Any key of :data:`DEFAULTS`.
    """

    name = ""
    uses_checkpoint = True
    architecture: tuple[type, type] = ()  # (encoder class, decoder class)
    weights: dict[str, float] = {}  # loss weights: training and latent-adam refinement
    refine_weights: dict[str, float] = {}  # loss weights of the Gauss-Newton refinement
    option_defaults: dict = {}  # this method's values for keys of DEFAULTS

    @classmethod
    def resolve_checkpoint(cls, robot, checkpoint=None):
        """The checkpoint a retargeter of this method loads: ``checkpoint`` when given, None for ``False``
        (explicitly untrained), else the one the robot ships for this method (``robot.yaml``'s
        ``checkpoints:``), None when it ships none (an untrained model)."""
        if checkpoint is False:
            return None
        return checkpoint if checkpoint is not None else robot.checkpoint_path(cls.name)

    @classmethod
    def build_networks(cls, robot, config: dict, collision: bool = True):
        """Encoder, decoder and loss module of this method for ``robot`` (sizes from ``config``)."""
        kin = kinematics_of(robot)
        enc_cls, dec_cls = cls.architecture
        neutral = torch.as_tensor(robot.neutral, dtype=torch.float32)
        return (enc_cls(config["hidden"], config["latent"]),
                dec_cls(robot_graph(kin), neutral, config["hidden"], config["latent"]),
                RetargetLoss(kin, collision=collision))

    @staticmethod
    def loss_terms(loss: RetargetLoss, q, tg, seq=None, prev=None, state=None) -> dict:
        """This method's unweighted loss terms (:meth:`RetargetLoss.terms` signature)."""
        raise NotImplementedError

    def __init__(self, robot, checkpoint=None, **options):
        unknown = set(options) - set(DEFAULTS)
        if unknown:
            raise RetargetError(f"{self.name}: unknown option {sorted(unknown)[0]!r}; available: {', '.join(DEFAULTS)}")
        super().__init__(robot, checkpoint=checkpoint, **options)
        self.cfg = DEFAULTS | self.option_defaults | options
        self.kin = kinematics_of(robot)
        path = self.resolve_checkpoint(robot, checkpoint)
        state = load_checkpoint(path, self.kin, self.name) if path is not None else None
        self.checkpoint_path = path
        self.trained = state is not None
        config = state["config"] if state else {"hidden": 64, "latent": 32}
        with torch.random.fork_rng():  # an untrained model is the same every time (seed 0)
            torch.manual_seed(0)
            self.encoder, self.decoder, self.loss = self.build_networks(robot, config, self.cfg["collision"])
        if state:
            self.encoder.load_state_dict(state["encoder"])
            self.decoder.load_state_dict(state["decoder"])
        for p in (*self.encoder.parameters(), *self.decoder.parameters()):
            p.requires_grad_(False)
        self.encoder.eval()
        self.decoder.eval()
        if self.cfg["rate_box"] not in ("arms", "all", "none"):
            raise RetargetError(f"{self.name}: rate_box: got {self.cfg['rate_box']!r}; expected 'arms', 'all' or 'none'")
        if self.cfg["offline"] not in ("plan", "track"):
            raise RetargetError(f"{self.name}: offline: got {self.cfg['offline']!r}; expected 'plan' or 'track'")
        if not (isinstance(self.cfg["plan_iters"], int) and self.cfg["plan_iters"] >= 1):
            raise RetargetError(f"{self.name}: plan_iters: got {self.cfg['plan_iters']!r}; expected an integer >= 1")
        if self.cfg["gn_starts"] not in ("both", "best"):
            raise RetargetError(f"{self.name}: gn_starts: got {self.cfg['gn_starts']!r}; expected 'both' or 'best'")
        if self.cfg["refine"] not in ("gauss-newton", "latent-adam"):
            raise RetargetError(f"{self.name}: refine: got {self.cfg['refine']!r}; expected 'gauss-newton' or 'latent-adam'")
        if self.cfg["refine"] == "gauss-newton" and not self.refine_weights:
            raise RetargetError(f"{self.name}: refine: 'gauss-newton' needs the method's refine_weights (it has "
                                f"none); expected refine='latent-adam'")
        if self.cfg["cold_starts"] not in ("both", "decoded"):
            raise RetargetError(f"{self.name}: cold_starts: got {self.cfg['cold_starts']!r}; expected 'both' or "
                                f"'decoded'")
        restarts = self.cfg["cold_restarts"]
        if isinstance(restarts, bool) or not isinstance(restarts, int) or restarts < 0:
            raise RetargetError(f"{self.name}: cold_restarts: got {restarts!r}; expected an integer >= 0")
        if self.cfg["escape_mode"] not in ("goal", "jump"):
            raise RetargetError(f"{self.name}: escape_mode: got {self.cfg['escape_mode']!r}; expected 'goal' or 'jump'")
        # numbers with a lower bound (">": strictly above it); a bool is not a number here
        for key, low, op in (("prior_scale", 0, ">="), ("accel_weight", 0, ">="), ("bound_ori", 0, ">"),
                             ("bound_cost", 1, ">=")):
            value = self.cfg[key]
            if isinstance(value, bool) or not (float(value) > low if op == ">" else float(value) >= low):
                raise RetargetError(f"{self.name}: {key}: got {value!r}; expected a number {op} {low}")
        prior = self.cfg["prior"]
        if prior is not None and (isinstance(prior, bool) or not isinstance(prior, numbers.Real) or not prior >= 0):
            raise RetargetError(f"{self.name}: prior: got {prior!r}; expected a number >= 0, or None (the mode's "
                                f"default: {PRIOR_PLAN} offline, {PRIOR_TRACK} streaming)")
        self._prior = self._mode_prior(streaming=False)
        if not float(self.cfg["goal_prior"]) > 0:
            raise RetargetError(f"{self.name}: goal_prior: got {self.cfg['goal_prior']!r}; expected a number > 0")
        if not float(self.cfg["rate_box_scale"]) > 0:
            raise RetargetError(f"{self.name}: rate_box_scale: got {self.cfg['rate_box_scale']!r}; expected a number > 0")
        for key in ("lookahead", "lookahead_iters"):
            value = self.cfg[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if key == "lookahead" else 1):
                raise RetargetError(f"{self.name}: {key}: got {value!r}; expected an integer >= "
                                    f"{0 if key == 'lookahead' else 1}")
        if self.cfg["lookahead"] and self.cfg["refine"] != "gauss-newton":
            raise RetargetError(f"{self.name}: lookahead: got {self.cfg['lookahead']!r} with refine="
                                f"{self.cfg['refine']!r}; expected lookahead 0 or refine='gauss-newton'")
        self.refiner = None
        if self.cfg["refine"] == "gauss-newton":
            from dextele.retarget.refine import GaussNewtonRefiner

            self.refiner = GaussNewtonRefiner(self.loss, self.kin, self.refine_weights | self.cfg["gn_weights"],
                                              prior=self._prior)
        self.max_velocity = torch.as_tensor(robot.max_velocity, dtype=torch.float32)
        self.motion_limits = MotionLimits.from_robot(robot)
        k = float(self.cfg["rate_box_scale"])
        self._box_limits = self._scaled_limits(k)
        # streaming with a lookahead of K: a box of twice what the window's K + 1 frames reach (measured: K + 1
        # cost yumi's Quat 5 %, no box lost rmc-da's arm at 240 frames/s; docs/retargeting.md)
        self._reach_limits = self._scaled_limits(k * 2 * (1 + int(self.cfg["lookahead"])))
        self.slices = robot.descriptor.joint_slices()
        self._arm_mask = np.zeros(self.kin.n, dtype=bool)
        for part in ("left_arm", "right_arm"):
            self._arm_mask[self.slices[part]] = True
        # the cold start's random arm poses: the same every time (seed 0), so a cold frame's answer does not
        # depend on what came before it
        lim = robot.limits
        self._cold_random = np.random.default_rng(0).uniform(lim[:, 0], lim[:, 1], (restarts, self.kin.n))
        self.reset()

    # ---- helpers ------------------------------------------------------------------------------------
    def _scaled_limits(self, k: float) -> MotionLimits:
        """The motion limits with the velocity and acceleration bounds × ``k`` (a rate box)."""
        lim = self.motion_limits
        return dataclasses.replace(lim, max_velocity=k * lim.max_velocity, max_acceleration=k * lim.max_acceleration)

    def _present_joints(self, valid: dict) -> np.ndarray:
        """bool [N, ...]: the joints of the parts ``valid`` marks present (``{part: bool or [T] bool}``, from
        :meth:`~dextele.retarget.refine.GaussNewtonRefiner.part_valid` or :meth:`_target_valid`)."""
        out = np.zeros((self.kin.n, *np.shape(valid["left_arm"])), dtype=bool)
        for part, sl in self.slices.items():
            out[sl] = valid[part]
        return out

    @staticmethod
    def _target_valid(tg) -> dict:
        """Which parts the frames of :class:`~dextele.retarget.losses.Targets` have (``{part: [T] bool}``; a
        hand counts when its finger points are present)."""
        arm, fingers = np.asarray(tg.arm_valid), np.asarray(tg.finger_valid)
        return {"left_arm": arm[:, 0], "right_arm": arm[:, 1], "left_hand": fingers[:, 0], "right_hand": fingers[:, 1]}

    def _held(self, q, valid: dict) -> np.ndarray:
        """Poses [T, N] (array or tensor) as float64 within the limits, with the joints of parts missing in a
        frame at the neutral pose (``valid``: ``{part: [T] bool}``)."""
        q = q.detach().double().numpy() if hasattr(q, "detach") else np.asarray(q, dtype=float)
        lim = self.robot.limits
        return np.clip(np.where(self._present_joints(valid).T, q, self.robot.neutral), lim[:, 0], lim[:, 1])

    def _loss(self, q, tg, prev=None, state=None):
        terms = self.loss_terms(self.loss, q, tg, prev=prev, state=state)
        return weighted_total(terms, self.weights), terms

    # ---- offline -----------------------------------------------------------------------------------
    def retarget(self, motion) -> np.ndarray:
        """Retarget a whole clip (see the module docstring); returns q [T, N] within the limits."""
        if motion.T < 1:
            raise MotionError("retarget: motion has no frames; expected T >= 1")
        if self.refiner is not None:
            return self._retarget_gauss_newton(motion)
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
            out.append(q)
            advance(b - a)
        return self._held(torch.cat(out), self._target_valid(tg))

    def _mode_prior(self, streaming: bool) -> float:
        """The prior's weight: the ``prior`` option, or without it :data:`PRIOR_TRACK` where the tracker's poses
        are the commands (a stream, offline ``"track"``) and :data:`PRIOR_PLAN` where a plan follows
        (offline ``"plan"``; a lookahead plans too, but in a stream: :data:`PRIOR_TRACK`). Lower, the loss
        decides more and the network's pose less: on the real recordings, whose poses the network knows less
        well than the held-out clips, that paid most offline; in a stream the tracker's own frame needs more
        of it (docs/retargeting.md, "The prior's weight")."""
        if self.cfg["prior"] is not None:
            return float(self.cfg["prior"])
        return PRIOR_TRACK if streaming or self.cfg["offline"] == "track" else PRIOR_PLAN

    def _use_prior(self, streaming: bool) -> None:
        """Set the prior of the mode about to run (:meth:`_mode_prior`), in the refiner too."""
        self._prior = self._mode_prior(streaming)
        if self.refiner is not None:
            self.refiner.prior = self._prior

    def _retarget_gauss_newton(self, motion) -> np.ndarray:
        """Offline v2: decode every frame in batches, track the clip frame by frame with the Gauss–Newton
        refiner (the per-frame solve of :meth:`step`), then, with ``offline="plan"``, plan it within the
        motion limits (:meth:`_plan`; the tracking then runs without the rate box)."""
        self._use_prior(streaming=False)
        graphs, tg = human_graphs(motion), make_targets(motion, self.kin)
        q_dec = []
        with torch.no_grad():
            for a in range(0, motion.T, self.cfg["chunk"]):
                g = graphs[a:a + self.cfg["chunk"]]
                q_dec.append(self.decoder(self.encoder(g.arm, g.hand)))
        q_dec = torch.cat(q_dec).double().numpy()
        params = self.refiner.pack(tg)
        plan = self.cfg["offline"] == "plan"
        q = self._held(self._track_clip(q_dec, params, motion.fps, rate_box="none" if plan else None, planned=plan),
                       self.refiner.part_valid(params))
        return self._plan(q, q_dec, params, motion) if plan else q

    def _plan(self, q: np.ndarray, q_dec: np.ndarray, params: np.ndarray, motion) -> np.ndarray:
        """Offline ``"plan"``: the trajectory within the motion limits that costs least, from the frames tracked
        without the rate box (each near its own optimum) ``q`` [T, N].

        A causal box can only spend each frame's rate budget greedily, and the joint-by-joint limiter gives up
        whichever joint is too fast, whatever it costs the hand. Planning the whole clip instead takes
        ``plan_iters`` Gauss–Newton steps of the clip's cost (each frame's loss terms and the prior towards
        its decoded pose; the dynamics term against the previous frame is left out, the bounds couple the
        frames instead) subject to the position, velocity and acceleration bounds: each step is the bounded
        least-squares problem of :func:`~dextele.retarget.limiter.smooth_trajectory` with each arm's deviation
        weighed by the cost's Gauss–Newton Hessian and gradient at the current trajectory, so the arm gives
        up what the loss values least (on a redundant arm, its null space) and anticipates a fast move. The
        hands' joints are independent; their deviation is weighed joint by joint. Two paths of steps are taken
        from the tracked frames, sharing the first: full steps, and steps that each end before the last at
        the fraction of least cost (:meth:`_plan_step`); the plan is the one whose clip costs less
        (:meth:`_plan_cost`). Each path's last step is a bounded solution, so the result is within every
        bound and the motion limiter passes it unchanged, except around frames where a part is missing: it
        holds those at the part's last command and solves again around them. Streaming keeps the box; with a
        ``lookahead`` it plans each window of frames the same way (:meth:`_emit`, full steps)."""
        hold = hold_mask(motion, self.motion_limits)
        steps = int(self.cfg["plan_iters"])
        solved = {}  # id -> (start, its bounded step): the two paths share their first step

        def step(x):
            if id(x) not in solved:
                solved[id(x)] = (x, smooth_trajectory(x, self.motion_limits, motion.fps, hold,
                                                      self._arm_metric(*self._plan_weights(x, q_dec, params))))
            return solved[id(x)][1]

        full = step(q)  # full steps
        for _ in range(steps - 1):
            full = step(full)
        point, searched = q, step(q)  # each step before the last ending at its best fraction
        for _ in range(steps - 1):
            point = self._plan_step(point, searched, q_dec, params)
            searched = step(point)
        if searched is full:  # every step's best fraction was the whole step: one path
            return full
        return min((full, searched), key=lambda x: self._plan_cost(x, q_dec, params))

    def _plan_cost(self, q: np.ndarray, q_dec: np.ndarray, params: np.ndarray) -> float:
        """The plan's cost of a clip ``q`` [T, N]: each frame's loss terms and prior, as :meth:`_plan_weights`."""
        return float(self.refiner.state(q, q_dec, params, self._prior_weights(q, q_dec))["cost"].sum())

    def _plan_step(self, q: np.ndarray, planned: np.ndarray, q_dec: np.ndarray, params: np.ndarray) -> np.ndarray:
        """A plan step before the last on the searched path (:meth:`_plan`): of ``q + a (planned − q)``, ``a``
        in :data:`PLAN_STEPS`, the one of least cost (:meth:`_plan_cost`; ``planned`` itself for ``a = 1``).
        The bounded solution of the Gauss–Newton model is exact, and on a clip far from the network's poses
        the model overshoots: on unitree-h1's walk the tracked clip cost 7540, the full first step 7188, its
        best fraction 7006, and after the last step 6856 against 7022 with full steps (Quat 0.0138 against
        0.0159). On the bundled demo clip the full steps end lower (5512 against 5710). The next step starts
        from the point taken (between the tracked frames and a feasible plan: not itself feasible)."""
        lo, hi = self.refiner.lo, self.refiner.hi
        best, best_cost = planned, np.inf
        for a in PLAN_STEPS:
            trial = planned if a == 1.0 else np.clip(q + a * (planned - q), lo, hi)
            cost = self._plan_cost(trial, q_dec, params)
            if cost < best_cost:
                best, best_cost = trial, cost
        return best

    def _plan_weights(self, q: np.ndarray, q_dec: np.ndarray, params: np.ndarray):
        """``(H [T, N, N], g [T, N])``: the Gauss–Newton Hessian and gradient of each frame's cost at ``q``
        [T, N] (its loss terms and the prior towards the decoded pose ``q_dec``; ``params`` [P, T] without
        the previous frame), the plan's metric (:meth:`_plan`, :meth:`_emit`)."""
        q = np.clip(q, self.refiner.lo, self.refiner.hi)
        mu = self._prior_weights(q, q_dec)
        st = self.refiner.state(q, q_dec, params, mu)
        return st["H"] + mu[:, :, None] * np.eye(q.shape[1]), st["g"] + mu * (st["q"] - q_dec)

    def _prior_weights(self, q: np.ndarray, q_dec: np.ndarray) -> np.ndarray:
        """[B, N]: the prior's weight per joint for poses ``q`` [B, N] against the decoded ``q_dec`` [B, N].
        ``prior`` on the hands; on an arm ``prior / (1 + d² / prior_scale²)``, ``d`` the arm's distance from
        its decoded pose [rad]. The prior picks, among poses of nearly equal loss, the one next to the
        network's; an arm that the loss holds far from it (in another branch: unitree-h1's left arm is
        2.9 rad from its decoded pose on a walk, about 0.5 on the held-out clips) would only be pulled off
        its targets by it (docs/retargeting.md, "A prior that fades")."""
        mu = np.full(q.shape, self._prior)
        scale = float(self.cfg["prior_scale"])
        if scale > 0:
            for part in ("left_arm", "right_arm"):
                sl = self.slices[part]
                d2 = ((q[:, sl] - q_dec[:, sl]) ** 2).sum(1)
                mu[:, sl] /= (1.0 + d2 / scale ** 2)[:, None]
        return mu

    def _arm_metric(self, H: np.ndarray, g: np.ndarray) -> dict:
        """:func:`~dextele.retarget.limiter.smooth_trajectory`'s ``metric``: each arm's block of ``H``, ``g``."""
        parts = self.motion_limits.parts
        return {part: (H[:, sl, sl], g[:, sl]) for part, sl in parts.items() if part.endswith("_arm")}

    def _track_clip(self, q_dec: np.ndarray, params: np.ndarray, fps: float, rate_box: str | None = None,
                    planned: bool = False) -> np.ndarray:
        """[T, N]: :meth:`_track_frame` over the frames of a clip, in order (``rate_box``: instead of the
        option's; ``planned`` as there); a frame with no part present is skipped as :meth:`step` skips it."""
        out = np.empty_like(q_dec)
        track = None
        present = self._tracked_joints(params).any(axis=0)  # [T]: some part in the frame
        for t in range(len(q_dec)):
            if present[t]:
                out[t], track = self._track_frame(q_dec[t], params[:, t], track, fps, rate_box, planned=planned)
            else:  # as step() does: nothing to track, every joint held, the next frame cold
                out[t], track = self.robot.neutral, None
            if t % 64 == 63 or t == len(q_dec) - 1:
                advance(t % 64 + 1)
        return out

    def _track_frame(self, q_dec: np.ndarray, params: np.ndarray, track, fps: float, rate_box: str | None = None,
                     reach: bool = False, planned: bool = False):
        """One frame of the Gauss–Newton tracker: ``(q [N], state for the next frame)``.

        ``params`` [P] is the frame's :meth:`~dextele.retarget.refine.GaussNewtonRefiner.pack` column without
        the previous frame; ``track`` the previous frame's state or None. There are two starts, the previous
        solution (warm: continuity, no branch switch) and the decoded pose (the network's answer: it recovers
        from a local minimum the warm start is stuck in); both are refined and the lower cost wins
        (``gn_starts="best"``: only the better start is refined).

        With ``rate_box`` ("arms": the arm joints, "all": every joint) the joints of a part tracked in this
        and the previous frame stay in the box the robot can reach from the previous solution in one frame
        (:func:`~dextele.retarget.limiter.velocity_bounds`: the motion limiter's velocity, acceleration and
        braking bounds, × ``rate_box_scale``; with ``reach``, × ``2 (lookahead + 1)`` more: twice what the
        frames of a lookahead window reach, which :meth:`_emit` plans within the limits). The refinement
        then spends the rate budget where the loss gains most (the wrist orientation kept by the other
        joints) instead of the limiter clipping a finished pose joint by joint. A part that (re)appears starts
        free. The box can hold the tracker in a solution the human has left (another elbow or wrist branch):
        the decoded pose is also refined outside the box, and taken when its cost is below
        ``rate_box_escape`` × the boxed one (a jump the limiter then smooths; ``escape_mode="jump"``). By default (``"goal"``) the tracker does not jump: the
        better pose becomes the anchor of the boxed rows' prior in the next frame, with the stronger weight
        ``goal_prior``, so the arm moves towards it as fast as the box allows while the loss keeps the hand
        on its targets (on a redundant arm the move is mostly in the null space). A jump left the causal
        limiter to move each joint on its own for many frames with the hand off target: streaming Quat was
        up to twice the offline value; with the goal the two agree within a few percent
        (docs/retargeting.md). The hands are left to the limiter by default: their joints are independent,
        so clipping them after the fact costs nothing in the hand frame, and the offline limiter can
        anticipate (zero phase) where a causal box cannot.

        The prior's pull on an arm fades with the previous solution's distance from this frame's decoded pose
        (:meth:`_prior_weights`), unless ``planned``: the frame is planned afterwards (offline ``"plan"``, a
        lookahead), whose metric fades it. A cold start keeps the constant prior. The boxed rows also weigh each
        boxed joint's acceleration (``accel_weight``): a pull towards the constant-velocity prediction, which
        damps the arms' chatter at a high frame rate. A frame the box held back (its boxed solution costs more
        than ``bound_cost`` × the free one: the person moves faster than the robot's arms can) weighs the hand
        orientation of its boxed arms × ``bound_ori`` in the next frame, in every row (not where a plan follows:
        the plan's metric keeps the full weight): the lagging arm spends its rate budget on the wrist's
        position first (docs/retargeting.md, "When the arms cannot follow")."""
        ref, p = self.refiner, params.copy()
        tracked = self._tracked_joints(params)
        if track is None:
            # a cold start from the decoded pose and from the neutral pose (the prior towards the decoded pose
            # in both): the network's answer can sit in another branch of the arm than the human's, against a
            # joint limit, and a tracker started there stays there for seconds
            starts = [q_dec, self.robot.neutral] if self.cfg["cold_starts"] == "both" else [q_dec]
            if len(self._cold_random) and tracked[self._arm_mask].any():
                starts.append(self._task_start(q_dec, p))
            starts = np.stack(starts)
            q, cost = ref.refine(np.repeat(q_dec[None], len(starts), 0), np.repeat(p[:, None], len(starts), 1),
                                 self.cfg["gn_cold_iters"], q_start=starts)
            k = int(np.argmin(cost))
            # at rest, as the motion limiter assumes of a first command
            return q[k], {"q": q[k], "v": np.zeros(self.kin.n), "tracked": tracked,
                          "prev": ref.prev_columns(ref.last_arm[k], params)}
        p[ref.prev_slice] = track["prev"]
        lagging = track.get("bound")  # the arms the box held back in the previous frame
        if lagging is not None and lagging.any() and float(self.cfg["bound_ori"]) != 1.0 and not planned:
            p = ref.scale_orientation(p, np.where(lagging, float(self.cfg["bound_ori"]), 1.0))
        p = p[:, None]
        q_dec = q_dec[None]
        lo, hi = ref.lo, ref.hi
        boxed = np.zeros(self.kin.n, dtype=bool)
        rate_box = self.cfg["rate_box"] if rate_box is None else rate_box
        if rate_box != "none":
            # a part tracked now and in the previous frame; one that (re)appears starts free, like a cold start
            boxed = tracked & track["tracked"]
            if rate_box == "arms":  # the hands free: the limiter alone bounds them
                boxed &= self._arm_mask
            dt, q_prev = 1.0 / float(fps), track["q"]
            v_lo, v_hi = velocity_bounds(q_prev, track["v"], self._reach_limits if reach else self._box_limits, dt)
            lo = np.where(boxed, np.clip(q_prev + v_lo * dt, ref.lo, ref.hi), ref.lo)
            hi = np.where(boxed, np.clip(q_prev + v_hi * dt, ref.lo, ref.hi), ref.hi)
        # rows: the previous solution and the decoded pose in the box, and (escape) the decoded pose outside it;
        # one batched refinement for all of them
        escape = self.cfg["rate_box_escape"] if boxed.any() else 0.0
        lo, hi = np.stack([lo, lo, ref.lo]), np.stack([hi, hi, ref.hi])
        rows = [0, 1, 2] if escape > 0 else [0, 1]
        lo, hi = lo[rows], hi[rows]
        starts = np.clip(np.stack([track["q"], q_dec[0], q_dec[0]])[rows], lo, hi)
        n = len(rows)
        q0, pp = np.repeat(q_dec, n, 0), np.repeat(p, n, axis=1)
        goal = track.get("goal") if self.cfg["escape_mode"] == "goal" else None
        # the prior's weights from the previous solution's distance to this frame's decoded pose (one set for
        # every row, so that their costs compare); where a plan follows, the plan's metric fades it instead
        # (faded here as well, the lookahead's Quat rose 4 % on yumi and rmc-da; docs/retargeting.md)
        if planned:
            mu = np.full((n, self.kin.n), self._prior)
        else:
            mu = np.repeat(self._prior_weights(track["q"][None], q_dec), n, 0)
        if goal is not None and boxed.any():  # the boxed rows drift towards the better pose found last frame
            q0[:2], mu[:2] = goal, self.cfg["goal_prior"]
        kappa = float(self.cfg["accel_weight"]) * float(fps) ** 4  # a = (q − q_prev − v dt) / dt²
        if kappa > 0 and boxed.any():
            # the boxed rows' joints also pulled towards the constant-velocity prediction: with the prior, one
            # quadratic with the weighted mean of both anchors (the escape row is left free)
            pred = track["q"] + track["v"] / float(fps)
            m = np.where(boxed, kappa, 0.0)
            q0[:2] = (mu[:2] * q0[:2] + m * pred) / (mu[:2] + m)
            mu[:2] = mu[:2] + m
        first = ref.state(starts, q0, pp, mu)
        if self.cfg["gn_starts"] == "best":  # only the better boxed start (and the escape row) refined
            keep = [int(np.argmin(first["cost"][:2]))] + rows[2:]
            first, q0, pp, lo, hi = {k: v[keep] for k, v in first.items()}, q0[keep], pp[:, keep], lo[keep], hi[keep]
            mu = mu[keep]
        q, cost = ref.refine(q0, pp, self.cfg["gn_iters"], start=first, lo=lo, hi=hi, prior=mu,
                             max_iters=self.cfg["gn_max_iters"], tol=self.cfg["gn_tol"])
        n_box = len(q) - (1 if escape > 0 else 0)
        k = int(np.argmin(cost[:n_box]))
        goal = None
        if escape > 0 and cost[-1] < escape * cost[k]:  # outside the box (see above)
            if self.cfg["escape_mode"] == "goal":
                goal = q[-1]
            else:
                k, boxed = len(q) - 1, np.zeros_like(boxed)
        arm = ref.last_arm[k]
        v = np.where(boxed, (q[k] - track["q"]) * float(fps), 0.0)  # a free joint: at rest, as after a hold
        # the box held the arms back: the boxed solution costs more than bound_cost x the free one
        held_back = escape > 0 and boxed.any() and cost[k] > float(self.cfg["bound_cost"]) * cost[-1]
        bound = np.array([held_back and boxed[self.slices[part]].any() for part in ("left_arm", "right_arm")])
        return q[k], {"q": q[k], "v": v, "tracked": tracked, "prev": ref.prev_columns(arm, params), "goal": goal,
                      "bound": bound}

    def _task_start(self, q_dec: np.ndarray, params: np.ndarray) -> np.ndarray:
        """[N]: a cold start found as :class:`~dextele.retarget.ik.IKRetargeter` finds its own. The seeded random
        arm poses (the hands at the decoded pose) are refined by the loss alone, without the prior towards the
        decoded pose; each arm then takes the pose of lowest cost of its own terms. On an arm whose decoded and
        neutral poses both lie in another branch than the human's (unitree-h1's upper-arm and wrist rolls
        about π off on a walk), only such a start leads out of it; the prior then judges it against the other
        starts, so it is taken only where it is cheaper (docs/retargeting.md)."""
        ref = self.refiner
        rows = np.where(self._arm_mask, self._cold_random, q_dec)
        n = len(rows)
        q, _ = ref.refine(rows, np.repeat(params[:, None], n, 1), self.cfg["gn_cold_iters"], prior=np.zeros(n))
        out = q_dec.copy()
        for side, part in enumerate(("left_arm", "right_arm")):
            cost = ref.evaluate(q, np.repeat(ref.arm_only(params, side)[:, None], n, 1))[2]
            out[self.slices[part]] = q[int(np.argmin(cost)), self.slices[part]]
        return out

    def _tracked_joints(self, params: np.ndarray) -> np.ndarray:
        """[N] bool: joints of the parts present in a frame (its :meth:`~GaussNewtonRefiner.pack` column
        [P]); [N, T] for columns [P, T]."""
        return self._present_joints(self.refiner.part_valid(params))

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

    def _decode_frame(self, g) -> np.ndarray:
        """The decoded pose [N] of one frame's human graphs, for streaming.

        The encoder–decoder runs as a TorchScript trace of these same modules, made at the first frame (one
        per input shape and weight version). At batch 1 the time goes to Python and op dispatch rather than
        arithmetic, and the trace halves it (1.06 -> 0.55 ms on yumi; ``torch.export``'s module took 2.6 ms).
        The same modules compiled ahead of time by AOTInductor (:class:`~dextele.retarget.aot.CompiledNetwork`,
        compiled in the background and cached per machine) take 0.18 ms; the trace runs until that is ready.
        ``torch.jit.trace`` is deprecated in torch 2.13; if tracing fails or is gone, the modules run eagerly
        under ``inference_mode`` (0.8 ms).
        """
        modules = (id(self.encoder), id(self.decoder))
        if getattr(self, "_trace_params", (None,))[0] != modules:
            self._trace_params = (modules, [*self.encoder.parameters(), *self.decoder.parameters()])
        key = (modules, g.arm.shape, g.hand.shape, sum(p._version for p in self._trace_params[1]))
        if getattr(self, "_traced", (None,))[0] != key:
            traced = _trace(self.encoder, self.decoder, g.arm, g.hand)
            compiled = None
            if traced is not None and aot.enabled():
                module = _EncodeDecode(self.encoder, self.decoder).eval()
                compiled = aot.CompiledNetwork(module, (g.arm, g.hand), traced)
            self._traced = (key, traced, compiled)
        _, net, compiled = self._traced
        fast = compiled.runner((g.arm, g.hand)) if compiled is not None else None
        with torch.inference_mode():
            if fast is not None:
                q = fast(g.arm, g.hand)
            else:
                q = net(g.arm, g.hand) if net is not None else self.decoder(self.encoder(g.arm, g.hand))
        return q[0].double().numpy()

    def ready(self, timeout: float | None = None) -> bool | None:
        """Wait until the native code is compiled (at most ``timeout`` s in all; it is compiled in the
        background and used as soon as it is ready, so nothing else needs to wait): the refinement's
        (CasADi) and the streaming encoder–decoder's (:meth:`_decode_frame`; its compile starts here, on a
        synthetic frame, if no frame has been decoded yet). True when both run compiled, False when either
        does not (no compiler, ``DEXTELE_CODEGEN=0``, or not done in time), None without a refiner.
        Benchmarks call it so they time the path a long session runs."""
        import time

        if self.refiner is None:
            return None  # nothing to compile (the latent-adam inference)
        end = None if timeout is None else time.monotonic() + timeout

        def left():
            return None if end is None else max(0.0, end - time.monotonic())

        if getattr(self, "_traced", None) is None:
            self.warm_up()
        done = self.refiner.compiler.wait(left())
        compiled = self._traced[2]
        if compiled is None:
            return False
        # swap the package in now (checked on the frame it was made for), so the first timed frame runs it
        net = compiled.wait(left()) and compiled.check()
        return done and net

    # ---- streaming ---------------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Trace the encoder–decoder (:meth:`_decode_frame`) and run the Gauss–Newton refinement once, on a
        synthetic frame, so that the first live frame does not wait for them (about 0.5 s on yumi: the trace
        0.35 s); that frame also starts the encoder–decoder's compile in the background, or loads it from the
        cache (:mod:`dextele.retarget.aot`). The streaming state is untouched: the result of that frame is
        dropped."""
        from dextele.motion.synth import synthesize

        if self.refiner is None:  # the latent-adam streaming path runs the modules eagerly: nothing to set up
            return
        names = ("_track", "_lengths", "_ahead", "_sent", "_warm")
        kept = [getattr(self, name, None) for name in names]
        # the frame as a stream's first, with its own human lengths; with a lookahead, its window flushed
        self._track = self._lengths = self._sent = None
        self._ahead, self._warm = collections.deque(), {}
        try:
            self.step(synthesize(0.1, 30.0, seed=0, noise=0.0).frame(0))
            self.flush()
        finally:
            for name, value in zip(names, kept):
                setattr(self, name, value)

    def reset(self) -> None:
        """Forget the previous frame (the next :meth:`step` starts from the encoder alone)."""
        self._z_prev = self._e_prev = self._prev = self._z = self._opt = None
        self._track = None
        self._lengths = HumanLengths()  # the stream's human arm/hand lengths (the offline scale, causally)
        self._ahead = collections.deque()  # lookahead: the frames waiting for their command
        self._sent = None  # lookahead: (command, velocity) of the last frame emitted
        self._warm = {}  # lookahead: the window solver's last iterates (its warm start)

    @property
    def lag(self) -> int:
        """Frames between a :meth:`step`'s frame and its command's (the ``lookahead`` option)."""
        return int(self.cfg["lookahead"])

    def flush(self) -> np.ndarray:
        """The commands [k, N] of the frames still waiting for their lookahead at a stream's end, in order."""
        out = [self._emit() for _ in range(len(self._ahead))]
        return np.array(out).reshape(-1, self.kin.n)

    def _ahead_step(self, frame, q: np.ndarray, q_dec: np.ndarray, params: np.ndarray, empty: bool) -> np.ndarray:
        """Streaming with ``lookahead`` K: queue the frame's tracked pose ``q`` (tracked in the wider box of
        :meth:`_track_frame`'s ``reach``) and the plan's metric at it; once K frames follow the oldest, return its command
        (:meth:`_emit`), before that a row of NaN (no command yet). ``empty``: no part in the frame (every
        joint held)."""
        if empty:  # every joint held: only the prior's weight, no gradient
            H, g = self._prior * np.eye(self.kin.n)[None], np.zeros((1, self.kin.n))
        else:
            H, g = self._plan_weights(q[None], q_dec[None], params[:, None])
        self._ahead.append((q, q_dec, params, H[0], g[0], hold_mask(frame, self.motion_limits)[0], float(frame.fps)))
        if len(self._ahead) <= self.lag:
            return np.full(self.kin.n, np.nan)
        return self._emit()

    def _emit(self) -> np.ndarray:
        """The oldest queued frame's command: the window of queued frames planned as :meth:`_plan` plans a
        clip (the first step weighed at each frame's tracked pose, the next ones at the window's plan),
        continuing from the last command sent (its pose and velocity fixed), with ``lookahead_iters``
        iterations of the bounded solver per step. The command is within the motion limits from the last
        one, so the causal limiter after it passes it unchanged."""
        q, q_dec, params, H, g, hold, fps = (np.stack(a) for a in zip(*self._ahead))
        params, fps = params.T, float(fps[-1])
        start = self._sent
        for i in range(int(self.cfg["plan_iters"])):
            if i:
                H, g = self._plan_weights(q, q_dec, params)
            self._warm["shift"] = 0 if i else 1  # the last solve: the previous window's, or this one's
            q = smooth_trajectory(q, self.motion_limits, fps, hold, self._arm_metric(H, g), start=start,
                                  max_iters=int(self.cfg["lookahead_iters"]), warm=self._warm)
        out = q[0]
        # the first command of a stream at rest, as the motion limiter takes a first command
        self._sent = (out, np.zeros_like(out) if start is None else (out - start[0]) * fps)
        self._ahead.popleft()
        return out

    def step(self, frame) -> np.ndarray:
        """Retarget one frame (a one-frame Motion), warm-started from the previous call; returns q [N]."""
        if frame.T != 1:
            raise MotionError(f"step: frame has {frame.T} frames; expected a one-frame Motion (motion.frame(t))")
        if getattr(self, "_lengths", None) is None:
            self._lengths = HumanLengths()
        lengths = self._lengths.update(frame, self.kin)
        if self.refiner is not None:
            self._use_prior(streaming=True)
            params = self.refiner.pack(make_targets(frame, self.kin, lengths, as_numpy=True))
            valid = self.refiner.part_valid(params)
            if not self._present_joints(valid).any():
                # Nothing to track (the person out of the picture): every joint is held anyway (neutral here,
                # at its last command by the motion limiter), so the frame is not decoded or refined, and the
                # next frame with a part starts cold, as after reset() (docs/retargeting.md, "Missing data").
                self._track = None
                q = self._held(self.robot.neutral[None], valid)[0]
                return self._ahead_step(frame, q, q, params[:, 0], empty=True) if self.lag else q
            q_dec = self._decode_frame(human_graphs(frame))
            # with a lookahead the window is planned within the limits, and the tracker's box is what the
            # window's frames reach (docs/retargeting.md, "Streaming with a lookahead")
            q, self._track = self._track_frame(q_dec, params[:, 0], self._track, frame.fps, reach=bool(self.lag),
                                               planned=bool(self.lag))
            q = self._held(q[None], valid)[0]
            return self._ahead_step(frame, q, q_dec, params[:, 0], empty=False) if self.lag else q
        tg = make_targets(frame, self.kin, lengths)
        encode, decode = self.encoder, lambda z: self.decoder(z, per_joint=True)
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
        return self._held(q, self._target_valid(tg))[0]


class SAGGCNRetargeter(LatentRetargeter):
    """SAG-GCN: dual-stream spatial attention gated GCN encoder–decoder, trained on the paper's loss, with
    Gauss–Newton refinement of the decoded pose (v2; ``refine="latent-adam"``: the paper's latent
    optimisation).

    The refinement weights depart from the paper's loss where it traded the wrist orientation away on 5–6-DOF
    arms (docs/retargeting.md, "SAG-GCN v2"): orientation 300 instead of 100, arm-plane normal 30 instead
    of 1000, a shoulder-position term (300) for robots whose shoulder frame moves with the first joints, an
    elbow-position term (1000): the arm-plane normal alone placed the elbow worse and cost the wrist more,
    and the wrist position 3000 instead of 1000 (once offline planning no longer traded the orientation
    away at the motion limits, the wrist was the cheaper term to buy back).
    """

    name = "sag-gcn"
    looks_ahead = True
    architecture = (SAGEncoder, SAGDecoder)
    weights = SAG_WEIGHTS
    refine_weights = SAG_WEIGHTS | {"ee": 3000.0, "ori": 300.0, "norm": 30.0, "shoulder": 300.0, "elbow_pos": 1000.0}

    @staticmethod
    def loss_terms(loss, q, tg, seq=None, prev=None, state=None) -> dict:
        return loss.terms(q, tg, seq=seq, prev=prev, state=state)


class NLORetargeter(LatentRetargeter):
    """NLO baseline (Zhang et al. 2022): plain GCN encoder–decoder with latent optimisation."""

    name = "nlo"
    architecture = (GCNEncoder, GCNDecoder)
    weights = NLO_WEIGHTS
    # the baseline as published: latent Adam, no joint-rate term
    option_defaults = {"refine": "latent-adam", "rate_weight": 0.0}

    @staticmethod
    def loss_terms(loss, q, tg, seq=None, prev=None, state=None) -> dict:
        return loss.nlo_terms(q, tg, state=state)


class _EncodeDecode(torch.nn.Module):
    """Encoder then decoder, one module (what :func:`_trace` traces)."""

    def __init__(self, encoder, decoder):
        super().__init__()
        self.encoder, self.decoder = encoder, decoder

    def forward(self, arm: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(arm, hand))


def _trace(encoder, decoder, arm: torch.Tensor, hand: torch.Tensor):
    """A frozen TorchScript trace of encoder → decoder for inputs shaped like ``arm``/``hand``, checked against
    the eager modules on them; None when tracing fails or differs (the caller then runs them eagerly)."""
    import warnings

    net = _EncodeDecode(encoder, decoder).eval()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the branches on shapes are fixed for these shapes, which is what the trace is made for
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.freeze(torch.jit.trace(net, (arm, hand), check_trace=False))
            if not torch.allclose(traced(arm, hand), net(arm, hand), atol=1e-6, rtol=1e-5):
                return None
        return traced
    except (AttributeError, RuntimeError, TypeError, ValueError):  # AttributeError: a torch without torch.jit
        return None
