"""Simulated tags: motion -> protocol bytes with realistic timing.

Each tag has its own clock (offset and drift against host time); IMU packets come at ``rate_imu``,
each UWB pair is ranged at ``rate_uwb`` (staggered over the period, initiator = lower sensor index);
arrival times get transport latency plus jitter, packets are lost at random with ``loss``. HELLO and
STATUS go out once a second.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_protocol import codec as pc

from .frames import rotations_from_sdk, to_sdk_matrix, vectors_from_sdk
from .motion import Motion
from .placement import NUM_SENSORS, PAIRS
from .rotations import axis_angle_to_matrix, matrix_to_quaternion
from .synthesis import NoiseModel, clean_readings


@dataclass
class SimConfig:
    rate_imu: float = 100.0
    rate_uwb: float = 20.0
    loss: float = 0.0
    jitter_ms: float = 3.0
    latency_ms: float = 2.0
    seconds: float | None = None
    seed: int = 0
    clock_offset_s: float = 5.0  # spread of tag clock offsets
    drift_ppm: float = 50.0
    uwb_noise: NoiseModel | str | float | None = None
    # Real-world imperfections that calibration removes: tag mounting on its segment (6, 3, 3), the tags'
    # world-frame heading (deg, about y) and per-tag UWB ranging bias (6,) m.
    mounting: np.ndarray | None = None
    heading_deg: float = 0.0
    tag_bias_m: np.ndarray | None = None
    # The world frame the tags report in (udp_edge.frames): "sdk" (y up, the protocol's), or "enu" / "ned"
    # as a hub passing its fusion chip's output on unconverted would (read with stream --tag-frame).
    tag_frame: str = "sdk"

    def __post_init__(self):
        for name, lo in (("rate_imu", 0.0), ("rate_uwb", 0.0)):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > lo):
                raise ValueError(f"--{name.replace('_', '-')}: expected a rate > 0 Hz, got {v}")
        if not (0.0 <= self.loss < 1.0):
            raise ValueError(f"--loss: expected a packet-loss probability in [0, 1), got {self.loss}")
        for name in ("jitter_ms", "latency_ms", "clock_offset_s", "drift_ppm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"--{name.replace('_', '-')}: expected a finite value >= 0, got {v}")
        if self.seconds is not None and not (np.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"--seconds: expected a duration > 0 s, got {self.seconds}")
        to_sdk_matrix(self.tag_frame)  # a frame it knows


def _tag_clocks(cfg: SimConfig, rng) -> tuple[np.ndarray, np.ndarray]:
    off = rng.uniform(0, cfg.clock_offset_s, NUM_SENSORS) + 1.0
    drift = rng.uniform(-cfg.drift_ppm, cfg.drift_ppm, NUM_SENSORS) * 1e-6
    return off, drift


def tag_clocks(cfg: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The simulated tags' clocks ``(offset_s (6,), drift (6,))``: tag µs = (host + offset)·(1 + drift)·1e6
    (the first draws of the simulation's generator, so tests can check clock estimates against them)."""
    return _tag_clocks(cfg, np.random.default_rng(cfg.seed))


def simulate_packets(motion: Motion, cfg: SimConfig = SimConfig()):
    """``[(arrival_s, packet)]`` sorted by arrival (host time 0 = motion frame 0)."""
    rng = np.random.default_rng(cfg.seed)
    m = motion.resample(cfg.rate_imu)
    if cfg.seconds is not None:
        m = m.slice(0, max(2, int(round(cfg.seconds * cfg.rate_imu)) + 1))
    pos, ori, acc = clean_readings(m)
    W = axis_angle_to_matrix(np.array([0.0, np.deg2rad(cfg.heading_deg), 0.0]))
    ori = W @ ori @ (np.eye(3) if cfg.mounting is None else cfg.mounting)
    acc = acc @ W.T
    ori, acc = rotations_from_sdk(ori, cfg.tag_frame), vectors_from_sdk(acc, cfg.tag_frame)
    bias = np.zeros(NUM_SENSORS) if cfg.tag_bias_m is None else np.asarray(cfg.tag_bias_m, float)
    quat = matrix_to_quaternion(ori)
    T = len(m)
    dur = (T - 1) / cfg.rate_imu
    off, drift = _tag_clocks(cfg, rng)
    tag_us = lambda k, h: int(round((h + off[k]) * (1 + drift[k]) * 1e6)) & 0xFFFFFFFF  # noqa: E731
    sends = []  # (host send time, tag, packet factory); numbered below in the order each tag sends them

    def emit(k, host, make):
        sends.append((host, k, make))

    for sec in np.arange(0.0, dur + 1e-9, 1.0):
        for k in range(NUM_SENSORS):
            emit(k, sec, lambda s, t, k=k: pc.Hello(k, s, t, role=k, capabilities=pc.CAP_IMU | pc.CAP_UWB,
                                                    imu_rate_hz=int(cfg.rate_imu), uwb_rate_hz=int(cfg.rate_uwb)))
            emit(k, sec + 1e-4, lambda s, t, k=k: pc.Status(k, s, t, battery_mv=3900, battery_pct=90 - k))
    for i in range(T):
        h = i / cfg.rate_imu
        for k in range(NUM_SENSORS):
            emit(k, h, lambda s, t, k=k, i=i: pc.Imu(k, s, t, tuple(quat[i, k]), tuple(acc[i, k])))
    noise = None if cfg.uwb_noise is None else NoiseModel.coerce(cfg.uwb_noise)
    period = 1.0 / cfg.rate_uwb
    for n, (a, b) in enumerate(PAIRS):
        phase = n * period / len(PAIRS)
        for h in np.arange(phase, dur + 1e-9, period):
            x = h * cfg.rate_imu
            i0 = min(int(np.floor(x)), T - 1)
            i1 = min(i0 + 1, T - 1)
            w = x - i0
            p = (1 - w) * pos[i0] + w * pos[i1]
            d = float(np.linalg.norm(p[a] - p[b])) + bias[a] + bias[b]
            if noise is not None:
                d = max(0.0, d + rng.normal(0, noise.uwb_std[a, b] * noise.uwb_scale))
            emit(a, h, lambda s, t, a=a, b=b, d=d: pc.UwbRange(a, s, t, responder=b, distance_mm=int(round(d * 1000))))
    # A tag numbers its packets as it sends them (PROTOCOL.md §2), so seq follows send time per tag; loss
    # and transport jitter act afterwards, as on a real link (jitter may reorder arrivals).
    sends.sort(key=lambda e: (e[0], e[1]))
    seq = [0] * NUM_SENSORS
    lost = rng.random(len(sends)) < cfg.loss
    delay = cfg.latency_ms * 1e-3 + np.abs(rng.normal(0, cfg.jitter_ms * 1e-3, len(sends)))
    events = []
    for (host, k, make), drop, d in zip(sends, lost, delay):
        s = seq[k]
        seq[k] = (s + 1) & 0xFFFF
        if not drop:
            events.append((host + d, make(s, tag_us(k, host))))
    events.sort(key=lambda e: e[0])
    return events


def simulate_bytes(motion: Motion, cfg: SimConfig = SimConfig()):
    """``[(arrival_s, framed bytes)]``."""
    return [(t, pc.encode(p)) for t, p in simulate_packets(motion, cfg)]
