"""The MuJoCo grasp scene: one robot hand on a lifting wrist, one catalog object on a table.

The hand is a robot's own (:class:`dextele.grasp.hand.GraspHand`: the links below the hand's base link in
the robot's URDF; MuJoCo turns their ``<mimic>`` tags into joint equality constraints, the hand's
couplings). Added here: a vertical slide joint on the hand base (the wrist lift) with a stiff position
servo, one position actuator per actuated joint in the hand's actuator order, elliptic friction cones with
``impratio=10``, the table, the object and a camera looking at the grasp.

Force reading: like a real dexterous hand's drivers, one number per actuator in grams -- the actuator's
torque divided by the hand model's lever arm (``hand_model.force_lever_m``) and by g. The servo's stiffness
is chosen so that the reading reaches the hand's force limit at ``hand_model.squeeze_at_limit_rad`` of
command beyond the measured angle; the actuator's force range is that limit (the firmware force stop).

World frame: the hand's scene frame (:mod:`dextele.grasp.hand`): z up, table top at z = 0; the palm faces
+x, its face at x = 0, where the object's near side stands; the left hand's scene is the mirror image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from dextele.errors import require
from dextele.geometry import matrix_to_quat
from dextele.grasp.hand import OBJECT_Y, SCENE_MIRROR, GraspHand, grasp_hand
from dextele.grasp.objects import GraspObject

TIMESTEP_S = 0.002
LIFT_KP = 400.0                                       # [N/m] wrist lift servo
JOINT_DAMPING = 0.004                                 # [N m s/rad]
SERVO_KV = 0.002                                      # [N m s/rad] hand servo damping
CAMERA = {"pos": (0.38, -0.30, 0.26), "x": (0.62, 0.78, 0.0), "y": (-0.35, 0.28, 0.89)}
"""The right hand's scene camera (position [m], image x and y axes); the left hand's is its mirror image."""


def add_hand_servos(spec, hand: GraspHand, joints, names) -> None:
    """Position servos on a hand's actuated ``joints`` (actuator order), named ``names``: the grasp scene's
    gain, damping, force stop (the hand model's limit) and command range."""
    mujoco = require("mujoco", "grasp")
    limit_nm = hand.force_limit_nm
    for name, joint in zip(names, joints):
        act = spec.add_actuator(name=name, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=hand.servo_kp, kv=SERVO_KV)
        act.forcelimited = True
        act.forcerange = [-limit_nm, limit_nm]
        act.ctrlrange = [-2.0, 2.0]


def finger_bodies(model, hand: GraspHand) -> dict[int, int]:
    """Body id -> actuator index for every link of ``hand`` an actuator moves, in a compiled model."""
    return {model.body(link).id: a for link, a in hand.actuator_of_link().items()}


def finger_contacts(model, data, obj_body: int, finger_of_body: dict[int, int], n: int) -> np.ndarray:
    """[n] bool: which of the ``n`` actuators' finger links (``finger_of_body``, :func:`finger_bodies`)
    touch body ``obj_body`` in the current contacts."""
    out = np.zeros(n, dtype=bool)
    bodies = model.geom_bodyid
    for i in range(data.ncon):
        b1, b2 = bodies[data.contact[i].geom1], bodies[data.contact[i].geom2]
        for a, b in ((b1, b2), (b2, b1)):
            if b == obj_body and a in finger_of_body:
                out[finger_of_body[a]] = True
    return out


def sensor_reading(rng, theta: np.ndarray, force: np.ndarray, angle_noise_rad: float,
                   force_noise_g: float) -> tuple[np.ndarray, np.ndarray]:
    """``(theta [A] [rad], force [A] [g])`` as the hand reports them: Gaussian noise of the given std added
    (angles drawn first), none where the std is 0."""
    if angle_noise_rad:
        theta = theta + rng.normal(0.0, angle_noise_rad, len(theta))
    if force_noise_g:
        force = force + rng.normal(0.0, force_noise_g, len(force))
    return theta, force


def object_pose(obj: GraspObject, side: str, placement: "Placement") -> np.ndarray:
    """[4, 4] the object's pose in the ``side`` hand's scene frame: on the table, in front of the palm."""
    m = SCENE_MIRROR[side][1]
    yaw = placement.yaw * m
    T = np.eye(4)
    T[:3, :3] = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [obj.half_depth + placement.dx, (OBJECT_Y + placement.dy) * m, obj.half_height + 0.0005]
    return T


def camera_axes(side: str, T_world_scene: np.ndarray = np.eye(4)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grasp camera of the ``side`` hand's scene placed by ``T_world_scene`` [4, 4]: position [3], image
    x and y axes [3] (the left one mirrored, its image x turned back so the camera still looks at the grasp)."""
    m = SCENE_MIRROR[side]
    pos = T_world_scene @ np.append(np.array(CAMERA["pos"]) * m, 1.0)
    xaxis = T_world_scene[:3, :3] @ (np.array(CAMERA["x"]) * m)
    yaxis = T_world_scene[:3, :3] @ (np.array(CAMERA["y"]) * m)
    if side == "left":
        xaxis = -xaxis   # a mirror flips handedness: turn the image's x back
    return pos[:3], xaxis, yaxis


@dataclass(frozen=True)
class Placement:
    """One trial's randomised object (what the sampler drew).

    Attributes:
        dx, dy: Object offset from its nominal position [m].
        yaw: Rotation about z [rad].
        mass: [kg].
        friction: Sliding friction [-].
    """

    dx: float = 0.0
    dy: float = 0.0
    yaw: float = 0.0
    mass: Optional[float] = None
    friction: Optional[float] = None


class HandSim:
    """One hand, one object.

    Args:
        obj: The catalog object (None: an empty table, for free-air data).
        placement: Randomised pose, mass and friction (defaults: nominal).
        force_noise_g: Std of the Gaussian noise on each force reading [g].
        angle_noise_rad: Std of the Gaussian noise on each angle reading [rad].
        seed: Seed of the sensor noise.
        hand: The hand (default: :func:`dextele.grasp.hand.grasp_hand`, the default robot's right hand).
    """

    def __init__(self, obj: Optional[GraspObject], placement: Placement = Placement(),
                 force_noise_g: float = 0.0, angle_noise_rad: float = 0.0, seed: int = 0,
                 hand: Optional[GraspHand] = None):
        self.mujoco = mujoco = require("mujoco", "grasp")
        self.hand = hand = hand if hand is not None else grasp_hand()
        self.obj = obj
        spec = mujoco.MjSpec.from_string(hand.urdf_text())
        spec.option.timestep = TIMESTEP_S
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10.0
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        base = spec.body(hand.base_link)
        T = hand.T_scene_base
        base.pos = T[:3, 3].tolist()
        base.quat = np.roll(matrix_to_quat(T[:3, :3]), 1).tolist()    # DexTele's x, y, z, w -> MuJoCo's w, x, y, z
        z_in_base = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        base.add_joint(name="lift", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=z_in_base.tolist(),
                       range=[-0.02, 0.2], damping=[40.0, 0.0, 0.0])
        joints = hand.joints
        for j in spec.joints:
            if j.name != "lift":
                j.damping = [JOINT_DAMPING, 0.0, 0.0]
                j.armature = 1e-5
        add_hand_servos(spec, hand, joints, hand.actuators)
        lift = spec.add_actuator(name="lift", target="lift", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        lift.set_to_position(kp=LIFT_KP * 10, kv=200.0)
        for g in spec.geoms:  # the hand's own links never collide with each other (contype/conaffinity)
            g.friction = [1.0, 0.005, 0.0001]
            g.condim = 4
            g.contype, g.conaffinity = 1, 2
        wb = spec.worldbody
        wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.4, 0.4, 0.01],
                    rgba=[0.62, 0.58, 0.5, 1.0], friction=[0.8, 0.005, 0.0001], condim=4,
                    contype=2, conaffinity=1)
        m = SCENE_MIRROR[hand.side]
        wb.add_light(pos=(np.array([0.3, -0.3, 0.8]) * m).tolist(), dir=(np.array([-0.3, 0.3, -0.8]) * m).tolist(),
                     diffuse=[0.8, 0.8, 0.8])
        pos, xaxis, yaxis = camera_axes(hand.side)
        wb.add_camera(name="scene", pos=pos.tolist(), xyaxes=[*xaxis, *yaxis])
        self.placement = placement
        if obj is not None:
            self._add_object(spec, obj, placement)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in joints])
        self._dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in joints])
        self._lift_qadr = m.jnt_qposadr[m.joint("lift").id]
        self._act = np.array([m.actuator(a).id for a in hand.actuators])
        self._lift_act = m.actuator("lift").id
        self._to_g = hand.to_g
        self._finger_of_body = finger_bodies(m, hand)
        self._obj_body = m.body("object").id if obj is not None else -1
        self._base_body = m.body(hand.base_link).id
        self.rng = np.random.default_rng(seed)
        self.force_noise_g, self.angle_noise_rad = force_noise_g, angle_noise_rad
        self._renderer = None
        self.reset()

    # ------------------------------------------------------------------------------------------ build
    def _add_object(self, spec, obj: GraspObject, pl: Placement) -> None:
        mj = self.mujoco
        shape = {"cylinder": mj.mjtGeom.mjGEOM_CYLINDER, "box": mj.mjtGeom.mjGEOM_BOX,
                 "ellipsoid": mj.mjtGeom.mjGEOM_ELLIPSOID}[obj.shape]
        size = list(obj.size) + [0.0] * (3 - len(obj.size))
        T = object_pose(obj, self.hand.side, pl)
        body = spec.worldbody.add_body(name="object", pos=T[:3, 3].tolist(),
                                       quat=np.roll(matrix_to_quat(T[:3, :3]), 1).tolist())
        body.add_freejoint(name="object")
        mu = pl.friction if pl.friction is not None else obj.friction
        body.add_geom(name="object", type=shape, size=size, mass=pl.mass if pl.mass is not None else obj.mass,
                      friction=[mu, 0.005, 0.0001], condim=4, solref=[obj.softness, 1.0],
                      solimp=[0.9, 0.95, 0.001 + 3 * obj.softness, 0.5, 2.0], rgba=[0.25, 0.5, 0.85, 1.0],
                      priority=1, contype=3, conaffinity=3)

    # ------------------------------------------------------------------------------------------ run
    def reset(self, open_pose: Optional[np.ndarray] = None) -> None:
        """Hand at ``open_pose`` [A] [rad] (default: the hand model's pre-shape, the pose the hand approaches
        with), wrist down, object at rest on the table."""
        mj = self.mujoco
        mj.mj_resetData(self.model, self.data)
        self.command = np.array(self.hand.preshape if open_pose is None else open_pose, dtype=float)
        self.data.qpos[self._qadr] = self.command
        self.data.ctrl[self._act] = self.command
        mj.mj_forward(self.model, self.data)

    def step(self, theta1: np.ndarray, lift_z: float, n_steps: int) -> np.ndarray:
        """Hold command ``theta1`` [A] [rad] and wrist height ``lift_z`` [m] for ``n_steps`` physics steps.

        Returns:
            [n_steps, A] the true force reading of each actuator after every physics step [g].
        """
        d = self.data
        d.ctrl[self._act] = theta1
        d.ctrl[self._lift_act] = lift_z
        self.command = np.array(theta1, dtype=float)
        out = np.empty((n_steps, self.hand.n))
        for k in range(n_steps):
            self.mujoco.mj_step(self.model, d)
            out[k] = d.actuator_force[self._act]
        return out * self._to_g

    def true_force(self) -> np.ndarray:
        """[A] noise-free force readings [g] (actuator torque over the lever arm; positive = squeezing)."""
        return self.data.actuator_force[self._act] * self._to_g

    def angles(self) -> np.ndarray:
        """[A] noise-free actuated joint angles [rad]."""
        return self.data.qpos[self._qadr].copy()

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """What the hand reports: ``(theta2 [A] [rad], force [A] [g])`` with sensor noise."""
        return sensor_reading(self.rng, self.angles(), self.true_force(), self.angle_noise_rad, self.force_noise_g)

    def object_in_hand(self) -> np.ndarray:
        """[3] object centre in the hand base frame [m]."""
        d = self.data
        R = d.xmat[self._base_body].reshape(3, 3)
        return R.T @ (d.xpos[self._obj_body] - d.xpos[self._base_body])

    def object_height(self) -> float:
        """Object centre height above its resting height [m]."""
        return float(self.data.xpos[self._obj_body][2] - self.obj.half_height)

    def wrist_height(self) -> float:
        """Wrist lift [m]."""
        return float(self.data.qpos[self._lift_qadr])

    def contacts(self) -> np.ndarray:
        """[A] bool: which actuators' finger links touch the object now."""
        return finger_contacts(self.model, self.data, self._obj_body, self._finger_of_body, self.hand.n)

    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """[H, W, 3] uint8 RGB image from the scene camera."""
        if self._renderer is None:
            self._renderer = self.mujoco.Renderer(self.model, height, width)
        self._renderer.update_scene(self.data, "scene")
        return self._renderer.render().copy()

    def close(self) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
