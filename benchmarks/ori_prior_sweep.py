"""The MAP step's prior per joint (``Poser.load(ori_prior_deg=…)``) against JPE, SIP and jitter: a measurement.

    python benchmarks/ori_prior_sweep.py --noise realistic --ori-noise 3 --priors 2,3,5,10,20 \
        $(cat docs/validation_clips.txt) --index-csv ../shared/data/mocap/index.csv

Sensors synthesized with seed 0 (``--noise`` preset), the guidance told the same noise, as ``udp-edge
evaluate`` does; frame-weighted metrics over the clips, one line per prior (MODEL_CARD.md).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from root_from_pelvis import synthesized_clips  # noqa: E402
from udp_edge import Poser  # noqa: E402
from udp_edge.metrics import combine, pose_metrics  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clips", nargs="+")
    ap.add_argument("--index-csv", default=None)
    ap.add_argument("--model", default=None, help="model directory (default: the packaged model)")
    ap.add_argument("--noise", default="realistic")
    ap.add_argument("--ori-noise", type=float, default=3.0)
    ap.add_argument("--priors", default="2,3,5,10,20", help="comma-separated degrees")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    ms, ss = synthesized_clips(a.clips, a.index_csv, a.noise)
    rows = {}
    for prior in (float(x) for x in a.priors.split(",")):
        p = Poser.load(a.model, seed=0, ori_noise=a.ori_noise, uwb_noise=a.noise, ori_prior_deg=prior)
        outs = p.estimate_batch([(s.acc, s.ori, s.dist, s.mask) for s in ss], workers=1)
        r = combine({c: pose_metrics(o.local_rot, o.translation, m.local_rot, m.root_pos) for c, m, o in zip(a.clips, ms, outs)})
        rows[prior] = {k: round(r[k], 3) for k in ("JPE_cm", "SIP_deg", "GAE_deg", "jitter_km_s3", "frames")}
        print(prior, json.dumps(rows[prior]), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"command": " ".join(sys.argv), "model": a.model, "noise": a.noise, "ori_noise": a.ori_noise,
                                            "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
