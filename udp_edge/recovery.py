"""A pose rebuilt from the tags alone, for frames whose sampled pose sits in the wrong basin.

On motion far from the training set (a kick-flip, ballet) the sampler can put a limb on the wrong side of
the body for hundreds of frames: its distances nearly match a mirrored layout, the segment orientations are
10–70° off, and the refinement, a local Gauss–Newton search near the sample, cannot cross over. This module
builds the other start: every measured segment takes its tag's orientation, and the unmeasured bone above
each limb tag (thigh, upper arm) takes the direction, of ``K`` spread over the sphere, whose tag position best
fits that tag's distances. The refinement then polishes it like any sample.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .map_guidance import distance_residuals, refine
from .placement import DEFAULT_PLACEMENT, HEAD, ROOT, Placement
from .rotations import rotation_between
from .skeleton import NUM_JOINTS, PARENTS, REST_OFFSETS, chain, forward_kinematics, global_to_local

# A segment this far from its tag is far beyond the tags' error (2-3°) and the refinement's reach; chosen on
# the unseen split against 7° and 14° (MODEL_CARD.md, "Poses in the wrong basin").
RECOVER_DEG = 10.0
# The recovery's refinement of each start: more iterations and a wider prior than the output refinement's,
# since a rebuilt pose is only a start (bones to one of K directions, spine and twist the sample's). Chosen
# against 2 iterations and 15° on the unseen split's three outlier clips (same section).
RECOVER_ITERS = 4
RECOVER_PRIOR_DEG = 30.0

# (tag, upper joint whose bone direction is searched, the tag's joint): thigh -> shank, upper arm -> forearm
LIMBS = ((2, 1, 4), (3, 2, 5), (0, 16, 18), (1, 17, 19))


def sphere_directions(k: int) -> np.ndarray:
    """``(k, 3)`` unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    r = np.sqrt(1.0 - z * z)
    a = np.pi * (1.0 + 5.0**0.5) * i
    return np.stack([r * np.cos(a), r * np.sin(a), z], -1)


def rebuild_from_tags(local_rot: np.ndarray, ori: np.ndarray, dist: np.ndarray, mask: np.ndarray,
                      offsets: np.ndarray = REST_OFFSETS, placement: Placement = DEFAULT_PLACEMENT,
                      k: int = 256, passes: int = 2) -> np.ndarray:
    """Local rotations ``(F, 24, 3, 3)`` from ``local_rot (F, 24, 3, 3)`` (what is not measured: spine, collars,
    twist) with the measured segments set to ``ori (F, 6, 3, 3)`` (world-from-segment; NaN: tag missing, its
    segment kept) and each limb's upper bone pointed where its tag best fits ``dist (F, 6, 6)`` / ``mask``
    (the limbs in turn, ``passes`` times, each against the other tags' current positions). The bone is turned
    by the smallest rotation, so its twist stays the sample's; segments below a changed one keep their world
    orientation (a hand stays as it was)."""
    L = np.array(local_rot, np.float64, copy=True)
    ok = np.all(np.isfinite(ori), (-1, -2))  # (F, 6)
    d = np.where(mask & np.isfinite(dist), dist, np.nan)
    G, _ = forward_kinematics(L, None, offsets)
    # the root and the head take their tags' orientations, the segments below them keep theirs in the world
    # (the spine between them stays the sample's)
    for tag, joint in ((ROOT, 0), (HEAD, 15)):
        if placement.joints[tag] == joint:
            G[ok[:, tag], joint] = ori[ok[:, tag], tag]
    L = global_to_local(G)
    G, J = forward_kinematics(L, None, offsets)
    p = placement.sensor_positions(G, J)  # (F, 6, 3), kept current as the limbs move
    dirs = sphere_directions(k)  # (K, 3)
    for _ in range(passes):
        for tag, upper, lower in LIMBS:
            if placement.joints[tag] != lower or PARENTS[lower] != upper:
                continue
            length = np.linalg.norm(offsets[lower])
            R_low = np.where(ok[:, tag, None, None], ori[:, tag], G[:, lower])  # (F, 3, 3)
            cand = J[:, upper, None] + length * dirs[None] + (R_low @ placement.offsets[tag])[:, None]  # (F, K, 3)
            others = [j for j in range(len(placement.joints)) if j != tag]
            want = d[:, tag, others]  # (F, 5)
            got = np.linalg.norm(cand[:, :, None] - p[:, None, others], axis=-1)  # (F, K, 5)
            best = dirs[np.argmin(np.nansum(np.square(got - want[:, None]), -1), 1)]  # (F, 3)
            turn = rotation_between(G[:, upper] @ (offsets[lower] / length), best)  # (F, 3, 3)
            has = np.isfinite(want).sum(-1) >= 3  # too few distances: leave the bone
            G[has, upper] = turn[has] @ G[has, upper]
            moved = has & ~ok[:, tag]  # no orientation: the lower segment turns with its bone
            G[moved, lower] = turn[moved] @ G[moved, lower]
            G[ok[:, tag], lower] = ori[ok[:, tag], tag]
            J[:, lower] = J[:, upper] + np.einsum("fij,j->fi", G[:, upper], offsets[lower])
            p[:, tag] = J[:, lower] + np.einsum("fij,j->fi", G[:, lower], placement.offsets[tag])
    return global_to_local(G)


@lru_cache(maxsize=8)
def _chains(joints: tuple) -> np.ndarray:
    """``(len(joints), depth)`` each joint's chain from the root, padded at the end with 24 (an identity)."""
    cs = [chain(j) for j in joints]
    return np.array([c + [NUM_JOINTS] * (max(map(len, cs)) - len(c)) for c in cs])


def segment_rotations(local_rot: np.ndarray, joints) -> np.ndarray:
    """World rotations ``(..., len(joints), 3, 3)`` of ``joints`` from ``local_rot (..., 24, 3, 3)``: the
    products down their chains, all chains a level at a time (6 products for the six tag segments; the hot
    path's check costs a third of full FK)."""
    lead = local_rot.shape[:-3]
    padded = np.concatenate([local_rot, np.broadcast_to(np.eye(3), lead + (1, 3, 3))], -3)
    c = padded[..., _chains(tuple(int(j) for j in joints)), :, :]  # (..., n, depth, 3, 3)
    g = c[..., 0, :, :]
    for k in range(1, c.shape[-3]):
        g = g @ c[..., k, :, :]
    return g


def worst_orientation_error(local_rot: np.ndarray, ori: np.ndarray, placement: Placement = DEFAULT_PLACEMENT) -> np.ndarray:
    """``(F,)`` the largest angle (rad) between a segment of ``local_rot (F, 24, 3, 3)`` and its tag's
    ``ori (F, 6, 3, 3)``, over the tags that have a reading (0 where none has)."""
    # the segments' rotations down their chains only: one frame's check is the stream's hot path
    return tag_angles(segment_rotations(local_rot, placement.joints), ori).max(-1)


def tag_angles(seg_rot: np.ndarray, ori: np.ndarray) -> np.ndarray:
    """``(..., 6)`` the angle (rad) between each segment rotation ``seg_rot (..., 6, 3, 3)`` and its tag's
    ``ori (..., 6, 3, 3)``, from the trace of measᵀ·G (0 where the tag has no reading)."""
    ok = np.all(np.isfinite(ori), (-1, -2))
    tr = np.einsum("...ij,...ij->...", np.where(ok[..., None, None], ori, 0.0), seg_rot)
    return np.where(ok, np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)), 0.0)


def measurement_cost(local_rot, trans, dist, mask, ori, sigma_d, sigma_o, offsets=REST_OFFSETS,
                     placement: Placement = DEFAULT_PLACEMENT) -> np.ndarray:
    """``(...,)`` the weighted squared residuals of poses against their frame's measurements: the 15
    distances over ``sigma_d`` (m, scalar or ``(15,)``) and the 6 orientations over ``sigma_o`` (rad, scalar or
    ``(6,)``); the quantity the refinement minimises, less its prior. The same as
    :func:`udp_edge.map_guidance.residuals` squares, with each orientation residual's length taken from a
    trace (:func:`tag_angles`) instead of its rotation vector (a third of the time: it runs three times per
    recovered frame)."""
    rd, (G, *_) = distance_residuals(local_rot, trans, dist, mask, offsets, placement)
    ang = tag_angles(placement.sensor_orientations(G), ori)
    so = np.broadcast_to(np.asarray(sigma_o, float), ang.shape[-1:])
    return np.square(rd / np.asarray(sigma_d, float)).sum(-1) + np.square(ang / so).sum(-1)


def recover(local_rot: np.ndarray, trans: np.ndarray, dist: np.ndarray, mask: np.ndarray, ori: np.ndarray,
            sigma_d, sigma_o, previous: np.ndarray | None = None, offsets: np.ndarray = REST_OFFSETS,
            placement: Placement = DEFAULT_PLACEMENT, max_step: float | None = None, refine_fn=None):
    """The best of three poses for frames far off their tags: ``local_rot (F, 24, 3, 3)`` as it is, the pose
    :func:`rebuild_from_tags` makes of it, and ``previous (F, 24, 3, 3)`` (the stream's last output: motion is
    continuous, so the last good pose is the nearest start), the last two refined
    (:func:`udp_edge.map_guidance.refine`, :data:`RECOVER_ITERS` iterations, prior :data:`RECOVER_PRIOR_DEG`
    around each, trust region ``max_step``). The best is the one of lowest :func:`measurement_cost`.
    ``refine_fn``: the same refinement run elsewhere (a model's refinement graph), ``(n·F, 24, 3, 3)`` starts,
    the ``F`` frames' starts one after another, -> refined; None: the numpy reference.
    Returns ``(local_rot (F, 24, 3, 3), replaced (F,) bool)``."""
    starts = [rebuild_from_tags(local_rot, ori, dist, mask, offsets, placement)]
    if previous is not None:
        starts.append(np.asarray(previous, np.float64))
    n, F = len(starts), len(local_rot)
    tile = lambda a, k: np.concatenate([a] * k)  # noqa: E731  the frames' inputs for k poses each, side by side
    if refine_fn is not None:
        refined = refine_fn(np.concatenate(starts))
    else:
        refined = refine(np.concatenate(starts), tile(trans, n), tile(dist, n), tile(mask, n), tile(ori, n), sigma_d,
                         sigma_o, np.deg2rad(RECOVER_PRIOR_DEG), RECOVER_ITERS, offsets, placement, max_step=max_step)
    cand = np.concatenate([local_rot, refined])  # (1 + n)·F poses: the current ones first
    cost = measurement_cost(cand, tile(trans, n + 1), tile(dist, n + 1), tile(mask, n + 1), tile(ori, n + 1),
                            sigma_d, sigma_o, offsets, placement).reshape(n + 1, F)
    pick = np.argmin(cost, 0)
    return cand.reshape((n + 1,) + local_rot.shape)[pick, np.arange(F)], pick > 0


__all__ = ["rebuild_from_tags", "recover", "worst_orientation_error", "measurement_cost", "segment_rotations", "tag_angles",
           "sphere_directions", "LIMBS",
           "RECOVER_DEG", "RECOVER_ITERS", "RECOVER_PRIOR_DEG"]
