"""Source axes (``--axes``): how the axes of a motion source map onto DexTele's frame.

DexTele's frame has x forward, y to the person's left and z up (``docs/frames.md``). A source that uses
other axes (y up, a camera's x right / y down / z away, a left-handed engine) says so with three signed
axis names, one for each of DexTele's axes in turn: ``--axes A,B,C`` reads "DexTele's x is the source's A,
its y the source's B, its z the source's C". ``-z,x,-y`` is a camera facing the person; ``z,x,y`` a y-up
source whose z points out of the person's chest. The text becomes ``R_torso_src`` [3, 3] whose rows are
those signed unit axes, so a source point ``p`` is ``R_torso_src @ p`` in DexTele's axes.

Each name is ``x``, ``y`` or ``z`` with an optional sign, each axis once (a signed permutation). A map with
determinant -1 says that the source's coordinates are left-handed (Unity's x right, y up, z forward is
``z,-x,y``): the points are then re-expressed, not mirrored, so a left hand stays a left hand and no side is
swapped. Rotations given as matrices are re-expressed as ``R_torso_src @ R @ R_torso_src.T`` (a proper
rotation in either case).
"""

from __future__ import annotations

import numpy as np

from dextele.errors import InputError

_AXIS = {"x": 0, "y": 1, "z": 2}
EXPECTED = ("expected three source axes for DexTele's x (forward), y (left), z (up), each of x, y, z once "
            "with an optional sign, e.g. -z,x,-y (a camera facing the person) or z,x,y (y up)")


def parse_axes(text: str, option: str = "--axes") -> np.ndarray:
    """``R_torso_src`` [3, 3] of an axes text such as ``x,-z,y``.

    Args:
        text: Three comma-separated signed axis names (see the module docstring).
        option: The option or field named in the error message.

    Returns:
        [3, 3] signed permutation matrix; row i is the source axis that points along DexTele's axis i.

    Raises:
        InputError: one line naming ``option``, the value and what is expected.
    """
    parts = [p.strip().lower() for p in str(text).split(",")]
    rows = []
    for part in parts:
        sign, name = (-1.0, part[1:]) if part.startswith("-") else (1.0, part.removeprefix("+"))
        if name not in _AXIS:
            rows = None
            break
        row = np.zeros(3)
        row[_AXIS[name]] = sign
        rows.append(row)
    if rows is None or len(rows) != 3 or len({p.lstrip("+-") for p in parts}) != 3:
        raise InputError(f"{option} {text!r}: not a signed permutation of x, y, z; {EXPECTED}")
    return np.array(rows)


def axes_text(R_torso_src: np.ndarray) -> str:
    """The canonical text of a signed permutation (``parse_axes`` inverted): ``"-z,x,-y"``."""
    names = []
    for row in np.asarray(R_torso_src, dtype=float):
        i = int(np.argmax(np.abs(row)))
        names.append(("-" if row[i] < 0 else "") + "xyz"[i])
    return ",".join(names)


def is_left_handed(R_torso_src: np.ndarray) -> bool:
    """Whether the map has determinant -1 (the source's axes are left-handed)."""
    return bool(np.linalg.det(R_torso_src) < 0)


def points_to_torso_axes(points: np.ndarray, R_torso_src: np.ndarray) -> np.ndarray:
    """Points [..., 3] in source axes → DexTele's axes (``R_torso_src @ p`` for each point)."""
    return np.asarray(points, dtype=float) @ np.asarray(R_torso_src, dtype=float).T


def rotations_to_torso_axes(R: np.ndarray, R_torso_src: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] between frames given in source axes → the same rotations in DexTele's
    axes (``M R Mᵀ``; for a left-handed source this is again a proper rotation)."""
    M = np.asarray(R_torso_src, dtype=float)
    return M @ np.asarray(R, dtype=float) @ M.T
