"""Two exports of the same graph, side by side: the fused sampler or the refinement graph of two model folders
called on the same inputs, interleaved, at several batch sizes (one onnxruntime thread, as the runtime's
frame calls).

    git archive 2ac10e4 udp_edge/models/default | tar -x -C /tmp/base      # e.g. the graphs of an older commit
    taskset -c 0,1 python benchmarks/bench_graph_ab.py /tmp/base/udp_edge/models/default udp_edge/models/default \
        --graphs sampler_ddim5_map_int8.onnx map_refine.onnx --batch 1,4 --json docs/bench/graph_ab.json

Per graph and batch: the largest difference of the two graphs' outputs (they compute the same thing, so it
is rounding), then ``--rounds`` rounds of ``--calls`` calls each, the two graphs alternating which goes first;
each round's median call time, and over the rounds the median with min/max, and B/A of the medians.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from results import write_json


def _session(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _rotations(rng, shape) -> np.ndarray:
    q = np.linalg.qr(rng.normal(size=shape + (3, 3)))[0]
    return q * np.sign(np.linalg.det(q))[..., None, None]


def feed(sess, B: int, seed: int = 0) -> dict:
    """Inputs of this project's sampler or refinement graphs for ``B`` streams (one frame each), by input name;
    the denoiser state's size from the graph's own input shapes."""
    rng = np.random.default_rng(seed)
    shapes = {i.name: i.shape for i in sess.get_inputs()}
    if "x_T" in shapes:
        K, layers, _, L = shapes["h0"]
        f = {"x_T": rng.normal(size=(B, 1, 147)), "cond": rng.normal(size=(B, 1, 145)),
             "h0": np.zeros((K, layers, B, L)), "c0": np.zeros((K, layers, B, L)), "dist": rng.random((B, 1, 15)) + 0.3,
             "pmask": np.ones((B, 1, 15)), "damping": np.full((B, 1, 15), 1e-3), "fraction": np.array([0.5]),
             "scale": np.ones(B), "ori": _rotations(rng, (B, 1, 6)), "omask": np.ones((B, 1, 6)),
             "ori_damping": np.full(6, 0.04)}
    elif "xc" in shapes:
        J3 = shapes["xc"][1]
        f = {"x0": rng.normal(size=(B, 147)) * 0.2, "xc": np.zeros((B, J3)), "mean": np.zeros((B, J3)),
             "dist": rng.random((B, 15)) + 0.3, "pmask": np.ones((B, 15)), "damping": np.full((B, 15), 1e-3),
             "ori": _rotations(rng, (B, 6)), "omask": np.ones((B, 6)), "ori_damping": np.full(6, 0.04),
             "scale": np.ones(B), "max_step": np.array([0.35])}
    else:
        raise SystemExit(f"bench_graph_ab: inputs {sorted(shapes)}: not a sampler or refinement graph of this project")
    missing = sorted(set(shapes) - set(f))
    if missing:
        raise SystemExit(f"bench_graph_ab: no test input for {', '.join(missing)}")
    return {k: np.asarray(v, np.float32) for k, v in f.items() if k in shapes}


def compare(a: Path, b: Path, B: int, rounds: int, calls: int) -> dict:
    sess = [_session(a), _session(b)]
    feeds = [feed(s, B) for s in sess]
    outs = [s.run(None, f) for s, f in zip(sess, feeds)]
    diff = max(float(np.abs(x - y).max()) for x, y in zip(*outs))
    med = [[], []]
    for r in range(rounds):
        for i in (0, 1) if r % 2 == 0 else (1, 0):
            t = []
            for _ in range(calls):
                t0 = time.perf_counter()
                sess[i].run(None, feeds[i])
                t.append(time.perf_counter() - t0)
            med[i].append(float(np.median(t)) * 1e3)
    res = {"batch": B, "max_output_diff": diff}
    for i, k in enumerate("AB"):
        res[k] = {"median_ms": round(float(np.median(med[i])), 4), "min_ms": round(min(med[i]), 4),
                  "max_ms": round(max(med[i]), 4)}
    res["B_over_A"] = round(res["B"]["median_ms"] / res["A"]["median_ms"], 3)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="model folder A (the baseline)")
    ap.add_argument("b", type=Path, help="model folder B")
    ap.add_argument("--graphs", nargs="+", default=["sampler_ddim5_map_int8.onnx", "map_refine.onnx"])
    ap.add_argument("--batch", default="1,4", help="batch sizes, comma-separated")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--calls", type=int, default=200, help="calls per round")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    for d in (a.a, a.b):
        for g in a.graphs:
            if not (d / g).is_file():
                print(f"bench_graph_ab: {d / g}: missing", file=sys.stderr)
                return 2
    res = {"command": "taskset -c 0,1 python benchmarks/bench_graph_ab.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M"), "A": str(a.a), "B": str(a.b), "graphs": {}}
    for g in a.graphs:
        res["graphs"][g] = [compare(a.a / g, a.b / g, int(B), a.rounds, a.calls) for B in a.batch.split(",")]
        for r in res["graphs"][g]:
            print(f"{g} batch {r['batch']}: A {r['A']['median_ms']:.3f} ms ({r['A']['min_ms']:.3f}-{r['A']['max_ms']:.3f}), "
                  f"B {r['B']['median_ms']:.3f} ms ({r['B']['min_ms']:.3f}-{r['B']['max_ms']:.3f}), B/A {r['B_over_A']:.3f}, "
                  f"outputs differ by {r['max_output_diff']:.1e}")
    write_json(res, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
