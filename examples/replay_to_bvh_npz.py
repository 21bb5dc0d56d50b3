"""Replay a tag recording (capture file) into SMPL npz and BVH.

    python examples/replay_to_bvh_npz.py CAPTURE.udpcap --out take1   # -> take1.npz, take1.bvh
Without a capture, a 3 s simulated one is made first.
"""
import argparse
from pathlib import Path

from udp_edge.bvh import write_bvh
from udp_edge.demo import SAMPLE_MOTION, sequence_to_motion
from udp_edge.ingest import Ingest, ReplaySource
from udp_edge.motion import load_motion, save_motion
from udp_edge.poser import Poser, PoseSequence, SensorFrame
from udp_edge.recording import write_simulated_capture
from udp_edge.simulator import SimConfig, simulate_bytes

ap = argparse.ArgumentParser()
ap.add_argument("capture", nargs="?")
ap.add_argument("--out", default="take")
ap.add_argument("--model", default=None)
a = ap.parse_args()
cap = Path(a.capture) if a.capture else Path(a.out + ".udpcap")
if not a.capture:
    write_simulated_capture(cap, simulate_bytes(load_motion(SAMPLE_MOTION), SimConfig(seconds=3.0)), mode="overwrite")
# Live recordings (stream --record) and simulated captures replay alike: each session is rebased to its origin.
ing = Ingest(ReplaySource(cap))
poser = Poser.load(a.model)
poses = [p for p in (poser.push(SensorFrame(f.acc, f.ori, f.dist, f.mask, f.t)) for f in ing.frames()) if p is not None]
poses += poser.flush()
m = sequence_to_motion(PoseSequence.from_poses(poses), Path(a.out).name)
save_motion(a.out + ".npz", m)
write_bvh(a.out + ".bvh", m.local_rot, m.root_pos, m.fps)
print(f"{len(m)} frames -> {a.out}.npz, {a.out}.bvh")
