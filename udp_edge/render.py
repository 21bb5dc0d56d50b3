"""Render a motion (skeleton + sensor points) to an animated GIF or a PNG strip of frames.

Needs the ``viz`` extra (matplotlib). Imported lazily so the runtime does not depend on it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .placement import DEFAULT_PLACEMENT, Placement
from .skeleton import PARENTS

_LEFT = {1, 4, 7, 10, 13, 16, 18, 20, 22}


def _mpl():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib import animation
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise RuntimeError("rendering needs matplotlib: pip install 'udp-edge[viz]'") from e
    return plt, animation


def render_joints(joints: np.ndarray, out, sensors: np.ndarray | None = None, fps: float = 60.0,
                  max_frames: int = 120, title: str = "", compare: np.ndarray | None = None) -> Path:
    """Render ``joints (T, 24, 3)`` (y-up) and optional ``sensors (T, 6, 3)`` to ``out`` (.gif or .png).

    ``compare (T, 24, 3)`` draws a second skeleton in grey (e.g. ground truth). GIFs are subsampled to at
    most ``max_frames`` frames; a PNG shows 6 frames side by side.
    """
    plt, animation = _mpl()
    out = Path(out)
    T = joints.shape[0]
    png = out.suffix.lower() == ".png"
    n = 6 if png else min(max_frames, T)
    idx = np.linspace(0, T - 1, n).round().astype(int)
    allj = joints if compare is None else np.concatenate([joints, compare], 1)
    lo, hi = allj.reshape(-1, 3).min(0), allj.reshape(-1, 3).max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1.0)

    def draw(ax, k):
        ax.cla()
        # Plot with z (forward) as depth and y up: matplotlib's 3-D z axis is vertical.
        if compare is not None:
            for j in range(1, 24):
                a, b = compare[k, j], compare[k, PARENTS[j]]
                ax.plot([a[0], b[0]], [a[2], b[2]], [a[1], b[1]], color="0.6", lw=1.5)
        for j in range(1, 24):
            a, b = joints[k, j], joints[k, PARENTS[j]]
            ax.plot([a[0], b[0]], [a[2], b[2]], [a[1], b[1]], color="tab:blue" if j in _LEFT else "tab:red", lw=2)
        if sensors is not None:
            s = sensors[k]
            ax.scatter(s[:, 0], s[:, 2], s[:, 1], color="k", s=18, depthshade=False)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[2] - half, centre[2] + half)
        ax.set_zlim(0 if lo[1] > -0.2 else lo[1], 2 * half + (0 if lo[1] > -0.2 else lo[1]))
        ax.set_xlabel("x (left)")
        ax.set_ylabel("z (fwd)")
        ax.set_zlabel("y (up)")
        ax.set_title(f"{title} t={k / fps:.2f}s", fontsize=8)

    if png:
        fig = plt.figure(figsize=(3 * n, 3.4))
        for i, k in enumerate(idx):
            draw(fig.add_subplot(1, n, i + 1, projection="3d"), k)
        fig.tight_layout()
        fig.savefig(out, dpi=80)
        plt.close(fig)
        return out
    fig = plt.figure(figsize=(4, 4))
    ax = fig.add_subplot(111, projection="3d")
    anim = animation.FuncAnimation(fig, lambda i: draw(ax, idx[i]), frames=len(idx))
    step = (idx[1] - idx[0]) if len(idx) > 1 else 1
    anim.save(out, writer=animation.PillowWriter(fps=max(1, int(round(fps / max(step, 1))))))
    plt.close(fig)
    return out


def render_motion(motion, out, placement: Placement = DEFAULT_PLACEMENT, max_frames: int = 120) -> Path:
    """Render a :class:`~udp_edge.motion.Motion` with its sensor points."""
    g, j = motion.fk()
    return render_joints(j, out, placement.sensor_positions(g, j), motion.fps, max_frames, motion.name)
