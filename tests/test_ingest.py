"""Simulator -> transport (pty, UDP loopback, capture file) -> ingest -> 60 Hz frames."""
import os
import socket
import threading
import time

import numpy as np
import pytest

from udp_edge.assembler import FrameAssembler
from udp_edge.ingest import Ingest, IngestError, ReplaySource, SerialSource, UdpSource
from udp_edge.procedural import generate
from udp_edge.recording import CaptureWriter
from udp_edge.rotations import angle_between_rotations
from udp_edge.simulator import SimConfig, simulate_bytes
from udp_edge.synthesis import synthesize


@pytest.fixture(scope="module")
def motion():
    return generate("walk", seconds=4.0, seed=8)  # smooth: interpolation error is measurable


def _capture(tmp_path, motion, **kw):
    f = tmp_path / "sim.udpcap"
    with CaptureWriter(f) as w:
        for t, b in simulate_bytes(motion, SimConfig(**kw)):
            w.write(b, int(t * 1e9))
    return f


def _replay(path):
    ing = Ingest(ReplaySource(path), FrameAssembler(t0=0.0))
    return list(ing.frames()), ing


def test_replay_at_zero_loss_reproduces_synthesized_frames(tmp_path, motion):
    frames, ing = _replay(_capture(tmp_path, motion, loss=0.0, seed=1))
    truth = synthesize(motion)
    assert len(frames) == len(motion)  # one frame per 1/60 s of motion, no more, no less
    ori = np.stack([f.ori for f in frames])
    dist = np.stack([f.dist for f in frames])
    mask = np.stack([f.mask for f in frames])
    assert all(f.tag_valid.all() for f in frames)
    deg = np.degrees(angle_between_rotations(ori, truth.ori))
    # within interpolation tolerance (the procedural mix has pose jumps where its parts join)
    assert np.median(deg) < 0.2 and np.percentile(deg, 99) < 1.0
    assert mask[3:][:, ~np.eye(6, dtype=bool)].all()  # every pair fresh once the first ranges are in
    err = np.abs(dist - truth.dist)[mask]
    assert np.median(err) < 0.005 and np.percentile(err, 99) < 0.06  # 20 Hz hold (<= 50 ms) against 60 Hz truth
    acc = np.stack([f.acc for f in frames])
    assert np.median(np.abs(acc - truth.acc)) < 0.2
    assert ing.decoder.stats.lost() == 0 and ing.decoder.stats.bad_crc == 0


def test_five_percent_loss_still_emits_every_frame_with_masks_and_ages(tmp_path, motion):
    frames, ing = _replay(_capture(tmp_path, motion, loss=0.05, seed=2))
    assert len(frames) == len(motion)
    lost = ing.decoder.stats.lost()
    assert lost > 50
    asm = ing.assembler
    for f in frames[5:]:
        fresh = (f.age <= asm.stale_uwb_s) & f.tag_valid[:, None] & f.tag_valid[None, :]
        np.fill_diagonal(fresh, False)
        np.testing.assert_array_equal(f.mask, fresh & np.isfinite(np.where(f.mask, f.dist, 0)))
        assert np.all(np.isnan(f.dist[~f.mask & ~np.eye(6, dtype=bool)]))
    ages = np.stack([f.age for f in frames[5:]])[:, ~np.eye(6, dtype=bool)]
    assert ages.max() > 1 / 20 and np.isfinite(ages).all()
    assert np.stack([f.mask for f in frames[5:]])[:, ~np.eye(6, dtype=bool)].mean() > 0.95


def test_clock_offset_and_drift_are_estimated(tmp_path, motion):
    from udp_edge.simulator import tag_clocks

    cfg = dict(loss=0.0, seed=3, drift_ppm=200.0, jitter_ms=5.0)
    frames, ing = _replay(_capture(tmp_path, motion, **cfg))
    off, drift = tag_clocks(SimConfig(**cfg))
    assert (np.abs(drift) > 9e-5).sum() >= 3  # drifts large enough that an estimator ignoring them fails
    clocks = ing.assembler.clocks
    assert sorted(clocks) == list(range(6))
    for k, c in clocks.items():
        # host = tag / (1 + drift) − offset, so the fitted delay slope is −drift / (1 + drift); over a 4 s clip
        # with 5 ms jitter the fit is within ~20 ppm (measured: 5-22)
        assert abs(c.drift - (-drift[k] / (1 + drift[k]))) < 3e-5, (k, c.drift, drift[k])
        for h in (1.0, 2.0, 3.5):  # tag time maps to host time plus the transport's minimum delay (2 ms)
            tag_t = (h + off[k]) * (1 + drift[k])
            assert 0.0015 <= c.to_host(tag_t) - h <= 0.003, (k, h, c.to_host(tag_t) - h)


def test_clock_fit_leaves_out_a_window_of_late_arrivals():
    """A receiver held off the CPU reads one window's packets 0.3 s late: the fit stays on the others
    (a least-squares line through all minima would tilt by ~60 ms/s and move the grid)."""
    from udp_edge.assembler import lower_envelope_fit

    t = np.arange(10) * 0.5 + 100.0
    delay = 0.002 + 1e-4 * (t - t[0])  # 100 ppm of drift
    late = delay.copy()
    late[7] += 0.3
    for pts in (delay, late):
        a, b = lower_envelope_fit(list(zip(t, pts)))
        assert abs(b - 1e-4) < 1e-6 and np.abs(a + b * t - delay).max() < 1e-5, (a, b)
    b_lsq = np.polyfit(t, late, 1)[0]
    assert abs(b_lsq - 1e-4) > 0.01  # what the plain fit would do
    a, b = lower_envelope_fit([(100.0, 0.002), (100.5, 0.0021)])  # two windows: the lower one, no slope yet
    assert (a, b) == (0.002, 0.0)


def _pump(write, events, stop_at=None):
    t0 = time.monotonic()
    for i, (t, b) in enumerate(events):
        if stop_at is not None and t > stop_at:
            return i
        w = t - (time.monotonic() - t0)
        if w > 0:
            time.sleep(w)
        write(b)
    return len(events)


def _collect(ing, seconds):
    frames, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        frames += ing.poll()
    return frames


def test_pty_serial_ingest(motion):
    master, slave = os.openpty()
    events = simulate_bytes(motion.slice(0, 90), SimConfig(loss=0.0, seed=4))
    src = SerialSource(os.ttyname(slave), 921600)
    ing = Ingest(src)
    th = threading.Thread(target=_pump, args=(lambda b: os.write(master, b), events))
    th.start()
    frames = _collect(ing, 2.2)
    th.join()
    ing.close()
    os.close(master)
    os.close(slave)
    assert 70 <= len(frames) <= 140
    truth = synthesize(motion.slice(0, 90))
    valid = [f for f in frames if f.tag_valid.all()]
    assert len(valid) > 60
    # frames are on the host clock: find the grid shift that lines them up with the motion
    ori = np.stack([f.ori for f in valid])
    best = min(np.median(np.degrees(angle_between_rotations(ori[:40], truth.ori[k : k + 40]))) for k in range(0, 40))
    assert best < 3.0
    assert ing.decoder.stats.packets == len(events)


def test_pty_closed_mid_stream_reports_loss_and_resumes(tmp_path, motion):
    link = tmp_path / "ttyTAGS"
    m1, s1 = os.openpty()
    link.symlink_to(os.ttyname(s1))
    src = SerialSource(str(link), 921600, reopen_s=0.05)
    ing = Ingest(src)
    events = simulate_bytes(motion.slice(0, 120), SimConfig(seed=5))
    n = _pump(lambda b: os.write(m1, b), events, stop_at=0.7)
    before = _collect(ing, 0.3)
    os.close(m1)  # the hub vanishes
    os.close(s1)
    _collect(ing, 0.3)
    assert src.disconnects >= 1
    m2, s2 = os.openpty()  # ... and comes back under the same name
    link.unlink()
    link.symlink_to(os.ttyname(s2))
    time.sleep(0.2)
    _collect(ing, 0.2)
    rest = [(t - events[n][0], b) for t, b in events[n:]]
    th = threading.Thread(target=_pump, args=(lambda b: os.write(m2, b), rest))
    th.start()
    after = _collect(ing, 1.5)
    th.join()
    ing.close()
    os.close(m2)
    os.close(s2)
    assert before and after
    assert sum(f.tag_valid.all() for f in after) > 30
    # The outage (~1 s) is longer than idle_s: the grid paused instead of inventing frozen frames, said so
    # once, and restarted when the packets came back; the silence is counted, not hidden.
    assert ing.assembler.stats.idle_gaps == 1 and ing.assembler.stats.idle_s > ing.assembler.idle_s
    t_before, t_after = before[-1].t, after[0].t
    assert t_after - t_before > ing.assembler.idle_s
    assert not any(t_before < f.t < t_after for f in before + after)
    events = list(ing.events)
    assert sum("poses paused" in e for e in events) == 1 and sum("packets are back" in e for e in events) == 1
    assert "silent: lw rw lk rk head root" in next(e for e in events if "poses paused" in e)


def test_udp_loopback_ingest(motion):
    src = UdpSource("127.0.0.1", 0)
    addr = src.address
    ing = Ingest(src)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    events = simulate_bytes(motion.slice(0, 60), SimConfig(seed=6))
    th = threading.Thread(target=_pump, args=(lambda b: sock.sendto(b, addr), events))
    th.start()
    frames = _collect(ing, 1.5)
    th.join()
    ing.close()
    assert len(frames) > 50 and sum(f.tag_valid.all() for f in frames) > 40
    assert ing.decoder.stats.packets == len(events)


def test_ingest_errors(tmp_path):
    with pytest.raises(IngestError, match=r"serial port /dev/ttyNOPE0: no such device"):
        SerialSource("/dev/ttyNOPE0")
    a = UdpSource("127.0.0.1", 0)
    with pytest.raises(IngestError, match=r"UDP 127.0.0.1:\d+: port busy"):
        UdpSource("127.0.0.1", a.address[1])
    a.close()
    with pytest.raises(IngestError, match="no such capture file"):
        ReplaySource(tmp_path / "none.udpcap")


def test_frames_npz_and_replay_at_recorded_speed(tmp_path, motion):
    from udp_edge.recording import save_frames

    cap = _capture(tmp_path, motion.slice(0, 30), loss=0.0, seed=9)
    frames, _ = _replay(cap)
    save_frames(tmp_path / "frames.npz", frames)
    d = np.load(tmp_path / "frames.npz")
    assert d["acc"].shape == (len(frames), 6, 3) and d["mask"].dtype == bool
    np.testing.assert_allclose(d["t"], [f.t for f in frames])
    ing = Ingest(ReplaySource(cap, speed=1.0), FrameAssembler(t0=0.0))
    t = time.monotonic()
    while not ing.source.done:
        ing.poll()
    assert time.monotonic() - t >= 0.4  # 0.5 s of recording replayed in real time, not instantly


def test_reconnecting_tag_restarts_its_clock_and_comes_back(motion):
    from firmware_protocol.codec import Decoder, encode
    from udp_edge.simulator import simulate_packets

    events = simulate_packets(motion, SimConfig(seed=10))
    out = []
    for t, p in events:
        if p.tag == 2 and 1.5 < t < 1.8:
            continue  # tag 2 drops out ...
        if p.tag == 2 and t >= 1.8:
            p.t_us = (p.t_us - 7_000_000) & 0xFFFFFFFF  # ... and comes back rebooted: its clock restarted
        out.append((t, encode(p)))
    dec, asm, frames = Decoder(), FrameAssembler(t0=0.0), []
    for t, b in out:
        for p in dec.feed(b):
            asm.feed(p, t)
        frames += asm.frames()
    frames += asm.flush()
    assert asm.clocks[2].resets == 1
    by_t = {round(f.t * 60): f for f in frames}
    assert not by_t[100].tag_valid[2] and by_t[100].tag_valid[[0, 1, 3, 4, 5]].all()  # 1.67 s: missing, flagged
    assert all(by_t[k].tag_valid.all() for k in range(130, 230))  # back and on the right clock
    truth = synthesize(motion)
    deg = np.degrees(angle_between_rotations(np.stack([by_t[k].ori[2] for k in range(130, 230)]), truth.ori[130:230, 2]))
    assert np.median(deg) < 0.5


def test_permission_denied_is_one_clear_line(monkeypatch):
    import errno

    import serial

    def deny(*a, **k):
        raise serial.SerialException(errno.EACCES, "could not open port /dev/ttyUSB0: [Errno 13] Permission denied")

    monkeypatch.setattr(serial, "Serial", deny)
    with pytest.raises(IngestError, match=r"^serial port /dev/ttyUSB0: permission denied \(add yourself to the 'dialout' group\)$"):
        SerialSource("/dev/ttyUSB0")


@pytest.mark.parametrize("over", ["udp", "serial"])
def test_a_hub_of_another_protocol_version_is_said_once(over):
    """Intact packets of protocol version 2 (their CRC right) decode to nothing: the stream said nothing and
    waited. Now it names the version once, over UDP (where they never claim the stream) and over serial; the
    decoder counts them per version."""
    import socket
    import struct

    from firmware_protocol import codec as pc
    from udp_edge.ingest import Ingest, UdpSource

    def v2(seq):
        raw = bytearray(pc.encode(pc.Imu(1, seq, 1000 * seq, (1.0, 0, 0, 0), (0, 0, 0)))[:-1])  # COBS frame, no delimiter
        raw = bytearray(pc.cobs_decode(bytes(raw)))
        raw[0] = 2
        raw[-2:] = struct.pack("<H", pc.crc16(bytes(raw[:-2])))
        return pc.cobs_encode(bytes(raw)) + b"\x00"

    d = pc.Decoder()
    assert d.feed(v2(0) + v2(1)) == [] and d.stats.other_versions == {2: 2} and d.stats.bad_frames == 2 and d.stats.bad_crc == 0
    if over == "udp":
        src = UdpSource("127.0.0.1", 0)
        ing = Ingest(src)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(5):
            tx.sendto(v2(k), src.address)
        deadline = time.monotonic() + 5
        while src.datagrams < 5 and time.monotonic() < deadline:
            ing.poll()
            time.sleep(0.01)
        ing.close()
        tx.close()
    else:
        from udp_edge.ingest import Source

        class Bytes(Source):  # a serial port's reads of what the hub sent
            def __init__(self):
                self.chunks = [v2(k) for k in range(5)]

            def read(self):
                return [(self.chunks.pop(0), None)] if self.chunks else []

        ing = Ingest(Bytes())
        for _ in range(6):
            ing.poll()
    said = [e for e in ing.events if "protocol version" in e]
    assert len(said) == 1 and said[0].startswith("intact packets of protocol version 2 arrive")
    assert said[0].endswith("this udp-edge reads version 1: they are dropped until the hub's firmware or udp-edge is updated")
