"""Mutation testing: how many deliberately broken versions of the code the tests catch, per module.

    pip install mutmut==3.10.0
    python benchmarks/bench_mutation.py                      # every module below
    python benchmarks/bench_mutation.py codec assembler      # some of them
    python benchmarks/bench_mutation.py --json mutation.json --survivors survivors.txt
    python benchmarks/bench_mutation.py poser --sample poser=60      # a random sample: an estimate

Each module runs in its own copy of the checkout (under a temporary folder: nothing is written here) with
mutmut 3 mutating only that module and running only the tests listed for it (mutmut then runs, per mutant,
the tests that execute the mutated function). Not part of CI: it takes minutes per module. Results and
the surviving mutants' reasons are recorded in BENCHMARKS.md "Mutation testing".
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("UDP_EDGE_SHARED", ROOT.parent / "shared")).resolve()

MEMORY_CAP = 6 << 30  # bytes of address space per process

# module -> (file, tests that exercise it; fast ones, so a mutant is judged in seconds)
MODULES = {
    "codec": ("firmware_protocol/codec.py", ["tests/test_protocol.py", "tests/test_protocol_exact.py", "tests/test_properties.py"]),
    "assembler": ("udp_edge/assembler.py", ["tests/test_assembler.py", "tests/test_ingest.py"]),
    "layout": ("udp_edge/layout.py", ["tests/test_layout.py", "tests/test_properties.py"]),
    "diffusion": ("udp_edge/diffusion.py", ["tests/test_diffusion.py"]),
    "outputs": ("udp_edge/outputs.py", ["tests/test_outputs_inprocess.py", "tests/test_app_outputs.py", "tests/test_stream.py"]),
    "frames": ("udp_edge/frames.py", ["tests/test_frames.py"]),
    "rotations": ("udp_edge/rotations.py", ["tests/test_rotations.py", "tests/test_properties.py"]),
    "poser": ("udp_edge/poser.py", ["tests/test_poser.py", "tests/test_pose_model.py", "tests/test_map_guidance.py", "tests/test_anchoring.py"]),
}


def build_tiny_run(folder: Path) -> Path:
    """Train the tests' tiny model once (tests/conftest.py ``tiny_run``) into ``folder``; every mutant's test
    run then reuses it (``UDP_EDGE_TINY_RUN``) instead of training its own."""
    if not (folder / "model" / "manifest.json").is_file():
        env = {**os.environ, "UDP_EDGE_TINY_RUN": str(folder), "UDP_EDGE_SHARED": str(SHARED)}
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_poser.py", "-k",
                        "test_pose_fields"], cwd=ROOT, env=env, check=True, capture_output=True)
    return folder


def _status(mutmut, work, env) -> dict[str, list[str]]:
    res = subprocess.run([*mutmut, "results", "--all", "true"], cwd=work, env=env, capture_output=True, text=True)
    status: dict[str, list[str]] = {}
    for line in res.stdout.splitlines():
        m = re.match(r"\s*(\S+): (.+)$", line)
        if m:
            status.setdefault(m.group(2).strip(), []).append(m.group(1))
    return status


def run_module(name: str, children: int, keep: Path | None, tiny: Path, sample: int | None = None,
               seed: int = 0) -> dict:
    path, tests = MODULES[name]
    work = Path(tempfile.mkdtemp(prefix=f"udpe-mut-{name}-"))
    for d in ("udp_edge", "firmware_protocol", "export", "tests"):
        shutil.copytree(ROOT / d, work / d, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "build"))
    shutil.copy(ROOT / "pyproject.toml", work / "pyproject.toml")
    (work / "setup.cfg").write_text(
        "[mutmut]\n"
        "source_paths =\n    udp_edge\n    firmware_protocol\n"
        f"only_mutate =\n    {path}\n"
        "also_copy =\n    export\n"
        "pytest_add_cli_args = -p no:cacheprovider -q\n"
        f"pytest_add_cli_args_test_selection =\n" + "".join(f"    {t}\n" for t in tests)
    )
    env = {**os.environ, "UDP_EDGE_SHARED": str(SHARED), "OMP_NUM_THREADS": "1", "UDP_EDGE_TINY_RUN": str(tiny)}
    mutmut = [sys.executable, "-m", "mutmut"]
    t0 = time.monotonic()
    # A mutant that loops while allocating (a grid that never advances) must fail, not take the machine down:
    # address space capped per process, so it dies with MemoryError, a caught mutant.
    cap = lambda: resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))  # noqa: E731
    names: list[str] = []
    if sample:
        # Too many mutants to judge every one (the Poser's: each runs the model's tests): generate them all
        # (a run that selects none), then judge a uniform random sample; the rate is an estimate (its 95 %
        # interval in the result).
        subprocess.run([*mutmut, "run", "--max-children", str(children), "__none__"], cwd=work, env=env,
                       capture_output=True, text=True, preexec_fn=cap)
        every = sorted(n for v in _status(mutmut, work, env).values() for n in v)
        import random

        names = random.Random(seed).sample(every, min(sample, len(every)))
    r = subprocess.run([*mutmut, "run", "--max-children", str(children), *names], cwd=work, env=env,
                       capture_output=True, text=True, preexec_fn=cap)
    took = time.monotonic() - t0
    status = _status(mutmut, work, env)
    if sample:
        chosen = set(names)
        status = {k: [n for n in v if n in chosen] for k, v in status.items()}
        status = {k: v for k, v in status.items() if v}
    # caught: a test failed (killed) or hung (timeout, as mutmut's own score counts it); judged: every mutant
    # that ran (not the ones mutmut skipped or could not check)
    killed = len(status.get("killed", [])) + len(status.get("timeout", []))
    total = sum(len(v) for k, v in status.items() if k not in ("skipped", "not checked"))
    survivors = []
    for mid in status.get("survived", []) + status.get("no tests", []):
        diff = subprocess.run([*mutmut, "show", mid], cwd=work, env=env, capture_output=True, text=True).stdout
        survivors.append({"id": mid, "diff": diff.strip()})
    rate = killed / total if total else float("nan")
    half = 1.96 * (rate * (1 - rate) / total) ** 0.5 if total else float("nan")
    out = {"module": name, "file": path, "tests": tests, "mutants": total, "killed": killed,
           "sampled_from": len(every) if sample else None, "ci95": [rate - half, rate + half] if sample else None,
           "kill_rate": rate, "by_status": {k: len(v) for k, v in status.items()},
           "seconds": round(took, 1), "survivors": survivors, "mutmut_rc": r.returncode,
           "mutmut_tail": r.stdout[-800:] + r.stderr[-800:] if r.returncode else ""}
    if keep:
        shutil.copytree(work, keep / name, dirs_exist_ok=True)
    shutil.rmtree(work, ignore_errors=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("modules", nargs="*", default=list(MODULES), help=f"some of {', '.join(MODULES)}")
    ap.add_argument("--max-children", type=int, default=2, help="mutants judged in parallel (2 cores: 2)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--survivors", default=None, help="write every surviving mutant's diff here")
    ap.add_argument("--keep", default=None, help="keep each module's mutmut folder under this folder")
    ap.add_argument("--sample", default=None, metavar="MODULE=N,...",
                    help="judge a random sample of N mutants of these modules (e.g. poser=60): an estimate")
    ap.add_argument("--seed", type=int, default=0, help="of the sample")
    a = ap.parse_args()
    unknown = [m for m in a.modules if m not in MODULES]
    if unknown:
        ap.error(f"unknown modules {unknown}; expected some of {', '.join(MODULES)}")
    rows = []
    tiny = build_tiny_run(Path(tempfile.gettempdir()) / "udpe-mutation-tiny-run")
    samples = {k: int(v) for k, v in (x.split("=") for x in a.sample.split(","))} if a.sample else {}
    for m in a.modules:
        r = run_module(m, a.max_children, Path(a.keep) if a.keep else None, tiny, samples.get(m), a.seed)
        rows.append(r)
        est = f" sample of {r['sampled_from']}, 95 % {100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f} %" if r["sampled_from"] else ""
        print(f"{m:10s} {r['file']:32s} mutants {r['mutants']:4d} killed {r['killed']:4d} "
              f"({100 * r['kill_rate']:.0f} %{est}) {r['by_status']} {r['seconds']:.0f} s", flush=True)
        if r["mutmut_rc"]:
            print(r["mutmut_tail"], file=sys.stderr)
        # written after every module: a long run that is stopped keeps what it finished
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
        if a.survivors:
            Path(a.survivors).write_text("\n\n".join(f"## {r['module']} {s['id']}\n{s['diff']}" for r in rows for s in r["survivors"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
