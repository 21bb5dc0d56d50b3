import numpy as np
import pytest

from conftest import random_rotations
from udp_edge import rotations as r


def _is_rotation(R, tol=1e-9):
    eye = np.eye(3)
    return np.allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=tol) and np.allclose(np.linalg.det(R), 1.0, atol=tol)


def test_axis_angle_matrix_round_trip_batched(rng):
    aa = rng.normal(size=(4, 5, 3))
    aa *= (rng.uniform(0, np.pi - 1e-3, (4, 5)) / np.linalg.norm(aa, axis=-1))[..., None]
    R = r.axis_angle_to_matrix(aa)
    assert R.shape == (4, 5, 3, 3) and _is_rotation(R)
    np.testing.assert_allclose(r.matrix_to_axis_angle(R), aa, atol=1e-6)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
def test_180_degree_rotations_round_trip(axis):
    a = np.array(axis, float) / np.linalg.norm(axis) * np.pi
    R = r.axis_angle_to_matrix(a)
    back = r.axis_angle_to_matrix(r.matrix_to_axis_angle(R))
    np.testing.assert_allclose(back, R, atol=1e-6)
    q = r.matrix_to_quaternion(R)
    assert abs(q[0]) < 1e-6  # w = cos(90°)
    np.testing.assert_allclose(r.quaternion_to_matrix(q), R, atol=1e-6)


def test_zero_rotation_is_identity():
    np.testing.assert_allclose(r.axis_angle_to_matrix(np.zeros(3)), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r.matrix_to_axis_angle(np.eye(3)), np.zeros(3), atol=1e-12)
    np.testing.assert_allclose(r.matrix_to_quaternion(np.eye(3)), [1, 0, 0, 0], atol=1e-12)


def test_quaternion_round_trips(rng):
    R = random_rotations(rng, (100,))
    q = r.matrix_to_quaternion(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(r.quaternion_to_matrix(q), R, atol=1e-6)
    aa = r.quaternion_to_axis_angle(q)
    np.testing.assert_allclose(r.axis_angle_to_quaternion(aa), q, atol=1e-6)


def test_quaternion_component_order_is_wxyz():
    q = r.axis_angle_to_quaternion(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-12)
    R = r.quaternion_to_matrix(q)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_6d_layout_and_round_trip(rng):
    R = random_rotations(rng, (7, 3))
    d6 = r.matrix_to_rotation_6d(R)
    assert d6.shape == (7, 3, 6)
    # [R00, R10, R20, R01, R11, R21] (spec §0)
    np.testing.assert_array_equal(d6[..., :3], R[..., :, 0])
    np.testing.assert_array_equal(d6[..., 3:], R[..., :, 1])
    np.testing.assert_allclose(r.rotation_6d_to_matrix(d6), R, atol=1e-9)


def test_gram_schmidt_never_nan_on_degenerate_input():
    bad = np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 2, 0, 0], [0, 0, 0, 0, 1, 0], [1e-30, 0, 0, 0, 0, 1e-30],
                    [0, 1, 0, 0, 1, 0]], float)
    R = r.rotation_6d_to_matrix(bad)
    assert np.all(np.isfinite(R)) and _is_rotation(R, 1e-6)
    np.testing.assert_allclose(R[0], np.eye(3))
    # First column keeps the given direction when it exists.
    np.testing.assert_allclose(R[1][:, 0], [1, 0, 0])
    np.testing.assert_allclose(R[4][:, 0], [0, 1, 0])


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_round_trip(order, rng):
    ang = rng.uniform(-1.4, 1.4, (50, 3))
    R = r.euler_to_matrix(ang, order)
    np.testing.assert_allclose(r.euler_to_matrix(r.matrix_to_euler(R, order), order), R, atol=1e-9)
    np.testing.assert_allclose(r.matrix_to_euler(R, order), ang, atol=1e-9)


def test_euler_is_intrinsic_in_channel_order():
    a = np.deg2rad([30.0, 40.0, 50.0])
    expected = (r.axis_angle_to_matrix([0, 0, a[0]]) @ r.axis_angle_to_matrix([a[1], 0, 0])
                @ r.axis_angle_to_matrix([0, a[2], 0]))
    np.testing.assert_allclose(r.euler_to_matrix(a, "ZXY"), expected, atol=1e-12)


def test_rotation_between_and_kabsch(rng):
    a = rng.normal(size=(20, 3))
    b = rng.normal(size=(20, 3))
    R = r.rotation_between(a, b)
    got = np.einsum("tij,tj->ti", R, a / np.linalg.norm(a, axis=-1, keepdims=True))
    np.testing.assert_allclose(got, b / np.linalg.norm(b, axis=-1, keepdims=True), atol=1e-9)
    # antiparallel
    R = r.rotation_between(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]))
    np.testing.assert_allclose(R @ [1, 0, 0], [-1, 0, 0], atol=1e-9)
    Rt = random_rotations(rng, (5,))
    pts = rng.normal(size=(5, 4, 3))
    np.testing.assert_allclose(r.kabsch(pts, np.einsum("bij,bkj->bki", Rt, pts)), Rt, atol=1e-9)


def test_slerp_resampling_halves_angle():
    R = r.axis_angle_to_matrix(np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]]))
    up = r.resample_rotations(R, 1.0, 2.0)
    assert up.shape == (5, 3, 3)
    np.testing.assert_allclose(r.matrix_to_axis_angle(up)[:, 2], [0, 0.5, 1.0, 1.5, 2.0], atol=1e-9)
    _, i0, i1, w = r.resample_grid(241, 120, 60)
    assert len(i0) == 121 and np.all(w == 0)


def test_is_rotation_takes_rotations_and_refuses_the_rest(rng):
    R = random_rotations(rng, (50,))
    assert r.is_rotation(R).all() and r.is_rotation(R).shape == (50,)
    # Q14 wire rounding (~1e-4 per entry) is still a rotation; a reflection, a scaled one, NaN are not
    assert r.is_rotation(np.round(R * 2**14) / 2**14).all()
    bad = np.stack([R[0] @ np.diag([1.0, 1.0, -1.0]), 1.1 * R[1], np.full((3, 3), np.nan)])
    assert not r.is_rotation(bad).any()
    # the tolerance is on RᵀR − I: stretching one axis by 2 % gives 0.0404 (taken), by 3 % 0.0609 (refused)
    assert r.is_rotation(R[2] @ np.diag([1.02, 1.0, 1.0])) and not r.is_rotation(R[2] @ np.diag([1.03, 1.0, 1.0]))
