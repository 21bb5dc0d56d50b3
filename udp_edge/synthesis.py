"""Synthesize IMU + UWB tag readings from an SMPL motion, with a configurable noise model.

Clean synthesis follows the reference (udp_reference_spec.md §2.1): orientation = global rotation of the
sensor's joint, acceleration = finite differences of the sensor position over ±4 frames (no gravity, world
frame), distances = pairwise sensor distances. The noise model adds what real tags do: accelerometer noise,
orientation noise and a per-window bias, per-pair UWB error (the UIP-DB table, Appendix B), positive-biased
NLOS outliers, 20 Hz sample-and-hold, and pair / tag dropouts, which are reflected in the masks.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .motion import Motion
from .placement import DEFAULT_PLACEMENT, NUM_SENSORS, Placement
from .rotations import axis_angle_to_matrix

# Per-pair UWB std (m) measured on UIP-DB (UIP config.py `UIP_UWB_NOISE_LEVEL`, spec Appendix B).
UIP_UWB_STD = np.array(
    [
        [0.000, 0.090, 0.075, 0.075, 0.050, 0.060],
        [0.090, 0.000, 0.075, 0.075, 0.050, 0.060],
        [0.075, 0.075, 0.000, 0.060, 0.085, 0.030],
        [0.075, 0.075, 0.060, 0.000, 0.085, 0.030],
        [0.050, 0.050, 0.085, 0.085, 0.000, 0.040],
        [0.060, 0.060, 0.030, 0.030, 0.040, 0.000],
    ]
)
_IU = np.triu_indices(NUM_SENSORS, 1)


@dataclass(frozen=True)
class NoiseModel:
    """Sensor noise. All defaults are zero, i.e. clean synthesis.

    acc_std: accelerometer white noise, m/s² per axis per frame.
    ori_std: orientation noise, rad (rotation-vector std) per frame; ori_bias_std: per-clip bias, rad.
    uwb_std: ``(6, 6)`` per-pair std (m) before ``uwb_scale``; Gaussian, symmetric, per UWB sample.
    nlos_prob / nlos_mean_m: probability per pair sample of an NLOS outlier, adding Exp(mean) metres.
    uwb_hold: frames each UWB sample is held (3 = 20 Hz at 60 fps).
    pair_dropout / tag_dropout: per-sample probability that a pair / a whole tag is missing.
    """

    acc_std: float = 0.0
    ori_std: float = 0.0
    ori_bias_std: float = 0.0
    uwb_std: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    uwb_scale: float = 1.0
    nlos_prob: float = 0.0
    nlos_mean_m: float = 0.3
    uwb_hold: int = 1
    pair_dropout: float = 0.0
    tag_dropout: float = 0.0

    @classmethod
    def coerce(cls, noise: "NoiseModel | str | float | None") -> "NoiseModel":
        """A NoiseModel from a model, a preset name / scale, or None (clean)."""
        return cls.preset(noise) if isinstance(noise, (str, int, float)) else (noise or cls())

    @classmethod
    def preset(cls, name: str | float) -> "NoiseModel":
        """``clean``; ``uip`` (UIP-DB per-pair table only); a float scales the ``uip`` table;
        ``realistic`` (UIP table, IMU noise, NLOS, 20 Hz hold and dropouts, for training augmentation)."""
        if isinstance(name, (int, float)) or _is_float(name):
            scale = float(name)
            if not (np.isfinite(scale) and scale >= 0):
                raise ValueError(f"noise scale {name!r}: expected a finite number >= 0 (a factor on the 'uip' table)")
            return cls(uwb_std=UIP_UWB_STD.copy(), uwb_scale=scale)
        if name == "clean":
            return cls()
        if name == "uip":
            return cls(uwb_std=UIP_UWB_STD.copy())
        if name == "realistic":
            return cls(acc_std=0.3, ori_std=0.02, ori_bias_std=0.05453, uwb_std=UIP_UWB_STD.copy(),
                       nlos_prob=0.01, uwb_hold=3, pair_dropout=0.01, tag_dropout=0.002)
        raise ValueError(f"noise preset {name!r}: expected 'clean', 'uip', 'realistic' or a float scale of 'uip'")


def _is_float(s) -> bool:
    try:
        float(s)
        return True
    except (TypeError, ValueError):
        return False


@dataclass
class SensorSequence:
    """Tag readings for a clip.

    ``acc (T, 6, 3)`` m/s² world frame, ``ori (T, 6, 3, 3)`` world-from-sensor, ``dist (T, 6, 6)`` m
    (NaN where ``mask`` is False), ``mask (T, 6, 6)`` valid pairs (diagonal False), ``tag_valid (T, 6)``,
    ``positions (T, 6, 3)`` the true sensor positions, ``fps``.
    """

    acc: np.ndarray
    ori: np.ndarray
    dist: np.ndarray
    mask: np.ndarray
    tag_valid: np.ndarray
    positions: np.ndarray
    fps: float = 60.0

    def __len__(self) -> int:
        return self.acc.shape[0]


def finite_difference_acc(pos: np.ndarray, fps: float = 60.0, smooth_n: int = 4) -> np.ndarray:
    """Reference acceleration synthesis (spec §2.1) of ``(T, ..., 3)`` positions -> ``(T, ..., 3)``.

    ``a[t] = (p[t-n] + p[t+n] - 2 p[t]) fps² / n²`` inside, ±1-frame differences near the ends, 0 at
    the first and last frame.
    """
    T = pos.shape[0]
    acc = np.zeros_like(pos)
    if T < 3:
        return acc
    acc[1:-1] = (pos[:-2] + pos[2:] - 2 * pos[1:-1]) * fps**2
    n = smooth_n
    if T > 2 * n:
        acc[n:-n] = (pos[: -2 * n] + pos[2 * n :] - 2 * pos[n:-n]) * fps**2 / n**2
    return acc


def pairwise_distances(p: np.ndarray) -> np.ndarray:
    """``(..., 6, 3) -> (..., 6, 6)``."""
    return np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)


def clean_readings(motion: Motion, placement: Placement | None = None):
    """Noise-free ``(positions (T, 6, 3), ori (T, 6, 3, 3), acc (T, 6, 3))`` of a motion."""
    placement = placement or DEFAULT_PLACEMENT
    g, j = motion.fk()
    pos = placement.sensor_positions(g, j)
    return pos, placement.sensor_orientations(g), finite_difference_acc(pos, motion.fps)


def synthesize(motion: Motion, placement: Placement | None = None, noise: NoiseModel | str | None = None,
               seed: int = 0) -> SensorSequence:
    """Sensor readings for ``motion``; deterministic for a given ``seed``."""
    pos, ori, acc = clean_readings(motion, placement)
    return apply_noise(pos, ori, acc, motion.fps, noise, np.random.default_rng(seed))


def apply_noise(pos: np.ndarray, ori: np.ndarray, acc: np.ndarray, fps: float = 60.0,
                noise: NoiseModel | str | float | None = None, rng: np.random.Generator | None = None) -> SensorSequence:
    """Turn clean ``pos (T, 6, 3)``, ``ori (T, 6, 3, 3)``, ``acc (T, 6, 3)`` into noisy tag readings."""
    noise = NoiseModel.coerce(noise)
    rng = rng or np.random.default_rng(0)
    T = pos.shape[0]
    ori = ori.copy()
    if noise.acc_std > 0:
        acc = acc + rng.normal(0.0, noise.acc_std, acc.shape)
    if noise.ori_bias_std > 0 or noise.ori_std > 0:
        bias = axis_angle_to_matrix(rng.normal(0.0, noise.ori_bias_std, (NUM_SENSORS, 3)))
        jit = axis_angle_to_matrix(rng.normal(0.0, noise.ori_std, (T, NUM_SENSORS, 3)))
        ori = ori @ bias @ jit

    dist = pairwise_distances(pos)
    hold = max(1, int(noise.uwb_hold))
    n_samples = (T + hold - 1) // hold
    sample_of_frame = np.arange(T) // hold
    sigma = np.asarray(noise.uwb_std)[_IU] * noise.uwb_scale  # (15,)
    err = rng.normal(0.0, 1.0, (n_samples, sigma.size)) * sigma
    if noise.nlos_prob > 0:
        err += (rng.random(err.shape) < noise.nlos_prob) * rng.exponential(noise.nlos_mean_m, err.shape)
    pair_ok = rng.random(err.shape) >= noise.pair_dropout
    tag_ok_s = rng.random((n_samples, NUM_SENSORS)) >= noise.tag_dropout
    pair_ok &= tag_ok_s[:, _IU[0]] & tag_ok_s[:, _IU[1]]
    # Measurements are taken at sample instants and held until the next one.
    held = dist[sample_of_frame * hold][:, _IU[0], _IU[1]] + err[sample_of_frame]
    held = np.maximum(held, 0.0)
    ok = pair_ok[sample_of_frame]
    d = np.zeros((T, NUM_SENSORS, NUM_SENSORS))
    m = np.zeros((T, NUM_SENSORS, NUM_SENSORS), dtype=bool)
    d[:, _IU[0], _IU[1]] = np.where(ok, held, np.nan)
    m[:, _IU[0], _IU[1]] = ok
    d = d + np.swapaxes(d, 1, 2)
    m = m | np.swapaxes(m, 1, 2)
    tag_valid = tag_ok_s[sample_of_frame]
    acc[~tag_valid] = np.nan
    ori[~tag_valid] = np.nan
    return SensorSequence(acc, ori, d, m, tag_valid, pos, fps)
