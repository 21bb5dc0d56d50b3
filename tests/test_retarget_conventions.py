"""One motion, one SMPL answer: retargeting's convention across the rigs of ../shared/data/mocap.

A rig's T-pose is SMPL's zero pose (up to the rig's own limb geometry, which the bone directions keep), the
pelvis stands upright, and the same CMU take in two conversions gives the same SMPL rotations where both rigs
carry them. Numbers per joint: docs/retargeting.md (benchmarks/bench_retarget.py)."""
import csv
import re

import numpy as np
import pytest

from conftest import MOCAP
from udp_edge.motion import _from_source_clip, load_motion, read_source
from udp_edge.retarget import LIMB_JOINTS, reference_pose
from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix, matrix_to_axis_angle
from udp_edge.skeleton import REST_JOINTS, forward_kinematics

LIMB_CHILD = {1: 4, 2: 5, 4: 7, 5: 8, 16: 18, 17: 19, 18: 20, 19: 21}


def _rows():
    with open(MOCAP / "index.csv", newline="") as f:
        return [r for r in csv.DictReader(f) if "not a motion clip" not in r["description"]]


def _tpose_motion(path):
    """The file's first frame (the rig's T-pose) retargeted on its own, with the source positions."""
    clip, rest = read_source(path)
    rep = lambda a: np.repeat(a[:1], 3, 0)  # noqa: E731  (the loader drops frame 0 of these rigs)
    one = type(clip)(clip.names, clip.parents, rep(clip.local_rot), rep(clip.local_trans), clip.fps, clip.rig,
                     clip.unit_m, True, clip.joint_map)
    return _from_source_clip(one, None, "tpose", str(path), rest), clip


def _up_tilt_deg(R):
    """Angle between a rotation's up axis and world up."""
    return np.degrees(np.arccos(np.clip(R[..., 1, 1], -1, 1)))


@pytest.mark.parametrize("rig", ["daz_hip43", "cmu_asf_expmap38"])
def test_a_tpose_frame_is_the_zero_pose(rig):
    """On three takes of each rig with a T-pose frame: every torso, head, collar, hand and foot rotation ≤ 5°
    (the pelvis: upright within 5°, any heading); limbs have no twist (≤ 2°) and only the swing that points
    them along the rig's own T-pose bones (≤ 15°: Daz's elbows are bent 17° in its T-pose)."""
    rows = [r for r in _rows() if r["skeleton"] == rig][::25][:3]
    assert len(rows) == 3
    for r in rows:
        m, _ = _tpose_motion(MOCAP / r["path"])
        L = m.local_rot[0]
        assert _up_tilt_deg(L[0]) <= 5.0, r["path"]
        ang = np.degrees(angle_between_rotations(L, np.eye(3)))
        others = [j for j in range(1, 24) if j not in LIMB_JOINTS]
        assert ang[others].max() <= 5.0, (r["path"], dict(zip(others, ang[others].round(1))))
        for j in LIMB_JOINTS:
            d = REST_JOINTS[LIMB_CHILD[j]] - REST_JOINTS[j]
            twist = np.degrees(abs(matrix_to_axis_angle(L[j]) @ (d / np.linalg.norm(d))))
            assert twist <= 2.0 and ang[j] <= 15.0, (r["path"], j, twist, ang[j])


def test_limb_bones_point_where_the_source_bones_point():
    """Whole Daz and CC3 clips: each SMPL limb bone points along the source's (≤ 0.5°), so the swing limbs
    keep in a T-pose is the rig's geometry, not an offset."""
    for path in ("atelier_cmu_daz/08/08_01.bvh.xz", "iclone_cmu/subjects/007/007_05.bvh.xz"):
        clip, rest = read_source(MOCAP / path)
        from udp_edge.motion import source_world

        G, P, _ = source_world(clip)
        m = _from_source_clip(clip, None, "x", path, rest)
        glob, _ = forward_kinematics(m.local_rot)
        jm = {j: clip.names.index(n) for j, n in clip.smpl_map.items() if n is not None}
        for j, c in LIMB_CHILD.items():
            d = REST_JOINTS[c] - REST_JOINTS[j]
            u = np.einsum("tij,j->ti", glob[:, j], d / np.linalg.norm(d))
            v = P[:, jm[c]] - P[:, jm[j]]
            v /= np.linalg.norm(v, axis=-1, keepdims=True)
            assert np.degrees(np.arccos(np.clip((u * v).sum(-1), -1, 1))).max() <= 0.5, (path, j)


def test_each_rig_has_a_reference_and_stands_upright():
    """Which pose each rig's twist is measured against, and the pelvis over six clips per rig: median tilt
    from world up ≤ 12° for every rig (was 43° Daz, 20° CC3 before the anatomical convention)."""
    want = {"daz_hip43": "rest T-pose", "cmu_asf_expmap38": "rest T-pose", "deepmimic_humanoid3d": "rest pose",
            "cc3_base100": "first frame", "cc3_rlroot101": "first frame"}
    by_rig = {}
    for r in _rows():
        by_rig.setdefault(r["skeleton"], r)
    assert set(by_rig) == set(want)
    from udp_edge.motion import source_world
    from udp_edge.retarget import source_fk

    for rig, r in by_rig.items():
        clip, rest_offsets = read_source(MOCAP / r["path"])
        G, P, U = source_world(clip)
        jm = {j: clip.names.index(n) for j, n in clip.smpl_map.items() if n is not None}
        if clip.drop_first:
            Gr, Pr = source_fk(clip.parents, clip.local_rot[:1], clip.local_trans[:1] * clip.unit_m)
        else:
            offs = rest_offsets if rest_offsets is not None else clip.local_trans[0]
            Gr, Pr = source_fk(clip.parents, np.broadcast_to(np.eye(3), (1, len(clip.names), 3, 3)),
                               offs[None] * clip.unit_m)
        assert reference_pose(G, P, jm, (U @ Gr[0], Pr[0] @ U.T))[2] == want[rig], rig
    for rig in want:  # six clips per rig, whatever their motion (jumping crouches, walking stands)
        tilt = [_up_tilt_deg(load_motion(MOCAP / r["path"], source_fps=float(r["fps"]), fps=30).local_rot[:, 0])
                for r in [r for r in _rows() if r["skeleton"] == rig][:6]]
        assert np.median(np.concatenate(tilt)) <= 12.0, rig


def _take(row):
    mt = re.search(r"CMU (\d+)_(\d+)", row["description"]) or re.search(r"/(\d+)_(\d+)\.", row["path"])
    return f"{int(mt.group(1)):02d}_{int(mt.group(2)):02d}" if mt else None


def _aligned_globals(a, b):
    """b turned to a's heading (mean pelvis yaw difference), both FK'd; the shared takes are in step (lag 1)."""
    ga, _ = forward_kinematics(a.local_rot[1:])
    gb, _ = forward_kinematics(b.local_rot)
    n = min(len(ga), len(gb))
    ga, gb = ga[:n], gb[:n]
    fa, fb = ga[:, 0, :, 2], gb[:, 0, :, 2]
    d = np.arctan2(fa[:, 0], fa[:, 2]) - np.arctan2(fb[:, 0], fb[:, 2])
    yaw = np.arctan2(np.sin(d).mean(), np.cos(d).mean())
    return ga, axis_angle_to_matrix(np.array([0.0, yaw, 0.0])) @ gb


TAKES = {"13_11": "daz", "09_04": "daz", "10_05": "daz", "07_05": "cc3", "02_04": "cc3"}


def test_the_same_take_in_two_conversions_agrees():
    """Five takes held by a Daz or CC3 conversion and by DeepMimic's (before: pelvis 19–37°, hips 11–16°):
    pelvis ≤ 5° in every take; hips and knees ≤ 10°, spine ≤ 15° (median over takes, each take ≤ 17°).
    Not compared: forearms and head, which DeepMimic cannot express (hinge elbows, no head joint); the
    shoulders' median is reported, the conversions' upper-arm *directions* differ by 6–12° themselves."""
    rows = _rows()
    med = {k: [] for k in ("pelvis", "hips", "knees", "spine3", "shoulders")}
    joints = {"pelvis": [0], "hips": [1, 2], "knees": [4, 5], "spine3": [9], "shoulders": [16, 17]}
    for take, rig in TAKES.items():
        pair = {}
        for r in rows:
            if _take(r) == take and r["skeleton"].split("_")[0] in (rig, "deepmimic"):
                pair[r["skeleton"].split("_")[0]] = r
        a = load_motion(MOCAP / pair[rig]["path"], source_fps=float(pair[rig]["fps"]), fps=30)
        b = load_motion(MOCAP / pair["deepmimic"]["path"], source_fps=float(pair["deepmimic"]["fps"]), fps=30)
        ga, gb = _aligned_globals(a, b)
        ang = np.degrees(angle_between_rotations(ga, gb))
        for k, js in joints.items():
            med[k].append(float(np.median(ang[:, js])))
        assert med["pelvis"][-1] <= 5.0, (take, med)
        assert max(med[k][-1] for k in ("hips", "knees", "spine3")) <= 17.0, (take, med)
    assert np.median(med["hips"]) <= 10 and np.median(med["knees"]) <= 10 and np.median(med["spine3"]) <= 15, med
    assert np.median(med["shoulders"]) <= 16, med
