"""What an idle gap before a call costs: one streamed frame (``Poser.push``) and its fused sampler call alone,
back to back and after 2 or 16 ms (one 60 Hz frame period) of sleeping or busy-waiting.

    taskset -c 0,1 python benchmarks/bench_idle_gap.py [--model DIR] [--calls 300] [--json out.json]

Explains the gap between back-to-back streaming numbers and a live 60 Hz stream (``bench_poser.py``'s
``_paced`` rows): the call is the same, only the time since the previous one differs. If a busy-wait gap
costs as much as a sleeping one, the caller's own idling is not the cause: the weights and code were evicted
from the core's caches in the meantime (on a shared VM, by whatever else runs on that core).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bench_poser import sampler_replay
from udp_edge.poser import Poser, SensorFrame
from udp_edge.procedural import generate
from udp_edge.synthesis import synthesize

GAPS = (("back_to_back", 0.0, "sleep"), ("sleep_2ms", 0.002, "sleep"), ("sleep_16ms", 0.016, "sleep"),
        ("busy_16ms", 0.016, "busy"))


def _wait(gap: float, how: str) -> None:
    if how == "sleep":
        time.sleep(gap)
    else:
        end = time.perf_counter() + gap
        while time.perf_counter() < end:
            pass


def measure(model_dir=None, calls: int = 300, rounds: int = 3) -> dict:
    """Per setting: median / p99 ms over ``rounds`` interleaved rounds of ``calls`` calls each."""
    p = Poser.load(model_dir, threads=2)
    seq = synthesize(generate("mix", seconds=12, seed=3), noise="uip", seed=1)
    frames = [SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i]) for i in range(len(seq.acc))]
    feed = sampler_replay(p, seq)  # the sampler call of the 10th frame, replayed with the same inputs
    out = {k: {"push": [], "sampler_call": []} for k, _, _ in GAPS}
    for _ in range(rounds):
        for key, gap, how in GAPS:
            p.reset()
            for i in range(calls):
                _wait(gap, how)
                t = time.perf_counter()
                p.push(frames[i % len(frames)])
                out[key]["push"].append((time.perf_counter() - t) * 1e3)
            for _ in range(calls):
                _wait(gap, how)
                t = time.perf_counter()
                p.model.run_sampler(*feed)
                out[key]["sampler_call"].append((time.perf_counter() - t) * 1e3)
    return {k: {what: {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "calls": len(v)}
                for what, v in d.items()} for k, d in out.items()}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None, help="model directory (default: the packaged model)")
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    res = measure(a.model, a.calls)
    for k, d in res.items():
        print(f"{k:14s} push {d['push']['median_ms']:.2f} ms (p99 {d['push']['p99_ms']:.2f})   "
              f"sampler call {d['sampler_call']['median_ms']:.2f} ms (p99 {d['sampler_call']['p99_ms']:.2f})")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
