"""The ``ik`` baseline: per-frame kinematic retargeting (the kinematics-based approach the paper compares to).

Each frame is solved on its own, warm-started from the previous frame's solution:

* **Arms** -- placo's QP-based inverse kinematics on the robot's URDF (floating base fixed, every joint
  outside the arm masked), one solver per side, with four soft tasks:

  - wrist position: the robot's ``wrist`` frame at the mapped human wrist;
  - hand orientation: the robot hand frame ``R_root_wrist @ R_wrist_hand`` (``R_wrist_hand`` from the
    descriptor's ``hand_rotation_rpy``) equal to the human hand orientation;
  - elbow direction: the robot's ``elbow`` frame on the human shoulder→elbow ray, at the robot's own
    shoulder–elbow distance;
  - shoulder position: the robot's ``shoulder`` frame at the mapped shoulder (the mapping anchors it at the
    robot's neutral shoulder; matters for robots whose shoulder frame moves with the first joints, e.g. YuMi);

  plus a joints task towards the previous frame's solution (regularisation to the previous frame) and a
  weak posture task towards the robot's neutral pose (resolves redundancy). Joint limits are hard QP
  constraints (``robot.limits``, descriptor-tightened). A cold start (first frame, or after
  :meth:`IKRetargeter.reset`) tries the neutral pose and ``restarts`` random configurations and keeps the
  lowest cost.
* **Hands** -- damped least squares over the Pinocchio model of :class:`~dextele.robot.kinematics.RobotKinematics`,
  in the actuated hand joints, through the actuated→model map ``theta = A q + b``, so mimic joints follow
  their drivers exactly (placo has no coupling with an offset). The residuals are fingertip vectors
  expressed in the hand frame: wrist→tip of every finger the descriptor lists, and thumb tip→other tips.
  They do not depend on the arm. Box limits are handled by freezing joints that a step pushes outward.
* **Rates** -- a warm-started frame moves every joint at most ``v_max / fps`` (``robot.max_velocity``) from
  the previous frame's solution: velocity limits are hard constraints of the arms' QP and narrow the hands'
  box (option ``rate_limits``). The low-pass below keeps that bound (it averages steps).
* **Smoothing** -- besides the previous-frame regularisation, a first-order low-pass with cutoff
  ``cutoff_hz``: causal in :meth:`IKRetargeter.step`, zero-phase (forward then backward) in
  :meth:`IKRetargeter.retarget`, so offline output has no lag.

Missing data: a part (arm or hand of a side) whose targets are missing in a frame (NaN, see
:class:`dextele.motion.Motion`) holds its **last valid solution**; before the first valid frame it holds
the robot's **neutral pose** (:attr:`dextele.robot.Robot.neutral`). Arm and hand of a side are judged
separately: the hand needs only that side's hand points (its residuals are in the hand frame), so it is
retargeted whenever they are present, with or without the arm -- hand-only recordings (e.g. GRAB-style
mocap, DexYCB) move the fingers while the arm holds. Without the arm the hand orientation comes from the
hand points (:func:`~dextele.motion.skeleton.hand_frames`), as it does whenever the orientation is missing.
A missing hand orientation alone drops only the arm's orientation task. The output is always within
``robot.limits``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dextele import hookimpl
from dextele.errors import RetargetError, first_line, require
from dextele.geometry import quat_to_matrix, rotation_angle
from dextele.motion.mapping import HumanLengths
from dextele.motion.skeleton import hand_frames
from dextele.progress import advance
from dextele.retarget.base import Retargeter
from dextele.robot import Robot
from dextele.robot.schema import FINGERS, SIDES
from dextele.robot.urdf_file import urdf_without_meshes

# Iterations stop when a step lowers the cost by less than this fraction.
_COST_RTOL = 1e-6

# MediaPipe indices of the fingertips (motion v1 hand order).
TIP_INDEX = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}


@dataclass
class FrameTargets:
    """Targets of one frame in the robot's root frame; NaN entries mean "missing".

    Attributes:
        arm_pos: Per side, [3, 3] shoulder, elbow, wrist positions [m].
        hand_quat: Per side, [4] hand orientation ``x, y, z, w`` (the human hand frame, docs/frames.md).
        hand_pos: Per side, [21, 3] hand joint positions [m], MediaPipe order.
    """

    arm_pos: dict[str, np.ndarray] = field(default_factory=dict)
    hand_quat: dict[str, np.ndarray] = field(default_factory=dict)
    hand_pos: dict[str, np.ndarray] = field(default_factory=dict)

    @staticmethod
    def _given(x) -> bool:
        return x is not None and bool(np.all(np.isfinite(x)))

    def arm(self, side: str) -> np.ndarray | None:
        """[3, 3] arm positions of ``side`` or None when missing."""
        x = self.arm_pos.get(side)
        return np.asarray(x, dtype=float) if self._given(x) else None

    def hand_rotation(self, side: str) -> np.ndarray | None:
        """[3, 3] ``R_root_hand`` of ``side`` or None when missing."""
        x = self.hand_quat.get(side)
        return quat_to_matrix(np.asarray(x, dtype=float)) if self._given(x) and np.linalg.norm(x) > 1e-9 else None

    def hand(self, side: str) -> np.ndarray | None:
        """[21, 3] hand points of ``side`` or None when missing."""
        x = self.hand_pos.get(side)
        return np.asarray(x, dtype=float) if self._given(x) else None


class _ArmSolver:
    """placo IK of one arm: wrist position + hand orientation + elbow direction, limits as hard constraints."""

    def __init__(self, owner: "IKRetargeter", placo_robot, side: str):
        placo = require("placo", "ik")
        self.owner = owner
        robot = owner.robot
        d = robot.descriptor
        self.side = side
        self.robot = placo_robot
        self.joints = d.arm_joints(side)
        self.index = [d.actuated_joints.index(j) for j in self.joints]
        self.limits = robot.limits[self.index]
        frames = d.arms[side].frames
        self.f_shoulder, self.f_elbow, self.f_wrist = frames.shoulder, frames.elbow, frames.wrist
        self.R_wrist_hand = d.arms[side].R_wrist_hand
        self.neutral = robot.neutral[self.index]
        self.max_velocity = robot.max_velocity[self.index]
        self.continuous = owner.continuous[self.index]

        self.solver = placo.KinematicsSolver(placo_robot)
        self.solver.mask_fbase(True)
        self.solver.enable_joint_limits(True)
        for name in placo_robot.joint_names():
            if name not in self.joints:
                self.solver.mask_dof(name)
        o = owner.options
        self.w_pos, self.w_ori, self.w_elbow = o["wrist_weight"], o["orientation_weight"], o["elbow_weight"]
        self.t_wrist = self.solver.add_position_task(self.f_wrist, np.zeros(3))
        self.t_wrist.configure(f"{side}_wrist", "soft", self.w_pos)
        self.t_ori = self.solver.add_orientation_task(self.f_wrist, np.eye(3))
        self.t_ori.configure(f"{side}_orientation", "soft", self.w_ori)
        self.t_elbow = self.solver.add_position_task(self.f_elbow, np.zeros(3))
        self.t_elbow.configure(f"{side}_elbow", "soft", self.w_elbow)
        self.w_shoulder = o["shoulder_weight"]
        self.t_shoulder = self.solver.add_position_task(self.f_shoulder, np.zeros(3))
        self.t_shoulder.configure(f"{side}_shoulder", "soft", self.w_shoulder)
        self.t_prev = self.solver.add_joints_task()
        self.t_posture = self.solver.add_joints_task()
        self.t_posture.set_joints(dict(zip(self.joints, self.neutral.tolist())))
        self.t_posture.configure(f"{side}_posture", "soft", o["posture_weight"])
        self.solver.add_regularization_task(1e-8)

    # ---- state -------------------------------------------------------------------------------------
    def set_q(self, q: np.ndarray) -> None:
        for name, value in zip(self.joints, q):
            self.robot.set_joint(name, float(value))
        self.robot.update_kinematics()

    def get_q(self) -> np.ndarray:
        return np.array([self.robot.get_joint(name) for name in self.joints])

    def _position(self, frame: str) -> np.ndarray:
        return self.robot.get_T_world_frame(frame)[:3, 3]

    def _elbow_target(self, arm: np.ndarray) -> np.ndarray:
        """Point on the human shoulder→elbow ray at the robot's current shoulder–elbow distance."""
        direction = arm[1] - arm[0]
        norm = np.linalg.norm(direction)
        p_shoulder, p_elbow = self._position(self.f_shoulder), self._position(self.f_elbow)
        if norm < 1e-9:
            return p_elbow
        return p_shoulder + direction / norm * np.linalg.norm(p_elbow - p_shoulder)

    def cost(self, arm: np.ndarray, R_root_wrist: np.ndarray | None) -> float:
        """Weighted squared task error at the current state (positions [m], angle [rad])."""
        c = self.w_pos * np.sum((self._position(self.f_wrist) - arm[2]) ** 2)
        c += self.w_elbow * np.sum((self._position(self.f_elbow) - self._elbow_target(arm)) ** 2)
        c += self.w_shoulder * np.sum((self._position(self.f_shoulder) - arm[0]) ** 2)
        if R_root_wrist is not None:
            R = self.robot.get_T_world_frame(self.f_wrist)[:3, :3]
            c += self.w_ori * float(rotation_angle(R_root_wrist, R) ** 2)
        return float(c)

    # ---- solve -------------------------------------------------------------------------------------
    def solve(self, q0: np.ndarray, arm: np.ndarray, R_root_hand: np.ndarray | None,
              q_prev: np.ndarray | None, dt: float | None = None) -> tuple[np.ndarray, float]:
        """Iterate the QP from ``q0``.

        Args:
            q0: [n] start configuration (warm start).
            arm: [3, 3] shoulder, elbow, wrist targets [m], root frame.
            R_root_hand: [3, 3] target hand orientation, or None to drop the orientation task.
            q_prev: [n] previous frame's solution for the regularisation task, or None (cold start).
            dt: Frame period [s]: with ``q_prev``, the joints' velocity limits are hard QP constraints; each
                iteration may use what is left of the frame's budget ``v_max dt`` (the share left to the
                joint that has used most of its own), so the frame's step stays within ``v_max dt``. None: no
                rate constraint.

        Returns:
            The solution [n] (within limits) and its cost.
        """
        o = self.owner.options
        R_root_wrist = None if R_root_hand is None else R_root_hand @ self.R_wrist_hand.T
        self.t_wrist.target_world = arm[2]
        self.t_shoulder.target_world = arm[0]
        self.t_ori.configure(f"{self.side}_orientation", "soft", self.w_ori if R_root_wrist is not None else 0.0)
        if R_root_wrist is not None:
            self.t_ori.R_world_frame = R_root_wrist
        if q_prev is None:
            self.t_prev.configure(f"{self.side}_previous", "soft", 0.0)
        else:
            self.t_prev.set_joints(dict(zip(self.joints, q_prev.tolist())))
            self.t_prev.configure(f"{self.side}_previous", "soft", o["previous_weight"])
        rate = q_prev is not None and dt is not None and dt > 0
        self.solver.enable_velocity_limits(rate)
        budget = self.max_velocity * dt if rate else None  # [rad] per joint for this frame
        self.set_q(q0)
        q = q0.copy()
        cost = self.cost(arm, R_root_wrist)
        for _ in range(o["max_iterations"]):
            if rate:  # what is left of the frame's budget: the most-used joint's remaining share, for all
                left = 1.0 - float(np.max(np.abs(q - q_prev) / budget))
                if left <= 1e-6:
                    break
                self.solver.dt = left * dt
            self.t_elbow.target_world = self._elbow_target(arm)
            try:
                self.solver.solve(True)
            except RuntimeError as exc:  # placo's QP failed (e.g. infeasible); no partial result to keep
                raise RetargetError(f"ik: {self.side} arm: the QP solver failed ({first_line(exc)}) for wrist target "
                                    f"{np.round(arm[2], 4).tolist()} m; expected reachable, finite targets") from None
            self.robot.update_kinematics()
            q_new = self.get_q()
            step = np.max(np.abs(q_new - q))
            cost_new = self.cost(arm, R_root_wrist)
            q = q_new
            if step < o["tolerance"] or abs(cost - cost_new) <= _COST_RTOL * cost:
                break
            cost = cost_new
        q = np.clip(np.where(self.continuous, wrap_angle(q), q), self.limits[:, 0], self.limits[:, 1])
        self.set_q(q)
        return q, self.cost(arm, R_root_wrist)


class _HandSolver:
    """Damped least squares on fingertip vectors (hand frame) over the actuated hand joints of one side."""

    def __init__(self, owner: "IKRetargeter", side: str):
        import pinocchio

        from dextele.robot.kinematics import TorchFK

        self.pin = pinocchio
        robot, kin = owner.robot, owner.kin
        d = robot.descriptor
        self.owner = owner
        self.model = kin.model
        self.data = kin.model.createData()
        self.kin = kin
        self.index = [d.actuated_joints.index(j) for j in d.hand_joints(side)]
        self.limits = robot.limits[self.index]
        self.max_velocity = robot.max_velocity[self.index]
        self.neutral = robot.neutral[self.index]
        arm = d.arms[side]
        self.R_wrist_hand = arm.R_wrist_hand
        self.f_wrist = TorchFK.frame_id(self.model, arm.frames.wrist)
        fingers = [f for f in FINGERS if f in d.hands[side].fingers]
        self.tips = [TorchFK.frame_id(self.model, d.hands[side].fingers[f].tip) for f in fingers]
        self.human_tips = [TIP_INDEX[f] for f in fingers]
        self.thumb = 0 if fingers[0] == "thumb" else None
        # d theta / d q restricted to the hand joints, rows in Pinocchio's velocity order.
        A_v = np.zeros((self.model.nv, kin.n))
        for j in range(1, self.model.njoints):
            A_v[self.model.joints[j].idx_v] = kin.A[j - 1]
        self.dtheta_dq = A_v[:, self.index]
        # theta -> Pinocchio configuration: one-DOF joints copy theta, continuous ones store cos/sin.
        nq1 = [j for j in range(1, self.model.njoints) if self.model.joints[j].nq == 1]
        nq2 = [j for j in range(1, self.model.njoints) if self.model.joints[j].nq == 2]
        self._theta1, self._q1 = np.array(nq1, dtype=int) - 1, np.array([self.model.joints[j].idx_q for j in nq1], dtype=int)
        self._theta2, self._q2 = np.array(nq2, dtype=int) - 1, np.array([self.model.joints[j].idx_q for j in nq2], dtype=int)

    def _configuration(self, q_full: np.ndarray) -> np.ndarray:
        """Pinocchio configuration (nq) of actuated ``q_full`` [N] (as ``RobotKinematics.pin_configuration``)."""
        theta = self.kin.A @ q_full + self.kin.b
        out = np.empty(self.model.nq)
        out[self._q1] = theta[self._theta1]
        out[self._q2] = np.cos(theta[self._theta2])
        out[self._q2 + 1] = np.sin(theta[self._theta2])
        return out

    def _vectors(self, tips: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """[K, 3] residual vectors from tip positions [F, 3] (wrist→tip, then thumb→other tips)."""
        vecs = [tips - origin]
        if self.thumb is not None and len(tips) > 1:
            vecs.append(tips[1:] - tips[0])
        return np.concatenate(vecs)

    def human_vectors(self, points: np.ndarray, R_root_hand: np.ndarray) -> np.ndarray:
        """[K, 3] target vectors in the hand frame from hand points [21, 3]."""
        return self._vectors(points[self.human_tips], points[0]) @ R_root_hand

    def robot_vectors(self, q_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Robot vectors [K, 3] in the robot hand frame and their Jacobian [3K, n_hand]."""
        pin = self.pin
        pin.computeJointJacobians(self.model, self.data, self._configuration(q_full))
        pin.updateFramePlacements(self.model, self.data)
        R_root_hand = self.data.oMf[self.f_wrist].rotation @ self.R_wrist_hand
        origin = self.data.oMf[self.f_wrist].translation
        tips = np.stack([self.data.oMf[f].translation for f in self.tips])
        J_tips = np.stack([
            pin.getFrameJacobian(self.model, self.data, f, pin.LOCAL_WORLD_ALIGNED)[:3] @ self.dtheta_dq
            for f in self.tips])  # [F, 3, n_hand]; the wrist does not move with the hand joints
        J = [J_tips]
        if self.thumb is not None and len(self.tips) > 1:
            J.append(J_tips[1:] - J_tips[0])
        J = np.concatenate(J)  # [K, 3, n]
        vecs = self._vectors(tips, origin) @ R_root_hand
        J = np.einsum("ji,kjn->kin", R_root_hand, J)
        return vecs, J.reshape(-1, J.shape[-1])

    def solve(self, q_full: np.ndarray, points: np.ndarray, R_root_hand: np.ndarray,
              q_prev: np.ndarray | None, dt: float | None = None) -> np.ndarray:
        """Hand joints [n_hand] matching the human fingertip vectors, starting from ``q_full`` [N].

        Levenberg-Marquardt: a step is kept only if it lowers the cost, otherwise the damping grows. With
        ``q_prev`` and a frame period ``dt`` [s], the box is narrowed to ``q_prev ± v_max dt`` (the joints'
        velocity limits).
        """
        o = self.owner.options
        target = self.human_vectors(points, R_root_hand).reshape(-1)
        q_full = q_full.copy()
        q = q_full[self.index].copy()
        w_prev = 0.0 if q_prev is None else o["previous_weight"]
        q_ref = q if q_prev is None else q_prev
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        if q_prev is not None and dt is not None and dt > 0:
            reach = self.max_velocity * dt
            lo, hi = np.maximum(lo, q_prev - reach), np.minimum(hi, q_prev + reach)
            q = np.clip(q, lo, hi)
        eye = np.eye(len(q))

        def evaluate(q_hand):
            q_full[self.index] = q_hand
            vecs, J = self.robot_vectors(q_full)
            r = vecs.reshape(-1) - target
            return 0.5 * (r @ r + w_prev * np.sum((q_hand - q_ref) ** 2)), r, J

        cost, r, J = evaluate(q)
        damping = o["hand_damping"]
        for _ in range(o["max_iterations"]):
            grad = J.T @ r + w_prev * (q - q_ref)
            dq = _box_step(J.T @ J + (w_prev + damping) * eye, grad, q, lo, hi)
            q_new = np.clip(q + dq, lo, hi)
            step = np.max(np.abs(q_new - q)) if len(q) else 0.0
            if step < o["tolerance"]:
                break
            cost_new, r_new, J_new = evaluate(q_new)
            if cost_new <= cost:
                converged = cost - cost_new <= _COST_RTOL * cost
                q, cost, r, J = q_new, cost_new, r_new, J_new
                damping = max(damping / 3.0, o["hand_damping"])
                if converged:
                    break
            else:
                damping *= 4.0
                if damping > 1e4:
                    break
        return q


def _box_step(H: np.ndarray, grad: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Newton step ``-H^-1 grad`` with the joints that sit on a limit and would leave it frozen at zero."""
    free = np.ones(len(q), dtype=bool)
    dq = np.zeros(len(q))
    while free.any():
        dq[:] = 0.0
        dq[free] = np.linalg.solve(H[np.ix_(free, free)], -grad[free])
        blocked = free & (((q <= lo) & (dq < 0)) | ((q >= hi) & (dq > 0)))
        if not blocked.any():
            break
        free &= ~blocked
    return dq


class IKRetargeter(Retargeter):
    """Per-frame kinematic retargeting (the ``ik`` method). See the module docstring for the tasks.

    Options (keyword arguments, all optional):
        wrist_weight: Weight of the wrist position task [1/m²] (default 1).
        orientation_weight: Weight of the hand orientation task [1/rad²] (default 0.1).
        elbow_weight: Weight of the elbow direction task [1/m²] (default 0.3).
        shoulder_weight: Weight of the shoulder position task [1/m²] (default 0.3).
        previous_weight: Regularisation to the previous frame's solution [1/rad²] (default 1e-3).
        posture_weight: Pull towards the neutral pose [1/rad²] (default 1e-7).
        hand_damping: Levenberg damping of the hand least squares (default 1e-4).
        cutoff_hz: Low-pass cutoff [Hz]; 0 disables the filter (default 8).
        max_iterations: Solver iterations per frame (default 30).
        tolerance: Stop when no joint moves more than this in an iteration [rad] (default 1e-5).
        restarts: Random starts tried on a cold start, besides the neutral pose (default 16).
        seed: Seed of those random starts (default 0).
        rate_limits: Keep each frame's step within the joints' velocity limits (``robot.max_velocity``):
            hard velocity constraints in the arms' QP (placo), a narrowed box for the hands (default True).
            The motion limiter that follows every method then rarely has to act, and a 7-DOF arm uses its
            redundancy instead of lagging one joint.
    """

    name = "ik"
    DEFAULTS = {
        "wrist_weight": 1.0, "orientation_weight": 0.1, "elbow_weight": 0.3, "shoulder_weight": 0.3, "previous_weight": 1e-3,
        "posture_weight": 1e-7, "hand_damping": 1e-4, "cutoff_hz": 8.0, "max_iterations": 30,
        "tolerance": 1e-5, "restarts": 16, "seed": 0, "rate_limits": True,
    }

    def __init__(self, robot: Robot, **options):
        unknown = sorted(set(options) - set(self.DEFAULTS) - {"checkpoint"})
        if unknown:
            raise RetargetError(f"ik: unknown option {unknown[0]!r}; available: {', '.join(self.DEFAULTS)}")
        super().__init__(robot, **options)
        self.options = {**self.DEFAULTS, **{k: v for k, v in options.items() if k in self.DEFAULTS}}
        placo = require("placo", "ik")
        from dextele.robot.kinematics import kinematics_of

        self.kin = kinematics_of(robot)
        d = robot.descriptor
        self.slices = d.joint_slices()
        self.limits = robot.limits
        self.neutral = robot.neutral
        # IK needs only the kinematics: placo gets the URDF without meshes, so none has to resolve or load
        self._placo = placo.RobotWrapper(str(robot.urdf_path), placo.Flags.ignore_collisions,
                                         urdf_without_meshes(robot.urdf_path))
        model_joints = set(self.kin.model.names)
        for name in self._placo.joint_names():
            if name not in model_joints:  # locked in the kinematic model at zero (pin.neutral)
                self._placo.set_joint(name, 0.0)
        arm_joints = set(d.arm_joints("left") + d.arm_joints("right"))
        self.continuous = np.array([robot.urdf_info.joints[j].type == "continuous" for j in d.actuated_joints])
        for name, (lo, hi), cont, v_max in zip(d.actuated_joints, self.limits, self.continuous, robot.max_velocity):
            if name in arm_joints and not cont:  # placo has no position limits on continuous joints
                self._placo.set_joint_limits(name, float(lo), float(hi))
            if name in arm_joints:
                self._placo.set_velocity_limit(name, float(v_max))
        self._placo.update_kinematics()
        self.arms = {side: _ArmSolver(self, self._placo, side) for side in SIDES}
        self.hands = {side: _HandSolver(self, side) for side in SIDES} if d.has_hands else {}
        self._rng = np.random.default_rng(self.options["seed"])
        self.reset()

    # ---- streaming state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution, the held parts and the filter state (the next frame starts cold)."""
        self._q = self.neutral.copy()  # last raw solution (held parts keep their value)
        self._solved = {part: False for part in self.slices}  # whether the part has had a valid frame
        self._filtered: np.ndarray | None = None
        self._rng = np.random.default_rng(self.options["seed"])
        self._lengths = HumanLengths()  # the stream's human arm/hand lengths (the offline scale, causally)

    def solve_frame(self, targets: FrameTargets, fps: float | None = None) -> np.ndarray:
        """Raw IK of one frame (no low-pass), warm-started from and updating the streaming state.

        Args:
            targets: The frame's targets in the robot's root frame.
            fps: Frame rate [Hz]; with the ``rate_limits`` option, a warm-started part moves at most
                ``v_max / fps`` per joint from its previous solution. None: no rate constraint.

        Returns:
            q [N] within the limits; missing parts hold their last valid value (neutral before any).
        """
        dt = 1.0 / fps if self.options["rate_limits"] and fps and fps > 0 else None
        q = self._q.copy()
        for side in SIDES:
            part = f"{side}_arm"
            arm = targets.arm(side)
            if arm is None:
                continue
            R_hand = targets.hand_rotation(side)
            solver, s = self.arms[side], self.slices[part]
            if self._solved[part]:
                q[s], _ = solver.solve(q[s], arm, R_hand, q_prev=self._q[s], dt=dt)
            else:
                q[s] = self._cold_arm(solver, arm, R_hand)
            self._solved[part] = True
        for side, solver in self.hands.items():
            part = f"{side}_hand"
            points = targets.hand(side)
            if points is None:
                continue
            R_hand = targets.hand_rotation(side)
            if R_hand is None:
                R_hand = hand_frames(points[None])[0]
                if not np.all(np.isfinite(R_hand)):
                    continue
            s = self.slices[part]
            q[s] = solver.solve(q, points, R_hand, q_prev=self._q[s] if self._solved[part] else None, dt=dt)
            self._solved[part] = True
        self._q = self._within_limits(q)
        return self._q.copy()

    def _cold_arm(self, solver: _ArmSolver, arm: np.ndarray, R_hand: np.ndarray | None) -> np.ndarray:
        lo, hi = solver.limits[:, 0], solver.limits[:, 1]
        starts = [solver.neutral] + [self._rng.uniform(lo, hi) for _ in range(self.options["restarts"])]
        best, best_cost = None, np.inf
        for q0 in starts:
            q, cost = solver.solve(q0, arm, R_hand, q_prev=None)
            if cost < best_cost - 1e-12:
                best, best_cost = q, cost
        solver.set_q(best)
        return best

    def _alpha(self, fps: float) -> float:
        cutoff = float(self.options["cutoff_hz"])
        if cutoff <= 0 or not fps or fps <= 0:
            return 1.0
        return float(1.0 - np.exp(-2.0 * np.pi * cutoff / fps))

    # ---- the Retargeter contract ---------------------------------------------------------------------
    def solve_targets(self, frames: list[FrameTargets], fps: float) -> np.ndarray:
        """Offline IK of a clip's targets: per-frame solve, then the zero-phase low-pass.

        Args:
            frames: T per-frame targets (robot root frame).
            fps: Frame rate [Hz] (sets the filter constant).

        Returns:
            q [T, N] within the limits.
        """
        self.reset()
        raw = np.zeros((len(frames), self.kin.n))
        for t, f in enumerate(frames):
            raw[t] = self.solve_frame(f, fps)
            advance()
        alpha = self._alpha(fps)
        if alpha < 1.0 and len(raw) > 1:
            raw = _lowpass(_lowpass(raw, alpha, self.continuous)[::-1], alpha, self.continuous)[::-1]
        return self._within_limits(raw)

    def _within_limits(self, q: np.ndarray) -> np.ndarray:
        """Continuous joints wrapped into [-pi, pi), then everything clipped into the limits."""
        q = np.where(self.continuous, wrap_angle(q), q)
        return np.clip(q, self.limits[:, 0], self.limits[:, 1])

    def retarget(self, motion) -> np.ndarray:
        """Retarget a whole clip (see :meth:`Retargeter.retarget`); the streaming state is reset first."""
        return self.solve_targets(frame_targets(motion, self.kin), motion.fps)

    def step(self, frame) -> np.ndarray:
        """Retarget one frame (see :meth:`Retargeter.step`): warm-started IK, then the causal low-pass."""
        (targets,) = frame_targets(frame, self.kin, self._lengths.update(frame, self.kin))
        q = self.solve_frame(targets, frame.fps)
        if self._filtered is None:
            self._filtered = q
        else:
            self._filtered = _lowpass(np.stack([self._filtered, q]), self._alpha(frame.fps), self.continuous)[1]
        self._filtered = self._within_limits(self._filtered)
        return self._filtered.copy()


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Angles [rad] wrapped into [-pi, pi)."""
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi


def _lowpass(x: np.ndarray, alpha: float, circular: np.ndarray) -> np.ndarray:
    """Causal first-order filter along axis 0: ``y_t = y_{t-1} + alpha (x_t - y_{t-1})``.

    Args:
        x: [T, N] signal.
        alpha: Filter constant in (0, 1].
        circular: [N] columns that are angles of continuous joints (differences taken modulo 2 pi).
    """
    y = np.empty_like(x)
    y[0] = x[0]
    for t in range(1, len(x)):
        diff = x[t] - y[t - 1]
        y[t] = y[t - 1] + alpha * np.where(circular, wrap_angle(diff), diff)
    return y


def frame_targets(motion, kin, human_lengths: dict | None = None) -> list[FrameTargets]:
    """Per-frame targets of a motion mapped into the robot's root frame.

    Args:
        motion: A :class:`dextele.motion.Motion` (torso frame).
        kin: The robot's kinematics.
        human_lengths: Passed to ``map_to_robot`` (a stream's running lengths).

    Returns:
        T :class:`FrameTargets` from :func:`dextele.motion.mapping.map_to_robot`; missing parts are left out.
        A frame's hand points are given whenever the motion has that side's hand points, with or without
        its arm: the mapping places them at the mapped wrist, which needs the arm, so without the arm they
        are scaled the same way (``hand_scale``) and placed at the robot's neutral shoulder instead. The
        hand solver uses only vectors between hand points, which the placement does not change; the hand
        orientation then comes from the points (:func:`~dextele.motion.skeleton.hand_frames`).
    """
    from dextele.motion.mapping import map_to_robot

    mapped = map_to_robot(motion, kin, human_lengths)
    hand_present = {side: motion.valid(f"{side}_hand") for side in SIDES}
    hand_alone = {}  # hand points of frames without the arm, placed at the robot's neutral shoulder
    for side in SIDES:
        if (hand_present[side] & ~mapped.arm_valid[side]).any():
            hand = motion.hand_pos(side)
            hand_alone[side] = mapped.shoulder[side] + mapped.hand_scale[side] * (hand - hand[:, :1])
    frames = []
    for t in range(mapped.T):
        f = FrameTargets()
        for side in SIDES:
            if mapped.arm_valid[side][t]:
                f.arm_pos[side] = mapped.arm_pos[side][t]
                f.hand_quat[side] = mapped.hand_quat[side][t]
            if mapped.hand_valid[side][t]:
                f.hand_pos[side] = mapped.hand_pos[side][t]
            elif hand_present[side][t]:
                f.hand_pos[side] = hand_alone[side][t]
        frames.append(f)
    return frames


@hookimpl
def dextele_retarget_methods():
    """The ``ik`` retargeting method."""
    return {"ik": IKRetargeter}
