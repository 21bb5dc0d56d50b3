"""Several people from one process: ``PoseModel.push_many`` (all streams in one onnxruntime call per graph)
against the same streams pushed one after another, at a live 60 Hz pace, on the packaged model.

    taskset -c 0,1 python benchmarks/bench_many_people.py --people 4 --seconds 20 --json docs/bench/many_people.json
    ... --baseline OLD_MODEL_DIR      # also push_many on another export (e.g. the previous graphs), interleaved

The ways alternate in blocks of one second (interleaved: the shared VM's slow phases hit all), each tick is
timed as a whole (all people's frames in, all poses out); medians and p99 with min/max over blocks.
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

from udp_edge import SAMPLE_MOTION, SensorFrame, load_motion, synthesize  # noqa: E402
from udp_edge.cli import _degrees_or_off_arg, _ori_noise_arg  # noqa: E402
from udp_edge.pose_model import PoseModel  # noqa: E402
from results import write_json  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--people", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0, help="per way")
    ap.add_argument("--model", default=None)
    ap.add_argument("--ori-noise", type=_ori_noise_arg, default=None, metavar="DEG|D1,..,D6|off",
                    help="the Poser's orientation guidance (default: the model's, the fused MAP graph for the packaged one)")
    ap.add_argument("--sampler-guidance", choices=("map", "distance"), default=None,
                    help="what the sampler's guided steps pull toward (default: the model's)")
    ap.add_argument("--recover", type=_degrees_or_off_arg, default=None, metavar="DEG|off",
                    help="the streams' recovery from the wrong basin (default: the model's)")
    ap.add_argument("--baseline", default=None, metavar="MODEL_DIR",
                    help="a third way: push_many on this model folder (same settings), to compare two exports side by side")
    ap.add_argument("--out-of-step", action="store_true",
                    help="people who did not start together: person k's stream first runs k/people of a segment "
                         "alone, so their segments start on different ticks (as suits switched on one after another)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    m = load_motion(SAMPLE_MOTION)
    tags = [synthesize(m, noise="uip", seed=k) for k in range(a.people)]
    model = PoseModel.load(a.model, ori_noise=a.ori_noise, sampler_guidance=a.sampler_guidance, recover_deg=a.recover)
    ways = {"push_many": [model.create_stream(seed=k) for k in range(a.people)],
            "separate": [model.create_stream(seed=k) for k in range(a.people)]}
    models = {"push_many": model, "separate": model}
    if a.baseline:
        models["push_many_baseline"] = PoseModel.load(a.baseline, ori_noise=a.ori_noise, sampler_guidance=a.sampler_guidance,
                                                      recover_deg=a.recover)
        ways["push_many_baseline"] = [models["push_many_baseline"].create_stream(seed=k) for k in range(a.people)]
    order = list(ways)
    ticks = {w: [] for w in ways}
    T = len(tags[0].acc)
    n_blocks = int(a.seconds)
    frame = {w: 0 for w in ways}
    if a.out_of_step:  # untimed: each way's person k is k·N/people frames ahead of person 0
        N = ways["push_many"][0].N
        for streams in ways.values():
            for k, (s, tg) in enumerate(zip(streams, tags)):
                ahead = k * N // a.people
                for i in range(ahead):  # ending just before the timed frames' first timestamp (no gap)
                    s.push(SensorFrame(tg.acc[i], tg.ori[i], tg.dist[i], tg.mask[i], (i - ahead) / 60))
    for b in range(len(order) * n_blocks):
        w = order[b % len(order)]
        streams = ways[w]
        block = []
        start = time.perf_counter()
        for j in range(60):
            time.sleep(max(0.0, start + j / 60 - time.perf_counter()))  # live pace
            i = frame[w] % T
            t = frame[w] / 60
            frames = [SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], t) for s in tags]
            t0 = time.perf_counter()
            if w != "separate":
                models[w].push_many(streams, frames)
            else:
                for s, f in zip(streams, frames):
                    s.push(f)
            block.append((time.perf_counter() - t0) * 1e3)
            frame[w] += 1
        ticks[w].append(block)
    res = {"command": "taskset -c 0,1 python benchmarks/bench_many_people.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M"), "people": a.people, "ticks_per_way": 60 * n_blocks,
           "ori_noise_deg": None if ways["push_many"][0].ori_noise is None else np.degrees(ways["push_many"][0].ori_noise).round(3).tolist(),
           "sampler_guidance": ways["push_many"][0].sampler_guidance, "out_of_step": a.out_of_step}
    for w, blocks in ticks.items():
        arr = np.array(blocks)
        p50 = np.median(arr, 1)
        p99 = np.percentile(arr, 99, 1)
        res[w] = {"p50_ms": round(float(np.median(arr)), 3), "p99_ms": round(float(np.percentile(arr, 99)), 3),
                  "block_p50_min_max": [round(float(p50.min()), 3), round(float(p50.max()), 3)],
                  "block_p99_min_max": [round(float(p99.min()), 3), round(float(p99.max()), 3)],
                  "max_ms": round(float(arr.max()), 3)}
    res["ratio_p50"] = round(res["push_many"]["p50_ms"] / res["separate"]["p50_ms"], 3)
    res["ratio_p99"] = round(res["push_many"]["p99_ms"] / res["separate"]["p99_ms"], 3)
    if a.baseline:
        res["baseline"] = a.baseline
        for q in ("p50", "p99"):
            res[f"vs_baseline_{q}"] = round(res["push_many"][f"{q}_ms"] / res["push_many_baseline"][f"{q}_ms"], 3)
    print(json.dumps(res, indent=1))
    write_json(res, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
