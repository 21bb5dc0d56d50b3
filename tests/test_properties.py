"""Property-based tests (hypothesis) where inputs are a space: rotation conversions and the spatial layout
(issue #20; the codec's round trips and fuzzing live in test_protocol.py). ``derandomize=True``: every run
draws the same examples, so CI is reproducible."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from udp_edge.layout import classical_mds, layout_error_up_to_rigid, normalize_layout
from udp_edge.rotations import (axis_angle_to_matrix, euler_to_matrix, matrix_to_axis_angle, matrix_to_euler,
                                matrix_to_quaternion, matrix_to_rotation_6d, quaternion_to_matrix,
                                rotation_6d_to_matrix)
from udp_edge.synthesis import pairwise_distances

PROFILE = settings(max_examples=150, deadline=None, derandomize=True)
# allow_subnormal=False: onnxruntime / torch, loaded by earlier tests, set flush-to-zero for the process
# (-ffast-math), and hypothesis refuses subnormal draws then; no rotation or layout needs them.
floats = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)  # noqa: E731
finite = floats(-1e3, 1e3)
# axis-angle vectors of angle < pi - 1e-3 (the branch cut at pi is tested separately by test_rotations.py)
aa = arrays(np.float64, (4, 3), elements=floats(-1.0, 1.0)).map(
    lambda v: v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)
    * np.clip(np.linalg.norm(v, axis=-1, keepdims=True), 0, 1) * (np.pi - 1e-3))


@PROFILE
@given(aa)
def test_rotation_conversions_round_trip(v):
    R = axis_angle_to_matrix(v)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.all(np.linalg.det(R) > 0.999999)
    np.testing.assert_allclose(matrix_to_axis_angle(R), v, atol=1e-7)
    q = matrix_to_quaternion(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    # angle_between_rotations resolves ~2e-8 rad (arccos near 1): bounds sit above that floor
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-12)
    for order in ("ZYX", "XYZ", "YXZ"):  # also near gimbal lock (middle angle ±90°)
        np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(R, order), order), R, atol=1e-9)


@PROFILE
@given(arrays(np.float64, (2, 6), elements=finite).filter(lambda a: np.linalg.norm(a[:, :3], axis=-1).min() > 1e-3))
def test_6d_of_any_two_independent_vectors_is_a_rotation(d):
    a, b = d[:, :3], d[:, 3:]
    if np.linalg.norm(np.cross(a, b), axis=-1).min() < 1e-3 * np.linalg.norm(a, axis=-1).min() * max(1.0, np.abs(b).max()):
        return  # (nearly) parallel: no plane to orthonormalise in
    R = rotation_6d_to_matrix(d)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(R[..., :, 0], a / np.linalg.norm(a, axis=-1, keepdims=True), atol=1e-9)


points = arrays(np.float64, (6, 3), elements=floats(-1.0, 1.0))


def _spread(X):  # the layout is defined for sensors that span 3-D with a head and wrist off the root's axis
    c = X - X.mean(0)
    s = np.linalg.svd(c, compute_uv=False)
    return s[2] > 0.05 and np.linalg.norm(X[4] - X[5]) > 0.05 and np.linalg.norm(np.cross(X[4] - X[5], X[0] - X[5])) > 0.01


@PROFILE
@given(points.filter(_spread))
def test_mds_recovers_any_spread_layout_up_to_a_rigid_motion(X):
    D = pairwise_distances(X[None])
    Y = classical_mds(D)
    np.testing.assert_allclose(pairwise_distances(Y), D, atol=1e-7)
    assert layout_error_up_to_rigid(Y, X[None]).max() < 1e-6


@PROFILE
@given(points.filter(_spread), aa, floats(-2, 2), floats(-2, 2), floats(-2, 2))
def test_canonical_layout_is_invariant_to_rotation_and_translation(X, v, tx, ty, tz):
    """Moving and turning the body leaves the canonical layout unchanged: root at 0, head on +y, wrist in XY."""
    R = axis_angle_to_matrix(v[0])
    moved = X @ R.T + np.array([tx, ty, tz])
    a, ok_a = normalize_layout(X[None])
    b, ok_b = normalize_layout(moved[None])
    assert ok_a.all() and ok_b.all()
    np.testing.assert_allclose(a, b, atol=1e-9)
    np.testing.assert_allclose(a[0, 5], 0.0, atol=1e-12)
    assert abs(a[0, 4, 0]) < 1e-9 and abs(a[0, 4, 2]) < 1e-9 and a[0, 4, 1] > 0
    assert abs(a[0, 0, 2]) < 1e-9 and a[0, 0, 0] > 0
