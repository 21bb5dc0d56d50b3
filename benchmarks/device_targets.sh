#!/usr/bin/env bash
# The absolute speed targets that this project's 2-core VMs are too slow to show, in one run on a faster
# machine (the device machine, when a task is lent one: `run` with this as its command, timeout_s 600):
#   issue 15: one guided DDIM-5 stream, p50 <= 2 ms / p99 <= 3 ms   (bench_poser.py --targets-only)
#   issue 17: four people batched, per-tick p99 <= 6 ms             (bench_many_people.py, in and out of step)
# Runs from the repository root on the machine's own python3 (numpy + onnxruntime are all the runtime needs;
# nothing is installed), pinned to 2 cores. Writes into $OUT (default /tmp/device_targets): machine.txt (CPU,
# versions, the cores the pin gives) and one JSON per benchmark. About 4 minutes on the Zen 3 VM.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/device_targets}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
PIN="taskset -c 0,1"
$PIN true 2>/dev/null || PIN=""  # no affinity here (some sandboxes): the runtime uses one intra-op thread + a worker
{
  date -u
  git log -1 --format='%H %s' 2>/dev/null || true
  lscpu 2>/dev/null || cat /proc/cpuinfo
  echo "pinned: ${PIN:-no} ; cores seen under the pin: $($PIN nproc)"
  $PY -c "import sys, numpy, onnxruntime; print('python', sys.version.split()[0], 'numpy', numpy.__version__, 'onnxruntime', onnxruntime.__version__)"
} > "$OUT/machine.txt" 2>&1
$PIN $PY benchmarks/bench_poser.py --targets-only --frames 700 --json "$OUT/poser_targets.json" > "$OUT/poser_targets.log" 2>&1
$PIN $PY benchmarks/bench_many_people.py --people 4 --seconds 20 --json "$OUT/many_people.json" > /dev/null
$PIN $PY benchmarks/bench_many_people.py --people 4 --seconds 20 --out-of-step --json "$OUT/many_people_out_of_step.json" > /dev/null
$PY - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
t = json.load(open(f"{out}/poser_targets.json"))["edge"]
m, o = (json.load(open(f"{out}/{n}.json")) for n in ("many_people", "many_people_out_of_step"))
print(json.dumps({"poser_targets": {k: v for k, v in t.items() if "ddim5_guided" in k or "speed_probe" in k},
                  "push_many_in_step": m["push_many"], "push_many_out_of_step": o["push_many"],
                  "ratio_p50_p99": [m["ratio_p50"], m["ratio_p99"], o["ratio_p50"], o["ratio_p99"]]}, indent=1))
PY
