"""Network inputs (numpy reference; the torch training code calls these same functions on its batches).

Layouts follow udp_reference_spec.md §2.2, §4 and §5.4, with β replaced by one body-scale value
(height ratio to the neutral SMPL body), which is what a user can calibrate:

* ``x_imu (…, 108)``: acc' in g (6 × 3, root-relative, in the root frame), ori' (6 × 9 row-major,
  R_rootᵀR_i for i < 5 and R_root for the root), UWB 6 × 6 row-major in metres.
* Rotation Estimator input ``(…, 145)``: x_imu | both layouts point-major (12 × 3) | scale.
* denoiser condition ``(…, 145)``: x_imu | refined layouts axis-major (3 × 12) | scale.

Motion vector ``(…, 147)``: 24 local 6D rotations (joint 0 global) | pelvis translation (x, z relative
to the segment origin, y absolute). Foot contacts are not diffused (spec §11.4).
"""
from __future__ import annotations

import numpy as np

from .placement import ROOT
from .rotations import matrix_to_rotation_6d, rotation_6d_to_matrix

G = 9.81
IMU_DIM = 108
COND_DIM = 145
RE_DIM = 145
MOTION_DIM = 147
ROT_DIMS = slice(0, 144)
TRANS_DIMS = slice(144, 147)


def imu_features(acc: np.ndarray, ori: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """``acc (…, 6, 3)`` m/s², ``ori (…, 6, 3, 3)``, ``dist (…, 6, 6)`` m (finite) -> ``(…, 108)``."""
    Rr = ori[..., ROOT, :, :]
    RrT = np.swapaxes(Rr, -1, -2)
    a = acc.copy()
    a[..., :ROOT, :] = acc[..., :ROOT, :] - acc[..., ROOT : ROOT + 1, :]
    a = np.einsum("...ij,...sj->...si", RrT, a) / G
    o = ori.copy()
    o[..., :ROOT, :, :] = RrT[..., None, :, :] @ ori[..., :ROOT, :, :]
    lead = acc.shape[:-2]
    return np.concatenate([a.reshape(lead + (18,)), o.reshape(lead + (54,)), dist.reshape(lead + (36,))], -1)


def estimator_input(x_imu: np.ndarray, X: np.ndarray, Xbar: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``(…, 108), (…, 6, 3) ×2, (…,) -> (…, 145)`` with both layouts point-major."""
    lead = x_imu.shape[:-1]
    pts = np.concatenate([X, Xbar], -2).reshape(lead + (36,))
    return np.concatenate([x_imu, pts, np.broadcast_to(scale, lead)[..., None]], -1)


def condition(x_imu: np.ndarray, P: np.ndarray, Pbar: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``(…, 108), (…, 6, 3) ×2, (…,) -> (…, 145)`` with the refined layouts axis-major (spec §4)."""
    lead = x_imu.shape[:-1]
    pts = np.swapaxes(np.concatenate([P, Pbar], -2), -1, -2).reshape(lead + (36,))
    return np.concatenate([x_imu, pts, np.broadcast_to(scale, lead)[..., None]], -1)


def motion_to_vector(local_rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """``(…, 24, 3, 3), (…, 3) -> (…, 147)``."""
    lead = local_rot.shape[:-3]
    return np.concatenate([matrix_to_rotation_6d(local_rot).reshape(lead + (144,)), trans], -1)


def vector_to_motion(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(…, 147) -> (local_rot (…, 24, 3, 3), trans (…, 3))``; Gram–Schmidt, never NaN."""
    lead = x.shape[:-1]
    return rotation_6d_to_matrix(x[..., ROT_DIMS].reshape(lead + (24, 6))), x[..., TRANS_DIMS]
