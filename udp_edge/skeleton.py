"""SMPL-24 kinematic tree, neutral rest joints and batched forward kinematics.

Sources (see ``../shared/reference/smpl_skeleton_and_formats.md`` §1):

* joint names: smplx's list as copied in ``Jeff-sjtu/HybrIK:hybrik/models/layers/smplx/joint_names.py``
  (22/23 named as in ``edoardocompagnucci/HSyn9DHPE:src/utils/skeleton.py``);
* parents: ``SMPL_SKELETON`` of ``edoardocompagnucci/HSyn9DHPE:src/utils/skeleton.py``, matching the nesting of
  ``ZhengyiLuo/PHC:phc/data/assets/mjcf/smpl_humanoid.xml``;
* rest offsets: body ``pos`` attributes of ``ZhengyiLuo/PHC:phc/data/assets/mjcf/smpl_humanoid.xml`` (SMPL neutral,
  betas = 0, 4 dp), absolute positions cross-checked (within
  0.16 mm) against ``luebbertevan/kikitora-internship:src/utils/reference/create_apose_rotations.py`` (SMPL+H
  neutral ``J_regressor · v_template``).

Frame: y up, +x the subject's left, +z forward; metres.

FK convention (udp_reference_spec.md §2.1): ``root_pos`` is the *pelvis joint position*, so the identity
pose with ``root_pos = REST_JOINTS[0]`` reproduces ``REST_JOINTS``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hand", "right_hand",
)
NUM_JOINTS = 24
BODY_SCALE_RANGE = (0.5, 1.5)  # body-scale factors (height ratio to the neutral body) a Poser takes, exclusive
PARENTS = np.array([-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21])

# Local offsets from the parent joint (PHC smpl_humanoid.xml, 4 dp); row 0 is the absolute pelvis
# (4 dp as in the table; the 6-dp value is (-0.001795, -0.223333, 0.028219)).
REST_OFFSETS = np.array(
    [
        [-0.0018, -0.2233, 0.0282],
        [0.0695, -0.0914, -0.0068],
        [-0.0677, -0.0905, -0.0043],
        [-0.0025, 0.1090, -0.0267],
        [0.0343, -0.3752, -0.0045],
        [-0.0383, -0.3826, -0.0089],
        [0.0055, 0.1352, 0.0011],
        [-0.0136, -0.3980, -0.0437],
        [0.0158, -0.3984, -0.0423],
        [0.0015, 0.0529, 0.0254],
        [0.0264, -0.0558, 0.1193],
        [-0.0254, -0.0481, 0.1233],
        [-0.0028, 0.2139, -0.0429],
        [0.0788, 0.1217, -0.0341],
        [-0.0818, 0.1188, -0.0386],
        [0.0052, 0.0650, 0.0513],
        [0.0910, 0.0305, -0.0089],
        [-0.0960, 0.0326, -0.0091],
        [0.2596, -0.0128, -0.0275],
        [-0.2537, -0.0133, -0.0214],
        [0.2492, 0.0090, -0.0012],
        [-0.2553, 0.0078, -0.0056],
        [0.0840, -0.0082, -0.0149],
        [-0.0846, -0.0061, -0.0103],
    ]
)


def _accumulate(offsets: np.ndarray) -> np.ndarray:
    out = np.array(offsets, dtype=np.float64, copy=True)
    for j in range(1, NUM_JOINTS):
        out[..., j, :] = out[..., PARENTS[j], :] + offsets[..., j, :]
    return out


REST_JOINTS = _accumulate(REST_OFFSETS)
"""(24, 3) absolute rest (T-pose) joint positions of the neutral SMPL body, metres."""

# Joint sets used by the reference evaluation (udp_reference_spec.md Appendix A).
IGNORED_JOINTS = (0, 7, 8, 10, 11, 20, 21, 22, 23)
SIP_JOINTS = (1, 2, 16, 17)
CONTACT_JOINTS = (7, 10, 8, 11)
# Mirror map for left/right augmentation.
MIRROR_JOINTS = np.array([0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20, 23, 22])

# Bones (child joint index) grouped for per-bone scaling.
_LEG_CHAIN = (1, 4, 7)  # pelvis->hip, hip->knee, knee->ankle


def rest_height(offsets: np.ndarray = REST_OFFSETS) -> float:
    """Head-joint to lowest-foot-joint height of a rest skeleton (m); 1.497 m for neutral SMPL."""
    j = _accumulate(offsets)
    return float(j[15, 1] - min(j[10, 1], j[11, 1]))


@dataclass(frozen=True)
class Skeleton:
    """A SMPL-24 skeleton: parents plus rest offsets, optionally scaled to a user.

    ``offsets`` is ``(24, 3)``: row 0 is the absolute rest pelvis, rows 1.. are parent-relative.
    """

    offsets: np.ndarray = field(default_factory=lambda: REST_OFFSETS.copy())

    @classmethod
    def neutral(cls) -> "Skeleton":
        return cls(REST_OFFSETS.copy())

    @classmethod
    def scaled(cls, *, height: float | None = None, bone_scale: np.ndarray | dict | None = None) -> "Skeleton":
        """Neutral skeleton scaled to a body ``height`` (head joint to foot joint, m) and/or per bone.

        ``bone_scale`` is ``(24,)`` (factor for the bone ending at each joint; entry 0 scales the pelvis
        position) or a ``{joint_name: factor}`` dict.
        """
        off = REST_OFFSETS.copy()
        if bone_scale is not None:
            s = np.ones(NUM_JOINTS)
            if isinstance(bone_scale, dict):
                for name, f in bone_scale.items():
                    if name not in JOINT_NAMES:
                        raise ValueError(f"bone_scale: unknown joint {name!r}; expected one of {JOINT_NAMES}")
                    s[JOINT_NAMES.index(name)] = float(f)
            else:
                s = np.asarray(bone_scale, dtype=np.float64)
                if s.shape != (NUM_JOINTS,):
                    raise ValueError(f"bone_scale: expected shape (24,), got {s.shape}")
            if np.any(~np.isfinite(s)) or np.any(s <= 0):
                raise ValueError("bone_scale: factors must be finite and > 0")
            off = off * s[:, None]
        if height is not None:
            if not np.isfinite(height) or not 0.5 < height < 2.8:
                raise ValueError(f"height: expected 0.5..2.8 m (head joint to foot joint), got {height}")
            off = off * (height / rest_height(off))
        return cls(off)

    @property
    def rest_joints(self) -> np.ndarray:
        return _accumulate(self.offsets)

    @property
    def scale(self) -> float:
        """Overall size relative to the neutral body (ratio of rest heights)."""
        return rest_height(self.offsets) / rest_height(REST_OFFSETS)

    def leg_length(self) -> float:
        return float(sum(np.linalg.norm(self.offsets[j]) for j in _LEG_CHAIN[1:]))

    def forward_kinematics(self, local_rot: np.ndarray, root_pos: np.ndarray | None = None):
        return forward_kinematics(local_rot, root_pos, self.offsets)

    def to_dict(self) -> dict:
        return {"joint_names": list(JOINT_NAMES), "parents": PARENTS.tolist(), "offsets": self.offsets.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        off = np.asarray(d["offsets"], dtype=np.float64)
        if off.shape != (NUM_JOINTS, 3):
            raise ValueError(f"skeleton offsets: expected shape (24, 3), got {off.shape}")
        if list(d.get("parents", PARENTS.tolist())) != PARENTS.tolist():
            raise ValueError("skeleton parents: only the SMPL-24 tree is supported")
        return cls(off)


def chain(j: int) -> list[int]:
    """The joints from the root down to joint ``j``, both included."""
    out = []
    while j >= 0:
        out.append(int(j))
        j = PARENTS[j]
    return out[::-1]


CHILDREN: dict[int, tuple[int, ...]] = {j: tuple(int(c) for c in np.nonzero(PARENTS == j)[0]) for j in range(NUM_JOINTS)}
DEPTH = np.array([len(chain(j)) - 1 for j in range(NUM_JOINTS)])  # root 0


def forward_kinematics(local_rot: np.ndarray, root_pos: np.ndarray | None = None, offsets: np.ndarray = REST_OFFSETS):
    """Batched SMPL-24 forward kinematics.

    Args:
        local_rot: ``(..., 24, 3, 3)`` local joint rotations; joint 0 is the global root orientation.
        root_pos: ``(..., 3)`` pelvis joint position; ``None`` keeps the rest pelvis.
        offsets: ``(24, 3)`` or ``(..., 24, 3)`` rest offsets (row 0 = rest pelvis, unused when
            ``root_pos`` is given).

    Returns:
        ``(global_rot (..., 24, 3, 3), joints (..., 24, 3))``.
    """
    local_rot = np.asarray(local_rot, dtype=np.float64)
    if local_rot.shape[-3:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"local_rot: expected shape (..., 24, 3, 3), got {local_rot.shape}")
    batch = local_rot.shape[:-3]
    offsets = np.broadcast_to(offsets, batch + (NUM_JOINTS, 3))
    if root_pos is None:
        root_pos = offsets[..., 0, :]
    root_pos = np.broadcast_to(np.asarray(root_pos, dtype=np.float64), batch + (3,))
    # Homogeneous transforms composed by pointer jumping: ⌈log₂ 9⌉ = 4 batched products up the tree instead of
    # one step per level (8); a single frame's cost is numpy's per-call overhead, not arithmetic.
    T = np.zeros(batch + (NUM_JOINTS, 4, 4))
    T[..., :3, :3] = local_rot
    T[..., :3, 3] = offsets
    T[..., 0, :3, 3] = root_pos
    T[..., 3, 3] = 1.0
    for anc, has in _JUMPS:
        T = np.where(has[:, None, None], T[..., anc, :, :] @ T, T)
    return T[..., :3, :3], T[..., :3, 3]


def pointer_jumps(parents: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rounds of pointer jumping over a tree ``parents (J,)`` (−1 at the root): per round k, each node's
    2^k-th ancestor (0 where there is none) and whether it has one. Composing ``A_j ← A_anc(j) · A_j`` over
    the rounds turns local transforms into global ones in ⌈log₂(depth + 1)⌉ batched steps."""
    parents = np.asarray(parents)
    anc = np.where(parents < 0, 0, parents)
    has = parents >= 0
    out = []
    while has.any():
        out.append((np.where(has, anc, 0), has.copy()))
        anc, has = anc[anc], has & has[anc]
    return out


_JUMPS = pointer_jumps(PARENTS)


def global_to_local(global_rot: np.ndarray) -> np.ndarray:
    """``(..., 24, 3, 3)`` global rotations -> local rotations (inverse of the FK rotation chain)."""
    local = np.empty_like(global_rot)
    local[..., 0, :, :] = global_rot[..., 0, :, :]
    par = PARENTS[1:]
    local[..., 1:, :, :] = np.swapaxes(global_rot[..., par, :, :], -1, -2) @ global_rot[..., 1:, :, :]
    return local
