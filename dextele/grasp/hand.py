"""The hand a grasp runs on: one side of a robot whose ``robot.yaml`` declares a ``hand_model``.

Every grasp tool -- the free-hand scene (``dextele grasp sim|bench|collect``), the robot scene
(``grasp scene``, ``teleop``) and the grasp policies -- takes its hand from here, so any registered robot
whose descriptor declares a hand model can grasp; nothing in the grasp code names a hand.

From the descriptor (``hands.<side>`` and ``hand_model``, see :class:`dextele.robot.schema.HandModelSpec`):

* the actuated joints and their names (the order of every vector a policy sees), which of them grip, the
  open pre-shape, the joint limits (the robot's), the force limit and the force-reading scale;
* the hand's links: its base link (the deepest link all fingers hang from) and, per actuator, the links it
  moves (what a contact on the object is attributed to);
* the hand alone as a URDF (the robot's links below the base link, with their ``<mimic>`` couplings), for
  the free-hand scene;
* where the grasp scene puts the hand relative to the object (``hand_model.grasp_pose``).

Scene frame (the free-hand scene's world frame; the robot scene's per-hand *table frame*): z up, table top
at z = 0, the palm facing +x, the object in front of the palm at ``y = OBJECT_Y`` for the right hand; the
left hand's scene is the right one mirrored in y. The hand frame (descriptor convention: x wrist -> middle
knuckle, y little finger -> index side, z = x cross y) sits in the scene frame with the fingers along -y
(right; +y left), the index side up, then turned by ``grasp_pose.rotation_rpy``.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from dextele.errors import InputError
from dextele.geometry import rpy_to_matrix
from dextele.grasp.policy import HandSpec

G = 9.81
OBJECT_Y = -0.045
"""Object centre's y in the right hand's scene frame [m] (the left hand's is mirrored)."""

# The hand frame's axes in the scene frame before grasp_pose.rotation_rpy (columns: hand x, y, z). Right:
# fingers along -y, index side up, palm normal (-z of a right hand frame) along +x. Left: the mirror image.
_R_SCENE_HAND = {
    "right": np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "left": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
}
SCENE_MIRROR = {"right": np.array([1.0, 1.0, 1.0]), "left": np.array([1.0, -1.0, 1.0])}
"""Per side, the reflection of the right hand's scene frame that gives that side's (the left's is mirrored in y):
multiply a right-hand scene vector by it."""
_MIRROR_HAND = np.diag([1.0, 1.0, -1.0])    # the same reflection in hand-frame terms (z = x cross y flips)
PALM_NORMAL_IN_HAND = {"right": np.array([0.0, 0.0, -1.0]), "left": np.array([0.0, 0.0, 1.0])}
"""The direction the palm faces, in each side's hand frame."""


class HandModelError(InputError):
    """The robot has no hand model the grasp tools can use."""


@dataclass(frozen=True, eq=False)
class GraspHand:
    """One hand of a robot, as the grasp tools use it.

    Attributes:
        robot: The robot (:class:`dextele.robot.Robot`) whose descriptor declares ``hands`` and ``hand_model``.
        side: ``"left"`` or ``"right"``.
    """

    robot: object
    side: str
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        d = self.robot.descriptor
        if d.hand_model is None or not d.hands:
            raise HandModelError(
                f"{self.robot.yaml_path}: hand_model: missing; the grasp tools need a robot whose robot.yaml "
                f"declares its hands and a hand_model (docs/adding-a-robot.md, \"Grasp with its hands\")")
        if self.side not in ("left", "right"):
            raise HandModelError(f"side: {self.side!r}; expected 'left' or 'right'")

    # ---- facts ------------------------------------------------------------------------------------
    @property
    def model(self):
        """The descriptor's :class:`~dextele.robot.schema.HandModelSpec`."""
        return self.robot.descriptor.hand_model

    @property
    def name(self) -> str:
        """``"<hand model> (<robot> <side>)"``, for reports."""
        return f"{self.model.name} ({self.robot.name} {self.side})"

    @property
    def joints(self) -> list[str]:
        """The actuated joints in actuator order (``hands.<side>.joints``)."""
        return list(self.robot.descriptor.hands[self.side].joints)

    @property
    def actuators(self) -> tuple[str, ...]:
        """Actuator names, one per joint of :attr:`joints`."""
        return tuple(self.model.actuators)

    @property
    def n(self) -> int:
        """Number of actuators."""
        return len(self.model.actuators)

    @property
    def grip(self) -> np.ndarray:
        """[n] bool: the actuators that press on the object."""
        return np.array([a in self.model.grip for a in self.model.actuators])

    @property
    def limits(self) -> np.ndarray:
        """[n, 2] lower and upper limit of each actuated joint [rad] (the robot's limits)."""
        names = self.robot.descriptor.actuated_joints
        return self.robot.limits[[names.index(j) for j in self.joints]]

    @property
    def preshape(self) -> np.ndarray:
        """[n] the open pose the hand approaches with [rad]."""
        lo, hi = self.limits.T
        value = np.array([self.model.preshape.get(a, 0.0) for a in self.model.actuators])
        return np.clip(value, lo, hi)

    def open_pose(self, posture: Optional[np.ndarray] = None) -> np.ndarray:
        """[n] the pre-shape, with the non-gripping actuators at ``posture``'s values when given (an
        operator's thumb placement)."""
        open_ = self.preshape
        return open_ if posture is None else np.where(self.grip, open_, posture)

    @property
    def force_limit_g(self) -> float:
        """Force limit per actuator [g]."""
        return float(self.model.force_limit_g)

    @property
    def to_g(self) -> float:
        """Joint torque [N m] -> force reading [g]."""
        return 1000.0 / (G * self.model.force_lever_m)

    @property
    def force_limit_nm(self) -> float:
        """The servo's force stop as a joint torque [N m]."""
        return self.force_limit_g / self.to_g

    @property
    def servo_kp(self) -> float:
        """Position servo stiffness [N m/rad]: the reading reaches the limit at ``squeeze_at_limit_rad``."""
        return self.force_limit_nm / self.model.squeeze_at_limit_rad

    @property
    def force_model_path(self) -> Optional[Path]:
        """The robot's fitted force model (``hand_model.force_model``), or None."""
        f = self.model.force_model
        return (self.robot.folder / f).resolve() if f is not None else None

    def spec(self, dt: float) -> HandSpec:
        """The hand facts a policy gets, for control period ``dt`` [s]."""
        lo, hi = self.limits.T
        stiffness = np.full(self.n, self.force_limit_g / self.model.squeeze_at_limit_rad)
        return HandSpec(lower=lo.copy(), upper=hi.copy(), force_limit_g=self.force_limit_g,
                        stiffness_g_per_rad=stiffness, dt=dt, actuators=self.actuators, grip=self.grip,
                        force_model=self.force_model_path, name=self.name)

    # ---- links ------------------------------------------------------------------------------------
    @property
    def base_link(self) -> str:
        """The link the fingers hang from: the deepest common ancestor of the finger base links."""
        if "base" not in self._cache:
            info = self.robot.urdf_info
            fingers = self.robot.descriptor.hands[self.side].fingers.values()
            chains = [[f.base] + [info.joints[j].parent for j in info.ancestors_of_link(f.base)] for f in fingers]
            self._cache["base"] = next(link for link in chains[0] if all(link in c for c in chains[1:]))
        return self._cache["base"]

    def links(self) -> list[str]:
        """The base link and every link below it."""
        info = self.robot.urdf_info
        children: dict[str, list[str]] = {}
        for j in info.joints.values():
            children.setdefault(j.parent, []).append(j.child)
        out, stack = [], [self.base_link]
        while stack:
            link = stack.pop()
            out.append(link)
            stack.extend(children.get(link, []))
        return out

    def actuator_of_link(self) -> dict[str, int]:
        """Link name -> index of the actuator that moves it: the deepest actuated (or coupled) joint between
        it and the base link. Links no actuator moves (the palm) are left out."""
        info = self.robot.urdf_info
        source = {m.joint: m.source for m in self.robot.mimic}
        index = {j: i for i, j in enumerate(self.joints)}
        out = {}
        for link in self.links():
            for joint in info.ancestors_of_link(link):
                if info.joints[joint].child == self.base_link:
                    break
                actuated = source.get(joint, joint)
                if actuated in index:
                    out[link] = index[actuated]
                    break
        return out

    def tip_of_actuator(self) -> list[str]:
        """[A] per actuator, the tip link of the first finger (thumb, index, ... order) it moves (through
        its joint or a joint coupled to it): where a force reading is drawn."""
        info = self.robot.urdf_info
        source = {m.joint: m.source for m in self.robot.mimic}
        fingers = self.robot.descriptor.hands[self.side].fingers
        moved = {name: {source.get(j, j) for j in info.ancestors_of_link(f.tip)} for name, f in fingers.items()}
        out = []
        for joint in self.joints:
            tips = [fingers[name].tip for name in fingers if joint in moved[name]]
            out.append(tips[0] if tips else self.base_link)
        return out

    @property
    def R_base_hand(self) -> np.ndarray:
        """[3, 3] the hand frame (``hand_rotation_rpy`` at the wrist) in the base link's frame."""
        if "R_base_hand" not in self._cache:
            info = self.robot.urdf_info
            arm = self.robot.descriptor.arms[self.side]
            R = np.eye(3)      # base in wrist: the joint origins from the wrist link down to the base link
            for joint in reversed(self._path_to_base(arm.frames.wrist)):
                origin = info.joints[joint].origin
                R = R @ (np.eye(3) if origin is None else np.asarray(origin)[:3, :3])
            self._cache["R_base_hand"] = R.T @ rpy_to_matrix(np.asarray(arm.hand_rotation_rpy))
        return self._cache["R_base_hand"]

    def _path_to_base(self, wrist: str) -> list[str]:
        info = self.robot.urdf_info
        path = []
        for joint in info.ancestors_of_link(self.base_link):
            if info.joints[joint].child == wrist:
                break
            path.append(joint)
            if info.joints[joint].parent == wrist:
                return path
        if self.base_link == wrist:
            return []
        raise HandModelError(f"{self.robot.yaml_path}: hands.{self.side}: the hand's base link {self.base_link!r} "
                             f"is not below the wrist frame {wrist!r}; expected the hand mounted on the flange")

    # ---- scene ------------------------------------------------------------------------------------
    @property
    def T_scene_base(self) -> np.ndarray:
        """[4, 4] the hand base link's pose in its scene frame (see the module docstring)."""
        gp = self.model.grasp_pose
        tilt = rpy_to_matrix(np.asarray(gp.rotation_rpy))
        if self.side == "left":
            tilt = _MIRROR_HAND @ tilt @ _MIRROR_HAND
        T = np.eye(4)
        T[:3, :3] = _R_SCENE_HAND[self.side] @ tilt @ self.R_base_hand.T
        T[:3, 3] = np.array([-gp.palm_offset, OBJECT_Y + gp.reach, gp.table]) * SCENE_MIRROR[self.side]
        return T

    def urdf_text(self) -> str:
        """The hand alone as URDF text: the robot's links below (and including) the base link, the joints
        between them, and the materials; mesh geometry removed (as the robot scene does), every link kept
        as a MuJoCo body."""
        if "urdf" not in self._cache:
            from dextele.robot.urdf_file import mesh_free_root

            root = mesh_free_root(self.robot.urdf_path)
            keep = set(self.links())
            out = ET.Element("robot", name=f"{self.robot.name}_{self.side}_hand")
            # every link stays a body (contacts are attributed to links), visuals are dropped
            ET.SubElement(ET.SubElement(out, "mujoco"), "compiler", fusestatic="false", discardvisual="true")
            for element in root:
                if element.tag == "material":
                    out.append(element)
                elif element.tag == "link" and element.get("name") in keep:
                    out.append(element)
                elif element.tag == "joint":
                    parent, child = element.find("parent"), element.find("child")
                    if parent is not None and parent.get("link") in keep and child.get("link") in keep:
                        out.append(element)
            self._cache["urdf"] = ET.tostring(out, encoding="unicode")
        return self._cache["urdf"]


def hand_of(robot, side: str) -> GraspHand:
    """The ``side`` :class:`GraspHand` of a loaded robot, built once and kept in ``robot.derived`` (as
    :func:`dextele.robot.kinematics.kinematics_of` keeps the kinematics), so every user shares its caches."""
    hands = robot.derived.setdefault("grasp_hands", {})
    if side not in hands:
        hands[side] = GraspHand(robot, side)
    return hands[side]


@functools.lru_cache(maxsize=16)
def _grasp_hand(robot_key: str, side: str, robot_paths: tuple[str, ...]) -> GraspHand:
    from dextele.robot import load_robot

    return hand_of(load_robot(robot_key, robot_paths), side)


def grasp_hand(robot: Optional[str] = None, side: str = "right", robot_paths: tuple = ()) -> GraspHand:
    """The ``side`` hand of a robot (a registered name or a robot folder; default ``registry.yaml``'s
    ``defaults.robot``); cached.

    Raises:
        HandModelError: the robot's descriptor declares no hand model.
        DescriptorError: an unknown robot or an invalid folder.
    """
    from dextele.plugins import default

    return _grasp_hand(str(robot or default("robot")), side, tuple(str(p) for p in robot_paths))
