"""Pose metrics exactly as the reference evaluator defines them (udp_reference_spec.md §8).

Both sequences are preprocessed alike: local rotations of the ignored joints [0, 7, 8, 10, 11, 20, 21, 22, 23]
are set to identity (root orientation included), translations are shifted so frame 0 is at the origin,
and FK uses the neutral skeleton (β = 0). Metrics average over all 24 joints.
"""
from __future__ import annotations

import numpy as np

from .rotations import angle_between_rotations
from .skeleton import IGNORED_JOINTS, REST_OFFSETS, SIP_JOINTS, forward_kinematics

FPS = 60.0


def _prep(local_rot: np.ndarray, trans: np.ndarray):
    R = np.array(local_rot, dtype=np.float64, copy=True)
    R[:, list(IGNORED_JOINTS)] = np.eye(3)
    tr = trans - trans[:1]
    return forward_kinematics(R, tr, REST_OFFSETS)


def translation_error(t_gt: np.ndarray, t_pred: np.ndarray, window_m: float) -> float:
    """TE@w (m): drift over windows of ``window_m`` metres of ground-truth path, scaled to w (spec §8)."""
    step = np.linalg.norm(np.diff(t_gt, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    ends = np.searchsorted(cum, cum + window_m, side="left")
    errs, prev_end = [], -1
    for s, e in enumerate(ends):
        if e >= len(cum):
            break
        if e == prev_end:
            continue
        prev_end = e
        travelled = cum[e] - cum[s]
        if travelled <= 0:
            continue
        err = np.linalg.norm((t_gt[e] - t_gt[s]) - (t_pred[e] - t_pred[s]))
        errs.append(err / travelled * window_m)
    return float(np.mean(errs)) if errs else float("nan")


def pose_metrics(pred_rot, pred_trans, gt_rot, gt_trans, fps: float = FPS) -> dict:
    """SIP, GAE (deg), JPE (cm), jitter (km/s³ as the reference reports it, and m/s³), TE@2m/5m (m)."""
    gp, jp = _prep(pred_rot, pred_trans)
    gg, jg = _prep(gt_rot, gt_trans)
    ang = np.degrees(angle_between_rotations(gp, gg))  # (T, 24)
    aligned = jp - jp[:, :1] + jg[:, :1]
    jpe = np.linalg.norm(aligned - jg, axis=-1).mean() * 100
    if len(jp) > 3:
        jerk = (jp[3:] - 3 * jp[2:-1] + 3 * jp[1:-2] - jp[:-3]) * fps**3
        jit = float(np.linalg.norm(jerk, axis=-1).mean())
    else:
        jit = float("nan")
    return {"SIP_deg": float(ang[:, list(SIP_JOINTS)].mean()), "GAE_deg": float(ang.mean()), "JPE_cm": float(jpe),
            "jitter_km_s3": jit / 1000.0, "jitter_m_s3": jit,
            "TE2_m": translation_error(gt_trans, pred_trans, 2.0), "TE5_m": translation_error(gt_trans, pred_trans, 5.0),
            "frames": int(len(jp))}


def uwb_residual_cm(pred_sensors: np.ndarray, dist: np.ndarray, mask: np.ndarray) -> float:
    """Mean |d̂ − d| (cm) over valid pairs between predicted sensor points and measured distances."""
    dh = np.linalg.norm(pred_sensors[:, :, None] - pred_sensors[:, None], axis=-1)
    m = mask & np.isfinite(dist) & ~np.eye(6, dtype=bool)
    return float(np.abs(dh - np.where(m, dist, 0.0))[m].mean() * 100) if m.any() else float("nan")


def segment_orientation_deg(pred_rot: np.ndarray, ori: np.ndarray, placement=None) -> float:
    """Mean angle (deg) between the predicted orientation of each tag's segment and the tag's measured
    orientation: ``pred_rot (T, 24, 3, 3)`` local rotations, ``ori (T, 6, 3, 3)`` world-from-sensor (NaN where a
    tag is missing, skipped). With clean synthesized tags the measurement *is* the segment's rotation, so this
    is how far the pose strays from the six orientations it was given."""
    from .placement import DEFAULT_PLACEMENT

    G, _ = forward_kinematics(np.asarray(pred_rot, np.float64))
    pred = (placement or DEFAULT_PLACEMENT).sensor_orientations(G)
    ok = np.all(np.isfinite(ori), (-1, -2))
    if not ok.any():
        return float("nan")
    return float(np.degrees(angle_between_rotations(pred[ok], np.asarray(ori)[ok])).mean())


def combine(clips: dict) -> dict:
    """Frame-weighted mean of per-clip metrics (NaN-aware for TE)."""
    keys = [k for k in next(iter(clips.values())) if k != "frames"]
    w = np.array([c["frames"] for c in clips.values()], float)
    out = {}
    for k in keys:
        v = np.array([c[k] for c in clips.values()], float)
        ok = np.isfinite(v)
        out[k] = float(np.sum(v[ok] * w[ok]) / np.sum(w[ok])) if ok.any() else float("nan")
    out["frames"] = int(w.sum())
    return out
