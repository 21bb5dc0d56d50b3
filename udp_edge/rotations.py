"""Rotation conversions, batched over leading axes (numpy reference implementation).

Conventions
-----------
* Rotation matrices act on column vectors: ``v_world = R @ v_local``.
* Quaternions are ``(w, x, y, z)``, unit norm; ``q`` and ``-q`` are the same rotation.
* Axis-angle is a rotation vector ``theta * axis`` (radians).
* 6D is the first two matrix columns stored column by column,
  ``[R00, R10, R20, R01, R11, R21]`` (udp_reference_spec.md §0). Back to a matrix by Gram–Schmidt.

Every function accepts any number of leading axes: ``(..., 3, 3)``, ``(..., 4)``, ``(..., 3)``, ``(..., 6)``.
The torch mirror in ``export/torch_rotations.py`` must agree with these (tested).
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-8


def _normalize(v: np.ndarray, axis: int = -1, eps: float = _EPS) -> np.ndarray:
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, eps)


# [v]x = v @ _SKEW reshaped: one product instead of stacking nine arrays (the MAP refinement's Jacobian
# builds ~150 of these per frame); exact, as every entry is one component times ±1. Row k: the row-major
# 3 × 3 pattern of component k in [[0, −z, y], [z, 0, −x], [−y, x, 0]].
_SKEW = np.array([[0, 0, 0, 0, 0, -1, 0, 1, 0],
                  [0, 0, 1, 0, 0, 0, -1, 0, 0],
                  [0, -1, 0, 1, 0, 0, 0, 0, 0]], float)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]x`` of ``(..., 3)`` vectors -> ``(..., 3, 3)``."""
    v = np.asarray(v, dtype=np.float64)
    return (v @ _SKEW).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues: ``(..., 3)`` rotation vectors -> ``(..., 3, 3)`` matrices (exact at angle 0)."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1)[..., None, None]
    k = skew(aa)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    # Taylor terms keep the small-angle branch accurate without dividing by ~0.
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a * k + b * (k @ k)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 4)`` unit quaternions (w, x, y, z) with w >= 0.

    Uses the largest-diagonal branch (Shepperd) so 180° rotations stay exact.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack(
        [
            np.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )  # (..., 4 branches, 4)
    diag = np.stack([tr, m00, m11, m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = _normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions (w, x, y, z; normalised here) -> ``(..., 3, 3)``."""
    q = _normalize(np.asarray(q, dtype=np.float64))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` -> ``(..., 3)`` rotation vectors with angle in [0, pi]."""
    q = _normalize(np.asarray(q, dtype=np.float64))
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    # For tiny s, angle/s -> 2/w; the limit avoids 0/0.
    scale = np.where(s < 1e-8, 2.0 / np.maximum(q[..., :1], 1e-8), angle / np.maximum(s, 1e-12))
    return q[..., 1:] * scale


def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """``(..., 3)`` -> ``(..., 4)`` (w, x, y, z)."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * theta
    k = np.where(theta < 1e-8, 0.5 - theta**2 / 48.0, np.sin(half) / np.maximum(theta, 1e-12))
    return np.concatenate([np.cos(half), aa * k], -1)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 3)``; robust at 0 and 180 degrees (via quaternions)."""
    return quaternion_to_axis_angle(matrix_to_quaternion(R))


def matrix_to_rotation_6d(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 6)`` = first two columns, column-major."""
    R = np.asarray(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], -1)


def rotation_6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """Gram–Schmidt ``(..., 6)`` -> ``(..., 3, 3)``; never NaN.

    Degenerate input (zero or parallel columns) yields an orthonormal matrix built from whatever
    direction is left, and the identity for all-zero input, instead of the reference's NaN → 0.
    """
    d6 = np.asarray(d6, dtype=np.float64)
    a, b = d6[..., 0:3], d6[..., 3:6]
    na = np.sqrt(np.sum(a * a, -1, keepdims=True))
    if np.all(na > _EPS):  # the usual case: no fallback axes needed (and no constants to broadcast)
        c0 = a / na
    else:
        c0 = np.where(na > _EPS, a / np.maximum(na, _EPS), np.array([1.0, 0.0, 0.0]))
    b = b - np.sum(c0 * b, -1, keepdims=True) * c0
    nb = np.sqrt(np.sum(b * b, -1, keepdims=True))
    if np.all(nb > _EPS):
        c1 = b / nb
    else:
        # Fallback second axis: whichever of y/x is least parallel to c0.
        alt = np.where(np.abs(c0[..., 1:2]) < 0.9, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
        alt = alt - np.sum(c0 * alt, -1, keepdims=True) * c0
        c1 = np.where(nb > _EPS, b / np.maximum(nb, _EPS), _normalize(alt))
    return np.stack([c0, c1, cross(c0, c1)], -1)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(..., 3) × (..., 3) -> (..., 3)``, written out: ``np.cross`` costs more than the arithmetic for the small
    batches of a streamed frame (and cyclic fancy indexing copies more than these slices)."""
    x0, y0, z0 = a[..., 0], a[..., 1], a[..., 2]
    x1, y1, z1 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([y0 * z1 - z0 * y1, z0 * x1 - x0 * z1, x0 * y1 - y0 * x1], -1)


MAX_ORTHO_ERR = 0.05  # max |RᵀR − I| entry of a matrix taken as a rotation (the wire's Q14 rounding: ~1e-4)


def is_rotation(R: np.ndarray, tol: float = MAX_ORTHO_ERR) -> np.ndarray:
    """Whether each ``(..., 3, 3)`` matrix is a rotation: every entry of ``RᵀR − I`` under ``tol`` and
    ``det R > 0`` -> ``(...)`` bool (False where NaN)."""
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max((-1, -2))
    with np.errstate(invalid="ignore"):  # NaN matrices: no rotation, and no warning for it
        return (ortho < tol) & (np.linalg.det(R) > 0)


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (polar decomposition via SVD) of ``(..., 3, 3)`` matrices."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation taking direction ``a`` to ``b``: ``(..., 3), (..., 3) -> (..., 3, 3)``.

    Antiparallel input turns by 180° about an axis perpendicular to ``a``.
    """
    a = _normalize(np.asarray(a, dtype=np.float64))
    b = _normalize(np.asarray(b, dtype=np.float64))
    a, b = np.broadcast_arrays(a, b)
    v = cross(a, b)
    c = np.sum(a * b, -1)
    s = np.linalg.norm(v, axis=-1)
    # For the antiparallel case use any axis perpendicular to a.
    perp = cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
    axis = np.where((s < 1e-8)[..., None], _normalize(perp), v / np.maximum(s, 1e-12)[..., None])
    angle = np.arctan2(s, c)
    return axis_angle_to_matrix(axis * angle[..., None])


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rotation R minimising ``sum_k w_k |R src_k - dst_k|^2``: ``(..., K, 3) x2 -> (..., 3, 3)``.

    Points are used as given (no centring): pass direction vectors or centred points.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(src.shape[:-1]) if weights is None else np.broadcast_to(weights, src.shape[:-1])
    H = np.einsum("...k,...ki,...kj->...ij", w, dst, src)
    return project_to_rotation(H)


def angle_between_rotations(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) between ``(..., 3, 3)`` rotations."""
    rel = np.swapaxes(R1, -1, -2) @ R2
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (radians) ``(..., 3)`` in ``order`` (e.g. ``"ZXY"``) -> ``(..., 3, 3)``.

    ``R = R_order[0](a0) @ R_order[1](a1) @ R_order[2](a2)``: the BVH convention, where the channel
    listed first is the outermost rotation.
    """
    angles = np.asarray(angles, dtype=np.float64)
    R = None
    for i, ax in enumerate(order.upper()):
        a = angles[..., i]
        c, s = np.cos(a), np.sin(a)
        o, z = np.ones_like(a), np.zeros_like(a)
        if ax == "X":
            m = np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)
        elif ax == "Y":
            m = np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)
        elif ax == "Z":
            m = np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)
        else:
            raise ValueError(f"euler order {order!r}: axis {ax!r} is not one of X, Y, Z")
        R = m if R is None else R @ m
    return R


def matrix_to_euler(R: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` for orders with three distinct axes -> ``(..., 3)`` radians."""
    order = order.upper()
    idx = {"X": 0, "Y": 1, "Z": 2}
    i, j, k = (idx[a] for a in order)
    if len({i, j, k}) != 3:
        raise ValueError(f"euler order {order!r} must use three distinct axes")
    # Sign of the permutation decides the signs in the closed form.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    R = np.asarray(R, dtype=np.float64)
    sy = np.clip(sign * R[..., i, k], -1.0, 1.0)
    a1 = np.arcsin(sy)
    a0 = np.arctan2(-sign * R[..., j, k], R[..., k, k])
    a2 = np.arctan2(-sign * R[..., i, j], R[..., i, i])
    # Gimbal lock: fold everything into a0.
    lock = np.abs(sy) > 1 - 1e-9
    a0 = np.where(lock, np.arctan2(sign * R[..., k, j], R[..., j, j]), a0)
    a2 = np.where(lock, 0.0, a2)
    return np.stack([a0, a1, a2], -1)


def slerp_quaternion(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation of ``(..., 4)`` quaternions with weights ``t`` broadcast to ``(...)``."""
    q0 = _normalize(q0)
    q1 = _normalize(q1)
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    t = np.asarray(t, dtype=np.float64)[..., None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    lin = dot > 0.9995
    w0 = np.where(lin, 1 - t, np.sin((1 - t) * theta) / np.maximum(sin, 1e-12))
    w1 = np.where(lin, t, np.sin(t * theta) / np.maximum(sin, 1e-12))
    return _normalize(w0 * q0 + w1 * q1)


def resample_rotations(R: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """Slerp-resample ``(T, ..., 3, 3)`` along axis 0 from ``src_fps`` to ``dst_fps``."""
    T = R.shape[0]
    t_new, i0, i1, w = resample_grid(T, src_fps, dst_fps)
    q = matrix_to_quaternion(R)
    # Make consecutive quaternions hemisphere-consistent before interpolating.
    qi = slerp_quaternion(q[i0], q[i1], np.broadcast_to(w.reshape((-1,) + (1,) * (q.ndim - 2)), q[i0].shape[:-1]))
    return quaternion_to_matrix(qi)


def resample_grid(T: int, src_fps: float, dst_fps: float):
    """Sample times of a ``dst_fps`` grid over a ``T``-frame ``src_fps`` clip.

    Returns ``(t_new (N,), i0 (N,), i1 (N,), w (N,))`` with ``x_new = (1-w) x[i0] + w x[i1]``;
    ``N = floor((T-1) * dst/src) + 1`` so the grid never extrapolates past the last frame.
    """
    if T < 1:
        raise ValueError("cannot resample an empty clip")
    n = int(np.floor((T - 1) * dst_fps / src_fps + 1e-9)) + 1
    pos = np.arange(n) * (src_fps / dst_fps)
    i0 = np.minimum(np.floor(pos + 1e-9).astype(int), T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    w = np.clip(pos - i0, 0.0, 1.0)
    return pos / src_fps, i0, i1, w


def geodesic_median(R: np.ndarray, iters: int = 50, tol_rad: float = 1e-9) -> np.ndarray:
    """The rotation minimising the summed geodesic angle to ``R (N, ..., 3, 3)`` (Weiszfeld iterations in the
    tangent space, from the chordal mean) -> ``(..., 3, 3)``; robust to a minority of outliers, unlike a mean."""
    M = project_to_rotation(R.mean(0))
    for _ in range(iters):
        v = matrix_to_axis_angle(np.swapaxes(M, -1, -2)[None] @ R)  # (N, ..., 3)
        w = 1.0 / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-6)
        step = (w * v).sum(0) / w.sum(0)
        M = M @ axis_angle_to_matrix(step)
        if np.max(np.linalg.norm(step, axis=-1)) < tol_rad:
            break
    return M
