"""What the recovery from the wrong basin costs a stream: the packaged model's Poser with its default
``recover_deg`` against the same Poser with ``recover_deg='off'``, pushed frame after frame, interleaved frame
by frame (the one that goes first alternates), on a familiar clip and on clips where it recovers often.

    taskset -c 0,1 python benchmarks/bench_recovery.py --json docs/bench/recovery_zen3.json \\
        ../shared/data/mocap/jump_cmu_deepmimic/cmu81-85/85/85_05.txt.xz ../shared/data/mocap/iclone_cmu/subjects/005/005_17.bvh.xz

Per clip and Poser: per-frame p50 / p99 / max (ms), the frames recovered, and the extra mean time per
recovered frame. The sample motion (walking, ``uip`` noise) is always the first clip: the streaming case of
the benchmarks, where the recovery should cost only its check.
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

from udp_edge import SAMPLE_MOTION, load_motion, synthesize  # noqa: E402
from udp_edge.motion import index_fps  # noqa: E402
from udp_edge.poser import Poser, SensorFrame  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clips", nargs="*", help="more motion files (their tags synthesized clean and with --noise)")
    ap.add_argument("--noise", default="uip", help="sensor noise of the extra clips besides clean (default: uip)")
    ap.add_argument("--index-csv", default=str(ROOT.parent / "shared" / "data" / "mocap" / "index.csv"))
    ap.add_argument("--model", default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    cases = [("sample_motion", load_motion(SAMPLE_MOTION), "uip")]
    for c in a.clips:
        m = load_motion(c, source_fps=index_fps(c, a.index_csv) if Path(a.index_csv).is_file() else None)
        cases += [(Path(c).name, m, "clean"), (Path(c).name, m, a.noise)]
    ways = {"recover": Poser.load(a.model), "off": Poser.load(a.model, recover_deg="off")}
    rows = []
    for name, m, noise in cases:
        s = synthesize(m, noise=None if noise == "clean" else noise, seed=0)
        for p in ways.values():
            p.reset()
        t = {w: np.empty(len(s.acc)) for w in ways}
        rec = 0
        for i in range(len(s.acc)):
            f = SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], i / m.fps)
            for w in (("recover", "off") if i % 2 else ("off", "recover")):
                t0 = time.perf_counter()
                pose = ways[w].push(f)
                t[w][i] = (time.perf_counter() - t0) * 1e3
                if w == "recover" and pose is not None:
                    rec += int(pose.quality.recovered)
        row = {"clip": name, "noise": noise, "frames": len(s.acc), "recovered": rec}
        for w in ways:
            row[w] = {"p50_ms": round(float(np.median(t[w])), 3), "p99_ms": round(float(np.percentile(t[w], 99)), 3),
                      "max_ms": round(float(t[w].max()), 3), "mean_ms": round(float(t[w].mean()), 3)}
        row["extra_ms_per_recovered_frame"] = (round(float((t["recover"].sum() - t["off"].sum()) / rec), 2)
                                               if rec else None)
        row["p50_ratio"] = round(row["recover"]["p50_ms"] / row["off"]["p50_ms"], 3)
        rows.append(row)
        print(json.dumps(row), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"command": "taskset -c 0,1 python benchmarks/bench_recovery.py " + " ".join(sys.argv[1:]),
                                            "date": time.strftime("%Y-%m-%d %H:%M"), "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
