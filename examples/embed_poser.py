"""Embed the Poser in an application loop: one sensor frame in, one pose out, at 60 Hz.

    python examples/embed_poser.py [--seconds 2]
Here the frames come from synthesized tags; in an app they come from your transport (see udp_edge.ingest).
"""
import argparse

from udp_edge import SAMPLE_MOTION, Poser, SensorFrame, load_motion, synthesize

ap = argparse.ArgumentParser()
ap.add_argument("--seconds", type=float, default=2.0)
ap.add_argument("--model", default=None)
a = ap.parse_args()
tags = synthesize(load_motion(SAMPLE_MOTION), noise="uip", seed=0)
poser = Poser.load(a.model, steps=5)
n = int(a.seconds * 60)
worst = 0.0
for i in range(n):
    pose = poser.push(SensorFrame(tags.acc[i], tags.ori[i], tags.dist[i], tags.mask[i]))
    worst = max(worst, pose.compute_ms)
    head = pose.joints[15]
    if i % 30 == 0:
        print(f"t={pose.timestamp:5.2f}s head=({head[0]:+.2f}, {head[1]:+.2f}, {head[2]:+.2f}) m "
              f"pairs={pose.quality.pairs_valid} compute={pose.compute_ms:.1f} ms")
    # a real app renders here and sleeps until the next 1/60 s tick
print(f"{n} frames, worst compute {worst:.1f} ms (budget 16.7 ms at 60 Hz)")
