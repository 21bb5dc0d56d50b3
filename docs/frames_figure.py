"""Draw docs/frames.png: the SDK world frame on the rest body, and where ENU / NED axes land in it.

    .venv/bin/python docs/frames_figure.py
"""
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from udp_edge.frames import to_sdk_matrix  # noqa: E402
from udp_edge.skeleton import PARENTS, REST_JOINTS  # noqa: E402

OUT = Path(__file__).with_name("frames.png")


def view(p):
    """SDK (x, y, z) -> the plot's (right, depth, up): seen from the front-left, y up."""
    p = np.asarray(p, float)
    return p[..., 0], p[..., 2], p[..., 1]


def arrows(ax, origin, axes, labels, color, length=0.35):
    for a, lab in zip(axes, labels):
        x, y, z = view(origin)
        u, v, w = view(np.asarray(a) * length)
        ax.quiver(x, y, z, u, v, w, color=color, arrow_length_ratio=0.15, linewidth=2)
        tx, ty, tz = view(origin + np.asarray(a) * length * 1.18)
        ax.text(tx, ty, tz, lab, color=color, fontsize=9, ha="center")


fig = plt.figure(figsize=(10, 4.6))
ax = fig.add_subplot(1, 2, 1, projection="3d")
j = REST_JOINTS - REST_JOINTS[[10, 11], 1].min() * np.array([0, 1, 0]) + [0, 0.045, 0]
for c, p in enumerate(PARENTS):
    if p >= 0:
        xs, ys, zs = view(np.stack([j[p], j[c]]))
        ax.plot(xs, ys, zs, color="0.35", linewidth=2)
arrows(ax, np.array([-0.6, 0.0, 0.0]), np.eye(3), ["+x: body's left", "+y: up", "+z: forward"], "tab:blue", 0.5)
ax.set_title("SDK world (right-handed, y up, m)\nSensorFrame, Pose, JSONL, BVH", fontsize=10)
ax2 = fig.add_subplot(1, 2, 2, projection="3d")
for frame, off, color, names in (("sdk", np.array([-1.4, 0, 0]), "tab:blue", ["x", "y (up)", "z"]),
                                 ("enu", np.array([0.0, 0, 0]), "tab:green", ["E", "N", "U"]),
                                 ("ned", np.array([1.4, 0, 0]), "tab:red", ["N", "E", "D"])):
    C = to_sdk_matrix(frame)
    arrows(ax2, off, [C[:, k] for k in range(3)], names, color, 0.55)
    x, y, z = view(off + [0, -0.95, 0])
    ax2.text(x, y, z, frame.upper(), color=color, fontsize=11, ha="center", weight="bold")
ax2.set_title("SDK, ENU and NED axes, drawn in the SDK frame\n(v_sdk = to_sdk_matrix(frame) @ v)", fontsize=10)
for a in (ax, ax2):
    a.set_xlim(*((-2.0, 2.0) if a is ax2 else (-0.9, 0.9))), a.set_ylim(-0.9, 0.9)
    a.set_zlim(-1.0 if a is ax2 else 0, 1.8 if a is ax else 0.9)
    a.set_xlabel("x"), a.set_ylabel("z"), a.set_zlabel("y")
    a.view_init(elev=18, azim=-60)
    a.set_box_aspect((1, 1, 1.5) if a is ax else (2.2, 1, 1))
fig.tight_layout()
fig.savefig(OUT, dpi=110)
print(f"wrote {OUT}")
