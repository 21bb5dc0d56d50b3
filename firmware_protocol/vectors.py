"""Shared test vectors: ``python -m firmware_protocol.vectors`` rewrites ``vectors/v1.txt``.

Each line: ``<framed packet hex> | <canonical fields>``, fields as integers on the wire (the format the C
``proto_check`` prints and reads): ``KIND tag seq t_us flags <payload ints>``.
"""
from __future__ import annotations

import struct
from pathlib import Path

from . import codec as c

VECTORS = Path(__file__).parent / "vectors" / "v1.txt"
REJECTED = Path(__file__).parent / "vectors" / "v1_rejected.txt"
_NAMES = {c.T_HELLO: "HELLO", c.T_IMU: "IMU", c.T_UWB: "UWB", c.T_BATCH: "BATCH", c.T_STATUS: "STATUS",
          c.T_TIME_SYNC: "TSYNC"}


def _imu_ints(b: bytes, flags: int) -> list[int]:
    n = 13 if flags & c.FLAG_RAW_IMU else 7
    return list(struct.unpack_from(f"<{n}h", b))


def canonical(frame: bytes) -> str:
    """Canonical field text of one framed packet (with or without the trailing 0x00)."""
    raw = c.cobs_decode(frame.rstrip(b"\x00"))
    c.parse(raw)  # validates
    ver, typ, tag, flags, seq, t = c.HEADER.unpack_from(raw)
    b = raw[c.HEADER.size : -2]
    vals = [tag, seq, t, flags]
    if typ == c.T_IMU:
        vals += _imu_ints(b, flags)
    elif typ == c.T_UWB:
        vals += list(struct.unpack("<BHBbB", b))
    elif typ == c.T_HELLO:
        vals += list(struct.unpack("<B3BHHHI", b))
    elif typ == c.T_STATUS:
        vals += list(struct.unpack("<HBbHH", b))
    elif typ == c.T_TIME_SYNC:
        vals += list(struct.unpack("<qq", b))
    elif typ == c.T_BATCH:
        vals.append(b[0])
        off = 1
        for _ in range(b[0]):
            st, fl, dt = struct.unpack_from("<BBH", b, off)
            off += 4
            vals += [st, fl, dt]
            if st == c.T_IMU:
                ints = _imu_ints(b[off:], fl)
                off += 2 * len(ints)
            else:
                ints = list(struct.unpack_from("<BHBbB", b, off))
                off += 6
            vals += ints
    return _NAMES[typ] + " " + " ".join(str(v) for v in vals)


def sample_packets() -> list:
    return [
        c.Hello(0, 0, 0, role=0, fw=(1, 2, 3), capabilities=0x1F, imu_rate_hz=100, uwb_rate_hz=20, uid=0xDEADBEEF),
        c.Hello(5, 1, 1000, role=5),
        c.Imu(1, 2, 123456, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        c.Imu(2, 65535, 0xFFFFFFFF, (0.7071, 0.0, -0.7071, 0.0), (12.5, -65.0, 0.002)),
        c.Imu(3, 7, 42, (0.5, 0.5, 0.5, 0.5), (1.0, 2.0, 3.0), raw_acc=(0.0, 9.81, -9.81), gyro=(100.0, -2000.0, 0.5)),
        c.UwbRange(0, 9, 5000, responder=5, distance_mm=812, quality=200, rssi_dbm=-71),
        c.UwbRange(4, 10, 5001, responder=2, distance_mm=65535, quality=0, rssi_dbm=-128, nlos=True, invalid=True),
        c.Status(3, 11, 99, battery_mv=3871, battery_pct=76, temperature_c=-5, error_flags=0x0102, rx_dropped=3),
        c.TimeSync(2, 12, 77, tc1=0, ts1=1_700_000_000_123_456_789),
        c.TimeSync(2, 13, 78, tc1=-5, ts1=9_223_372_036_854_775_807),
        c.Batch(1, 14, 1000, [c.Imu(1, 14, 1000, (1.0, 0, 0, 0), (0.1, 0.2, 0.3)),
                              c.Imu(1, 14, 6000, (0.0, 1.0, 0, 0), (-0.1, -0.2, -0.3), raw_acc=(1, 2, 3), gyro=(4, 5, 6)),
                              c.UwbRange(1, 14, 7000, responder=3, distance_mm=1500)]),
        c.Imu(0, 256, 0, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),  # zeros exercise COBS
        c.Batch(2, 15, 2000, [c.Imu(2, 15, 2000 + 2500 * i, (1.0, 0, 0, 0), (0.01 * i, 0, 0))
                              for i in range(c.MAX_BATCH)]),  # the largest batch both codecs take
    ]


def _frame(typ: int, payload: bytes, tag: int = 1, seq: int = 0, t_us: int = 0, crc_ok: bool = True) -> bytes:
    raw = c.HEADER.pack(c.VERSION, typ, tag, 0, seq, t_us) + payload
    crc = c.crc16(raw) ^ (0 if crc_ok else 0x0101)
    return c.cobs_encode(raw + struct.pack("<H", crc)) + b"\x00"


def rejected_frames() -> list[tuple[bytes, str]]:
    """Frames with a valid framing that every receiver must reject (and count): ``[(frame, why)]``."""
    imu = struct.pack("<BBH", c.T_IMU, 0, 0) + struct.pack("<4h3h", 16384, 0, 0, 0, 0, 0, 0)
    return [
        (_frame(c.T_BATCH, bytes([c.MAX_BATCH + 1]) + imu * (c.MAX_BATCH + 1)), "batch of 17 samples (limit 16)"),
        (_frame(c.T_BATCH, bytes([0])), "batch of 0 samples"),
        (_frame(c.T_IMU, struct.pack("<4h3h", 16384, 0, 0, 0, 0, 0, 0), crc_ok=False), "bad CRC"),
        (_frame(c.T_UWB, bytes(5)), "UWB payload 5 bytes (expected 6)"),
        (_frame(0x7F, b""), "unknown type 0x7f"),
    ]


def write_vectors(path: Path = VECTORS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"{c.encode(p).hex()} | {canonical(c.encode(p))}" for p in sample_packets()]
    path.write_text("# udp-edge tag protocol v1 test vectors: <frame hex> | <canonical fields>\n" + "\n".join(lines) + "\n")
    rej = [f"{f.hex()} | {why}" for f, why in rejected_frames()]
    REJECTED.write_text("# udp-edge tag protocol v1: frames every receiver must reject: <frame hex> | why\n"
                        + "\n".join(rej) + "\n")


if __name__ == "__main__":
    write_vectors()
    print(f"wrote {VECTORS}")
