"""Stream simulated tags to a VMC receiver (VSeeFace, Unity + EVMC4U, VirtualMotionCapture, VNyan), in real time.

    python examples/stream_to_vmc.py --vmc 127.0.0.1:39539 [--seconds 10]

udp-edge is a VMC *Performer*: per pose it sends /VMC/Ext/Root/Pos (the world origin), /VMC/Ext/Bone/Pos
for every humanoid bone including Hips (local position and rotation, Unity frame), /VMC/Ext/OK and
/VMC/Ext/T, in bundles under 1400 bytes. Receiver settings: README "VMC avatars".
The same thing from the command line, with real tags: `udp-edge stream --port /dev/ttyUSB0 --vmc 127.0.0.1:39539`.
"""
import argparse
import time

from udp_edge import SAMPLE_MOTION, Poser, SensorFrame, VmcSender, load_motion, synthesize

ap = argparse.ArgumentParser()
ap.add_argument("--vmc", default="127.0.0.1:39539")
ap.add_argument("--seconds", type=float, default=10.0)
ap.add_argument("--model", default=None)
a = ap.parse_args()
poser = Poser.load(a.model)
host, _, port = a.vmc.rpartition(":")
vmc = VmcSender(host or "127.0.0.1", int(port), offsets=poser.skeleton.offsets)  # this body's bone lengths
tags = synthesize(load_motion(SAMPLE_MOTION), seed=0)
start = time.monotonic()
for i in range(min(len(tags), int(a.seconds * 60))):
    # a receiver animates what arrives: keep the tags' 60 Hz, as live tags would
    time.sleep(max(0.0, start + i / 60 - time.monotonic()))
    pose = poser.push(SensorFrame(tags.acc[i], tags.ori[i], tags.dist[i], tags.mask[i], t=i / 60))
    if pose is not None:
        vmc.write(pose)
print(f"sent {vmc.sent_bundles} OSC bundles to {a.vmc} in {time.monotonic() - start:.1f} s")
