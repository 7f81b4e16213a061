"""Reading a URDF defensively, before yourdfpy or Pinocchio see it.

:func:`check_urdf` refuses, each with one line ``<urdf>: <element>: <problem>; expected ...``, what would
otherwise hang, crash or quietly produce NaN further on:

* a file above :data:`URDF_MAX_BYTES` (refused unread), XML that is not well formed or nested deeper than
  :data:`URDF_MAX_DEPTH`, a ``<!DOCTYPE>`` (no entity declaration, internal or external, is ever expanded);
* missing, duplicate or unprintable link or joint names, unknown joint or geometry types, a ``<limit>``-less
  revolute or prismatic joint, attributes urdfdom requires;
* numbers that are not finite decimals (``nan``, ``inf``, ``1_0``), vectors of the wrong length, a zero
  joint axis, ``lower > upper``, a negative velocity or effort limit;
* a joint tree that is not a tree: a link with two parent joints, no root link or two of them, a cycle,
  joints naming links that do not exist.

:func:`resolve_mesh` finds a ``<mesh filename>`` the usual ways (``package://`` through
``ROS_PACKAGE_PATH``, a folder of that package name above the robot, or the robot folder itself), and
:func:`check_meshes` reports the first mesh that does not resolve. :func:`urdf_without_meshes` gives the
URDF text without mesh geometry for consumers that need only the kinematics.

:class:`UrdfInfo` then reads the checked file's joint tree, limits and mimic tags (yourdfpy, no meshes) for
the descriptor's validation and the :class:`~dextele.robot.robot.Robot`.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Optional

import numpy as np

from dextele.errors import DescriptorError, first_line
from dextele.robot.robot_yaml import read_bounded
from dextele.robot.schema import SIDES, Capsule, MimicSpec, RobotDescriptor

#: [bytes] largest URDF read (16 MiB; the built-in ones are about 55 KiB); larger files are refused unread
URDF_MAX_BYTES = 16 << 20
#: deepest element nesting accepted (a URDF needs 5: robot/link/visual/geometry/box; urdfdom stops at 500)
URDF_MAX_DEPTH = 64

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")
GEOMETRY_TYPES = ("box", "cylinder", "sphere", "mesh")
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")

# element -> {attribute: (count of numbers, required)}; urdfdom's parser requires what is marked True
_NUMERIC = {
    "origin": {"xyz": (3, False), "rpy": (3, False)},
    "axis": {"xyz": (3, False)},
    "limit": {"lower": (1, False), "upper": (1, False), "effort": (1, True), "velocity": (1, True)},
    "mimic": {"multiplier": (1, False), "offset": (1, False)},
    "dynamics": {"damping": (1, False), "friction": (1, False)},
    "safety_controller": {"soft_lower_limit": (1, False), "soft_upper_limit": (1, False),
                          "k_position": (1, False), "k_velocity": (1, True)},
    "calibration": {"rising": (1, False), "falling": (1, False)},
    "mass": {"value": (1, True)},
    "inertia": {k: (1, True) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")},
    "box": {"size": (3, True)},
    "cylinder": {"radius": (1, True), "length": (1, True)},
    "sphere": {"radius": (1, True)},
    "mesh": {"scale": (3, False)},
    "color": {"rgba": (4, True)},
}


class _NoDoctype(ET.TreeBuilder):
    """An ElementTree builder that refuses any ``<!DOCTYPE>`` (and with it every entity declaration)."""

    def doctype(self, name: str, pubid: Optional[str], system: Optional[str]) -> None:
        raise ValueError("a <!DOCTYPE> declaration")


def parse_urdf_xml(path: Path) -> ET.Element:
    """The root element of a URDF file, read within :data:`URDF_MAX_BYTES` and without a DOCTYPE.

    Raises:
        DescriptorError: not a regular file, too large, or not well-formed XML; one line naming the file.
    """
    raw = read_bounded(path, URDF_MAX_BYTES, "16 MiB", "URDF")
    parser = ET.XMLParser(target=_NoDoctype())
    try:
        parser.feed(raw)
        return parser.close()
    except ET.ParseError as exc:
        raise DescriptorError(f"{path}: line {exc.position[0]}: not well-formed XML: {str(exc).split(':')[0]}; "
                              f"expected a URDF (XML) file") from None
    except ValueError as exc:
        raise DescriptorError(f"{path}: {exc} is not allowed; expected a plain URDF without DTD or entities") from None


def check_urdf(path: Path) -> ET.Element:
    """Check a URDF's syntax, numbers and joint tree (see the module docstring); returns its root element.

    Args:
        path: The URDF file.

    Raises:
        DescriptorError: the first problem, as one line ``<urdf>: <element>: <problem>; expected ...``.
    """
    root = parse_urdf_xml(path)

    def fail(where: str, problem: str) -> None:
        raise DescriptorError(f"{path}: {where}: {problem}")

    if root.tag != "robot":
        fail("top level", f"<{root.tag}> element; expected <robot>")
    if not root.get("name"):
        fail("robot", "no name attribute; expected <robot name=\"...\">")
    stack = [(root, 1)]
    while stack:
        element, depth = stack.pop()
        if depth > URDF_MAX_DEPTH:
            fail(f"<{element.tag}>", f"nested {depth} elements deep; expected at most {URDF_MAX_DEPTH}")
        stack += [(child, depth + 1) for child in element]
    _check_raw_separators(path, fail)
    links = _named(root, "link", fail)
    joints = _named(root, "joint", fail)
    for i, material in enumerate(root.findall("material")):
        _check_numbers(material, f"material {material.get('name', i + 1)!r}", fail)
    for name, link in links.items():
        _check_numbers(link, f"link {name!r}", fail)
        for tag in ("visual", "collision"):
            for element in link.findall(tag):
                _check_geometry(element, f"link {name!r}: <{tag}>", fail)
    for name, joint in joints.items():
        _check_joint(name, joint, links, fail)
    _check_tree(links, joints, fail)
    return root


_NUMERIC_ATTRIBUTE_TEXT = re.compile(
    r"\s(%s)\s*=\s*(\"[^\"]*\"|'[^']*')" % "|".join(sorted({a for attrs in _NUMERIC.values() for a in attrs})))


def _check_raw_separators(path: Path, fail) -> None:
    """No tab or line break inside a numeric attribute: XML parsers turn them into spaces, urdfdom does not."""
    text = path.read_text(encoding="utf-8", errors="replace")
    for match in _NUMERIC_ATTRIBUTE_TEXT.finditer(text):
        if any(c in match.group(2) for c in "\t\r\n"):
            line = text.count("\n", 0, match.start(2)) + 1
            fail(f"line {line}", f"{match.group(1)}={match.group(2)!r} has a tab or line break inside; expected numbers "
                                 f"separated by spaces")


def _named(root: ET.Element, tag: str, fail) -> dict[str, ET.Element]:
    """``{name: element}`` of the root's ``<link>`` or ``<joint>`` children; names present and unique."""
    out: dict[str, ET.Element] = {}
    for i, element in enumerate(root.findall(tag)):
        name = element.get("name")
        if not name:
            fail(f"{tag} #{i + 1}", f"no name attribute; expected <{tag} name=\"...\">")
        if name in out:
            fail(f"{tag} {name!r}", f"name given twice; expected unique {tag} names")
        if not name.isprintable():
            fail(f"{tag} {name!r}", "name holds a control character; expected a printable name")
        out[name] = element
    if tag == "link" and not out:
        fail("robot", "no <link>; expected at least one link")
    return out


#: [m or rad] largest magnitude accepted for a kinematic number (origins, axes, position limits, mimic
#: couplings): anything larger is a units or typing error, and it overflows the kinematics downstream
MAX_KINEMATIC_MAGNITUDE = 1e4
_KINEMATIC = {("origin", "xyz"), ("origin", "rpy"), ("axis", "xyz"), ("limit", "lower"), ("limit", "upper"),
              ("mimic", "multiplier"), ("mimic", "offset")}


def _check_numbers(element: ET.Element, where: str, fail) -> None:
    """Every numeric attribute below ``element`` (see ``_NUMERIC``) is present where required and finite."""
    for child in element.iter():
        for attribute, (count, required) in _NUMERIC.get(child.tag, {}).items():
            text = child.get(attribute)
            if text is None:
                if required:
                    fail(where, f"<{child.tag}> has no {attribute!r}; expected {count} number(s)")
                continue
            # as urdfdom reads them: a scalar exactly, a vector split at spaces
            parts = [text] if count == 1 else [p for p in text.split(" ") if p]
            if len(parts) != count or not all(_NUMBER.fullmatch(p) for p in parts) or \
                    not all(abs(float(p)) < float("inf") for p in parts):
                fail(where, f"<{child.tag} {attribute}={text!r}> is not valid; expected {count} finite decimal "
                            f"number{'s' if count > 1 else ''}")
            if (child.tag, attribute) in _KINEMATIC and any(abs(float(p)) > MAX_KINEMATIC_MAGNITUDE for p in parts):
                fail(where, f"<{child.tag} {attribute}={text!r}> is out of range; expected magnitudes of at most "
                            f"{MAX_KINEMATIC_MAGNITUDE:g}")


def _check_geometry(element: ET.Element, where: str, fail) -> None:
    geometry = element.find("geometry")
    shapes = list(geometry) if geometry is not None else []
    if len(shapes) != 1 or shapes[0].tag not in GEOMETRY_TYPES:
        found = ", ".join(f"<{s.tag}>" for s in shapes) or "none"
        fail(where, f"geometry: {found}; expected one of {', '.join(GEOMETRY_TYPES)} inside <geometry>")
    if shapes[0].tag == "mesh" and not shapes[0].get("filename"):
        fail(where, "<mesh> has no filename; expected <mesh filename=\"...\">")


def _check_joint(name: str, joint: ET.Element, links: dict[str, ET.Element], fail) -> None:
    where = f"joint {name!r}"
    kind = joint.get("type")
    if kind not in JOINT_TYPES:
        fail(where, f"type {kind!r}; expected one of {', '.join(JOINT_TYPES)}")
    for tag in ("parent", "child"):
        element = joint.find(tag)
        link = element.get("link") if element is not None else None
        if not link:
            fail(where, f"no <{tag} link=...>; expected the {tag} link's name")
        if link not in links:
            fail(where, f"{tag} link {link!r} is not a link of this URDF; expected one of its <link> names")
    _check_numbers(joint, where, fail)
    axis = joint.find("axis")
    if kind in ("revolute", "continuous", "prismatic") and axis is not None and axis.get("xyz") is not None:
        if not any(float(v) for v in axis.get("xyz").split()):
            fail(where, f"<axis xyz={axis.get('xyz')!r}> is zero; expected a non-zero axis")
    limit = joint.find("limit")
    if kind in ("revolute", "prismatic"):
        if limit is None:
            fail(where, f"{kind} joint without <limit>; expected <limit lower=... upper=... effort=... "
                        f"velocity=...>")
        lower, upper = float(limit.get("lower", 0)), float(limit.get("upper", 0))
        if lower > upper:
            fail(where, f"<limit> lower {lower} is above upper {upper}; expected lower <= upper")
    if limit is not None:
        for attribute in ("effort", "velocity"):
            if float(limit.get(attribute)) < 0:
                fail(where, f"<limit {attribute}={limit.get(attribute)!r}> is negative; expected a value >= 0")
    mimic = joint.find("mimic")
    if mimic is not None and not mimic.get("joint"):
        fail(where, "<mimic> has no joint attribute; expected <mimic joint=\"...\">")


def _check_tree(links: dict[str, ET.Element], joints: dict[str, ET.Element], fail) -> None:
    """One root link, one parent joint per other link, every link reachable from the root (no cycle)."""
    parent_joint: dict[str, str] = {}
    children: dict[str, list[str]] = {name: [] for name in links}
    for name, joint in joints.items():
        parent, child = joint.find("parent").get("link"), joint.find("child").get("link")
        if child in parent_joint:
            fail(f"link {child!r}", f"child of two joints, {parent_joint[child]!r} and {name!r}; expected one "
                                    f"parent joint per link (a URDF is a tree)")
        parent_joint[child] = name
        children[parent].append(child)
    roots = [name for name in links if name not in parent_joint]
    if len(roots) > 1:
        fail("robot", f"{len(roots)} root links ({', '.join(map(repr, roots[:5]))}); expected exactly one link "
                      f"that is no joint's child")
    if not roots:
        fail("robot", "no root link: every link is a joint's child, so the joints form a cycle; expected a tree")
    reached, stack = {roots[0]}, [roots[0]]
    while stack:
        for child in children[stack.pop()]:
            if child not in reached:
                reached.add(child)
                stack.append(child)
    cut = next(name for name in links if name not in reached) if len(reached) < len(links) else None
    if cut is not None:
        fail(f"joint {parent_joint[cut]!r}", f"part of a cycle (link {cut!r} cannot be reached from the root "
                                             f"link {roots[0]!r}); expected a tree")


# --------------------------------------------------------------------------------------------------
# meshes
# --------------------------------------------------------------------------------------------------
def mesh_candidates(filename: str, urdf_path: Path, robot_folder: Path) -> list[Path]:
    """Where a ``<mesh filename>`` may be, in the order they are tried.

    ``package://PKG/REST``: ``DIR/PKG/REST`` (or ``DIR/REST`` when ``DIR`` is named ``PKG``) for each
    ``DIR`` on ``ROS_PACKAGE_PATH``; then ``REST`` relative to the robot folder and to the URDF's folder;
    then, for the URDF's folder, the robot folder and each of their parent folders ``A``: ``A/REST`` when
    ``A`` is named ``PKG``, and ``A/PKG/REST``. ``file://PATH`` and absolute paths: that path. Anything else:
    relative to the URDF's folder.
    """
    if filename.startswith("file://"):
        return [Path(filename[len("file://"):])]
    if not filename.startswith("package://"):
        return [urdf_path.parent / filename]
    package, _, rest = filename[len("package://"):].partition("/")
    out: list[Path] = []
    for entry in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
        if entry:
            out += [Path(entry) / rest] if Path(entry).name == package else [Path(entry) / package / rest]
    out += [robot_folder / rest, urdf_path.parent / rest]
    for start in dict.fromkeys((urdf_path.parent.resolve(), robot_folder.resolve())):
        for folder in (start, *start.parents):
            out += [folder / rest] if folder.name == package else []
            out.append(folder / package / rest)
    return list(dict.fromkeys(out))


def resolve_mesh(filename: str, urdf_path: Path, robot_folder: Path) -> Optional[Path]:
    """The first existing file of :func:`mesh_candidates`, or None."""
    return next((p for p in mesh_candidates(filename, urdf_path, robot_folder) if p.is_file()), None)


def load_mesh(path: Path, scale=None):
    """A mesh file (STL, OBJ, DAE...) as one ``trimesh.Trimesh`` (a file holding a scene is merged), scaled
    by ``scale`` (a number or [3]; None: as stored): what ``render`` and ``view`` draw.

    Raises:
        ValueError: trimesh cannot read it (``"<exception type>: <its first line>"``), or it holds no
            triangles.
    """
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files (and ImportError for DAE without pycollada)
        raise ValueError(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    if len(getattr(mesh, "faces", ())) == 0:
        raise ValueError("no triangles")
    if scale is not None:
        mesh.apply_scale(np.broadcast_to(np.asarray(scale, dtype=float), (3,)))
    return mesh


def check_meshes(urdf_path: Path, robot_folder: Path) -> None:
    """Every ``<mesh filename>`` of the URDF resolves (see :func:`mesh_candidates`).

    Raises:
        DescriptorError: one line naming the link, the filename and the paths tried.
    """
    for link in parse_urdf_xml(urdf_path).findall("link"):
        for tag in ("visual", "collision"):
            for mesh in link.findall(f"{tag}/geometry/mesh"):
                filename = mesh.get("filename", "")
                tried = mesh_candidates(filename, urdf_path, robot_folder)
                if not any(p.is_file() for p in tried):
                    shown = ", ".join(map(str, tried[:3])) + (f" and {len(tried) - 3} more" if len(tried) > 3 else "")
                    raise DescriptorError(
                        f"{urdf_path}: link {link.get('name')!r}: <{tag}> mesh {filename!r} not found (tried {shown}); "
                        f"expected the file there, or its package folder on ROS_PACKAGE_PATH")


def mesh_free_root(urdf_path: Path) -> ET.Element:
    """The URDF's root element (read as :func:`parse_urdf_xml` reads it) with every ``<visual>`` and
    ``<collision>`` that holds a mesh, or no geometry, removed: what kinematics and primitive rendering
    need, with no mesh file to resolve."""
    root = parse_urdf_xml(urdf_path)
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for element in link.findall(tag):
                geometry = element.find("geometry")
                if geometry is None or geometry.find("mesh") is not None:
                    link.remove(element)
    return root


def urdf_without_meshes(urdf_path: Path) -> str:
    """The text of :func:`mesh_free_root`."""
    return ET.tostring(mesh_free_root(urdf_path), encoding="unicode")


class UrdfInfo:
    """The joint tree of a URDF, checked by :func:`~dextele.robot.urdf_file.check_urdf`, then read with
    yourdfpy (no meshes loaded; its log lines silenced, the error is ours)."""

    def __init__(self, path: Path):
        import logging

        import yourdfpy

        self.path = path
        check_urdf(path)
        log = logging.getLogger("yourdfpy.urdf")  # the logger yourdfpy's parser writes to
        was_disabled, log.disabled = log.disabled, True
        try:
            urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                      build_collision_scene_graph=False, load_collision_meshes=False)
        except Exception as exc:
            raise DescriptorError(f"{path}: cannot parse URDF: {first_line(exc)}") from None
        finally:
            log.disabled = was_disabled
        self._urdf = urdf
        self.links = [link.name for link in urdf.robot.links]
        self.joints = {j.name: j for j in urdf.robot.joints}
        self.parent_joint_of_link = {j.child: j.name for j in urdf.robot.joints}
        self.limits: dict[str, tuple[float, float]] = {}
        for j in urdf.robot.joints:
            if j.type == "continuous" or j.limit is None:
                self.limits[j.name] = (-np.pi, np.pi) if j.type in ("continuous", "revolute") else (-1.0, 1.0)
            else:
                self.limits[j.name] = (float(j.limit.lower), float(j.limit.upper))
        self.velocity: dict[str, float | None] = {
            j.name: (float(j.limit.velocity) if j.limit is not None and j.limit.velocity else None)
            for j in urdf.robot.joints}
        self.urdf_mimic = {
            j.name: MimicSpec(joint=j.name, source=j.mimic.joint,
                              multiplier=float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0),
                              offset=float(j.mimic.offset or 0.0))
            for j in urdf.robot.joints if j.mimic is not None
        }

    def collision_capsules(self) -> list[Capsule]:
        """Capsules approximating the URDF's collision primitives (meshes are skipped)."""
        out = []
        for link in self._urdf.robot.links:
            for col in link.collisions:
                g = col.geometry
                T = np.eye(4) if col.origin is None else np.asarray(col.origin)
                if g.cylinder is not None or g.capsule is not None:
                    prim = g.cylinder or g.capsule
                    half, radius = prim.length / 2, prim.radius
                    a, b = T @ [0, 0, -half, 1], T @ [0, 0, half, 1]
                elif g.sphere is not None:
                    radius = g.sphere.radius
                    a = b = T @ [0, 0, 0, 1]
                elif g.box is not None:
                    size = np.asarray(g.box.size, dtype=float)
                    k = int(np.argmax(size))
                    radius = float(np.delete(size, k).max() / 2)
                    axis = np.zeros(4)
                    axis[k] = max(size[k] / 2 - radius, 0.0)
                    a, b = T @ (np.r_[0, 0, 0, 1] - axis), T @ (np.r_[0, 0, 0, 1] + axis)
                else:
                    continue
                out.append(Capsule(link=link.name, a=tuple(a[:3]), b=tuple(b[:3]), radius=float(radius)))
        return out

    def movable(self, joint: str) -> bool:
        """Whether a joint moves (revolute, continuous or prismatic)."""
        return self.joints[joint].type in ("revolute", "continuous", "prismatic")

    def ancestors_of_link(self, link: str) -> list[str]:
        """Joints from ``link`` up to the root, nearest first."""
        out = []
        while link in self.parent_joint_of_link:
            joint = self.parent_joint_of_link[link]
            out.append(joint)
            link = self.joints[joint].parent
        return out

    def links_above(self, link: str) -> list[str]:
        """Links from ``link``'s parent up to the root, nearest first (``link`` itself excluded)."""
        return [self.joints[j].parent for j in self.ancestors_of_link(link)]

    def link_pose(self, link: str, q: dict[str, float]) -> np.ndarray:
        """[4, 4] pose of ``link`` in the root link's frame with the joints at ``q`` (joints not in it at 0).

        Plain URDF semantics (joint origin, then the motion about or along the normalised axis), no
        Pinocchio model: what the validation of the root frame needs, before any kinematics exist.
        """
        from dextele.geometry import axis_angle_to_matrix

        T = np.eye(4)
        for name in reversed(self.ancestors_of_link(link)):  # from the root down
            j = self.joints[name]
            T = T @ (np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float))
            value = float(q.get(name, 0.0))
            if j.type in ("revolute", "continuous", "prismatic") and value:
                axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
                axis = axis / np.linalg.norm(axis)
                motion = np.eye(4)
                if j.type == "prismatic":
                    motion[:3, 3] = axis * value
                else:
                    motion[:3, :3] = axis_angle_to_matrix(axis, value)
                T = T @ motion
        return T

    def effective_mimic(self, d: RobotDescriptor) -> list[MimicSpec]:
        """Mimic couplings of the hands: explicit lists, else the URDF tags below each flange."""
        if not d.hands:
            return []
        out: list[MimicSpec] = []
        for side in SIDES:
            hand = d.hands[side]
            if hand.mimic is not None:
                out += hand.mimic
                continue
            flange = d.arms[side].joints[-1]
            for name, spec in self.urdf_mimic.items():
                if flange in self.ancestors_of_link(self.joints[name].child):
                    out.append(spec)
        return out

