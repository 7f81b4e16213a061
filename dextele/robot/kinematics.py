"""Kinematics: a Pinocchio model (the source of truth) and a batched, differentiable torch FK built from it.

The Pinocchio model is parsed from the URDF and reduced to the actuated and mimic joints (every other
movable joint is locked at zero). Mimic joints are handled with a linear map from the actuated
configuration ``q`` [N] to the angles of the reduced model's joints, ``theta = A q + b``.

:class:`TorchFK` reproduces ``pin.forwardKinematics`` + ``pin.updateFramePlacements`` in torch. Joints are
evaluated level by level of the kinematic tree (all joints at the same depth in one batched product), so
a forward pass costs a few dozen tensor operations whatever the batch size.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import pinocchio as pin
import torch
from torch import nn

from dextele.errors import DescriptorError, KinematicsError, first_line
from dextele.robot.robot import Robot
from dextele.robot.schema import ARM_POINTS, FINGERS, SIDES

def kinematics_of(robot: Robot, dtype: torch.dtype | None = None) -> "RobotKinematics":
    """The :class:`RobotKinematics` of a robot, built once per dtype and kept in ``robot.derived``.

    Args:
        robot: The validated robot.
        dtype: Torch dtype of the FK buffers (default: torch's default dtype when first built).
    """
    cache = robot.derived.setdefault("kinematics", {})
    key = str(dtype)
    if key not in cache:
        cache[key] = RobotKinematics(robot, dtype=dtype)
    return cache[key]


_AXIS_OF_SHORTNAME = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


def _joint_axis_and_kind(jmodel) -> tuple[np.ndarray, str]:
    """Axis [3] and kind (``revolute`` or ``prismatic``) of a one-DOF Pinocchio joint model."""
    short = jmodel.shortname()
    if short.startswith("JointModelRevoluteUnaligned") or short.startswith("JointModelRevoluteUnboundedUnaligned"):
        return np.asarray(jmodel.extract().axis, dtype=float), "revolute"
    if short.startswith("JointModelPrismaticUnaligned"):
        return np.asarray(jmodel.extract().axis, dtype=float), "prismatic"
    for prefix, kind in (("JointModelRUB", "revolute"), ("JointModelR", "revolute"), ("JointModelP", "prismatic")):
        if short.startswith(prefix) and short[len(prefix):] in _AXIS_OF_SHORTNAME:
            return np.asarray(_AXIS_OF_SHORTNAME[short[len(prefix):]]), kind
    raise KinematicsError(f"joint type {short} is not supported; expected revolute, continuous or prismatic")


class RobotKinematics:
    """Pinocchio model of a robot's actuated joints, plus the torch FK of its named frames.

    Attributes:
        robot: The validated robot.
        model: Reduced Pinocchio model (actuated + mimic joints).
        joint_names: [N] actuated joints, in :attr:`RobotDescriptor.actuated_joints` order.
        A: [J, N] and b: [J] map from actuated ``q`` to the angles of the model's joints 1..J.
        frame_names: Frames the descriptor names (arm points, then finger frames), in :meth:`frame_index` order.
    """

    def __init__(self, robot: Robot, dtype: torch.dtype | None = None):
        self.robot = robot
        d = robot.descriptor
        self.joint_names = d.actuated_joints
        mimic = {m.joint: m for m in robot.mimic}
        keep = set(self.joint_names) | set(mimic)
        try:  # the URDF passed check_urdf; this catches what urdfdom still refuses, as one line
            full = pin.buildModelFromUrdf(str(robot.urdf_path))
            lock = [full.getJointId(name) for name in list(full.names)[1:] if name not in keep]
            self.model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        except (RuntimeError, ValueError) as exc:
            raise DescriptorError(f"{robot.urdf_path}: Pinocchio cannot build a model: "
                                  f"{first_line(exc)}; expected a URDF that urdfdom parses") from None
        self.data = self.model.createData()

        index = {name: i for i, name in enumerate(self.joint_names)}
        n_model = self.model.njoints - 1
        self.A = np.zeros((n_model, len(self.joint_names)))
        self.b = np.zeros(n_model)
        for j in range(1, self.model.njoints):
            name = self.model.names[j]
            row, gain, offset = name, 1.0, 0.0
            while row in mimic:  # a mimic may follow another mimic
                gain, offset = gain * mimic[row].multiplier, gain * mimic[row].offset + offset
                row = mimic[row].source
            if row not in index:
                raise KinematicsError(f"{robot.yaml_path}: joint {name!r} is neither actuated nor a mimic of one")
            self.A[j - 1, index[row]] = gain
            self.b[j - 1] = offset

        self.frame_names = self._descriptor_frames()
        self.fk = TorchFK(self.model, self.A, self.b, self.frame_names).to(dtype or torch.get_default_dtype())
        self.fk_pin = PinocchioFK(self)

    # ---- frames ---------------------------------------------------------------------------------
    def _descriptor_frames(self) -> list[str]:
        d = self.robot.descriptor
        names: list[str] = []
        for side in SIDES:
            names += [getattr(d.arms[side].frames, p) for p in ARM_POINTS]
        if d.hands:
            for side in SIDES:
                for finger in sorted(d.hands[side].fingers, key=FINGERS.index):
                    ff = d.hands[side].fingers[finger]
                    names += [ff.base, ff.middle, ff.tip]
        return list(dict.fromkeys(names))

    def frame_index(self, name: str) -> int:
        """Position of a descriptor frame in FK outputs."""
        return self.frame_names.index(name)

    # ---- configurations ---------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of actuated joints N."""
        return len(self.joint_names)

    def model_angles(self, q: np.ndarray) -> np.ndarray:
        """[J] angles of the reduced model's joints for actuated ``q`` [N]."""
        return self.A @ np.asarray(q, dtype=float) + self.b

    def pin_configuration(self, q: np.ndarray) -> np.ndarray:
        """Pinocchio configuration vector (nq) for actuated ``q`` [N] (continuous joints as cos/sin)."""
        if not hasattr(self, "_q_index"):
            one, cs = [], []  # (model joint, idx_q) of one-coordinate joints and of cos/sin ones
            for j in range(1, self.model.njoints):
                jm = self.model.joints[j]
                (one if jm.nq == 1 else cs).append((j - 1, jm.idx_q))
            self._q_index = tuple(np.array(x, dtype=int).reshape(-1, 2) for x in (one, cs))
        theta = self.model_angles(q)
        (j1, i1), (j2, i2) = self._q_index[0].T, self._q_index[1].T
        out = np.zeros(self.model.nq)
        out[i1] = theta[j1]
        out[i2], out[i2 + 1] = np.cos(theta[j2]), np.sin(theta[j2])
        return out

    def pin_fk(self, q: np.ndarray, frames: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Reference FK with Pinocchio.

        Args:
            q: [N] actuated configuration [rad | m].
            frames: Frame names (default :attr:`frame_names`).

        Returns:
            positions [F, 3] [m] and rotations [F, 3, 3] in the URDF root frame.
        """
        frames = self.frame_names if frames is None else frames
        pin.forwardKinematics(self.model, self.data, self.pin_configuration(q))
        pin.updateFramePlacements(self.model, self.data)
        ids = [self.fk.frame_id(self.model, f) for f in frames]
        pos = np.stack([self.data.oMf[i].translation for i in ids])
        rot = np.stack([self.data.oMf[i].rotation for i in ids])
        return pos, rot


class PinocchioFK:
    """The same map as :class:`TorchFK`, evaluated by Pinocchio, differentiable through its Jacobians.

    ``fk_pin(q)`` with ``q`` [B, N] returns positions [B, F, 3] and rotations [B, F, 3, 3] like
    :class:`TorchFK`; the backward pass uses the frame Jacobians (``LOCAL_WORLD_ALIGNED``), mapped through
    the mimic map ``A``. It loops over the batch in Python, so it is the fast choice for small batches
    (streaming, one frame at a time: a few hundred microseconds forward + backward) and
    :class:`TorchFK` the fast choice for training batches. Without a gradient to track it skips the
    Jacobians. No double backward.
    """

    def __init__(self, kin: "RobotKinematics", frames: Sequence[str] | None = None):
        """Args:
            kin: The robot's kinematics.
            frames: Frames to evaluate (default: ``kin.frame_names``, like ``kin.fk``).
        """
        self._kin = kin
        self.frame_names = list(kin.frame_names if frames is None else frames)
        self._frame_ids = [TorchFK.frame_id(kin.model, f) for f in self.frame_names]
        # Column of the Jacobian (velocity index) of each model joint, in joint order 1..J.
        v_index = [kin.model.joints[j].idx_v for j in range(1, kin.model.njoints)]
        self._A_v = np.zeros((kin.model.nv, kin.n))  # d v / d q_actuated
        self._A_v[v_index] = kin.A

    def __call__(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if q.dim() != 2 or q.shape[1] != self._kin.n:
            raise KinematicsError(f"PinocchioFK: q has shape {tuple(q.shape)}; expected [B, {self._kin.n}]")
        if not (torch.is_grad_enabled() and q.requires_grad):
            pos, rot = self.poses(q.detach().cpu().double().numpy())
            return torch.from_numpy(pos).to(q.dtype), torch.from_numpy(rot).to(q.dtype)
        return _PinocchioFKFunction.apply(q, self)

    def poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions [B, F, 3] and rotations [B, F, 3, 3] for ``q`` [B, N], without Jacobians."""
        kin, model, data = self._kin, self._kin.model, self._kin.data
        pos, rot = np.empty((q.shape[0], len(self._frame_ids), 3)), np.empty((q.shape[0], len(self._frame_ids), 3, 3))
        for b in range(q.shape[0]):
            pin.forwardKinematics(model, data, kin.pin_configuration(q[b]))
            pin.updateFramePlacements(model, data)
            for i, fid in enumerate(self._frame_ids):
                oMf = data.oMf[fid]
                pos[b, i], rot[b, i] = oMf.translation, oMf.rotation
        return pos, rot

    def evaluate(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions [B, F, 3], rotations [B, F, 3, 3] and actuated Jacobians [B, F, 6, N] for ``q`` [B, N]."""
        B, F = q.shape[0], len(self._frame_ids)
        pos, rot, jac_v = np.empty((B, F, 3)), np.empty((B, F, 3, 3)), np.empty((B, F, 6, self._kin.model.nv))
        for b in range(B):
            self._fill(q[b], self._frame_ids, pos[b], rot[b], jac_v[b])
        return pos, rot, jac_v @ self._A_v

    def frame_jacobians(self, q: np.ndarray, which) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions [K, 3], rotations [K, 3, 3] and actuated Jacobians [K, 6, N] (``LOCAL_WORLD_ALIGNED``)
        of the frames ``which`` (indices into :attr:`frame_names`) at one configuration ``q`` [N]."""
        fids = [self._frame_ids[i] for i in which]
        K = len(fids)
        pos, rot, jac_v = np.empty((K, 3)), np.empty((K, 3, 3)), np.empty((K, 6, self._kin.model.nv))
        self._fill(q, fids, pos, rot, jac_v)
        return pos, rot, jac_v @ self._A_v

    def _fill(self, q: np.ndarray, fids, pos, rot, jac_v) -> None:
        """Poses and model-velocity Jacobians of Pinocchio frames ``fids`` at ``q`` [N], into the arrays."""
        kin, model, data = self._kin, self._kin.model, self._kin.data
        pin.computeJointJacobians(model, data, kin.pin_configuration(q))
        pin.updateFramePlacements(model, data)
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        for i, fid in enumerate(fids):
            oMf = data.oMf[fid]
            pos[i], rot[i] = oMf.translation, oMf.rotation
            jac_v[i] = pin.getFrameJacobian(model, data, fid, world)


class _PinocchioFKFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q, fk: PinocchioFK):
        pos, rot, jac = fk.evaluate(q.detach().cpu().double().numpy())
        ctx.save_for_backward(torch.from_numpy(rot), torch.from_numpy(jac))
        ctx.out_dtype = q.dtype
        return torch.from_numpy(pos).to(q.dtype), torch.from_numpy(rot).to(q.dtype)

    @staticmethod
    def backward(ctx, grad_pos, grad_rot):
        rot, jac = ctx.saved_tensors
        grad = torch.zeros(jac.shape[0], jac.shape[-1], dtype=torch.float64)
        if grad_pos is not None:
            grad += torch.einsum("bfk,bfkn->bn", grad_pos.double(), jac[:, :, :3])
        if grad_rot is not None:
            # dR = [w]x R  =>  dL/dw = sum over columns c of R[:, c] x G[:, c]
            w = torch.linalg.cross(rot.transpose(-1, -2), grad_rot.double().transpose(-1, -2), dim=-1).sum(-2)
            grad += torch.einsum("bfk,bfkn->bn", w, jac[:, :, 3:])
        return grad.to(ctx.out_dtype), None


class TorchFK(nn.Module):
    """Batched differentiable forward kinematics of selected frames of a Pinocchio model.

    ``forward(q)`` maps actuated configurations ``q`` [B, N] to frame positions [B, F, 3] [m] and
    rotations [B, F, 3, 3] (frame-to-root), equal to Pinocchio's ``oMf``.
    """

    def __init__(self, model: pin.Model, A: np.ndarray, b: np.ndarray, frames: Sequence[str]):
        super().__init__()
        nj = model.njoints - 1
        axes, prismatic, R_place, p_place, parent, depth = [], [], [], [], [], [0]
        for j in range(1, model.njoints):
            axis, kind = _joint_axis_and_kind(model.joints[j])
            axes.append(axis / np.linalg.norm(axis))
            prismatic.append(kind == "prismatic")
            placement = model.jointPlacements[j]
            R_place.append(placement.rotation.copy())
            p_place.append(placement.translation.copy())
            parent.append(model.parents[j])
            depth.append(depth[model.parents[j]] + 1)
        self.frame_names = list(frames)
        fids = [self.frame_id(model, f) for f in frames]
        f_joint = [model.frames[i].parentJoint for i in fids]
        f_R = [model.frames[i].placement.rotation.copy() for i in fids]
        f_p = [model.frames[i].placement.translation.copy() for i in fids]

        # Buffers are built in float64 (Pinocchio's precision) and cast by ``.to(dtype)`` afterwards.
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
        self.register_buffer("A", t(A))
        self.register_buffer("b", t(b))
        self.register_buffer("axes", t(np.reshape(axes, (nj, 3))))
        self.register_buffer("prismatic", torch.as_tensor(prismatic, dtype=torch.bool))
        self.register_buffer("R_place", t(np.reshape(R_place, (nj, 3, 3))))
        self.register_buffer("p_place", t(np.reshape(p_place, (nj, 3))))
        self.register_buffer("f_R", t(np.reshape(f_R, (len(fids), 3, 3))))
        self.register_buffer("f_p", t(np.reshape(f_p, (len(fids), 3))))

        # Tree levels: joints 1..nj grouped by depth; the universe (joint 0) is level 0.
        levels: list[list[int]] = []
        for j in range(1, model.njoints):
            while len(levels) < depth[j]:
                levels.append([])
            levels[depth[j] - 1].append(j)
        self._levels = levels
        pos_in_level = {0: (0, 0)}
        for li, joints in enumerate(levels, start=1):
            for k, j in enumerate(joints):
                pos_in_level[j] = (li, k)
        self._level_joints = [torch.as_tensor([j - 1 for j in js]) for js in levels]
        self._level_parents = [torch.as_tensor([pos_in_level[parent[j - 1]][1] for j in js]) for js in levels]
        for li, js in enumerate(levels, start=1):
            assert all(pos_in_level[parent[j - 1]][0] == li - 1 for j in js)
        order = [pos_in_level[j] for j in range(model.njoints)]
        # Where each frame's parent joint sits after concatenating levels [universe, level1, level2, ...].
        offsets = np.cumsum([0, 1] + [len(js) for js in levels])
        self._frame_slot = torch.as_tensor([offsets[order[j][0]] + order[j][1] for j in f_joint])
        self.n_actuated = A.shape[1]
        self.parents = [0] + parent  # parent joint of each model joint (the universe, joint 0, is its own)
        self.frame_joints = f_joint  # parent joint of each frame

    @staticmethod
    def frame_id(model: pin.Model, name: str) -> int:
        """Pinocchio frame id of a link (BODY frame) or any frame called ``name``."""
        if model.existFrame(name, pin.FrameType.BODY):
            return model.getFrameId(name, pin.FrameType.BODY)
        if model.existFrame(name):
            return model.getFrameId(name)
        raise KinematicsError(f"frame {name!r} does not exist in the kinematic model")

    def joint_angles(self, q: torch.Tensor) -> torch.Tensor:
        """[B, J] model joint angles for actuated ``q`` [B, N] (mimic map applied)."""
        return q @ self.A.T + self.b

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Frame poses.

        Args:
            q: [B, N] actuated joint values [rad | m].

        Returns:
            positions [B, F, 3] [m] and rotations [B, F, 3, 3], root frame.
        """
        if q.dim() != 2 or q.shape[1] != self.n_actuated:
            raise KinematicsError(f"TorchFK: q has shape {tuple(q.shape)}; expected [B, {self.n_actuated}]")
        theta = self.joint_angles(q)  # [B, J]
        # Joint motion for every joint at once: rotation about the axis, or translation along it.
        ax = self.axes  # [J, 3]
        c, s = torch.cos(theta)[..., None, None], torch.sin(theta)[..., None, None]
        K = _skew(ax)  # [J, 3, 3]
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        R_motion = eye + s * K + (1 - c) * (K @ K)  # Rodrigues, [B, J, 3, 3]
        if bool(self.prismatic.any()):
            R_motion = torch.where(self.prismatic[None, :, None, None], eye, R_motion)
            p_motion = torch.where(self.prismatic[None, :, None], theta[..., None] * ax, torch.zeros_like(ax))
            p_local = self.p_place + _rotate(self.R_place, p_motion)
        else:
            p_local = self.p_place.expand(q.shape[0], -1, -1)
        R_local = _matmul3(self.R_place, R_motion)  # [B, J, 3, 3], placement * motion

        B = q.shape[0]
        Rs = [eye.expand(B, 1, 3, 3)]
        ps = [torch.zeros(B, 1, 3, dtype=q.dtype, device=q.device)]
        for joints, parents in zip(self._level_joints, self._level_parents):
            R_par, p_par = Rs[-1].index_select(1, parents), ps[-1].index_select(1, parents)
            Rs.append(_matmul3(R_par, R_local.index_select(1, joints)))
            ps.append(p_par + _rotate(R_par, p_local.index_select(1, joints)))
        R_all, p_all = torch.cat(Rs, dim=1), torch.cat(ps, dim=1)
        R_j, p_j = R_all.index_select(1, self._frame_slot), p_all.index_select(1, self._frame_slot)
        return p_j + _rotate(R_j, self.f_p), _matmul3(R_j, self.f_R)


def _matmul3(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Broadcast product of 3x3 matrices [..., 3, 3] as elementwise sums (faster than bmm for 3x3)."""
    return (A[..., :, :, None] * B[..., None, :, :]).sum(-2)


def _rotate(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R @ v`` for rotations [..., 3, 3] and vectors [..., 3]."""
    return (R * v[..., None, :]).sum(-1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] cross-product matrices of vectors [..., 3]."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def estimate_hand_rotation(kin: RobotKinematics, side: str, q: np.ndarray | None = None) -> np.ndarray:
    """``R_wrist_hand`` [3, 3] that makes the robot's hand frame follow the human hand frame convention.

    The human hand frame (``docs/frames.md``) has x from the wrist to the middle-finger knuckle and y from
    the pinky knuckle towards the index knuckle. On the robot the knuckles are the origins of the fingers'
    ``base`` links (which do not move with their own joint), and the wrist is the origin of the arm's
    ``wrist`` frame; the result does not depend on the hand's joint values.

    Hands with fewer fingers use what they have: y runs from the outermost non-thumb finger (pinky, else
    ring, else middle) to the innermost (index, else middle, else ring), and x from the wrist to the middle
    knuckle, or to the mean of the non-thumb knuckles when there is no middle finger. A thumb + two-finger
    hand therefore works with any two of index, middle, ring and pinky.

    Args:
        kin: The robot's kinematics (the robot must have hands with at least two non-thumb fingers).
        side: ``left`` or ``right``.
        q: [N] configuration to evaluate at (default: the robot's neutral pose).

    Returns:
        The rotation of the human-aligned hand frame in the robot's wrist frame (``hand_rotation_rpy`` is
        :func:`~dextele.geometry.matrix_to_rpy` of it).

    Raises:
        DescriptorError: the hand has fewer than two non-thumb fingers.
    """
    d = kin.robot.descriptor
    fingers = d.hands[side].fingers if d.hands else {}
    across = [f for f in ("index", "middle", "ring", "pinky") if f in fingers]  # thumb side -> little-finger side
    if len(across) < 2:
        raise DescriptorError(f"{kin.robot.yaml_path}: hands.{side}.fingers: the hand frame needs two of index, "
                              f"middle, ring, pinky (besides the thumb); found {', '.join(fingers) or 'no hand'}")
    centre = ["middle"] if "middle" in fingers else across
    names = [d.arms[side].frames.wrist, fingers[across[0]].base, fingers[across[-1]].base] + \
        [fingers[f].base for f in centre]
    pos, rot = kin.pin_fk(kin.robot.neutral if q is None else q, names)
    x = pos[3:].mean(axis=0) - pos[0]
    x /= np.linalg.norm(x)
    y = pos[1] - pos[2]
    y -= (y @ x) * x
    y /= np.linalg.norm(y)
    R_root_hand = np.stack([x, y, np.cross(x, y)], axis=1)
    return rot[0].T @ R_root_hand
