"""The MAP step's prior per joint (``Poser.load(ori_prior_deg=…)``) and the output refinement's iterations
(``refine_iters``) against JPE, SIP, jitter and the segment-orientation error: a measurement.

    python benchmarks/ori_prior_sweep.py --noise realistic --ori-noise 3 --priors 2,3,5,10,20 [--refine 0,1,2,3] \
        $(cat docs/validation_clips.txt) --index-csv ../shared/data/mocap/index.csv

Sensors synthesized with seed 0 (``--noise`` preset), the guidance told the same noise, as ``udp-edge
evaluate`` does; frame-weighted metrics over the clips, one line per prior and refinement (MODEL_CARD.md).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from root_from_pelvis import sweep_parser, synthesized_clips  # noqa: E402
from udp_edge import Poser  # noqa: E402
from udp_edge.metrics import combine, pose_metrics, segment_orientation_deg  # noqa: E402


def main(argv=None) -> int:
    ap = sweep_parser(__doc__)
    ap.add_argument("--priors", default="2,3,5,10,20", help="comma-separated degrees")
    ap.add_argument("--refine", default=None, help="comma-separated refine_iters (default: the model's)")
    a = ap.parse_args(argv)
    ms, ss = synthesized_clips(a.clips, a.index_csv, a.noise)
    rows = {}
    refines = [None] if a.refine is None else [int(x) for x in a.refine.split(",")]
    for prior in (float(x) for x in a.priors.split(",")):
        for k in refines:
            p = Poser.load(a.model, seed=0, ori_noise=a.ori_noise, uwb_noise=a.noise, ori_prior_deg=prior, refine_iters=k)
            outs = p.estimate_batch([(s.acc, s.ori, s.dist, s.mask) for s in ss], workers=a.workers)
            per = {}
            for c, m, s, o in zip(a.clips, ms, ss, outs):
                per[c] = pose_metrics(o.local_rot, o.translation, m.local_rot, m.root_pos)
                per[c]["segment_ori_err_deg"] = segment_orientation_deg(o.local_rot, s.ori)
            r = combine(per)
            key = str(prior) if a.refine is None else f"{prior}_refine{k}"
            rows[key] = {x: round(r[x], 3) for x in ("JPE_cm", "SIP_deg", "GAE_deg", "jitter_km_s3", "segment_ori_err_deg", "frames")}
            rows[key]["max_clip_JPE_cm"] = round(max(v["JPE_cm"] for v in per.values()), 3)
            print(key, json.dumps(rows[key]), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"command": " ".join(sys.argv), "model": a.model, "noise": a.noise, "ori_noise": a.ori_noise,
                                            "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
