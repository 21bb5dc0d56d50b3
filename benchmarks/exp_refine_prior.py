"""How tight should the output refinement's prior be? A measurement, not a test.

    python benchmarks/exp_refine_prior.py $(cat docs/validation_clips.txt) --index-csv ../shared/data/mocap/index.csv \
        --noise realistic --ori-noise 3 --priors 3,5,10 [--model DIR] --json docs/eval/experiments/refine_prior_<split>.json

The clips are estimated once without refinement (``refine_iters=0``, the manifest's sampler prior), then each
pose is refined by ``map_guidance.refine`` (2 iterations) with each prior ``σ_p`` in turn: the Poser's own
refinement uses the sampler's prior (``ori_prior_deg``); this shows what a separate one would do.
Frame-weighted JPE, SIP, jitter and segment-orientation error over the clips.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from root_from_pelvis import sweep_parser, synthesized_clips, weighted_scores  # noqa: E402
from udp_edge import Poser  # noqa: E402
from udp_edge.map_guidance import refine  # noqa: E402


def main(argv=None) -> int:
    ap = sweep_parser(__doc__, workers=2)
    ap.add_argument("--priors", default="3,5,10", help="comma-separated degrees of the refinement's prior")
    ap.add_argument("--iters", type=int, default=2)
    a = ap.parse_args(argv)
    motions, sens = synthesized_clips(a.clips, a.index_csv, a.noise)
    p = Poser.load(a.model, ori_noise=a.ori_noise, uwb_noise=a.noise, refine_iters=0)
    outs = p.estimate_batch([(s.acc, s.ori, s.dist, s.mask) for s in sens], workers=a.workers)
    res = {"command": " ".join(sys.argv), "noise": a.noise, "model": a.model, "sampler_prior_deg": float(np.degrees(p.ori_prior)),
           "rows": {}}
    for prior in [None] + [float(x) for x in a.priors.split(",")]:
        locs = [o.local_rot if prior is None else refine(o.local_rot, o.translation, s.dist, s.mask, s.ori, p._pair_sigma,
                                                         p.ori_noise, np.deg2rad(prior), a.iters, p.skeleton.offsets, p.placement)
                for s, o in zip(sens, outs)]
        key = "unrefined" if prior is None else f"prior_{prior:g}"
        res["rows"][key] = weighted_scores(motions, sens, outs, locs)
        print(key, res["rows"][key], flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
