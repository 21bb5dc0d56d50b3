"""Wire protocol: codec, C reference vs Python, fuzzing, captures."""
import shutil
import subprocess

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ROOT
from firmware_protocol import codec as c
from firmware_protocol.vectors import VECTORS, canonical, sample_packets

C_DIR = ROOT / "firmware_protocol" / "c"


def test_crc_check_value_and_cobs():
    assert c.crc16(b"123456789") == 0x29B1 == c.crc16_ccitt_false(b"123456789")
    for d in [b"", b"\x00", b"\x00" * 3, bytes(range(256)), bytes(range(1, 256)) * 3, bytes(700)]:
        e = c.cobs_encode(d)
        assert 0 not in e and c.cobs_decode(e) == d
    with pytest.raises(ValueError):
        c.cobs_decode(b"\x05\x01")


def test_round_trip_every_packet_type():
    for p in sample_packets():
        got = c.Decoder().feed(c.encode(p))
        assert len(got) == 1 and type(got[0]) is type(p)
        q = got[0]
        assert (q.tag, q.seq, q.t_us & 0xFFFFFFFF) == (p.tag, p.seq, p.t_us & 0xFFFFFFFF)
        if isinstance(p, c.Imu):
            np.testing.assert_allclose(q.quat, p.quat, atol=1 / 16384)
            np.testing.assert_allclose(q.acc, np.clip(p.acc, -65.5, 65.5), atol=1 / 500)
        assert "tag=" in repr(q) and "seq=" in repr(q)


def test_vectors_are_current():
    lines = [ln for ln in VECTORS.read_text().splitlines() if not ln.startswith("#")]
    assert [ln.split(" | ")[0] for ln in lines] == [c.encode(p).hex() for p in sample_packets()]
    for ln in lines:
        h, f = ln.split(" | ")
        assert canonical(bytes.fromhex(h)) == f


@pytest.fixture(scope="module")
def proto_check(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    assert cc, "a C compiler is needed for the protocol tests"
    exe = tmp_path_factory.mktemp("c") / "proto_check"
    # No -D_POSIX_C_SOURCE: proto_check.c defines what it needs for strtok_r under -std=c99 itself.
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic",
                    "-o", str(exe), str(C_DIR / "proto_check.c"), str(C_DIR / "udpe_proto.c")], check=True, timeout=120)
    return exe


def test_c_decodes_python_vectors(proto_check):
    out = subprocess.run([str(proto_check), "decode", str(VECTORS)], capture_output=True, text=True, check=True,
                         timeout=60)
    want = [ln.split(" | ")[1] for ln in VECTORS.read_text().splitlines() if not ln.startswith("#")]
    assert out.stdout.splitlines() == want


def test_c_encodes_to_python_bytes(proto_check):
    out = subprocess.run([str(proto_check), "encode", str(VECTORS)], capture_output=True, text=True, check=True,
                         timeout=60)
    frames = [bytes.fromhex(h) for h in out.stdout.split()]
    want = [ln.split(" | ")[0] for ln in VECTORS.read_text().splitlines() if not ln.startswith("#")]
    assert [f.hex() for f in frames] == want
    dec = c.Decoder()
    assert [type(p) for p in dec.feed(b"".join(frames))] == [type(p) for p in sample_packets()]


def test_decoder_chunking_garbage_and_counters():
    pk = [c.Imu(1, s, 1000 * s, (1, 0, 0, 0), (0, 0, 0)) for s in range(10)]
    stream = b"\x13\x37garbage\x00" + b"".join(c.encode(p) for i, p in enumerate(pk) if i != 4)
    raw = bytearray(c.cobs_decode(c.encode(c.Imu(2, 0, 0, (1, 0, 0, 0), (0, 0, 0)))[:-1]))
    raw[12] ^= 0x55  # payload bit flips, CRC left as it was
    bad = c.cobs_encode(bytes(raw)) + b"\x00"
    stream += bytes(bad) + c.encode(pk[7]) + c.encode(pk[4])  # duplicate 7, late 4
    for chunk in (1, 3, 7, 1000):
        d = c.Decoder()
        got = []
        for i in range(0, len(stream), chunk):
            got += d.feed(stream[i : i + chunk])
        assert [p.seq for p in got if p.tag == 1] == [0, 1, 2, 3, 5, 6, 7, 8, 9, 7, 4]
        t = d.stats.tags[1]
        assert (t.lost, t.duplicates, t.reordered) == (0, 1, 1)  # 4 was lost until it came late
        assert d.stats.bad_crc == 1 and d.stats.bad_frames >= 1
    d = c.Decoder()
    d.feed(b"".join(c.encode(p) for i, p in enumerate(pk) if i != 4))
    assert d.stats.tags[1].lost == 1


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_fuzz_random_bytes_never_crash(data):
    d = c.Decoder()
    got = d.feed(data)
    for p in got:  # whatever decodes is a well-formed packet: it re-encodes to a frame that decodes to itself
        assert c.Decoder().feed(c.encode(p)) == [p]
    # every delimited frame is accounted for: a packet, a CRC error or a bad frame (empty frames are padding)
    frames = [f for f in data.split(b"\x00")[:-1] if f]
    assert d.stats.packets == len(got) and d.stats.packets + d.stats.bad_crc + d.stats.bad_frames <= len(frames)
    assert len(d._buf) <= d.max_frame


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=80), min_size=1, max_size=8), st.integers(0, 2**16 - 1), st.randoms())
def test_fuzz_intact_packets_in_garbage_are_recovered(garbage, seq, rnd):
    packets = [c.UwbRange(rnd.randrange(6), (seq + i) & 0xFFFF, rnd.randrange(2**32), rnd.randrange(6),
                          rnd.randrange(65536)) for i in range(len(garbage))]
    stream = b"".join(g + b"\x00" + c.encode(p) for g, p in zip(garbage, packets))
    got = c.Decoder().feed(stream)
    for p in packets:
        assert any(q == p for q in got)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 11), st.integers(0, 60), st.integers(0, 255))
def test_fuzz_mutated_packets_are_rejected_or_valid(which, pos, val):
    orig = sample_packets()[which]
    frame = bytearray(c.encode(orig))
    i = pos % (len(frame) - 1)
    changed = frame[i] != (val or 1)
    frame[i] = val or 1
    d = c.Decoder()
    got = d.feed(bytes(frame) + c.encode(sample_packets()[2]))
    assert got[-1] == c.Decoder().feed(c.encode(sample_packets()[2]))[0]  # the next packet always survives
    # A changed byte is never taken for a packet: the frame is rejected and counted (CRC or framing), or,
    # unchanged, decodes to the original. (Without the CRC check, payload changes decode as other packets.)
    if changed:
        assert len(got) == 1 and d.stats.bad_crc + d.stats.bad_frames == 1, (got, d.stats)
    else:
        assert got[0] == c.Decoder().feed(c.encode(orig))[0]


def test_capture_is_crash_safe(tmp_path):
    from udp_edge.recording import CaptureWriter, capture_sessions, read_capture_file

    f = tmp_path / "cap.udpcap"
    frames = [c.encode(p) for p in sample_packets()]
    with CaptureWriter(f, origin_ns=5_000) as w:
        for i, b in enumerate(frames):
            w.write(b, t_ns=i * 1000)
    full = f.read_bytes()
    recs, complete = read_capture_file(f)
    assert complete and recs[0] == (5_000, b"")  # the session marker: origin, no data
    assert [d for _, d in recs[1:]] == frames and [t for t, _ in recs[1:]] == [5_000 + i * 1000 for i in range(len(frames))]
    (sess,) = capture_sessions(recs)
    assert sess.origin_ns == 5_000 and [t for t, _ in sess.records] == [i * 1000 * 1e-9 for i in range(len(frames))]
    assert c.read_capture(full) == b"".join(frames)
    for cut in range(len(c.CAPTURE_MAGIC), len(full)):
        part = tmp_path / "part"
        part.write_bytes(full[:cut])
        recs, complete = read_capture_file(part)
        data = [d for _, d in recs[1:]]
        assert data == frames[: len(data)]
        assert complete == (cut in _record_ends(frames))
    (tmp_path / "bad").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a udp-edge capture"):
        read_capture_file(tmp_path / "bad")


def _record_ends(frames):
    off = len(c.CAPTURE_MAGIC) + 16  # the session marker: a record without data
    ends = {len(c.CAPTURE_MAGIC), off}
    for b in frames:
        off += 12 + len(b) + 4
        ends.add(off)
    return ends


def test_both_codecs_reject_the_same_frames(proto_check):
    """One BATCH limit (16) in the spec, both codecs and the vectors; both reject every frame of v1_rejected."""
    from firmware_protocol.vectors import REJECTED, rejected_frames

    lines = [ln for ln in REJECTED.read_text().splitlines() if not ln.startswith("#")]
    assert [ln.split(" | ")[0] for ln in lines] == [f.hex() for f, _ in rejected_frames()]
    for ln in lines:
        d = c.Decoder()
        assert d.feed(bytes.fromhex(ln.split(" | ")[0])) == [] and d.stats.bad_crc + d.stats.bad_frames == 1, ln
    out = subprocess.run([str(proto_check), "decode", str(REJECTED)], capture_output=True, text=True, check=True,
                         timeout=60)
    assert out.stdout.splitlines() == ["ERROR decoded 0 packets"] * len(lines)
    sixteen = [p for p in sample_packets() if isinstance(p, c.Batch) and len(p.samples) == c.MAX_BATCH]
    got = c.Decoder().feed(c.encode(sixteen[0]))[0].samples
    assert sixteen and [x.t_us for x in got] == [x.t_us for x in sixteen[0].samples] and len(got) == 16
    with pytest.raises(ValueError, match="1..16 samples, got 17"):
        c.encode(c.Batch(1, 0, 0, [c.Imu(1, 0, 0, (1.0, 0, 0, 0), (0, 0, 0))] * 17))


def _corrupt_stream(seed: int, n: int = 3000) -> bytes:
    """Framed sample packets as a wire gives them on a bad day: bit flips, cut frames, lost delimiters (two
    frames run together), runs of junk up to 700 bytes (longer than any frame)."""
    import random

    rnd, pk, out = random.Random(seed), sample_packets(), bytearray()
    for _ in range(n):
        f = bytearray(c.encode(rnd.choice(pk)))
        k = rnd.random()
        if k < 0.15:
            f[rnd.randrange(len(f))] ^= rnd.randrange(1, 256)
        elif k < 0.25:
            f = f[: rnd.randrange(len(f))]
        elif k < 0.30:
            f = bytearray(rnd.randrange(256) for _ in range(rnd.randrange(1, 700)))
        elif k < 0.33:
            f = f[:-1]
        out += f
    return bytes(out)


@pytest.fixture(scope="module")
def proto_check_sanitized(tmp_path_factory, proto_check):
    """proto_check under AddressSanitizer and UBSan where the compiler has them (gcc and clang on Linux do),
    else the plain build: either way a decoder that reads or writes out of bounds fails the test."""
    cc = shutil.which("cc") or shutil.which("gcc")
    exe = tmp_path_factory.mktemp("c_san") / "proto_check"
    r = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-g", "-fsanitize=address,undefined",
                        "-fno-sanitize-recover=all", "-o", str(exe), str(C_DIR / "proto_check.c"), str(C_DIR / "udpe_proto.c")],
                       capture_output=True, text=True, timeout=120)
    return exe if r.returncode == 0 else proto_check


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_c_and_python_decoders_agree_on_a_corrupt_stream(proto_check_sanitized, tmp_path, seed):
    """The same corrupt byte stream through both decoders (the C one under sanitizers): the same packets, field
    for field, and the same counts of CRC errors and bad frames; the Python one whatever the chunking. An
    oversize frame that arrived with its delimiter in one read was parsed by the Python decoder (a CRC error)
    where the C decoder, as the spec says, discards it as a bad frame."""
    import random

    data = _corrupt_stream(seed)
    (tmp_path / "wire.bin").write_bytes(data)
    out = subprocess.run([str(proto_check_sanitized), "stream", str(tmp_path / "wire.bin")], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stderr == "", out.stderr[-2000:]
    rnd = random.Random(seed)
    for chunking in ("whole", "random"):
        d = c.Decoder()
        if chunking == "whole":
            got = d.feed(data)
        else:
            got, i = [], 0
            while i < len(data):
                k = rnd.randrange(1, 900)
                got += d.feed(data[i : i + k])
                i += k
        py = [canonical(c.encode(p)) for p in got] + [f"COUNTS {d.stats.packets} {d.stats.bad_crc} {d.stats.bad_frames}"]
        assert out.stdout.splitlines() == py, chunking
    assert d.stats.packets > 1000 and d.stats.bad_crc > 100 and d.stats.bad_frames > 100
