"""Spatial layout throughput: MDS + canonical normalization of (T, 6, 6) distances, frames/s.

    taskset -c 0,1 python benchmarks/bench_layout.py --threads 2
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from udp_edge.layout import canonical_layouts, spatial_layout
from udp_edge.procedural import generate
from udp_edge.synthesis import synthesize


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    s = synthesize(generate("mix", seconds=60, seed=1), noise="uip", seed=0)
    D = np.tile(s.dist, (a.frames // len(s) + 1, 1, 1))[: a.frames]
    D = np.where(np.isfinite(D), D, 0.0)
    res = {}
    for name, fn in {"mds_normalize": lambda: canonical_layouts(D, a.threads),
                     "full_spatial_layout_1thread": lambda: spatial_layout(D)}.items():
        r = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            fn()
            r.append(a.frames / (time.perf_counter() - t))
        res[name] = {"frames_per_s_median": float(np.median(r)), "min": float(min(r)), "max": float(max(r))}
    res["threads"] = a.threads
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
