"""The frame assembler and tag clocks on hand-made packets, with exact expectations (no simulator): clock
fits, the 60 Hz grid, interpolation, staleness, counters, pauses. Written against the survivors of the
mutation benchmark (benchmarks/bench_mutation.py)."""
import numpy as np
import pytest

from firmware_protocol import codec as pc
from udp_edge.assembler import FrameAssembler, TagClock

FPS = 60.0


def test_clock_unwraps_the_32_bit_counter():
    c = TagClock()
    assert c.unwrap(2 ** 32 - 10) == pytest.approx((2 ** 32 - 10) * 1e-6)
    assert c.unwrap(5) == pytest.approx((2 ** 32 + 5) * 1e-6)  # wrapped once
    assert c.unwrap(2 ** 31 + 10) == pytest.approx((2 ** 32 + 2 ** 31 + 10) * 1e-6)  # forward, no wrap
    assert c.unwrap(3) == pytest.approx((2 ** 33 + 3) * 1e-6)  # wrapped twice
    assert c.unwrap(2) == pytest.approx((2 ** 33 + 2) * 1e-6)  # a small step back is not a wrap


def test_clock_fits_offset_and_drift_through_the_lower_envelope():
    """host = tag + offset + drift·tag; arrivals add a delay that is never negative. Until three windows of
    0.5 s have a minimum the model is the offset alone (the smallest delay seen)."""
    rng = np.random.default_rng(0)
    offset, drift = 3.25, 80e-6
    c = TagClock()
    assert not c.ready
    tag = np.arange(0, 10.0, 0.01)
    delay = rng.exponential(0.004, tag.size)
    delay[::25] = 0.0  # some packets arrive with no transport delay at all
    for i, (t, d) in enumerate(zip(tag, delay)):
        c.update(t, t + offset + drift * t + d)
        if i == 0:
            assert c.ready and c.drift == 0.0 and c.to_host(t) == pytest.approx(t + offset + d)
    assert c.drift == pytest.approx(drift, abs=2e-6)
    assert c.to_host(5.0) == pytest.approx(5.0 + offset + drift * 5.0, abs=2e-4)
    assert c.resets == 0 and len(c.mins) == 19  # 20 windows of 0.5 s, the last one still open
    # a tag that rebooted: its clock jumps; the fit starts over on the new clock
    c.update(100.0, 20.0)
    assert c.resets == 1 and len(c.mins) == 0 and c.ready and c.to_host(100.0) == pytest.approx(20.0)
    c.update(100.01, 20.01 + 0.4)  # 0.4 s more delay than the new fit: within reconnect_s, kept
    assert c.resets == 1


def _imu(tag, t_us, quat=(1.0, 0, 0, 0), acc=(0.0, 0, 0), seq=0):
    return pc.Imu(tag, seq, t_us, quat, acc)


def _feed_all(a, t_s, acc=None, tags=range(6)):
    """One IMU sample per tag at tag time ``t_s`` (every tag's clock = host time), arriving at ``t_s``; the
    frames that became ready (as Ingest polls after every read)."""
    for k in tags:
        a.feed(_imu(k, int(round(t_s * 1e6)), acc=(t_s if acc is None else acc, 0.0, 0.0)), t_s)
    return a.frames()


def _run(a, times, **kw):
    return [f for t in times for f in _feed_all(a, t, **kw)]


def test_grid_interpolation_and_ages():
    """Frames on the exact 1/60 s grid from the first sample's frame on, latency_s behind the newest
    arrival; acceleration interpolated linearly between samples; each tag's age since its newest sample."""
    a = FrameAssembler(latency_s=0.05)
    fr = _run(a, [i * 0.01 for i in range(31)])  # 100 Hz for 0.3 s, acc x = time
    assert a.frames() == []  # each frame once
    ts = [f.t for f in fr]
    assert ts[0] == 0.0 and np.allclose(np.diff(ts), 1 / FPS, atol=1e-12)
    assert ts[-1] <= 0.3 - 0.05 + 1e-9 < ts[-1] + 1 / FPS  # latency_s behind the newest arrival
    for f in fr:
        assert np.allclose(f.acc[:, 0], f.t, atol=1e-9) and f.tag_valid.all() and np.all(f.tag_age == 0.0)
        assert np.allclose(f.ori, np.eye(3))
    assert a.stats.frames == len(fr) and a.stats.late_packets == 0 and a.stats.unknown_tags == 0
    # no UWB: every pair masked and counted stale
    assert not fr[0].mask.any() and a.stats.stale_pair_frames == 15 * len(fr)
    assert np.isnan(fr[0].dist[0, 1]) and np.all(np.diag(fr[0].dist) == 0.0) and np.all(np.isinf(fr[0].age[0, 1:]))
    # past the newest sample the last one is held for stale_imu_s (0.1 s), then the tag is invalid
    tail = a.frames(now=0.3 + 0.05 + 0.2)
    ages = np.array([f.tag_age[0] for f in tail])
    assert np.allclose(ages, [max(f.t - 0.3, 0.0) for f in tail]) and ages.max() > 0.1
    for f in tail:  # (clear of the boundary frame, whose age is 0.1 s give or take rounding)
        if f.tag_age[0] < 0.09:
            assert f.tag_valid.all() and np.isfinite(f.acc).all()
        if f.tag_age[0] > 0.11:
            assert not f.tag_valid.any() and np.isnan(f.acc).all() and np.isnan(f.ori).all()
    invalid = sum(not f.tag_valid[0] for f in tail)
    assert invalid >= sum(f.tag_age[0] > 0.11 for f in tail) >= 4
    assert a.stats.invalid_tag_frames.tolist() == [invalid] * 6


def test_orientation_is_slerped():
    a = FrameAssembler()
    q1 = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)  # 90 deg about y
    fr = []
    for k in range(6):
        a.feed(_imu(k, 0), 0.0)
    fr += a.frames()
    for k in range(6):
        a.feed(_imu(k, 100_000, quat=q1), 0.1)
    fr += a.frames()
    a.feed(_imu(0, 300_000), 0.3)
    f = next(f for f in fr + a.frames() if abs(f.t - 0.05) < 1e-9)
    ang = np.degrees(np.arctan2(f.ori[1][0, 2], f.ori[1][0, 0]))
    assert ang == pytest.approx(45.0, abs=1e-6)


def test_uwb_pairs_hold_age_and_go_stale():
    """A pair's newest sample at or before the frame is held, with its age, until stale_uwb_s (0.25 s);
    a range the tag flagged invalid is masked; a pair is valid only when both its tags are."""
    a = FrameAssembler(latency_s=0.05)
    a.feed(pc.UwbRange(0, 0, 0, responder=1, distance_mm=1500), 0.0)
    a.feed(pc.UwbRange(2, 0, 0, responder=3, distance_mm=700, invalid=True), 0.0)
    a.feed(pc.UwbRange(4, 0, 0, responder=5, distance_mm=900), 0.0)
    fr = a.frames() + _run(a, [i * 0.01 for i in range(61)], tags=range(5))  # tag 5 has no IMU: never valid
    for f in fr:
        fresh = f.t <= 0.25 + 1e-9
        assert f.mask[0, 1] == f.mask[1, 0] == fresh and f.age[0, 1] == pytest.approx(f.t)
        assert (f.dist[0, 1] == f.dist[1, 0] == 1.5) if fresh else np.isnan(f.dist[0, 1])
        assert not f.mask[2, 3] and np.isnan(f.dist[2, 3]) and not f.mask[4, 5]
    valid_pairs = sum(int(f.mask.sum()) // 2 for f in fr)
    assert a.stats.stale_pair_frames == 15 * len(fr) - valid_pairs
    assert valid_pairs == sum(f.t <= 0.25 + 1e-9 for f in fr)


def test_roles_battery_unknown_and_late():
    a = FrameAssembler(latency_s=0.05)
    a.feed(pc.Hello(9, 0, 0, role=2), 0.0)  # tag 9 takes role 2 from tag 2
    assert a.roles[9] == 2 and 2 not in a.roles
    a.feed(pc.Hello(8, 0, 0, role=255), 0.0)  # unassigned: no role
    assert 8 not in a.roles
    a.feed(pc.Status(9, 0, 0, battery_mv=3900, battery_pct=77), 0.0)
    a.feed(pc.Status(8, 0, 0, battery_mv=3900, battery_pct=55), 0.0)
    assert a.stats.battery_pct == {2: 77}
    a.feed(_imu(2, 0), 0.0)  # tag 2 has no role any more
    a.feed(pc.UwbRange(0, 0, 0, responder=0, distance_mm=10), 0.0)  # a tag ranging to itself
    a.feed(pc.UwbRange(0, 0, 0, responder=2, distance_mm=10), 0.0)
    assert a.stats.unknown_tags == 3
    _run(a, [i * 0.01 for i in range(40)], tags=(0, 1, 3, 4, 5, 9))
    late_before = a.stats.late_packets
    a.feed(_imu(0, 50_000, seq=99), 0.39)  # a sample from 0.05 s, long after its frames went out
    assert a.stats.late_packets == late_before + 1
    # a sample no newer than the tag's last one is dropped (the buffer stays sorted), not counted late
    n = len(a.imu[0])
    a.feed(_imu(0, 390_000), 0.395)
    assert len(a.imu[0]) == n


def test_pause_after_idle_and_restart():
    """Silence past idle_s: the frames up to the newest sample come out, then the grid pauses; the next
    packet restarts it at its own time, with the gap counted and no frames for it."""
    a = FrameAssembler(latency_s=0.05, idle_s=0.75)
    first = _run(a, [i * 0.01 for i in range(21)])
    assert a.pause_if_idle(0.2 + 0.7) == [] and not a.paused
    rest = a.pause_if_idle(0.2 + 0.8)
    assert a.paused and a.stats.idle_gaps == 1
    assert rest and rest[-1].t <= 0.2 + 0.5 / FPS + 1e-9 and rest[0].t == pytest.approx(first[-1].t + 1 / FPS)
    assert a.frames() == [] and a.flush() == []
    after = _run(a, [3.0 + i * 0.01 for i in range(31)])
    assert a.stats.idle_s == pytest.approx(2.8)
    assert after[0].t == pytest.approx(np.floor(3.0 * FPS + 1e-6) / FPS) and not a.paused
    # a replay: the silence shows when the next packet comes, and the frames before it are returned first
    b = FrameAssembler(latency_s=0.05, idle_s=0.75)
    n0 = len(_run(b, [i * 0.01 for i in range(21)]))
    out = _feed_all(b, 2.0)
    assert b.stats.idle_gaps == 1 and out[0].t == pytest.approx((n0) / FPS) and all(f.t < 1.0 or f.t >= 2.0 for f in out)
    assert FrameAssembler(t0=0.5).t0 == 0.5
    with pytest.raises(ValueError, match=r"idle_s: expected more than latency_s \(0.05 s\), got 0.05"):
        FrameAssembler(latency_s=0.05, idle_s=0.05)


def test_silent_tags():
    a = FrameAssembler()
    _feed_all(a, 0.0)
    a.feed(_imu(0, 2_000_000), 2.0)
    assert a.silent_tags(2.5, after_s=1.0).tolist() == [False, True, True, True, True, True]
    assert not FrameAssembler().silent_tags(5.0, 1.0).any()  # never seen: not silent


def test_clock_fit_is_exact_without_jitter():
    """With a constant transport delay the fitted line is the truth to rounding (a large drift makes any
    error in the fit's reference point show)."""
    c = TagClock()
    for t in np.arange(0, 3.0, 0.01):
        c.update(t, 1.5 + 1.01 * t + 0.002)
    assert c.drift == pytest.approx(0.01, abs=1e-9)
    for t in (0.0, 1.234, 2.99, 10.0):
        assert c.to_host(t) == pytest.approx(1.5 + 1.01 * t + 0.002, abs=1e-9)
    # windows open every window_s of tag time: 3 s -> 6 closed windows of 0.5 s (the 7th still open)
    assert len(c.mins) == 5 and c.window_s == 0.5


def test_hello_roles_at_the_ends_of_the_range_and_batches():
    a = FrameAssembler()
    a.feed(pc.Hello(20, 0, 0, role=0), 0.0)
    a.feed(pc.Hello(25, 0, 0, role=5), 0.0)
    a.feed(pc.Hello(26, 0, 0, role=6), 0.0)  # no such sensor: ignored
    assert a.roles[20] == 0 and a.roles[25] == 5 and 26 not in a.roles and 0 not in a.roles and 5 not in a.roles
    # a batch's samples land at the header's time plus their own offsets
    b = pc.Batch(20, 0, 1_000_000, [pc.Imu(20, 0, 1_000_000 + 10_000 * i, (1.0, 0, 0, 0), (float(i), 0, 0))
                                     for i in range(5)])
    a.feed(b, 1.0)
    times = [round(x[0] - 1.0, 6) for x in a.imu[0]]
    assert times == [0.0, 0.01, 0.02, 0.03, 0.04] and [x[2][0] for x in a.imu[0]] == [0.0, 1.0, 2.0, 3.0, 4.0]
    # an IMU sample at the very time of the last one is a duplicate: not added
    a.feed(pc.Imu(20, 1, 1_040_000, (1.0, 0, 0, 0), (9.0, 0, 0)), 1.04)
    assert len(a.imu[0]) == 5 and a.imu[0][-1][2][0] == 4.0


def test_held_values_first_sample_and_future_ranges():
    """Past the newest sample its own values are held (not the one before); a frame up to one period before
    a tag's first sample takes that sample; a range taken after the frame is never used for it."""
    a = FrameAssembler(latency_s=0.05)
    fr = a.frames()
    for i in range(11):  # from 0.02 s: frame 0.0 is more than a period before, frame 1/60 within one
        t = round(0.02 + i * 0.01, 6)
        if t in (0.02, 0.10):  # ranges taken at 0.02 s (1 m) and 0.10 s (2 m)
            a.feed(pc.UwbRange(0, i, int(round(t * 1e6)), responder=1, distance_mm=1000 if t == 0.02 else 2000), t)
        fr += _feed_all(a, t)
    fr += a.frames(now=0.12 + 0.05 + 0.08)
    by_t = {round(f.t * FPS): f for f in fr}
    assert 0 not in by_t or not by_t[0].tag_valid.any()
    assert by_t[1].tag_valid.all() and by_t[1].acc[0, 0] == pytest.approx(0.02)  # 1/60 s: the first sample's
    late = [f for f in fr if f.t > 0.12 + 1e-9]
    assert late and all(f.acc[0, 0] == pytest.approx(0.12) for f in late if f.tag_valid[0])
    for f in fr:
        if 0.02 <= f.t < 0.10 - 1e-9:
            assert f.dist[0, 1] == pytest.approx(1.0), f.t  # the 2 m range is from later: not yet
        if f.t >= 0.10:
            assert f.dist[0, 1] == pytest.approx(2.0)
        assert np.all(np.diag(f.age) == 0.0)


def test_late_threshold_counters_and_loops():
    """A sample is late only when older than the frame already out minus one period and stale_imu_s; counters
    count every event; one bad sample in a batch does not drop the rest."""
    a = FrameAssembler(latency_s=0.05, roles={10 + k: k for k in range(6)})
    assert a.roles == {10 + k: k for k in range(6)}
    for i in range(40):
        for k in range(6):
            a.feed(_imu(10 + k, i * 10_000, acc=(i * 0.01, 0, 0)), i * 0.01)
        a.frames()
    limit = a.next_t - 1 / FPS - a.stale_imu_s
    n = len(a.imu[0])
    batch = pc.Batch(10, 0, int(round((limit - 0.01) * 1e6)), [
        _imu(10, int(round((limit - 0.01) * 1e6))),  # older than the limit: late
        _imu(10, int(round((limit + 0.005) * 1e6))),  # inside it: kept if newer than the buffer's last
        pc.UwbRange(10, 0, int(round((limit + 0.006) * 1e6)), responder=99, distance_mm=5),  # unknown responder
        pc.UwbRange(10, 0, int(round((limit + 0.007) * 1e6)), responder=11, distance_mm=1234),
    ])
    a.feed(batch, 0.40)
    assert a.stats.late_packets == 1 and a.stats.unknown_tags == 1
    assert len(a.imu[0]) == n  # the kept one is older than the buffer's newest: sorted buffers drop it
    assert a.uwb[(0, 1)][-1][1] == pytest.approx(1.234)  # the range after the unknown one still counted
    a.feed(_imu(42, 400_000), 0.40)
    a.feed(_imu(43, 400_000), 0.40)
    assert a.stats.unknown_tags == 3


def test_two_pauses_add_up_and_frames_asked_late_start_at_the_first_sample():
    a = FrameAssembler(latency_s=0.05, idle_s=0.75)
    _run(a, [i * 0.01 for i in range(11)])
    _run(a, [1.1 + i * 0.01 for i in range(11)])  # 1.0 s of silence
    _run(a, [2.2 + i * 0.01 for i in range(11)])  # another 1.0 s
    assert a.stats.idle_gaps == 2 and a.stats.idle_s == pytest.approx(2.0)
    b = FrameAssembler(latency_s=0.05)
    for i in range(31):
        for k in range(6):
            b.feed(_imu(k, i * 10_000), i * 0.01)
    got = b.frames()  # asked only now, 0.3 s of input in: every frame from the first sample's, none dropped
    assert got[0].t == pytest.approx(0.0) and len(got) == int(np.floor((0.30 - 0.05) * FPS)) + 1
    c = FrameAssembler(latency_s=0.05, t0=0.1)
    assert _run(c, [i * 0.01 for i in range(31)])[0].t == pytest.approx(0.1)


def test_clock_switches_to_a_line_at_three_points_and_counts_every_reset():
    c = TagClock()
    for t in np.arange(0, 1.03, 0.01):  # windows from 0, 0.51, 1.02: three points
        c.update(t, 2.0 + 1.001 * t)
    assert len(c.mins) == 2 and c.drift == pytest.approx(0.001, abs=1e-9)
    c.update(50.0, 10.0)
    c.update(80.0, 60.0)
    assert c.resets == 2
