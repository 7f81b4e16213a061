"""The robot's own hands grasp: the whole robot in MuJoCo, a table and an object in front of each hand.

:class:`RobotGraspScene` is :class:`dextele.capture.scene.RobotScene` made physical:

* **Arms**: every arm joint has a position servo (stiffness :data:`ARM_KP`, damping :data:`ARM_KV`) that
  tracks the commanded angle, and every robot link is gravity-compensated, as a position-controlled
  industrial arm is. Joints that are neither arm nor hand (a humanoid's legs and torso) are held where they
  are by the same servos.
* **Hands**: each hand's actuated joints have the servos of the free-floating grasp scene
  (:mod:`dextele.grasp.sim`: the same stiffness, force limit, damping and force reading in grams), the
  couplings follow the URDF's ``<mimic>`` tags (MuJoCo joint equalities), and the hand's links collide
  with the objects and tables through the URDF's ``<collision>`` geoms. Arm links do not collide. Unlike
  the free-hand scene, each new hand command is ramped in over the control frame (the hand's firmware,
  :data:`HAND_COMMAND_RAMP`).
* **Objects**: for each hand a table and a catalog object, placed where the hand reaches them
  (:func:`plan_grasp`, solved with a lift that raises the hand without turning it): the object stands
  relative to the hand exactly as it does in ``dextele grasp sim``
  (the right hand's scene, mirrored for the left hand), so the two simulations test the same grasp, one on
  a free wrist and one at the end of the robot's arm.

Frames: the robot root frame is the world frame (z up). Each hand has a *table frame*: its scene frame of
:mod:`dextele.grasp.hand` (the free-hand scene's world frame: table top at z = 0, palm facing +x) placed in
the robot root frame at the planned grasp pose (:attr:`HandPlan.T_root_table`). Hands come from the robot
descriptor: any robot whose ``robot.yaml`` declares its hands and a ``hand_model``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from dextele.errors import InputError, require
from dextele.geometry import matrix_to_quat
from dextele.grasp.hand import OBJECT_Y, PALM_NORMAL_IN_HAND, SCENE_MIRROR, GraspHand, hand_of
from dextele.grasp.objects import GraspObject
from dextele.grasp.sim import (JOINT_DAMPING, TIMESTEP_S, Placement, add_hand_servos, camera_axes, finger_bodies,
                               finger_contacts, object_pose, sensor_reading)
from dextele.style import SIDE_RGBA

SIDES = ("left", "right")
ARM_KP = 800.0         # [N m/rad] arm joint position servo
ARM_KV = 40.0          # [N m s/rad]
ARM_ARMATURE = 0.05    # [kg m^2] reflected rotor inertia of an arm joint (keeps the stiff servo stable)
HAND_COMMAND_RAMP = True       # the hands' firmware ramps each position command in over the frame
ROLLING_FRICTION_M = 0.01      # [m] object-table rolling friction: an object stands where it was put
# Contact bits (type, affinity): hands touch tables and objects, objects touch each other, the floor and the
# hands; an object and its table touch through an explicit pair that adds rolling friction. The floor
# (the robot scene's, at the robot's lowest point) only catches objects: a hand reaching low passes it.
_HAND, _TABLE, _OBJECT, _FLOOR = 1, 2, 4, 8
TABLE_DEPTH_M = 0.2      # [m] each table is deep, so a soft object never sinks through it
TABLE_MARGIN_M = 0.03    # [m] the table reaches this far beyond the object's footprint



class RobotGraspError(InputError):
    """The robot cannot form the two-hand grasp scene (no hands or no hand model, out of reach)."""


def table_box(obj: GraspObject) -> tuple[np.ndarray, np.ndarray]:
    """The table under ``obj`` in its table frame: centre [3] and half-size [3] [m]. Its near edge is under
    the palm face (x = 0), so a hand coming from behind the palm never meets it; it reaches
    :data:`TABLE_MARGIN_M` beyond the object's footprint (at any yaw) on the other sides, and it is deep."""
    footprint = {"cylinder": obj.size[0], "box": float(np.hypot(obj.size[0], obj.size[1])),
                 "ellipsoid": max(obj.size[0], obj.size[1])}[obj.shape]
    far = obj.half_depth + footprint + TABLE_MARGIN_M
    half = np.array([far / 2, footprint + TABLE_MARGIN_M, TABLE_DEPTH_M / 2])
    return np.array([far / 2, OBJECT_Y, -half[2]]), half


def grasp_hands(robot) -> dict[str, GraspHand]:
    """``{side: GraspHand}`` of both hands of ``robot``.

    Raises:
        RobotGraspError: the robot's descriptor declares no hands or no hand model.
    """
    try:
        return {side: hand_of(robot, side) for side in SIDES}
    except InputError as exc:
        raise RobotGraspError(str(exc)) from None


def hand_actuator_indices(hand: GraspHand) -> np.ndarray:
    """[A] indices into the robot's actuated ``q`` of ``hand``'s joints, in its actuator order."""
    names = hand.robot.descriptor.actuated_joints
    return np.array([names.index(j) for j in hand.joints])


# --------------------------------------------------------------------------------------------- planning
@dataclass(frozen=True)
class HandPlan:
    """Where one hand grasps: the arm configuration and the table frame it defines.

    Attributes:
        side: ``"left"`` or ``"right"``.
        q_grasp: [N] actuated configuration with this hand at its grasp pose (other joints neutral).
        T_root_table: [4, 4] the hand's table frame in the robot root frame (z up).
        T_root_base: [4, 4] the hand base at ``q_grasp`` in the robot root frame.
        up_error_deg: Angle between the hand's table-up axis at ``q_grasp`` and the world's z [deg]
            (0 for arms with enough joints; an arm of fewer than six joints may not reach exactly).
        q_lift: [N] the configuration planned with ``q_grasp`` that lifts the hand ``lift_m`` straight up.
        lift_m: The planned lift [m].
        lift_turn_deg: How far the hand turns between ``q_grasp`` and ``q_lift`` [deg] (0 for arms of six
            joints or more; a five-joint arm's grasp pose is chosen so that it stays small).
    """

    side: str
    q_grasp: np.ndarray
    T_root_table: np.ndarray
    T_root_base: np.ndarray
    up_error_deg: float
    q_lift: np.ndarray
    lift_m: float
    lift_turn_deg: float


class ArmIK:
    """Damped least squares on one arm's joints for its hand base frame (Pinocchio kinematics).

    Args:
        robot: The robot.
        side: Which arm.
    """

    def __init__(self, robot, side: str):
        from dextele.robot.kinematics import PinocchioFK, kinematics_of

        self.robot, self.side = robot, side
        self.hand = hand_of(robot, side)
        self.kin = kinematics_of(robot)
        self.base = self.hand.base_link
        self.fk = PinocchioFK(self.kin, frames=[self.base])
        names = robot.descriptor.actuated_joints
        self.arm = np.array([names.index(j) for j in robot.descriptor.arm_joints(side)])
        self.limits = robot.limits[self.arm]

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hand base position [3], rotation [3, 3] and arm Jacobian [6, n_arm] (world-aligned) at ``q`` [N]."""
        pos, rot, jac = self.fk.frame_jacobians(q, [0])
        return pos[0], rot[0], jac[0][:, self.arm]

    def solve(self, q0: np.ndarray, residual, iterations: int = 200, damping: float = 1e-3) -> tuple[np.ndarray, float]:
        """Minimise ``|residual(p, R, J, q_arm)|^2`` over the arm joints from ``q0`` [N], within the limits.

        Args:
            residual: ``(p [3], R [3, 3], J [6, n], q_arm [n]) -> (r [m], dr/dq_arm [m, n])``.

        Returns:
            ``(q [N], cost)``.
        """
        q = np.array(q0, dtype=float)

        def stacked(x):
            q[self.arm] = x
            return residual(*self.pose(q), x)

        x, cost = levenberg_marquardt(stacked, q[self.arm], self.limits, iterations, damping)
        q[self.arm] = x
        return q, cost

    def reach(self, q0: np.ndarray, p_target: np.ndarray, R_target: np.ndarray, up_in_base: np.ndarray,
              w_pos: float = 10.0, w_up: float = 3.0, w_rot: float = 0.3) -> np.ndarray:
        """[N] the configuration nearest ``q0`` that puts the hand base at ``p_target`` [3] with the axis
        ``up_in_base`` [3] (the base frame's direction that must point up) vertical, and otherwise as close to
        ``R_target`` [3, 3] as the arm allows: position and the up axis are five conditions, which an arm of
        five joints still meets; the rest of the orientation weighs less."""
        from pinocchio import log3

        def residual(p, R, J, q_arm):
            up = R @ up_in_base
            e_rot = log3(R @ R_target.T)              # world-frame rotation error [rad]
            r = np.concatenate([w_pos * (p - p_target), w_up * (up - [0.0, 0.0, 1.0]), w_rot * e_rot,
                                1e-3 * (q_arm - q0[self.arm])])
            Jr = np.vstack([w_pos * J[:3], w_up * -_skew(up) @ J[3:], w_rot * J[3:], 1e-3 * np.eye(len(q_arm))])
            return r, Jr

        return self.solve(q0, residual)[0]


def levenberg_marquardt(residual, x0: np.ndarray, limits: np.ndarray, iterations: int = 200,
                        damping: float = 1e-3) -> tuple[np.ndarray, float]:
    """Minimise ``|residual(x)|^2`` from ``x0`` [n] within ``limits`` [n, 2] (damped least squares, steps
    clipped into the limits).

    Args:
        residual: ``x [n] -> (r [m], dr/dx [m, n])``.

    Returns:
        ``(x [n], cost)``.
    """
    lo, hi = limits[:, 0], limits[:, 1]
    x = np.clip(np.array(x0, dtype=float), lo, hi)
    lam = damping
    r, Jr = residual(x)
    cost = float(r @ r)
    for _ in range(iterations):
        H = Jr.T @ Jr
        step = np.linalg.solve(H + lam * (np.diag(np.diag(H)) + np.eye(len(x))), -Jr.T @ r)
        trial = np.clip(x + step, lo, hi)
        r_t, J_t = residual(trial)
        cost_t = float(r_t @ r_t)
        if cost_t < cost:
            x, r, Jr, cost, lam = trial, r_t, J_t, cost_t, max(lam / 3, 1e-7)
            if np.linalg.norm(step) < 1e-9:
                break
        else:
            lam *= 4
            if lam > 1e6:
                break
    return x, cost


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


_PLANS: dict = {}


def plan_grasp(robot, side: str, seeds: int = 12, rng_seed: int = 0, lift_m: float = 0.05) -> HandPlan:
    """Choose where the ``side`` hand grasps, in front of the robot within the arm's reach, and how it lifts.

    The grasp pose keeps the hand's table-up axis vertical (so the object stands upright under the hand as
    in the free-hand scene), the palm facing the robot's midline (fingers forward, thumb up, the way a
    person reaches for a bottle), the hand base near a point ahead of and below the shoulder (55 % and
    35 % of the arm's length, at the shoulder's width), and every arm joint out of the outer 20 % of its
    range (room to approach and lift from there). It is solved together with the lift: a second
    configuration with the hand ``lift_m`` higher and turned as little as possible. An arm of six joints
    or more lifts without turning from any grasp pose; a five-joint arm (H1's) can move the hand straight
    up without turning it only from some poses, and the joint solve trades a little of the soft goals
    (the nominal point, the palm's direction) for one of those. Damped least squares on both
    configurations from the neutral pose and from ``seeds`` random configurations; the best is kept.

    Returns:
        The plan; :attr:`HandPlan.T_root_table` is levelled (z up) even when the arm cannot hold the hand
        exactly level. Plans are kept per robot file, side, seeds and lift (the same in every call).
    """
    key = (str(robot.yaml_path), str(robot.urdf_path), side, seeds, rng_seed, lift_m)
    if key not in _PLANS:
        _PLANS[key] = _plan_grasp(robot, side, seeds, rng_seed, lift_m)
    return _PLANS[key]


LIFT_WEIGHT = 100.0  # plan_grasp: weight of the lift's position [m] and turn [rad] errors
LIFT_SAMPLES = (0.5, 1.0)   # plan_grasp: fractions of the lift where they are weighed


def _plan_grasp(robot, side: str, seeds: int, rng_seed: int, lift_m: float) -> HandPlan:
    from pinocchio import log3

    ik = ArmIK(robot, side)
    q_neutral = robot.neutral.copy()
    d = robot.descriptor
    points, _ = ik.kin.pin_fk(q_neutral, [getattr(d.arms[side].frames, p) for p in ("shoulder", "elbow", "wrist")])
    shoulder = points[0]
    length = float(np.linalg.norm(points[1] - points[0]) + np.linalg.norm(points[2] - points[1]))
    p_nominal = shoulder + np.array([0.55 * length, 0.0, -0.35 * length])
    hand = ik.hand
    T_tb = hand.T_scene_base
    up_in_base = T_tb[:3, :3].T @ np.array([0.0, 0.0, 1.0])                  # the table's z in the base frame
    palm_in_base = hand.R_base_hand @ PALM_NORMAL_IN_HAND[side]             # the palm normal in the base frame
    inward = np.array([0.0, 1.0 if side == "right" else -1.0, 0.0])
    rise = np.array([0.0, 0.0, lift_m])

    mid, half = ik.limits.mean(axis=1), np.diff(ik.limits, axis=1)[:, 0] / 2
    n = len(ik.arm)
    q = q_neutral.copy()

    def residual(x):
        """x = [q_grasp arm joints, q_lift arm joints]."""
        q_arm, q_up = x[:n], x[n:]
        q[ik.arm] = q_arm
        p, R, J = ik.pose(q)
        up, palm = R @ up_in_base, R @ palm_in_base
        # keep every joint out of the outer 20 % of its range: room to lift and approach from there
        excess = np.abs(q_arm - mid) - 0.8 * half
        margin = np.where(excess > 0, excess / half, 0.0)
        dmargin = np.where(excess > 0, np.sign(q_arm - mid) / half, 0.0)
        zero = np.zeros((3, n))
        rows = [(10.0 * (up - [0.0, 0.0, 1.0]), 10.0 * -_skew(up) @ J[3:], zero),
                (1.0 * (palm - inward), 1.0 * -_skew(palm) @ J[3:], zero),
                (3.0 * (p - p_nominal), 3.0 * J[:3], zero),
                (0.02 * (q_arm - q_neutral[ik.arm]), 0.02 * np.eye(n), np.zeros((n, n))),
                (2.0 * margin, 2.0 * np.diag(dmargin), np.zeros((n, n)))]
        # the lift as the script moves it (straight in joint space): at every LIFT_SAMPLES fraction s of the
        # way the hand is s * lift_m higher and not turned (the turn's Jacobian to first order)
        w = LIFT_WEIGHT
        for s in LIFT_SAMPLES:
            q[ik.arm] = q_arm + s * (q_up - q_arm)
            p_s, R_s, J_s = ik.pose(q)
            rows += [(w * (p_s - p - s * rise), w * ((1 - s) * J_s[:3] - J[:3]), w * s * J_s[:3]),
                     (w * log3(R_s @ R.T), w * ((1 - s) * J_s[3:] - J[3:]), w * s * J_s[3:])]
        r = np.concatenate([row[0] for row in rows])
        Jr = np.vstack([np.hstack([row[1], row[2]]) for row in rows])
        return r, Jr

    rng = np.random.default_rng(rng_seed)
    best, best_cost = None, np.inf
    lo, hi = ik.limits[:, 0], ik.limits[:, 1]
    limits = np.vstack([ik.limits, ik.limits])
    for k in range(seeds + 1):
        x0 = np.tile(q_neutral[ik.arm], 2)
        if k:
            x0[:n] = x0[n:] = rng.uniform(lo, hi)
        x, cost = levenberg_marquardt(residual, x0, limits)
        if cost < best_cost:
            best, best_cost = x, cost
    q_grasp, q_lift = q_neutral.copy(), q_neutral.copy()
    q_grasp[ik.arm], q_lift[ik.arm] = best[:n], best[n:]
    p, R, _ = ik.pose(q_grasp)
    R_lift = ik.pose(q_lift)[1]
    T_root_base = np.eye(4)
    T_root_base[:3, :3], T_root_base[:3, 3] = R, p
    T_raw = T_root_base @ np.linalg.inv(T_tb)
    x = T_raw[:3, 0].copy()
    x[2] = 0.0
    x /= np.linalg.norm(x)
    T_root_table = np.eye(4)
    T_root_table[:3, :3] = np.column_stack([x, np.cross([0.0, 0.0, 1.0], x), [0.0, 0.0, 1.0]])
    T_root_table[:3, 3] = T_raw[:3, 3]
    up_error = float(np.degrees(np.arccos(np.clip((R @ up_in_base)[2], -1.0, 1.0))))
    turn = float(np.degrees(np.linalg.norm(log3(R_lift @ R.T))))
    return HandPlan(side, q_grasp, T_root_table, T_root_base, up_error, q_lift, lift_m, turn)


# --------------------------------------------------------------------------------------------- the scene
@dataclass
class HandState:
    """One hand of the scene: its joints, bodies and object (ids into the compiled model)."""

    side: str
    hand: GraspHand
    index: np.ndarray                 # [A] indices into the robot's actuated q (actuator order)
    qadr: np.ndarray                  # [A] qpos addresses of the actuated hand joints
    act: np.ndarray                   # [A] actuator ids
    base_body: int
    finger_of_body: dict[int, int]    # body id -> actuator index
    obj: Optional[GraspObject] = None
    obj_body: int = -1
    touch_geoms: tuple[int, int] = (-1, -1)  # the table's and the object's geom ids
    rest_z: float = 0.0               # object centre height at rest on its table [m]
    T_root_table: np.ndarray = field(default_factory=lambda: np.eye(4))
    camera: str = ""


class RobotGraspScene:
    """The robot with both hands, and a table and an object for each hand, simulated.

    Args:
        robot: The robot (its descriptor declares both hands and a ``hand_model``).
        objects: ``{side: GraspObject}`` (a side left out has no object; its hand still moves).
        plans: ``{side: HandPlan}`` (default: :func:`plan_grasp` for each side with an object).
        placements: ``{side: Placement}`` randomised pose, mass and friction of each object.
        force_noise_g, angle_noise_rad: Std of the sensor noise on each hand's readings.
        seed: Seed of the sensor noise.
        width, height: Size of rendered frames [px].
    """

    def __init__(self, robot, objects: dict[str, GraspObject], plans: dict[str, HandPlan] | None = None,
                 placements: dict[str, Placement] | None = None, force_noise_g: float = 0.0,
                 angle_noise_rad: float = 0.0, seed: int = 0, width: int = 320, height: int = 240):
        self.mujoco = require("mujoco", "grasp")
        from dextele.capture.scene import COLLISION_GROUP, RobotScene

        self.robot = robot
        self.objects = dict(objects)
        self.plans = dict(plans or {})
        for side in self.objects:
            if side not in self.plans:
                self.plans[side] = plan_grasp(robot, side)
        self.placements = {side: (placements or {}).get(side, Placement()) for side in self.objects}
        self.grasp_hands = grasp_hands(robot)
        self.index = {side: hand_actuator_indices(h) for side, h in self.grasp_hands.items()}
        self._collision_group = COLLISION_GROUP
        self.view = RobotScene(robot, width=width, height=height, edit_spec=self._edit, keep_collision=True)
        self.model, self.data = self.view.model, self.view.data
        self._bind()
        self.rng = np.random.default_rng(seed)
        self.force_noise_g, self.angle_noise_rad = force_noise_g, angle_noise_rad
        self._renderers: dict[tuple[int, int], object] = {}
        self.reset()

    # ---- building ---------------------------------------------------------------------------------
    def _edit(self, spec) -> None:
        mj = self.mujoco
        spec.option.timestep = TIMESTEP_S
        spec.option.cone = mj.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10.0
        spec.option.integrator = mj.mjtIntegrator.mjINT_IMPLICITFAST
        hand_bodies = set().union(*(set(h.links()) for h in self.grasp_hands.values()))
        for body in spec.bodies:
            if body.name != "world":
                body.gravcomp = 1.0
        floor = spec.geom("dextele_floor")
        floor.contype, floor.conaffinity = _FLOOR, 0
        for geom in spec.geoms:  # hand collision geoms touch objects and tables, nothing else of the robot
            if geom.group == self._collision_group and geom.parent.name in hand_bodies:
                geom.contype, geom.conaffinity = _HAND, _TABLE | _OBJECT
                geom.friction = [1.0, 0.005, 0.0001]
                geom.condim = 4
        names = self.robot.descriptor.actuated_joints
        hand_joints = {names[i] for side in SIDES for i in self.index[side]}
        mimic = {m.joint for m in self.robot.mimic}
        for joint in spec.joints:
            if joint.name in mimic or joint.name in hand_joints or joint.parent.name in hand_bodies:
                joint.damping = [JOINT_DAMPING, 0.0, 0.0]
                joint.armature = 1e-5
                continue
            joint.damping = [ARM_KV * 0.05, 0.0, 0.0]
            joint.armature = ARM_ARMATURE
            act = spec.add_actuator(name=f"servo:{joint.name}", target=joint.name, trntype=mj.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=ARM_KP, kv=ARM_KV)
        for side, hand in self.grasp_hands.items():
            add_hand_servos(spec, hand, hand.joints, [f"{side}:{a}" for a in hand.actuators])
        for side, obj in self.objects.items():
            self._add_table_and_object(spec, side, obj, self.placements[side])

    def _add_table_and_object(self, spec, side: str, obj: GraspObject, placement: Placement) -> None:
        mj = self.mujoco
        T_root_table = self.plans[side].T_root_table
        wb = spec.worldbody
        centre, half = table_box(obj)
        table_centre = T_root_table @ np.append(centre * SCENE_MIRROR[side], 1.0)
        quat = _quat_wxyz(T_root_table[:3, :3])
        wb.add_geom(name=f"table:{side}", type=mj.mjtGeom.mjGEOM_BOX, size=list(half),
                    pos=table_centre[:3].tolist(), quat=quat, rgba=[0.62, 0.58, 0.5, 1.0],
                    friction=[0.8, 0.005, 0.0001], condim=4, contype=_TABLE, conaffinity=_HAND)
        T = T_root_table @ object_pose(obj, side, placement)
        shape = {"cylinder": mj.mjtGeom.mjGEOM_CYLINDER, "box": mj.mjtGeom.mjGEOM_BOX,
                 "ellipsoid": mj.mjtGeom.mjGEOM_ELLIPSOID}[obj.shape]
        size = list(obj.size) + [0.0] * (3 - len(obj.size))
        body = wb.add_body(name=f"object:{side}", pos=T[:3, 3].tolist(), quat=_quat_wxyz(T[:3, :3]))
        body.add_freejoint(name=f"object:{side}")
        mu = placement.friction if placement.friction is not None else obj.friction
        body.add_geom(name=f"object:{side}", type=shape, size=size,
                      mass=placement.mass if placement.mass is not None else obj.mass,
                      friction=[mu, 0.005, 0.0001], condim=4, solref=[obj.softness, 1.0],
                      solimp=[0.9, 0.95, 0.001 + 3 * obj.softness, 0.5, 2.0],
                      rgba=list(SIDE_RGBA[side]),
                      priority=1, contype=_OBJECT, conaffinity=_HAND | _OBJECT | _FLOOR)
        # Standing on the table: without rolling friction a tall ellipsoid topples before the hand arrives
        # (the free-hand scene's palm is there from the start; here the arm has to reach first).
        spec.add_pair(name=f"rest:{side}", geomname1=f"table:{side}", geomname2=f"object:{side}", condim=6,
                      friction=[mu, mu, 0.005, ROLLING_FRICTION_M, ROLLING_FRICTION_M],
                      solref=[obj.softness, 1.0], solimp=[0.9, 0.95, 0.001 + 3 * obj.softness, 0.5, 2.0])
        # The free-hand scene's camera, carried into this hand's table frame (mirrored for the left hand).
        pos, xaxis, yaxis = camera_axes(side, T_root_table)
        wb.add_camera(name=f"grasp:{side}", pos=pos.tolist(), xyaxes=[*xaxis, *yaxis])

    def _bind(self) -> None:
        m = self.model
        names = self.robot.descriptor.actuated_joints
        self.hands: dict[str, HandState] = {}
        for side, hand in self.grasp_hands.items():
            idx = self.index[side]
            state = HandState(side=side, hand=hand, index=idx,
                              qadr=np.array([m.jnt_qposadr[m.joint(names[i]).id] for i in idx]),
                              act=np.array([m.actuator(f"{side}:{a}").id for a in hand.actuators]),
                              base_body=m.body(hand.base_link).id,
                              finger_of_body=finger_bodies(m, hand))
            if side in self.objects:
                state.obj = self.objects[side]
                state.obj_body = m.body(f"object:{side}").id
                state.touch_geoms = (m.geom(f"table:{side}").id, m.geom(f"object:{side}").id)
                state.T_root_table = self.plans[side].T_root_table
                state.rest_z = float(state.T_root_table[2, 3] + state.obj.half_height)
                state.camera = f"grasp:{side}"
            self.hands[side] = state
        servo = [a for a in range(m.nu) if m.actuator(a).name.startswith("servo:")]
        self._servo_act = np.array(servo, dtype=int)
        self._servo_qadr = np.array([m.jnt_qposadr[m.actuator_trnid[a, 0]] for a in servo], dtype=int)
        # Each servo's target from the actuated q: its row of the kinematic map when it is a model joint.
        from dextele.robot.kinematics import kinematics_of

        kin = kinematics_of(self.robot)
        row = {kin.model.names[j]: j - 1 for j in range(1, kin.model.njoints)}
        self._servo_rows = np.array([row.get(m.joint(int(m.actuator_trnid[a, 0])).name, -1) for a in servo])
        self._A, self._b = kin.A, kin.b

    # ---- running ----------------------------------------------------------------------------------
    def reset(self, q: np.ndarray | None = None) -> None:
        """Every joint at ``q`` [N] (default: the robot's neutral pose), at rest; objects on their tables."""
        mj = self.mujoco
        mj.mj_resetData(self.model, self.data)
        q = self.robot.neutral if q is None else np.asarray(q, dtype=float)
        self.view.set_q(q)                       # all model joints (mimic included) from q
        self._hold = self.data.qpos[self._servo_qadr].copy()
        self.command = q.copy()
        self._set_ctrl(q)
        mj.mj_forward(self.model, self.data)

    def _set_ctrl(self, q: np.ndarray) -> None:
        theta = self._A @ q + self._b
        target = np.where(self._servo_rows >= 0, theta[np.maximum(self._servo_rows, 0)], self._hold)
        self.data.ctrl[self._servo_act] = target
        for state in self.hands.values():
            self.data.ctrl[state.act] = q[state.index]

    def step(self, q: np.ndarray, n_steps: int) -> dict[str, np.ndarray]:
        """Command ``q`` [N] (arm servos and hand actuators) for ``n_steps`` physics steps.

        The hands' servo targets move from the previous command to ``q`` over the ``n_steps`` in equal
        increments (:data:`HAND_COMMAND_RAMP`), as a hand's firmware, whose servo loop runs many times
        per command, moves to each new position command; the arm servos take ``q`` at once.

        Returns:
            ``{side: [n_steps, A]}`` each hand's true force readings after every physics step [g].
        """
        q = np.asarray(q, dtype=float)
        previous = self.command
        self.command = q.copy()
        self._set_ctrl(q)
        out = {side: np.empty((n_steps, len(state.act))) for side, state in self.hands.items()}
        for k in range(n_steps):
            if HAND_COMMAND_RAMP:
                s = (k + 1) / n_steps
                for state in self.hands.values():
                    self.data.ctrl[state.act] = previous[state.index] + s * (q[state.index] - previous[state.index])
            self.mujoco.mj_step(self.model, self.data)
            for side, state in self.hands.items():
                out[side][k] = self.data.actuator_force[state.act]
        return {side: f * self.hands[side].hand.to_g for side, f in out.items()}

    def q(self) -> np.ndarray:
        """[N] the robot's measured actuated joint values (the model joints that are actuated)."""
        names = self.robot.descriptor.actuated_joints
        m = self.model
        if not hasattr(self, "_q_adr"):
            self._q_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in names])
        return self.data.qpos[self._q_adr].copy()

    def true_force(self, side: str) -> np.ndarray:
        """[A] noise-free force readings of one hand [g] (actuator torque over the lever arm)."""
        state = self.hands[side]
        return self.data.actuator_force[state.act] * state.hand.to_g

    def angles(self, side: str) -> np.ndarray:
        """[A] noise-free actuated joint angles of one hand [rad]."""
        return self.data.qpos[self.hands[side].qadr].copy()

    def read(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """What one hand reports: ``(theta2 [A] [rad], force [A] [g])`` with sensor noise."""
        return sensor_reading(self.rng, self.angles(side), self.true_force(side), self.angle_noise_rad,
                              self.force_noise_g)

    def contacts(self, side: str) -> np.ndarray:
        """[A] bool: which of one hand's actuators' finger links touch that hand's object now."""
        state = self.hands[side]
        return finger_contacts(self.model, self.data, state.obj_body, state.finger_of_body, len(state.act))

    def hand_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Hand base position [3] and rotation [3, 3] in the robot root frame, now."""
        b = self.hands[side].base_body
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def object_in_hand(self, side: str) -> np.ndarray:
        """[3] the hand's object centre in the hand base frame [m]."""
        p, R = self.hand_pose(side)
        return R.T @ (self.data.xpos[self.hands[side].obj_body] - p)

    def object_height(self, side: str) -> float:
        """Height of the hand's object centre above its resting height [m]."""
        state = self.hands[side]
        return float(self.data.xpos[state.obj_body][2] - state.rest_z)

    def object_on_table(self, side: str) -> bool:
        """Whether the hand's object touches its table now (a contact between the two)."""
        pair = set(self.hands[side].touch_geoms)
        con = self.data.contact[:self.data.ncon]
        return any({int(a), int(b)} == pair for a, b in zip(con.geom1, con.geom2))

    def object_tilt_deg(self, side: str) -> float:
        """Angle of the hand's object's axis from vertical [deg]."""
        z = self.data.xmat[self.hands[side].obj_body].reshape(3, 3)[2, 2]
        return float(np.degrees(np.arccos(np.clip(z, -1.0, 1.0))))

    def object_offset_on_table(self, side: str) -> float:
        """Horizontal distance of the hand's object from where it stood at the start [m]."""
        state = self.hands[side]
        start = state.T_root_table @ object_pose(state.obj, side, self.placements[side])
        return float(np.linalg.norm(self.data.xpos[state.obj_body][:2] - start[:2, 3]))

    def render_hand(self, side: str, width: int = 320, height: int = 240) -> np.ndarray:
        """[H, W, 3] uint8 RGB image from one hand's grasp camera (what the VLM backend sees)."""
        key = (width, height)
        if key == (self.view.width, self.view.height):
            renderer = self.view.renderer
        else:
            if key not in self._renderers:
                self._renderers[key] = self.mujoco.Renderer(self.model, height, width)
            renderer = self._renderers[key]
        renderer.update_scene(self.data, self.hands[side].camera)
        return renderer.render().copy()

    def render(self) -> np.ndarray:
        """[H, W, 3] uint8 RGB image of the whole scene from the robot scene's camera (as simulated now)."""
        return self.view.render()

    def frame_camera(self) -> None:
        """Aim the scene camera at the robot's arms and hands and at every table with its object, from the
        front and above."""
        self.view.camera.elevation = -30.0
        names = self.robot.descriptor.actuated_joints
        ids = set()
        for side in SIDES:
            ids |= {self.model.jnt_bodyid[self.model.joint(names[i]).id] for i in self.index[side]}
            ids |= {self.model.jnt_bodyid[self.model.joint(j).id] for j in self.robot.descriptor.arm_joints(side)}
        points = [self.data.xpos[sorted(ids)]]
        for state in self.hands.values():
            if state.obj is not None:
                centre, half = table_box(state.obj)
                corners = np.array([[centre[0] + x, (centre[1] + y) * SCENE_MIRROR[state.side][1], z, 1.0]
                                    for x in (-half[0], half[0]) for y in (-half[1], half[1])
                                    for z in (0.0, 2 * state.obj.half_height)])
                points.append((state.T_root_table @ corners.T).T[:, :3])
        self.view.frame(np.concatenate(points), 0.05)

    def close(self) -> None:
        """Release the renderers."""
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        self.view.close()

    def __enter__(self) -> "RobotGraspScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()



def _quat_wxyz(R: np.ndarray) -> list[float]:
    """MuJoCo's (w, x, y, z) quaternion of a rotation matrix [3, 3]."""
    return np.roll(matrix_to_quat(R), 1).tolist()

def physics_steps(fps: float) -> int:
    """Physics steps per control frame at ``fps`` [1/s]."""
    return max(1, int(round(1.0 / (fps * TIMESTEP_S))))

