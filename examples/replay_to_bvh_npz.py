"""Replay a tag recording (capture file) into SMPL npz and BVH.

    python examples/replay_to_bvh_npz.py CAPTURE.udpcap --out take1   # -> take1.npz, take1.bvh
Without a capture, a 3 s simulated one is made first.
"""
import argparse
from pathlib import Path

from udp_edge import (SAMPLE_MOTION, Ingest, Poser, PoseSequence, ReplaySource, SensorFrame, SimConfig, load_motion,
                      save_motion, simulate_bytes, write_bvh, write_simulated_capture)

ap = argparse.ArgumentParser()
ap.add_argument("capture", nargs="?")
ap.add_argument("--out", default="take")
ap.add_argument("--model", default=None)
a = ap.parse_args()
cap = Path(a.capture) if a.capture else Path(a.out + ".udpcap")
if not a.capture:
    write_simulated_capture(cap, simulate_bytes(load_motion(SAMPLE_MOTION), SimConfig(seconds=3.0)), mode="overwrite")
# Live recordings (stream --record) and simulated captures replay alike: each session is rebased to its origin.
poser = Poser.load(a.model)
with Ingest(ReplaySource(cap)) as ing:
    poses = [p for p in (poser.push(SensorFrame(f.acc, f.ori, f.dist, f.mask, f.t)) for f in ing.frames()) if p is not None]
poses += poser.flush()
m = PoseSequence.from_poses(poses).to_motion(Path(a.out).name)
save_motion(a.out + ".npz", m)
write_bvh(a.out + ".bvh", m.local_rot, m.root_pos, m.fps)
print(f"{len(m)} frames -> {a.out}.npz, {a.out}.bvh")
