"""Soak: a real ``udp-edge stream --udp`` process fed live for minutes; its RSS and per-frame compute over time.

    taskset -c 0,1 python benchmarks/bench_soak.py --minutes 11 --json docs/bench/soak_2cores.json
    taskset -c 0,1 python benchmarks/bench_soak.py --minutes 11 --replay --json docs/bench/soak_replay_2cores.json

``--replay`` writes the same simulated tags to a capture and runs ``udp-edge stream --replay`` on it as fast
as it goes: the same ingest, Poser and outputs back to back, without the live pace (at 60 Hz a frame's
weights leave the caches between frames, BENCHMARKS.md "At a live 60 Hz pace"), so a drift of the code
over a long session shows apart from the shared VM's slow phases.

The sender (this process) plays simulated tags in real time over UDP loopback: the packaged sample motion
looped end to end, one tag clock throughout, 2 % packet loss. The stream runs the default model with a
JSONL output and ``--record`` (both bounded on the heap: written as they go). Every ``--sample-s`` the
stream's VmRSS is read from /proc; per-frame compute comes from the JSONL's ``compute_ms``. Reported per
minute, with the RSS slope over the part after the first minute (warm-up: graphs, allocator pools).
"""
from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from udp_edge.demo import SAMPLE_MOTION  # noqa: E402
from udp_edge.ingest import wait_for_udp_listener  # noqa: E402
from udp_edge.motion import Motion, load_motion  # noqa: E402
from udp_edge.simulator import SimConfig, simulate_bytes  # noqa: E402


def looped_motion(seconds: float) -> Motion:
    m = load_motion(SAMPLE_MOTION)
    k = int(np.ceil(seconds * m.fps / len(m))) + 1
    rot = np.concatenate([m.local_rot] * k)
    # Each loop continues from where the last one ended (no teleport), only the heading seam remains.
    step = m.root_pos[-1] - m.root_pos[0]
    step[1] = 0.0
    pos = np.concatenate([m.root_pos + i * step for i in range(k)])
    return Motion(rot[: int(seconds * m.fps)], pos[: int(seconds * m.fps)], m.fps, "soak")


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=11.0)
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--model", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--replay", action="store_true", help="back to back from a capture instead of live over UDP")
    a = ap.parse_args()
    seconds = a.minutes * 60
    print(f"simulating {seconds:.0f} s of tag packets ...", flush=True)
    events = simulate_bytes(looped_motion(seconds + 2), SimConfig(seconds=seconds, loss=0.02, seed=0))
    tmp = Path(tempfile.mkdtemp(prefix="udp-edge-soak-"))
    if a.replay:
        return replay_soak(a, events, tmp)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cmd = [sys.executable, "-m", "udp_edge", "stream", "--udp", f"127.0.0.1:{port}", "--jsonl", str(tmp / "soak.jsonl"),
           "--record", str(tmp / "soak.udpcap"), "--exit-on-idle", "10", "--quiet"]
    if a.model:
        cmd += ["--model", a.model]
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    wait_for_udp_listener(port, timeout=120, alive=lambda: proc.poll() is None)
    if proc.poll() is not None:
        raise SystemExit(f"the stream ended before the soak started: {proc.stderr.read()}")
    samples, stop, th = _sample_rss(proc, a.sample_s)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    for i, (t, b) in enumerate(events):
        w = t - (time.monotonic() - t0)
        if w > 0:
            time.sleep(w)
        tx.sendto(b, ("127.0.0.1", port))
        if i % 60000 == 0:
            print(f"  {t:6.0f} s sent, stream RSS {samples[-1][1] if samples else float('nan'):.1f} MB", flush=True)
    _, err = proc.communicate(timeout=120)
    stop.set()
    th.join()
    res = summarise(tmp, samples, len(events), proc.returncode, err)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


def _sample_rss(proc, every_s: float):
    """A thread appending ``(s since start, RSS MB)`` of ``proc`` every ``every_s``; returns (samples, stop)."""
    samples, stop = [], threading.Event()

    def run():
        t0 = time.monotonic()
        while not stop.is_set():
            r = rss_mb(proc.pid)
            if r is not None:
                samples.append((time.monotonic() - t0, r))
            stop.wait(every_s)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return samples, stop, th


def replay_soak(a, events, tmp: Path) -> int:
    from udp_edge.recording import write_simulated_capture

    cap = tmp / "soak_in.udpcap"
    write_simulated_capture(cap, events)
    cmd = [sys.executable, "-m", "udp_edge", "stream", "--replay", str(cap), "--jsonl", str(tmp / "soak.jsonl"),
           "--record", str(tmp / "soak.udpcap"), "--quiet"] + (["--model", a.model] if a.model else [])
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    samples, stop, th = _sample_rss(proc, a.sample_s / 10)  # the replay runs ~10x faster than live
    _, err = proc.communicate(timeout=3600)
    stop.set()
    th.join()
    res = summarise(tmp, samples, len(events), proc.returncode, err, wall_s=time.monotonic() - t0)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


def summarise(tmp: Path, samples, sent: int, code: int, err: str, wall_s: float | None = None) -> dict:
    """Per minute of stream time: poses, compute p50/p99, RSS (by the fraction of the run, for a replay)."""
    lines = (tmp / "soak.jsonl").read_text().splitlines()
    t = np.array([json.loads(x)["t"] for x in lines])
    ms = np.array([json.loads(x)["compute_ms"] for x in lines])
    if wall_s is not None and samples:  # replay: map sample times onto stream time by the run's progress
        span = samples[-1][0] or 1.0
        samples = [(ts / span * t[-1], r) for ts, r in samples]
    minutes = []
    for k in range(int(np.ceil(t[-1] / 60))):
        sel = (t >= 60 * k) & (t < 60 * (k + 1))
        rs = [r for ts, r in samples if 60 * k <= ts < 60 * (k + 1)]
        if sel.any():
            minutes.append({"minute": k + 1, "poses": int(sel.sum()), "compute_ms_p50": round(float(np.median(ms[sel])), 3),
                            "compute_ms_p99": round(float(np.percentile(ms[sel], 99)), 3),
                            "rss_mb_max": round(max(rs), 1) if rs else None})
    late = [(ts, r) for ts, r in samples if ts >= 60]
    slope = float(np.polyfit([x for x, _ in late], [r for _, r in late], 1)[0]) * 3600 if len(late) > 3 else None
    res = {"command": "taskset -c 0,1 python benchmarks/bench_soak.py " + " ".join(sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M"), "seconds": round(float(t[-1]), 1), "poses": len(lines),
           "packets_sent": sent, "stream_exit": code, "stream_summary": err.strip().splitlines()[-1:],
           "wall_s": None if wall_s is None else round(wall_s, 1),
           "rss_mb_first_minute_end": next((round(r, 1) for ts, r in samples if ts >= 60), None),
           "rss_mb_last": round(samples[-1][1], 1), "rss_slope_mb_per_h_after_1min": None if slope is None else round(slope, 2),
           "rss_samples": [(round(ts, 1), round(r, 2)) for ts, r in samples], "per_minute": minutes}
    print(json.dumps({k: v for k, v in res.items() if k != "rss_samples"}, indent=1))
    for f in tmp.iterdir():
        f.unlink()
    tmp.rmdir()
    return res


if __name__ == "__main__":
    sys.exit(main())
