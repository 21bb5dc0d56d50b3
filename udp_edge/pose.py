"""Pose outputs of the Poser: one frame (:class:`Pose`) or a sequence (:class:`PoseSequence`)."""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from .placement import Placement
from .rotations import matrix_to_axis_angle, matrix_to_quaternion
from .skeleton import forward_kinematics


@dataclass
class Quality:
    """Quality flags of a pose: scalars on a :class:`Pose`, ``(T,)`` arrays (one per frame) on a
    :class:`PoseSequence` (``seq.quality.pairs_valid[i]`` is ``seq[i].quality.pairs_valid``)."""

    layout_valid: bool  # the frame's own distances gave a usable sensor layout
    layout_completed: bool  # some pair was missing and was filled in
    pairs_valid: int  # UWB pairs measured (0-15)
    tags_valid: int  # tags with an IMU reading (0-6)
    segment_start: bool  # first frame of a model segment (every 2 s)
    reprimed: bool  # the stream restarted here (a gap in the timestamps)
    uwb_residual_m: float  # mean |predicted - measured| tag distance, m (NaN without valid pairs)
    rejected_readings: int = 0  # readings no body can give (distance outside 0-3 m, |acc| > 100 g, non-rotation ori)
    recovered: bool = False  # the refined pose was far off its tags and was replaced (Poser's recover_deg)

    def at(self, i: int) -> "Quality":
        """Frame ``i`` of a sequence's flags."""
        # a field left at its scalar default (a sequence's flags built without it) holds for every frame
        return Quality(**{f.name: _frame(getattr(self, f.name), i) for f in fields(self)})

    def take(self, idx) -> "Quality":
        return Quality(**{f.name: v if np.ndim(v := getattr(self, f.name)) == 0 else np.asarray(v)[idx]
                          for f in fields(self)})

    @classmethod
    def stack(cls, items: list["Quality"]) -> "Quality":
        """Per-frame flags (scalars or arrays) -> one :class:`Quality` of arrays."""
        # each item's length is its first flag's; a flag left at its scalar default holds for all its frames
        n = [np.size(q.layout_valid) for q in items]
        return cls(**{f.name: np.concatenate([np.broadcast_to(np.atleast_1d(getattr(q, f.name)), (k,))
                                              for q, k in zip(items, n)]) for f in fields(cls)})


def _frame(v, i: int):
    """Frame ``i`` of a per-frame flag array, as a Python scalar (a scalar flag as it is)."""
    return v if np.ndim(v) == 0 else np.asarray(v)[i].item()


def _xyzw(R: np.ndarray) -> np.ndarray:
    q = matrix_to_quaternion(R)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


class _AxisAngle:
    """``axis_angle`` computed from ``local_rot`` on first use: most consumers (VMC, BVH, FK) never read it,
    and the conversion is a tenth of a streamed frame's numpy time. World rotations and quaternions are
    computed when read, never stored.

    All in the SDK world frame (right-handed, y up, metres; :mod:`udp_edge.frames`)."""

    @property
    def global_rot(self) -> np.ndarray:
        """World rotation of every joint's frame: ``(24, 3, 3)`` (``(T, 24, 3, 3)`` for a sequence);
        ``global_rot[..., j] @ v`` turns a vector in joint j's frame into the world frame."""
        return forward_kinematics(self.local_rot)[0]

    @property
    def quat_xyzw(self) -> np.ndarray:
        """``local_rot`` as unit quaternions ``(24, 4)`` (``(T, 24, 4)``), scalar last (x, y, z, w) as Unity,
        three.js and scipy write them; w >= 0."""
        return _xyzw(self.local_rot)

    @property
    def global_quat_xyzw(self) -> np.ndarray:
        """``global_rot`` as unit quaternions ``(24, 4)`` (``(T, 24, 4)``), x, y, z, w; w >= 0."""
        return _xyzw(self.global_rot)

    @property
    def axis_angle(self) -> np.ndarray:
        """``(72,)`` for a :class:`Pose`, ``(T, 72)`` for a :class:`PoseSequence`."""
        if self._axis_angle is None:
            rot = self.local_rot
            self._axis_angle = matrix_to_axis_angle(rot).reshape(rot.shape[:-3] + (72,))
        return self._axis_angle


@dataclass
class Pose(_AxisAngle):
    local_rot: np.ndarray  # (24, 3, 3)
    translation: np.ndarray  # (3,) pelvis position
    joints: np.ndarray  # (24, 3) global
    sensors: np.ndarray  # (6, 3) predicted sensor positions
    timestamp: float
    compute_ms: float
    frame: int
    quality: Quality
    _axis_angle: np.ndarray | None = field(default=None, repr=False)


@dataclass
class PoseSequence(_AxisAngle):
    local_rot: np.ndarray  # (T, 24, 3, 3)
    translation: np.ndarray  # (T, 3)
    joints: np.ndarray  # (T, 24, 3)
    sensors: np.ndarray  # (T, 6, 3)
    timestamp: np.ndarray  # (T,)
    compute_ms: np.ndarray  # (T,)
    quality: Quality | None = None  # (T,) arrays; None for poses not from the Poser (e.g. a motion file)
    fps: float = 60.0
    _axis_angle: np.ndarray | None = field(default=None, repr=False)
    frame: np.ndarray | None = None  # (T,) stream frame numbers (None: 0..T-1)

    def __len__(self) -> int:
        return self.local_rot.shape[0]

    def _frames(self) -> np.ndarray:
        return np.arange(len(self)) if self.frame is None else self.frame

    def __getitem__(self, i: int) -> Pose:
        q = None if self.quality is None else self.quality.at(i)
        return Pose(self.local_rot[i], self.translation[i], self.joints[i], self.sensors[i], float(self.timestamp[i]),
                    float(self.compute_ms[i]), int(self._frames()[i]), q,
                    None if self._axis_angle is None else self._axis_angle[i])

    @classmethod
    def from_poses(cls, poses: list[Pose], fps: float = 60.0) -> "PoseSequence":
        st = lambda k: np.stack([getattr(p, k) for p in poses])  # noqa: E731
        q = None if any(p.quality is None for p in poses) else Quality.stack([p.quality for p in poses])
        return cls(st("local_rot"), st("translation"), st("joints"), st("sensors"), st("timestamp"), st("compute_ms"), q, fps,
                   frame=np.array([p.frame for p in poses], int))

    def to_motion(self, name: str = "udp_edge"):
        """The poses as a :class:`udp_edge.motion.Motion` (for ``save_motion``, ``write_bvh``, ``render``)."""
        from .motion import Motion

        return Motion(self.local_rot, self.translation, self.fps, name)

    def take(self, idx) -> "PoseSequence":
        """Rows ``idx`` (an index array or slice) as a new sequence."""
        return PoseSequence(self.local_rot[idx], self.translation[idx], self.joints[idx], self.sensors[idx],
                            self.timestamp[idx], self.compute_ms[idx], None if self.quality is None else self.quality.take(idx),
                            self.fps, None if self._axis_angle is None else self._axis_angle[idx], self._frames()[idx])

    @classmethod
    def concat(cls, parts: list["PoseSequence"], fps: float = 60.0) -> "PoseSequence":
        cat = lambda k: np.concatenate([getattr(p, k) for p in parts])  # noqa: E731
        q = None if any(p.quality is None for p in parts) else Quality.stack([p.quality for p in parts])
        return cls(cat("local_rot"), cat("translation"), cat("joints"), cat("sensors"), cat("timestamp"), cat("compute_ms"),
                   q, fps, frame=np.concatenate([p._frames() for p in parts]))


def pose_sequence(local_rot: np.ndarray, trans: np.ndarray, offsets: np.ndarray, placement: Placement,
                  timestamp: np.ndarray | None = None, compute_ms: np.ndarray | None = None,
                  quality: Quality | None = None, fps: float = 60.0) -> PoseSequence:
    """FK and sensor points for ``local_rot (T, 24, 3, 3)``, ``trans (T, 3)`` -> :class:`PoseSequence`."""
    T = len(local_rot)
    g, joints = forward_kinematics(local_rot, trans, offsets)
    return PoseSequence(local_rot, trans, joints, placement.sensor_positions(g, joints),
                        np.zeros(T) if timestamp is None else timestamp, np.zeros(T) if compute_ms is None else compute_ms,
                        quality, fps)
