"""FK-Jacobian graph for the runtime's UWB guidance: 6D pose -> sensor positions and ∂positions/∂pose.

Analytic, so it exports to plain ONNX ops (no autograd in the graph):
``∂p_s/∂θ_j = G_parent(j) · Σ_col (∂R_j[:, col]/∂θ_j) · w_js[col]`` with ``w_js = G_jᵀ (p_s − p_j)`` for every
joint j on the chain from the root to the sensor's joint, and Gram–Schmidt derivatives
``∂c0/∂a = (I − c0c0ᵀ)/|a|``, ``∂c1/∂e = (I − c1c1ᵀ)/|e|`` with ``e = b − (c0·b)c0``, ``c2 = c0 × c1``.
Positions are relative to the root (distances do not depend on the translation).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from udp_edge.placement import DEFAULT_PLACEMENT, Placement
from udp_edge.skeleton import PARENTS, REST_OFFSETS, chain

from .torch_math import forward_kinematics, rotation_6d_to_matrix


SKEW = torch.zeros(3, 9)  # v @ SKEW = [v]× flattened; the one table of cross-product signs
for _i, _j, _k, _sgn in ((0, 1, 2, -1.0), (0, 2, 1, 1.0), (1, 0, 2, 1.0), (1, 2, 0, -1.0), (2, 0, 1, -1.0), (2, 1, 0, 1.0)):
    SKEW[_k, 3 * _i + _j] = _sgn  # skew(v)[i, j] = sgn · v[k]


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3) -> (..., 3, 3)`` cross-product matrices, as one MatMul (a lean ONNX graph)."""
    return (v @ SKEW.to(v.dtype)).reshape(v.shape[:-1] + (3, 3))


def gram_schmidt_jacobian(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6) -> (..., 3 cols, 3 rows, 6)``: ∂R[:, col]/∂θ."""
    a, b = d6[..., 0:3], d6[..., 3:6]
    eye = torch.eye(3, dtype=d6.dtype, device=d6.device)
    na = a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    c0 = a / na
    P0 = eye - c0[..., :, None] * c0[..., None, :]
    dc0_da = P0 / na[..., None]
    cb = (c0 * b).sum(-1, keepdim=True)
    e = b - cb * c0
    ne = e.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    c1 = e / ne
    de_dc0 = -(c0[..., :, None] * b[..., None, :] + cb[..., None] * eye)
    de_da = de_dc0 @ dc0_da
    de_db = P0
    dc1_de = (eye - c1[..., :, None] * c1[..., None, :]) / ne[..., None]
    zero = torch.zeros_like(dc0_da)
    D0 = torch.cat([dc0_da, zero], -1)
    D1 = dc1_de @ torch.cat([de_da, de_db], -1)
    D2 = -_skew(c1) @ D0 + _skew(c0) @ D1
    return torch.stack([D0, D1, D2], -3)


class FKJacobian(nn.Module):
    """(pose6d (B, 144), scale (B, 1)) -> (sensors (B, 6, 3), jac (B, 18, 144))."""

    def __init__(self, placement: Placement = DEFAULT_PLACEMENT, offsets: np.ndarray = REST_OFFSETS):
        super().__init__()
        self.register_buffer("offsets", torch.as_tensor(offsets, dtype=torch.float32), persistent=False)
        self.register_buffer("mount", torch.as_tensor(placement.offsets, dtype=torch.float32), persistent=False)
        self.sensor_joints = list(placement.joints)
        anc = np.zeros((24, 6), dtype=np.float32)
        for s, k in enumerate(placement.joints):
            anc[chain(k), s] = 1.0
        self.register_buffer("ancestry", torch.as_tensor(anc), persistent=False)
        self.parents = [0] + [int(p) for p in PARENTS[1:]]

    def forward(self, pose6d: torch.Tensor, scale: torch.Tensor):
        B = pose6d.shape[0]
        d6 = pose6d.reshape(B, 24, 6)
        R = rotation_6d_to_matrix(d6)
        s = scale.reshape(B, 1, 1)
        G, p = forward_kinematics(R, torch.zeros(B, 3, dtype=pose6d.dtype), self.offsets * s)
        idx = self.sensor_joints
        ps = p[:, idx] + (G[:, idx] @ (self.mount * s)[..., None])[..., 0]  # (B, 6, 3)
        rel = ps[:, None, :, :] - p[:, :, None, :]  # (B, 24, 6, 3)
        w = rel @ G  # w_js = G_jᵀ rel, as row vectors: (B, 24, 6, 3)
        D = gram_schmidt_jacobian(d6)  # (B, 24, col, row, 6)
        M = torch.einsum("bjcrq,bjsc->bjsrq", D, w)  # (B, 24, 6, 3, 6)
        eye = torch.eye(3, dtype=pose6d.dtype).expand(B, 1, 3, 3)
        Gp = torch.cat([eye, G[:, self.parents[1:]]], 1)  # parent rotation, identity for the root
        Jj = torch.einsum("bjar,bjsrq->bjsaq", Gp, M) * self.ancestry[None, :, :, None, None]
        jac = Jj.permute(0, 2, 3, 1, 4).reshape(B, 18, 144)
        return ps, jac
