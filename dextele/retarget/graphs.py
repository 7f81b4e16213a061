"""Human and robot skeleton graphs for SAG-GCN.

Human side (the encoder's input), per frame:

* the **arm graph**: 6 nodes, shoulder, elbow, wrist of the left then the right arm; edges along each arm
  and between the two shoulders;
* the **hand graphs**: 21 MediaPipe joints per hand (42 nodes, left then right), edges along the hand tree
  plus the palm arch (index, middle, ring and pinky MCPs);
* the **fused graph** (layer 3): all 48 nodes, the edges above plus each arm's wrist to its hand's wrist.

Node features ``h = [p̄, q]`` [7]: the position normalised by its graph's centroid ``c_k`` and RMS scale
``s_k`` of frame ``k`` (``p̄ = (p − c_k) / s_k``), plus a quaternion (xyzw, in the one sign of
:func:`~dextele.geometry.canonical_quat`: ``q`` and ``−q`` are one rotation, and the network sees one). Arm
nodes carry the orientation of their segment (upper arm, forearm, hand); hand nodes carry the hand
orientation and their normalised positions are expressed in the hand frame (so finger features do not
depend on where the hand points; the orientation itself is in ``q``). Edge features are ``e_ij = p̄_j − p̄_i``. A missing part
(NaN in the motion) gets all-zero features.

Robot side (the decoder's graph) is built from the descriptor and the Pinocchio model only, so a new
robot needs no code: one node per actuated joint, edges between each joint and its nearest actuated
ancestor (mimic and locked joints are skipped), node features from the neutral pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import torch

from dextele.geometry import canonical_quat, quat_to_matrix
from dextele.motion.normalise import normalise
from dextele.robot.schema import FINGERS, SIDES

PARTS = ("left_arm", "right_arm", "left_hand", "right_hand")
N_ARM_NODES = 6
N_HAND_NODES = 42
NODE_DIM = 7

# MediaPipe hand tree (parent, child) plus the palm arch.
HAND_EDGES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11),
              (11, 12), (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20),
              (5, 9), (9, 13), (13, 17)]
ARM_EDGES = [(0, 1), (1, 2), (3, 4), (4, 5), (0, 3)]


def _bidirectional(pairs: list[tuple[int, int]]) -> torch.Tensor:
    src = [a for a, b in pairs] + [b for a, b in pairs]
    dst = [b for a, b in pairs] + [a for a, b in pairs]
    return torch.tensor([src, dst], dtype=torch.long)


def human_edges() -> dict[str, torch.Tensor]:
    """Edge indices [2, E] of the arm graph (6 nodes), hand graph (42 nodes) and fused graph (48 nodes).

    In the fused graph the arm nodes come first (0..5), then the left hand (6..26) and right hand (27..47).
    """
    hand = HAND_EDGES + [(a + 21, b + 21) for a, b in HAND_EDGES]
    fused = ARM_EDGES + [(a + 6, b + 6) for a, b in hand] + [(2, 6), (5, 27)]
    return {"arm": _bidirectional(ARM_EDGES), "hand": _bidirectional(hand), "fused": _bidirectional(fused)}


def _normalise(points: np.ndarray) -> np.ndarray:
    """``(p − c_k) / s_k`` per frame for points [T, K, 3] (:func:`dextele.motion.normalise.normalise`)."""
    return normalise(points)[0]


@dataclass
class HumanGraphs:
    """Node features of the human graphs of T frames.

    Attributes:
        arm: [T, 6, 7] arm node features ``[p̄, q]``.
        hand: [T, 42, 7] hand node features.
        valid: [T, 4] bool, which parts are present (``PARTS`` order).
    """

    arm: torch.Tensor
    hand: torch.Tensor
    valid: torch.Tensor

    def __getitem__(self, idx) -> "HumanGraphs":
        return HumanGraphs(self.arm[idx], self.hand[idx], self.valid[idx])

    @property
    def T(self) -> int:
        """Number of frames."""
        return self.arm.shape[0]


def human_graphs(motion) -> HumanGraphs:
    """Encoder inputs of a :class:`dextele.motion.Motion` (see the module docstring).

    Args:
        motion: The motion (torso frame, metres).

    Returns:
        The :class:`HumanGraphs` of its T frames, float32.
    """
    T = motion.T
    arm_pos = np.concatenate([motion.left_arm_pos, motion.right_arm_pos], axis=1).astype(float)  # [T, 6, 3]
    arm_quat = canonical_quat(np.concatenate([motion.left_arm_quat, motion.right_arm_quat], axis=1))  # [T, 6, 4]
    arm_ok = np.isfinite(arm_pos).all(axis=(1, 2)) & np.isfinite(arm_quat).all(axis=(1, 2))
    side_ok = [np.isfinite(getattr(motion, f"{s}_arm_pos")).all(axis=(1, 2)) for s in SIDES]
    arm_feat = np.zeros((T, N_ARM_NODES, NODE_DIM))
    if arm_ok.any():
        arm_feat[arm_ok, :, :3] = _normalise(arm_pos[arm_ok])
        arm_feat[arm_ok, :, 3:] = arm_quat[arm_ok]
    # One arm present, the other missing: normalise the present arm alone.
    for k, s in enumerate(SIDES):
        only = side_ok[k] & ~arm_ok
        if only.any():
            sl = slice(3 * k, 3 * k + 3)
            arm_feat[only, sl, :3] = _normalise(arm_pos[only, sl])
            arm_feat[only, sl, 3:] = np.nan_to_num(arm_quat[only, sl])

    hand_feat = np.zeros((T, 2, 21, NODE_DIM))  # left hand's nodes, then the right's
    pts = np.stack([motion.left_hand_pos, motion.right_hand_pos], axis=1).astype(float)  # [T, 2, 21, 3]
    quat = canonical_quat(np.stack([motion.left_arm_quat[:, 2], motion.right_arm_quat[:, 2]], axis=1))  # [T, 2, 4]
    hand_ok = np.isfinite(pts).all(axis=(2, 3)) & np.isfinite(quat).all(axis=2)  # [T, 2]
    if hand_ok.any():  # both hands at once
        R = quat_to_matrix(quat[hand_ok])  # [h, 3, 3] hand -> torso
        hand_feat[hand_ok, :, :3] = np.einsum("tji,tkj->tki", R, _normalise(pts[hand_ok]))  # R^T p̄
        hand_feat[hand_ok, :, 3:] = quat[hand_ok][:, None, :]
    hand_feat = hand_feat.reshape(T, N_HAND_NODES, NODE_DIM)
    valid = np.stack([side_ok[0], side_ok[1], hand_ok[:, 0], hand_ok[:, 1]], axis=1)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return HumanGraphs(f(arm_feat), f(hand_feat), torch.as_tensor(valid))


# --------------------------------------------------------------------------------------------------
# Robot graph
# --------------------------------------------------------------------------------------------------
@dataclass
class RobotGraph:
    """The decoder's graph of one robot (actuated joints as nodes).

    Attributes:
        x: [N, F] static node features (see :func:`robot_graph`).
        part: [N] part index of each joint (``PARTS`` order).
        edges: ``{"fused", "arm", "hand"}`` edge indices [2, E] (node indices 0..N−1).
        edge_attr: same keys, [E, 3] neutral-pose position differences ``p_j − p_i`` [m] scaled by the
            arm length.
        limits: [N, 2] joint limits.
    """

    x: torch.Tensor
    part: torch.Tensor
    edges: dict[str, torch.Tensor]
    edge_attr: dict[str, torch.Tensor]
    limits: torch.Tensor

    @property
    def n(self) -> int:
        """Number of nodes N."""
        return self.x.shape[0]


ROBOT_NODE_DIM = 3 + 3 + 3 + 2 + 4 + 6 + 2


def robot_graph(kin) -> RobotGraph:
    """The robot graph of a :class:`~dextele.robot.kinematics.RobotKinematics`.

    Node features [N, 23]: joint axis in the root frame at the neutral pose (3), joint position relative to
    the same side's shoulder frame divided by that arm's length (3), placement offset from the parent joint
    divided by the arm length (3), limit centre and half-range (2), part one-hot (4), finger one-hot + "no
    finger" (6), normalised depth along the chain and number of model joints the node drives (2).

    Args:
        kin: The robot's kinematics.

    Returns:
        The :class:`RobotGraph`.
    """
    robot, model = kin.robot, kin.model
    d = robot.descriptor
    data = model.createData()
    pin.forwardKinematics(model, data, kin.pin_configuration(robot.neutral))
    pin.updateFramePlacements(model, data)
    names = kin.joint_names
    index = {n: i for i, n in enumerate(names)}
    slices = d.joint_slices()
    part_of = np.zeros(len(names), dtype=int)
    for p, part in enumerate(PARTS):
        part_of[slices[part]] = p

    frame_pos = {f: data.oMf[kin.fk.frame_id(model, f)].translation.copy() for f in kin.frame_names}
    shoulder = {s: frame_pos[d.arms[s].frames.shoulder] for s in SIDES}
    arm_len = {s: max(np.linalg.norm(frame_pos[d.arms[s].frames.elbow] - shoulder[s])
                      + np.linalg.norm(frame_pos[d.arms[s].frames.wrist] - frame_pos[d.arms[s].frames.elbow]), 1e-3)
               for s in SIDES}

    # Finger of each hand joint: the finger whose tip lies below it (none when it moves several fingers).
    tips = {}
    if d.hands:
        for s in SIDES:
            for finger, ff in d.hands[s].fingers.items():
                tips[(s, finger)] = model.frames[kin.fk.frame_id(model, ff.tip)].parentJoint

    x = np.zeros((len(names), ROBOT_NODE_DIM))
    parent_node = [-1] * len(names)
    for i, name in enumerate(names):
        jid = model.getJointId(name)
        side = SIDES[part_of[i] % 2]
        M = data.oMi[jid]
        axis, _ = _axis(model, jid)
        x[i, 0:3] = M.rotation @ axis
        x[i, 3:6] = (M.translation - shoulder[side]) / arm_len[side]
        x[i, 6:9] = model.jointPlacements[jid].translation / arm_len[side]
        lo, hi = kin.robot.limits[i]
        x[i, 9:11] = (0.5 * (lo + hi), 0.5 * (hi - lo))
        x[i, 11 + part_of[i]] = 1.0
        subtree = set(model.subtrees[jid])
        fingers = [f for (s, f), tj in tips.items() if s == side and tj in subtree]
        if part_of[i] >= 2 and len(fingers) == 1:
            x[i, 15 + FINGERS.index(fingers[0])] = 1.0
        else:
            x[i, 20] = 1.0
        depth, p = 0, model.parents[jid]
        while p > 0:
            if model.names[p] in index and parent_node[i] < 0:
                parent_node[i] = index[model.names[p]]
            depth += 1
            p = model.parents[p]
        x[i, 21] = depth / 10.0
        x[i, 22] = float(np.abs(kin.A[:, i]).sum())

    pos = np.array([data.oMi[model.getJointId(n)].translation for n in names])
    pairs = {"fused": [], "arm": [], "hand": []}
    for i, p in enumerate(parent_node):
        if p < 0:
            continue
        pairs["fused"].append((p, i))
        if part_of[i] < 2 and part_of[p] < 2:
            pairs["arm"].append((p, i))
        elif part_of[i] >= 2 and part_of[p] >= 2:
            pairs["hand"].append((p, i))
    # Chain the joints of each hand that hang directly from the arm (one per finger, usually), like the
    # human palm arch, so the hand stream connects its fingers.
    for part in ("left_hand", "right_hand"):
        hand_roots = [i for i in range(slices[part].start, slices[part].stop)
                      if parent_node[i] < 0 or part_of[parent_node[i]] < 2]
        for a, b in zip(hand_roots, hand_roots[1:]):
            pairs["fused"].append((a, b))
            pairs["hand"].append((a, b))
    # Connect the two arms' roots so the arm stream sees both sides (as the human graph does).
    roots = [slices[part].start for part in ("left_arm", "right_arm")]
    pairs["fused"].append(tuple(roots))
    pairs["arm"].append(tuple(roots))
    edges, attrs = {}, {}
    scale = 0.5 * (arm_len["left"] + arm_len["right"])
    for key, pl in pairs.items():
        ei = _bidirectional(pl) if pl else torch.zeros((2, 0), dtype=torch.long)
        edges[key] = ei
        attrs[key] = torch.as_tensor((pos[ei[1].numpy()] - pos[ei[0].numpy()]) / scale, dtype=torch.float32)
    return RobotGraph(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(part_of), edges, attrs,
                      torch.as_tensor(kin.robot.limits, dtype=torch.float32))


def _axis(model: pin.Model, jid: int):
    from dextele.robot.kinematics import _joint_axis_and_kind

    axis, kind = _joint_axis_and_kind(model.joints[jid])
    return axis / np.linalg.norm(axis), kind
