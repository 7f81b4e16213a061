"""The MuJoCo grasp scene: one Inspire hand on a lifting wrist, one catalog object on a table.

The hand is compiled from :func:`dextele.robot.parts.inspire_hand.inspire_hand_urdf` (the same description
the robots carry; MuJoCo turns its ``<mimic>`` tags into joint equality constraints, the hand's
couplings). Added here: a vertical slide joint on the hand base (the wrist lift) with a stiff position
servo, six position actuators on the actuated joints in the hand's actuator order, elliptic friction cones
with ``impratio=10``, the table, the object and a camera looking at the grasp.

Force reading: like the real hand, one number per actuator in grams -- the actuator's torque divided by a
nominal lever arm (:data:`LEVER_M`, knuckle to the middle of the finger) and by g. The servo's stiffness is
chosen so that the reading reaches the hand's 1000 g limit at :data:`SQUEEZE_AT_LIMIT_RAD` of command
beyond the measured angle; the actuator's force range is the hand's limit (its firmware force stop).

World frame: z up, table top at z = 0; the palm faces +x, its face at x ~ 0, where the object's near side
stands.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from dextele.errors import require
from dextele.geometry import quat_to_matrix
from dextele.grasp.objects import GraspObject
from dextele.grasp.policy import ACTUATORS, FORCE_LIMIT_G, HandSpec

G = 9.81
LEVER_M = 0.05
SQUEEZE_AT_LIMIT_RAD = 0.5
TIMESTEP_S = 0.002
SIDE = "right"
# Hand base pose in the world: palm normal (-x of the base) along +x, index side up.
HAND_BASE_POS = np.array([-0.018, 0.105, 0.055])
HAND_BASE_QUAT = np.array([0.0, 0.0, 1.0, 0.0])      # wxyz: pi about y
OBJECT_Y = -0.045                                     # [m] object centre: in front of the lower palm
THUMB_ROTATE_RAD = 1.1                                # pre-shape: thumb turned to oppose the fingers
LIFT_KP = 400.0                                       # [N/m] wrist lift servo
JOINT_DAMPING = 0.004                                 # [N m s/rad]
_SERVO_KP = FORCE_LIMIT_G / 1000.0 * G * LEVER_M / SQUEEZE_AT_LIMIT_RAD   # [N m/rad]


def hand_spec(dt: float) -> HandSpec:
    """The hand facts a policy gets, for control period ``dt`` [s]."""
    from dextele.robot.parts import inspire_hand as ih

    limits = ih.joint_limits(SIDE)
    joints = ih.actuated_joints(SIDE)
    lower = np.array([limits[j][0] for j in joints])
    upper = np.array([limits[j][1] for j in joints])
    stiffness = np.full(6, FORCE_LIMIT_G / SQUEEZE_AT_LIMIT_RAD)
    return HandSpec(lower=lower, upper=upper, force_limit_g=FORCE_LIMIT_G, stiffness_g_per_rad=stiffness, dt=dt)


def add_hand_servos(spec, joints, names) -> None:
    """Position servos on an Inspire hand's six actuated ``joints`` (actuator order), named ``names``: the
    grasp scene's gain, damping, force stop (the hand's 1000 g) and command range."""
    mujoco = require("mujoco", "grasp")
    limit_nm = FORCE_LIMIT_G / 1000.0 * G * LEVER_M
    for name, joint in zip(names, joints):
        act = spec.add_actuator(name=name, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=_SERVO_KP, kv=0.002)
        act.forcelimited = True
        act.forcerange = [-limit_nm, limit_nm]
        act.ctrlrange = [-2.0, 2.0]


def finger_bodies(model, side: str) -> dict[int, int]:
    """Body id -> actuator index for every finger link of the ``side`` Inspire hand in a compiled model."""
    from dextele.robot.parts import inspire_hand as ih

    out = {}
    p = ih.PREFIX[side]
    for a, name in enumerate(ACTUATORS[:4]):
        for part in ("proximal", "intermediate", "tip"):
            out[model.body(f"{p}{name}_{part}").id] = a
    for part in ("proximal", "intermediate", "distal", "tip"):
        out[model.body(f"{p}thumb_{part}").id] = 4
    out[model.body(f"{p}thumb_proximal_base").id] = 5
    return out


def finger_contacts(model, data, obj_body: int, finger_of_body: dict[int, int]) -> np.ndarray:
    """[6] bool: which actuators' finger links (``finger_of_body``, :func:`finger_bodies`) touch body
    ``obj_body`` in the current contacts."""
    out = np.zeros(6, dtype=bool)
    bodies = model.geom_bodyid
    for i in range(data.ncon):
        b1, b2 = bodies[data.contact[i].geom1], bodies[data.contact[i].geom2]
        for a, b in ((b1, b2), (b2, b1)):
            if b == obj_body and a in finger_of_body:
                out[finger_of_body[a]] = True
    return out


def sensor_reading(rng, theta: np.ndarray, force: np.ndarray, angle_noise_rad: float,
                   force_noise_g: float) -> tuple[np.ndarray, np.ndarray]:
    """``(theta [6] [rad], force [6] [g])`` as the hand reports them: Gaussian noise of the given std added
    (angles drawn first), none where the std is 0."""
    if angle_noise_rad:
        theta = theta + rng.normal(0.0, angle_noise_rad, 6)
    if force_noise_g:
        force = force + rng.normal(0.0, force_noise_g, 6)
    return theta, force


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
    """

    def __init__(self, obj: Optional[GraspObject], placement: Placement = Placement(),
                 force_noise_g: float = 0.0, angle_noise_rad: float = 0.0, seed: int = 0):
        self.mujoco = mujoco = require("mujoco", "grasp")
        from dextele.robot.parts import inspire_hand as ih

        self.obj = obj
        spec = mujoco.MjSpec.from_string(ih.inspire_hand_urdf(SIDE))
        spec.option.timestep = TIMESTEP_S
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10.0
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        base = spec.body(ih.base_link(SIDE))
        base.pos = HAND_BASE_POS.tolist()
        base.quat = HAND_BASE_QUAT.tolist()
        R_world_base = quat_to_matrix(np.roll(HAND_BASE_QUAT, -1))  # MuJoCo's w, x, y, z -> DexTele's x, y, z, w
        z_in_base = R_world_base.T @ np.array([0.0, 0.0, 1.0])
        base.add_joint(name="lift", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=z_in_base.tolist(),
                       range=[-0.02, 0.2], damping=[40.0, 0.0, 0.0])
        joints = ih.actuated_joints(SIDE)
        for j in spec.joints:
            if j.name != "lift":
                j.damping = [JOINT_DAMPING, 0.0, 0.0]
                j.armature = 1e-5
        add_hand_servos(spec, joints, ACTUATORS)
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
        wb.add_light(pos=[0.3, -0.3, 0.8], dir=[-0.3, 0.3, -0.8], diffuse=[0.8, 0.8, 0.8])
        wb.add_camera(name="scene", pos=[0.38, -0.30, 0.26], xyaxes=[0.62, 0.78, 0.0, -0.35, 0.28, 0.89])
        self.placement = placement
        if obj is not None:
            self._add_object(spec, obj, placement)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in joints])
        self._dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in joints])
        self._lift_qadr = m.jnt_qposadr[m.joint("lift").id]
        self._act = np.array([m.actuator(a).id for a in ACTUATORS])
        self._lift_act = m.actuator("lift").id
        self._to_g = 1000.0 / (G * LEVER_M)
        self._finger_of_body = finger_bodies(m, SIDE)
        self._obj_body = m.body("object").id if obj is not None else -1
        self._base_body = m.body(ih.base_link(SIDE)).id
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
        body = spec.worldbody.add_body(name="object", pos=[obj.half_depth + pl.dx, OBJECT_Y + pl.dy, obj.half_height + 0.0005],
                                       quat=[np.cos(pl.yaw / 2), 0.0, 0.0, np.sin(pl.yaw / 2)])
        body.add_freejoint(name="object")
        mu = pl.friction if pl.friction is not None else obj.friction
        body.add_geom(name="object", type=shape, size=size, mass=pl.mass if pl.mass is not None else obj.mass,
                      friction=[mu, 0.005, 0.0001], condim=4, solref=[obj.softness, 1.0],
                      solimp=[0.9, 0.95, 0.001 + 3 * obj.softness, 0.5, 2.0], rgba=[0.25, 0.5, 0.85, 1.0],
                      priority=1, contype=3, conaffinity=3)


    # ------------------------------------------------------------------------------------------ run
    def reset(self, thumb_rotate: float = THUMB_ROTATE_RAD) -> None:
        """Hand open with the thumb already turned to ``thumb_rotate`` [rad] (the pre-shape the hand
        approaches with), wrist down, object at rest on the table."""
        mj = self.mujoco
        mj.mj_resetData(self.model, self.data)
        self.command = np.zeros(6)
        self.command[5] = thumb_rotate
        self.data.qpos[self._qadr[5]] = thumb_rotate
        self.data.ctrl[self._act] = self.command
        mj.mj_forward(self.model, self.data)

    def step(self, theta1: np.ndarray, lift_z: float, n_steps: int) -> np.ndarray:
        """Hold command ``theta1`` [6] [rad] and wrist height ``lift_z`` [m] for ``n_steps`` physics steps.

        Returns:
            [n_steps, 6] the true force reading of each actuator after every physics step [g].
        """
        d = self.data
        d.ctrl[self._act] = theta1
        d.ctrl[self._lift_act] = lift_z
        self.command = np.array(theta1, dtype=float)
        out = np.empty((n_steps, 6))
        for k in range(n_steps):
            self.mujoco.mj_step(self.model, d)
            out[k] = d.actuator_force[self._act]
        return out * self._to_g

    def true_force(self) -> np.ndarray:
        """[6] noise-free force readings [g] (actuator torque over the lever arm; positive = squeezing)."""
        return self.data.actuator_force[self._act] * self._to_g

    def angles(self) -> np.ndarray:
        """[6] noise-free actuated joint angles [rad]."""
        return self.data.qpos[self._qadr].copy()

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """What the hand reports: ``(theta2 [6] [rad], force [6] [g])`` with sensor noise."""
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
        """[6] bool: which actuators' finger links touch the object now."""
        return finger_contacts(self.model, self.data, self._obj_body, self._finger_of_body)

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
