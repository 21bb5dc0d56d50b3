"""World frames: the SDK's, the z-up frames IMU fusion reports, and converters between them.

**SDK world** (tag readings in, poses out; ``docs/frames.png``): right-handed, **y up**, metres. Gravity
is −y. The horizontal axes follow the tags' heading reference; the body model's own frame has +z forward
and +x the body's left, and calibration (``udp-edge calibrate``) turns the heading so the body faces +z at
its T-pose. The same frame holds for ``SensorFrame.acc`` (free acceleration, world), ``SensorFrame.ori``
(tag → world), ``Pose.joints`` / ``translation`` / ``global_rot``, JSONL and BVH. VMC and VRChat get Unity's
left-handed y-up frame (x mirrored, :func:`udp_edge.outputs.to_unity`); AMASS npz is z-up as AMASS stores it.

IMU fusion chips and libraries report z-up frames instead:

* **ENU**: x east, y north, z up (Android, ROS REP-103, BNO08x rotation vectors, most Madgwick/Mahony
  code). SDK = (east, up, −north).
* **NED**: x north, y east, z down (aerospace, PX4/MAVLink, some Xsens and VectorNav settings).
  SDK = (east, −down, −north).

``C = to_sdk_matrix(frame)`` gives ``v_sdk = C @ v``; a tag orientation (tag → world) changes its world
side only, ``R_sdk = C @ R`` (the tag's own axes are the mounting, which calibration measures). For
``udp-edge stream``, ``--tag-frame enu|ned`` applies this to every reading.
"""
from __future__ import annotations

import numpy as np

from .rotations import matrix_to_quaternion, quaternion_to_matrix

# v_sdk = M @ v_frame. Both are rotations (det +1): every frame here is right-handed.
_TO_SDK = {
    "sdk": np.eye(3),
    "enu": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),  # (e, n, u) -> (e, u, -n)
    "ned": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]),  # (n, e, d) -> (e, -d, -n)
}
FRAMES = tuple(_TO_SDK)


def to_sdk_matrix(frame: str) -> np.ndarray:
    """``(3, 3)`` rotation taking vectors in ``frame`` (``sdk``, ``enu`` or ``ned``) to the SDK world frame."""
    try:
        return _TO_SDK[frame.lower()].copy()
    except (KeyError, AttributeError):
        raise ValueError(f"world frame {frame!r}: expected one of {', '.join(FRAMES)}") from None


def vectors_to_sdk(v: np.ndarray, frame: str) -> np.ndarray:
    """Positions, accelerations, velocities ``(..., 3)`` in ``frame`` -> SDK world frame."""
    return np.asarray(v, dtype=np.float64) @ to_sdk_matrix(frame).T


def vectors_from_sdk(v: np.ndarray, frame: str) -> np.ndarray:
    """``(..., 3)`` in the SDK world frame -> ``frame``."""
    return np.asarray(v, dtype=np.float64) @ to_sdk_matrix(frame)


def rotations_to_sdk(R: np.ndarray, frame: str) -> np.ndarray:
    """Orientations (body → world) ``(..., 3, 3)`` whose world is ``frame`` -> world = SDK frame: ``C @ R``."""
    return to_sdk_matrix(frame) @ np.asarray(R, dtype=np.float64)


def rotations_from_sdk(R: np.ndarray, frame: str) -> np.ndarray:
    """Orientations (body → SDK world) ``(..., 3, 3)`` -> body → ``frame``: ``Cᵀ @ R``."""
    return to_sdk_matrix(frame).T @ np.asarray(R, dtype=np.float64)


def quaternions_to_sdk(q_wxyz: np.ndarray, frame: str) -> np.ndarray:
    """As :func:`rotations_to_sdk` for unit quaternions ``(..., 4)`` (w, x, y, z) as fusion chips give them."""
    return matrix_to_quaternion(rotations_to_sdk(quaternion_to_matrix(q_wxyz), frame))


def quaternions_from_sdk(q_wxyz: np.ndarray, frame: str) -> np.ndarray:
    return matrix_to_quaternion(rotations_from_sdk(quaternion_to_matrix(q_wxyz), frame))


__all__ = ["FRAMES", "to_sdk_matrix", "vectors_to_sdk", "vectors_from_sdk", "rotations_to_sdk", "rotations_from_sdk",
           "quaternions_to_sdk", "quaternions_from_sdk"]
