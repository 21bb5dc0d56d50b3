"""``normalize_layout`` of an earlier commit against the working tree's, interleaved, on one core.

    taskset -c 0 python benchmarks/exp_layout_before_after.py --before 278c2ff

Batched: 200,000 MDS layouts of UIP-noise distances, 5 interleaved repeats (frames/s); one frame: 7 × 2000
calls each (µs per call), as a streamed frame pays it. Checks the two agree on the batch (max abs diff).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

from udp_edge.layout import classical_mds, normalize_layout
from udp_edge.procedural import generate
from udp_edge.synthesis import synthesize

ROOT = Path(__file__).resolve().parents[1]


def _old_layout(rev: str):
    """``udp_edge/layout.py`` as it was at ``rev``, as a module (its relative imports made absolute)."""
    src = subprocess.run(["git", "show", f"{rev}:udp_edge/layout.py"], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout
    mod = types.ModuleType("layout_" + rev)
    sys.modules[mod.__name__] = mod  # dataclasses look their module up
    exec(compile(src.replace("from .", "from udp_edge."), mod.__name__, "exec"), mod.__dict__)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", required=True, help="git revision of the earlier layout.py")
    ap.add_argument("--frames", type=int, default=200_000)
    a = ap.parse_args(argv)
    old = _old_layout(a.before).normalize_layout
    s = synthesize(generate("mix", seconds=a.frames / 60, seed=2), noise="uip", seed=3)
    X = classical_mds(np.nan_to_num(s.dist))
    fns = {"before": old, "after": normalize_layout}
    batch = {k: [] for k in fns}
    for _ in range(5):
        for k, f in fns.items():
            t = time.perf_counter()
            f(X)
            batch[k].append(len(X) / (time.perf_counter() - t))
    one = {k: [] for k in fns}
    for _ in range(7):
        for k, f in fns.items():
            t = time.perf_counter()
            for _ in range(2000):
                f(X[:1])
            one[k].append((time.perf_counter() - t) / 2000 * 1e6)
    (ya, va), (yb, vb) = old(X), normalize_layout(X)
    for k in fns:
        print(f"{k}: batched {np.median(batch[k]):.0f} frames/s ({min(batch[k]):.0f}-{max(batch[k]):.0f}), "
              f"one frame {np.median(one[k]):.1f} us ({min(one[k]):.1f}-{max(one[k]):.1f})")
    print(f"same valid flags: {np.array_equal(va, vb)}, max abs diff on valid frames: {np.abs(ya - yb)[va].max():.2e}")


if __name__ == "__main__":
    main()
