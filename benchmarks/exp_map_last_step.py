"""Must the MAP step (distances + orientations) run at every guided DDIM step? A measurement, not a test.

    python benchmarks/exp_map_last_step.py $(cat docs/validation_clips.txt) --index-csv ../shared/data/mocap/index.csv \
        --noise realistic --json docs/eval/experiments/map_last_step_realistic.json

The Poser's guidance expects the UWB noise the sensors are synthesized with (``--noise``), as ``udp-edge
evaluate`` does (BENCHMARKS.md's validation figures of 2026-12-23 predate this: guidance expecting ``uip``).
``all``: the default, the MAP step at each of DDIM-5's three guided steps; ``last``: the distance Gauss–Newton
step (the distances-only guidance) at the first two and the MAP step at the last only, which would spend one
MAP correction per frame instead of three in the fused graph (BENCHMARKS.md, streaming). Both through the
Poser's per-step loop (``fused=False``) with the packaged model and its manifest's guidance settings;
frame-weighted means over the clips.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from root_from_pelvis import synthesized_clips  # noqa: E402
from tqdm import tqdm  # noqa: E402

from udp_edge import Poser  # noqa: E402
from udp_edge.cli import _ori_noise_arg  # noqa: E402
from udp_edge.diffusion import ddim_step  # noqa: E402
from udp_edge.map_guidance import map_step  # noqa: E402
from udp_edge.metrics import pose_metrics, segment_orientation_deg  # noqa: E402


class _Variant(Poser):
    """The Poser's DDIM loop; ``last_only``: the MAP step at the last guided step only."""

    last_only = False

    def _sample_steps(self, noise, cond, dist, m, ori=None):
        st, model, sch = self._st, self.model, self.model.schedule
        x = noise[:, 0]
        K = len(self.timesteps)
        guided = [k for k, t in enumerate(self.timesteps) if self.guidance > 0 and t <= self.guidance_start]
        for k, t in enumerate(self.timesteps):
            x0, st.den_h[k], st.den_c[k] = model.run_denoiser(x[None], cond[None], [t], st.den_h[k], st.den_c[k])
            x0 = x0[0].astype(np.float64)
            if k in guided and (not self.last_only or k == guided[-1]):
                x0 = map_step(x0, dist, m, ori, self._pair_sigma, self.ori_noise, self.ori_prior,
                              self.skeleton.offsets, self.placement, fraction=self.guidance)
            elif k in guided:
                x0 = x0 + self.guidance * self._guidance(x0, dist, m)
            x = ddim_step(sch, x, x0, int(t), int(self.timesteps[k + 1]) if k + 1 < K else -1)
        return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clips", nargs="+")
    ap.add_argument("--index-csv", default=None)
    ap.add_argument("--noise", default="realistic", help="clean | uip | realistic (synthesized sensors, seed 0)")
    ap.add_argument("--model", default=None, help="model folder (default: the packaged one)")
    ap.add_argument("--ori-noise", type=_ori_noise_arg, default=None, metavar="DEG|D1,..,D6",
                    help="the orientation noise the guidance expects (default: the model's)")
    ap.add_argument("--variant", choices=("all", "last", "both"), default="both",
                    help="which to run (one each in two processes uses both cores)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    out = {"command": " ".join(sys.argv), "noise": a.noise, "clips": len(a.clips), "model": a.model,
           "ori_noise": a.ori_noise}
    motions, sensors = synthesized_clips(a.clips, a.index_csv, a.noise)  # loaded once for both variants
    variants = (("all", False), ("last", True)) if a.variant == "both" else ((a.variant, a.variant == "last"),)
    for name, last in variants:
        rows, n = [], []
        for mo, s in tqdm(list(zip(motions, sensors)), desc=name, unit="clip"):
            # the guidance expects the noise the sensors were synthesized with, as `udp-edge evaluate` does
            p = _Variant.load(a.model, fused=False, uwb_noise=a.noise,
                              **({} if a.ori_noise is None else {"ori_noise": a.ori_noise}))
            p.last_only = last
            o = p.estimate(s.acc, s.ori, s.dist, s.mask)
            r = pose_metrics(o.local_rot, o.translation, mo.local_rot, mo.root_pos)
            rows.append([r["JPE_cm"], r["SIP_deg"], r["jitter_km_s3"], segment_orientation_deg(o.local_rot, s.ori)])
            n.append(len(mo.local_rot))
        w = np.array(n, float) / sum(n)
        out[name] = dict(zip(["JPE_cm", "SIP_deg", "jitter_km_s3", "segment_ori_err_deg"], (w @ np.array(rows)).round(3).tolist()))
        out[name + "_per_clip_JPE_cm"] = [round(r[0], 3) for r in rows]
        print(name, out[name], flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
