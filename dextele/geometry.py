"""Rotations in numpy, backed by :class:`scipy.spatial.transform.Rotation`.

Conventions, throughout DexTele:

* quaternions are ``x, y, z, w`` (scalar last, SciPy's default; MuJoCo's ``w, x, y, z`` is ``np.roll(q, 1)``);
* rotation matrices act on column vectors, ``R_a_b`` maps coordinates in frame ``b`` to frame ``a``;
* roll-pitch-yaw is the URDF's: rotations about the fixed axes x, then y, then z, so
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (SciPy's extrinsic ``"xyz"`` Euler angles).

Every function takes batches ``[..., 4]`` / ``[..., 3, 3]`` of any leading shape. A quaternion or matrix
with a NaN or infinite entry (a missing frame of a motion), or a zero quaternion, gives NaN instead of an
exception. SciPy is imported on first use: ``scipy.spatial`` takes several times numpy's import time, which
``import dextele.motion`` or ``dextele robots list`` need not pay.
"""

from __future__ import annotations

import functools
import warnings
from typing import Callable

import numpy as np


@functools.cache
def _rotation():
    """SciPy's ``Rotation`` class, imported once on first use."""
    from scipy.spatial.transform import Rotation

    return Rotation


def _convert(x: np.ndarray, core: int, out_core: tuple[int, ...], convert: Callable, valid=None) -> np.ndarray:
    """``convert`` applied to the finite items of ``x`` (the last ``core`` axes form one item), NaN elsewhere.

    Args:
        x: [..., *item] array.
        core: Number of trailing axes of one item.
        out_core: Shape of one output item.
        convert: Maps [M, *item] to [M, *out_core].
        valid: [M] extra condition on the flattened items (default: all).
    """
    lead = x.shape[: x.ndim - core]
    flat = x.reshape((-1,) + x.shape[x.ndim - core:])
    if len(flat) == 0:  # no items (e.g. a frame with no hand): nothing to convert
        return np.empty(lead + out_core)
    ok = np.isfinite(flat.reshape(len(flat), -1)).all(-1)
    if valid is not None:
        ok &= valid(flat)
    if ok.all():
        return convert(flat).reshape(lead + out_core)
    out = np.full((len(flat),) + out_core, np.nan)
    if ok.any():
        out[ok] = convert(flat[ok])
    return out.reshape(lead + out_core)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of 3-vectors over the last axis (broadcast), ``np.cross`` written out: the same
    numbers, a third of its time on the one-frame arrays of a stream (np.cross moves axes first)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions.

    Args:
        q: [..., 4] quaternions ``x, y, z, w`` (normalised here).

    Returns:
        [..., 3, 3] rotation matrices (NaN for a non-finite or zero quaternion).
    """
    return _convert(np.asarray(q, dtype=float), 1, (3, 3), _unit_quat_matrix,
                    valid=lambda x: np.einsum("...i,...i->...", x, x) > 0)


def _unit_quat_matrix(q: np.ndarray) -> np.ndarray:
    """[M, 3, 3] rotation matrices of the non-zero quaternions ``q`` [M, 4] (``x, y, z, w``), normalised here:
    SciPy's ``Rotation.from_quat(q).as_matrix()`` written out, the same numbers to rounding, a sixth of its time
    on the two quaternions of a streaming frame (146 -> 25 us; its object costs more than the arithmetic)."""
    q = q / np.sqrt(np.einsum("...i,...i->...", q, q))[:, None]
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    return np.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
                     2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
                     2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], axis=-1).reshape(-1, 3, 3)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``x, y, z, w`` with ``w >= 0`` of rotation matrices.

    Args:
        R: [..., 3, 3] rotation matrices.

    Returns:
        [..., 4] quaternions (NaN for a non-finite matrix).
    """
    return _convert(np.asarray(R, dtype=float), 2, (4,),
                    lambda x: _rotation().from_matrix(x).as_quat(canonical=True))


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """The same rotations as quaternions ``q`` [..., 4] (``x, y, z, w``) with the sign :func:`matrix_to_quat`
    gives (SciPy's canonical form): ``w > 0``, or where ``w = 0`` the first non-zero of ``x, y, z`` positive.
    ``q`` and ``−q`` are one rotation; a consumer of the numbers themselves (a network's input) needs one of
    them. NaN stays NaN."""
    q = np.asarray(q, dtype=float)
    order = q[..., [3, 0, 1, 2]]
    first = np.take_along_axis(order, np.argmax(order != 0, axis=-1)[..., None], axis=-1)
    return np.where(first < 0, -q, q)


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations about unit axes.

    Args:
        axis: [..., 3] unit axes (broadcast against ``angle``).
        angle: [...] angles [rad].

    Returns:
        [..., 3, 3] rotation matrices (NaN where an axis or angle is not finite).
    """
    rotvec = np.asarray(axis, dtype=float) * np.asarray(angle, dtype=float)[..., None]
    return _convert(rotvec, 1, (3, 3), lambda x: _rotation().from_rotvec(x).as_matrix())


def rot_x(a: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about x by angles ``a`` [...] [rad]."""
    return axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), a)


def rot_y(a: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about y by angles ``a`` [...] [rad]."""
    return axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), a)


def rot_z(a: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about z by angles ``a`` [...] [rad]."""
    return axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), a)


def rpy_to_matrix(rpy) -> np.ndarray:
    """Rotations of URDF roll-pitch-yaw angles.

    Args:
        rpy: [..., 3] roll, pitch, yaw [rad].

    Returns:
        [..., 3, 3] ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    return _convert(np.asarray(rpy, dtype=float), 1, (3, 3), lambda x: _rotation().from_euler("xyz", x).as_matrix())


def matrix_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw [rad] of one rotation (the inverse of :func:`rpy_to_matrix`).

    Args:
        R: [3, 3] rotation matrix.

    Returns:
        Roll and yaw in [-pi, pi], pitch in [-pi/2, pi/2]; at pitch ±pi/2 (gimbal lock, where only roll ∓ yaw
        is defined) yaw is 0.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        roll, pitch, yaw = _rotation().from_matrix(np.asarray(R, dtype=float)).as_euler("xyz")
    return float(roll), float(pitch), float(yaw)


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Geodesic angle ``2 acos(|<q1, q2>|)`` [rad] between quaternions [..., 4] (sign-invariant).

    A dot product rather than SciPy's ``(inv(r1) * r2).magnitude()``: the same angle, without building and
    composing two rotations (4 to 8 times slower for the per-frame metrics), and NaN where either is NaN.
    """
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    q2 = q2 / np.linalg.norm(q2, axis=-1, keepdims=True)
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return 2 * np.arccos(np.clip(dot, 0.0, 1.0))


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle [rad] of ``R_a^T R_b`` for rotations [..., 3, 3], from its trace (NaN where either is NaN).

    The trace formula rather than SciPy: a conversion to quaternions first would cost two matrix
    factorisations per pair, where this is one sum of products.
    """
    c = (np.einsum("...ji,...ji->...", R_a, R_b) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))
