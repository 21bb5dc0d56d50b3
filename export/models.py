"""UDP networks in torch (spec §5.4 Rotation Estimator, §6 LSTM denoiser), with configs.

Differences from the reference, on purpose:
* history inpainting feeds the previous frames' *content* (fixes §11.1): AR samples see
  ``Linear(history) + history_token``; samples without history see a learned ``empty_token``;
* β (10) is replaced by one body-scale value; the motion vector has no contact channels (147-d);
* the prefix ([e_t ; history]) and the frame tokens are separate calls so a streaming runtime can keep
  one LSTM state per diffusion step (spec §10).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from udp_edge.features import COND_DIM, MOTION_DIM, RE_DIM

from .torch_math import rotation_6d_to_matrix


@dataclass(frozen=True)
class ModelConfig:
    name: str
    latent: int
    layers: int
    dropout: float
    re_hidden: int
    re_layers: int
    re_dropout: float
    diffusion_steps: int = 50
    history: int = 30
    segment: int = 120
    guidance_lambda: float = 800.0
    guidance_t_start: int = 20
    inputs: str = "full"  # ablations: "no_spl" (layouts zeroed), "imu_only" (layouts and UWB zeroed)

    def to_dict(self) -> dict:
        return asdict(self)


CONFIGS = {
    # spec §5.4/§6: denoiser 512 × 2 (dropout 0.4), Rotation Estimator 512 × 3 (dropout 0.2); 170-frame segments.
    "paper": ModelConfig("paper", 512, 2, 0.4, 512, 3, 0.2, segment=170),
    # CPU training and 2-core streaming.
    "edge": ModelConfig("edge", 256, 2, 0.1, 128, 2, 0.1),
    # tests and smoke runs only.
    "tiny": ModelConfig("tiny", 32, 1, 0.0, 16, 1, 0.0, segment=40, history=10),
}


def input_masks(inputs: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(estimator-input mask (145,), condition mask (145,)) for an ablation; baked into the graphs."""
    re_m, c_m = torch.ones(RE_DIM), torch.ones(COND_DIM)
    if inputs in ("no_spl", "imu_only"):
        re_m[108:144] = 0.0
        c_m[108:144] = 0.0
    if inputs == "imu_only":
        re_m[72:108] = 0.0
        c_m[72:108] = 0.0
    elif inputs not in ("full", "no_spl"):
        raise ValueError(f"inputs {inputs!r}: expected 'full', 'no_spl' or 'imu_only'")
    return re_m, c_m


def sinusoidal_table(length: int, dim: int) -> torch.Tensor:
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(length, dim)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)
    return pe


class RotationEstimator(nn.Module):
    """Linear → ReLU → Dropout → LSTM → Linear(24): R (6D) and a per-sensor residual; P = R·X + res."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.inp = nn.Linear(RE_DIM, cfg.re_hidden)
        self.drop = nn.Dropout(cfg.re_dropout)
        self.lstm = nn.LSTM(cfg.re_hidden, cfg.re_hidden, cfg.re_layers, batch_first=True,
                            dropout=cfg.re_dropout if cfg.re_layers > 1 else 0.0)
        self.out = nn.Linear(cfg.re_hidden, 24)
        self.layers, self.hidden = cfg.re_layers, cfg.re_hidden
        self.register_buffer("feat_mask", input_masks(cfg.inputs)[0], persistent=False)

    def zero_state(self, B: int):
        z = torch.zeros(self.layers, B, self.hidden)
        return z, z.clone()

    def forward(self, feat, X, Xbar, h0, c0):
        """feat (B, S, 145), X/Xbar (B, S, 6, 3), h0/c0 (layers, B, H) -> P, Pbar (B, S, 6, 3), hN, cN."""
        y, (h, c) = self.lstm(self.drop(torch.relu(self.inp(feat * self.feat_mask))), (h0, c0))
        y = self.out(y)
        R = rotation_6d_to_matrix(y[..., :6])
        res = y[..., 6:].reshape(y.shape[:-1] + (3, 6)).transpose(-1, -2)
        Rt = R.transpose(-1, -2)
        return X @ Rt + res, Xbar @ Rt + res, h, c


class Denoiser(nn.Module):
    """LSTM x̂₀ predictor over [e_t ; history tokens ; frame tokens] (spec §6)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        L = cfg.latent
        self.register_buffer("pe", sinusoidal_table(max(cfg.diffusion_steps, 1000), L), persistent=False)
        self.t_mlp = nn.Sequential(nn.Linear(L, L), nn.SiLU(), nn.Linear(L, L))
        self.in_x = nn.Linear(MOTION_DIM, L)
        self.in_c = nn.Linear(COND_DIM, L)
        self.in_h = nn.Linear(MOTION_DIM, L)
        self.history_token = nn.Parameter(torch.randn(L) * 0.5)
        self.empty_token = nn.Parameter(torch.randn(L) * 0.5)
        self.lstm = nn.LSTM(L, L, cfg.layers, batch_first=True, dropout=cfg.dropout if cfg.layers > 1 else 0.0)
        self.out = nn.Linear(L, MOTION_DIM)
        self.layers, self.latent = cfg.layers, L
        self.register_buffer("cond_mask", input_masks(cfg.inputs)[1], persistent=False)

    def embed_t(self, t: torch.Tensor) -> torch.Tensor:
        return self.t_mlp(self.pe[t])

    def prefix_tokens(self, t, history, ar):
        """t (B,), history (B, H, 147), ar (B,) in {0, 1} -> (B, 1 + H, L)."""
        e = self.embed_t(t)[:, None, :]
        a = ar.to(history.dtype)[:, None, None]
        tok = a * self.in_h(history) + (1.0 - a) * self.empty_token + self.history_token + e
        return torch.cat([e, tok], 1)

    def prefix_state(self, t, history, ar):
        """LSTM state after the prefix: (layers, B, L) ×2."""
        _, (h, c) = self.lstm(self.prefix_tokens(t, history, ar))
        return h, c

    def cond_tokens(self, cond):
        """(B, S, 145) -> (B, S, L): the condition's share of the frame tokens (the same at every step)."""
        return self.in_c(cond * self.cond_mask)

    def step_tokens(self, x_t, ctok, e, h0, c0):
        """:meth:`step` from precomputed condition tokens ``ctok`` and step embedding ``e (B or 1, L)``."""
        y, (h, c) = self.lstm(self.in_x(x_t) + ctok + e[:, None, :], (h0, c0))
        return self.out(y), h, c

    def step(self, x_t, cond, t, h0, c0):
        """Frames (B, S, 147) and (B, S, 145) from a carried state -> x̂₀ (B, S, 147), hN, cN."""
        return self.step_tokens(x_t, self.cond_tokens(cond), self.embed_t(t), h0, c0)

    def forward(self, x_t, cond, t, history, ar):
        h, c = self.prefix_state(t, history, ar)
        return self.step(x_t, cond, t, h, c)[0]


class UDPModel(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.estimator = RotationEstimator(cfg)
        self.denoiser = Denoiser(cfg)

    def condition(self, x_imu, layout, mirrored, scale, ar):
        """Denoiser condition for the target frames of (B, H + N) windows.

        The Rotation Estimator runs as the runtime runs it: warmed over the H history frames for samples
        with history (``ar``), cold from the first target frame otherwise.
        """
        H = self.cfg.history
        B, S = x_imu.shape[:2]
        feat = estimator_input(x_imu, layout, mirrored, scale)
        h0 = torch.zeros(self.estimator.layers, B, self.estimator.hidden, device=x_imu.device)
        P_w, Pb_w, _, _ = self.estimator(feat, layout, mirrored, h0, h0)
        P_c, Pb_c, _, _ = self.estimator(feat[:, H:], layout[:, H:], mirrored[:, H:], h0, h0)
        a = ar.bool()[:, None, None, None]
        P = torch.where(a, P_w[:, H:], P_c)
        Pb = torch.where(a, Pb_w[:, H:], Pb_c)
        return condition(x_imu[:, H:], P, Pb, scale)

    def forward(self, x_imu, layout, mirrored, scale, history, ar, x_t, t):
        """x̂₀ for noisy targets ``x_t (B, N, 147)`` at steps ``t (B,)``."""
        return self.denoiser(x_t, self.condition(x_imu, layout, mirrored, scale, ar), t, history, ar)


CHECKPOINT_KEYS = ("model", "step", "best", "config")


def load_checkpoint(path, device="cpu") -> dict:
    """A training checkpoint (``export.train``'s ``best.pt`` / ``last.pt``), read as tensors and plain values only
    (``weights_only``: a checkpoint from elsewhere cannot run code when loaded); one ValueError naming the
    file for one that is cut, is no checkpoint or lacks what a run needs."""
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # noqa: BLE001 - torch raises pickle, zip and runtime errors of its own for a bad file
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{path}: not a readable training checkpoint ({type(e).__name__}: {msg[:160]})") from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(ck, dict) or k not in ck]
    if missing:
        raise ValueError(f"{path}: not a training checkpoint of export.train (no {', '.join(missing)})")
    return ck


def estimator_input(x_imu, X, Xbar, scale):
    """Torch mirror of :func:`udp_edge.features.estimator_input` for (B, S, ...) tensors."""
    B, S = x_imu.shape[:2]
    pts = torch.cat([X, Xbar], -2).reshape(B, S, 36)
    return torch.cat([x_imu, pts, scale[:, None, None].expand(B, S, 1)], -1)


def condition(x_imu, P, Pbar, scale):
    """Torch mirror of :func:`udp_edge.features.condition` (layouts axis-major)."""
    B, S = x_imu.shape[:2]
    pts = torch.cat([P, Pbar], -2).transpose(-1, -2).reshape(B, S, 36)
    return torch.cat([x_imu, pts, scale[:, None, None].expand(B, S, 1)], -1)


class PrefixGraph(nn.Module):
    """ONNX wrapper: (t, history, ar) -> (h, c)."""

    def __init__(self, den: Denoiser):
        super().__init__()
        self.den = den

    def forward(self, t, history, ar):
        return self.den.prefix_state(t, history, ar)


class StepGraph(nn.Module):
    """ONNX wrapper: (x_t, cond, t, h0, c0) -> (x0, h, c)."""

    def __init__(self, den: Denoiser):
        super().__init__()
        self.den = den

    def forward(self, x_t, cond, t, h0, c0):
        return self.den.step(x_t, cond, t, h0, c0)
