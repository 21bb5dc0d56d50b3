"""An app loop with headset anchoring (VR): each frame carries the headset's pose, which pins the body in
the room and gives the head's orientation; the tags give the rest of the body.

    python examples/vr_headset_anchoring.py [--seconds 4] [--lose 1.5,2.5]
The headset here is synthetic (the sample motion's true head plus 2 mm / 0.5° noise); in an app it is the
HMD pose from OpenXR / SteamVR, converted to the SDK world frame (y up, metres) and moved from the eyes to
the head joint. ``--lose A,B``: the headset loses tracking from A to B seconds (the body keeps going and
glides back when it returns).
"""
import argparse

import numpy as np

from udp_edge import SAMPLE_MOTION, Poser, SensorFrame, load_motion, synthesize
from udp_edge.rotations import axis_angle_to_matrix

ap = argparse.ArgumentParser()
ap.add_argument("--seconds", type=float, default=4.0)
ap.add_argument("--lose", default="1.5,2.5", help="A,B: seconds without headset tracking")
ap.add_argument("--model", default=None)
a = ap.parse_args()
lost_from, lost_to = (float(x) for x in a.lose.split(","))
m = load_motion(SAMPLE_MOTION)
tags = synthesize(m, noise="uip", seed=0)
g, j = m.fk()
rng = np.random.default_rng(0)
poser = Poser.load(a.model)
n = int(a.seconds * 60)
err = []
for i in range(n):
    t = i / 60
    tracked = not (lost_from <= t < lost_to)
    hmd = (j[i, 15] + rng.normal(0, 0.002, 3), g[i, 15] @ axis_angle_to_matrix(rng.normal(0, np.deg2rad(0.3), 3))) if tracked else None
    pose = poser.push(SensorFrame(tags.acc[i], tags.ori[i], tags.dist[i], tags.mask[i], t, head_pose=hmd))
    err.append(np.linalg.norm(pose.translation - m.root_pos[i]))
    if i % 30 == 0:
        print(f"t={t:4.2f}s headset {'tracked' if tracked else 'LOST   '} pelvis error {100 * err[-1]:5.1f} cm")
print(f"{n} frames: pelvis error median {100 * np.median(err):.1f} cm (anchored {poser.anchor.anchored_frames} frames)")
