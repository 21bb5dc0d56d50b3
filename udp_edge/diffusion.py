"""Diffusion schedule and guided DDPM / DDIM updates (numpy; shared by training and runtime).

Schedule (udp_reference_spec.md §7.1): the reference's "sqrt" schedule is linear in ᾱ,
``ᾱ_t = 1 − (t+1)/(T+s)``, s = 0.008, t = 0..T−1, so ``β_t = 1/(T+s−t)``. The model predicts x₀.

UWB guidance uses the x₀-space gradient ``g = −∂ε/∂x̂₀`` of ``ε = Σ_valid pairs (d̂ − d)²`` (metres²,
per frame), obtained through the FK Jacobian (``g = −Jᵀ ∂ε/∂p``; root rotation and translation get 0):

* **DDPM** (spec §7.3): ``μ ← μ + λ σ²_t g`` for ``t ≤ t_start``.
  λ is per frame and in metres, so it does not depend on segment length (the reference averages over
  36·N entries in cm: its λ = 500 at N = 170 is about λ ≈ 800 here).
* **DDIM** (η = 0; not guided in the reference): before the update, for ``t ≤ t_start``,
  ``x̂₀ ← x̂₀ + λ_f Δ`` with the Gauss–Newton step ``Δ = −J_dᵀ (J_d J_dᵀ + μI)⁻¹ r`` on the valid pair
  residuals ``r = d̂ − d`` (``J_d = ∂d̂/∂x̂₀``, 15 × 144, root and translation columns zero; μ = 1e-3).
  Δ is the x₀-space gradient ``g = −2 J_dᵀ r`` preconditioned by ``(J_d J_dᵀ + μI)⁻¹/2``: same row space,
  but the step length comes from the residuals, so ``λ_f ∈ [0, 1]`` is unit-free (1 = remove the
  linearised residual) and the final step (t = 0) is guided too. A raw ``λ β_t g`` step over- or
  undershoots with 5 DDIM steps because x̂₀ is not re-predicted 20 times as in DDPM.
  Then ``ε̂ = (x_t − √ᾱ_t x̂₀)/√(1−ᾱ_t)`` and ``x_prev = √ᾱ_prev x̂₀ + √(1−ᾱ_prev) ε̂``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCHEDULE_SHIFT = 0.008


@dataclass(frozen=True)
class Schedule:
    """Tables for a T-step schedule (all ``(T,)``, float64)."""

    T: int
    alpha_bar: np.ndarray
    beta: np.ndarray
    posterior_var: np.ndarray  # σ²_t = β_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t); σ²_0 = 0
    c1: np.ndarray  # posterior mean coefficient of x̂₀
    c2: np.ndarray  # posterior mean coefficient of x_t

    @classmethod
    def linear_alpha_bar(cls, T: int = 50, s: float = SCHEDULE_SHIFT) -> "Schedule":
        t = np.arange(T, dtype=np.float64)
        ab = 1.0 - (t + 1.0) / (T + s)
        ab_prev = np.concatenate([[1.0], ab[:-1]])
        alpha = ab / ab_prev
        beta = 1.0 - alpha
        var = beta * (1.0 - ab_prev) / (1.0 - ab)
        c1 = beta * np.sqrt(ab_prev) / (1.0 - ab)
        c2 = (1.0 - ab_prev) * np.sqrt(alpha) / (1.0 - ab)
        return cls(T, ab, beta, var, c1, c2)

    def to_dict(self) -> dict:
        return {"T": self.T, "kind": "linear_alpha_bar", "shift": SCHEDULE_SHIFT,
                "alpha_bar": self.alpha_bar.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Schedule":
        if d.get("kind") != "linear_alpha_bar":
            raise ValueError(f"schedule kind {d.get('kind')!r}: only 'linear_alpha_bar' is supported")
        sch = cls.linear_alpha_bar(int(d["T"]), float(d.get("shift", SCHEDULE_SHIFT)))
        if "alpha_bar" in d and not np.allclose(sch.alpha_bar, d["alpha_bar"], atol=1e-9):
            raise ValueError("schedule: manifest alpha_bar does not match the formula")
        return sch


def ddim_timesteps(T: int, steps: int) -> np.ndarray:
    """Kept timesteps in sampling order (descending). Spec §7.4: ``range(0, T, k)`` with an integer stride
    giving exactly ``steps`` steps; ``steps == T`` keeps all."""
    if not 1 <= steps <= T:
        raise ValueError(f"steps must be in 1..{T}, got {steps}")
    k = T // steps
    kept = np.arange(0, T, k)[:steps]
    return kept[::-1].copy()


def q_sample(sch: Schedule, x0: np.ndarray, t: np.ndarray, noise: np.ndarray) -> np.ndarray:
    ab = sch.alpha_bar[t].reshape(np.shape(t) + (1,) * (x0.ndim - np.ndim(t)))
    return np.sqrt(ab) * x0 + np.sqrt(1.0 - ab) * noise


def ddim_step(sch: Schedule, x_t: np.ndarray, x0: np.ndarray, t: int, t_prev: int) -> np.ndarray:
    """η = 0 update from t to t_prev (t_prev = −1 returns x̂₀)."""
    if t_prev < 0:
        return x0
    ab, abp = sch.alpha_bar[t], sch.alpha_bar[t_prev]
    eps = (x_t - np.sqrt(ab) * x0) / np.sqrt(1.0 - ab)
    return np.sqrt(abp) * x0 + np.sqrt(1.0 - abp) * eps


def ddpm_step(sch: Schedule, x_t: np.ndarray, x0: np.ndarray, t: int, noise: np.ndarray,
              mean_shift: np.ndarray | None = None) -> np.ndarray:
    """Ancestral step t -> t−1: ``μ (+ mean_shift) + σ_t z`` (σ₀ = 0)."""
    mu = sch.c1[t] * x0 + sch.c2[t] * x_t
    if mean_shift is not None:
        mu = mu + mean_shift
    return mu + (np.sqrt(sch.posterior_var[t]) * noise if t > 0 else 0.0)


def distance_loss_grad(p: np.ndarray, d: np.ndarray, mask: np.ndarray):
    """ε and ∂ε/∂p for sensor positions ``p (..., 6, 3)``, measured ``d (..., 6, 6)``, ``mask (..., 6, 6)``.

    ``ε = Σ_{i<j, valid} (|p_i − p_j| − d_ij)²`` per frame -> ``(eps (...), grad (..., 6, 3))``.
    """
    diff = p[..., :, None, :] - p[..., None, :, :]
    dh = np.linalg.norm(diff, axis=-1)
    m = np.asarray(mask, dtype=bool) & ~np.eye(6, dtype=bool) & np.isfinite(d)
    r = np.where(m, dh - np.where(m, d, 0.0), 0.0)
    eps = 0.5 * np.sum(r * r, axis=(-1, -2))  # each pair appears twice in the symmetric matrix
    # ∂/∂p_i of Σ_{i<j} r_ij² = Σ_j 2 r_ij (p_i − p_j)/|p_i − p_j|
    coef = np.where(m, 2.0 * r / np.maximum(dh, 1e-6), 0.0)
    grad = np.einsum("...ij,...ijk->...ik", coef, diff)
    return eps, grad


def guidance_gradient(jac: np.ndarray, grad_p: np.ndarray, motion_dim: int) -> np.ndarray:
    """x₀-space guidance ``g = −Jᵀ ∂ε/∂p`` for ``jac (..., 18, 144)`` and ``grad_p (..., 6, 3)``.

    Returns ``(..., motion_dim)`` with zeros for the root rotation (0:6) and translation (144:).
    """
    g = -np.einsum("...ki,...k->...i", jac, grad_p.reshape(grad_p.shape[:-2] + (18,)))
    out = np.zeros(g.shape[:-1] + (motion_dim,))
    out[..., 6:144] = g[..., 6:144]
    return out


GN_DAMPING = 1e-3  # μ: numerical floor of the Gauss–Newton damping, shared with the fused sampler graphs


def guidance_damping(uwb_std: np.ndarray | None, prior_std: float) -> np.ndarray:
    """Per-pair damping ``(15,)`` (``placement.PAIRS`` order) of the noise-aware Gauss–Newton step.

    With x̂₀ ~ N(θ, σ_p² I) and distances d = h(θ) + n, n ~ N(0, diag σ²), the MAP correction is
    ``Δ = −J_dᵀ (J_d J_dᵀ + diag(σ²/σ_p²))⁻¹ r``: noisy pairs pull less, exact ones (σ = 0) fully.
    ``uwb_std (6, 6)`` in m (None: exact distances); ``prior_std`` in 6D-parameter units.
    """
    iu = np.triu_indices(6, 1)
    var = np.zeros(15) if uwb_std is None else np.square(np.asarray(uwb_std, float)[iu])
    return GN_DAMPING + var / float(prior_std) ** 2


def gauss_newton_step(p: np.ndarray, d: np.ndarray, mask: np.ndarray, jac: np.ndarray, motion_dim: int,
                      damping: float | np.ndarray = GN_DAMPING) -> np.ndarray:
    """Damped Gauss–Newton correction of x̂₀ toward the measured distances -> ``(..., motion_dim)``.

    ``p (..., 6, 3)`` predicted sensors, ``d (..., 6, 6)`` measured, ``mask (..., 6, 6)``,
    ``jac (..., 18, 144)`` = ∂p/∂pose6d, ``damping`` a scalar or per pair ``(..., 15)``
    (:func:`guidance_damping`). Masked pairs get zero rows; root and translation are not moved.
    """
    iu = np.triu_indices(6, 1)
    diff = p[..., iu[0], :] - p[..., iu[1], :]  # (..., 15, 3)
    dh = np.linalg.norm(diff, axis=-1)
    u = diff / np.maximum(dh, 1e-6)[..., None]
    m = (np.asarray(mask, dtype=bool) & np.isfinite(d))[..., iu[0], iu[1]]
    r = np.where(m, dh - np.where(m, d[..., iu[0], iu[1]], 0.0), 0.0)
    J = jac.reshape(jac.shape[:-2] + (6, 3, 144)).copy()
    J[..., :6] = 0.0
    Jd = np.einsum("...pk,...pki->...pi", u, J[..., iu[0], :, :] - J[..., iu[1], :, :]) * m[..., None]
    A = Jd @ np.swapaxes(Jd, -1, -2) + np.asarray(damping, float)[..., None] * np.eye(15)
    y = np.linalg.solve(A, r[..., None])[..., 0]
    out = np.zeros(p.shape[:-2] + (motion_dim,))
    out[..., :144] = -np.einsum("...pi,...p->...i", Jd, y)
    return out
