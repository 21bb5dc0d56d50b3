"""The Python codec to the bit: every decoded field of every vector, every rejection's message, the decoder's
exact byte and frame accounting. Written against the survivors of the mutation benchmark
(benchmarks/bench_mutation.py: what the other protocol tests let through)."""
import struct

import pytest

from firmware_protocol import codec as c
from firmware_protocol.vectors import VECTORS


def _ints(p) -> list[int]:
    """A decoded packet object back to its wire integers (the vectors' canonical field order), from the
    object's attributes only."""
    head = [p.tag, p.seq, p.t_us]
    if isinstance(p, c.Hello):
        return ["HELLO", *head, 0, p.role, *p.fw, p.capabilities, p.imu_rate_hz, p.uwb_rate_hz, p.uid]
    if isinstance(p, c.Status):
        return ["STATUS", *head, 0, p.battery_mv, p.battery_pct, p.temperature_c, p.error_flags, p.rx_dropped]
    if isinstance(p, c.TimeSync):
        return ["TSYNC", *head, 0, p.tc1, p.ts1]
    if isinstance(p, c.Batch):
        out = ["BATCH", *head, 0, len(p.samples)]
        for s in p.samples:
            body = _ints(s)
            kind = c.T_IMU if body[0] == "IMU" else c.T_UWB
            out += [kind, body[4], s.t_us - p.t_us, *body[5:]]
        return out
    if isinstance(p, c.Imu):
        raw = p.raw_acc is not None
        vals = [round(q * 16384) for q in p.quat] + [round(a * 500) for a in p.acc]
        if raw:
            vals += [round(a / c.RAW_ACC_SCALE) for a in p.raw_acc] + [round(g / c.GYRO_SCALE) for g in p.gyro]
        return ["IMU", *head, int(raw), *vals]
    assert isinstance(p, c.UwbRange)
    return ["UWB", *head, 0, p.responder, p.distance_mm, p.quality, p.rssi_dbm, int(p.nlos) | 2 * int(p.invalid)]


def test_every_vector_decodes_to_its_fields():
    lines = [ln for ln in VECTORS.read_text().splitlines() if not ln.startswith("#")]
    assert len(lines) >= 10
    for ln in lines:
        h, want = ln.split(" | ")
        (p,) = c.Decoder().feed(bytes.fromhex(h))
        assert " ".join(map(str, _ints(p))) == want, ln


def _raw(typ: int, payload: bytes, ver: int = 1, flags: int = 0, tag: int = 1, seq: int = 2, t: int = 3) -> bytes:
    body = c.HEADER.pack(ver, typ, tag, flags, seq, t) + payload
    return body + struct.pack("<H", c.crc16(body))


IMU = struct.pack("<7h", 16384, 0, 0, 0, 1, 2, 3)
UWB = struct.pack("<BHBbB", 2, 1500, 200, -70, 0)
SAMPLE_IMU = struct.pack("<BBH", c.T_IMU, 0, 10) + IMU


@pytest.mark.parametrize("raw,message", [
    (b"\x01" * 11, "frame too short"),
    (_raw(c.T_IMU, IMU)[:-1] + b"\x00", "bad CRC"),
    (_raw(c.T_IMU, IMU, ver=2), "unsupported version 2"),
    (_raw(c.T_UWB, UWB + b"\x00"), "type 0x03: payload is 7 bytes, expected 6"),
    (_raw(c.T_HELLO, b"\x00" * 13), "type 0x01: payload is 13 bytes, expected 14"),
    (_raw(c.T_STATUS, b"\x00" * 9), "type 0x05: payload is 9 bytes, expected 8"),
    (_raw(c.T_TIME_SYNC, b"\x00" * 15), "type 0x06: payload is 15 bytes, expected 16"),
    (_raw(c.T_IMU, IMU + b"\x00"), "IMU payload length mismatch"),
    (_raw(c.T_IMU, IMU, flags=c.FLAG_RAW_IMU), "IMU raw payload too short"),
    (_raw(c.T_IMU, IMU + b"\x00" * 13, flags=c.FLAG_RAW_IMU), "IMU payload length mismatch"),
    (_raw(c.T_IMU, IMU[:-2]), "IMU payload too short"),
    (_raw(c.T_BATCH, b""), "empty batch"),
    (_raw(c.T_BATCH, b"\x00"), "batch of 0 samples, expected 1..16"),
    (_raw(c.T_BATCH, b"\x11" + SAMPLE_IMU * 17), "batch of 17 samples, expected 1..16"),
    (_raw(c.T_BATCH, b"\x02" + SAMPLE_IMU + b"\x02\x00"), "batch truncated"),
    (_raw(c.T_BATCH, b"\x01" + struct.pack("<BBH", c.T_STATUS, 0, 0) + b"\x00" * 8), "batch sample type 0x05"),
    (_raw(c.T_BATCH, b"\x01" + SAMPLE_IMU + b"\x00"), "batch length mismatch"),
    (_raw(c.T_BATCH, b"\x01" + struct.pack("<BBH", c.T_IMU, c.FLAG_RAW_IMU, 0) + IMU), "IMU raw payload too short"),
    (_raw(c.T_BATCH, b"\x01" + struct.pack("<BBH", c.T_UWB, 0, 0) + UWB[:5]), "UWB payload too short"),
    (_raw(0x7F, b""), "unknown message type 0x7f"),
])
def test_each_rejection_says_why(raw, message):
    with pytest.raises(c.ProtocolError) as e:
        c.parse(raw)
    assert str(e.value) == message
    assert isinstance(e.value, c.CrcError) == (message == "bad CRC")


def test_batch_sizes_at_the_limits():
    """1 and 16 samples are valid batches, sample times are the header's plus dt."""
    for n in (1, 16):
        p = c.parse(_raw(c.T_BATCH, bytes([n]) + SAMPLE_IMU * n, t=1000))
        assert len(p.samples) == n and all(s.t_us == 1010 and s.tag == 1 and s.seq == 2 for s in p.samples)
    u = c.parse(_raw(c.T_BATCH, b"\x01" + struct.pack("<BBH", c.T_UWB, 0, 7) + UWB, t=50)).samples[0]
    assert (u.tag, u.seq, u.t_us, u.responder, u.distance_mm) == (1, 2, 57, 2, 1500)


@pytest.mark.parametrize("flags,nlos,invalid", [(0, False, False), (1, True, False), (2, False, True), (3, True, True)])
def test_uwb_flag_bits(flags, nlos, invalid):
    p = c.parse(_raw(c.T_UWB, struct.pack("<BHBbB", 4, 65535, 0, -128, flags)))
    assert (p.nlos, p.invalid, p.distance_mm, p.rssi_dbm) == (nlos, invalid, 65535, -128)
    back = c.parse(c.cobs_decode(c.encode(p)[:-1]))
    assert (back.nlos, back.invalid) == (nlos, invalid)


def test_raw_imu_fields_and_scales():
    raw_vals = (2048, -2048, 100, 164, -164, -32768)
    p = c.parse(_raw(c.T_IMU, IMU + struct.pack("<6h", *raw_vals), flags=c.FLAG_RAW_IMU))
    assert p.raw_acc == pytest.approx((9.80665, -9.80665, 100 * 9.80665 / 2048))
    assert p.gyro == pytest.approx((10.0, -10.0, -32768 / 16.4))
    assert p.acc == pytest.approx((0.002, 0.004, 0.006)) and p.quat == (1.0, 0.0, 0.0, 0.0)


def test_status_and_time_sync_signedness():
    """Unsigned 16-bit battery, flags and drop counts above 32767; signed temperature and time stamps."""
    s = c.Status(1, 2, 3, battery_mv=65000, battery_pct=200, temperature_c=-40, error_flags=0x8001, rx_dropped=40000)
    back = c.Decoder().feed(c.encode(s))[0]
    assert (back.battery_mv, back.battery_pct, back.temperature_c, back.error_flags, back.rx_dropped) == (
        65000, 200, -40, 0x8001, 40000)
    ts = c.TimeSync(1, 2, 3, tc1=-(2 ** 63), ts1=-1)
    back = c.Decoder().feed(c.encode(ts))[0]
    assert (back.tc1, back.ts1) == (-(2 ** 63), -1)


def test_encode_refuses_what_the_wire_cannot_carry():
    imu = c.Imu(1, 0, 0, (1.0, 0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match=r"^a batch holds 1..16 samples, got 0$"):
        c.encode(c.Batch(1, 0, 0, []))
    c.encode(c.Batch(1, 0, 0, [imu]))  # one is fine
    late = c.Imu(1, 0, 65536, (1.0, 0, 0, 0), (0, 0, 0))
    edge = c.Imu(1, 0, 65535, (1.0, 0, 0, 0), (0, 0, 0))
    assert c.parse(c.cobs_decode(c.encode(c.Batch(1, 0, 0, [edge]))[:-1])).samples[0].t_us == 65535
    for bad in ([late], [c.Status(1, 0, 0, 1, 1)], [c.Imu(1, 0, -1, (1.0, 0, 0, 0), (0, 0, 0))]):
        with pytest.raises(ValueError, match=r"^batch samples must be IMU/UWB within 65535 µs after the batch timestamp$"):
            c.encode(c.Batch(1, 0, 0, bad))
    with pytest.raises(TypeError, match=r"^not a protocol packet: dict$"):
        c.encode({})
    with pytest.raises(ValueError, match=r"^COBS: bad code byte or block runs past the frame$"):
        c.cobs_decode(b"\x05\x01")


def test_cobs_round_trip_around_block_boundaries():
    for n in (0, 1, 253, 254, 255, 508, 509):
        for fill in (b"\x00", b"\x07"):
            data = fill * n + b"\x01\x00\x02"
            enc = c.cobs_encode(data)
            assert b"\x00" not in enc and c.cobs_decode(enc) == data


def test_decoder_accounts_for_every_byte():
    """Bytes discarded, bad frames and bad CRCs counted exactly, whatever goes wrong and however often."""
    good = c.encode(c.UwbRange(1, 5, 100, 2, 1234))
    raw = bytearray(c.cobs_decode(good[:-1]))
    raw[c.HEADER.size + 1] ^= 0x10  # the distance, CRC left as it was
    bad_crc = c.cobs_encode(bytes(raw)) + b"\x00"
    d = c.Decoder()
    junk = b"\x05\x01\x01"  # a COBS block that runs past the frame
    out = d.feed(junk + b"\x00" + bytes(bad_crc) + bytes(bad_crc) + junk + b"\x00" + good)
    assert len(out) == 1 and out[0].distance_mm == 1234
    assert (d.stats.bad_frames, d.stats.bad_crc, d.stats.packets) == (2, 2, 1)
    assert d.stats.bytes_discarded == 2 * (len(junk) + 1) + 2 * len(bad_crc)
    # an oversize frame: the bytes up to its end are discarded and it counts as one bad frame
    d = c.Decoder(max_packet=64)
    assert d.max_frame == 64 + 64 // 254 + 2
    big = b"\x01" * (d.max_frame + 1)
    assert d.feed(big) == [] and d.stats.bytes_discarded == len(big) and d.stats.bad_frames == 0
    assert d.feed(b"\x01\x01\x00" + good) and d.stats.bad_frames == 1 and d.stats.bytes_discarded == len(big) + 3
    # exactly max_frame bytes without a delimiter are kept (a frame may be that long)
    d = c.Decoder(max_packet=64)
    d.feed(b"\x01" * d.max_frame)
    assert d.stats.bytes_discarded == 0
    d.end_datagram()
    assert d.stats.bytes_discarded == d.max_frame and d.stats.bad_frames == 1
    d.end_datagram()  # nothing left: nothing more counted
    assert d.stats.bad_frames == 1
    # over UDP an oversize tail ends with the datagram: counted once, and the next frame decodes
    d = c.Decoder(max_packet=64)
    d.feed(big)
    d.end_datagram()
    assert d.stats.bad_frames == 1 and d.feed(good) and d.stats.packets == 1


def test_sequence_tracking_counts_lost_duplicates_and_reordered():
    d = c.Decoder()
    for seq in (65530, 65531, 65534, 65532, 65532, 65535, 3, 1):
        d.feed(c.encode(c.UwbRange(7, seq, 0, 1, 1000)))
    t = d.stats.tags[7]
    # 65531 -> 65534 loses 65532, 65533; 65532 arrives late (reordered: no longer lost); its repeat is a
    # duplicate; 65535 -> 3 wraps past 0, 1, 2 (lost); 1 comes late (reordered, found)
    assert (t.received, t.duplicates, t.reordered) == (8, 1, 2)
    assert t.lost == 1 + 3 - 1 and d.stats.lost() == 3 and t.last_seq == 3
