import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("UDP_EDGE_SHARED", ROOT.parent / "shared"))
MOCAP = SHARED / "data" / "mocap"


def cli(*args, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    """``udp-edge ARGS...`` in a subprocess from the checkout (text output captured, always with a timeout)."""
    return subprocess.run([sys.executable, "-m", "udp_edge", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, **kw)


def push_all(poser, s, n: int | None = None):
    """A :class:`~udp_edge.PoseSequence` of ``poser.push`` over the first ``n`` frames (all: None) of a
    ``SensorSequence`` ``s``."""
    from udp_edge.poser import PoseSequence, SensorFrame

    return PoseSequence.from_poses([poser.push(SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i]))
                                    for i in range(len(s.acc) if n is None else n)])


def start_stream(*args, until: str):
    """A real ``udp-edge stream ARGS...`` process (stderr piped) and the first stderr line containing ``until``
    (e.g. the address it opened: port 0 lets the OS pick); fails if the process ends first. The caller kills
    it if it is still running when done."""
    proc = subprocess.Popen([sys.executable, "-m", "udp_edge", "stream", *map(str, args)], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True)
    line = ""
    while until not in line:
        line = proc.stderr.readline()
        if not line:
            proc.wait(10)
            raise AssertionError(f"udp-edge stream ended (rc {proc.returncode}) before saying {until!r}")
    return proc, line


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def random_rotations(rng, shape):
    from udp_edge.rotations import axis_angle_to_matrix

    v = rng.normal(size=tuple(shape) + (3,))
    v = v / np.linalg.norm(v, axis=-1, keepdims=True) * rng.uniform(0, np.pi, tuple(shape))[..., None]
    return axis_angle_to_matrix(v)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """build-data -> train (tiny config, CPU) -> export -> model dir; shared by the model and runtime tests."""
    from export.data import build_dataset
    from export.models import CONFIGS
    from export.onnx import export_model, load_run
    from export.train import train
    from udp_edge.motion import save_motion
    from udp_edge.procedural import generate

    cached = os.environ.get("UDP_EDGE_TINY_RUN")  # a folder holding a previous tiny run (benchmarks/bench_mutation.py)
    if cached and (Path(cached) / "model" / "manifest.json").is_file():
        root = Path(cached)
        model, _ = load_run(root / "run")
        rec = json.loads((root / "last.json").read_text())
        return {"root": root, "data": root / "data", "run": root / "run", "model_dir": root / "model", "model": model,
                "last": rec}
    root = Path(cached) if cached else tmp_path_factory.mktemp("tiny")
    src = root / "src"
    src.mkdir(parents=True, exist_ok=True)
    for i, kind in enumerate(["walk", "arms", "squat", "turn", "mix", "walk", "mix", "squat"]):
        save_motion(src / f"clip{i}.npz", generate(kind, seconds=5.0, seed=i))
    build_dataset(None, root / "data", amass=src, progress=False)
    rec = train(CONFIGS["tiny"], root / "data", root / "run", steps=30, batch=8, val_every=15, progress=False)
    model, ck = load_run(root / "run")
    # float32 LSTM weights: these graphs are compared with torch to 1e-4 (the int8 export has its own test)
    # distances-only guidance by default: the untrained model's poses make the MAP step ill-conditioned
    # (the orientation-aware graphs have their own tests, with a posed model)
    export_model(model, root / "model", {"test": True, **ck}, lstm_weights="fp32", ori_noise=None)
    (root / "last.json").write_text(json.dumps(rec, default=float))
    return {"root": root, "data": root / "data", "run": root / "run", "model_dir": root / "model", "model": model,
            "last": rec}
