"""Asynchronous tag packets -> synchronous 60 Hz :class:`~udp_edge.poser.SensorFrame` s.

* **Clocks**: each tag's 32-bit µs timestamp is unwrapped and mapped to host time by an online fit of
  ``host = offset + (1 + drift) · tag`` under the *lower envelope* of arrival − tag time (transport delay
  only ever adds): a line through the minimum of each 0.5 s window, leaving out windows of late arrivals
  from a busy host (:func:`lower_envelope_fit`). A jump of more than ``reconnect_s`` re-starts the fit (a rebooted
  or reconnected tag).
* **IMU**: samples are interpolated onto the frame grid (slerp for orientation, linear for acceleration);
  past the newest sample the last one is held for up to ``stale_imu_s``, then the tag is invalid.
* **UWB**: each pair is sample-and-hold with its age; older than ``stale_uwb_s`` or flagged invalid by the
  tag -> masked.
* Frames are emitted ``latency_s`` behind the newest arrival so that late packets still count; packets
  older than an emitted frame are counted as ``late`` and ignored. Frames follow arrivals only, never the
  wall clock: a live stream and the replay of its capture see the same arrival times and so give the same
  frames.
* **Idle input**: when nothing arrives for more than ``idle_s``, the frames up to the last sample are
  emitted (:meth:`pause_if_idle`, or the next :meth:`feed` in a replay) and the grid pauses; the first
  packet after it restarts the grid there, so no frames are invented for the silence (it is counted in
  ``stats.idle_gaps`` / ``stats.idle_s``) and a capture with a long gap or several sessions never builds
  frames for the time between them.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_protocol import codec as pc

from .placement import NUM_SENSORS
from .rotations import quaternion_to_matrix, slerp_quaternion


@dataclass
class AssembledFrame:
    """A 60 Hz frame of tag readings plus what the assembler knows about its freshness."""

    acc: np.ndarray  # (6, 3) m/s², NaN where the tag is invalid
    ori: np.ndarray  # (6, 3, 3)
    dist: np.ndarray  # (6, 6) m, NaN where masked
    mask: np.ndarray  # (6, 6) valid pairs
    age: np.ndarray  # (6, 6) s since each pair's sample (inf: never)
    tag_age: np.ndarray  # (6,) s since each tag's newest IMU sample (inf: never)
    tag_valid: np.ndarray  # (6,)
    t: float  # host time, s


def lower_envelope_fit(pts) -> tuple[float, float]:
    """``(offset, slope)`` of the delay line ``offset + slope · tag_t`` through window minima ``[(tag_t, delay)]``.

    Robust to whole windows of late arrivals (a receiver held off the CPU for half a second reads a backlog
    at once, so every delay in that window is large, and a least-squares line tilts toward it): a Theil–Sen
    line (median of the pairwise slopes) finds the windows that sit well above it (more than 1 ms plus
    three robust deviations: late, since transport delay only ever adds), and the least-squares line through
    the others is the fit (more precise than Theil–Sen's over a few windows)."""
    t = np.array([p[0] for p in pts])
    y = np.array([p[1] for p in pts])
    if len(t) < 3:
        return float(y.min()), 0.0
    t = t - t[-1]  # well-conditioned products over long sessions
    i, j = np.triu_indices(len(t), 1)
    dt = t[j] - t[i]
    ok = dt > 0
    b = float(np.median((y[j] - y[i])[ok] / dt[ok])) if ok.any() else 0.0
    e = y - b * t
    e = e - np.median(e)
    keep = e <= 1e-3 + 3 * 1.4826 * np.median(np.abs(e))
    if keep.sum() >= 3:
        b, a = np.polyfit(t[keep], y[keep], 1)
    else:
        a = float(np.median(y - b * t))
    return float(a - b * pts[-1][0]), float(b)


class TagClock:
    """Online tag -> host clock model (offset + drift) from (tag time, arrival time) pairs."""

    def __init__(self, window_s: float = 0.5, windows: int = 40, reconnect_s: float = 0.5):
        self.window_s, self.reconnect_s = window_s, reconnect_s
        self.mins: deque = deque(maxlen=windows)  # (tag_t, min delay) per window
        self._wstart = None
        self._wmin = None
        self._last_raw = None
        self._wraps = 0
        self.resets = 0
        self._fit = (0.0, 0.0)
        self.ready = False

    def unwrap(self, t_us: int) -> float:
        if self._last_raw is not None and t_us < self._last_raw and self._last_raw - t_us > 1 << 31:
            self._wraps += 1
        self._last_raw = t_us
        return (t_us + (self._wraps << 32)) * 1e-6

    def update(self, tag_t: float, arrival: float) -> None:
        d = arrival - tag_t
        if self.ready and abs(d - self._delay(tag_t)) > self.reconnect_s:
            self.mins.clear()
            self._wstart = self._wmin = None
            self.ready = False
            self.resets += 1
        if self._wstart is None or tag_t - self._wstart > self.window_s:
            if self._wmin is not None:
                self.mins.append(self._wmin)
            self._wstart, self._wmin = tag_t, (tag_t, d)
        elif d < self._wmin[1]:
            self._wmin = (tag_t, d)
        elif self.ready:
            return  # the window minima, and so the fit, are unchanged
        self._fit = lower_envelope_fit(list(self.mins) + [self._wmin])
        self.ready = True

    def _delay(self, tag_t: float) -> float:
        a, b = self._fit
        return a + b * tag_t

    def to_host(self, tag_t: float) -> float:
        return tag_t + self._delay(tag_t)

    @property
    def drift(self) -> float:
        return self._fit[1]


@dataclass
class AssemblerStats:
    frames: int = 0
    late_packets: int = 0
    unknown_tags: int = 0
    invalid_tag_frames: np.ndarray = field(default_factory=lambda: np.zeros(NUM_SENSORS, int))
    stale_pair_frames: int = 0
    battery_pct: dict = field(default_factory=dict)  # sensor index -> %
    idle_gaps: int = 0  # pauses of the grid for silent input
    idle_s: float = 0.0  # their total length (s)


class FrameAssembler:
    """Feed packets with their arrival time; collect frames with :meth:`frames`."""

    def __init__(self, fps: float = 60.0, latency_s: float = 0.05, stale_imu_s: float = 0.1,
                 stale_uwb_s: float = 0.25, roles: dict | None = None, t0: float | None = None,
                 idle_s: float = 0.75):
        """``t0``: the earliest frame time (the grid starts at the first arrival, not before ``t0``)."""
        if not idle_s > latency_s:
            raise ValueError(f"idle_s: expected more than latency_s ({latency_s} s), got {idle_s}")
        self.fps, self.latency_s, self.idle_s, self.t0 = fps, latency_s, idle_s, t0
        self.stale_imu_s, self.stale_uwb_s = stale_imu_s, stale_uwb_s
        self.roles = dict(roles) if roles else {i: i for i in range(NUM_SENSORS)}  # tag id -> sensor index
        self.clocks: dict[int, TagClock] = {}
        self.imu = [deque(maxlen=256) for _ in range(NUM_SENSORS)]  # (host_t, quat (4,), acc (3,))
        # Per pair, the last few samples (host_t, metres or NaN): frames lag the newest arrival, so a
        # frame must use the newest sample taken at or before its own time.
        self.uwb = {(i, j): deque(maxlen=8) for i in range(NUM_SENSORS) for j in range(i + 1, NUM_SENSORS)}
        self.next_t = None
        self.newest = -np.inf
        self.last_sample = -np.inf  # host time of the newest IMU/UWB sample
        self.tag_arrival = np.full(NUM_SENSORS, -np.inf)  # newest arrival per sensor (any packet)
        self.paused = False
        self._first_sample = np.inf  # host time of the first sample since the grid (re)started
        self._pending: list[AssembledFrame] = []  # frames due before a gap, returned by the next frames()
        self.stats = AssemblerStats()

    def _clock(self, tag: int) -> TagClock:
        return self.clocks.setdefault(tag, TagClock())

    def feed(self, packet, arrival: float) -> None:
        if not self.paused and arrival - self.newest > self.idle_s and np.isfinite(self.newest):
            self._pause()  # a replay: the silence shows only now, when the next packet arrives
        if self.paused:
            self.stats.idle_s += max(arrival - self.newest, 0.0)
            self.paused, self.next_t = False, None  # restart the grid at this arrival
            self._first_sample = np.inf
        clk = self._clock(packet.tag)
        tag_t = clk.unwrap(packet.t_us)
        clk.update(tag_t, arrival)
        self.newest = max(self.newest, arrival)
        k = self.roles.get(packet.tag)
        if k is not None:
            self.tag_arrival[k] = max(self.tag_arrival[k], arrival)
        if isinstance(packet, pc.Hello):
            if 0 <= packet.role < NUM_SENSORS:
                self.roles = {k: v for k, v in self.roles.items() if v != packet.role}
                self.roles[packet.tag] = packet.role
            return
        if isinstance(packet, pc.Status):
            if packet.tag in self.roles:
                self.stats.battery_pct[self.roles[packet.tag]] = packet.battery_pct
            return
        samples = packet.samples if isinstance(packet, pc.Batch) else [packet]
        for s in samples:
            host = clk.to_host(tag_t + (s.t_us - packet.t_us) * 1e-6)
            if self.next_t is not None and host < self.next_t - 1.0 / self.fps - self.stale_imu_s:
                self.stats.late_packets += 1
                continue
            if isinstance(s, pc.Imu):
                k = self.roles.get(s.tag)
                if k is None:
                    self.stats.unknown_tags += 1
                    continue
                buf = self.imu[k]
                if buf and host <= buf[-1][0]:
                    continue  # duplicate or out of order: keep the buffer sorted
                buf.append((host, np.asarray(s.quat, float), np.asarray(s.acc, float)))
                self._sampled(host)
            elif isinstance(s, pc.UwbRange):
                i, j = self.roles.get(s.tag), self.roles.get(s.responder)
                if i is None or j is None or i == j:
                    self.stats.unknown_tags += 1
                    continue
                buf = self.uwb[(min(i, j), max(i, j))]
                if not buf or host > buf[-1][0]:
                    buf.append((host, np.nan if s.invalid else s.distance_mm * 1e-3))
                    self._sampled(host)

    def frames(self, now: float | None = None) -> list[AssembledFrame]:
        """Frames whose grid time is at least ``latency_s`` older than ``now`` (default: newest arrival;
        a later ``now`` is capped at ``idle_s`` past it), after any frames held back by a gap."""
        out = self._take_pending()
        if self.paused or not np.isfinite(self.newest):
            return out
        now = self.newest if now is None else min(now, self.newest + self.idle_s)
        if self.next_t is None:
            if not np.isfinite(self._first_sample):
                return out  # HELLO / STATUS only: no frame has data yet
            # From the first sample's frame, however late the first call: a reader held up at the start (a slow
            # first read, a backlog in the kernel's buffer) gets every frame of its input, none dropped unseen.
            start = np.floor(self._first_sample * self.fps + 1e-6) / self.fps
            self.next_t = start if self.t0 is None else max(self.t0, start)
        while self.next_t <= now - self.latency_s:
            out.append(self._frame(self.next_t))
            self.next_t = round((self.next_t + 1.0 / self.fps) * self.fps) / self.fps
        return out

    def flush(self) -> list[AssembledFrame]:
        """At the end of a stream: the remaining frames up to half a frame period past the newest sample
        (the clock fit may place the last sample a little before its frame; a whole period would invent one)."""
        end = self.last_sample + 0.5 / self.fps
        if not np.isfinite(self.last_sample) or self.paused:
            return self._take_pending()
        return self.frames(min(end + self.latency_s, self.newest + self.idle_s))

    def pause_if_idle(self, now: float) -> list[AssembledFrame]:
        """Live input, called when a read found nothing: past ``idle_s`` of silence, the last frames (up to
        the newest sample) and a pause; else nothing."""
        if not self.paused and np.isfinite(self.newest) and now - self.newest > self.idle_s:
            self._pause()
            return self._take_pending()
        return []

    def _take_pending(self) -> list[AssembledFrame]:
        out, self._pending = self._pending, []
        return out

    def _sampled(self, host: float) -> None:
        """Bookkeeping of an accepted IMU/UWB sample's host time."""
        self.last_sample = max(self.last_sample, host)
        self._first_sample = min(self._first_sample, host)

    def _pause(self) -> None:
        self._pending = self.flush()
        self.paused = True
        self.stats.idle_gaps += 1

    def silent_tags(self, now: float, after_s: float) -> np.ndarray:
        """``(6,)`` bool: sensors seen before but with no packet for more than ``after_s``."""
        return np.isfinite(self.tag_arrival) & (now - self.tag_arrival > after_s)

    def _frame(self, t: float) -> AssembledFrame:
        acc = np.full((NUM_SENSORS, 3), np.nan)
        ori = np.full((NUM_SENSORS, 3, 3), np.nan)
        tag_age = np.full(NUM_SENSORS, np.inf)
        for k, buf in enumerate(self.imu):
            if not buf:
                continue
            times = np.fromiter((b[0] for b in buf), float, len(buf))
            i = int(np.searchsorted(times, t))
            if i == 0:
                if times[0] - t > 1.0 / self.fps:
                    continue
                q, a, age = buf[0][1], buf[0][2], 0.0
            elif i == len(buf):
                q, a, age = buf[-1][1], buf[-1][2], t - times[-1]
            else:
                w = (t - times[i - 1]) / max(times[i] - times[i - 1], 1e-9)
                q = slerp_quaternion(buf[i - 1][1], buf[i][1], w)
                a = (1 - w) * buf[i - 1][2] + w * buf[i][2]
                age = 0.0
            tag_age[k] = age
            if age <= self.stale_imu_s:
                acc[k], ori[k] = a, quaternion_to_matrix(q)
        tag_valid = np.all(np.isfinite(acc), -1)
        val = np.full((NUM_SENSORS, NUM_SENSORS), np.nan)
        age = np.full((NUM_SENSORS, NUM_SENSORS), np.inf)
        for (i, j), buf in self.uwb.items():
            for ht, v in reversed(buf):
                if ht <= t + 1e-3:
                    val[i, j] = val[j, i] = v
                    age[i, j] = age[j, i] = max(t - ht, 0.0)
                    break
        mask = np.isfinite(val) & (age <= self.stale_uwb_s)
        mask &= tag_valid[:, None] & tag_valid[None, :]
        np.fill_diagonal(mask, False)
        dist = np.where(mask, val, np.nan)
        np.fill_diagonal(dist, 0.0)
        self.stats.frames += 1
        self.stats.invalid_tag_frames += ~tag_valid
        self.stats.stale_pair_frames += int(15 - mask.sum() // 2)
        np.fill_diagonal(age, 0.0)
        return AssembledFrame(acc, ori, dist, mask, age, tag_age, tag_valid, float(t))
