"""The authors' inference procedure (spec §3.3, §7.3, §10) in torch, as the baseline of side-by-side benchmarks.

170-frame chunks sampled one after another with batch 1, DDPM over all T steps, the whole-window denoiser
(history prefix recomputed every step), the Rotation Estimator restarted per chunk, and x̂₀ guidance by autograd
for t ≤ 20 (``grad_type="amass"``). The authors' guidance skins the **full SMPL mesh** (6890 vertices, no pose
blend shapes) for every frame of the chunk and reads the 6 sensor vertices off it; ``guidance="mesh"`` does the
same, ``guidance="sensors"`` only the 6 sensor points (same distances, far cheaper: spec §10).

No SMPL model file ships with the project. :func:`load_smpl_npz` reads one a user supplies (the ``.npz`` layout
of ``smplx``); otherwise :func:`stand_in_mesh` builds a mesh of SMPL's size on the neutral rest skeleton whose
sensor vertices sit rigidly on the default mounts. Skinning is dense arithmetic, so its cost is SMPL's; and the
sensor distances equal the 6-point FK exactly, so both guidance modes give the same gradient (tested).
Not copied from the authors' code (spec §11): the 170-token zero history of the first chunk, the unseeded noise.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from udp_edge.diffusion import Schedule
from udp_edge.features import estimator_input
from udp_edge.placement import DEFAULT_PLACEMENT, Placement
from udp_edge.skeleton import PARENTS, REST_OFFSETS, forward_kinematics as np_forward_kinematics

from .models import condition as tcond
from .torch_math import forward_kinematics, rotation_6d_to_matrix, sensor_positions

SMPL_VERTICES = 6890
SENSOR_VERTICES = (1961, 5424, 1176, 4662, 411, 3021)  # lw, rw, lk, rk, head, root (spec §1)
SMPL_NPZ_KEYS = ("v_template", "shapedirs", "J_regressor", "weights")
REFERENCE_LAMBDA = 500.0  # the clean model's uwb_guidance_lambda (spec §7.3), for the loss in cm² below


@dataclass
class Mesh:
    """Skinning data: ``v_template (V, 3)``, ``shapedirs (V, 3, S)``, ``J_regressor (24, V)``,
    ``weights (V, 24)``, ``sensor_vertices (6,)``."""

    v_template: np.ndarray
    shapedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    sensor_vertices: np.ndarray
    source: str


def load_smpl_npz(path, sensor_vertices=SENSOR_VERTICES) -> Mesh:
    """An SMPL model in ``smplx``'s ``.npz`` layout (``v_template``, ``shapedirs``, ``J_regressor``, ``weights``)."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable SMPL .npz ({e})") from None
    if not hasattr(z, "files"):
        raise ValueError(f"{path}: not a readable SMPL .npz (one array, expected an archive of {', '.join(SMPL_NPZ_KEYS)})")
    missing = [k for k in SMPL_NPZ_KEYS if k not in z.files]
    if missing:
        raise ValueError(f"{path}: SMPL .npz lacks {', '.join(missing)} (expected keys {', '.join(SMPL_NPZ_KEYS)})")
    v, sd, jr, w = (np.asarray(z[k], np.float32) for k in SMPL_NPZ_KEYS)
    V = v.shape[0] if v.ndim == 2 else -1
    want = {"v_template": ((V, 3), "(V, 3)"), "shapedirs": ((V, 3), "(V, 3, S)"), "J_regressor": ((24, V), "(24, V)"),
            "weights": ((V, 24), "(V, 24)")}
    for k, a in zip(SMPL_NPZ_KEYS, (v, sd, jr, w)):
        shape, text = want[k]
        if V < 0 or a.shape[: len(shape)] != shape or a.ndim != len(text.split(",")):
            raise ValueError(f"{path}: {k}: expected shape {text} with V = {V} vertices, got {a.shape}")
    if "kintree_table" in z.files:
        par = np.asarray(z["kintree_table"])[0, 1:]
        if len(par) != 23 or np.any(par != PARENTS[1:]):
            raise ValueError(f"{path}: kintree_table: expected the SMPL-24 tree, got parents {par.tolist()}")
    sv = np.asarray(sensor_vertices, int)
    if sv.shape != (6,) or sv.min() < 0 or sv.max() >= V:
        raise ValueError(f"{path}: sensor vertices {sv.tolist()} out of range for a mesh of {V} vertices")
    return Mesh(v, sd, jr, w, sv, str(path))


def stand_in_mesh(placement: Placement = DEFAULT_PLACEMENT, offsets: np.ndarray = REST_OFFSETS,
                  vertices: int = SMPL_VERTICES, shape_dims: int = 10, seed: int = 0) -> Mesh:
    """A mesh of SMPL's size on the rest skeleton ``offsets``: 24 vertices on the joints (the regressor picks
    them), the 6 sensor vertices at the mounts, rigid to their joints, the rest spread along the bones with
    dense weights over each vertex's joint and its parent."""
    rng = np.random.default_rng(seed)
    g, joints = np_forward_kinematics(np.broadcast_to(np.eye(3), (24, 3, 3)), None, offsets)
    sensors = placement.sensor_positions(g, joints)
    sv = np.array(SENSOR_VERTICES)
    bone = rng.integers(1, 24, vertices)
    a = rng.uniform(0, 1, (vertices, 1))
    v = joints[PARENTS[bone]] * (1 - a) + joints[bone] * a + rng.normal(0, 0.04, (vertices, 3))
    w = np.zeros((vertices, 24))
    w[np.arange(vertices), bone] = a[:, 0]
    w[np.arange(vertices), PARENTS[bone]] += 1 - a[:, 0]
    joint_v = np.setdiff1d(np.arange(vertices), sv)[:24]
    v[joint_v] = joints
    v[sv] = sensors
    w[np.r_[joint_v, sv]] = 0.0
    w[joint_v, np.arange(24)] = 1.0
    w[sv, list(placement.joints)] = 1.0
    jr = np.zeros((24, vertices))
    jr[np.arange(24), joint_v] = 1.0
    sd = rng.normal(0, 1e-3, (vertices, 3, shape_dims))
    f = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return Mesh(f(v), f(sd), f(jr), f(w), sv, f"stand-in mesh ({vertices} vertices, SMPL-24 rest skeleton)")


class MeshSkinning(torch.nn.Module):
    """``(pose6d (B, 144), scale) -> sensor vertices (B, 6, 3)`` by linear blend skinning of the whole mesh, the
    way the authors' guidance does it (articulate ``forward_kinematics(calc_mesh=True)``: one shape for the whole
    chunk, no pose blend shapes; β = 0 and one body ``scale``, the input this project's models take instead)."""

    def __init__(self, mesh: Mesh):
        super().__init__()
        for k in ("v_template", "shapedirs", "J_regressor", "weights"):
            self.register_buffer(k, torch.as_tensor(getattr(mesh, k)), persistent=False)
        self.sensor_vertices = torch.as_tensor(mesh.sensor_vertices)
        self.parents = torch.as_tensor(PARENTS[1:])

    def forward(self, pose6d: torch.Tensor, scale: float) -> torch.Tensor:
        B = pose6d.shape[0]
        R = rotation_6d_to_matrix(pose6d.reshape(B, 24, 6))
        beta = torch.zeros(self.shapedirs.shape[-1])
        v = float(scale) * (self.v_template + torch.tensordot(self.shapedirs, beta, dims=([2], [0])))  # (V, 3)
        j = (self.J_regressor @ v).expand(B, 24, 3)
        v = v.expand(B, -1, 3)
        off = torch.cat([j[:, :1], j[:, 1:] - j[:, self.parents]], 1)
        G, p = forward_kinematics(R, torch.zeros(B, 3), off)
        # 4 x 4 rest -> posed transforms blended per vertex, as articulate does it (the cost is the point here)
        T = torch.cat([torch.cat([G, (p - (G @ j[..., None])[..., 0])[..., None]], -1),
                       torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(B, 24, 1, 4)], -2)  # (B, 24, 4, 4)
        Tv = torch.tensordot(T, self.weights, dims=([1], [1])).permute(0, 3, 1, 2)  # (B, V, 4, 4)
        verts = (Tv @ torch.cat([v, torch.ones(B, v.shape[1], 1)], -1)[..., None])[..., :3, 0]
        return verts[:, self.sensor_vertices]


class SensorPoints(torch.nn.Module):
    """The cheap equivalent of :class:`MeshSkinning`: FK of the 6 sensor mounts only."""

    def forward(self, pose6d: torch.Tensor, scale: float) -> torch.Tensor:
        B = pose6d.shape[0]
        s = float(scale)
        off = torch.as_tensor(REST_OFFSETS, dtype=pose6d.dtype) * s
        G, p = forward_kinematics(rotation_6d_to_matrix(pose6d.reshape(B, 24, 6)), torch.zeros(B, 3), off)
        return sensor_positions(G, p, torch.as_tensor(DEFAULT_PLACEMENT.offsets, dtype=pose6d.dtype) * s)


def guidance_gradient(x0: torch.Tensor, dist: torch.Tensor, points: torch.nn.Module, scale: float = 1.0) -> torch.Tensor:
    """The authors' ``guide_with_uwb`` for ``x0 (N, 147)``, measured ``dist (N, 6, 6)`` m -> ``g (N, 147)``.

    Loss in cm², strict lower triangle, mean over all 36·N entries; g = −∂L/∂x̂₀ with the root rotation and
    translation zeroed (spec §7.3)."""
    leaf = x0.detach().requires_grad_(True)
    ps = points(leaf[:, :144], scale)
    dh = (ps[:, :, None] - ps[:, None]).norm(dim=-1) * 100.0
    low = torch.tril(torch.ones(6, 6, dtype=torch.bool), -1)
    err = torch.where(low, dh - dist * 100.0, torch.zeros(()))
    loss = (err ** 2).mean()
    g = -torch.autograd.grad(loss, leaf)[0]
    g[:, :6] = 0
    g[:, 144:] = 0
    return g


def reference_sample(model, x_imu, layout, mirrored, dist, *, chunk: int = 170, T: int = 50, guided: bool = True,
                     guidance: str = "mesh", mesh: Mesh | None = None, lam: float = REFERENCE_LAMBDA,
                     t_start: int = 20, chunks: int | None = None, seed: int = 0) -> dict:
    """Sample ``chunks`` chunks of a recording the authors' way with a trained torch ``UDPModel``.

    ``x_imu (F, 72)``, ``layout``/``mirrored (F, 6, 3)`` (whole-sequence preprocessing, spec §3.3),
    ``dist (F, 6, 6)`` m. Returns the raw samples ``x (n·chunk, 147)`` and each chunk's compute in seconds:
    wall time (``chunk_s``) and the process's CPU time over all its threads (``chunk_cpu_s``).
    """
    if guidance not in ("mesh", "sensors"):
        raise ValueError(f"guidance: expected 'mesh' or 'sensors', got {guidance!r}")
    points = MeshSkinning(mesh or stand_in_mesh()) if guidance == "mesh" else SensorPoints()
    model = model.eval()
    sch = Schedule.linear_alpha_bar(T)
    H = model.cfg.history
    n = len(x_imu) // chunk if chunks is None else chunks
    gen = torch.Generator().manual_seed(seed)
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    times, cpu, outs = [], [], []
    hist = torch.zeros(1, H, 147)
    for c in range(n):
        sl = slice(c * chunk, (c + 1) * chunk)
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            feat = estimator_input(x_imu[sl], layout[sl], mirrored[sl], np.float64(1.0))
            h0 = torch.zeros(model.estimator.layers, 1, model.estimator.hidden)
            P, Pb, _, _ = model.estimator(f32(feat)[None], f32(layout[sl])[None], f32(mirrored[sl])[None], h0, h0)
            cond = tcond(f32(x_imu[sl])[None], P, Pb, torch.ones(1))
        ar = torch.tensor([float(c > 0)])
        x = torch.randn(1, chunk, 147, generator=gen)
        d = f32(np.nan_to_num(dist[sl]))
        for t in range(T - 1, -1, -1):
            with torch.no_grad():
                x0 = model.denoiser(x, cond, torch.tensor([t]), hist, ar)
            mu = sch.c1[t] * x0 + sch.c2[t] * x
            if guided and 0 < t <= t_start:
                mu = mu + lam * float(sch.posterior_var[t]) * guidance_gradient(x0[0], d, points)[None]
            x = mu + (float(np.sqrt(sch.posterior_var[t])) * torch.randn(x.shape, generator=gen) if t > 0 else 0.0)
        # next chunk's history: the last H raw samples, x and z shifted so the last one sits at 0 (spec §3.3)
        hist = x[:, -H:].clone()
        hist[..., [144, 146]] -= x[:, -1:, [144, 146]]
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        outs.append(x[0].numpy())
    return {"x": np.concatenate(outs), "chunk_s": np.array(times), "chunk_cpu_s": np.array(cpu)}
