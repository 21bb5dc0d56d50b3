"""Calibrate the bind of rigs whose zero-rotation pose is no pose (CC3's bone-local axes): the constant
per-joint rotation ``A_j`` that takes the rig's world joint rotation to SMPL's, estimated over many takes.

    python -m export.calibrate_rigs [--mocap ../shared/data/mocap] [--out udp_edge/data/rig_bind.json]

Each take's first frame (CMU takes start standing, arms down) gives one estimate of ``A_j`` through
:func:`udp_edge.retarget.reference_globals`; takes that start in another pose disagree with the rest, so the
estimates are combined by a geodesic median (robust to those) instead of one take's first frame. The file
holds quaternions (w, x, y, z) per SMPL joint and each joint's spread over the takes; ``load_motion`` uses it
for these rigs (:data:`udp_edge.retarget.RIG_BIND`). Only rotations derived from the motion are written.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from udp_edge.motion import read_source, source_world  # noqa: E402
from udp_edge.retarget import reference_globals  # noqa: E402
from udp_edge.rotations import angle_between_rotations, geodesic_median, matrix_to_quaternion  # noqa: E402

RIGS = {"cc3": ("cc3_base100", "cc3_rlroot101")}  # RIG_MAPS name -> index.csv skeleton names


def first_frame_binds(mocap: Path, skeletons) -> tuple[np.ndarray, list[int]]:
    """``(C, 24, 3, 3)`` per-take estimates of ``A_j`` (identity where a joint is unmapped) and the mapped joints."""
    rows = [r for r in csv.DictReader(open(mocap / "index.csv", newline="")) if r["skeleton"] in skeletons]
    out, mapped = [], None
    for r in tqdm(rows, desc="takes", disable=not sys.stderr.isatty()):
        clip, _ = read_source(mocap / r["path"])
        G, P, _ = source_world(clip)
        jm = {j: clip.names.index(n) for j, n in clip.smpl_map.items() if n is not None}
        ref = reference_globals(P[0], jm)
        out.append(np.stack([G[0, jm[j]].T @ ref[j] if j in jm else np.eye(3) for j in range(24)]))
        mapped = sorted(jm)
    return np.stack(out), mapped


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mocap", default=str(ROOT.parent / "shared" / "data" / "mocap"))
    ap.add_argument("--out", default=str(ROOT / "udp_edge" / "data" / "rig_bind.json"))
    a = ap.parse_args(argv)
    res = {}
    for rig, skeletons in RIGS.items():
        As, mapped = first_frame_binds(Path(a.mocap), skeletons)
        med = geodesic_median(As)  # (24, 3, 3)
        dev = np.degrees(angle_between_rotations(As, med[None]))
        res[rig] = {"takes": len(As), "from": list(skeletons),
                    "quat_wxyz": {str(j): np.round(matrix_to_quaternion(med[j]), 6).tolist() for j in mapped},
                    "spread_median_deg": {str(j): round(float(np.median(dev[:, j])), 1) for j in mapped}}
        print(rig, len(As), "takes; median spread (deg):", res[rig]["spread_median_deg"])
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print("wrote", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
