"""Procedural SMPL-24 motions (walk, arm swings, squats, turns) for fast tests and demos.

Not realistic mocap: smooth periodic joint rotations with random amplitude, frequency and phase, enough
to exercise FK, synthesis, layout and the model end to end without data files.
"""
from __future__ import annotations

import numpy as np

from .motion import Motion, place_on_floor
from .rotations import axis_angle_to_matrix
from .skeleton import REST_JOINTS

KINDS = ("walk", "arms", "squat", "turn")


def _rot(axis: str, angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    v = np.zeros(angle.shape + (3,))
    v[..., "xyz".index(axis)] = angle
    return v


def generate(kind: str = "walk", seconds: float = 4.0, fps: float = 60.0, seed: int = 0) -> Motion:
    """A ``kind`` motion (one of :data:`KINDS`, or ``"mix"`` for a random sequence of them)."""
    rng = np.random.default_rng(seed)
    if kind == "mix":
        parts = [generate(k, seconds / 4, fps, int(rng.integers(1 << 30))) for k in rng.permutation(KINDS)]
        rot = np.concatenate([p.local_rot for p in parts])
        chunks, end = [], np.zeros(3)
        for p in parts:  # chain the parts so the root path is continuous
            off = end - p.root_pos[0] * [1.0, 0.0, 1.0]
            chunks.append(p.root_pos + off * [1.0, 0.0, 1.0])
            end = chunks[-1][-1]
        return place_on_floor(Motion(rot, np.concatenate(chunks), fps, f"procedural_mix_{seed}"))
    if kind not in KINDS:
        raise ValueError(f"procedural kind {kind!r}: expected one of {KINDS} or 'mix'")
    T = max(2, int(round(seconds * fps)))
    t = np.arange(T) / fps
    f = rng.uniform(0.8, 1.2) * (1.0 if kind != "squat" else 0.4)
    ph = 2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)
    amp = rng.uniform(0.7, 1.3)
    aa = np.zeros((T, 24, 3))
    heading = np.zeros(T) + rng.uniform(-np.pi, np.pi)
    speed = 0.0
    bob = np.zeros(T)
    # Arms hang down from the T-pose (rotate the shoulders about z) unless raised by the motion.
    down = np.deg2rad(rng.uniform(60, 80))
    aa[:, 16] = _rot("z", -down + 0 * t)
    aa[:, 17] = _rot("z", down + 0 * t)
    if kind == "walk":
        s = amp * np.sin(ph)
        aa[:, 1] = _rot("x", -0.45 * s)
        aa[:, 2] = _rot("x", 0.45 * s)
        aa[:, 4] = _rot("x", 0.6 * np.maximum(0, np.sin(ph + 1.2)) * amp)
        aa[:, 5] = _rot("x", 0.6 * np.maximum(0, np.sin(ph + np.pi + 1.2)) * amp)
        aa[:, 16] += _rot("x", 0.35 * s)
        aa[:, 17] += _rot("x", -0.35 * s)
        aa[:, 18] = _rot("y", 0.3 + 0.2 * amp * np.sin(ph) ** 2)
        aa[:, 19] = _rot("y", -0.3 - 0.2 * amp * np.sin(ph) ** 2)
        speed = 1.1 * amp * f
        heading = heading + 0.2 * np.sin(2 * np.pi * 0.1 * t)
        bob = 0.02 * np.cos(2 * ph)
    elif kind == "arms":
        aa[:, 16] = _rot("z", -down + 1.2 * amp * (0.5 + 0.5 * np.sin(ph))) + _rot("x", 0.5 * np.cos(ph))
        aa[:, 17] = _rot("z", down - 1.2 * amp * (0.5 + 0.5 * np.sin(ph + 0.7))) + _rot("x", 0.5 * np.cos(ph + 0.7))
        aa[:, 18] = _rot("y", 0.8 * amp * (0.5 + 0.5 * np.sin(2 * ph)))
        aa[:, 19] = _rot("y", -0.8 * amp * (0.5 + 0.5 * np.sin(2 * ph + 1)))
        aa[:, 3] = _rot("y", 0.2 * np.sin(ph))
    elif kind == "squat":
        depth = amp * (0.5 - 0.5 * np.cos(ph))
        aa[:, 1] = _rot("x", -1.3 * depth)
        aa[:, 2] = _rot("x", -1.3 * depth)
        aa[:, 4] = _rot("x", 2.0 * depth)
        aa[:, 5] = _rot("x", 2.0 * depth)
        aa[:, 7] = _rot("x", -0.7 * depth)
        aa[:, 8] = _rot("x", -0.7 * depth)
        aa[:, 3] = _rot("x", 0.4 * depth)
        aa[:, 16] += _rot("x", -1.2 * depth)
        aa[:, 17] += _rot("x", -1.2 * depth)
    elif kind == "turn":
        heading = heading + amp * 1.5 * np.sin(0.5 * ph)
        aa[:, 12] = _rot("y", 0.4 * np.sin(ph))
        aa[:, 6] = _rot("y", 0.2 * np.sin(ph + 0.5))
        aa[:, 18] = _rot("y", 0.5)
        aa[:, 19] = _rot("y", -0.5)
    aa += rng.normal(0, 0.02, (1, 24, 3))  # per-clip posture variation
    local = axis_angle_to_matrix(aa)
    local[:, 0] = axis_angle_to_matrix(_rot("y", heading))
    fwd = np.stack([np.sin(heading), np.zeros(T), np.cos(heading)], -1)
    pos = np.broadcast_to(REST_JOINTS[0], (T, 3)).copy()
    pos += np.cumsum(fwd * speed / fps, axis=0)
    pos[:, 1] += bob
    return place_on_floor(Motion(local, pos, fps, f"procedural_{kind}_{seed}"))
