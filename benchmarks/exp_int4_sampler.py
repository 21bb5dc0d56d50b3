"""Experiment (not shipped): the `paper`-size 8-bit sampler graph with its cell products re-packed to 4 bits.

    taskset -c 0,1 python benchmarks/exp_int4_sampler.py
    python benchmarks/exp_int4_sampler.py --copy udp_edge/models/default --out /tmp/edge_int4   # then udp-edge evaluate --model

Speed only, on untrained weights: whether 4-bit ``MatMulNBits`` (half the weight bytes per frame) would close
the paper-size streaming compute gap. Accuracy would have to be measured on a trained model before any use.
The 8-bit blocks are dequantized and re-packed by ``pack_matmul_nbits(..., bits=4)`` (blocks of 32).
"""
from __future__ import annotations

import time

import numpy as np
import onnx
from onnx import numpy_helper

from bench_poser import export_untrained
from export.sampler_graph import pack_matmul_nbits


def to_int4(src: str, dst: str) -> None:
    m = onnx.load(src)
    inits = {i.name: i for i in m.graph.initializer}
    done = set()
    for n in m.graph.node:
        if n.op_type != "MatMulNBits":
            continue
        b, s = n.input[1], n.input[2]
        if b not in done:
            K = next(a.i for a in n.attribute if a.name == "K")
            q = numpy_helper.to_array(inits[b]).astype(np.float32) - 128.0
            w = q * numpy_helper.to_array(inits[s]).reshape(q.shape[:2])[..., None]  # (N, blocks, 32)
            p4, s4 = pack_matmul_nbits(w.reshape(len(w), -1)[:, :K].T, bits=4)
            inits[b].CopyFrom(numpy_helper.from_array(p4, b))
            inits[s].CopyFrom(numpy_helper.from_array(s4, s))
            done.add(b)
        for a in n.attribute:
            if a.name == "bits":
                a.i = 4
    onnx.save(m, dst)


def copy_model(src_dir: str, out_dir: str) -> None:
    """A copy of an exported model directory whose 8-bit sampler is re-packed to 4 bits (manifest sha256 updated)."""
    import json
    import shutil
    from pathlib import Path

    from udp_edge.model import _sha256

    out = Path(out_dir)
    shutil.copytree(src_dir, out, dirs_exist_ok=True)
    man = json.loads((out / "manifest.json").read_text())
    for e in man["samplers"]:
        if e.get("lstm_weights") == "int8":
            to_int4(str(Path(src_dir) / e["graph"]), str(out / e["graph"]))
            man["graphs"][e["graph"]]["sha256"] = _sha256(out / e["graph"])
    (out / "manifest.json").write_text(json.dumps(man, indent=1))


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--copy", default=None, help="model directory to copy with a 4-bit sampler (instead of timing)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.copy:
        copy_model(a.copy, a.out)
        return
    _, d = export_untrained("paper")
    src = str(d / "sampler_ddim5_int8.onnx")
    dst = src.replace("int8", "int4")
    to_int4(src, dst)
    from udp_edge.model import _open, _options

    sess = {k: _open(p, _options(1)) for k, p in (("int8", src), ("int4", dst))}  # the runtime's session settings
    h = sess["int8"].get_inputs()[2].shape
    hd = np.zeros((5, h[1], 1, h[3]), np.float32)
    rng = np.random.default_rng(0)
    feed = {"x_T": rng.standard_normal((1, 1, 147), np.float32), "cond": rng.standard_normal((1, 1, 145), np.float32),
            "h0": hd, "c0": hd, "dist": (rng.random((1, 1, 15)) + 0.3).astype(np.float32),
            "pmask": np.ones((1, 1, 15), np.float32), "damping": np.full((1, 1, 15), 1e-3, np.float32),
            "fraction": np.array([0.5], np.float32), "scale": np.ones(1, np.float32)}
    res = {k: [] for k in sess}
    for _ in range(7):  # interleaved
        for k, s in sess.items():
            t = time.perf_counter()
            for _ in range(200):
                s.run(None, feed)
            res[k].append((time.perf_counter() - t) / 200 * 1e3)
    for k, v in res.items():
        print(f"{k}: sampler call {np.median(v):.3f} ms median ({min(v):.3f}-{max(v):.3f}), 7 x 200 calls, 1 thread")


if __name__ == "__main__":
    main()
