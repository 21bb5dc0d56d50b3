"""Spatial Layout Module, classical part: 6×6 distances -> canonical 3-D sensor layout (numpy reference).

Steps (udp_reference_spec.md §5), with the reference's bugs fixed:

1. **Completion**: missing or NaN pairs take the last valid value of that pair, else the rest-pose
   distance of the default placement; such frames are flagged ``completed``.
2. **Classical MDS** through a symmetric eigendecomposition (``eigh``; the reference's SVD returns
   |eigenvalues| and mis-orders negative ones). Negative eigenvalues (noise) are clamped to 0.
3. **Canonical normalization**: root at the origin, head on +y, left wrist in the XY plane with x > 0
   (one rotation, to the frame the head and wrist directions span; exact also when the head points down).
   Frames where the head sits on the root or the wrist on the head's axis are degenerate: ``valid`` is
   False and the previous valid layout is held.
4. **Reflection resolution**, causal and vectorised: each frame takes whichever of itself and its z-mirror
   is closer (sum of per-sensor distances) to the previous frame, so the parity is a cumulative sum. The
   second candidate is the mirror of the *resolved* layout (fixes §11.2).

All functions are batched over a leading time axis; the streaming tracker calls the same code with T = 1
and carries :class:`LayoutState`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .placement import DEFAULT_PLACEMENT, HEAD, NUM_SENSORS, ROOT
from .rotations import cross
from .synthesis import pairwise_distances

LW = 0
_MIRROR = np.array([1.0, 1.0, -1.0])
_EPS = 1e-3  # m: below this the head/wrist direction is undefined


def classical_mds(D: np.ndarray) -> np.ndarray:
    """``(..., 6, 6)`` distances -> ``(..., 6, 3)`` centred coordinates (up to rotation and reflection)."""
    D2 = np.square(D)
    B = -0.5 * (D2 - D2.mean(-1, keepdims=True) - D2.mean(-2, keepdims=True) + D2.mean((-1, -2), keepdims=True))
    w, V = np.linalg.eigh(B)  # ascending
    w = np.maximum(w[..., ::-1][..., :3], 0.0)
    return V[..., ::-1][..., :3] * np.sqrt(w)[..., None, :]


def normalize_layout(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canonical frame of ``(..., 6, 3)`` layouts -> ``(layout (..., 6, 3), valid (...))``.

    Root -> origin, head -> +y, left wrist -> +x in the XY plane. Canonical up to the reflection z -> -z.
    """
    X = X - X[..., ROOT : ROOT + 1, :]
    h, w = X[..., HEAD, :], X[..., LW, :]
    # The one proper rotation taking the head to +y and the wrist into the XY plane at x > 0 is the change to
    # the orthonormal frame (wrist ⟂ head, head, their cross product): built from the two directions, it needs
    # no special case when the head points down, and few numpy calls (a streamed frame pays per call).
    nh = np.sqrt(np.sum(h * h, -1, keepdims=True))
    ey = h / np.maximum(nh, 1e-12)
    wp = w - np.sum(w * ey, -1, keepdims=True) * ey
    r = np.sqrt(np.sum(wp * wp, -1, keepdims=True))
    ex = wp / np.maximum(r, 1e-12)
    out = X @ np.stack([ex, ey, cross(ex, ey)], -1)
    finite = np.isfinite(out)
    valid = (nh[..., 0] > _EPS) & (r[..., 0] > _EPS) & finite.all(axis=(-1, -2))
    return np.where(finite, out, 0.0), valid


def canonical_layouts(D: np.ndarray, threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """MDS + normalization of ``(T, 6, 6)`` distances, split over ``threads`` (LAPACK releases the GIL)."""
    if threads <= 1 or len(D) < 2048:
        return normalize_layout(classical_mds(D))
    from concurrent.futures import ThreadPoolExecutor

    parts = np.array_split(D, threads)
    with ThreadPoolExecutor(threads) as ex:
        res = list(ex.map(lambda d: normalize_layout(classical_mds(d)), parts))
    return np.concatenate([r[0] for r in res]), np.concatenate([r[1] for r in res])


@dataclass
class LayoutState:
    """What the causal pass carries between calls."""

    last_dist: np.ndarray  # (6, 6) last valid value of each pair
    last_layout: np.ndarray  # (6, 3) last valid normalized (unresolved) layout
    parity: int = 0
    started: bool = False

    @classmethod
    def initial(cls, rest_dist: np.ndarray | None = None) -> "LayoutState":
        rest_dist = default_rest_distances() if rest_dist is None else rest_dist
        lay, _ = normalize_layout(classical_mds(rest_dist))
        return cls(rest_dist.copy(), lay, 0, False)


@dataclass
class LayoutResult:
    resolved: np.ndarray  # (T, 6, 3) P_MDS: reflection-resolved canonical layout
    mirrored: np.ndarray  # (T, 6, 3) z-mirror of ``resolved``
    valid: np.ndarray  # (T,) the frame's own distances gave a usable layout
    completed: np.ndarray  # (T,) some pair was missing and was filled in
    dist: np.ndarray  # (T, 6, 6) completed distances
    state: LayoutState


def default_rest_distances() -> np.ndarray:
    return pairwise_distances(DEFAULT_PLACEMENT.rest_positions())


def forward_fill(values: np.ndarray, ok: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Forward-fill ``values (T, ...)`` where ``ok (T, ...)`` is False, starting from ``initial (...)``."""
    if ok.all():  # the common case, and per frame in streaming: nothing to fill
        return values.copy()
    T = values.shape[0]
    idx = np.where(ok, np.arange(T).reshape((T,) + (1,) * (ok.ndim - 1)), -1)
    idx = np.maximum.accumulate(idx, axis=0)
    padded = np.concatenate([initial[None], values], 0)
    return np.take_along_axis(padded, idx + 1, axis=0)


def _usable_pairs(dist: np.ndarray, mask: np.ndarray | None):
    """``(ok, clean)`` of ``(N, 6, 6)`` distances: a pair is usable when finite, ≥ 0, in ``mask`` and so in
    both directions (the diagonal always); usable values averaged over the two directions, 0 elsewhere."""
    ok = np.isfinite(dist) & (dist >= 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    ok |= np.eye(NUM_SENSORS, dtype=bool)
    ok &= np.swapaxes(ok, 1, 2)  # a pair is usable only if both directions are
    clean = np.where(ok, dist, 0.0)
    return ok, 0.5 * (clean + np.swapaxes(clean, 1, 2))


def _flips(norm: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """Whether each ``(N, 6, 3)`` layout is nearer the z-mirror of its predecessor than the predecessor itself
    (summed per-sensor distances)."""
    e_same = np.linalg.norm(norm - prev, axis=-1).sum(-1)
    e_flip = np.linalg.norm(norm - prev * _MIRROR, axis=-1).sum(-1)
    return e_flip < e_same


def spatial_layout(dist: np.ndarray, mask: np.ndarray | None = None, state: LayoutState | None = None) -> LayoutResult:
    """Causal layout of a ``(T, 6, 6)`` distance sequence (``mask (T, 6, 6)``: valid pairs).

    Never returns NaN. ``state`` continues a previous call (streaming); ``result.state`` continues this one.
    """
    dist = np.asarray(dist, dtype=np.float64)
    T = dist.shape[0]
    state = state or LayoutState.initial()
    ok, clean = _usable_pairs(dist, mask)
    filled = forward_fill(clean, ok, state.last_dist)
    filled[:, range(6), range(6)] = 0.0
    completed = ~ok.all(axis=(1, 2))

    norm, valid = normalize_layout(classical_mds(filled))
    norm = forward_fill(norm, np.broadcast_to(valid[:, None, None], norm.shape), state.last_layout)

    # Relative flips between consecutive frames, against the carried previous frame for t = 0.
    prev = np.concatenate([state.last_layout[None], norm[:-1]], 0)
    flips = _flips(norm, prev).astype(np.int64)
    if not state.started:
        flips[0] = 0
    parity = (state.parity + np.cumsum(flips)) % 2
    resolved = np.where((parity == 1)[:, None, None], norm * _MIRROR, norm)
    new_state = LayoutState(filled[-1].copy(), norm[-1].copy(), int(parity[-1]), True) if T else state
    return LayoutResult(resolved, resolved * _MIRROR, valid, completed, filled, new_state)


def layout_error_up_to_rigid(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Max per-point error between ``(..., 6, 3)`` point sets after the best rigid motion or reflection."""
    A = A - A.mean(-2, keepdims=True)
    B = B - B.mean(-2, keepdims=True)
    H = np.swapaxes(A, -1, -2) @ B
    U, _, Vt = np.linalg.svd(H)
    R = U @ Vt  # orthogonal; reflections allowed
    return np.linalg.norm(A @ R - B, axis=-1).max(-1)


def spatial_layout_frames(dist: np.ndarray, mask: np.ndarray, states: list) -> list:
    """One frame of each of ``B`` independent streams at once: ``dist (B, 6, 6)``, ``mask (B, 6, 6)`` and each
    stream's :class:`LayoutState` -> each stream's :class:`LayoutResult` (``T = 1``), equal to
    ``spatial_layout(dist[b:b+1], mask[b:b+1], states[b])``; the per-frame math runs batched over the
    streams (``PoseModel.push_many``: several people's frames in one call of each numpy routine)."""
    dist = np.asarray(dist, dtype=np.float64)
    B = dist.shape[0]
    st = [s or LayoutState.initial() for s in states]
    last_dist = np.stack([s.last_dist for s in st])
    last_layout = np.stack([s.last_layout for s in st])
    ok, clean = _usable_pairs(dist, mask)
    filled = np.where(ok, clean, last_dist)  # forward fill of one frame
    filled[:, range(6), range(6)] = 0.0
    completed = ~ok.all(axis=(1, 2))
    norm, valid = normalize_layout(classical_mds(filled))
    norm = np.where(valid[:, None, None], norm, last_layout)
    started = np.array([s.started for s in st])
    flips = (_flips(norm, last_layout) & started).astype(np.int64)
    parity = (np.array([s.parity for s in st]) + flips) % 2
    resolved = np.where((parity == 1)[:, None, None], norm * _MIRROR, norm)
    return [LayoutResult(resolved[b : b + 1], resolved[b : b + 1] * _MIRROR, valid[b : b + 1], completed[b : b + 1],
                         filled[b : b + 1], LayoutState(filled[b].copy(), norm[b].copy(), int(parity[b]), True))
            for b in range(B)]
