"""Retarget any articulated source skeleton onto SMPL-24.

The source is given as world joint positions ``P (T, J, 3)`` and world joint rotations ``G (T, J, 3, 3)``
(metres, y-up) plus a map from SMPL joints to source joints. Rest poses differ between rigs (Daz T-pose,
CC3 bone-local axes, DeepMimic, ASF), so nothing assumes the source's zero pose is SMPL's T-pose:

* Joints with two or more mapped descendants (pelvis, chest) take the rotation that best aligns SMPL's
  rest bone directions with the source's observed ones (Kabsch, per frame).
* Single-bone joints (limbs, neck) take the source joint's rotation times a constant per-joint correction
  ``A_j``, then the minimal extra rotation that points the bone exactly at the source child. So bone
  directions match the source exactly and twist (forearm pronation, head yaw) comes from the source.
* ``A_j`` is fixed from a reference pose in which SMPL's rotations are the *minimal-twist* solution (each
  bone swung from its parent's frame). The reference is the source's zero pose when it is a T-pose
  (cgspeed, ASF), otherwise the first frame.
* Unmapped SMPL joints (e.g. spine2 on a 3-segment spine) copy their parent's rotation.
"""
from __future__ import annotations

import os

import numpy as np

from .rotations import kabsch, rotation_between
from .skeleton import CHILDREN, JOINT_NAMES, NUM_JOINTS, PARENTS, REST_JOINTS, Skeleton, global_to_local

# SMPL joint -> source joint name, per rig. None: not present in that rig.
RIG_MAPS: dict[str, dict[int, str | None]] = {
    # cgspeed "Daz-friendly" CMU release (daz_hip43).
    "daz_hip43": {
        0: "hip", 1: "lThigh", 2: "rThigh", 3: "abdomen", 4: "lShin", 5: "rShin", 6: None, 7: "lFoot",
        8: "rFoot", 9: "chest", 10: "lFoot_End", 11: "rFoot_End", 12: "neck", 13: "lCollar", 14: "rCollar",
        15: "head", 16: "lShldr", 17: "rShldr", 18: "lForeArm", 19: "rForeArm", 20: "lHand", 21: "rHand",
        22: "lMid1", 23: "rMid1",
    },
    # Reallusion CC3 / iClone (with or without RL_BoneRoot).
    "cc3": {
        0: "CC_Base_Hip", 1: "CC_Base_L_Thigh", 2: "CC_Base_R_Thigh", 3: "CC_Base_Waist", 4: "CC_Base_L_Calf",
        5: "CC_Base_R_Calf", 6: "CC_Base_Spine01", 7: "CC_Base_L_Foot", 8: "CC_Base_R_Foot", 9: "CC_Base_Spine02",
        10: "CC_Base_L_ToeBase", 11: "CC_Base_R_ToeBase", 12: "CC_Base_NeckTwist01", 13: "CC_Base_L_Clavicle",
        14: "CC_Base_R_Clavicle", 15: "CC_Base_Head", 16: "CC_Base_L_Upperarm", 17: "CC_Base_R_Upperarm",
        18: "CC_Base_L_Forearm", 19: "CC_Base_R_Forearm", 20: "CC_Base_L_Hand", 21: "CC_Base_R_Hand",
        22: "CC_Base_L_Mid1", 23: "CC_Base_R_Mid1",
    },
    # cgspeed MotionBuilder-friendly CMU BVH (31 joints), smpl_skeleton_and_formats.md §2.3. LowerBack and
    # Neck sit on their parents, so the spine uses Spine/Spine1 and Neck1.
    "cmu31": {
        0: "Hips", 1: "LeftUpLeg", 2: "RightUpLeg", 3: "Spine", 4: "LeftLeg", 5: "RightLeg", 6: None,
        7: "LeftFoot", 8: "RightFoot", 9: "Spine1", 10: "LeftToeBase", 11: "RightToeBase", 12: "Neck1",
        13: "LeftShoulder", 14: "RightShoulder", 15: "Head", 16: "LeftArm", 17: "RightArm", 18: "LeftForeArm",
        19: "RightForeArm", 20: "LeftHand", 21: "RightHand", 22: "LeftFingerBase", 23: "RightFingerBase",
    },
    # DeepMimic humanoid3d (15 joints, no collars, toes or hands).
    "deepmimic_humanoid3d": {
        0: "root", 1: "left_hip", 2: "right_hip", 3: None, 4: "left_knee", 5: "right_knee", 6: None,
        7: "left_ankle", 8: "right_ankle", 9: "chest", 10: None, 11: None, 12: "neck", 13: None, 14: None,
        15: None, 16: "left_shoulder", 17: "right_shoulder", 18: "left_elbow", 19: "right_elbow",
        20: "left_wrist", 21: "right_wrist", 22: None, 23: None,
    },
    # CMU ASF skeleton of the exp-map benchmark (names from its skeleton.json). lowerneck/lclavicle sit on
    # thorax and lowerback on root, so they are skipped.
    "cmu_asf_expmap38": {
        0: "root", 1: "lfemur", 2: "rfemur", 3: "upperback", 4: "ltibia", 5: "rtibia", 6: None, 7: "lfoot",
        8: "rfoot", 9: "thorax", 10: "ltoes", 11: "rtoes", 12: "upperneck", 13: None, 14: None, 15: "head",
        16: "lhumerus", 17: "rhumerus", 18: "lradius", 19: "rradius", 20: "lwrist", 21: "rwrist",
        22: "lfingers", 23: "rfingers",
    },
}

# BVH files written by udp_edge.bvh.write_bvh use the SMPL joint names themselves, or (names="mixamo")
# MIXAMO_NAMES below with the "mixamorig:" prefix.
RIG_MAPS["smpl24"] = {j: n for j, n in enumerate(JOINT_NAMES)}

# Naming conventions of common exporters, SMPL joint -> joint name. Matched case-insensitively after a
# namespace prefix shared by the file's joints ("mixamorig:", "Skeleton1_") is stripped. Joints in
# _OPTIONAL may be missing (spines with fewer segments, rigs without toes, collars or fingers); every other
# name must be present for the convention to be recognised.
NAMING_CONVENTIONS: dict[str, dict[int, str]] = {
    # Adobe Mixamo (also Maya HumanIK / MotionBuilder, Rokoko's "Mixamo" export, many FBX->BVH tools)
    "mixamo": {
        0: "Hips", 1: "LeftUpLeg", 2: "RightUpLeg", 3: "Spine", 4: "LeftLeg", 5: "RightLeg", 6: "Spine1",
        7: "LeftFoot", 8: "RightFoot", 9: "Spine2", 10: "LeftToeBase", 11: "RightToeBase", 12: "Neck",
        13: "LeftShoulder", 14: "RightShoulder", 15: "Head", 16: "LeftArm", 17: "RightArm", 18: "LeftForeArm",
        19: "RightForeArm", 20: "LeftHand", 21: "RightHand", 22: "LeftHandMiddle1", 23: "RightHandMiddle1",
    },
    # Rokoko Studio (Newton skeleton): four spine segments.
    "rokoko": {
        0: "Hips", 1: "LeftThigh", 2: "RightThigh", 3: "Spine1", 4: "LeftShin", 5: "RightShin", 6: "Spine2",
        7: "LeftFoot", 8: "RightFoot", 9: "Spine4", 10: "LeftToe", 11: "RightToe", 12: "Neck",
        13: "LeftShoulder", 14: "RightShoulder", 15: "Head", 16: "LeftArm", 17: "RightArm", 18: "LeftForeArm",
        19: "RightForeArm", 20: "LeftHand", 21: "RightHand", 22: "LeftFingerMiddle1", 23: "RightFingerMiddle1",
    },
    # Xsens MVN (MVN Analyze / Animate BVH): pelvis, L5, L3, T12, T8 spine segments.
    "xsens_mvn": {
        0: "Pelvis", 1: "LeftUpperLeg", 2: "RightUpperLeg", 3: "L3", 4: "LeftLowerLeg", 5: "RightLowerLeg",
        6: "T12", 7: "LeftFoot", 8: "RightFoot", 9: "T8", 10: "LeftToe", 11: "RightToe", 12: "Neck",
        13: "LeftShoulder", 14: "RightShoulder", 15: "Head", 16: "LeftUpperArm", 17: "RightUpperArm",
        18: "LeftForeArm", 19: "RightForeArm", 20: "LeftHand", 21: "RightHand",
    },
    # OptiTrack Motive skeletons.
    "optitrack_motive": {
        0: "Hip", 1: "LThigh", 2: "RThigh", 3: "Ab", 4: "LShin", 5: "RShin", 7: "LFoot", 8: "RFoot",
        9: "Chest", 10: "LToe", 11: "RToe", 12: "Neck", 13: "LShoulder", 14: "RShoulder", 15: "Head",
        16: "LUArm", 17: "RUArm", 18: "LFArm", 19: "RFArm", 20: "LHand", 21: "RHand",
    },
    # Unity humanoid (HumanBodyBones) names, as Unity-side recorders and VMC-to-BVH tools write them.
    "unity_humanoid": {
        0: "Hips", 1: "LeftUpperLeg", 2: "RightUpperLeg", 3: "Spine", 4: "LeftLowerLeg", 5: "RightLowerLeg",
        6: "Chest", 7: "LeftFoot", 8: "RightFoot", 9: "UpperChest", 10: "LeftToes", 11: "RightToes", 12: "Neck",
        13: "LeftShoulder", 14: "RightShoulder", 15: "Head", 16: "LeftUpperArm", 17: "RightUpperArm",
        18: "LeftLowerArm", 19: "RightLowerArm", 20: "LeftHand", 21: "RightHand", 22: "LeftMiddleProximal",
        23: "RightMiddleProximal",
    },
}
_OPTIONAL = frozenset({6, 9, 10, 11, 13, 14, 22, 23})
MIXAMO_PREFIX = "mixamorig:"
MIXAMO_NAMES = tuple(MIXAMO_PREFIX + NAMING_CONVENTIONS["mixamo"][j] for j in range(NUM_JOINTS))

# Name that identifies each of the rigs of ../shared/data/mocap, whose maps need every name they list.
_RIG_KEYS = (("CC_Base_Hip", "cc3"), ("lShldr", "daz_hip43"), ("Neck1", "cmu31"), ("left_elbow", "smpl24"))
_REQUIRED = (0, 1, 2, 4, 5, 16, 17, 18, 19)  # what retargeting cannot do without


def _strip_namespace(names: list[str]) -> list[str]:
    """Names without a namespace (``mixamorig:``) or a prefix every joint shares (``Skeleton1_``), lower-cased."""
    out = [n.rsplit(":", 1)[-1] for n in names]
    prefix = os.path.commonprefix([n for n in out if not n.endswith("_End")])
    prefix = prefix[: prefix.rfind("_") + 1]  # a whole "Name_" prefix only, never part of a joint's name
    return [(n[len(prefix):] if prefix and n.startswith(prefix) else n).lower() for n in out]


def _match_convention(names: list[str], convention: dict[int, str]) -> dict[int, str | None] | None:
    keys = {k: i for i, k in reversed(list(enumerate(_strip_namespace(names))))}
    out: dict[int, str | None] = {}
    for j, want in convention.items():
        i = keys.get(want.lower())
        if i is None and j not in _OPTIONAL:
            return None
        out[j] = None if i is None else names[i]
    return out


def detect_bvh_rig(names: list[str], source: str = "<bvh>") -> tuple[str, dict[int, str | None]]:
    """``(rig, joint_map)`` of a BVH hierarchy: one of the rigs of ``../shared/data/mocap`` by its names, this
    project's own output (SMPL or Mixamo names), or a naming convention of :data:`NAMING_CONVENTIONS`."""
    joints = {n for n in names if not n.endswith("_End")}
    if joints == set(MIXAMO_NAMES):  # udp-edge's own BVH written with Mixamo names: the SMPL hierarchy itself
        return "smpl24", dict(enumerate(MIXAMO_NAMES))
    for key, rig in _RIG_KEYS:
        if key in names and all(n is None or n in names for n in RIG_MAPS[rig].values()):
            return rig, RIG_MAPS[rig]
    for rig, convention in NAMING_CONVENTIONS.items():
        jm = _match_convention(names, convention)
        if jm is not None:
            return rig, jm
    raise ValueError(
        f"{source}: unknown BVH rig (root {names[0]!r}, {len(names)} joints); recognised: "
        f"{', '.join(r for _, r in _RIG_KEYS)}, {', '.join(NAMING_CONVENTIONS)} names; for others give a joint "
        "map {smpl_joint: bvh_joint_name} (load_motion(joint_map=...), --joint-map FILE.json)"
    )


def resolve_joint_map(joint_map: dict, names: list[str], source: str = "<bvh>") -> dict[int, str | None]:
    """A user's joint map (keys: SMPL joint index or name, e.g. ``0`` or ``"left_knee"``; values: joint names
    of the file, or None) checked against the file's joints -> ``{smpl_index: name}``."""
    out: dict[int, str | None] = {}
    for k, v in joint_map.items():
        if isinstance(k, str) and k.strip().isdigit():
            k = int(k)
        if isinstance(k, str):
            if k not in JOINT_NAMES:
                raise ValueError(f"{source}: joint map key {k!r}: not an SMPL joint (expected 0..23 or one of "
                                 f"{', '.join(JOINT_NAMES)})")
            k = JOINT_NAMES.index(k)
        if not (isinstance(k, int) and 0 <= k < NUM_JOINTS):
            raise ValueError(f"{source}: joint map key {k!r}: expected an SMPL joint index 0..23 or name")
        if v is not None and v not in names:
            raise ValueError(f"{source}: joint map {JOINT_NAMES[k]} -> {v!r}: the file has no joint {v!r} "
                             f"(it has {', '.join(names[:8])}{', ...' if len(names) > 8 else ''})")
        out[k] = v
    missing = [JOINT_NAMES[j] for j in _REQUIRED if out.get(j) is None]
    if missing:
        raise ValueError(f"{source}: joint map must name the file's joints for {', '.join(missing)}")
    return out


def source_fk(parents: np.ndarray, local_rot: np.ndarray, local_trans: np.ndarray):
    """Generic FK: ``(J,), (T, J, 3, 3), (T, J, 3) -> (G (T, J, 3, 3), P (T, J, 3))``; parents precede children."""
    G = np.empty_like(local_rot)
    P = np.empty_like(local_trans)
    for j, p in enumerate(parents):
        if p < 0:
            G[:, j] = local_rot[:, j]
            P[:, j] = local_trans[:, j]
        else:
            G[:, j] = G[:, p] @ local_rot[:, j]
            P[:, j] = P[:, p] + np.einsum("tij,tj->ti", G[:, p], local_trans[:, j])
    return G, P


def _targets(jmap: dict[int, int]) -> dict[int, list[int]]:
    """Per SMPL joint: the nearest mapped descendant on each branch."""
    out: dict[int, list[int]] = {}

    def nearest(c: int) -> list[int]:
        if c in jmap:
            return [c]
        return [d for cc in CHILDREN[c] for d in nearest(cc)]

    for j in range(NUM_JOINTS):
        out[j] = [d for c in CHILDREN[j] for d in nearest(c)]
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _solve(G: np.ndarray, P: np.ndarray, jmap: dict[int, int], A: dict[int, np.ndarray] | None,
           tpose: bool = False):
    """SMPL global rotations for frames ``(T, ...)``.

    ``A=None`` gives the reference solution: each single-bone joint swung minimally from its parent's
    frame, or from the world axes when the reference is a T-pose (``tpose``), where SMPL's rotations are
    the identity by definition.
    """
    T = P.shape[0]
    tg = _targets(jmap)
    out = np.empty((T, NUM_JOINTS, 3, 3))
    for j in range(NUM_JOINTS):
        par = PARENTS[j]
        eye = np.broadcast_to(np.eye(3), (T, 3, 3))
        parent_rot = out[:, par] if par >= 0 and not (tpose and A is None) else eye
        if j not in jmap:
            out[:, j] = out[:, par] if par >= 0 else eye
            continue
        s = jmap[j]
        kids = [c for c in tg[j] if np.linalg.norm(REST_JOINTS[c] - REST_JOINTS[j]) > 1e-6]
        d = np.stack([_unit(REST_JOINTS[c] - REST_JOINTS[j]) for c in kids]) if kids else None
        u = np.stack([_unit(P[:, jmap[c]] - P[:, s]) for c in kids], 1) if kids else None
        if kids and len(kids) >= 2:
            out[:, j] = kabsch(np.broadcast_to(d, u.shape), u)
        elif kids:
            base = parent_rot if A is None else G[:, s] @ A[j]
            cur = np.einsum("tij,j->ti", base, d[0])
            out[:, j] = rotation_between(cur, u[:, 0]) @ base
        else:
            out[:, j] = parent_rot if A is None else G[:, s] @ A[j]
    return out


def _looks_like_tpose(P: np.ndarray, jmap: dict[int, int]) -> bool:
    """True when a single source pose ``(1, J, 3)`` has SMPL's T-pose limb directions (within 30°)."""
    R = _solve(np.broadcast_to(np.eye(3), P.shape[:2] + (3, 3)), P, {j: jmap[j] for j in (0, 1, 2, 3, 6, 9) if j in jmap}, None)
    ok = True
    for a, b in ((16, 18), (17, 19), (1, 4), (2, 5), (18, 20), (19, 21)):
        if a in jmap and b in jmap:
            u = _unit(P[0, jmap[b]] - P[0, jmap[a]])
            d = R[0, 0] @ _unit(REST_JOINTS[b] - REST_JOINTS[a])
            ok &= float(np.dot(u, d)) > np.cos(np.deg2rad(30))
    return bool(ok)


def retarget(G: np.ndarray, P: np.ndarray, names: list[str], joint_map: dict[int, str | None],
             rest: tuple[np.ndarray, np.ndarray] | None = None, skeleton: Skeleton | None = None,
             source: str = "<source>", scale_translation: bool = True):
    """Retarget a source motion to SMPL-24.

    Args:
        G: ``(T, J, 3, 3)`` source world rotations; P: ``(T, J, 3)`` source world positions, metres, y-up.
        names: source joint names; joint_map: SMPL joint -> source name (or None).
        rest: optional ``(G_rest (J, 3, 3), P_rest (J, 3))`` zero pose of the source, used as the twist
            reference when it is a T-pose.
        skeleton: target SMPL skeleton (neutral by default); with ``scale_translation`` the root path is
            scaled by the leg-length ratio so the SMPL body's feet stay planted.

    Returns:
        ``(local_rot (T, 24, 3, 3), root_pos (T, 3))``.
    """
    missing = [n for n in joint_map.values() if n is not None and n not in names]
    if missing:
        raise ValueError(f"{source}: rig lacks joints {missing} needed by the SMPL joint map")
    jmap = {j: names.index(n) for j, n in joint_map.items() if n is not None}
    for j in (0, 1, 2, 4, 5, 16, 17, 18, 19):
        if j not in jmap:
            raise ValueError(f"{source}: joint map must cover SMPL joint {j}")
    tpose = rest is not None and _looks_like_tpose(rest[1][None], jmap)
    ref_G, ref_P = (rest[0][None], rest[1][None]) if tpose else (G[:1], P[:1])
    ref = _solve(ref_G, ref_P, jmap, None, tpose)
    A = {j: ref_G[0, s].T @ ref[0, j] for j, s in jmap.items()}
    glob = _solve(G, P, jmap, A)
    local = global_to_local(glob)
    skel = skeleton or Skeleton.neutral()
    src_leg = np.median(
        np.linalg.norm(P[:, jmap[4]] - P[:, jmap[1]], axis=-1) + np.linalg.norm(P[:, jmap[7]] - P[:, jmap[4]], axis=-1)
        if 7 in jmap else 2 * np.linalg.norm(P[:, jmap[4]] - P[:, jmap[1]], axis=-1)
    )
    root = P[:, jmap[0]] * (skel.leg_length() / max(src_leg, 1e-6) if scale_translation else 1.0)
    return local, root
