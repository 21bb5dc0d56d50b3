"""Python codec of the udp-edge tag protocol v1 (see PROTOCOL.md): COBS framing, CRC-16/CCITT-FALSE.

``encode(packet) -> bytes`` returns one framed packet (COBS + 0x00 delimiter).
``Decoder().feed(data) -> list[packet]`` accepts arbitrary chunks, resynchronises on the next 0x00 after
garbage, rejects bad CRCs and counts everything in ``Decoder.stats``.
"""
from __future__ import annotations

import binascii
import struct
import zlib
from collections import deque
from dataclasses import dataclass, field

VERSION = 1
HEADER = struct.Struct("<BBBBHI")  # version, type, tag, flags, seq, t_us
MAX_PACKET = 512  # decoded bytes; longer frames are rejected (bounded memory on garbage)
MAX_BATCH = 16  # samples per BATCH packet (PROTOCOL.md §3; the C reference's UDPE_MAX_BATCH)

T_HELLO, T_IMU, T_UWB, T_BATCH, T_STATUS, T_TIME_SYNC = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
FLAG_RAW_IMU = 0x01

QUAT_SCALE = 1.0 / 16384.0  # Q14
ACC_SCALE = 1.0 / 500.0  # m/s² per LSB (2 mm/s², ±65.5 m/s²)
RAW_ACC_SCALE = 9.80665 / 2048.0  # m/s² per LSB (±16 g)
GYRO_SCALE = 1.0 / 16.4  # deg/s per LSB (±2000 dps)

CAP_IMU, CAP_UWB, CAP_RAW_IMU, CAP_BATCH, CAP_TIME_SYNC = 0x01, 0x02, 0x04, 0x08, 0x10


def crc16_ccitt_false(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0; check('123456789') = 0x29B1."""
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def crc16(data: bytes) -> int:
    """Fast path: binascii's CRC-CCITT (poly 0x1021, unreflected) with init 0xFFFF is CCITT-FALSE."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    out = bytearray([0])
    code_i, code = 0, 1
    for b in data:
        if b == 0:
            out[code_i] = code
            code_i, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_i] = code
                code_i, code = len(out), 1
                out.append(0)
    out[code_i] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode` for one frame without its 0x00 delimiter."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise ValueError("COBS: bad code byte or block runs past the frame")
        out += data[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


@dataclass
class Hello:
    tag: int
    seq: int
    t_us: int
    role: int  # 0..5 = lw, rw, lk, rk, head, root; 255 = unassigned
    fw: tuple[int, int, int] = (1, 0, 0)
    capabilities: int = CAP_IMU | CAP_UWB
    imu_rate_hz: int = 100
    uwb_rate_hz: int = 20
    uid: int = 0


@dataclass
class Imu:
    """Orientation quaternion (w, x, y, z) tag->world and free acceleration (m/s², world frame)."""

    tag: int
    seq: int
    t_us: int
    quat: tuple[float, float, float, float]
    acc: tuple[float, float, float]
    raw_acc: tuple[float, float, float] | None = None  # m/s², sensor frame
    gyro: tuple[float, float, float] | None = None  # deg/s


@dataclass
class UwbRange:
    tag: int  # initiator
    seq: int
    t_us: int
    responder: int
    distance_mm: int
    quality: int = 255
    rssi_dbm: int = -80
    nlos: bool = False
    invalid: bool = False


@dataclass
class Batch:
    """Several IMU / UWB samples in one packet; each carries its own ``t_us``."""

    tag: int
    seq: int
    t_us: int
    samples: list = field(default_factory=list)


@dataclass
class Status:
    tag: int
    seq: int
    t_us: int
    battery_mv: int
    battery_pct: int
    temperature_c: int = 25
    error_flags: int = 0
    rx_dropped: int = 0


@dataclass
class TimeSync:
    """MAVLink TIMESYNC style: a request has ``tc1 = 0`` and ``ts1`` = sender time (ns); the reply echoes
    ``ts1`` and fills ``tc1`` with the responder's time (ns)."""

    tag: int
    seq: int
    t_us: int
    tc1: int
    ts1: int


def _q(v: float, scale: float) -> int:
    return max(-32768, min(32767, int(round(v / scale))))


def _imu_payload(p: Imu) -> tuple[bytes, int]:
    out = struct.pack("<4h3h", *(_q(v, QUAT_SCALE) for v in p.quat), *(_q(v, ACC_SCALE) for v in p.acc))
    flags = 0
    if p.raw_acc is not None and p.gyro is not None:
        out += struct.pack("<3h3h", *(_q(v, RAW_ACC_SCALE) for v in p.raw_acc), *(_q(v, GYRO_SCALE) for v in p.gyro))
        flags |= FLAG_RAW_IMU
    return out, flags


def _uwb_payload(p: UwbRange) -> bytes:
    fl = (1 if p.nlos else 0) | (2 if p.invalid else 0)
    return struct.pack("<BHBbB", p.responder, max(0, min(65535, int(p.distance_mm))), p.quality, p.rssi_dbm, fl)


def payload_of(p) -> tuple[int, bytes, int]:
    """(type, payload, header flags)."""
    if isinstance(p, Imu):
        pl, fl = _imu_payload(p)
        return T_IMU, pl, fl
    if isinstance(p, UwbRange):
        return T_UWB, _uwb_payload(p), 0
    if isinstance(p, Hello):
        return T_HELLO, struct.pack("<B3BHHHI", p.role, *p.fw, p.capabilities, p.imu_rate_hz, p.uwb_rate_hz, p.uid), 0
    if isinstance(p, Status):
        return T_STATUS, struct.pack("<HBbHH", p.battery_mv, p.battery_pct, p.temperature_c, p.error_flags, p.rx_dropped), 0
    if isinstance(p, TimeSync):
        return T_TIME_SYNC, struct.pack("<qq", p.tc1, p.ts1), 0
    if isinstance(p, Batch):
        if not 1 <= len(p.samples) <= MAX_BATCH:
            raise ValueError(f"a batch holds 1..{MAX_BATCH} samples, got {len(p.samples)}")
        body = bytearray([len(p.samples)])
        for s in p.samples:
            t, pl, fl = payload_of(s)
            dt = s.t_us - p.t_us
            if not 0 <= dt <= 0xFFFF or t not in (T_IMU, T_UWB):
                raise ValueError("batch samples must be IMU/UWB within 65535 µs after the batch timestamp")
            body += struct.pack("<BBH", t, fl, dt) + pl
        return T_BATCH, bytes(body), 0
    raise TypeError(f"not a protocol packet: {type(p).__name__}")


def encode(p) -> bytes:
    """One framed packet: COBS(header | payload | CRC16 LE) + b'\\x00'."""
    t, pl, flags = payload_of(p)
    raw = HEADER.pack(VERSION, t, p.tag & 0xFF, flags, p.seq & 0xFFFF, p.t_us & 0xFFFFFFFF) + pl
    raw += struct.pack("<H", crc16(raw))
    return cobs_encode(raw) + b"\x00"


class ProtocolError(ValueError):
    pass


class CrcError(ProtocolError):
    """The frame's CRC does not match its bytes (counted apart from other bad frames)."""


class VersionError(ProtocolError):
    """An intact packet (its CRC matches) of another protocol version: a hub newer or older than this codec."""

    def __init__(self, version: int):
        super().__init__(f"unsupported version {version}")
        self.version = version


def _parse_imu(tag, seq, t, flags, b: bytes) -> tuple[Imu, int]:
    if len(b) < 14:
        raise ProtocolError("IMU payload too short")
    v = struct.unpack_from("<4h3h", b)
    quat = tuple(x * QUAT_SCALE for x in v[:4])
    acc = tuple(x * ACC_SCALE for x in v[4:])
    if flags & FLAG_RAW_IMU:
        if len(b) < 26:
            raise ProtocolError("IMU raw payload too short")
        r = struct.unpack_from("<3h3h", b, 14)
        return Imu(tag, seq, t, quat, acc, tuple(x * RAW_ACC_SCALE for x in r[:3]), tuple(x * GYRO_SCALE for x in r[3:])), 26
    return Imu(tag, seq, t, quat, acc), 14


def _parse_uwb(tag, seq, t, b: bytes) -> tuple[UwbRange, int]:
    if len(b) < 6:
        raise ProtocolError("UWB payload too short")
    r, d, q, rssi, fl = struct.unpack_from("<BHBbB", b)
    return UwbRange(tag, seq, t, r, d, q, rssi, bool(fl & 1), bool(fl & 2)), 6


def parse(raw: bytes):
    """Decoded (un-COBSed) bytes of one packet -> packet dataclass; raises ProtocolError."""
    if len(raw) < HEADER.size + 2:
        raise ProtocolError("frame too short")
    if crc16(raw[:-2]) != struct.unpack_from("<H", raw, len(raw) - 2)[0]:
        raise CrcError("bad CRC")
    ver, typ, tag, flags, seq, t = HEADER.unpack_from(raw)
    if ver != VERSION:
        raise VersionError(ver)
    b = raw[HEADER.size : -2]
    exact = {T_HELLO: 14, T_STATUS: 8, T_TIME_SYNC: 16, T_UWB: 6}
    if typ in exact and len(b) != exact[typ]:
        raise ProtocolError(f"type {typ:#04x}: payload is {len(b)} bytes, expected {exact[typ]}")
    if typ == T_IMU:
        p, n = _parse_imu(tag, seq, t, flags, b)
        if n != len(b):
            raise ProtocolError("IMU payload length mismatch")
        return p
    if typ == T_UWB:
        return _parse_uwb(tag, seq, t, b)[0]
    if typ == T_HELLO:
        role, a, bb, c, caps, ir, ur, uid = struct.unpack("<B3BHHHI", b)
        return Hello(tag, seq, t, role, (a, bb, c), caps, ir, ur, uid)
    if typ == T_STATUS:
        return Status(tag, seq, t, *struct.unpack("<HBbHH", b))
    if typ == T_TIME_SYNC:
        return TimeSync(tag, seq, t, *struct.unpack("<qq", b))
    if typ == T_BATCH:
        if not b:
            raise ProtocolError("empty batch")
        n, off, samples = b[0], 1, []
        if not 1 <= n <= MAX_BATCH:
            raise ProtocolError(f"batch of {n} samples, expected 1..{MAX_BATCH}")
        for _ in range(n):
            if off + 4 > len(b):
                raise ProtocolError("batch truncated")
            st, fl, dt = struct.unpack_from("<BBH", b, off)
            off += 4
            if st == T_IMU:
                s, k = _parse_imu(tag, seq, t + dt, fl, b[off:])
            elif st == T_UWB:
                s, k = _parse_uwb(tag, seq, t + dt, b[off:])
            else:
                raise ProtocolError(f"batch sample type {st:#04x}")
            samples.append(s)
            off += k
        if off != len(b):
            raise ProtocolError("batch length mismatch")
        return Batch(tag, seq, t, samples)
    raise ProtocolError(f"unknown message type {typ:#04x}")


@dataclass
class TagCounters:
    received: int = 0
    lost: int = 0  # sequence numbers skipped and never seen since
    duplicates: int = 0
    reordered: int = 0  # arrived after a later sequence number
    last_seq: int | None = None
    recent: deque = field(default_factory=lambda: deque(maxlen=256), repr=False)


@dataclass
class DecoderStats:
    packets: int = 0
    bad_crc: int = 0
    bad_frames: int = 0  # COBS errors, short, unknown type/version, oversize
    other_versions: dict = field(default_factory=dict)  # protocol version -> intact packets of it (in bad_frames)
    bytes_discarded: int = 0
    tags: dict = field(default_factory=dict)  # tag id -> TagCounters

    def lost(self) -> int:
        return sum(c.lost for c in self.tags.values())


class Decoder:
    """Streaming decoder; ``feed`` may be called with any chunking of the byte stream."""

    def __init__(self, max_packet: int = MAX_PACKET):
        self._buf = bytearray()
        self._overflow = False
        self.max_frame = max_packet + max_packet // 254 + 2
        self.stats = DecoderStats()

    def feed(self, data: bytes) -> list:
        out = []
        start = 0
        while True:
            z = data.find(b"\x00", start)
            if z < 0:
                chunk = data[start:]
                if len(self._buf) + len(chunk) > self.max_frame:
                    self.stats.bytes_discarded += len(self._buf) + len(chunk)
                    self._buf.clear()
                    self._overflow = True
                else:
                    self._buf += chunk
                return out
            frame = bytes(self._buf) + data[start:z]
            self._buf.clear()
            start = z + 1
            # an oversize frame is one whether its bytes came in several reads (the tail of an overflow) or
            # in the read that also holds its delimiter: counted as a bad frame, never parsed (so never a CRC
            # error by the luck of the chunking; the C decoder's fixed buffer does the same)
            if self._overflow or len(frame) > self.max_frame:
                self._overflow = False
                self.stats.bytes_discarded += len(frame) + 1
                self.stats.bad_frames += 1
                continue
            if not frame:
                continue
            p = self._frame(frame)
            if p is not None:
                out.append(p)

    def end_datagram(self) -> None:
        """Over UDP frames never span datagrams: an unterminated tail is discarded and counted."""
        if self._buf or self._overflow:
            self.stats.bytes_discarded += len(self._buf)
            self.stats.bad_frames += 1
            self._buf.clear()
            self._overflow = False

    def _frame(self, frame: bytes):
        try:
            raw = cobs_decode(frame)
            p = parse(raw)
        except CrcError:
            self.stats.bad_crc += 1
            self.stats.bytes_discarded += len(frame) + 1
            return None
        except VersionError as e:
            self.stats.other_versions[e.version] = self.stats.other_versions.get(e.version, 0) + 1
            self.stats.bad_frames += 1
            self.stats.bytes_discarded += len(frame) + 1
            return None
        except (ValueError, struct.error):
            self.stats.bad_frames += 1
            self.stats.bytes_discarded += len(frame) + 1
            return None
        self.stats.packets += 1
        self._track(p.tag, p.seq)
        return p

    def _track(self, tag: int, seq: int) -> None:
        c = self.stats.tags.setdefault(tag, TagCounters())
        c.received += 1
        if seq in c.recent:
            c.duplicates += 1
            return
        c.recent.append(seq)
        if c.last_seq is not None:
            d = (seq - c.last_seq) & 0xFFFF
            if d >= 0x8000:
                c.reordered += 1
                c.lost = max(0, c.lost - 1)  # it was counted as lost when its successor came
                return
            c.lost += d - 1
        c.last_seq = seq


# ------------------------------------------------------------------------------------ capture files

CAPTURE_MAGIC = b"UDPCAP1\n"
_REC = struct.Struct("<QI")  # arrival time ns, length


def capture_record(t_ns: int, data: bytes) -> bytes:
    """One capture record: t_ns u64 | len u32 | data | crc32(t_ns|len|data) u32 (all LE)."""
    head = _REC.pack(t_ns, len(data))
    return head + data + struct.pack("<I", zlib.crc32(head + data))


def iter_capture(file_bytes):
    """Yield ``(t_ns, data)`` records from ``bytes`` or any buffer (an ``mmap``: records are copied out one
    at a time); stops cleanly at a torn or truncated tail.

    Returns (via StopIteration value) whether the capture ended cleanly.
    """
    if bytes(file_bytes[: len(CAPTURE_MAGIC)]) != CAPTURE_MAGIC:
        raise ValueError(f"not a udp-edge capture (expected magic {CAPTURE_MAGIC!r})")
    off = len(CAPTURE_MAGIC)
    n = len(file_bytes)
    while off < n:
        if off + _REC.size > n:
            return False
        t, ln = _REC.unpack_from(file_bytes, off)
        end = off + _REC.size + ln + 4
        if end > n:
            return False
        (crc,) = struct.unpack_from("<I", file_bytes, end - 4)
        if zlib.crc32(file_bytes[off : end - 4]) != crc:
            return False
        yield t, file_bytes[off + _REC.size : end - 4]
        off = end
    return True


def read_capture(file_bytes: bytes) -> bytes:
    """The protocol byte stream recorded in a capture file (up to any truncation)."""
    return b"".join(d for _, d in iter_capture(file_bytes))
