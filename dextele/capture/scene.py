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
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from dextele.errors import InputError, require
from dextele.robot import Robot
from dextele.robot.urdf_file import load_mesh, mesh_free_root, parse_urdf_xml, resolve_mesh

ROBOT_GROUP = 1
"""MuJoCo geom group of the robot's geoms (hide it with ``render(show_robot=False)``)."""
COLLISION_GROUP = 3
"""MuJoCo geom group of the URDF's ``<collision>`` geoms when the scene keeps them apart
(``RobotScene(..., keep_collision=True)``); not drawn (MuJoCo draws groups 0-2)."""

BONE_RADIUS = 0.012
ROBOT_RGBA = (0.55, 0.62, 0.72, 1.0)
VISUAL_RGBA = (0.35, 0.45, 0.60, 1.0)

Segment = tuple[np.ndarray, np.ndarray, float, Sequence[float]]
"""An extra capsule to draw: start [3] and end [3] in the robot root frame [m], radius [m], rgba [4]."""


CAMERA_AZIMUTH, CAMERA_ELEVATION = 180.0, -15.0
"""The default view [deg]: from in front of the robot (looking back along -x), slightly from above."""
FRAME_MARGIN = 0.92
"""Fraction of the image's half-width and half-height that :meth:`RobotScene.frame` fills at most."""


class MeshVisual:
    """One ``<visual>`` mesh of a URDF link: the file as resolved, its scale and its pose in the link frame."""

    def __init__(self, link: str, filename: str, path: Path | None, scale: np.ndarray, xyz: np.ndarray,
                 rpy: np.ndarray):
        self.link, self.filename, self.path = link, filename, path
        self.scale, self.xyz, self.rpy = scale, xyz, rpy


def mesh_visuals(urdf_path: os.PathLike | str, robot_folder: os.PathLike | str) -> list[MeshVisual]:
    """Every ``<visual>`` mesh of the URDF, with its file resolved (``path`` None when not found)."""
    urdf_path, robot_folder = Path(urdf_path), Path(robot_folder)

    def numbers(text: str | None, default: tuple[float, float, float]) -> np.ndarray:
        return np.array([float(v) for v in text.split()]) if text else np.array(default, dtype=float)

    out = []
    for link in parse_urdf_xml(urdf_path).iter("link"):
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            origin = visual.find("origin")
            filename = mesh.get("filename", "")
            scale = numbers(mesh.get("scale"), (1.0, 1.0, 1.0))
            out.append(MeshVisual(link.get("name", ""), filename, resolve_mesh(filename, urdf_path, robot_folder),
                                  scale if scale.size == 3 else np.full(3, scale[0]),
                                  numbers(origin.get("xyz") if origin is not None else None, (0, 0, 0)),
                                  numbers(origin.get("rpy") if origin is not None else None, (0, 0, 0))))
    return out


def load_mesh_arrays(path: Path, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] [m], faces [F, 3]) of a mesh file, scaled (:func:`~dextele.robot.urdf_file.load_mesh`).

    Raises:
        ValueError: trimesh cannot read it, or it holds no triangles (MuJoCo needs 4 vertices at least).
    """
    mesh = load_mesh(path, scale)
    vertices, faces = np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64)
    if len(vertices) < 4:
        raise ValueError("no triangles")
    return vertices, faces


def _rpy_quat(rpy: np.ndarray) -> list[float]:
    """URDF roll-pitch-yaw (fixed axes x, y, z) -> MuJoCo quaternion (w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_euler("xyz", rpy).as_quat()
    return [w, x, y, z]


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
            robot, looking back along -x, framing the arms' whole reach; :meth:`frame` re-aims it at given
            points, or change ``lookat``/``distance``/``azimuth``/``elevation``).
        width, height: Frame size [px].
        floor_z: Height of the floor [m] (the robot's lowest point, see :meth:`place_floor`).
        mesh_geoms: The URDF ``<visual>`` meshes drawn (:class:`MeshVisual`).
    """

    def __init__(self, robot: Robot, *, width: int = 320, height: int = 240,
                 edit_spec: Callable[[object], None] | None = None, keep_collision: bool = False):
        """Load the robot.

        Args:
            robot: A validated robot.
            width: Frame width [px].
            height: Frame height [px].
            edit_spec: Called with the :class:`mujoco.MjSpec` before compiling (add objects, actuators...).
            keep_collision: Keep the URDF's ``<collision>`` geoms apart from its visuals, in
                :data:`COLLISION_GROUP` (not drawn; still without contacts: ``edit_spec`` turns on the
                ones a simulation needs). False draws both, as a preview should.
        """
        mujoco = require("mujoco", "sim")
        self._mj = mujoco
        self.robot = robot
        self.width, self.height = int(width), int(height)
        try:
            spec = mujoco.MjSpec.from_string(_mesh_free_urdf(robot.urdf_path))
        except (ValueError, ET.ParseError) as exc:
            raise InputError(f"{robot.urdf_path}: MuJoCo cannot load this URDF: {str(exc).splitlines()[0]}") from None
        self.mesh_geoms = self._add_meshes(spec)
        self._decorate(spec, skip_bones={m.link for m in self.mesh_geoms}, keep_collision=keep_collision)
        if edit_spec is not None:
            edit_spec(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)

        from dextele.robot.kinematics import kinematics_of

        kin = kinematics_of(robot)
        self._A, self._b = kin.A, kin.b
        names = [kin.model.names[j] for j in range(1, kin.model.njoints)]
        self._qpos_adr = np.array([self.model.jnt_qposadr[self.model.joint(name).id] for name in names])
        self.set_q(robot.neutral)
        self.floor_z = self.place_floor()
        self.camera = self._default_camera()
        self._renderer = None       # made on first use (a GL context costs seconds in software GL)
        self._option = mujoco.MjvOption()

    # ---- building ----------------------------------------------------------------------------------
    def _add_meshes(self, spec) -> list[MeshVisual]:
        """The URDF's ``<visual>`` meshes as MuJoCo mesh geoms on their links' bodies (named
        ``dextele_mesh_<k>``); returns those drawn. A mesh that cannot be found or read is left out with a
        warning (its link is drawn as bones)."""
        mj = self._mj
        drawn = []
        for k, visual in enumerate(mesh_visuals(self.robot.urdf_path, self.robot.folder)):
            body = spec.body(visual.link)
            problem = None if visual.path is not None else "file not found"
            if body is None:
                problem = "the link is not a MuJoCo body"
            if problem is None:
                try:
                    vertices, faces = load_mesh_arrays(visual.path, visual.scale)
                except ValueError as exc:
                    problem = f"cannot be read ({exc})"
            if problem is not None:
                warnings.warn(f"{self.robot.urdf_path}: link {visual.link!r}: <visual> mesh {visual.filename!r}: "
                              f"{problem}; drawn as bones", stacklevel=3)
                continue
            name = f"dextele_mesh_{k}"
            mesh = spec.add_mesh(name=name, uservert=vertices.ravel().tolist(), userface=faces.ravel().tolist())
            mesh.inertia = mj.mjtMeshInertia.mjMESH_INERTIA_SHELL  # any surface, open or closed, compiles
            body.add_geom(name=name, type=mj.mjtGeom.mjGEOM_MESH, meshname=name, pos=visual.xyz.tolist(),
                          quat=_rpy_quat(visual.rpy), mass=0.0)
            drawn.append(visual)
        return drawn

    def _decorate(self, spec, skip_bones: set[str] = frozenset(), keep_collision: bool = False) -> None:
        """Robot geoms into :data:`ROBOT_GROUP` (the URDF's collision geoms into :data:`COLLISION_GROUP`
        with ``keep_collision``), all without contacts; bones (except for links in ``skip_bones``, drawn by
        their meshes), light, floor and sky added."""
        mj = self._mj
        for geom in spec.geoms:
            # MuJoCo's URDF reader puts <collision> geoms in group 0 with contacts, <visual> ones in group 1.
            collision = keep_collision and geom.group == 0 and geom.contype != 0
            geom.group = COLLISION_GROUP if collision else ROBOT_GROUP
            geom.contype, geom.conaffinity = 0, 0
            if not collision:
                geom.rgba = VISUAL_RGBA
        for body in spec.bodies:
            if body.name == "world" or body.name in skip_bones:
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

    def place_floor(self, below: float | None = None) -> float:
        """Put the floor at the lowest point of the robot's geoms at the current pose (at most z = 0, the
        root; at most ``below`` when given), so a humanoid's feet rest on it instead of sinking below it,
        and nothing the arms do goes under it; returns its height [m] (also kept in ``floor_z``)."""
        floor_z = min(0.0, float(self.robot_points()[:, 2].min()), np.inf if below is None else below)
        floor = self.model.geom("dextele_floor").id
        # Compiled at the world origin, the floor is marked "same frame as its body", which makes MuJoCo
        # ignore geom_pos; unmark it so mj_kinematics places it (before, it stayed at z = 0).
        self.model.geom_sameframe[floor] = 0
        self.model.geom_pos[floor] = [0.0, 0.0, floor_z]
        self._mj.mj_kinematics(self.model, self.data)
        self.floor_z = floor_z
        return floor_z

    def robot_points(self) -> np.ndarray:
        """[8 G, 3] corners of every robot geom's bounding box in the robot root frame [m], current pose."""
        ids = np.flatnonzero(self.model.geom_group == ROBOT_GROUP)
        aabb = self.model.geom_aabb[ids].reshape(-1, 2, 3)  # centre and half-size, in the geom frame
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        local = aabb[:, None, 0, :] + signs[None] * aabb[:, None, 1, :]  # [G, 8, 3]
        R = self.data.geom_xmat[ids].reshape(-1, 3, 3)
        return (np.einsum("gij,gkj->gki", R, local) + self.data.geom_xpos[ids][:, None]).reshape(-1, 3)

    def reach(self) -> list[tuple[np.ndarray, float]]:
        """Per arm, (shoulder position [3], radius [m]) of a sphere holding everything the arm can reach:
        the longest chain of link offsets from the shoulder to any link below it, plus that link's geom
        extent (links are rigid, so no pose gets farther)."""
        m = self.model
        out = []
        for side in ("left", "right"):
            shoulder = m.body(self.robot.descriptor.arms[side].frames.shoulder).id
            length = {shoulder: 0.0}
            radius = 0.0
            for b in range(shoulder + 1, m.nbody):  # MuJoCo orders bodies parents first
                parent = int(m.body_parentid[b])
                if parent in length:
                    length[b] = length[parent] + float(np.linalg.norm(m.body_pos[b]))
            for g in np.flatnonzero(m.geom_group == ROBOT_GROUP):
                b = int(m.geom_bodyid[g])
                if b in length:
                    radius = max(radius, length[b] + float(np.linalg.norm(m.geom_pos[g])) + float(m.geom_rbound[g]))
            out.append((self.data.xpos[shoulder].copy(), radius))
        return out

    def frame(self, points: np.ndarray, radii: np.ndarray | float = 0.0) -> None:
        """Aim the camera (keeping its azimuth and elevation) so that every sphere (``points`` [K, 3],
        ``radii`` [K] [m], 0 for points) is inside the image, filling at most :data:`FRAME_MARGIN` of it.

        Exact for the pinhole camera: the distance is the smallest at which each sphere lies inside the
        four side planes of the view frustum, with the look-at point at the centre of their bounding box.
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        radii = np.broadcast_to(np.asarray(radii, dtype=float), (len(points),))
        keep = np.all(np.isfinite(points), axis=1)
        points, radii = points[keep], radii[keep]
        if len(points) == 0:
            return
        low, high = (points - radii[:, None]).min(0), (points + radii[:, None]).max(0)
        center = (low + high) / 2
        az, el = np.radians(self.camera.azimuth), np.radians(self.camera.elevation)
        forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        ty = np.tan(np.radians(self.model.vis.global_.fovy) / 2) * FRAME_MARGIN
        tx = ty * self.width / self.height
        rel = points - center
        a, b, d = np.abs(rel @ right), np.abs(rel @ up), rel @ forward
        need = np.concatenate([(a + radii * np.sqrt(1 + tx * tx)) / tx - d,
                               (b + radii * np.sqrt(1 + ty * ty)) / ty - d,
                               radii - d + 0.05])  # and 5 cm in front of the camera at least
        self.camera.lookat[:] = center
        self.camera.distance = max(0.3, float(need.max()))

    def _default_camera(self):
        """A free camera in front of the robot framing the whole body and the arms' reach (:meth:`reach`)."""
        mj = self._mj
        camera = mj.MjvCamera()
        camera.type = mj.mjtCamera.mjCAMERA_FREE
        camera.azimuth, camera.elevation = CAMERA_AZIMUTH, CAMERA_ELEVATION
        self.camera = camera
        body = self.robot_points()
        spheres = self.reach()
        self.frame(np.concatenate([body, [c for c, _ in spheres]]),
                   np.concatenate([np.zeros(len(body)), [r for _, r in spheres]]))
        return camera

    def project(self, points: np.ndarray) -> np.ndarray:
        """[K, 2] pixel coordinates (x right, y down) of world points [K, 3] through the camera as MuJoCo
        sets it up for :meth:`render` (its own frustum), for checks and overlays."""
        renderer = self.renderer
        renderer.update_scene(self.data, camera=self.camera)
        scene = renderer.scene
        cam = self._mj.mjv_averageCamera(scene.camera[0], scene.camera[1])  # the two eyes' mean: mono view
        pos, fwd, up = np.array(cam.pos), np.array(cam.forward), np.array(cam.up)
        right = np.cross(fwd, up)
        rel = np.asarray(points, dtype=float) - pos
        z = rel @ fwd
        x = (rel @ right) / z * cam.frustum_near
        y = (rel @ up) / z * cam.frustum_near
        half_height = (cam.frustum_top - cam.frustum_bottom) / 2
        half_width = cam.frustum_width or half_height * self.width / self.height  # 0: from the aspect ratio
        nx = (x - cam.frustum_center) / half_width  # [-1, 1] across the image
        ny = (y - (cam.frustum_top + cam.frustum_bottom) / 2) / half_height
        return np.stack([(nx + 1) / 2 * self.width, (1 - ny) / 2 * self.height], axis=1)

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
        renderer = self.renderer
        renderer.update_scene(self.data, camera=self.camera, scene_option=self._option)
        scene = renderer.scene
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
        return renderer.render().copy()

    @property
    def renderer(self):
        """The :class:`mujoco.Renderer` of ``width`` x ``height`` frames (made on first use)."""
        if self._renderer is None:
            self._renderer = self._mj.Renderer(self.model, height=self.height, width=self.width)
        return self._renderer

    def close(self) -> None:
        """Free the renderer's GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "RobotScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
