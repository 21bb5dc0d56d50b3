"""UDP intake at N× the normal packet rate: what a real ``udp-edge stream --udp`` process receives and drops.

    taskset -c 0,1 python benchmarks/bench_udp_rate.py --json docs/bench/udp_rate_2cores.json

The normal rate is 100 Hz IMU + 20 Hz UWB per tag (≈ 930 datagrams/s, one packet each); ×N multiplies
both. For each factor, the sender (this process) plays ``--seconds`` of simulated tags in real time over
loopback to a stream running the default model (JSONL to /dev/null), then reads its closing summary:
kernel receive-queue drops (SO_RXQ_OVFL / /proc/net/udp), datagrams decoded, and the stream's CPU use.
"""
from __future__ import annotations

import argparse
import json
import re
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from udp_edge.demo import SAMPLE_MOTION  # noqa: E402
from udp_edge.ingest import wait_for_udp_listener  # noqa: E402
from udp_edge.motion import load_motion  # noqa: E402
from udp_edge.simulator import SimConfig, simulate_bytes  # noqa: E402


def run(factor: float, seconds: float, model: str | None) -> dict:
    events = simulate_bytes(load_motion(SAMPLE_MOTION), SimConfig(seconds=seconds, seed=1, rate_imu=100.0 * factor,
                                                                 rate_uwb=20.0 * factor))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cmd = [sys.executable, "-m", "udp_edge", "stream", "--udp", f"127.0.0.1:{port}", "--jsonl", "/dev/null",
           "--exit-on-idle", "2", "--quiet"] + (["--model", model] if model else [])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    wait_for_udp_listener(port, timeout=120, alive=lambda: proc.poll() is None)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    for t, b in events:
        w = t - (time.monotonic() - t0)
        if w > 0:
            time.sleep(w)
        tx.sendto(b, ("127.0.0.1", port))
    send_s = time.monotonic() - t0
    _, err = proc.communicate(timeout=120)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    summary = err.strip().splitlines()[-1]
    drops = int(re.search(r"kernel drops (\d+)", summary).group(1))
    frames = int(re.search(r"^(\d+) frames", summary).group(1))
    return {"factor": factor, "datagrams_sent": len(events), "datagrams_per_s": round(len(events) / send_s),
            "kernel_drops": drops, "drop_pct": round(100 * drops / len(events), 2), "poses": frames,
            "stream_cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, 2),
            "summary": summary}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factors", default="1,2,5,10")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--model", default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows = []
    for f in (float(x) for x in a.factors.split(",")):
        r = run(f, a.seconds, a.model)
        rows.append(r)
        print(f"x{f:g}: {r['datagrams_per_s']} datagrams/s, kernel drops {r['kernel_drops']} ({r['drop_pct']} %), "
              f"{r['poses']} poses, stream CPU {r['stream_cpu_s']} s", flush=True)
    res = {"command": "taskset -c 0,1 python benchmarks/bench_udp_rate.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M"), "seconds": a.seconds, "rows": rows}
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
