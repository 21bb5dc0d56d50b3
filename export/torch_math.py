"""Torch mirrors of the numpy reference math in :mod:`udp_edge` (rotations, FK, sensor points, layout).

Constants (skeleton offsets, parents, sensor mounts) are taken from the numpy modules, never copied.
``tests/test_model_export.py`` checks these functions against their numpy originals.
"""
from __future__ import annotations

import numpy as np
import torch

from udp_edge.placement import DEFAULT_PLACEMENT, HEAD, ROOT
from udp_edge.skeleton import PARENTS, REST_OFFSETS

LW = 0


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last axis, written out so every ONNX exporter takes it."""
    return torch.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                        a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6) -> (..., 3, 3)`` Gram–Schmidt (columns), matching ``udp_edge.rotations`` on regular input."""
    a, b = d6[..., 0:3], d6[..., 3:6]
    c0 = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b = b - (c0 * b).sum(-1, keepdim=True) * c0
    c1 = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    c2 = cross(c0, c1)
    return torch.stack([c0, c1, c2], -1)


def forward_kinematics(local_rot: torch.Tensor, root_pos: torch.Tensor, offsets: torch.Tensor | None = None):
    """``(..., 24, 3, 3), (..., 3) -> (global_rot (..., 24, 3, 3), joints (..., 24, 3))``."""
    if offsets is None:
        offsets = torch.as_tensor(REST_OFFSETS, dtype=local_rot.dtype, device=local_rot.device)
    g = [local_rot[..., 0, :, :]]
    p = [root_pos]
    for j in range(1, 24):
        par = int(PARENTS[j])
        g.append(g[par] @ local_rot[..., j, :, :])
        p.append(p[par] + (g[par] @ offsets[..., j, :, None])[..., 0])
    return torch.stack(g, -3), torch.stack(p, -2)


def sensor_positions(global_rot: torch.Tensor, joints: torch.Tensor, offsets: torch.Tensor | None = None) -> torch.Tensor:
    """``(..., 24, 3, 3), (..., 24, 3) -> (..., 6, 3)`` for the default placement (or given mount offsets)."""
    idx = list(DEFAULT_PLACEMENT.joints)
    if offsets is None:
        offsets = torch.as_tensor(DEFAULT_PLACEMENT.offsets, dtype=joints.dtype, device=joints.device)
    return joints[..., idx, :] + (global_rot[..., idx, :, :] @ offsets[..., None])[..., 0]


def classical_mds(D: torch.Tensor) -> torch.Tensor:
    D2 = D * D
    B = -0.5 * (D2 - D2.mean(-1, keepdim=True) - D2.mean(-2, keepdim=True) + D2.mean((-1, -2), keepdim=True))
    w, V = torch.linalg.eigh(B)
    w = w.flip(-1)[..., :3].clamp_min(0.0)
    return V.flip(-1)[..., :3] * w.sqrt()[..., None, :]


def normalize_layout(X: torch.Tensor):
    """Mirror of :func:`udp_edge.layout.normalize_layout` -> ``(layout, valid)``."""
    X = X - X[..., ROOT : ROOT + 1, :]
    h, w = X[..., HEAD, :], X[..., LW, :]
    nh = h.norm(dim=-1, keepdim=True)
    ey = h / nh.clamp_min(1e-12)
    wp = w - (w * ey).sum(-1, keepdim=True) * ey
    r = wp.norm(dim=-1, keepdim=True)
    ex = wp / r.clamp_min(1e-12)
    out = X @ torch.stack([ex, ey, cross(ex, ey)], -1)
    finite = torch.isfinite(out)
    valid = (nh[..., 0] > 1e-3) & (r[..., 0] > 1e-3) & finite.all(-1).all(-1)
    return torch.where(finite, out, torch.zeros((), dtype=out.dtype)), valid


def resolve_reflections(norm: torch.Tensor) -> torch.Tensor:
    """``(..., T, 6, 3)`` normalized layouts -> resolved layouts (cumulative-parity rule of udp_edge.layout)."""
    mirror = torch.tensor([1.0, 1.0, -1.0], dtype=norm.dtype, device=norm.device)
    prev = torch.cat([norm[..., :1, :, :], norm[..., :-1, :, :]], -3)
    e_same = (norm - prev).norm(dim=-1).sum(-1)
    e_flip = (norm - prev * mirror).norm(dim=-1).sum(-1)
    flips = (e_flip < e_same).long()
    flips[..., 0] = 0
    parity = flips.cumsum(-1) % 2
    return torch.where((parity == 1)[..., None, None], norm * mirror, norm)


def schedule_tensors(alpha_bar: np.ndarray, device=None) -> torch.Tensor:
    return torch.as_tensor(alpha_bar, dtype=torch.float32, device=device)
