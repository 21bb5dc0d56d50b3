"""Retarget any articulated source skeleton onto SMPL-24, with one convention for every rig.

The source is given as world joint positions ``P (T, J, 3)`` and world joint rotations ``G (T, J, 3, 3)``
(metres, y-up) plus a map from SMPL joints to source joints. Rest poses differ between rigs (Daz T-pose,
CC3 bone-local axes, DeepMimic arms down, the ASF rest), so every joint's rotation is measured against a
**reference pose** whose SMPL rotations are known (:func:`reference_pose`, :func:`reference_globals`):

* **The reference.** The rig's T-pose where it has one (cgspeed Daz frame 0, the exp-map files' ASF rest
  row, a BVH whose zero-rotation pose is a T-pose: most exporters): there SMPL is the zero pose. Else a
  standing zero-rotation pose (DeepMimic's arms down): SMPL's torso upright and each limb swung from the
  T-pose onto the rig's bone directions (arms abducted down, no twist). Else (CC3, whose zero-rotation pose
  is no pose) the rig's bind calibrated over many takes (:func:`rig_bind`, ``export/calibrate_rigs.py``),
  or this take's first frame (CMU takes start standing).
* **Torso, head, collars, hands and feet** (pelvis, spine, neck, head: joints at landmarks each rig places
  differently, e.g. Daz's hip joint level with the thighs, SMPL's head joint 38° in front of its neck):
  SMPL's rotation is the source joint's rotation relative to the reference, ``G_t · G_refᵀ · R_ref``. So a
  T-pose is the zero pose, the pelvis of a standing body is upright (its up axis near world up on every rig)
  and faces the hip line's way, and twist comes from the source.
* **Limbs** (hips, knees, shoulders, elbows: bones between anatomical joint centres): the same, then the
  minimal swing that points the SMPL bone exactly at the source's child joint. Bone directions are the
  measurement; where a rig's T-pose bends a joint (Daz's elbows 17°) the SMPL pose keeps that bend.
* Unmapped SMPL joints (e.g. spine2 on a 3-segment spine) copy their parent's rotation.

What a rig cannot express stays as the rig has it (DeepMimic: hinge elbows and knees, no forearm twist, no
head joint, no toes or hands); docs/retargeting.md lists per rig what agrees and what does not.
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from .rotations import quaternion_to_matrix, rotation_between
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


# Joints whose bone runs between anatomical joint centres (hip to knee to ankle, shoulder to elbow to
# wrist): every rig places these where the body's joints are, so the SMPL bone is pointed exactly at the
# source's child joint. The other joints (pelvis, spine, neck, head, collars, feet, hands) end at landmarks
# each rig chooses differently (toe tip or toe base, finger base or hand end) (Daz's hip joint is level with the thighs, SMPL's head joint is 38° in front of
# its neck), so their directions are not comparable between rigs and they take the source's rotation
# relative to its T-pose only.
LIMB_JOINTS = frozenset({1, 2, 4, 5, 16, 17, 18, 19})
TORSO_JOINTS = frozenset({0, 3, 6, 9, 12, 13, 14, 15})  # upright and facing the hip line's way in a T-pose


def _limb_child(j: int, tg: dict[int, list[int]]) -> int | None:
    """The mapped child a limb joint's bone points at (None: a leaf, or not a limb)."""
    if j not in LIMB_JOINTS:
        return None
    kids = [c for c in tg[j] if np.linalg.norm(REST_JOINTS[c] - REST_JOINTS[j]) > 1e-6]
    return kids[0] if len(kids) == 1 else None


def _heading(P: np.ndarray, jmap: dict[int, int]) -> np.ndarray:
    """Rotation about +y that turns SMPL's rest hip line (right to left hip, ≈ +x) to the source's
    ``(..., J, 3)`` hip line seen from above -> ``(..., 3, 3)``."""
    x = P[..., jmap[1], :] - P[..., jmap[2], :]
    x0 = REST_JOINTS[1] - REST_JOINTS[2]  # not exactly +x: SMPL's rest itself is then heading 0
    th = np.arctan2(-x[..., 2], x[..., 0]) - np.arctan2(-x0[2], x0[0])
    c, s = np.cos(th), np.sin(th)
    R = np.zeros(th.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1.0, -s, c
    return R


def _limb_dirs_agree(P: np.ndarray, jmap: dict[int, int], pairs, max_deg: float) -> bool:
    """Whether a source pose ``(J, 3)``, turned to face SMPL's way, has SMPL's rest bone directions for
    ``pairs`` of mapped joints (within ``max_deg``)."""
    Y = _heading(P, jmap)
    for a, b in pairs:
        if a in jmap and b in jmap:
            u = _unit(P[jmap[b]] - P[jmap[a]])
            if float(u @ (Y @ _unit(REST_JOINTS[b] - REST_JOINTS[a]))) < np.cos(np.deg2rad(max_deg)):
                return False
    return True


_TPOSE_BONES = ((16, 18), (17, 19), (18, 20), (19, 21), (1, 4), (2, 5))
_STANDING = ((1, 4), (2, 5), (4, 7), (5, 8))


def reference_pose(G: np.ndarray, P: np.ndarray, jmap: dict[int, int],
                   rest: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray, str]:
    """The source pose that defines the SMPL zero pose's twist: ``(G_ref (J, 3, 3), P_ref (J, 3), kind)``.

    ``kind``: ``"rest T-pose"`` (the rig's zero-rotation pose is a T-pose: cgspeed Daz, CMU ASF, most
    exporters), ``"rest pose"`` (a standing zero pose with other arm directions, e.g. DeepMimic's arms down)
    or ``"first frame"`` (the zero pose is no pose at all, as CC3's bone-local axes make it; CMU takes start
    standing, arms down).
    """
    if rest is not None:
        Gr, Pr = rest
        if _limb_dirs_agree(Pr, jmap, _TPOSE_BONES, 30.0):
            return Gr, Pr, "rest T-pose"
        up = Pr[jmap[12 if 12 in jmap else 9]] - Pr[jmap[0]]
        if _limb_dirs_agree(Pr, jmap, _STANDING, 30.0) and _unit(up)[1] > np.cos(np.deg2rad(30)):
            return Gr, Pr, "rest pose"
    return G[0], P[0], "first frame"


def reference_globals(P_ref: np.ndarray, jmap: dict[int, int]) -> np.ndarray:
    """SMPL global rotations ``(24, 3, 3)`` of the reference pose ``P_ref (J, 3)``: upright torso, head and
    collars turned to the hip line's heading; each limb bone swung minimally from its parent's frame onto
    the reference's bone direction, hands and feet in line with their limb (for a T-pose: the small differences between the rig's T-pose and
    SMPL's; for arms down: the abduction from T-pose), which fixes the twist the source's own rotations are
    measured against."""
    tg = _targets(jmap)
    out = np.empty((NUM_JOINTS, 3, 3))
    Y = _heading(P_ref, jmap)
    for j in range(NUM_JOINTS):
        par = PARENTS[j]
        base = Y if j in TORSO_JOINTS else out[par]  # hands and feet: straight on their limb
        c = _limb_child(j, tg) if j in jmap else None
        if c is None:
            out[j] = base
            continue
        d = _unit(REST_JOINTS[c] - REST_JOINTS[j])
        out[j] = rotation_between(base @ d, _unit(P_ref[jmap[c]] - P_ref[jmap[j]])) @ base
    return out


def _solve(G: np.ndarray, P: np.ndarray, jmap: dict[int, int], A: dict[int, np.ndarray]) -> np.ndarray:
    """SMPL global rotations ``(T, 24, 3, 3)`` of source frames: each mapped joint's source rotation times
    its calibration ``A_j`` (source rotation at the reference -> SMPL's there), limbs then swung minimally
    to point exactly at the source's child joint; unmapped joints follow their parent."""
    T = P.shape[0]
    tg = _targets(jmap)
    out = np.empty((T, NUM_JOINTS, 3, 3))
    for j in range(NUM_JOINTS):
        if j not in jmap:
            out[:, j] = out[:, PARENTS[j]] if PARENTS[j] >= 0 else np.eye(3)
            continue
        base = G[:, jmap[j]] @ A[j]
        c = _limb_child(j, tg)
        if c is None:
            out[:, j] = base
            continue
        cur = np.einsum("tij,j->ti", base, _unit(REST_JOINTS[c] - REST_JOINTS[j]))
        out[:, j] = rotation_between(cur, _unit(P[:, jmap[c]] - P[:, jmap[j]])) @ base
    return out


@lru_cache(maxsize=None)
def rig_bind(rig: str) -> dict[int, np.ndarray] | None:
    """The calibrated bind ``{smpl_joint: A_j (3, 3)}`` of a rig whose zero-rotation pose is no pose
    (``udp_edge/data/rig_bind.json``, written by ``python -m export.calibrate_rigs``), or None."""
    table = json.loads((Path(__file__).parent / "data" / "rig_bind.json").read_text())
    if rig not in table:
        return None
    return {int(j): quaternion_to_matrix(np.asarray(q, float)) for j, q in table[rig]["quat_wxyz"].items()}


def retarget(G: np.ndarray, P: np.ndarray, names: list[str], joint_map: dict[int, str | None],
             rest: tuple[np.ndarray, np.ndarray] | None = None, skeleton: Skeleton | None = None,
             source: str = "<source>", scale_translation: bool = True, bind: dict | None = None):
    """Retarget a source motion to SMPL-24.

    Args:
        G: ``(T, J, 3, 3)`` source world rotations; P: ``(T, J, 3)`` source world positions, metres, y-up.
        names: source joint names; joint_map: SMPL joint -> source name (or None).
        rest: optional ``(G_rest (J, 3, 3), P_rest (J, 3))`` zero pose of the source, the twist reference
            when it is a T-pose or a standing pose (:func:`reference_pose`).
        bind: the rig's calibrated ``{smpl_joint: A_j}`` (:func:`rig_bind`), used when neither the rest pose
            nor anything else gives a reference (else the first frame is the reference).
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
    G_ref, P_ref, kind = reference_pose(G, P, jmap, rest)
    if kind == "first frame" and bind is not None and all(j in bind for j in jmap):
        A = {j: bind[j] for j in jmap}  # the rig's calibrated bind, not this take's first frame
    else:
        ref = reference_globals(P_ref, jmap)
        A = {j: G_ref[s].T @ ref[j] for j, s in jmap.items()}
    glob = _solve(G, P, jmap, A)
    local = global_to_local(glob)
    skel = skeleton or Skeleton.neutral()
    src_leg = np.median(
        np.linalg.norm(P[:, jmap[4]] - P[:, jmap[1]], axis=-1) + np.linalg.norm(P[:, jmap[7]] - P[:, jmap[4]], axis=-1)
        if 7 in jmap else 2 * np.linalg.norm(P[:, jmap[4]] - P[:, jmap[1]], axis=-1)
    )
    root = P[:, jmap[0]] * (skel.leg_length() / max(src_leg, 1e-6) if scale_translation else 1.0)
    return local, root
