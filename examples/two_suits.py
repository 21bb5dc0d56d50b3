"""Two suits in one process: one loaded model, a stream per person, both advanced with one onnxruntime call
per graph each tick (``PoseModel.push_many``).

    python examples/two_suits.py [--seconds 2]
Here both suits are synthesized from the sample motion (the second 0.5 s later and with other noise); in an
app each comes from its own transport (a serial hub or UDP port per suit: udp_edge.Ingest).
"""
import argparse

import numpy as np

from udp_edge import SAMPLE_MOTION, PoseModel, SensorFrame, load_motion, synthesize

ap = argparse.ArgumentParser()
ap.add_argument("--seconds", type=float, default=2.0)
ap.add_argument("--model", default=None)
a = ap.parse_args()
m = load_motion(SAMPLE_MOTION)
suits = [synthesize(m, noise="uip", seed=0), synthesize(m.slice(30), noise="uip", seed=1)]
model = PoseModel.load(a.model)  # shared and read-only: graphs, sampler settings, manifest
people = [model.create_stream(seed=0), model.create_stream(seed=1, scale=0.95)]  # each person's own state
n = int(a.seconds * 60)
for i in range(n):
    frames = [SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], i / 60) for s in suits]
    poses = model.push_many(people, frames)  # [Pose, Pose]: as each stream's own push would give
    if i % 30 == 0:
        heads = " ".join(f"person {k}: head y {p.joints[15, 1]:.2f} m" for k, p in enumerate(poses))
        print(f"t={i / 60:4.2f}s {heads} compute {poses[0].compute_ms:.1f} ms per person")
d = np.linalg.norm(poses[0].joints - poses[1].joints, axis=-1).mean()
print(f"{n} ticks for {len(people)} people; mean joint distance between them now {100 * d:.1f} cm")
