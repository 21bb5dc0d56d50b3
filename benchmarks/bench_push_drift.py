"""Does a long stream get slower? One Poser pushed for ``--minutes`` of frames, interleaved frame by frame with
a probe Poser that starts afresh every minute: both see the same machine, so their ratio shows drift of the
code apart from the shared VM's slow phases (which move both alike).

    taskset -c 0,1 python benchmarks/bench_push_drift.py --minutes 10 --json docs/bench/push_drift_2cores.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_soak import looped_motion  # noqa: E402
from udp_edge.poser import Poser, SensorFrame  # noqa: E402
from udp_edge.synthesis import synthesize  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--model", default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    s = synthesize(looped_motion(a.minutes * 60), noise="uip", seed=0)
    long, probe = Poser.load(a.model), Poser.load(a.model)
    T = len(s.acc)
    t_long, t_probe = np.empty(T), np.empty(T)
    for i in range(T):
        if i % 3600 == 0:
            probe.reset()  # the probe is always a stream less than a minute old
        f = SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], i / 60)
        order = (long, probe) if i % 2 else (probe, long)  # alternate who goes first (cache warmth)
        for p in order:
            t0 = time.perf_counter()
            p.push(SensorFrame(f.acc, f.ori, f.dist, f.mask, (i % 3600) / 60 if p is probe else f.t))
            (t_long if p is long else t_probe)[i] = (time.perf_counter() - t0) * 1e3
        if i % 3600 == 3599:
            k = slice(i - 3599, i + 1)
            print(f"minute {i // 3600 + 1}: long p50 {np.median(t_long[k]):.3f} ms, fresh p50 {np.median(t_probe[k]):.3f} ms",
                  flush=True)
    rows = []
    for m in range(T // 3600):
        k = slice(m * 3600, (m + 1) * 3600)
        rows.append({"minute": m + 1, "long_p50_ms": round(float(np.median(t_long[k])), 3),
                     "fresh_p50_ms": round(float(np.median(t_probe[k])), 3),
                     "long_p99_ms": round(float(np.percentile(t_long[k], 99)), 3),
                     "fresh_p99_ms": round(float(np.percentile(t_probe[k], 99)), 3),
                     "ratio_p50": round(float(np.median(t_long[k]) / np.median(t_probe[k])), 3)})
    ratios = [r["ratio_p50"] for r in rows]
    res = {"command": "taskset -c 0,1 python benchmarks/bench_push_drift.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M"), "frames": T, "per_minute": rows,
           "ratio_p50_first_last": [ratios[0], ratios[-1]], "ratio_p50_range": [min(ratios), max(ratios)],
           "ratio_p50_slope_per_h": round(float(np.polyfit(np.arange(len(ratios)) / 60, ratios, 1)[0]), 3)}
    print(json.dumps({k: v for k, v in res.items() if k != "per_minute"}, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
