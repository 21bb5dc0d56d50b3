"""Is a setting better or worse than a baseline, beyond the evaluation's own spread? Paired per-clip differences
of ``udp-edge evaluate`` JSON files (the same clips, the same seeds), over several seeds.

    python benchmarks/paired_eval.py --base docs/eval/headset/clean_seed{0,1,2,3,4}.json \
        --variant docs/eval/headset/clean_headset_seed{0,1,2,3,4}.json --json docs/eval/headset/clean_paired.json

A sampled pose depends on every input through the diffusion's noise, so one run of a split moves by a few
tenths of a percent when any input moves (one clip can move by 25 %); a difference of that size between two
runs says nothing by itself. For each metric: the frame-weighted mean of the per-clip differences (variant −
base) over every clip of every seed, its standard error over the clips (each clip's difference averaged over
the seeds first, so that a clip counts once), how many clips are worse, and the relative change.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

METRICS = ("JPE_cm", "SIP_deg", "segment_ori_err_deg", "jitter_km_s3", "TE2_m")


def _clips(path: str) -> dict:
    try:
        return json.loads(Path(path).read_text())["clips"]
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"paired_eval: {path}: not an evaluate JSON with 'clips' ({e})") from None


def paired(bases: list, variants: list, metrics=METRICS) -> dict:
    """``bases`` / ``variants``: per seed, ``{clip: {metric: value, 'frames': n}}`` -> per metric the paired
    statistics (see the module docstring)."""
    if len(bases) != len(variants) or not bases:
        raise ValueError(f"expected as many variant files as base files, got {len(variants)} and {len(bases)}")
    names = sorted(bases[0])
    for k, (b, v) in enumerate(zip(bases, variants)):
        if sorted(b) != names or sorted(v) != names:
            raise ValueError(f"seed file {k}: the base and variant files must hold the same clips as the first base")
    frames = np.array([bases[0][n]["frames"] for n in names], float)
    out = {"clips": len(names), "seeds": len(bases)}
    for key in metrics:
        # (seeds, clips); a metric a clip cannot have (TE@2m of a clip that walks less than 2 m: null) is left out
        base = np.array([[np.nan if b[n][key] is None else b[n][key] for n in names] for b in bases], float)
        var = np.array([[np.nan if v[n][key] is None else v[n][key] for n in names] for v in variants], float)
        ok = np.all(np.isfinite(base) & np.isfinite(var), 0)
        base, var = base[:, ok], var[:, ok]
        w = frames[ok] / frames[ok].sum()
        d = (var - base).mean(0)  # each clip's difference, averaged over the seeds
        mean = float(w @ d)
        se = float(np.sqrt(np.sum(w**2 * (d - mean) ** 2)))
        ref = float(w @ base.mean(0))
        out[key] = {"base": round(ref, 4), "variant": round(ref + mean, 4), "diff": round(mean, 4), "se": round(se, 4),
                    "diff_over_se": round(mean / se, 2) if se > 0 else None,
                    "relative_pct": round(100 * mean / ref, 2) if ref else None,
                    "clips": int(ok.sum()), "clips_worse": int((d > 0).sum()),
                    "per_seed_diff": [round(float(w @ (vv - bb)), 4) for bb, vv in zip(base, var)]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", nargs="+", required=True, help="evaluate JSON of the baseline, one per seed")
    ap.add_argument("--variant", nargs="+", required=True, help="evaluate JSON of the setting, same seeds in the same order")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    try:
        res = paired([_clips(p) for p in a.base], [_clips(p) for p in a.variant])
    except ValueError as e:
        print(f"paired_eval: {e}", file=sys.stderr)
        return 2
    res["command"] = "python benchmarks/paired_eval.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print(f"{res['clips']} clips x {res['seeds']} seeds; variant - base (se over clips)")
    for key in METRICS:
        r = res[key]
        print(f"  {key:22s} {r['base']:9.4f} -> {r['variant']:9.4f}  diff {r['diff']:+.4f} ± {r['se']:.4f} "
              f"({r['relative_pct']:+.2f} %), {r['clips_worse']} of {r['clips']} clips worse")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
