"""Fused DDIM sampler graph: every diffusion step of a frame and its UWB guidance in one ONNX call.

The streaming runtime otherwise calls onnxruntime once per diffusion step plus once per guided step for
the FK-Jacobian, and pays numpy's per-operation cost for the Gauss–Newton solve in between: about 4 ms per
frame where the arithmetic needs well under one. This graph unrolls the K DDIM steps (η = 0, fixed
timesteps), runs the denoiser step of each from its own LSTM state, and applies the same x̂₀ correction
as :func:`udp_edge.diffusion.gauss_newton_step` for t ≤ t_start:

    x̂₀ ← x̂₀ + f · (−J_dᵀ (J_d J_dᵀ + diag μ)⁻¹ r),   r_ab = (|p_a − p_b| − d_ab)·m_ab,  J_d = ∂|p_a − p_b|/∂θ · m_ab

with ``f`` the guidance fraction (an input; 0 gives the unguided sampler), ``μ`` the per-pair damping (an
input: :func:`udp_edge.diffusion.guidance_damping`), the 15 × 15 solve done in float64 by onnxruntime's
``com.microsoft::Inverse``. Sensor positions and the distance Jacobian are computed over the 16 joints
on the sensors' chains only, in closed form (:class:`DistanceJacobian`; the root gets no correction).

Inputs / outputs (B streams, S frames, K steps, layers × L denoiser state):
``x_T (B,S,147), cond (B,S,145), h0/c0 (K,layers,B,L), dist (B,S,15), pmask (B,S,15), damping (B,S,15),
fraction (1,), scale (B,)`` -> ``x0 (B,S,147), h/c (K,layers,B,L)``. Pairs are in ``udp_edge.placement.PAIRS`` order.

With ``lstm_weights="int8"`` (the default export) the graph takes one frame per call (S = 1): the LSTM is
written out as its cell, ``[x ; h] @ W`` per layer, and those products run as onnxruntime's
``com.microsoft::MatMulNBits`` with 8-bit weights in blocks of 32 and int8 arithmetic (accuracy level 4).
At batch 1 an LSTM step is a matrix-vector product whose cost is the weight traffic: the `edge` model's
4.5 MB of float32 LSTM weights do not fit a 2 MB L2 and stream from L3 at each of a frame's 10 LSTM
steps. The activations are quantized per row and block, so a stream's result does not depend on what
else is in the batch (unlike ``DynamicQuantizeLSTM``, whose per-tensor activation scale couples the
frames and streams of a call), and ``push`` and ``estimate`` stay equal.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from udp_edge.diffusion import Schedule, ddim_timesteps
from udp_edge.placement import DEFAULT_PLACEMENT, PAIRS, Placement
from udp_edge.skeleton import DEPTH, PARENTS, REST_OFFSETS, chain, pointer_jumps

from .fk_jacobian import SKEW, _skew
from .graph_io import export_graph
from .models import Denoiser
from .torch_math import rotation_6d_to_matrix

INVERSE_DOMAIN = "com.microsoft"


def _expand(src: tuple, dst: tuple, pick) -> torch.Tensor:
    """0/1 matrix ``(prod src, prod dst)`` sending source entry ``pick(*dst_index)`` to each destination slot
    (none where ``pick`` returns None: that slot stays 0)."""
    out = torch.zeros(int(np.prod(src)), int(np.prod(dst)))
    for n, idx in enumerate(np.ndindex(*dst)):
        k = pick(*idx)
        if k is not None:
            out[int(np.ravel_multi_index(k, src)), n] = 1.0
    return out


def _const_product(x, y, a, b, s):
    """``((x @ a) * (y @ b)) @ s``: a bilinear product of flattened operands through constant 0/1 tables (from
    :func:`_expand` / :func:`_reduce`): three MatMuls and a Mul, where onnxruntime runs a batched MatMul of
    small matrices as one tiny GEMM per matrix."""
    return ((x @ a) * (y @ b)) @ s


def _reduce(src: tuple, dst: tuple, to) -> torch.Tensor:
    """0/1 matrix ``(prod src, prod dst)`` summing each source slot into destination ``to(*src_index)``."""
    out = torch.zeros(int(np.prod(src)), int(np.prod(dst)))
    for n, idx in enumerate(np.ndindex(*src)):
        out[n, int(np.ravel_multi_index(to(*idx), dst))] = 1.0
    return out


class DistanceJacobian(nn.Module):
    """Pair distances and their Jacobian over the 6D rotations of the joints on the sensors' chains, in few
    and small graph nodes: each onnxruntime node costs ~0.3 µs plus, for broadcasting or batched 3 × 3
    products, far more than its arithmetic, and three guided steps run per frame.

    Joints ``order``: the J joints on a sensor chain, root first, then level by level. Row-vector
    homogeneous transforms ``M_j = [[G_jᵀ, 0], [p_jᵀ, 1]]`` are products of the local ones up the chain,
    formed by pointer jumping (⌈log₂ depth⌉ batched products instead of one per level). Positions are
    root-relative at unit scale: every offset scales with the body, so distances and their derivatives
    are linear in ``scale``, which the caller applies.

    Derivative: a change of joint j's 6D parameters θ = (a, b) turns its subtree by the world angle
    ``G_parent ω`` with ``ω = vee(δR Rᵀ)``; for Gram–Schmidt ``R = [c0 c1 c2]``,
    ``ω = (c2·δe/|e|) c0 − (c2·δa/|a|) c1 + (c1·δa/|a|) c2`` with ``c2·δe = c2·δb − (c0·b)(c2·δa)/|a|``.
    So ``∂d_e/∂θ_j = (r_ej × u_e)ᵀ G_j W_j`` with ``r_ej`` the part of ``p_a − p_b`` that joint j moves
    (``±(p_s − p_j)``) and ``W_j`` (3 × 6) the rows of ω above in the joint's frame. Only the (pair,
    joint) combinations where joint j is on exactly one of the pair's chains are non-zero (turning a
    common ancestor moves both sensors rigidly); those are the ones computed. The root moves no pair.
    """

    def __init__(self, placement: Placement = DEFAULT_PLACEMENT, offsets: np.ndarray = REST_OFFSETS):
        super().__init__()
        chains = [chain(j) for j in placement.joints]
        self.order = order = sorted({j for c in chains for j in c}, key=lambda j: (int(DEPTH[j]), j))
        J, pos = len(order), {j: i for i, j in enumerate(order)}
        sel = torch.zeros(147, J * 6)  # x0 -> 6D of the chain joints
        for i, j in enumerate(order):
            sel[6 * j : 6 * j + 6, 6 * i : 6 * i + 6] = torch.eye(6)
        self.register_buffer("sel", sel, persistent=False)
        last = torch.zeros(J, 4, 4)  # local transform's constant part: bottom row [offset, 1]
        last[:, 3, 3] = 1.0
        for i, j in enumerate(order):
            if j != 0:
                last[i, 3, :3] = torch.as_tensor(offsets[j], dtype=torch.float32)
        self.register_buffer("last", last.reshape(J, 16), persistent=False)
        # rows [c0; c1; c2] (9 values) into the top-left 3 × 3 of a flattened 4 × 4: a MatMul, where F.pad
        # exports as a dozen shape nodes
        self.register_buffer("rot_to_m", _expand((3, 3), (4, 4), lambda r, c: (r, c) if r < 3 and c < 3 else None),
                             persistent=False)
        self.jumps = []  # per pointer-jumping round: the 2^k-th ancestor (identity where there is none)
        for k, (anc, has) in enumerate(pointer_jumps([pos[int(PARENTS[j])] if j != 0 else -1 for j in order])):
            v = torch.as_tensor(has, dtype=torch.float32)[:, None]
            self.register_buffer(f"jump_v{k}", v, persistent=False)
            self.register_buffer(f"jump_i{k}", (1.0 - v) * torch.eye(4).reshape(16), persistent=False)
            self.jumps.append(anc.tolist())
        self.sensor_pos = [pos[j] for j in placement.joints]
        combos = []  # (joint position, pair, sensor of the pair on the joint's chain, sign)
        for e, (a, b) in enumerate(PAIRS):
            for i, j in enumerate(order):
                on_a, on_b = j in chains[int(a)], j in chains[int(b)]
                if j != 0 and on_a != on_b:
                    combos.append((i, e, int(a) if on_a else int(b), 1.0 if on_a else -1.0))
        self.c_joint, self.c_pair, self.c_sensor = ([c[k] for c in combos] for k in range(3))
        self.register_buffer("c_sign", torch.tensor([c[3] for c in combos])[:, None], persistent=False)
        where = np.full((len(PAIRS), J), len(combos))  # dense (pair, joint) -> combo, or the zero row
        for n, (i, e, _, _) in enumerate(combos):
            where[e, i] = n
        self.dense_index = where.reshape(-1).tolist()
        scatter = sel.t().clone()  # Jacobian columns -> motion channels; the root (first) moves none
        scatter[:6] = 0.0
        self.register_buffer("scatter", scatter, persistent=False)
        # constant-weight products: cross products and (3 × 6)-matrix-vector products as MatMul + Mul
        # (x × y)_i = Σ_j [x]×[i, j] y_j, the six terms x_k y_j of SKEW[k, 3i + j]
        terms = sorted((int(i), int(k), int(j), float(SKEW[k, 3 * i + j]))
                       for k, ij in SKEW.nonzero().tolist() for i, j in [divmod(ij, 3)])
        cx = torch.zeros(3, 6), torch.zeros(3, 6), torch.zeros(6, 3)
        for n, (i, k, j, sgn) in enumerate(terms):
            cx[0][k, n], cx[1][j, n], cx[2][n, i] = 1.0, 1.0, sgn
        for n, t in enumerate(("cross_x", "cross_y", "cross_sum")):
            self.register_buffer(t, cx[n], persistent=False)
        self.register_buffer("vec_expand", torch.eye(3).repeat_interleave(6, 1), persistent=False)  # (3, 18)
        self.register_buffer("vec_sum", torch.eye(6).repeat(3, 1), persistent=False)  # (18, 6)
        # Batched 4 × 4 and 3 × 3 products as expand / multiply / sum with constant 2-D matrices: onnxruntime
        # runs a batched MatMul as one small GEMM per matrix, whose per-call cost dominates at batch 16.
        self.register_buffer("mm_a", _expand((4, 4), (4, 4, 4), lambda i, m, k: (i, m)), persistent=False)
        self.register_buffer("mm_b", _expand((4, 4), (4, 4, 4), lambda i, m, k: (m, k)), persistent=False)
        self.register_buffer("mm_sum", _reduce((4, 4, 4), (4, 4), lambda i, m, k: (i, k)), persistent=False)
        # [mount, 1] @ M_s as (M_s flattened * mount_x) @ row_sum, mount_x[s, 4m + k] = [mount, 1][s, m]
        mount = torch.cat([torch.as_tensor(placement.offsets, dtype=torch.float32), torch.ones(6, 1)], 1)
        self.register_buffer("mount_x", mount.repeat_interleave(4, 1), persistent=False)
        self.register_buffer("row_sum", torch.eye(4).repeat(4, 1)[:, :3].contiguous(), persistent=False)  # (16, 3)
        # Z[r, q] = Σ_k G[r, k] W[k, q] with G[r, k] = M[4k + r] (M holds Gᵀ) and W[k, q] = W[6k + q]
        self.register_buffer("gw_g", _expand((4, 4), (3, 3, 6), lambda r, k, q: (k, r)), persistent=False)
        # W's rows [w0 (6)], [w1 (3), 0, 0, 0], [w2 (3), 0, 0, 0]: only the 12 non-zero entries go in
        gw_w = _expand((3, 6), (3, 3, 6), lambda r, k, q: (k, q))
        self.register_buffer("gw_w", gw_w[[q for q in range(18) if q % 6 < 3 or q < 6]].contiguous(), persistent=False)
        self.register_buffer("gw_sum", _reduce((3, 3, 6), (3, 6), lambda r, k, q: (r, q)), persistent=False)
        self.pa, self.pb = [int(a) for a in PAIRS[:, 0]], [int(b) for b in PAIRS[:, 1]]

    def _cross(self, x, y):
        return _const_product(x, y, self.cross_x, self.cross_y, self.cross_sum)

    def gram_schmidt(self, d6):
        """6D rotations ``(..., 6)`` -> their columns ``c0, c1, c2`` and the parts ``|a|, |e|, c0·b`` ``(..., 1)``
        (:func:`export.torch_math.rotation_6d_to_matrix`'s arithmetic, the cross product as constant products)."""
        a, b = d6[..., :3], d6[..., 3:]
        na = a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        c0 = a / na
        cb = (c0 * b).sum(-1, keepdim=True)
        e = b - cb * c0
        ne = e.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        c1 = e / ne
        return c0, c1, self._cross(c0, c1), na, ne, cb

    def _mm4(self, a, b):
        """Row-major 4 × 4 products of ``(..., 16)`` flattened matrices."""
        return _const_product(a, b, self.mm_a, self.mm_b, self.mm_sum)

    def chain_pose(self, x0: torch.Tensor):
        """``x0 (N, 147)`` -> the chain joints' Gram–Schmidt columns and 6D parts ``(c0, c1, c2, a-norm, e-norm,
        c0·b)`` each ``(N, J, ·)``, their row-vector world transforms ``M (N, J, 16)`` (Gᵀ top-left, position
        in 12:15), sensor points ``ps (N, 6, 3)``, pair distances ``dh (N, 15)`` and directions ``u (N, 15, 3)``,
        and ``w (N, P, 3)``: for each (joint, pair) combination, ``r × u`` with ``r`` the part of the pair's
        difference the joint moves; all at unit scale."""
        J = len(self.order)
        c0, c1, c2, na, ne, cb = self.gram_schmidt((x0 @ self.sel).reshape(-1, J, 6))
        # row-vector local transforms [[Rᵀ, 0], [offset, 1]], then products up the chains
        M = torch.cat([c0, c1, c2], -1) @ self.rot_to_m + self.last  # (N, J, 16)
        for k, idx in enumerate(self.jumps):
            M = self._mm4(M, M[:, idx] * getattr(self, f"jump_v{k}") + getattr(self, f"jump_i{k}"))
        ps = (M[:, self.sensor_pos] * self.mount_x) @ self.row_sum  # [mount, 1] @ M_s: (N, 6, 3)
        diff = ps[:, self.pa] - ps[:, self.pb]
        dh = diff.norm(dim=-1)
        u = diff / dh.clamp_min(1e-6)[..., None]  # (N, 15, 3)
        r = (ps[:, self.c_sensor] - M[:, self.c_joint, 12:15]) * self.c_sign  # (N, P, 3)
        w = self._cross(r, u[:, self.c_pair])
        return (c0, c1, c2, na, ne, cb), M, ps, dh, u, w

    def forward(self, x0: torch.Tensor):
        """``x0 (N, 147)`` -> ``dh (N, 15)`` pair distances and ``Jd (N, 15, J·6)`` at unit scale."""
        # shapes written with -1 for the batch: a dynamic size costs a chain of Shape/Gather/Concat nodes
        J, E = len(self.order), len(PAIRS)
        (c0, c1, c2, na, ne, cb), M, ps, dh, u, w = self.chain_pose(x0)
        # W_j rows (ω's coefficients of k = G_jᵀ w): [−(c0·b)/(|a||e|) c2, c2/|e|], [−c2/|a|, 0], [c1/|a|, 0]
        W = torch.cat([-cb / (na * ne) * c2, c2 / ne, -c2 / na, c1 / na], -1)  # W's non-zero entries (N, J, 12)
        Z = _const_product(M, W, self.gw_g, self.gw_w, self.gw_sum)  # G_j W_j: (N, J, 18)
        Jc = ((w @ self.vec_expand) * Z[:, self.c_joint]) @ self.vec_sum  # (N, P, 6)
        Jd = torch.cat([Jc, Jc[:, :1] * 0.0], 1)[:, self.dense_index].reshape(-1, E, J * 6)  # zero row for the rest
        return dh, Jd


# R (9,) @ VEE_TRACE -> [vee((R − Rᵀ)/2), trace R]: vee((R − Rᵀ)/2)_k = ½ Σ_ij SKEW[k, 3i + j] R[i, j]
VEE_TRACE = torch.cat([0.5 * SKEW.t(), torch.eye(3).reshape(9, 1)], 1)


class MapCorrection(nn.Module):
    """The MAP Gauss–Newton x̂₀ step over the 15 distances and the 6 segment orientations; mirrors
    :func:`udp_edge.map_guidance.map_step` (rotation-vector corrections ``R_k ← R_k exp([δ_k]×)`` of the
    local rotations, every joint's 6D re-orthonormalised, translation untouched).

    Only the chain joints (``DistanceJacobian.order``) move a tag, so only they get a correction (the
    reference's other columns are zero, and its prior keeps them at 0). Rows, as the reference: a distance
    ``∂d_e/∂δ_k = (r × u)ᵀ G_k`` for the (joint, pair) combinations of :class:`DistanceJacobian` (turning a
    common ancestor, the root included, moves a pair rigidly); an orientation residual
    ``r_s = log(R_measᵀ G_s)`` changes by ``J_r⁻¹(r_s) G_sᵀ G_k`` for the ancestors-or-self k of the tag's
    joint. With the damping ``μ = σ²/σ_p²`` of each residual the step is ``δ = −f Jᵀ (J Jᵀ + diag μ)⁻¹ r``
    (the reference's ``−σ_p² Jᵀ (σ_p² J Jᵀ + diag σ²)⁻¹ r``), the 33 × 33 solve in float64.
    """

    def __init__(self, jac: DistanceJacobian, placement: Placement = DEFAULT_PLACEMENT):
        super().__init__()
        self.jac = jac
        order, J = jac.order, len(jac.order)
        anc = torch.zeros(6, J)  # tag s's joint has chain joint i as ancestor-or-self
        for s, js in enumerate(placement.joints):
            for i, j in enumerate(order):
                anc[s, i] = float(j in chain(js))
        spread = torch.zeros(J * 3, 72)  # chain-joint corrections -> all 24 joints' (3 each)
        for i, j in enumerate(order):
            spread[3 * i:3 * i + 3, 3 * j:3 * j + 3] = torch.eye(3)
        self.register_buffer("spread", spread, persistent=False)
        self.register_buffer("pad_pairs", torch.eye(len(PAIRS), len(PAIRS) + 18), persistent=False)  # (15, 33)
        self.register_buffer("pad_tags", torch.cat([torch.zeros(6, len(PAIRS)), torch.eye(6).repeat_interleave(3, 1)], 1),
                             persistent=False)  # (6, 33): each tag's damping on its three rows
        # Batched 3 × 3 products as (x @ A) * (y @ B) @ S with constant tables (the DistanceJacobian's way):
        # onnxruntime runs a batched MatMul as one tiny GEMM per matrix, 384 of them for the orientation rows.
        # M (…, 16) holds Gᵀ row-major in its top-left: Gᵀ[r, c] at (r, c) of a 4 × 4, G[m, k] at (k, m).
        self._table("gw", _expand((4, 4), (3, 3), lambda a, b: (a, b)), _expand((3,), (3, 3), lambda a, b: (b,)),
                    _reduce((3, 3), (3,), lambda a, b: (a,)))  # Gᵀ w
        self._table("rel", _expand((3, 3), (3, 3, 3), lambda i, k, m: (m, i)), _expand((4, 4), (3, 3, 3), lambda i, k, m: (k, m)),
                    _reduce((3, 3, 3), (3, 3), lambda i, k, m: (i, k)) @ VEE_TRACE)  # R_measᵀ G, straight to [vee, trace]
        self._table("jg", _expand((3, 3), (3, 3, 3), lambda a, b, m: (a, m)), _expand((4, 4), (3, 3, 3), lambda a, b, m: (m, b)),
                    _reduce((3, 3, 3), (3, 3), lambda a, b, m: (a, b)))  # J_r⁻¹ G_sᵀ
        # the first two columns of R exp([δ]×), R given by its columns [c0, c1, c2] (R[i, m] at 3m + i)
        self._table("rot", _expand((3, 3), (3, 2, 3), lambda i, k, m: (m, i)), _expand((3, 3), (3, 2, 3), lambda i, k, m: (m, k)),
                    _reduce((3, 2, 3), (6,), lambda i, k, m: (3 * k + i,)))
        # every chain joint's G_k side by side, (3, J·3): the right factor of all (tag, joint) blocks J_r⁻¹ G_sᵀ G_k
        self.g_cols = [int(np.ravel_multi_index((k, c, b), (J, 4, 4))) for b, k, c in np.ndindex(3, J, 3)]  # of M (N, J·16)
        self.register_buffer("anc_rows", anc.repeat_interleave(3, 0).repeat_interleave(3, 1),
                             persistent=False)  # (18, J·3): tag s's rows, joint k's columns
        self.register_buffer("tag_rows", torch.eye(6).repeat_interleave(3, 1), persistent=False)  # (6, 18)

    def _table(self, name, a, b, s):
        for k, t in zip("abs", (a, b, s)):
            self.register_buffer(f"{name}_{k}", t.contiguous(), persistent=False)

    def _product(self, name, x, y):
        """The constant-table product ``name`` of flattened operands ``x (..., ·)`` and ``y (..., ·)``."""
        return _const_product(x, y, *(getattr(self, f"{name}_{k}") for k in "abs"))

    # Written for a lean graph (each onnxruntime node costs ~0.3 µs and three guided steps run per frame):
    # cross-product matrices and the vee map as one MatMul with the SKEW table, [v]×² as v vᵀ − |v|² I.

    @staticmethod
    def _log(vt):
        """Rotation vectors ``(..., 3)`` of the rotations whose ``[vee((R − Rᵀ)/2), trace R]`` is ``vt (..., 4)``
        (``R (9,) @ VEE_TRACE``; angles below 180°)."""
        v, tr = vt[..., :3], vt[..., 3:]
        s = v.norm(dim=-1, keepdim=True)
        th = torch.atan2(s, 0.5 * (tr - 1.0))
        return v * torch.where(s > 1e-7, th / s.clamp_min(1e-7), torch.ones_like(s))

    @staticmethod
    def _square(v, th2):
        """``[v]×² = v vᵀ − |v|² I`` for ``v (..., 3)``, ``th2 = |v|² (..., 1, 1)``."""
        return v[..., :, None] * v[..., None, :] - th2 * torch.eye(3)

    @classmethod
    def _inv_right_jacobian(cls, r):
        """SO(3)'s ``J_r⁻¹(r) = I + K/2 + c(θ) K²``; ``c`` by its series below 0.2 rad, where the closed
        form cancels in float32."""
        th2 = (r * r).sum(-1, keepdim=True)[..., None]
        th = th2.sqrt()
        t = th.clamp_min(0.2)
        closed = 1.0 / (t * t) - (1.0 + torch.cos(t)) / (2.0 * t * torch.sin(t))
        c = torch.where(th < 0.2, 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0, closed)
        return torch.eye(3) + 0.5 * _skew(r) + c * cls._square(r, th2)

    @classmethod
    def _exp(cls, d):
        """``exp([d]×) (..., 3, 3)`` of rotation vectors ``(..., 3)`` (Rodrigues; series near 0)."""
        th2 = (d * d).sum(-1, keepdim=True)[..., None]
        th = th2.sqrt()
        small = th < 1e-3
        t = th.clamp_min(1e-3)
        a = torch.where(small, 1.0 - th2 / 6.0, torch.sin(t) / t)
        b = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(t)) / (t * t))
        return torch.eye(3) + a * _skew(d) + b * cls._square(d, th2)

    def forward(self, x0, dist, pmask, damping, ori, omask, ori_damping, scale, fraction):
        """``x0 (B, S, 147)``, ``dist/pmask/damping (B, S, 15)`` (PAIRS order; damping σ²/σ_p²), ``ori (B, S, 6, 3, 3)``
        measured segment orientations (anything where ``omask (B, S, 6)`` is 0), ``ori_damping (6,)``,
        ``scale (B,)``, ``fraction (1,)`` -> the corrected x̂₀ ``(B, S, 147)``."""
        flat = x0.reshape(-1, 147)
        Jm, r = self.linearise(flat, dist, pmask, ori, omask, scale)
        mu = damping.reshape(-1, len(PAIRS)) @ self.pad_pairs + ori_damping @ self.pad_tags  # (N, 33)
        delta = -fraction * self.solve(Jm, r, mu) @ self.spread  # (N, 72)
        return self.rotate(flat, delta).reshape(x0.shape)

    def linearise(self, flat, dist, pmask, ori, omask, scale):
        """Residuals ``r (N, 33)`` (15 distances, then 6 × 3 orientations) of the poses ``flat (N, 147)`` and
        their Jacobian ``Jm (N, 33, J·3)`` over the chain joints' corrections (inputs as :meth:`forward`'s)."""
        jac = self.jac
        J, E = len(jac.order), len(PAIRS)
        _, M, ps, dh, u, w = jac.chain_pose(flat)  # M (N, J, 16): Gᵀ of the chain joints in its top-left
        sm = (scale[:, None, None] * pmask).reshape(-1, E)
        rd = dh * sm - dist.reshape(-1, E) * pmask.reshape(-1, E)
        Jdc = self._product("gw", M[:, jac.c_joint], w)  # (N, P, 3): G_kᵀ (r × u)
        Jd = torch.cat([Jdc, Jdc[:, :1] * 0.0], 1)[:, jac.dense_index].reshape(-1, E, J * 3) * sm[..., None]
        Ms = M[:, jac.sensor_pos]  # (N, 6, 16)
        om = omask.reshape(-1, 6)
        ro = self._log(self._product("rel", ori.reshape(-1, 6, 9), Ms)) * om[..., None]  # (N, 6, 3): log(R_measᵀ G_s)
        Jr = self._inv_right_jacobian(ro).reshape(-1, 6, 9)
        # (N, 18, J·3), rows (tag, axis), columns (joint, axis): J_r⁻¹ G_sᵀ G_k, one (18 × 3)(3 × J·3) product per pose
        Jo = self._product("jg", Jr, Ms).reshape(-1, 18, 3) @ M.reshape(-1, J * 16)[:, self.g_cols].reshape(-1, 3, J * 3)
        Jo = Jo * self.anc_rows * (om @ self.tag_rows)[..., None]
        return torch.cat([Jd, Jo], 1), torch.cat([rd, ro.reshape(-1, 18)], 1)  # (N, 33, J·3), (N, 33)

    @staticmethod
    def solve(Jm, b, mu):
        """``Jᵀ (J Jᵀ + diag μ)⁻¹ b`` ``(N, J·3)`` for ``Jm (N, 33, J·3)``, ``b, μ (N, 33)``; the solve in float64."""
        A = (Jm @ Jm.transpose(-1, -2)).double() + mu.double()[..., None] * torch.eye(Jm.shape[1], dtype=torch.float64)
        y = (torch.linalg.inv(A) @ b.double()[..., None]).to(Jm.dtype)
        return (y.transpose(-1, -2) @ Jm)[:, 0]

    def rotate(self, flat, delta):
        """``flat (N, 147)`` with every joint's rotation ``R ← R exp([δ]×)`` for ``delta (N, 72)``, its 6D
        re-orthonormalised, the translation untouched."""
        R = torch.cat(self.jac.gram_schmidt(flat[:, :144].reshape(-1, 24, 6))[:3], -1)  # (N, 24, 9): columns
        d6 = self._product("rot", R, self._exp(delta.reshape(-1, 24, 3)).reshape(-1, 24, 9)).reshape(-1, 144)
        return torch.cat([d6, flat[:, 144:]], -1)


CELL_WEIGHT = "lstm_cell_w"  # initializer-name prefix of the cell products that get 8-bit weights
CELL_BLOCK = 32  # inputs per scale of weights and activations; 128 is 6 % faster but breaks batch independence at batch 16


class LSTMCell(nn.Module):
    """One time step of a multi-layer ``nn.LSTM`` (eval mode) as explicit products: ``gates = [x ; h] @ W + b``."""

    def __init__(self, lstm: nn.LSTM):
        super().__init__()
        self.layers = lstm.num_layers
        self.hidden = lstm.hidden_size  # a Python int: the gates split by constant sizes (one Split node; chunk
        # exports a dozen shape-arithmetic nodes per layer, ~100 per sampler call)
        for l in range(self.layers):
            w = torch.cat([getattr(lstm, f"weight_ih_l{l}"), getattr(lstm, f"weight_hh_l{l}")], 1).detach()
            self.register_buffer(f"{CELL_WEIGHT}{l}", w.t().contiguous())
            self.register_buffer(f"lstm_cell_b{l}", (getattr(lstm, f"bias_ih_l{l}") + getattr(lstm, f"bias_hh_l{l}")).detach())

    def forward(self, x, h0, c0):
        """``x (B, in), h0/c0 (layers, B, L)`` -> ``y (B, L), h, c (layers, B, L)``; gate order i, f, g, o."""
        hs, cs = [], []
        for l in range(self.layers):
            gates = torch.cat([x, h0[l]], -1) @ getattr(self, f"{CELL_WEIGHT}{l}") + getattr(self, f"lstm_cell_b{l}")
            i, f, g, o = gates.split(self.hidden, -1)
            c = torch.sigmoid(f) * c0[l] + torch.sigmoid(i) * torch.tanh(g)
            x = torch.sigmoid(o) * torch.tanh(c)
            hs.append(x)
            cs.append(c)
        return x, torch.stack(hs), torch.stack(cs)


class EstimatorStep(nn.Module):
    """:class:`export.models.RotationEstimator` for one frame (inputs with S = 1), its LSTM as :class:`LSTMCell`."""

    def __init__(self, est):
        super().__init__()
        self.est = est
        self.cell = LSTMCell(est.lstm)

    def forward(self, feat, X, Xbar, h0, c0):
        y, h, c = self.cell(torch.relu(self.est.inp(feat[:, 0] * self.est.feat_mask)), h0, c0)
        y = self.est.out(y)[:, None]
        R = rotation_6d_to_matrix(y[..., :6])
        res = y[..., 6:].reshape(y.shape[:-1] + (3, 6)).transpose(-1, -2)
        Rt = R.transpose(-1, -2)
        return X @ Rt + res, Xbar @ Rt + res, h, c


# An estimator LSTM smaller than this (float32 bytes) fits L2 next to the sampler and keeps its sequence
# graph: a per-frame graph would cost offline estimation one call per frame and stream for no gain.
ESTIMATOR_INT8_MIN_BYTES = 2 << 20


def estimator_lstm_bytes(est) -> int:
    return 4 * sum(p.numel() for n, p in est.lstm.named_parameters() if n.startswith("weight"))


def export_estimator_step(est, path, opset: int) -> None:
    """The Rotation Estimator as a one-frame graph with 8-bit LSTM products (same inputs and outputs)."""
    B = 2
    h = torch.zeros(est.layers, B, est.hidden)
    b, st = {0: "batch"}, {1: "batch"}
    export_graph(EstimatorStep(est).eval(), (torch.randn(B, 1, 145), torch.randn(B, 1, 6, 3), torch.randn(B, 1, 6, 3), h, h),
                 path, ["feat", "X", "Xbar", "h0", "c0"], ["P", "Pbar", "h", "c"],
                 {"feat": b, "X": b, "Xbar": b, "h0": st, "c0": st, "P": b, "Pbar": b, "h": st, "c": st}, opset)
    quantize_cell_products(path)


class GuidedDDIM(nn.Module):
    """K unrolled DDIM steps of ``den`` with the fraction-scaled Gauss–Newton guidance for t ≤ t_start.

    ``per_frame``: the LSTM as :class:`LSTMCell` (inputs with S = 1), for the 8-bit export.
    """

    def __init__(self, den: Denoiser, steps: int, t_start: int, T: int, placement: Placement = DEFAULT_PLACEMENT,
                 per_frame: bool = False, guidance: str = "distance"):
        super().__init__()
        if guidance not in GUIDANCE:
            raise ValueError(f"guidance: expected one of {GUIDANCE}, got {guidance!r}")
        self.den = den
        self.cell = LSTMCell(den.lstm) if per_frame else None
        sch = Schedule.linear_alpha_bar(T)
        self.timesteps = [int(t) for t in ddim_timesteps(T, steps)]
        ab = sch.alpha_bar
        self.coef = []
        for k, t in enumerate(self.timesteps):
            tp = self.timesteps[k + 1] if k + 1 < steps else -1
            self.coef.append((float(np.sqrt(ab[t])), float(np.sqrt(1 - ab[t])),
                              float(np.sqrt(ab[tp])) if tp >= 0 else None, float(np.sqrt(1 - ab[tp])) if tp >= 0 else None))
        self.guided = [t <= t_start for t in self.timesteps]
        self.jac = DistanceJacobian(placement)
        self.map = MapCorrection(self.jac, placement) if guidance == "map" else None

    def correction(self, x0, dist, pmask, damping, scale):
        """Gauss–Newton x̂₀ step ``(B, S, 147)``; mirrors :func:`udp_edge.diffusion.gauss_newton_step`."""
        dh, Jd = self.jac(x0.reshape(-1, 147))
        sm = (scale[:, None, None] * pmask).reshape(-1, 15)  # body scale on the valid pairs, 0 elsewhere
        r = dh * sm - dist.reshape(-1, 15) * pmask.reshape(-1, 15)
        Jd = Jd * sm[..., None]
        # The 15 × 15 solve in float64, as the numpy reference: with μ = 1e-3 the system can be
        # ill-conditioned enough for float32 to flip the step on odd poses.
        A = (Jd @ Jd.transpose(-1, -2)).double() + damping.reshape(-1, 15, 1).double() * torch.eye(15, dtype=torch.float64)
        y = (torch.linalg.inv(A) @ r.double()[..., None]).to(x0.dtype)
        return (-(y.transpose(-1, -2) @ Jd) @ self.jac.scatter).reshape(x0.shape)

    def forward(self, x_T, cond, h0, c0, dist, pmask, damping, fraction, scale, ori=None, omask=None, ori_damping=None):
        """The inputs of the module docstring; with ``guidance='map'`` also ``ori (B,S,6,3,3)``, ``omask (B,S,6)``,
        ``ori_damping (6,)`` (:class:`MapCorrection`)."""
        x = x_T
        hs, cs = [], []
        ctok = self.den.cond_tokens(cond)  # once for all K steps
        for k, t in enumerate(self.timesteps):
            # a constant-input embedding, so onnxruntime folds it into an initializer
            e = self.den.embed_t(torch.tensor([t]))
            if self.cell is None:
                x0, h, c = self.den.step_tokens(x, ctok, e, h0[k], c0[k])
            else:
                y, h, c = self.cell(self.den.in_x(x[:, 0]) + ctok[:, 0] + e, h0[k], c0[k])
                x0 = self.den.out(y)[:, None]
            hs.append(h)
            cs.append(c)
            if self.guided[k] and self.map is not None:
                x0 = self.map(x0, dist, pmask, damping, ori, omask, ori_damping, scale, fraction)
            elif self.guided[k]:
                x0 = x0 + fraction * self.correction(x0, dist, pmask, damping, scale)
            sa, s1a, sap, s1ap = self.coef[k]
            x = x0 if sap is None else sap * x0 + s1ap * (x - sa * x0) / s1a
        return x, torch.stack(hs), torch.stack(cs)


def _inverse_symbolic(g, x):
    out = g.op(f"{INVERSE_DOMAIN}::Inverse", x)
    out.setType(x.type())
    return out


def register_inverse(opset: int) -> None:
    """Export ``torch.linalg.inv`` as onnxruntime's ``com.microsoft::Inverse`` (float64 capable)."""
    from torch.onnx import register_custom_op_symbolic

    register_custom_op_symbolic("aten::linalg_inv", _inverse_symbolic, opset)


GUIDANCE = ("distance", "map")  # the fused samplers' guidance: distances only, or MAP over distances + orientations


def export_sampler(den: Denoiser, path, steps: int, t_start: int, T: int, opset: int, lstm_weights: str = "int8",
                   guidance: str = "distance") -> dict:
    """Write the fused graph for ``steps`` DDIM steps; returns its manifest entry (without sha256).

    ``guidance='map'``: the MAP step over distances and orientations (:class:`MapCorrection`), with the
    inputs ``ori``, ``omask`` and ``ori_damping`` after the distance graph's ("udp-edge-sampler-map/1")."""
    register_inverse(opset)
    per_frame = lstm_weights == "int8"
    g = GuidedDDIM(den, steps, t_start, T, per_frame=per_frame, guidance=guidance).eval()
    B, S, K = 2, 1 if per_frame else 3, steps
    hd = torch.zeros(K, den.layers, B, den.latent)
    args = (torch.randn(B, S, 147), torch.randn(B, S, 145), hd, hd, torch.rand(B, S, 15) + 0.3, torch.ones(B, S, 15),
            torch.full((B, S, 15), 1e-3), torch.tensor([0.5]), torch.ones(B))
    bs = {0: "batch"} if per_frame else {0: "batch", 1: "seq"}
    st = {2: "batch"}
    names = ["x_T", "cond", "h0", "c0", "dist", "pmask", "damping", "fraction", "scale"]
    dynamic = {"x_T": bs, "cond": bs, "h0": st, "c0": st, "dist": bs, "pmask": bs, "damping": bs, "scale": {0: "batch"},
               "x0": bs, "h": st, "c": st}
    if guidance == "map":
        args += (torch.eye(3).repeat(B, S, 6, 1, 1), torch.ones(B, S, 6), torch.full((6,), 0.04))
        names += ["ori", "omask", "ori_damping"]
        dynamic.update({"ori": bs, "omask": bs})
    export_graph(g, args, path, names, ["x0", "h", "c"], dynamic, opset, custom_opsets={INVERSE_DOMAIN: 1})
    entry = {"sampler": "ddim", "steps": steps, "timesteps": g.timesteps, "t_start": t_start,
             "inputs": "udp-edge-sampler/2" if guidance == "distance" else "udp-edge-sampler-map/1",
             "guidance": guidance, "frames_per_call": 1 if per_frame else None, "lstm_weights": lstm_weights}
    if per_frame:
        quantize_cell_products(path)
    return entry


def pack_matmul_nbits(w: np.ndarray, block: int = CELL_BLOCK, bits: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """``w (K, N)`` float -> ``MatMulNBits`` operands: ``B (N, ⌈K/block⌉, block·bits/8)`` uint8 (value + 2^(bits−1),
    the op's default zero point; at 4 bits two values a byte, low nibble first) and ``scales (N · ⌈K/block⌉,)``,
    symmetric per block of one column.

    As onnxruntime's own blockwise quantizer: the block's largest-magnitude weight maps to −2^(bits−1) exactly
    (scale = that weight / −2^(bits−1)), the rest round to nearest, ties to even.
    """
    if bits not in (4, 8):
        raise ValueError(f"bits: expected 4 or 8, got {bits}")
    lo = -(1 << (bits - 1))
    K, N = w.shape
    nb = -(-K // block)
    wt = np.zeros((N, nb * block), np.float32)
    wt[:, :K] = w.T
    wt = wt.reshape(N, nb, block)
    peak = np.take_along_axis(wt, np.abs(wt).argmax(-1)[..., None], -1)[..., 0]
    scale = (peak / np.float32(lo)).astype(np.float32)
    inv = np.where(scale != 0, np.float32(1.0) / np.where(scale != 0, scale, 1.0), 0.0).astype(np.float32)
    q = (np.clip(np.rint(wt * inv[..., None]), lo, -lo - 1).astype(np.int16) - lo).astype(np.uint8)
    if bits == 4:
        q = q[..., 0::2] | (q[..., 1::2] << 4)
    return q, scale.reshape(-1)


def quantize_cell_products(path) -> int:
    """Rewrite the graph's ``[x ; h] @ W`` cell products as 8-bit ``MatMulNBits`` (block 32, int8 compute)."""
    import onnx
    from onnx import helper, numpy_helper

    m = onnx.load(str(path))
    g = m.graph
    inits = {i.name: i for i in g.initializer}
    packed, nodes, got = {}, [], 0
    for n in g.node:
        if n.op_type != "MatMul" or n.input[1] not in inits or CELL_WEIGHT not in n.input[1]:
            nodes.append(n)
            continue
        w = numpy_helper.to_array(inits[n.input[1]]).astype(np.float32)
        if n.input[1] not in packed:  # the K diffusion steps share each layer's weights
            B, sc = pack_matmul_nbits(w)
            names = (f"{n.input[1]}_q8", f"{n.input[1]}_q8_scales")
            g.initializer.extend([numpy_helper.from_array(B, names[0]), numpy_helper.from_array(sc, names[1])])
            packed[n.input[1]] = names
        nodes.append(helper.make_node("MatMulNBits", [n.input[0], *packed[n.input[1]]], list(n.output), f"{n.name}_q8",
                                      domain="com.microsoft", K=w.shape[0], N=w.shape[1], bits=8, block_size=CELL_BLOCK,
                                      accuracy_level=4))
        got += 1
    if not got:
        raise RuntimeError(f"{path}: no cell products ({CELL_WEIGHT}*) to quantize")
    del g.node[:]
    g.node.extend(nodes)
    keep = [i for i in g.initializer if i.name not in packed]  # the float32 cell weights are no longer read
    del g.initializer[:]
    g.initializer.extend(keep)
    if not any(o.domain == "com.microsoft" for o in m.opset_import):
        m.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return got
