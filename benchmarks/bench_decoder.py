"""Decoder throughput on one core: packets/s of a realistic 6-tag stream (IMU + UWB + STATUS).

    taskset -c 0 python benchmarks/bench_decoder.py
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from firmware_protocol.codec import Decoder
from udp_edge.procedural import generate
from udp_edge.simulator import SimConfig, simulate_bytes


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args(argv)
    events = simulate_bytes(generate("mix", seconds=20, seed=0), SimConfig(rate_imu=200, rate_uwb=30))
    stream = b"".join(b for _, b in events)
    chunks = [stream[i : i + 4096] for i in range(0, len(stream), 4096)]
    rates = []
    for _ in range(a.repeats):
        d = Decoder()
        t = time.perf_counter()
        n = sum(len(d.feed(c)) for c in chunks)
        rates.append(n / (time.perf_counter() - t))
    assert n == len(events)
    res = {"packets": n, "bytes": len(stream), "packets_per_s_median": float(np.median(rates)),
           "min": float(min(rates)), "max": float(max(rates))}
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
