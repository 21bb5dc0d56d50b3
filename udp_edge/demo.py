"""The end-to-end demo: simulated tags -> wire protocol -> ingest -> Poser -> outputs.

Runs on the packaged sample motion (a procedural clip the project generates, ``udp_edge/data``) and the
packaged default model. Writes ``poses.npz`` (SMPL, AMASS keys), ``poses.bvh``, ``preview.gif``,
``capture.udpcap`` (the raw bytes) and ``summary.json`` (frames, rate, latency, accuracy vs ground truth).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .bvh import write_bvh
from .ingest import Ingest, ReplaySource
from .jsonio import dumps_json
from .metrics import pose_metrics, uwb_residual_cm
from .motion import Motion, load_motion, save_motion
from .pose import PoseSequence
from .poser import Poser, SensorFrame
from .recording import write_simulated_capture
from .simulator import SimConfig, simulate_bytes

SAMPLE_MOTION = Path(__file__).parent / "data" / "sample_motion.npz"


def make_sample_motion(path: Path = SAMPLE_MOTION) -> Motion:
    """(Re)generate the packaged sample clip: 10 s of procedural walk, arm swings, squats and turns."""
    from .procedural import generate

    m = generate("mix", seconds=10.0, seed=2026)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_motion(path, m)
    return m


def _have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def run_demo(out_dir, model_dir=None, motion_path=None, steps: int = 5, loss: float = 0.02, seed: int = 0,
             render: bool = True, progress: bool = True, uwb_noise="0.25") -> dict:
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    motion = load_motion(motion_path or SAMPLE_MOTION)
    t_start = time.perf_counter()
    cap = out / "capture.udpcap"
    events = simulate_bytes(motion, SimConfig(loss=loss, jitter_ms=3.0, seed=seed))
    write_simulated_capture(cap, events, mode="overwrite")
    ing = Ingest(ReplaySource(cap))
    # The simulated tags range exactly, but at their UWB rate: the frame assembler holds each sample for up
    # to a UWB period, so at walking speed a held distance is 1-2 cm off; a quarter of the UIP-DB table
    # (1.2-2.2 cm) says so to the guidance (demo JPE 5.8 cm, vs 7.3 trusting them exactly and 7.3 with 'uip'; measured 2026-12-18).
    poser = Poser.load(model_dir, steps=steps, seed=seed, uwb_noise=uwb_noise)
    poses, frames_in = [], []
    bar = tqdm(total=len(motion), desc="demo frames", disable=None if progress else True)  # None: terminals only
    for f in ing.frames():
        poses.append(poser.push(SensorFrame(f.acc, f.ori, f.dist, f.mask, f.t)))
        frames_in.append(f)
        bar.update(1)
    bar.close()
    wall = time.perf_counter() - t_start
    seq = PoseSequence.from_poses(poses)
    n = min(len(seq), len(motion))
    acc = pose_metrics(seq.local_rot[:n], seq.translation[:n], motion.local_rot[:n], motion.root_pos[:n])
    dist = np.stack([f.dist for f in frames_in])
    mask = np.stack([f.mask for f in frames_in])
    acc["uwb_residual_cm"] = uwb_residual_cm(seq.sensors, dist, mask)
    pred = seq.to_motion("demo")
    save_motion(out / "poses.npz", pred)
    write_bvh(out / "poses.bvh", pred.local_rot, pred.root_pos, pred.fps)
    if render and not _have_matplotlib():
        render = False
        print("udp-edge demo: preview.gif skipped: rendering needs matplotlib (pip install 'udp-edge[viz]')")
    if render:
        from .render import render_joints
        from .skeleton import forward_kinematics

        _, gt_j = forward_kinematics(motion.local_rot[:n], motion.root_pos[:n])
        render_joints(seq.joints[:n], out / "preview.gif", seq.sensors[:n], 60.0, max_frames=60,
                      title="udp-edge (colour) vs truth (grey)", compare=gt_j)
    ms = seq.compute_ms
    st = ing.decoder.stats
    summary = {
        "frames": len(seq), "motion_frames": len(motion), "seconds_of_motion": len(motion) / motion.fps,
        "wall_s": round(wall, 2), "rate_frames_per_s": len(seq) / wall,
        "latency_ms": {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)),
                       "p99": float(np.percentile(ms, 99)), "max": float(ms.max())},
        "accuracy_vs_truth": acc,
        "transport": {"packets": st.packets, "lost": st.lost(), "bad_crc": st.bad_crc, "loss_setting": loss},
        "model": str(poser.model.model_dir), "steps": steps,
        "outputs": ["poses.npz", "poses.bvh", "capture.udpcap"] + (["preview.gif"] if render else []),
    }
    (out / "summary.json").write_text(dumps_json(summary, indent=1) + "\n")
    return summary
