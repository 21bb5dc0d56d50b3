"""Where the six tags sit on the body.

Sensor order (udp_reference_spec.md §1): ``lw, rw, lk, rk, head, root``. Each sensor is rigidly attached to
one SMPL joint: its orientation is that joint's global rotation (the *elbow* for the forearm tags) and its
position is the joint position plus a fixed offset expressed in the joint's frame.

The reference code takes positions from SMPL mesh vertices ``[1961, 5424, 1176, 4662, 411, 3021]``; without a
mesh we use offsets, which is also how users describe their own mounting. The defaults follow the
suggestion in ``smpl_skeleton_and_formats.md`` §1.3 (no public numeric offsets exist):

* forearm tags: 80 % of the way from elbow to wrist, 3 cm above the bone (watch position);
* shank tags: 30 % down the shank from the knee, 6 cm in front (below the kneecap);
* head tag: 10 cm above the head joint (top of the head);
* pelvis tag: 10 cm behind the pelvis joint (lower back / belt).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .skeleton import REST_OFFSETS, forward_kinematics

SENSOR_NAMES: tuple[str, ...] = ("lw", "rw", "lk", "rk", "head", "root")
SENSOR_JOINTS: tuple[int, ...] = (18, 19, 4, 5, 15, 0)
NUM_SENSORS = 6
HEAD, ROOT = 4, 5
# Sensor mirror map for left/right augmentation.
MIRROR_SENSORS = np.array([1, 0, 3, 2, 4, 5])
# The 15 unordered pairs in triu_indices(6, 6, 1) order (spec §1).
PAIRS = np.stack(np.triu_indices(NUM_SENSORS, 1), -1)


def _default_offsets() -> np.ndarray:
    wrist_l, wrist_r = REST_OFFSETS[20], REST_OFFSETS[21]
    ankle_l, ankle_r = REST_OFFSETS[7], REST_OFFSETS[8]
    return np.array(
        [
            0.8 * wrist_l + [0.0, 0.03, 0.0],
            0.8 * wrist_r + [0.0, 0.03, 0.0],
            0.3 * ankle_l + [0.0, 0.0, 0.06],
            0.3 * ankle_r + [0.0, 0.0, 0.06],
            [0.0, 0.10, 0.0],
            [0.0, 0.0, -0.10],
        ]
    )


@dataclass(frozen=True)
class Placement:
    """Sensor mounting: ``joints (6,)`` SMPL joint per sensor and ``offsets (6, 3)`` in that joint's frame (m)."""

    joints: tuple[int, ...] = SENSOR_JOINTS
    offsets: np.ndarray = field(default_factory=_default_offsets)
    names: tuple[str, ...] = SENSOR_NAMES

    def __post_init__(self):
        off = np.asarray(self.offsets, dtype=np.float64)
        if off.shape != (NUM_SENSORS, 3):
            raise ValueError(f"placement offsets: expected shape (6, 3), got {off.shape}")
        if len(self.joints) != NUM_SENSORS or not all(0 <= int(j) < 24 for j in self.joints):
            raise ValueError(f"placement joints: expected 6 SMPL joint indices in 0..23, got {self.joints}")
        if not np.all(np.isfinite(off)) or np.abs(off).max() > 0.5:
            raise ValueError("placement offsets: must be finite and within 0.5 m of their joint")
        object.__setattr__(self, "offsets", off)
        object.__setattr__(self, "joints", tuple(int(j) for j in self.joints))

    def sensor_positions(self, global_rot: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """``(..., 24, 3, 3), (..., 24, 3) -> (..., 6, 3)`` world sensor positions."""
        idx = list(self.joints)
        return joints[..., idx, :] + np.einsum("...sij,sj->...si", global_rot[..., idx, :, :], self.offsets)

    def sensor_orientations(self, global_rot: np.ndarray) -> np.ndarray:
        """``(..., 24, 3, 3) -> (..., 6, 3, 3)``."""
        return global_rot[..., list(self.joints), :, :]

    def rest_positions(self, offsets: np.ndarray = REST_OFFSETS) -> np.ndarray:
        """``(6, 3)`` sensor positions in the rest pose."""
        g, p = forward_kinematics(np.broadcast_to(np.eye(3), (24, 3, 3)), None, offsets)
        return self.sensor_positions(g, p)

    def to_dict(self) -> dict:
        return {
            "sensors": [
                {"name": n, "joint": j, "offset_m": [round(float(v), 6) for v in o]}
                for n, j, o in zip(self.names, self.joints, self.offsets)
            ]
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "placement") -> "Placement":
        try:
            sensors = d["sensors"]
            by_name = {s["name"]: s for s in sensors}
        except (KeyError, TypeError) as e:
            raise ValueError(f"{source}: expected {{'sensors': [{{'name', 'joint', 'offset_m'}}, ...]}}") from e
        missing = [n for n in SENSOR_NAMES if n not in by_name]
        if missing:
            raise ValueError(f"{source}: missing sensors {missing}; expected all of {list(SENSOR_NAMES)}")
        try:
            joints = tuple(int(by_name[n]["joint"]) for n in SENSOR_NAMES)
            offsets = np.array([by_name[n]["offset_m"] for n in SENSOR_NAMES], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{source}: each sensor needs 'joint' (int) and 'offset_m' ([x, y, z]): {e}") from e
        return cls(joints, offsets)

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path) -> "Placement":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from e
        return cls.from_dict(d, source=str(path))


DEFAULT_PLACEMENT = Placement()
