"""Replay a tag recording (capture file) into SMPL npz and BVH.

    python examples/replay_to_bvh_npz.py CAPTURE.udpcap --out take1   # -> take1.npz, take1.bvh
Without a capture, a 3 s simulated one is made first.
"""
import argparse
from pathlib import Path

from udp_edge.assembler import FrameAssembler
from udp_edge.bvh import write_bvh
from udp_edge.demo import SAMPLE_MOTION, sequence_to_motion
from udp_edge.ingest import Ingest, ReplaySource
from udp_edge.motion import load_motion, save_motion
from udp_edge.poser import Poser, PoseSequence, SensorFrame
from udp_edge.recording import CaptureWriter
from udp_edge.simulator import SimConfig, simulate_bytes

ap = argparse.ArgumentParser()
ap.add_argument("capture", nargs="?")
ap.add_argument("--out", default="take")
ap.add_argument("--model", default=None)
a = ap.parse_args()
cap = Path(a.capture) if a.capture else Path(a.out + ".udpcap")
if not a.capture:
    with CaptureWriter(cap) as w:
        for t, b in simulate_bytes(load_motion(SAMPLE_MOTION), SimConfig(seconds=3.0)):
            w.write(b, int(t * 1e9))
ing = Ingest(ReplaySource(cap), FrameAssembler(t0=0.0))
poser = Poser.load(a.model)
poses = [poser.push(SensorFrame(f.acc, f.ori, f.dist, f.mask, f.t)) for f in ing.frames()]
m = sequence_to_motion(PoseSequence.from_poses(poses), Path(a.out).name)
save_motion(a.out + ".npz", m)
write_bvh(a.out + ".bvh", m.local_rot, m.root_pos, m.fps)
print(f"{len(m)} frames -> {a.out}.npz, {a.out}.bvh")
