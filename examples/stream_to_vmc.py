"""Stream simulated tags to a VMC receiver (Unity + EVMC4U, VSeeFace, VirtualMotionCapture).

    python examples/stream_to_vmc.py --vmc 127.0.0.1:39539 [--seconds 10]

Receiver settings:
* Unity with EVMC4U: add the ExternalReceiver prefab, set its Port to 39539 and drag your humanoid model
  into "Model"; udp-edge sends /VMC/Ext/Root/Pos, /VMC/Ext/Bone/Pos (Unity humanoid names, left-handed),
  /VMC/Ext/OK and /VMC/Ext/T, in bundles under 1400 bytes.
* VSeeFace: Settings -> General settings -> OSC/VMC receiver: enable, port 39539, tick "Apply VMC
  tracking" for body bones only.
The same thing from the command line, with real tags: `udp-edge stream --port /dev/ttyUSB0 --vmc 127.0.0.1:39539`.
"""
import argparse

from udp_edge import Poser, SensorFrame
from udp_edge.demo import SAMPLE_MOTION
from udp_edge.motion import load_motion
from udp_edge.outputs import VmcSender
from udp_edge.synthesis import synthesize

ap = argparse.ArgumentParser()
ap.add_argument("--vmc", default="127.0.0.1:39539")
ap.add_argument("--seconds", type=float, default=10.0)
ap.add_argument("--model", default=None)
a = ap.parse_args()
host, port = a.vmc.rsplit(":", 1)
vmc = VmcSender(host, int(port))
tags = synthesize(load_motion(SAMPLE_MOTION), seed=0)
poser = Poser.load(a.model)
for i in range(min(len(tags), int(a.seconds * 60))):
    vmc.write(poser.push(SensorFrame(tags.acc[i], tags.ori[i], tags.dist[i], tags.mask[i])))
print(f"sent {vmc.sent_bundles} OSC bundles to {a.vmc}")
