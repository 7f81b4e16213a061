"""dextele.geometry against hand-computed rotations and Pinocchio's own conversions."""

import subprocess
import sys
import warnings

import numpy as np
import pinocchio as pin
import pytest

from dextele.geometry import (axis_angle_to_matrix, canonical_quat, matrix_to_quat, matrix_to_rpy, quat_angle, quat_to_matrix,
                              rot_x, rot_y, rot_z, rotation_angle, rpy_to_matrix)

S = np.sqrt(0.5)
RZ90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # x -> y, y -> -x
RX90 = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # y -> z, z -> -y


def test_quaternions_are_x_y_z_w():
    assert np.allclose(quat_to_matrix([0, 0, S, S]), RZ90, atol=1e-15)
    assert np.allclose(quat_to_matrix([2 * S, 0, 0, 2 * S]), RX90, atol=1e-15)  # normalised first
    assert np.allclose(matrix_to_quat(RZ90), [0, 0, S, S], atol=1e-15)
    assert np.allclose(matrix_to_quat(quat_to_matrix([0, 0, -S, -S])), [0, 0, S, S], atol=1e-15)  # w >= 0


def test_quaternion_matrices_match_scipy_and_pinocchio_on_random_quaternions():
    from scipy.spatial.transform import Rotation

    q = np.random.default_rng(3).normal(size=(200, 4)) * np.random.default_rng(4).uniform(0.1, 10, (200, 1))
    R = quat_to_matrix(q)
    assert np.allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-14)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-14) and np.allclose(np.linalg.det(R), 1.0)
    w, x, y, z = q[7, [3, 0, 1, 2]] / np.linalg.norm(q[7])
    assert np.allclose(R[7], pin.Quaternion(w, x, y, z).toRotationMatrix(), atol=1e-14)


def test_batches_keep_their_shape_and_missing_items_are_nan():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 3, 4))
    q[1, 2] = np.nan
    q[0, 1] = 0.0
    R = quat_to_matrix(q)
    assert R.shape == (2, 3, 3, 3)
    assert np.isnan(R[1, 2]).all() and np.isnan(R[0, 1]).all() and np.isfinite(R[1, :2]).all()
    for idx in [(0, 0), (1, 1)]:
        w, x, y, z = q[idx][[3, 0, 1, 2]] / np.linalg.norm(q[idx])
        assert np.allclose(R[idx], pin.Quaternion(w, x, y, z).toRotationMatrix(), atol=1e-14)
    back = matrix_to_quat(R)
    assert back.shape == (2, 3, 4) and np.isnan(back[1, 2]).all()
    sign = np.sign(q[1, 0, 3])
    assert np.allclose(back[1, 0], sign * q[1, 0] / np.linalg.norm(q[1, 0]), atol=1e-14)
    assert np.isnan(quat_angle(q[1, 2], q[1, 1]))


def test_axis_rotations_by_hand():
    assert np.allclose(rot_z(np.pi / 2), RZ90, atol=1e-15)
    assert np.allclose(rot_x(np.pi / 2), RX90, atol=1e-15)
    assert np.allclose(rot_y(np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)  # z -> x
    assert rot_x(np.zeros((4, 5))).shape == (4, 5, 3, 3)
    # 120 degrees about the diagonal cycles the axes x -> y -> z -> x.
    cycle = axis_angle_to_matrix(np.ones(3) / np.sqrt(3), 2 * np.pi / 3)
    assert np.allclose(cycle, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    axes = np.array([[1.0, 0, 0], [0, 0, 1]])
    assert np.allclose(axis_angle_to_matrix(axes, np.array([np.pi / 2, np.pi / 2])), [RX90, RZ90], atol=1e-15)


@pytest.mark.parametrize("rpy", [(0.1, 0.2, 0.3), (-2.9, 1.2, 3.0), (3.1, -0.4, -1.7)])
def test_rpy_is_the_urdf_convention(rpy):
    R = rpy_to_matrix(rpy)
    assert np.allclose(R, rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0]), atol=1e-15)
    assert np.allclose(R, pin.rpy.rpyToMatrix(*rpy), atol=1e-15)
    assert np.allclose(matrix_to_rpy(R), rpy, atol=1e-12)
    assert np.allclose(matrix_to_rpy(R), pin.rpy.matrixToRpy(R), atol=1e-12)


def test_rpy_at_gimbal_lock_puts_the_angle_in_roll_without_a_warning():
    R = rpy_to_matrix((0.3, np.pi / 2, 0.2))  # only roll - yaw = 0.1 is defined
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        roll, pitch, yaw = matrix_to_rpy(R)
    assert (roll, yaw) == (pytest.approx(0.1, abs=1e-12), 0.0) and pitch == pytest.approx(np.pi / 2)
    assert np.allclose(rpy_to_matrix((roll, pitch, yaw)), R, atol=1e-12)


def test_angles_between_rotations():
    assert np.allclose(quat_angle([0, 0, 0, 1], [0, 0, S, S]), np.pi / 2)
    assert np.allclose(quat_angle([0, 0, S, S], [0, 0, -S, -S]), 0.0, atol=1e-7)  # q and -q: one rotation
    assert np.allclose(rotation_angle(np.eye(3), RZ90), np.pi / 2)
    angles = np.array([0.3, 1.2, 3.0])
    assert np.allclose(rotation_angle(np.eye(3), rot_y(angles)), angles)
    assert np.allclose(quat_angle(matrix_to_quat(np.eye(3)), matrix_to_quat(rot_y(angles))), angles)
    assert np.isnan(rotation_angle(np.full((3, 3), np.nan), np.eye(3)))


def test_importing_the_motion_package_does_not_load_scipy():
    code = "import sys, dextele.geometry, dextele.motion; print('scipy.spatial' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_empty_batches_keep_their_shape():
    """No items in, no items out (a clip part with zero frames, a frame with no points)."""
    assert quat_to_matrix(np.zeros((0, 4))).shape == (0, 3, 3)
    assert quat_to_matrix(np.zeros((2, 0, 4))).shape == (2, 0, 3, 3)
    assert matrix_to_quat(np.zeros((0, 3, 3))).shape == (0, 4)


def test_cross_is_numpys_to_the_bit():
    from dextele.geometry import cross

    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(5, 7, 3)), rng.normal(size=(7, 3))  # broadcast over the leading axes
    assert np.array_equal(cross(a, b), np.cross(a, b))
    assert np.array_equal(cross(b[0], b[1]), np.cross(b[0], b[1]))
    np.testing.assert_array_equal(cross(np.eye(3)[0], np.eye(3)[1]), [0.0, 0.0, 1.0])  # x × y = z


def test_canonical_quaternions_have_the_sign_matrix_to_quat_gives():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    c = canonical_quat(q)
    np.testing.assert_allclose(c, matrix_to_quat(quat_to_matrix(q)), atol=1e-12)
    np.testing.assert_array_equal(canonical_quat(-q), c)
    assert (c[:, 3] > 0).all()
    # w = 0: the first non-zero of x, y, z positive; NaN stays NaN; the shape is kept
    edge = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -0.6, 0.0], [-0.6, 0.8, 0.0, 0.0], [np.nan] * 4])
    out = canonical_quat(edge.reshape(2, 2, 4)).reshape(4, 4)
    np.testing.assert_array_equal(out[:3], [[0, 1, 0, 0], [0, 0, 0.6, 0], [0.6, -0.8, 0, 0]])
    assert np.isnan(out[3]).all()
