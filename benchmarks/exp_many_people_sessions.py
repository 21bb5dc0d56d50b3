"""Where a 4-person ``push_many`` tick goes, and onnxruntime session settings for it, side by side.

    taskset -c 0,1 python benchmarks/exp_many_people_sessions.py --seconds 15 --json docs/bench/many_people_sessions.json

Two parts, on the packaged model, people fed the sample motion (``uip`` noise), all starting together:

* ``breakdown``: ticks back to back, each graph call and each numpy stage of the tick timed (the model's
  ``run_*`` methods and the poser's stage functions wrapped), per tick.
* ``ways``: the same live 60 Hz tick (as ``bench_many_people.py``) under session settings, the ways
  alternating in blocks of one second: ``default`` (one intra-op thread, the SDK's), ``threads2``
  (``PoseModel.load(threads=2)``: batched calls on two threads that sleep between nodes), ``threads2_spin``
  (two threads that spin between a call's nodes and stop when it returns, as the SDK's ``frame_threads``
  sessions), ``fp32`` (``precision='fp32'``: the float32 graphs, whose LSTM products need no int8 packing).

An experiment: these settings were tried for issue 17's 4-person p99 (BENCHMARKS.md), none is the default.
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import udp_edge.model as model_mod  # noqa: E402
import udp_edge.pose_model as pose_model_mod  # noqa: E402
import udp_edge.poser as poser_mod  # noqa: E402
from udp_edge import SAMPLE_MOTION, SensorFrame, load_motion, synthesize  # noqa: E402
from udp_edge.pose_model import PoseModel  # noqa: E402
from results import write_json  # noqa: E402

STAGES = ("_prepare_streams", "_inputs_frames", "_sample_streams", "_finish_streams", "_refine_streams")
GRAPH_CALLS = ("run_estimator", "run_sampler", "run_refine", "run_prefix")


def _frames(tags, i: int, t: float) -> list:
    return [SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], t) for s in tags]


def breakdown(tags, ticks: int) -> dict:
    """Per-tick milliseconds of each graph call and stage, ticks back to back (after 200 untimed)."""
    model = PoseModel.load()
    spent = collections.defaultdict(float)

    def timed(owner, name):
        orig = getattr(owner, name)

        def wrap(*a, **k):
            t0 = time.perf_counter()
            try:
                return orig(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0
        setattr(owner, name, wrap)
        return orig

    saved = {n: timed(model.ort, n) for n in GRAPH_CALLS}
    saved_stages = {n: timed(poser_mod, n) for n in STAGES}
    for n in ("_prepare_streams", "_sample_streams", "_finish_streams"):  # pose_model imported them by name
        setattr(pose_model_mod, n, getattr(poser_mod, n))
    try:
        streams = [model.create_stream(seed=k) for k in range(len(tags))]
        T, total = len(tags[0].acc), []
        for f in range(200 + ticks):
            if f == 200:
                spent.clear()
            t0 = time.perf_counter()
            model.push_many(streams, _frames(tags, f % T, f / 60))
            if f >= 200:
                total.append(time.perf_counter() - t0)
    finally:
        for n, orig in saved_stages.items():
            setattr(poser_mod, n, orig)
            if hasattr(pose_model_mod, n):
                setattr(pose_model_mod, n, orig)
        for n in saved:
            delattr(model.ort, n)  # the instance attribute: the class's method shows through again
    out = {"tick_p50_ms": round(float(np.median(total)) * 1e3, 3), "tick_mean_ms": round(float(np.mean(total)) * 1e3, 3)}
    out.update({f"{n}_ms_per_tick": round(spent[n] / ticks * 1e3, 3) for n in GRAPH_CALLS + STAGES})
    graphs = sum(spent[n] for n in GRAPH_CALLS) / ticks * 1e3
    out["graphs_ms_per_tick"], out["numpy_and_python_ms_per_tick"] = round(graphs, 3), round(out["tick_mean_ms"] - graphs, 3)
    return out


def _spinning_options(threads: int, frame: bool = False):
    return _plain_options(threads, frame=True)  # every session with threads > 1 spins within a call


_plain_options = model_mod._options


def load_ways() -> dict:
    ways = {"default": PoseModel.load(), "threads2": PoseModel.load(threads=2), "fp32": PoseModel.load(precision="fp32")}
    model_mod._options = _spinning_options
    try:
        ways["threads2_spin"] = PoseModel.load(threads=2)
    finally:
        model_mod._options = _plain_options
    return ways


def live(tags, seconds: int) -> dict:
    models = load_ways()
    streams = {w: [m.create_stream(seed=k) for k in range(len(tags))] for w, m in models.items()}
    order, T = list(models), len(tags[0].acc)
    frame = dict.fromkeys(models, 0)
    blocks = {w: [] for w in models}
    for b in range(len(order) * (seconds + 1)):
        w = order[b % len(order)]
        block, start = [], time.perf_counter()
        for j in range(60):
            time.sleep(max(0.0, start + j / 60 - time.perf_counter()))  # live pace
            frames = _frames(tags, frame[w] % T, frame[w] / 60)
            t0 = time.perf_counter()
            models[w].push_many(streams[w], frames)
            block.append((time.perf_counter() - t0) * 1e3)
            frame[w] += 1
        if b >= len(order):  # each way's first block warms it up
            blocks[w].append(block)
    out = {}
    for w, bl in blocks.items():
        arr = np.array(bl)
        out[w] = {"p50_ms": round(float(np.median(arr)), 3), "p99_ms": round(float(np.percentile(arr, 99)), 3),
                  "block_p50_min_max": [round(float(np.median(arr, 1).min()), 3), round(float(np.median(arr, 1).max()), 3)],
                  "max_ms": round(float(arr.max()), 3)}
    for w in blocks:
        out[w]["vs_default_p50"] = round(out[w]["p50_ms"] / out["default"]["p50_ms"], 3)
        out[w]["vs_default_p99"] = round(out[w]["p99_ms"] / out["default"]["p99_ms"], 3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--people", type=int, default=4)
    ap.add_argument("--seconds", type=int, default=15, help="timed seconds per way at the live pace")
    ap.add_argument("--ticks", type=int, default=800, help="back-to-back ticks of the breakdown")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    m = load_motion(SAMPLE_MOTION)
    tags = [synthesize(m, noise="uip", seed=k) for k in range(a.people)]
    res = {"command": "taskset -c 0,1 python benchmarks/exp_many_people_sessions.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M"), "people": a.people,
           "breakdown": breakdown(tags, a.ticks), "ways": live(tags, a.seconds)}
    print(json.dumps(res, indent=1))
    write_json(res, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
