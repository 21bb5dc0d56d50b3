"""Describe your own sensor mounting (JSON) and see what the tags would measure with it.

    python examples/custom_placement.py --out my_mount.json
Each sensor is a point fixed to an SMPL joint: `joint` (index, see udp_edge.skeleton.JOINT_NAMES) and
`offset_m` in that joint's frame (x = subject's left, y = up, z = forward in the T-pose).
Models are trained for one placement (see the model manifest); retrain with yours for best accuracy.
"""
import argparse

import numpy as np

from udp_edge import DEFAULT_PLACEMENT, SAMPLE_MOTION, Placement, load_motion, synthesize

ap = argparse.ArgumentParser()
ap.add_argument("--out", default="my_mount.json")
a = ap.parse_args()
d = DEFAULT_PLACEMENT.to_dict()
for s in d["sensors"]:
    if s["name"] in ("lw", "rw"):  # worn on the upper arm instead of the forearm... same joint, offset nearer the elbow
        s["offset_m"] = [round(0.4 * v, 4) for v in s["offset_m"]]
    if s["name"] == "head":  # on the forehead instead of the top of the head
        s["offset_m"] = [0.0, 0.05, 0.09]
Placement.from_dict(d).save(a.out)
mine = Placement.load(a.out)
m = load_motion(SAMPLE_MOTION)
std, cus = synthesize(m), synthesize(m, placement=mine)
print(f"wrote {a.out}; mean lw-rw distance {np.nanmean(std.dist[:, 0, 1]):.3f} m (default) vs "
      f"{np.nanmean(cus.dist[:, 0, 1]):.3f} m (yours)")
