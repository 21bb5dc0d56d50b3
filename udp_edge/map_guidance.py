"""Guidance that uses every measurement the tags give: a MAP Gauss–Newton step over the 15 UWB distances
*and* the 6 measured segment orientations (numpy reference; issue: poses that agree with every measurement).

Parameters are small rotation-vector corrections ``δ_k (3,)`` of the local rotations, ``R_k ← R_k exp([δ_k]×)``
(all 24 joints; the root's too: the pelvis tag measures it), with a Gaussian prior ``δ ~ N(0, σ_p²)`` around
the denoiser's x̂₀. A correction of joint k turns its subtree about joint k by the world vector
``ω = G_k δ_k``, so

* a tag point on joint ``j_s`` moves by ``ω × (p_s − J_k)`` for each ancestor-or-self k of ``j_s``:
  ``∂p_s/∂δ_k = −[p_s − J_k]× G_k``; a distance residual ``|p_i − p_j| − d_ij`` changes by
  ``u_ijᵀ (∂p_i − ∂p_j)``;
* a segment's orientation ``G_j`` turns by ``[ω]× G_j``; its residual, the rotation vector
  ``r_s = log(R_measᵀ G_j)``, changes by ``J_r⁻¹(r_s) G_jᵀ G_k δ_k`` (``J_r⁻¹``: SO(3)'s inverse right Jacobian).

Weighted by the errors expected (``σ_d`` per pair in m, ``σ_o`` per tag in rad), the step is
``δ = −σ_p² Jᵀ (σ_p² J Jᵀ + W⁻¹)⁻¹ r`` over the 15 + 18 residuals (masked pairs and missing tags get zero
rows), and the corrected x̂₀ carries ``R_k exp([δ_k]×)`` in its 6D columns (translation untouched).

A Poser given ``ori_noise`` runs this step: in its per-step loop through :func:`map_step`, and in the fused
``'map'`` sampler graphs through the torch mirror ``export.sampler_graph.MapCorrection`` (checked against
this reference in ``tests/test_model_export.py``).
"""
from __future__ import annotations

import numpy as np

from .features import ROT_DIMS, vector_to_motion
from .placement import DEFAULT_PLACEMENT, NUM_SENSORS, Placement
from .rotations import axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_rotation_6d, skew
from .skeleton import NUM_JOINTS, REST_OFFSETS, chain, forward_kinematics

_IU = np.triu_indices(NUM_SENSORS, 1)
# ANCESTORS[j, k]: joint k is joint j's ancestor or j itself
ANCESTORS = np.zeros((NUM_JOINTS, NUM_JOINTS), bool)
for _j in range(NUM_JOINTS):
    ANCESTORS[_j, chain(_j)] = True


def inverse_right_jacobian(r: np.ndarray) -> np.ndarray:
    """SO(3)'s ``J_r⁻¹(r)`` for rotation vectors ``(..., 3) -> (..., 3, 3)``: ``log(exp(r) exp(ψ)) ≈ r + J_r⁻¹(r) ψ``."""
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    K = skew(r)
    safe = np.where(th < 1e-6, 1.0, th)
    c = np.where(th < 1e-6, 1.0 / 12.0, 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    return np.eye(3) + 0.5 * K + c * (K @ K)


def distance_residuals(local_rot: np.ndarray, trans: np.ndarray, dist: np.ndarray, mask: np.ndarray,
                       offsets: np.ndarray = REST_OFFSETS, placement: Placement = DEFAULT_PLACEMENT):
    """Distance residuals ``(..., 15)`` (m; 0 where masked) of a pose against the measured distances, and
    ``(G, J, p, diff, dh, m)``: the FK, tag points, pair vectors and lengths and valid pairs they came from."""
    G, J = forward_kinematics(local_rot, trans, offsets)
    p = placement.sensor_positions(G, J)
    diff = p[..., _IU[0], :] - p[..., _IU[1], :]
    dh = np.linalg.norm(diff, axis=-1)
    m = (np.asarray(mask, bool) & np.isfinite(dist))[..., _IU[0], _IU[1]]
    rd = np.where(m, dh - np.where(m, dist[..., _IU[0], _IU[1]], 0.0), 0.0)
    return rd, (G, J, p, diff, dh, m)


def residuals(local_rot: np.ndarray, trans: np.ndarray, dist: np.ndarray, mask: np.ndarray, ori: np.ndarray,
              offsets: np.ndarray = REST_OFFSETS, placement: Placement = DEFAULT_PLACEMENT):
    """Distance residuals ``(..., 15)`` (m; 0 where masked) and orientation residuals ``(..., 6, 3)`` (rad;
    0 where the tag is missing) of a pose against the measurements, and the FK it came from."""
    rd, (G, J, p, diff, dh, m) = distance_residuals(local_rot, trans, dist, mask, offsets, placement)
    R = placement.sensor_orientations(G)
    ok = np.all(np.isfinite(ori), (-1, -2))
    meas = np.where(ok[..., None, None], ori, np.eye(3))
    ro = np.where(ok[..., None], matrix_to_axis_angle(np.swapaxes(meas, -1, -2) @ R), 0.0)
    return rd, ro, (G, J, p, diff, dh, m, ok)


def jacobian(local_rot, trans, dist, mask, ori, offsets=REST_OFFSETS, placement=DEFAULT_PLACEMENT):
    """Residuals and their Jacobian w.r.t. the 72 local corrections: ``r (..., 33)``, ``J (..., 33, 72)``
    (rows: 15 distances, then 6 × 3 orientations; masked rows zero)."""
    rd, ro, (G, Jt, p, diff, dh, m, ok) = residuals(local_rot, trans, dist, mask, ori, offsets, placement)
    lead = p.shape[:-2]
    joints = np.array(placement.joints)
    anc = ANCESTORS[joints].astype(float)  # (6, 24)
    # ∂p_s/∂δ_k = −[p_s − J_k]× G_k (ancestors of the tag's joint only)
    rel = p[..., :, None, :] - Jt[..., None, :, :]  # (..., 6, 24, 3)
    dp = -skew(rel) @ G[..., None, :, :, :] * anc[..., None, None]  # (..., 6, 24, 3, 3)
    u = diff / np.maximum(dh, 1e-9)[..., None]  # (..., 15, 3)
    Jd = np.einsum("...pa,...pkab->...pkb", u, dp[..., _IU[0], :, :, :] - dp[..., _IU[1], :, :, :])  # (..., 15, 24, 3)
    Jd = Jd * m[..., None, None]
    # ∂r_s/∂δ_k = J_r⁻¹(r_s) G_jsᵀ G_k
    Gs = placement.sensor_orientations(G)  # (..., 6, 3, 3)
    Jr = inverse_right_jacobian(ro)  # (..., 6, 3, 3)
    Jo = Jr[..., :, None, :, :] @ np.swapaxes(Gs, -1, -2)[..., :, None, :, :] @ G[..., None, :, :, :]  # (..., 6, 24, 3, 3)
    Jo = Jo * (anc[..., None, None] * ok[..., :, None, None, None])
    Jo = np.swapaxes(Jo, -3, -2).reshape(lead + (NUM_SENSORS * 3, NUM_JOINTS * 3))
    r = np.concatenate([rd, ro.reshape(lead + (NUM_SENSORS * 3,))], -1)
    return r, np.concatenate([Jd.reshape(lead + (15, NUM_JOINTS * 3)), Jo], -2)


def map_step(x0: np.ndarray, dist: np.ndarray, mask: np.ndarray, ori: np.ndarray, sigma_d, sigma_o, sigma_p: float,
             offsets: np.ndarray = REST_OFFSETS, placement: Placement = DEFAULT_PLACEMENT, fraction: float = 1.0):
    """The corrected x̂₀ ``(..., 147)`` after one MAP Gauss–Newton step toward the distances ``dist (..., 6, 6)``
    (``mask``) and the segment orientations ``ori (..., 6, 3, 3)`` (NaN: missing), with expected errors
    ``sigma_d`` (m, scalar or ``(15,)`` per pair) and ``sigma_o`` (rad, scalar or ``(6,)`` per tag) and the
    prior ``sigma_p`` (rad); ``fraction`` of the step."""
    x0 = np.asarray(x0, np.float64)
    local, trans = vector_to_motion(x0)
    r, J = jacobian(local, trans, dist, mask, ori, offsets, placement)
    var = np.concatenate([np.broadcast_to(np.square(np.asarray(sigma_d, float)), (15,)),
                          np.repeat(np.broadcast_to(np.square(np.asarray(sigma_o, float)), (NUM_SENSORS,)), 3)])
    A = sigma_p**2 * J @ np.swapaxes(J, -1, -2) + np.diag(var)
    y = np.linalg.solve(A, r[..., None])[..., 0]
    delta = -fraction * sigma_p**2 * np.einsum("...ri,...r->...i", J, y)  # (..., 72)
    lead = x0.shape[:-1]
    R = local @ axis_angle_to_matrix(delta.reshape(lead + (NUM_JOINTS, 3)))
    out = x0.copy()
    out[..., ROT_DIMS] = matrix_to_rotation_6d(R).reshape(lead + (NUM_JOINTS * 6,))
    return out


def combined_prior(sigma_p: float, sigma_t: float | None) -> tuple[float, float]:
    """The refinement's priors ``N(0, σ_p²) · N(prev, σ_t²)`` on a correction as one ``N(w · prev, σ²)``:
    ``(σ², w)`` with ``1/σ² = 1/σ_p² + 1/σ_t²`` and ``w = σ²/σ_t²``; ``(σ_p², 0)`` without ``σ_t``."""
    if sigma_t is None:
        return float(sigma_p) ** 2, 0.0
    s2 = 1.0 / (1.0 / sigma_p**2 + 1.0 / sigma_t**2)
    return s2, s2 / sigma_t**2


MAX_REFINE_ITERS = 10  # more is never needed: the MAP pose converges in 2-3 (MODEL_CARD.md)
# The refinement's trust region (step_scale), degrees per joint and iteration: the normal corrections of a
# frame stay below it; a frame far off its tags converges over the next frames instead of in one step of a
# linearisation that no longer holds (MODEL_CARD.md has the sweep)
REFINE_MAX_STEP_DEG = 20.0


def step_scale(step: np.ndarray, max_step: float) -> np.ndarray:
    """The factor ``(...,)`` in (0, 1] that shrinks a Gauss–Newton step ``(..., 72)`` (24 joints' rotation
    vectors) so that no joint turns by more than ``max_step`` rad: the whole step is scaled, so it keeps its
    direction (a trust region on the linearisation, which holds for small rotations only)."""
    big = np.linalg.norm(step.reshape(step.shape[:-1] + (NUM_JOINTS, 3)), axis=-1).max(-1)
    return np.minimum(1.0, max_step / np.maximum(big, 1e-12))


def refine(local_rot: np.ndarray, trans: np.ndarray, dist: np.ndarray, mask: np.ndarray, ori: np.ndarray, sigma_d,
           sigma_o, sigma_p: float, iters: int = 2, offsets: np.ndarray = REST_OFFSETS,
           placement: Placement = DEFAULT_PLACEMENT, prev: np.ndarray | None = None, sigma_t: float | None = None,
           return_correction: bool = False, max_step: float | None = None):
    """The MAP pose near a sampled one: ``iters`` Gauss–Newton iterations over the distances and segment
    orientations (as :func:`map_step`), with the prior ``δ ~ N(0, σ_p²)`` on the *total* correction from the
    sampled ``local_rot (..., 24, 3, 3)`` (so iterating converges to the MAP pose instead of drifting from
    the sample step by step). Returns the refined local rotations; the translation is not moved.

    Each iteration linearises at the current pose ``R = R₀ exp(d)`` and solves for the new total correction
    ``x = −σ_p² Jᵀ (σ_p² J Jᵀ + W⁻¹)⁻¹ (r − J d)`` (the minimiser of ``|r + J(x − d)|²_W + |x|²/σ_p²``), then
    sets ``R = R₀ exp(x)``. The sampler's guidance takes one damped step of this per guided diffusion step;
    the denoiser's x̂₀ then moves on, so the pose it ends with still sits off the measurements (on motion
    unlike the training set, segments ~4° from the tags, MODEL_CARD.md); refining the output closes that.

    ``prev (..., 72)`` and ``sigma_t`` (rad) add a second prior ``x ~ N(prev, σ_t²)`` (a stream's previous
    correction: the correction then follows the measurements over time instead of each frame's noise);
    the two priors make one, ``N(μ, σ²)`` with ``1/σ² = 1/σ_p² + 1/σ_t²``, ``μ = σ² prev / σ_t²``, and the
    iteration solves for ``x − μ``. ``return_correction``: also return the total correction ``x (..., 72)``.
    ``max_step`` (rad): the trust region of each iteration (:func:`step_scale`); None: the full step."""
    R0 = np.asarray(local_rot, np.float64)
    lead = R0.shape[:-3]
    var = np.concatenate([np.broadcast_to(np.square(np.asarray(sigma_d, float)), (15,)),
                          np.repeat(np.broadcast_to(np.square(np.asarray(sigma_o, float)), (NUM_SENSORS,)), 3)])
    s2, w = combined_prior(sigma_p, None if prev is None else sigma_t)
    mu = np.zeros(lead + (NUM_JOINTS * 3,)) if w == 0.0 else w * np.broadcast_to(prev, lead + (NUM_JOINTS * 3,))
    # start from the prior's mean: with a stream's previous correction, the first linearisation is then
    # close to where the iterations end
    x = mu
    R = R0 if w == 0.0 else R0 @ axis_angle_to_matrix(mu.reshape(lead + (NUM_JOINTS, 3)))
    for _ in range(int(iters)):
        r, J = jacobian(R, trans, dist, mask, ori, offsets, placement)
        b = r - np.einsum("...ri,...i->...r", J, x - mu)  # x: the current total correction, log(R₀ᵀ R)
        A = s2 * J @ np.swapaxes(J, -1, -2) + np.diag(var)
        y = np.linalg.solve(A, b[..., None])[..., 0]
        x_new = mu - s2 * np.einsum("...ri,...r->...i", J, y)
        if max_step is not None:
            x_new = x + step_scale(x_new - x, max_step)[..., None] * (x_new - x)
        x = x_new
        R = R0 @ axis_angle_to_matrix(x.reshape(lead + (NUM_JOINTS, 3)))
    return (R, x) if return_correction else R


__all__ = ["map_step", "refine", "combined_prior", "step_scale", "MAX_REFINE_ITERS", "REFINE_MAX_STEP_DEG", "jacobian", "residuals", "inverse_right_jacobian", "ANCESTORS"]
