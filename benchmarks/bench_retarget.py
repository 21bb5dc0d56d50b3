"""How well retargeting agrees with itself across rigs (issue: retargeting conventions).

    python benchmarks/bench_retarget.py [--mocap ../shared/data/mocap] [--json retarget.json]

Three measurements of ``udp_edge.retarget`` on the shared CMU conversions:

1. **T-pose frames**: the local rotations (degrees) the rig's own T-pose frame gets (daz_hip43 frame 0 is the
   cgspeed T-pose; row 0 of the exp-map files is the ASF rest pose): SMPL's zero pose would give 0 everywhere.
2. **Pelvis tilt**: median angle between the pelvis' up axis and world up over each rig's clips.
3. **One take, two conversions**: takes that ``index.csv`` holds in two rigs, aligned in time (pelvis-height
   cross-correlation) and heading (the pelvis' mean yaw difference); the median angle between the two
   conversions' global rotations per joint.
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from udp_edge.motion import _from_source_clip, index_fps, load_motion, read_source  # noqa: E402
from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix  # noqa: E402
from udp_edge.skeleton import JOINT_NAMES, REST_JOINTS, forward_kinematics  # noqa: E402

JOINTS = {"pelvis": [0], "hips": [1, 2], "knees": [4, 5], "spine3": [9], "shoulders": [16, 17], "forearms": [18, 19],
          "head": [15]}
BONES = {"thigh": (1, 4), "upper_arm": (16, 18), "forearm": (18, 20)}
FPS = 30.0


def take_key(row) -> str | None:
    m = re.search(r"CMU (\d+)_(\d+)", row["description"]) or re.search(r"/(\d+)_(\d+)\.", row["path"])
    return f"{int(m.group(1)):02d}_{int(m.group(2)):02d}" if m else None


def tpose_clip(clip):
    """The rig's T-pose frame as a clip of its own (frame 0 of the file, repeated; the loader drops the first)."""
    rep = lambda a: np.repeat(a[:1], 3, 0)  # noqa: E731
    return type(clip)(clip.names, clip.parents, rep(clip.local_rot), rep(clip.local_trans), clip.fps, clip.rig,
                      clip.unit_m, True, clip.joint_map)


def tpose_frames(mocap: Path, rows) -> dict:
    """Retarget each rig's T-pose frame itself (daz_hip43 frame 0: the cgspeed T-pose; exp-map row 0: the ASF
    rest pose), local rotations in degrees."""
    out = {}
    for rig in ("daz_hip43", "cmu_asf_expmap38"):
        row = next(r for r in rows if r["skeleton"] == rig)
        clip, rest = read_source(mocap / row["path"])
        m = _from_source_clip(tpose_clip(clip), None, "t", row["path"], rest)
        ang = np.degrees(angle_between_rotations(m.local_rot[0], np.eye(3)))
        out[rig] = {"file": row["path"], **{JOINT_NAMES[j]: round(float(a), 1) for j, a in enumerate(ang)}}
    return out


def pelvis_tilt(mocap: Path, rows, per_rig: int = 6) -> dict:
    out = {}
    by_rig = defaultdict(list)
    for r in rows:
        by_rig[r["skeleton"]].append(r)
    for rig, rs in sorted(by_rig.items()):
        vals = []
        for r in rs[:per_rig]:
            m = load_motion(mocap / r["path"], source_fps=float(r["fps"]), fps=FPS)
            up = m.local_rot[:, 0, :, 1]
            vals.append(np.degrees(np.arccos(np.clip(up[:, 1], -1, 1))))
        out[rig] = round(float(np.median(np.concatenate(vals))), 1)
    return out


def _yaw(R):
    f = R[..., :, 2]  # the body's forward axis
    return np.arctan2(f[..., 0], f[..., 2])


def _align(a, b):
    """Lag of b against a from pelvis height (cross-correlation), then b turned to a's mean heading."""
    ha, hb = a.root_pos[:, 1] - np.median(a.root_pos[:, 1]), b.root_pos[:, 1] - np.median(b.root_pos[:, 1])
    best, lag = -np.inf, 0
    n = min(len(ha), len(hb))
    for k in range(-n // 2, n // 2):
        x, y = (ha[k:], hb) if k >= 0 else (ha, hb[-k:])
        m = min(len(x), len(y))
        if m < n // 3:
            continue
        c = float(np.dot(x[:m] - x[:m].mean(), y[:m] - y[:m].mean()) / (np.std(x[:m]) * np.std(y[:m]) * m + 1e-9))
        if c > best:
            best, lag = c, k
    ia, ib = (slice(lag, None), slice(None)) if lag >= 0 else (slice(None), slice(-lag, None))
    ga, _ = forward_kinematics(a.local_rot[ia])
    gb, _ = forward_kinematics(b.local_rot[ib])
    m = min(len(ga), len(gb))
    ga, gb = ga[:m], gb[:m]
    d = _yaw(ga[:, 0]) - _yaw(gb[:, 0])
    yaw = np.arctan2(np.sin(d).mean(), np.cos(d).mean())
    Y = axis_angle_to_matrix(np.array([0.0, yaw, 0.0]))
    return ga, Y @ gb, best, lag


def two_conversions(mocap: Path, rows) -> list[dict]:
    by_take = defaultdict(list)
    for r in rows:
        k = take_key(r)
        if k:
            by_take[k].append(r)
    out = []
    for k, rs in sorted(by_take.items()):
        rigs = {r["skeleton"].split("_")[0]: r for r in rs}
        if len(rigs) < 2:
            continue
        (ra, a_row), (rb, b_row) = sorted(rigs.items())[:2]
        a = load_motion(mocap / a_row["path"], source_fps=index_fps(mocap / a_row["path"], mocap / "index.csv"), fps=FPS)
        b = load_motion(mocap / b_row["path"], source_fps=index_fps(mocap / b_row["path"], mocap / "index.csv"), fps=FPS)
        ga, gb, corr, lag = _align(a, b)
        ang = np.degrees(angle_between_rotations(ga, gb))  # (T, 24)
        rec = {"take": k, "rigs": f"{ra} vs {rb}", "corr": round(corr, 2), "lag_frames": lag,
               **{name: round(float(np.median(ang[:, js])), 1) for name, js in JOINTS.items()}}
        # how far the two conversions' bones themselves point apart (the data, not the convention)
        for name, (j, c) in BONES.items():
            d = REST_JOINTS[c] - REST_JOINTS[j]
            ua, ub = ga[:, j] @ (d / np.linalg.norm(d)), gb[:, j] @ (d / np.linalg.norm(d))
            rec[f"{name}_dir"] = round(float(np.median(np.degrees(np.arccos(np.clip((ua * ub).sum(-1), -1, 1))))), 1)
        out.append(rec)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mocap", default=str(ROOT.parent / "shared" / "data" / "mocap"))
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    mocap = Path(a.mocap)
    rows = [r for r in csv.DictReader(open(mocap / "index.csv", newline="")) if "not a motion clip" not in r["description"]]
    res = {"tpose": tpose_frames(mocap, rows), "pelvis_tilt_deg": pelvis_tilt(mocap, rows),
           "two_conversions": two_conversions(mocap, rows)}
    print("T-pose frames, local rotation (deg):")
    for rig, r in res["tpose"].items():
        print(f"  {rig:18s}", " ".join(f"{k}={v}" for k, v in r.items() if k != "file" and v >= 5.0))
    print("pelvis up vs world up, median (deg):", res["pelvis_tilt_deg"])
    print("one take, two conversions: median angle between global rotations (deg)")
    cols = list(JOINTS) + [f"{b}_dir" for b in BONES]
    print("  take   rigs                  corr " + " ".join(f"{n:>13s}" for n in cols))
    for r in res["two_conversions"]:
        print(f"  {r['take']} {r['rigs']:22s} {r['corr']:4.2f} " + " ".join(f"{r[n]:13.1f}" for n in cols))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
