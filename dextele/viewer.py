"""The browser viewer: a robot, the human skeleton and per-frame figures, live in a web page (viser).

:class:`Viewer` is the library class both ``dextele view`` (playback of a trajectory file) and
``dextele teleop --view`` (the live loop) use: it serves a page at ``viewer.url``; every
:meth:`Viewer.show_frame` poses the robot, draws the human skeleton and lists the frame's figures::

    from dextele.robot import load_robot
    from dextele.viewer import Viewer

    viewer = Viewer(load_robot("yumi"), port=8080)      # open viewer.url in a browser
    viewer.show_frame(q, human=motion.frame(t), info={"wrist error [m]": 0.02})

The robot is drawn from its URDF's ``<visual>`` elements: boxes, cylinders and spheres as such, and
``<mesh>`` files (what trimesh reads: STL, OBJ, PLY, GLB...; found as ``dextele robots validate``
finds them) as meshes; a mesh file that cannot be found or read is left out with one warning naming
it. Thin grey "bones" join each link to its children (as in ``dextele render``), so a URDF without
visuals still shows its kinematic tree. Links are posed by Pinocchio forward kinematics of the actuated
joint values (mimic joints follow their drivers; other joints stay at zero), the same model the
retargeting and the metrics use. The human skeleton is drawn in the robot's root frame as the metrics
compare it (:func:`dextele.motion.mapping.map_to_robot`), on the robot ("overlay") or beside it, left
side blue and right side red (:mod:`dextele.style`).

``TrajectoryPlayer`` adds the timeline (slider, play/pause, speed, loop) for a recorded trajectory.
Needs the ``view`` extra (viser).
"""

from __future__ import annotations

import atexit
import contextlib
import io
import logging
import signal
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import click
import numpy as np

from dextele.capture.render import HAND_BONES  # the hand's bones as `dextele render` draws them
from dextele.cli import robot_path_option
from dextele.errors import InputError, require
from dextele.motion.format import SIDES
from dextele.style import SIDE_RGBA

BONE_RADIUS = 0.008
BONE_RGB = (140, 158, 184)
ARM_THICKNESS, HAND_THICKNESS = 0.014, 0.005
LAYOUTS = ("beside", "overlay")
#: [g] force drawn as the largest force glyph (the grasp policies' force limit is of this order)
FORCE_FULL_SCALE_G = 1000.0


def _rgb(rgba: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * float(c))) for c in rgba[:3])


def _linear(rgb: Sequence[int]) -> tuple[int, int, int]:
    """sRGB colour -> linear-light values: three.js takes per-vertex colours (the skeleton's) as linear and
    encodes the picture as sRGB, so this makes a line show exactly the colour of :mod:`dextele.style`."""
    c = np.asarray(rgb, dtype=float) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return tuple(int(round(255 * v)) for v in lin)


SIDE_RGB = {side: _rgb(SIDE_RGBA[side]) for side in SIDES}
SIDE_LINE_RGB = {side: _linear(SIDE_RGB[side]) for side in SIDES}
SHOULDER_LINE_RGB = _linear((128, 128, 128))


# --------------------------------------------------------------------------------------------------
# the human skeleton
# --------------------------------------------------------------------------------------------------
@dataclass
class Skeleton:
    """One frame of the human skeleton in the robot's root frame [m]; NaN marks a missing part.

    Attributes:
        arm: ``{side: [3, 3]}`` shoulder, elbow, wrist.
        hand: ``{side: [21, 3]}`` hand points (MediaPipe order).
    """

    arm: dict[str, np.ndarray]
    hand: dict[str, np.ndarray]

    @classmethod
    def from_targets(cls, targets, t: int) -> "Skeleton":
        """Frame ``t`` of :class:`~dextele.motion.mapping.RobotTargets`."""
        return cls(arm={s: targets.arm_pos[s][t] for s in SIDES}, hand={s: targets.hand_pos[s][t] for s in SIDES})

    @classmethod
    def from_motion(cls, frame, kin) -> "Skeleton":
        """A one-frame :class:`~dextele.motion.Motion` mapped onto the robot (scales from that frame)."""
        from dextele.motion.mapping import map_to_robot

        return cls.from_targets(map_to_robot(frame, kin), 0)

    def segments(self, offset: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``{"arms" | "hands": (points [S, 2, 3], colours [S, 2, 3] uint8 linear-light)}`` of the present parts,
        shifted by ``offset`` [3] [m]."""
        out = {}
        for part, thickness in (("arms", ARM_THICKNESS), ("hands", HAND_THICKNESS)):
            points, colours = [], []
            for side in SIDES:
                if part == "arms":
                    p = self.arm[side]
                    bones = [(0, 1), (1, 2)]
                else:
                    p = self.hand[side]
                    bones = HAND_BONES
                for a, b in bones:
                    if np.all(np.isfinite(p[a])) and np.all(np.isfinite(p[b])):
                        points.append((p[a] + offset, p[b] + offset))
                        colours.append((SIDE_LINE_RGB[side], SIDE_LINE_RGB[side]))
            if part == "arms" and all(np.all(np.isfinite(self.arm[s][0])) for s in SIDES):
                points.append((self.arm["left"][0] + offset, self.arm["right"][0] + offset))
                colours.append((SHOULDER_LINE_RGB, SHOULDER_LINE_RGB))
            out[part] = (np.asarray(points, dtype=np.float32).reshape(-1, 2, 3),
                         np.asarray(colours, dtype=np.uint8).reshape(-1, 2, 3))
        return out


# --------------------------------------------------------------------------------------------------
# robot geometry
# --------------------------------------------------------------------------------------------------
@dataclass
class Visual:
    """One drawable piece fixed to a link.

    Attributes:
        link: URDF link it moves with.
        kind: ``box``, ``cylinder``, ``sphere``, ``mesh`` or ``bone``.
        mesh: The geometry (a ``trimesh.Trimesh``) in the visual's own frame.
        T_link: [4, 4] pose of that frame in the link frame.
        rgb: Colour (0..255), or None for a mesh file's own colours.
        source: The mesh file, for ``kind == "mesh"``.
    """

    link: str
    kind: str
    mesh: object
    T_link: np.ndarray
    rgb: tuple[int, int, int] | None
    source: str = ""


@dataclass
class RobotGeometry:
    """What the viewer draws of a robot: its visuals, each link's side, and the meshes left out."""

    visuals: list[Visual]
    side_of_link: dict[str, str | None]
    missing: list[str] = field(default_factory=list)

    @property
    def links(self) -> list[str]:
        return list(self.side_of_link)


def robot_geometry(robot) -> RobotGeometry:
    """The visuals of a robot's URDF, plus a bone from each link to each child link.

    Mesh files resolve as :func:`dextele.robot.urdf_file.resolve_mesh` resolves them; one that is not found
    or not readable is listed in ``missing`` (and warned about by :class:`Viewer`) instead of stopping the view.
    """
    import trimesh
    import yourdfpy

    from dextele.robot.urdf_file import check_urdf, load_mesh, resolve_mesh

    check_urdf(robot.urdf_path)
    log = logging.getLogger("yourdfpy.urdf")
    was_disabled, log.disabled = log.disabled, True
    try:
        urdf = yourdfpy.URDF.load(str(robot.urdf_path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    finally:
        log.disabled = was_disabled
    materials = {m.name: m for m in urdf.robot.materials if m.name}

    def colour(material) -> tuple[int, int, int] | None:
        if material is None:
            return None
        if material.color is None and material.name in materials:
            material = materials[material.name]
        return _rgb(material.color.rgba) if material.color is not None else None

    visuals: list[Visual] = []
    missing: list[str] = []
    for link in urdf.robot.links:
        for v in link.visuals:
            g = v.geometry
            T = np.asarray(v.origin if v.origin is not None else np.eye(4), dtype=float)
            rgb = colour(v.material)
            if g.box is not None:
                visuals.append(Visual(link.name, "box", trimesh.creation.box(extents=g.box.size), T, rgb or BONE_RGB))
            elif g.cylinder is not None:
                mesh = trimesh.creation.cylinder(radius=g.cylinder.radius, height=g.cylinder.length, sections=24)
                visuals.append(Visual(link.name, "cylinder", mesh, T, rgb or BONE_RGB))
            elif g.sphere is not None:
                mesh = trimesh.creation.icosphere(subdivisions=2, radius=g.sphere.radius)
                visuals.append(Visual(link.name, "sphere", mesh, T, rgb or BONE_RGB))
            elif g.mesh is not None:
                path = resolve_mesh(g.mesh.filename, robot.urdf_path, robot.folder)
                try:  # a preview goes on without a piece it cannot find or read
                    if path is None:
                        raise FileNotFoundError("not found")
                    mesh = load_mesh(path, g.mesh.scale)
                except (FileNotFoundError, ValueError) as exc:
                    reason = f"FileNotFoundError: {exc}" if isinstance(exc, FileNotFoundError) else str(exc)
                    missing.append(f"link {link.name!r}: mesh {g.mesh.filename!r} ({reason})")
                    continue
                visuals.append(Visual(link.name, "mesh", mesh, T, rgb, source=str(path)))
    for joint in urdf.robot.joints:
        T = np.asarray(joint.origin if joint.origin is not None else np.eye(4), dtype=float)
        length = float(np.linalg.norm(T[:3, 3]))
        if length < 1e-6:
            continue
        mesh = trimesh.creation.cylinder(radius=BONE_RADIUS, segment=[np.zeros(3), T[:3, 3]], sections=8)
        visuals.append(Visual(joint.parent, "bone", mesh, np.eye(4), BONE_RGB))
    return RobotGeometry(visuals=visuals, side_of_link=_link_sides(robot, urdf), missing=missing)


def _link_sides(robot, urdf) -> dict[str, str | None]:
    """Each link's side: the links below the first joint of an arm belong to that arm's side."""
    children: dict[str, list[str]] = {}
    child_of_joint = {}
    for joint in urdf.robot.joints:
        children.setdefault(joint.parent, []).append(joint.child)
        child_of_joint[joint.name] = joint.child
    sides: dict[str, str | None] = {link.name: None for link in urdf.robot.links}
    for side in SIDES:
        stack = [child_of_joint[robot.descriptor.arms[side].joints[0]]]
        while stack:
            link = stack.pop()
            sides[link] = side
            stack += children.get(link, [])
    return sides


class LinkPoses:
    """World poses of every URDF link from actuated joint values (Pinocchio, the retargeting's model)."""

    def __init__(self, kin, links: Sequence[str]):
        import pinocchio as pin

        self._pin, self.kin = pin, kin
        self.data = kin.model.createData()  # its own data: the viewer may run beside a retargeter
        self.links = list(links)
        self.frame_ids = [kin.model.getFrameId(name) for name in self.links]

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(positions [L, 3], rotations [L, 3, 3])`` of :attr:`links` at actuated ``q`` [N]."""
        pin = self._pin
        pin.framesForwardKinematics(self.kin.model, self.data, self.kin.pin_configuration(np.asarray(q, dtype=float)))
        oMf = self.data.oMf
        return (np.array([oMf[i].translation for i in self.frame_ids]),
                np.array([oMf[i].rotation for i in self.frame_ids]))


def _wxyz(R: np.ndarray) -> np.ndarray:
    """Quaternions ``w, x, y, z`` (viser's order) [..., 4] of rotation matrices [..., 3, 3]."""
    from dextele.geometry import matrix_to_quat

    return np.roll(matrix_to_quat(R), 1, axis=-1)


def _tint(rgb: tuple[int, int, int], side: str | None) -> tuple[int, int, int]:
    """A link colour half-way to its side's colour (for the "by side" robot colouring)."""
    if side is None:
        return rgb
    return tuple(int(round(0.45 * c + 0.55 * s)) for c, s in zip(rgb, SIDE_RGB[side]))


def format_value(value) -> str:
    """A figure for the info table: floats with 4 significant digits, NaN as a dash."""
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            return "—"
        return f"{float(value):.4g}" if abs(value) > 1e-9 else "0"  # round-off noise shows as 0
    if isinstance(value, (list, tuple, np.ndarray)):
        return " ".join(format_value(v) for v in np.asarray(value, dtype=float).ravel())
    return str(value)


# --------------------------------------------------------------------------------------------------
# the viewer
# --------------------------------------------------------------------------------------------------
class Viewer:
    """A robot and a human skeleton in a browser page, updated frame by frame.

    Args:
        robot: A validated :class:`~dextele.robot.Robot`.
        host: Address to serve on (``127.0.0.1``: this machine only; ``0.0.0.0`` to share on the network).
        port: Port (viser takes the next free one when it is in use; see :attr:`url`).
        layout: ``beside`` (the skeleton shifted to the robot's right) or ``overlay`` (on the robot, where
            the metrics compare it).
        title: Panel title.

    Attributes:
        server: The ``viser.ViserServer``; add GUI elements or scene nodes of your own to it.
        geometry: What is drawn of the robot (:class:`RobotGeometry`).
        timeline: The :class:`TrajectoryPlayer` attached to it, or None.
    """

    def __init__(self, robot, *, host: str = "127.0.0.1", port: int = 8080, layout: str = "beside",
                 title: str | None = None):
        from dextele.robot.kinematics import kinematics_of

        viser = require("viser", "view")
        if layout not in LAYOUTS:
            raise InputError(f"Viewer: layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
        self.robot = robot
        self.kin = kinematics_of(robot)
        self.geometry = robot_geometry(robot)
        for line in self.geometry.missing:
            warnings.warn(f"{robot.urdf_path}: {line}; drawn without it", stacklevel=2)
        self._poses = LinkPoses(self.kin, self.geometry.links)
        self._lock = threading.RLock()
        # A browser's speculative connection that never completes its handshake is not an error to report.
        logging.getLogger("websockets.server").setLevel(logging.CRITICAL)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; the caller prints the URL
            self.server = viser.ViserServer(host=host, port=port, label=title or f"DexTele · {robot.name}",
                                            verbose=False)
        self._closed = False
        self.timeline: TrajectoryPlayer | None = None
        atexit.register(self.close)  # before viser's own stop (atexit runs last-registered first)
        # No share button: it would open a tunnel through viser's public relay.
        self.server.gui.configure_theme(show_share_button=False)
        self.server.scene.set_up_direction("+z")
        self._last: tuple | None = None  # (q, human, info, forces) of the frame shown
        self._build_scene(layout)
        self._build_gui(layout)
        self.show_frame(robot.neutral)

    # ---- set-up ------------------------------------------------------------------------------------
    def _build_scene(self, layout: str) -> None:
        scene = self.server.scene
        pos, _ = self._poses(self.robot.neutral)
        low, high = pos.min(0), pos.max(0)
        self._floor_z = min(0.0, float(low[2]))
        scene.add_grid("/floor", width=4.0, height=4.0, cell_size=0.1, section_size=0.5,
                       position=(0.0, 0.0, self._floor_z))
        self._beside_offset = np.array([0.0, -(float(high[1] - low[1]) + 0.4), 0.0])
        self._offset = self._beside_offset if layout == "beside" else np.zeros(3)
        # In front of the robot (its +x), a little to its right and above, looking at its arms (and at the
        # skeleton beside them).
        size = float(max(np.max(high - low + np.abs(self._offset)), 0.5))
        # aimed a little to the robot's left, so the scene sits left of the control panel
        centre = (low + high) / 2 + self._offset / 2 + np.array([0.0, 0.18 * size, 0.0])
        self.server.initial_camera.position = tuple(centre + np.array([0.95, -0.42, 0.38]) * size)
        self.server.initial_camera.look_at = tuple(centre)
        self._link_nodes = {link: scene.add_frame(f"/robot/{i}", show_axes=False)
                            for i, link in enumerate(self.geometry.links)}
        self._meshes = []
        for k, v in enumerate(self.geometry.visuals):
            parent = f"/robot/{self.geometry.links.index(v.link)}"
            common = dict(position=tuple(v.T_link[:3, 3]), wxyz=tuple(_wxyz(v.T_link[:3, :3])))
            if v.rgb is None:  # a mesh file's own colours
                handle = scene.add_mesh_trimesh(f"{parent}/v{k}", v.mesh, **common)
            else:
                handle = scene.add_mesh_simple(f"{parent}/v{k}", np.asarray(v.mesh.vertices, dtype=np.float32),
                                               np.asarray(v.mesh.faces, dtype=np.uint32), color=v.rgb,
                                               flat_shading=v.kind == "box", **common)
            self._meshes.append((v, handle))
        empty = np.zeros((1, 2, 3), dtype=np.float32)
        self._human = {
            "arms": scene.add_line_segments("/human/arms", empty, (0, 0, 0), thickness=ARM_THICKNESS),
            "hands": scene.add_line_segments("/human/hands", empty, (0, 0, 0), thickness=HAND_THICKNESS),
        }
        self._force_tips = self._force_tip_links()
        hm = self.robot.descriptor.hand_model
        self._force_names = list(hm.actuators) if hm is not None else []
        self._forces = [scene.add_icosphere(f"/forces/{i}", radius=1.0, color=(255, 170, 0), visible=False,
                                            subdivisions=2) for i in range(len(self._force_tips))]

    def _force_tip_links(self) -> list[str]:
        """Right-hand fingertip link per grasp force reading, in the hand model's actuator order (empty
        without a hand model)."""
        if self.robot.descriptor.hand_model is None:
            return []
        from dextele.grasp.hand import hand_of

        return hand_of(self.robot, "right").tip_of_actuator()

    def _build_gui(self, layout: str) -> None:
        gui = self.server.gui
        with gui.add_folder("Show"):
            self.show_robot = gui.add_checkbox("Robot", True)
            self.show_human = gui.add_checkbox("Human", True)
            self.layout = gui.add_dropdown("Human placement", LAYOUTS, initial_value=layout)
            self.colouring = gui.add_dropdown("Robot colours", ("urdf", "by side"), initial_value="urdf")
        self.info = gui.add_markdown("")
        if self.geometry.missing:
            gui.add_markdown(f"**{len(self.geometry.missing)} mesh file(s) not drawn** (see the terminal)")

        @self.show_robot.on_update
        def _(_event) -> None:
            for node in self._link_nodes.values():
                node.visible = self.show_robot.value

        @self.show_human.on_update
        def _(_event) -> None:
            for handle in self._human.values():
                handle.visible = self.show_human.value

        @self.layout.on_update
        def _(_event) -> None:
            self._offset = self._beside_offset if self.layout.value == "beside" else np.zeros(3)
            self._redraw()

        @self.colouring.on_update
        def _(_event) -> None:
            by_side = self.colouring.value == "by side"
            for v, handle in self._meshes:
                if v.rgb is not None:
                    handle.color = _tint(v.rgb, self.geometry.side_of_link[v.link]) if by_side else v.rgb

    # ---- per frame ---------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The page to open (``http://HOST:PORT``)."""
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def show_frame(self, q: np.ndarray, human=None, info: Mapping | None = None) -> None:
        """Show one frame.

        Args:
            q: [N] actuated joint values [rad | m] (``robot.descriptor.actuated_joints`` order).
            human: The human at this frame: a :class:`Skeleton` (already in the robot frame), a one-frame
                :class:`~dextele.motion.Motion` (mapped here), or None (no skeleton).
            info: Figures to list, ``{label: value}``; the key ``hand_force`` ([A] grasp force readings [g],
                the hand model's actuator order) is drawn as spheres on the right-hand fingertips instead.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.kin.n,):
            raise InputError(f"Viewer.show_frame: q has shape {q.shape}; expected ({self.kin.n},), the actuated "
                             f"joints of {self.robot.name}")
        if human is not None and not isinstance(human, Skeleton):
            human = Skeleton.from_motion(human, self.kin)
        info = dict(info or {})
        forces = info.pop("hand_force", None)
        with self._lock:
            self._last = (q, human, info, forces)
            self._redraw()

    def _redraw(self) -> None:
        with self._lock:
            if self._last is None:
                return
            q, human, info, forces = self._last
            pos, rot = self._poses(q)
            with self.server.atomic():
                for node, p, wxyz in zip(self._link_nodes.values(), pos, _wxyz(rot)):
                    node.position, node.wxyz = p, wxyz
                self._draw_human(human)
                self._draw_forces(forces, dict(zip(self.geometry.links, pos)))
                self.info.content = _info_table(info, forces, self._force_names)

    def _draw_human(self, human: Skeleton | None) -> None:
        parts = human.segments(self._offset) if human is not None else {}
        for part, handle in self._human.items():
            points, colours = parts.get(part, (np.zeros((0, 2, 3)), np.zeros((0, 2, 3))))
            if len(points) == 0:  # a part missing in this frame: hide it rather than draw stale bones
                handle.visible = False
                continue
            handle.points, handle.colors = points, colours
            handle.visible = self.show_human.value

    def _draw_forces(self, forces, link_pos: dict[str, np.ndarray]) -> None:
        if forces is None or not self._force_tips:
            for sphere in self._forces:
                sphere.visible = False
            return
        forces = np.asarray(forces, dtype=float).reshape(-1)
        for sphere, link, f in zip(self._forces, self._force_tips, forces):
            sphere.position = link_pos[link]
            sphere.scale = 0.004 + 0.02 * float(np.clip(abs(f) / FORCE_FULL_SCALE_G, 0.0, 1.0))
            sphere.visible = bool(np.isfinite(f))

    def close(self) -> None:
        """Stop serving (again: nothing)."""
        if self._closed:
            return
        self._closed = True
        if self.timeline is not None:
            self.timeline.stop()
        atexit.unregister(self.close)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "server stopped" line
            self.server.stop()

    def __enter__(self) -> "Viewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _info_table(info: Mapping, forces, names: Sequence[str]) -> str:
    rows = [f"| {k} | {format_value(v)} |" for k, v in info.items()]
    if forces is not None:
        forces = np.ravel(forces)
        names = list(names) if len(names) == len(forces) else [str(i) for i in range(len(forces))]
        rows += [f"| force {a} [g] | {format_value(float(f))} |" for a, f in zip(names, forces)]
    return "| | |\n|---|---|\n" + "\n".join(rows) if rows else ""


# --------------------------------------------------------------------------------------------------
# playback of a recorded trajectory
# --------------------------------------------------------------------------------------------------
SPEEDS = ("0.1", "0.25", "0.5", "1", "2", "4")


class TrajectoryPlayer:
    """A timeline for a :class:`Viewer`: frame slider, play/pause, speed and loop, and per-frame figures.

    Args:
        viewer: The viewer.
        q: [T, N] actuated joint values, the robot's actuated joint order.
        fps: Frame rate [Hz].
        skeletons: T human frames (:class:`Skeleton`), or None.
        figures: ``{label: [T] values}`` listed for the current frame (e.g. :func:`frame_figures`); a key
            ``hand_force`` holding [T, 6] is drawn on the fingertips.
        play: Start playing at once.
    """

    def __init__(self, viewer: Viewer, q: np.ndarray, fps: float, skeletons: Sequence[Skeleton] | None = None,
                 figures: Mapping[str, np.ndarray] | None = None, play: bool = False):
        self.viewer, self.q, self.fps = viewer, np.asarray(q, dtype=float), float(fps)
        self.T = len(self.q)
        self.skeletons = skeletons
        self.figures = dict(figures or {})
        gui = viewer.server.gui
        with gui.add_folder("Timeline", order=-1):
            self.slider = gui.add_slider("Frame", min=0, max=max(self.T - 1, 1), step=1, initial_value=0,
                                         disabled=self.T < 2)
            self.play_button = gui.add_button("Pause" if play else "Play")
            self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1")
            self.loop = gui.add_checkbox("Loop", True)
            self.time = gui.add_markdown("")
        self.playing = play
        self._stop = threading.Event()
        viewer.timeline = self

        @self.slider.on_update
        def _(_event) -> None:
            self.show(int(self.slider.value))

        @self.play_button.on_click
        def _(_event) -> None:
            self.set_playing(not self.playing)

        self.show(0)
        self._thread = threading.Thread(target=self._run, name="dextele-view-player", daemon=True)
        self._thread.start()

    def show(self, t: int) -> None:
        """Show frame ``t`` (the slider follows)."""
        t = int(np.clip(t, 0, self.T - 1))
        if int(self.slider.value) != t:
            self.slider.value = t  # calls back into show()
            return
        info = {k: v[t] for k, v in self.figures.items()}
        human = self.skeletons[t] if self.skeletons is not None else None
        self.time.content = f"frame {t} / {self.T - 1} · {t / self.fps:.2f} s"
        self.viewer.show_frame(self.q[t], human, info)

    def set_playing(self, playing: bool) -> None:
        self.playing = bool(playing)
        self.play_button.label = "Pause" if self.playing else "Play"

    def _run(self) -> None:
        position = 0.0
        last = time.perf_counter()
        while not self._stop.is_set():
            time.sleep(min(0.05, 1.0 / self.fps))
            now = time.perf_counter()
            if not self.playing or self.T < 2:
                position, last = float(self.slider.value), now
                continue
            if int(self.slider.value) != int(position):  # moved by hand while playing: go on from there
                position = float(self.slider.value)
            position += (now - last) * self.fps * float(self.speed.value)
            last = now
            if position > self.T - 1:
                if self.loop.value:
                    position %= self.T
                else:  # the last frame is on screen before the button says Play
                    position = self.T - 1
                    self.show(self.T - 1)
                    self.set_playing(False)
                    continue
            self.show(int(position))

    def stop(self) -> None:
        """Stop the playback thread."""
        self._stop.set()
        self._thread.join(timeout=1.0)


def frame_figures(robot, q: np.ndarray, fps: float, motion=None, targets=None,
                  extra: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Per-frame figures of a trajectory, ``{label: [T] (or [T, 6] for hand_force)}``.

    With the human motion: the paper's metrics per frame (:func:`dextele.metrics.per_frame`). Always: how
    much of its velocity and acceleration limit the fastest joint uses (1 = at the limit; the motion
    limiter keeps these at or below 1). From a teleop session file (``extra``): the latency and the grasp
    force readings.
    """
    from dextele.retarget.limiter import MotionLimits

    q = np.asarray(q, dtype=float)
    T = len(q)
    out: dict[str, np.ndarray] = {}
    if motion is not None:
        from dextele.metrics import per_frame
        from dextele.robot.kinematics import kinematics_of

        m = per_frame(motion, kinematics_of(robot), q, targets)
        out["MPJPE [m]"] = m["mpjpe"]
        for side in SIDES:
            out[f"{side} wrist error [m]"] = m["wrist"][side]
        for side in SIDES:
            out[f"{side} hand angle error [rad]"] = m["hand_angle"][side]
        if robot.descriptor.hands:
            for side in SIDES:
                out[f"{side} finger error [rad]"] = m["finger"][side]
        out["VE [m/s]"], out["AE [m/s²]"] = m["ve"], m["ae"]
    limits = MotionLimits.from_robot(robot)
    vel = np.zeros(T)
    acc = np.zeros(T)
    if T > 1:
        vel[1:] = np.max(np.abs(np.diff(q, axis=0)) * fps / limits.max_velocity, axis=1)
    if T > 2:
        acc[2:] = np.max(np.abs(np.diff(q, n=2, axis=0)) * fps ** 2 / limits.max_acceleration, axis=1)
    out["velocity / limit (max joint)"] = vel
    out["acceleration / limit (max joint)"] = acc
    extra = extra or {}
    if "latency_ms" in extra and len(extra["latency_ms"]) == T:
        out["latency [ms]"] = np.asarray(extra["latency_ms"], dtype=float)
    if "hand_force" in extra and len(extra["hand_force"]) == T:
        out["hand_force"] = np.asarray(extra["hand_force"], dtype=float).reshape(T, -1)
    return out


def session_extras(path: Path) -> dict[str, np.ndarray]:
    """The optional per-frame arrays of a trajectory file that the viewer shows (teleop sessions write them)."""
    from dextele.io import read_npz
    from dextele.trajectory import TrajectoryError

    data = read_npz(path, TrajectoryError, "a trajectory file")
    return {k: data[k] for k in ("latency_ms", "hand_force") if k in data and data[k].dtype.kind in "iuf"}


def open_trajectory(trajectory: Path | str, motion_path: Path | str | None = None, robot_paths=(), *,
                    host: str = "127.0.0.1", port: int = 8080, layout: str = "beside",
                    play: bool = False) -> TrajectoryPlayer:
    """Serve a trajectory file (and the human motion it was retargeted from) in a :class:`Viewer`.

    Returns:
        The player; ``player.viewer.url`` is the page, ``player.viewer.close()`` stops it.

    Raises:
        InputError: a bad trajectory or motion file, or a motion of another length (one line).
    """
    from dextele.capture.render import _columns
    from dextele.robot import load_robot
    from dextele.trajectory import load_trajectory

    trajectory = Path(trajectory)
    traj = load_trajectory(trajectory)
    robot = load_robot(traj.robot, robot_paths)
    q = _columns(traj, robot, trajectory)
    motion = targets = skeletons = None
    if motion_path is not None:
        from dextele.motion import load_motion
        from dextele.motion.mapping import map_to_robot
        from dextele.robot.kinematics import kinematics_of

        motion = load_motion(motion_path)
        if motion.T != traj.T:
            raise InputError(f"{motion_path}: --motion: {motion.T} frames; expected {traj.T}, the frames of "
                             f"{trajectory}")
        targets = map_to_robot(motion, kinematics_of(robot))
        skeletons = [Skeleton.from_targets(targets, t) for t in range(traj.T)]
    figures = frame_figures(robot, q, traj.fps, motion, targets, session_extras(trajectory))
    viewer = Viewer(robot, host=host, port=port, layout=layout,
                    title=f"DexTele · {robot.name} · {traj.method or 'trajectory'}")
    return TrajectoryPlayer(viewer, q, traj.fps, skeletons, figures, play=play)


@click.command("view")
@click.argument("trajectory", type=click.Path(dir_okay=False))
@click.option("--motion", "motion_path", type=click.Path(dir_okay=False), default=None,
              help="Human motion (.npz) the trajectory was retargeted from: skeleton and per-frame metrics.")
@robot_path_option
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to serve on (0.0.0.0 to reach it from other machines).")
@click.option("--port", type=click.IntRange(1, 65535), default=8080, show_default=True,
              help="Port (the next free one is taken when it is in use).")
@click.option("--layout", type=click.Choice(LAYOUTS), default="beside", show_default=True,
              help="Human skeleton beside the robot, or on it (where the metrics compare it).")
@click.option("--play", is_flag=True, help="Start playing at once.")
def view_cmd(trajectory, motion_path, robot_paths, host, port, layout, play) -> None:
    """Show TRAJECTORY (a retargeted .npz) in the browser: the robot, the human (--motion), a timeline and
    per-frame metrics. Serves until Ctrl-C."""
    player = open_trajectory(trajectory, motion_path, robot_paths, host=host, port=port, layout=layout, play=play)
    click.echo(f"viewer: {player.viewer.url}  ({player.T} frames at {player.fps:g} fps; Ctrl-C to stop)")

    def close() -> None:
        player.stop()
        player.viewer.close()

    serve_until_interrupted(close)


def serve_until_interrupted(close) -> None:
    """Block until Ctrl-C or SIGTERM (a terminated viewer closes like one stopped with Ctrl-C), then call
    ``close()``: what ``dextele view`` and ``teleop --view`` do once the page is served."""
    sys.stdout.flush()
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        close()


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
