"""Rotation helpers (numpy): quaternions are ``x, y, z, w`` throughout DexTele."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions.

    Args:
        q: [..., 4] quaternions ``x, y, z, w`` (normalised here).

    Returns:
        [..., 3, 3] rotation matrices.
    """
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``x, y, z, w`` (``w >= 0``) of rotation matrices.

    Args:
        R: [..., 3, 3] rotation matrices.

    Returns:
        [..., 4] quaternions.
    """
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    # Shepperd's method: pick the largest of the four squared components for stability.
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    trace = diag.sum(-1)
    cand = np.stack([1 + 2 * diag[:, 0] - trace, 1 + 2 * diag[:, 1] - trace, 1 + 2 * diag[:, 2] - trace,
                     1 + trace], axis=-1)
    k = np.argmax(cand, axis=-1)
    out = np.empty((m.shape[0], 4))
    r = np.sqrt(np.maximum(cand[np.arange(len(k)), k], 1e-300)) / 2  # = |component k|
    for idx in range(4):
        sel = k == idx
        if not sel.any():
            continue
        a, rr = m[sel], r[sel]
        sx = (a[:, 2, 1] - a[:, 1, 2]) / (4 * rr)
        sy = (a[:, 0, 2] - a[:, 2, 0]) / (4 * rr)
        sz = (a[:, 1, 0] - a[:, 0, 1]) / (4 * rr)
        pxy = (a[:, 0, 1] + a[:, 1, 0]) / (4 * rr)
        pxz = (a[:, 0, 2] + a[:, 2, 0]) / (4 * rr)
        pyz = (a[:, 1, 2] + a[:, 2, 1]) / (4 * rr)
        if idx == 0:
            out[sel] = np.stack([rr, pxy, pxz, sx], -1)
        elif idx == 1:
            out[sel] = np.stack([pxy, rr, pyz, sy], -1)
        elif idx == 2:
            out[sel] = np.stack([pxz, pyz, rr, sz], -1)
        else:
            out[sel] = np.stack([sx, sy, sz, rr], -1)
    out *= np.where(out[:, 3:4] < 0, -1.0, 1.0)
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return out.reshape(R.shape[:-2] + (4,))


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Geodesic angle ``2 acos(|<q1, q2>|)`` [rad] between unit quaternions [..., 4] (sign-invariant)."""
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    q2 = q2 / np.linalg.norm(q2, axis=-1, keepdims=True)
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return 2 * np.arccos(np.clip(dot, 0.0, 1.0))


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle [rad] of ``R_a^T R_b`` for rotations [..., 3, 3] (NaN where either is NaN)."""
    c = (np.einsum("...ji,...ji->...", R_a, R_b) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def rot_x(a: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about x by angles ``a`` [..] [rad]."""
    return _axis_rot(np.asarray(a, dtype=float), 0)


def rot_y(a: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about y by angles ``a`` [..] [rad]."""
    return _axis_rot(np.asarray(a, dtype=float), 1)


def rot_z(a: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about z by angles ``a`` [..] [rad]."""
    return _axis_rot(np.asarray(a, dtype=float), 2)


def _axis_rot(a: np.ndarray, axis: int) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about unit ``axis`` [..., 3] by ``angle`` [..] [rad] (Rodrigues)."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)
    x, y, z = np.moveaxis(axis, -1, 0)
    o = np.zeros_like(x)
    K = np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(axis.shape[:-1] + (3, 3))
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)
