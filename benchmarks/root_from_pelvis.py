"""Should the root orientation come straight from the pelvis tag? A measurement, not a test.

    python benchmarks/root_from_pelvis.py $(cat docs/validation_clips.txt) --index-csv ../shared/data/mocap/index.csv \
        --json docs/eval/root_from_pelvis.json

For each sensor-noise preset (clean, realistic) and guidance (distances only, orientation-aware with
``--ori-noise``), the Poser's poses are scored as they come and with the root's rotation replaced by the
pelvis tag's measured orientation (held over frames where the tag is missing): JPE, SIP, GAE and the root's
angle to the true pelvis rotation, frame-weighted over the clips. (JPE, SIP and GAE are taken relative to the
root as the paper's metrics are, so only ``root_err_deg`` can tell the two apart.)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from udp_edge import Poser  # noqa: E402
from udp_edge.layout import forward_fill  # noqa: E402
from udp_edge.metrics import combine, pose_metrics, segment_orientation_deg  # noqa: E402
from udp_edge.motion import index_fps, load_motion  # noqa: E402
from udp_edge.placement import DEFAULT_PLACEMENT  # noqa: E402
from udp_edge.rotations import angle_between_rotations  # noqa: E402
from udp_edge.synthesis import synthesize  # noqa: E402

PELVIS_TAG = list(DEFAULT_PLACEMENT.joints).index(0)


def synthesized_clips(clips, index_csv, noise: str, seed: int = 0):
    """The clips' motions (true frame rates from ``index_csv``) and their sensors synthesized with ``noise``
    and ``seed``, as ``udp-edge evaluate`` makes them -> ``(motions, sensor sequences)``."""
    motions = [load_motion(c, source_fps=index_fps(c, index_csv) if index_csv else None) for c in clips]
    return motions, [synthesize(m, noise=None if noise == "clean" else noise, seed=seed) for m in motions]


SCORE_KEYS = ["JPE_cm", "SIP_deg", "jitter_km_s3", "segment_ori_err_deg"]


def weighted_scores(motions, sens, outs, locs) -> dict:
    """JPE, SIP, jitter and segment-orientation error of each clip's local rotations ``locs`` (the outputs'
    translations), weighted by the clips' frames -> ``{key: value}`` (rounded to 3 decimals)."""
    w = np.array([len(m.local_rot) for m in motions], float)
    rows = []
    for m, s, o, loc in zip(motions, sens, outs, locs):
        r = pose_metrics(loc, o.translation, m.local_rot, m.root_pos)
        rows.append([r["JPE_cm"], r["SIP_deg"], r["jitter_km_s3"], segment_orientation_deg(loc, s.ori)])
    return dict(zip(SCORE_KEYS, (w / w.sum() @ np.array(rows)).round(3).tolist()))


def sweep_parser(doc: str, workers: int = 1) -> argparse.ArgumentParser:
    """The options the guidance sweeps share: clips, ``--index-csv``, ``--model``, ``--noise`` (synthesized and
    expected), ``--ori-noise`` (degrees), ``--workers``, ``--json``; each adds its own."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("clips", nargs="+")
    ap.add_argument("--index-csv", default=None)
    ap.add_argument("--model", default=None, help="model directory (default: the packaged model)")
    ap.add_argument("--noise", default="realistic")
    ap.add_argument("--ori-noise", type=float, default=3.0)
    ap.add_argument("--workers", type=int, default=workers)
    ap.add_argument("--json", default=None)
    return ap


def _held(ori: np.ndarray) -> np.ndarray:
    """``ori (T, 3, 3)`` with NaN frames replaced by the last valid one (identity before the first)."""
    return forward_fill(ori, np.broadcast_to(np.all(np.isfinite(ori), (-1, -2))[:, None, None], ori.shape), np.eye(3))


def score(clips, index_csv, noise: str, ori_noise, seed: int = 0) -> dict:
    poser = Poser.load(None, seed=seed, ori_noise=ori_noise, uwb_noise=noise)  # guidance told the noise, as evaluate
    motions, sens = synthesized_clips(clips, index_csv, noise, seed)
    outs = poser.estimate_batch([(s.acc, s.ori, s.dist, s.mask) for s in sens], workers=1)
    res = {"as_sampled": {}, "root_from_pelvis_tag": {}}
    for c, m, s, o in zip(clips, motions, sens, outs):
        for key, local in (("as_sampled", o.local_rot),
                           ("root_from_pelvis_tag", np.concatenate([_held(s.ori[:, PELVIS_TAG])[:, None], o.local_rot[:, 1:]], 1))):
            r = pose_metrics(local, o.translation, m.local_rot, m.root_pos)
            r["root_err_deg"] = float(np.degrees(angle_between_rotations(local[:, 0], m.local_rot[:, 0])).mean())
            res[key][c] = r
    return {k: {m: round(v, 4) for m, v in combine(v).items() if m in ("JPE_cm", "SIP_deg", "GAE_deg", "root_err_deg", "frames")}
            for k, v in res.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clips", nargs="+")
    ap.add_argument("--index-csv", default=None)
    ap.add_argument("--ori-noise", type=float, default=3.0, help="degrees for the orientation-aware rows")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    out = {}
    for noise in ("clean", "realistic"):
        for guid, on in (("distances", "off"), (f"ori{a.ori_noise:g}", a.ori_noise)):
            out[f"{noise}/{guid}"] = row = score(a.clips, a.index_csv, noise, on)
            print(f"{noise}/{guid}", json.dumps(row), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"command": " ".join(sys.argv), "rows": out}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
