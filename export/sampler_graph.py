"""Fused DDIM sampler graph: every diffusion step of a frame and its UWB guidance in one ONNX call.

The streaming runtime otherwise calls onnxruntime once per diffusion step plus once per guided step for
the FK-Jacobian, and pays numpy's per-operation cost for the Gauss–Newton solve in between: about 4 ms per
frame where the arithmetic needs well under one. This graph unrolls the K DDIM steps (η = 0, fixed
timesteps), runs the denoiser step of each from its own LSTM state, and applies the same x̂₀ correction
as :func:`udp_edge.diffusion.gauss_newton_step` for t ≤ t_start:

    x̂₀ ← x̂₀ + f · (−J_dᵀ (J_d J_dᵀ + diag μ)⁻¹ r),   r_ab = (|p_a − p_b| − d_ab)·m_ab,  J_d = ∂|p_a − p_b|/∂θ · m_ab

with ``f`` the guidance fraction (an input; 0 gives the unguided sampler), ``μ`` the per-pair damping (an
input: :func:`udp_edge.diffusion.guidance_damping`), the 15 × 15 solve done in float64 by onnxruntime's
``com.microsoft::Inverse``. Sensor positions and their Jacobian are computed level by level
of the kinematic tree, over the 16 joints that carry a sensor only (the root gets no correction): about
200 graph nodes per guided step, against ≈ 540 in ``fk_jacobian.onnx`` alone.

Inputs / outputs (B streams, S frames, K steps, layers × L denoiser state):
``x_T (B,S,147), cond (B,S,145), h0/c0 (K,layers,B,L), dist (B,S,15), pmask (B,S,15), damping (B,S,15),
fraction (1,), scale (B,)`` -> ``x0 (B,S,147), h/c (K,layers,B,L)``. Pairs are in ``udp_edge.placement.PAIRS`` order.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from udp_edge.diffusion import Schedule, ddim_timesteps
from udp_edge.placement import DEFAULT_PLACEMENT, PAIRS, Placement
from udp_edge.skeleton import DEPTH, PARENTS, REST_OFFSETS, chain

from .fk_jacobian import gram_schmidt_jacobian
from .models import Denoiser
from .torch_math import rotation_6d_to_matrix

INVERSE_DOMAIN = "com.microsoft"


class SensorPairJacobian(nn.Module):
    """Sensor positions (root-relative) and their Jacobian, compactly: one 3 × 6 block per (joint, sensor)
    pair on a sensor's chain, root excluded (guidance never rotates the root). :meth:`dense` expands it to
    the values of :class:`export.fk_jacobian.FKJacobian` with zero root columns.
    """

    def __init__(self, placement: Placement = DEFAULT_PLACEMENT, offsets: np.ndarray = REST_OFFSETS):
        super().__init__()
        chains = [chain(j) for j in placement.joints]
        depth = {j: int(DEPTH[j]) for c in chains for j in c}
        order = sorted(depth, key=lambda j: (depth[j], j))  # root first, then level by level
        self.order = order
        pos = {j: i for i, j in enumerate(order)}
        self.levels = []  # (slice into `order`, parent positions)
        for d in range(1, max(depth.values()) + 1):
            idx = [i for i, j in enumerate(order) if depth[j] == d]
            self.levels.append((slice(idx[0], idx[-1] + 1), [pos[int(PARENTS[order[i]])] for i in idx]))
        self.register_buffer("offsets", torch.as_tensor(offsets[order], dtype=torch.float32), persistent=False)
        self.register_buffer("mount", torch.as_tensor(placement.offsets, dtype=torch.float32), persistent=False)
        self.sensor_pos = [pos[j] for j in placement.joints]
        pairs = [(j, s) for s, c in enumerate(chains) for j in c if j != 0]
        self.pair_joint = [j for j, _ in pairs]
        self.pair_pos = [pos[j] for j, _ in pairs]
        self.pair_parent_pos = [pos[int(PARENTS[j])] for j, _ in pairs]
        self.pair_sensor = [s for _, s in pairs]
        self.joints = sorted({j for j, _ in pairs})  # the 15 non-root joints that move a sensor
        nj = len(self.joints)
        sel = torch.zeros(6, len(pairs), 24)  # (pair) -> (sensor, joint), for :meth:`dense`
        for p, (j, s) in enumerate(pairs):
            sel[s, p, j] = 1.0
        self.register_buffer("sel", sel, persistent=False)
        # Pair-distance rows: ∂|p_a − p_b|/∂θ_j = u_abᵀ (∂p_a/∂θ_j − ∂p_b/∂θ_j) = Σ_p W[ab, p, j] u_abᵀ Jp[p]
        W = torch.zeros(len(PAIRS), len(pairs), nj)
        for e, (a, b) in enumerate(PAIRS):
            for p, (j, s) in enumerate(pairs):
                if s in (a, b):
                    W[e, p, self.joints.index(j)] = 1.0 if s == a else -1.0
        self.register_buffer("W", W, persistent=False)
        E = torch.zeros(len(PAIRS), 6)
        E[torch.arange(len(PAIRS)), torch.as_tensor(PAIRS[:, 0])] = 1.0
        E[torch.arange(len(PAIRS)), torch.as_tensor(PAIRS[:, 1])] = -1.0
        self.register_buffer("E", E, persistent=False)
        scatter = torch.zeros(nj * 6, 144)  # compact (joint, 6D) -> pose6d columns
        for i, j in enumerate(self.joints):
            scatter[6 * i : 6 * i + 6, 6 * j : 6 * j + 6] = torch.eye(6)
        self.register_buffer("scatter", scatter, persistent=False)

    def forward(self, pose6d: torch.Tensor, scale: torch.Tensor):
        """-> ``sensors (..., 6, 3)`` and ``Jp (..., P, 3, 6)``: ∂p_s/∂θ_j for each (joint, sensor) pair."""
        lead = pose6d.shape[:-1]
        d6 = pose6d.reshape(lead + (24, 6))
        R = rotation_6d_to_matrix(d6[..., self.order, :])
        s = scale[..., None, None]
        off = self.offsets * s
        G, p = R[..., :1, :, :], torch.zeros_like(R[..., :1, :, 0])
        for sl, par in self.levels:
            Gp = G[..., par, :, :]
            G = torch.cat([G, Gp @ R[..., sl, :, :]], -3)
            p = torch.cat([p, p[..., par, :] + (Gp * off[..., sl, None, :]).sum(-1)], -2)
        sp = self.sensor_pos
        ps = p[..., sp, :] + (G[..., sp, :, :] * (self.mount * s)[..., None, :]).sum(-1)
        rel = ps[..., self.pair_sensor, :] - p[..., self.pair_pos, :]
        w = (rel[..., :, None] * G[..., self.pair_pos, :, :]).sum(-2)  # G_jᵀ rel
        D = gram_schmidt_jacobian(d6[..., self.pair_joint, :])  # (..., P, col, row, 6)
        M = (D * w[..., :, None, None]).sum(-3)  # (..., P, row, 6)
        return ps, G[..., self.pair_parent_pos, :, :] @ M

    def dense(self, Jp: torch.Tensor) -> torch.Tensor:
        """``(..., P, 3, 6) -> (..., 18, 144)`` in the layout of ``fk_jacobian.onnx``."""
        return torch.einsum("...prq,spj->...srjq", Jp, self.sel).reshape(Jp.shape[:-3] + (18, 144))

    def distance_jacobian(self, ps: torch.Tensor, Jp: torch.Tensor):
        """-> ``dh (..., 15)`` pair distances and ``Jd (..., 15, 15 × 6)`` = ∂dh/∂θ over :attr:`joints`."""
        diff = self.E @ ps
        dh = diff.norm(dim=-1)
        u = diff / dh.clamp_min(1e-6)[..., None]
        P = Jp.shape[-3]
        uJ = u @ Jp.transpose(-3, -2).reshape(Jp.shape[:-3] + (3, P * 6))  # (..., 15, P·6)
        Jd = uJ.reshape(uJ.shape[:-1] + (P, 6)).transpose(-1, -2) @ self.W  # (..., 15, 6, joints)
        return dh, Jd.transpose(-1, -2).reshape(Jd.shape[:-2] + (-1,))


class GuidedDDIM(nn.Module):
    """K unrolled DDIM steps of ``den`` with the fraction-scaled Gauss–Newton guidance for t ≤ t_start."""

    def __init__(self, den: Denoiser, steps: int, t_start: int, T: int, placement: Placement = DEFAULT_PLACEMENT):
        super().__init__()
        self.den = den
        sch = Schedule.linear_alpha_bar(T)
        self.timesteps = [int(t) for t in ddim_timesteps(T, steps)]
        ab = sch.alpha_bar
        self.coef = []
        for k, t in enumerate(self.timesteps):
            tp = self.timesteps[k + 1] if k + 1 < steps else -1
            self.coef.append((float(np.sqrt(ab[t])), float(np.sqrt(1 - ab[t])),
                              float(np.sqrt(ab[tp])) if tp >= 0 else None, float(np.sqrt(1 - ab[tp])) if tp >= 0 else None))
        self.guided = [t <= t_start for t in self.timesteps]
        self.jac = SensorPairJacobian(placement)
        self.pa, self.pb = [int(a) for a in PAIRS[:, 0]], [int(b) for b in PAIRS[:, 1]]

    def correction(self, x0, dist, pmask, damping, scale):
        """Gauss–Newton x̂₀ step ``(B, S, 147)``; mirrors :func:`udp_edge.diffusion.gauss_newton_step`."""
        ps, Jp = self.jac(x0[..., :144], scale[:, None].expand(x0.shape[:2]))
        dh, Jd = self.jac.distance_jacobian(ps, Jp)
        r = (dh - dist) * pmask
        Jd = Jd * pmask[..., None]
        # The 15 × 15 solve in float64, as the numpy reference: with μ = 1e-3 the system can be
        # ill-conditioned enough for float32 to flip the step on odd poses.
        A = (Jd @ Jd.transpose(-1, -2)).double() + damping.double()[..., None] * torch.eye(15, dtype=torch.float64)
        y = (torch.linalg.inv(A) @ r.double()[..., None])[..., 0].to(x0.dtype)
        delta = -(y[..., None, :] @ Jd)[..., 0, :] @ self.jac.scatter
        return torch.cat([delta, torch.zeros_like(x0[..., 144:])], -1)

    def forward(self, x_T, cond, h0, c0, dist, pmask, damping, fraction, scale):
        x = x_T
        hs, cs = [], []
        ctok = self.den.cond_tokens(cond)  # once for all K steps
        for k, t in enumerate(self.timesteps):
            # a constant-input embedding, so onnxruntime folds it into an initializer
            e = self.den.embed_t(torch.tensor([t]))
            x0, h, c = self.den.step_tokens(x, ctok, e, h0[k], c0[k])
            hs.append(h)
            cs.append(c)
            if self.guided[k]:
                x0 = x0 + fraction * self.correction(x0, dist, pmask, damping, scale)
            sa, s1a, sap, s1ap = self.coef[k]
            x = x0 if sap is None else sap * x0 + s1ap * (x - sa * x0) / s1a
        return x, torch.stack(hs), torch.stack(cs)


def _inverse_symbolic(g, x):
    out = g.op(f"{INVERSE_DOMAIN}::Inverse", x)
    out.setType(x.type())
    return out


def export_sampler(den: Denoiser, path, steps: int, t_start: int, T: int, opset: int) -> dict:
    """Write the fused graph for ``steps`` DDIM steps; returns its manifest entry (without sha256)."""
    import warnings

    from torch.onnx import register_custom_op_symbolic

    register_custom_op_symbolic("aten::linalg_inv", _inverse_symbolic, opset)
    g = GuidedDDIM(den, steps, t_start, T).eval()
    B, S, K = 2, 3, steps
    hd = torch.zeros(K, den.layers, B, den.latent)
    args = (torch.randn(B, S, 147), torch.randn(B, S, 145), hd, hd, torch.rand(B, S, 15) + 0.3, torch.ones(B, S, 15),
            torch.full((B, S, 15), 1e-3), torch.tensor([0.5]), torch.ones(B))
    bs = {0: "batch", 1: "seq"}
    st = {2: "batch"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(g, args, str(path), opset_version=opset, dynamo=False,
                          input_names=["x_T", "cond", "h0", "c0", "dist", "pmask", "damping", "fraction", "scale"],
                          output_names=["x0", "h", "c"], custom_opsets={INVERSE_DOMAIN: 1},
                          dynamic_axes={"x_T": bs, "cond": bs, "h0": st, "c0": st, "dist": bs, "pmask": bs, "damping": bs,
                                        "scale": {0: "batch"}, "x0": bs, "h": st, "c": st})
    return {"sampler": "ddim", "steps": steps, "timesteps": g.timesteps, "t_start": t_start, "inputs": "udp-edge-sampler/2"}
