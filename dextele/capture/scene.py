"""A robot in MuJoCo, driven by actuated joint values: offscreen frames for videos and a model to simulate.

:class:`RobotScene` loads a robot's URDF into MuJoCo (mesh geometry is dropped: DexTele's robots are
mesh-free, and a missing mesh file must not stop a preview), keeps every link as a body (no static-body
fusing, so every URDF frame can be looked up by name), draws each link as a capsule "bone" from its origin
to each child link's origin plus any primitive ``<visual>`` of the URDF, and adds a light, a floor and a
sky. Its configuration is set from the robot's **actuated** joint values ``q`` [N]
(:attr:`~dextele.robot.RobotDescriptor.actuated_joints` order); mimic joints follow their drivers through
the kinematic model's map ``theta = A q + b``, and joints outside the model stay at zero.

Use it for playback (``set_q`` + ``render``) or as the base of a simulation: pass ``edit_spec`` to add
bodies (e.g. a graspable object) or actuators to the :class:`mujoco.MjSpec` before it is compiled, then
step ``scene.model`` / ``scene.data`` with MuJoCo yourself. Robot geoms are in geom group
:data:`ROBOT_GROUP` and never collide (``contype = conaffinity = 0``); anything added by ``edit_spec`` keeps
its own settings.

Example::

    with RobotScene(robot, width=320, height=240) as scene:
        scene.set_q(q)
        image = scene.render()                       # [240, 320, 3] uint8
        image = scene.render(segments=bones)         # with extra capsules (e.g. a human skeleton)
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from dextele.errors import InputError, require
from dextele.robot import Robot
from dextele.robot.urdf_file import mesh_free_root

ROBOT_GROUP = 1
"""MuJoCo geom group of the robot's geoms (hide it with ``render(show_robot=False)``)."""

BONE_RADIUS = 0.012
ROBOT_RGBA = (0.55, 0.62, 0.72, 1.0)
VISUAL_RGBA = (0.35, 0.45, 0.60, 1.0)

Segment = tuple[np.ndarray, np.ndarray, float, Sequence[float]]
"""An extra capsule to draw: start [3] and end [3] in the robot root frame [m], radius [m], rgba [4]."""


def _mesh_free_urdf(path: os.PathLike | str) -> str:
    """URDF text without mesh geometry, with MuJoCo compiler options that keep every link as a body."""
    root = mesh_free_root(Path(path))
    for element in root.findall("mujoco"):
        root.remove(element)
    mujoco_tag = ET.SubElement(root, "mujoco")
    ET.SubElement(mujoco_tag, "compiler", fusestatic="false", discardvisual="false", boundmass="1e-4",
                  boundinertia="1e-8", balanceinertia="true", angle="radian")
    return ET.tostring(root, encoding="unicode")


class RobotScene:
    """A robot loaded into MuJoCo with an offscreen renderer.

    Attributes:
        robot: The robot.
        model: The compiled :class:`mujoco.MjModel`.
        data: Its :class:`mujoco.MjData`.
        camera: The :class:`mujoco.MjvCamera` used by :meth:`render` (a free camera in front of the
            robot, looking back along -x at its arms; change ``lookat``/``distance``/``azimuth``/``elevation``).
        width, height: Frame size [px].
    """

    def __init__(self, robot: Robot, *, width: int = 320, height: int = 240,
                 edit_spec: Callable[[object], None] | None = None):
        """Load the robot.

        Args:
            robot: A validated robot.
            width: Frame width [px].
            height: Frame height [px].
            edit_spec: Called with the :class:`mujoco.MjSpec` before compiling (add objects, actuators...).
        """
        mujoco = require("mujoco", "sim")
        self._mj = mujoco
        self.robot = robot
        self.width, self.height = int(width), int(height)
        try:
            spec = mujoco.MjSpec.from_string(_mesh_free_urdf(robot.urdf_path))
        except (ValueError, ET.ParseError) as exc:
            raise InputError(f"{robot.urdf_path}: MuJoCo cannot load this URDF: {str(exc).splitlines()[0]}") from None
        self._decorate(spec)
        if edit_spec is not None:
            edit_spec(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)

        kin = robot.kinematics()
        self._A, self._b = kin.A, kin.b
        names = [kin.model.names[j] for j in range(1, kin.model.njoints)]
        self._qpos_adr = np.array([self.model.jnt_qposadr[self.model.joint(name).id] for name in names])
        self.set_q(robot.neutral)
        self.camera = self._default_camera()
        self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
        self._option = mujoco.MjvOption()

    # ---- building ----------------------------------------------------------------------------------
    def _decorate(self, spec) -> None:
        """Robot geoms into :data:`ROBOT_GROUP` without contacts; bones, light, floor and sky added."""
        mj = self._mj
        for geom in spec.geoms:
            geom.group, geom.contype, geom.conaffinity = ROBOT_GROUP, 0, 0
            geom.rgba = VISUAL_RGBA
        for body in spec.bodies:
            if body.name == "world":
                continue
            for child in body.bodies:
                end = np.asarray(child.pos, dtype=float)
                if np.linalg.norm(end) < 1e-6:
                    continue
                bone = body.add_geom(type=mj.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, *end],
                                     size=[BONE_RADIUS, 0, 0], rgba=ROBOT_RGBA)
                bone.group, bone.contype, bone.conaffinity = ROBOT_GROUP, 0, 0
        # Coarser capsule/sphere tessellation: ~3x faster software rendering (EGL on Mesa) with many geoms.
        spec.visual.quality.numslices, spec.visual.quality.numstacks = 12, 6
        spec.visual.global_.offwidth = max(self.width, 640)
        spec.visual.global_.offheight = max(self.height, 480)
        spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
        spec.worldbody.add_light(pos=[1.5, 0.5, 3.0], dir=[-0.4, -0.1, -1.0], diffuse=[0.6, 0.6, 0.6])
        spec.add_texture(name="dextele_sky", type=mj.mjtTexture.mjTEXTURE_SKYBOX,
                         builtin=mj.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[0.85, 0.88, 0.92],
                         rgb2=[0.55, 0.6, 0.68], width=64, height=64)
        spec.add_texture(name="dextele_floor", type=mj.mjtTexture.mjTEXTURE_2D,
                         builtin=mj.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=[0.78, 0.78, 0.76],
                         rgb2=[0.68, 0.68, 0.66], width=64, height=64)
        material = spec.add_material(name="dextele_floor")
        material.textures[mj.mjtTextureRole.mjTEXROLE_RGB] = "dextele_floor"
        material.texrepeat = [8, 8]
        self._floor = spec.worldbody.add_geom(name="dextele_floor", type=mj.mjtGeom.mjGEOM_PLANE,
                                              size=[4, 4, 0.05], material="dextele_floor")

    def _default_camera(self):
        """A free camera in front of the robot framing its arm and hand bodies."""
        mj = self._mj
        kin = self.robot.kinematics()
        points = np.stack([self.data.xpos[self.model.body(name).id] for name in kin.frame_names])
        low, high = points.min(0), points.max(0)
        floor_z = min(0.0, float(self.data.xpos[1:, 2].min()))
        self.model.geom_pos[self.model.geom("dextele_floor").id] = [0.0, 0.0, floor_z]
        camera = mj.MjvCamera()
        camera.type = mj.mjtCamera.mjCAMERA_FREE
        camera.lookat[:] = (low + high) / 2
        camera.distance = max(0.6, 2.1 * float(np.max(high - low)))
        camera.azimuth, camera.elevation = 180.0, -15.0
        return camera

    # ---- configuration -----------------------------------------------------------------------------
    def set_q(self, q: np.ndarray) -> None:
        """Set the robot configuration from actuated joint values.

        Args:
            q: [N] actuated joint values [rad | m] in ``robot.descriptor.actuated_joints`` order; mimic
                joints follow their drivers, other joints stay at zero.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self._A.shape[1],):
            raise InputError(f"RobotScene.set_q: q has shape {q.shape}; expected ({self._A.shape[1]},)")
        self.data.qpos[self._qpos_adr] = self._A @ q + self._b
        self._mj.mj_kinematics(self.model, self.data)

    def body_position(self, name: str) -> np.ndarray:
        """[3] position [m] of a link (MuJoCo body) in the robot root frame at the current configuration."""
        return self.data.xpos[self.model.body(name).id].copy()

    # ---- rendering ---------------------------------------------------------------------------------
    def render(self, q: np.ndarray | None = None, *, segments: Iterable[Segment] = (),
               show_robot: bool = True) -> np.ndarray:
        """One frame.

        Args:
            q: [N] actuated configuration to show first (default: the current one).
            segments: Extra capsules to draw (e.g. a human skeleton in the robot root frame).
            show_robot: Draw the robot's geoms.

        Returns:
            [height, width, 3] uint8 RGB image.
        """
        mj = self._mj
        if q is not None:
            self.set_q(q)
        self._option.geomgroup[ROBOT_GROUP] = 1 if show_robot else 0
        self._renderer.update_scene(self.data, camera=self.camera, scene_option=self._option)
        scene = self._renderer.scene
        # Software GL (EGL on Mesa): shadows and reflections would cost ~4x the frame time.
        scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        for start, end, radius, rgba in segments:
            if scene.ngeom >= scene.maxgeom:
                break
            start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
            if not (np.all(np.isfinite(start)) and np.all(np.isfinite(end))):
                continue
            geom = scene.geoms[scene.ngeom]
            mj.mjv_initGeom(geom, mj.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(),
                            np.asarray(rgba, dtype=np.float32))
            mj.mjv_connector(geom, mj.mjtGeom.mjGEOM_CAPSULE, float(radius), start, end)
            scene.ngeom += 1
        return self._renderer.render().copy()

    def close(self) -> None:
        """Free the renderer's GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "RobotScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
