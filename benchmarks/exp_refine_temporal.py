"""Should a stream's refinement remember its previous correction? A measurement, not a test.

    python benchmarks/exp_refine_temporal.py $(cat docs/unseen_clips.txt) --index-csv ../shared/data/mocap/index.csv \
        --model runs/unseen_base/model --noise uip --ori-noise 3 --sigma-t 1,2,4 --json docs/eval/experiments/refine_temporal_<noise>.json

The clips are estimated once without refinement (``refine_iters=0``), then each pose is refined by
``map_guidance.refine`` (``--iters``, with each ``--prior-deg``, within the model's trust region): frame by frame on its own (the Poser's refinement today), and with
the second prior ``x ~ N(x_prev, σ_t²)`` on the previous frame's correction, for each ``σ_t`` (degrees)
in turn, frames in time order (all clips advanced together). Frame-weighted JPE, SIP, jitter and
segment-orientation error over the clips.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from root_from_pelvis import sweep_parser, synthesized_clips, weighted_scores  # noqa: E402
from udp_edge import Poser  # noqa: E402
from udp_edge.map_guidance import refine  # noqa: E402


def refine_in_time(p: Poser, outs, sens, prior: float, sigma_t: float | None, iters: int) -> list:
    """Each clip's refined local rotations ``(T, 24, 3, 3)`` with the refinement's prior ``prior`` (rad); with
    ``sigma_t`` (rad) frame after frame, each frame's prior centred on the clip's previous correction (the
    clips still running advanced as one batch)."""
    args = (p._pair_sigma, p.ori_noise, prior, iters, p.skeleton.offsets, p.placement)
    if sigma_t is None:
        return [refine(o.local_rot, o.translation, s.dist, s.mask, s.ori, *args, max_step=p.refine_max_step)
                for o, s in zip(outs, sens)]
    res = [np.empty_like(o.local_rot) for o in outs]
    prev = [np.zeros(72) for _ in outs]
    for t in tqdm(range(max(len(o.local_rot) for o in outs)), desc=f"sigma_t {np.degrees(sigma_t):g} deg", leave=False):
        live = [i for i, o in enumerate(outs) if t < len(o.local_rot)]
        R, x = refine(np.stack([outs[i].local_rot[t] for i in live]), np.stack([outs[i].translation[t] for i in live]),
                      np.stack([sens[i].dist[t] for i in live]), np.stack([sens[i].mask[t] for i in live]),
                      np.stack([sens[i].ori[t] for i in live]), *args, prev=np.stack([prev[i] for i in live]),
                      sigma_t=sigma_t, return_correction=True, max_step=p.refine_max_step)
        for k, i in enumerate(live):
            res[i][t], prev[i] = R[k], x[k]
    return res


def main(argv=None) -> int:
    ap = sweep_parser(__doc__, workers=2)
    ap.add_argument("--sigma-t", default="1,2,4", help="comma-separated degrees of the prior on the previous correction")
    ap.add_argument("--iters", default="2", help="comma-separated Gauss-Newton iterations")
    ap.add_argument("--prior-deg", default=None, help="comma-separated degrees of the refinement's own prior "
                    "(default: the sampler's, ori_prior_deg)")
    a = ap.parse_args(argv)
    motions, sens = synthesized_clips(a.clips, a.index_csv, a.noise)
    p = Poser.load(a.model, ori_noise=a.ori_noise, uwb_noise=a.noise, refine_iters=0)
    outs = p.estimate_batch([(s.acc, s.ori, s.dist, s.mask) for s in sens], workers=a.workers)
    res = {"command": " ".join(sys.argv), "noise": a.noise, "model": a.model, "ori_noise_deg": a.ori_noise,
           "sampler_prior_deg": float(np.degrees(p.ori_prior)), "rows": {}}
    runs = [("unrefined", None, None)] + [
        (st, int(it), pr) for it in a.iters.split(",") for pr in (a.prior_deg or f"{np.degrees(p.ori_prior):g}").split(",")
        for st in ["per_frame"] + [float(x) for x in a.sigma_t.split(",")]]
    for st, it, pr in runs:  # pr: the refinement's prior only (the clips were sampled with the manifest's)
        locs = ([o.local_rot for o in outs] if st == "unrefined"
                else refine_in_time(p, outs, sens, np.deg2rad(float(pr)), None if st == "per_frame" else np.deg2rad(st), it))
        key = st if isinstance(st, str) else f"sigma_t_{st:g}"
        key = key if pr is None else f"{key}_prior_{pr}_iters_{it}"
        res["rows"][key] = weighted_scores(motions, sens, outs, locs)
        print(key, res["rows"][key], flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
