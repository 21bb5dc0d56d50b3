"""Headset anchoring for VR apps: the HMD's world pose pins the body's translation and gives the head's
orientation.

A VR headset tracks its own pose in the room to millimetres with no drift; the tags cannot (the model's
translation drifts, ~0.6 m per 2 m walked on the validation split). With the HMD pose per frame
(``SensorFrame(head_pose=(pos (3,), rot (3, 3)))``, in the SDK world frame, the head joint's position and
the head segment's orientation: apps convert their headset pose, e.g. with the eye-to-head-joint offset):

* the head tag's orientation is replaced by the HMD's (a tracked orientation beats an IMU's);
* each pose is shifted so its head joint sits at the HMD's position (the whole body moves with it: its
  shape relative to the pelvis is the model's), which removes the model's translation drift.

When the headset is lost (``head_pose=None`` or NaN), the head tag is used again and the last offset is
kept, so the body does not jump and drifts from there as it would without a headset; when it returns, the
body glides back onto it (:class:`HeadsetAnchor` ``regain_s``) and is pinned again.
"""
from __future__ import annotations

import math

import numpy as np

from .rotations import is_rotation

HEAD_JOINT = 15


class HeadsetAnchor:
    """One stream's anchoring state: the offset from the model's head joint to the headset's.

    ``tau_s = 0`` (default) pins the head joint to the headset exactly each frame, as VR avatars are (a
    headset's jitter is ~1 mm); ``tau_s > 0`` low-passes the offset for a noisier head tracker, at the cost
    of lagging the model's own speed errors (0.25 s lags a walking start by ~0.2 m). After the headset was
    lost, the body glides back to it at ``regain_m_s`` (faster than the model's speed errors, slow enough not
    to look like a jump) instead of jumping, then is pinned again.
    """

    def __init__(self, tau_s: float = 0.0, fps: float = 60.0, regain_m_s: float = 1.0):
        if not (tau_s >= 0 and regain_m_s > 0):
            raise ValueError(f"tau_s, regain_m_s: expected >= 0 s and > 0 m/s, got {tau_s}, {regain_m_s}")
        self.alpha = 1.0 if tau_s == 0 else 1.0 - math.exp(-1.0 / (tau_s * fps))
        self.regain_step = regain_m_s / fps
        self.offset: np.ndarray | None = None  # (3,) m
        self.anchored_frames = 0
        self.lost_frames = 0  # frames without a usable headset pose since the offset was set
        self._regaining = False

    def update(self, head_joint: np.ndarray, hmd_pos: np.ndarray | None) -> np.ndarray:
        """The offset to add to this frame's pose, given its head joint ``(3,)`` and the HMD position (or None)."""
        if hmd_pos is not None and np.all(np.isfinite(hmd_pos)):
            target = np.asarray(hmd_pos, float) - head_joint
            if self.offset is None:
                self.offset = target
            else:
                if self.lost_frames:
                    self._regaining = True
                step = self.alpha * (target - self.offset)
                if self._regaining:
                    n = float(np.linalg.norm(step))
                    if n <= self.regain_step:
                        self._regaining = False  # back on the headset: pinned again from here
                    else:
                        step = step * (self.regain_step / n)
                self.offset = self.offset + step
            self.anchored_frames += 1
            self.lost_frames = 0
        elif self.offset is not None:
            self.lost_frames += 1
        return np.zeros(3) if self.offset is None else self.offset

    def shift(self, pose, hmd_pos: np.ndarray | None):
        """``pose`` moved by this frame's offset (translation, joints and sensors together)."""
        off = self.update(pose.joints[HEAD_JOINT], hmd_pos)
        pose.translation = pose.translation + off
        pose.joints = pose.joints + off
        pose.sensors = pose.sensors + off
        return pose

    def shift_sequence(self, seq, hmd_pos: np.ndarray):
        """The same frame by frame over a :class:`~udp_edge.pose.PoseSequence` and ``hmd_pos (T, 3)`` (NaN rows:
        headset lost); modifies and returns ``seq``."""
        offs = np.stack([self.update(seq.joints[i, HEAD_JOINT], hmd_pos[i]).copy() for i in range(len(seq.joints))])
        seq.translation = seq.translation + offs
        seq.joints = seq.joints + offs[:, None]
        seq.sensors = seq.sensors + offs[:, None]
        return seq


def check_head_pose(head_pose, where: str = "SensorFrame.head_pose"):
    """``(pos (3,), rot (3, 3))`` as float arrays, or None; NaN anywhere means lost (None)."""
    if head_pose is None:
        return None
    try:
        pos, rot = head_pose
        pos, rot = np.asarray(pos, float), np.asarray(rot, float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: expected (position (3,), rotation (3, 3)), got {type(head_pose).__name__} ({e})") from None
    if pos.shape != (3,) or rot.shape != (3, 3):
        raise ValueError(f"{where}: expected (position (3,), rotation (3, 3)), got shapes {pos.shape}, {rot.shape}")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(rot))):
        return None
    if not is_rotation(rot):
        raise ValueError(f"{where}: the rotation is not a rotation matrix")
    return pos, rot


__all__ = ["HeadsetAnchor", "check_head_pose", "HEAD_JOINT"]
