"""Byte sources (serial, UDP or capture replay) -> decoder -> frame assembler -> frames.

Errors a user can hit (missing port, permission denied, busy or invalid UDP address, unreadable
capture) raise :class:`IngestError` with a one-line message. A serial port that disappears is counted in
``disconnects`` and reopened until it returns.

Every source has ``read() -> [(bytes, sender)]`` (what arrived now; empty after a short wait) and
``close()``, and is a context manager. Arrival times are the ingest's own monotonic clock since it
started, in ns: the kernel's receive time of each UDP datagram (``SO_TIMESTAMPNS``), the time of the read
for a serial port; a ``--record`` capture stores exactly those, so its replay gives the same frames.

Live problems are counted in :class:`IngestStats` and announced once each in :attr:`Ingest.events`
(one line per event, for the status output): the input going silent (the frame grid pauses after
``idle_s``) and coming back, single tags going silent, datagrams of another sender on the UDP port, two
devices reporting the same tag id, kernel receive-queue drops.
"""
from __future__ import annotations

import errno
import os
import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_protocol import codec as pc
from firmware_protocol.codec import Decoder

from .assembler import FrameAssembler
from .placement import SENSOR_NAMES
from .recording import CaptureReader, CaptureWriter

SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: drops counted per socket, sent as ancillary data
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux: past rmem_max, needs CAP_NET_ADMIN
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: each datagram's kernel receive time (CLOCK_REALTIME)


class IngestError(RuntimeError):
    pass


class Source:
    """What every tag source offers :class:`Ingest` (and closes with ``with``, as pyserial's ports do).

    A live source's ``read()`` returns ``[(bytes, sender)]`` read now (``sender`` None for a serial port);
    a recorded one (``recorded = True``) has ``read_records()`` -> ``[(arrival_s, bytes)]`` with the times
    they arrived at when recorded, and ``done`` once it is exhausted. ``kernel_drops`` counts what the
    operating system dropped before the source could read it (``refresh_drops()`` re-reads it now);
    ``rcvbuf`` is its receive buffer in bytes (0: none to speak of).
    """

    recorded = False
    disconnects = 0
    kernel_drops = 0
    rcvbuf = 0

    @property
    def done(self) -> bool:
        return False

    def read_stamped(self) -> list[tuple[bytes, object, int | None]]:
        """``read()`` with each chunk's arrival as ``time.monotonic_ns()`` where the source knows it (UDP: the
        kernel's receive time), else None (the time of the read stands for it)."""
        return [(data, sender, None) for data, sender in self.read()]

    def refresh_drops(self) -> int:
        return self.kernel_drops

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:  # pragma: no cover - every source overrides it
        pass


class SerialSource(Source):
    """A tag hub on a serial port (pyserial): reads what arrived; when the device disappears (unplugged) it
    keeps trying to reopen it every ``reopen_s`` and counts :attr:`disconnects`."""

    def __init__(self, port: str, baud: int = 921600, timeout: float = 0.05, reopen_s: float = 0.2):
        import serial

        if not isinstance(baud, int) or baud <= 0:
            raise IngestError(f"--baud: expected a positive baud rate, got {baud}")
        self._serial_mod = serial
        self.port, self.baud, self.timeout, self.reopen_s = port, baud, timeout, reopen_s
        self.disconnects = 0
        self._s = None
        self._open(first=True)

    def _open(self, first=False):
        serial = self._serial_mod
        try:
            self._s = serial.Serial(self.port, self.baud, timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            if not first:
                self._s = None
                return
            err = getattr(e, "errno", None)
            if err == errno.ENOENT or "No such file" in str(e) or "could not open port" in str(e) and "No such" in str(e):
                raise IngestError(f"serial port {self.port}: no such device (is the hub plugged in?)") from e
            if err == errno.EACCES or "Permission denied" in str(e):
                raise IngestError(f"serial port {self.port}: permission denied (add yourself to the 'dialout' group)") from e
            raise IngestError(f"serial port {self.port}: cannot open ({e})") from e

    def read(self) -> list[tuple[bytes, None]]:
        if self._s is None:
            time.sleep(self.reopen_s)
            self._open()
            return []
        try:
            data = self._s.read(4096)
        except (self._serial_mod.SerialException, OSError):
            self.disconnects += 1
            try:
                self._s.close()
            except Exception:  # noqa: BLE001 - the port is gone either way
                pass
            self._s = None
            return []
        return [(data, None)] if data else []

    def close(self):
        if self._s is not None:
            self._s.close()


def check_port(port, what: str) -> int:
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise IngestError(f"{what}: port {port}: expected 0..65535")
    return port


def resolve_host(host: str, port: int, what: str) -> str:
    """The IPv4 address of ``host`` (one line on failure, not socket.gaierror)."""
    try:
        return socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except (socket.gaierror, UnicodeError) as e:
        raise IngestError(f"{what}: cannot resolve host {host!r} ({getattr(e, 'strerror', None) or e})") from e


def wait_for_udp_listener(port: int, host: str = "127.0.0.1", timeout: float = 60.0, alive=lambda: True) -> bool:
    """Until something has bound UDP ``host:port`` (a probe bind fails), e.g. a ``udp-edge stream --udp``
    started as a subprocess; False on timeout or when ``alive()`` turns False."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and alive():
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind((host, port))
        except OSError:
            return True
        finally:
            probe.close()
        time.sleep(0.05)
    return False


class UdpSource(Source):
    """UDP listener. Each read drains what the kernel holds (up to ``drain`` datagrams), so bursts do not
    pile up behind the Poser; the receive buffer is enlarged to ``rcvbuf`` bytes and datagrams the kernel
    still had to drop are counted in :attr:`kernel_drops` (``SO_RXQ_OVFL``)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 9450, timeout: float = 0.05, rcvbuf: int = 4 << 20,
                 drain: int = 512):
        check_port(port, "--udp")
        addr = resolve_host(host, port, "--udp")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((addr, port))
        except OSError as e:
            self.sock.close()
            if e.errno == errno.EADDRINUSE:
                raise IngestError(f"UDP {host}:{port}: port busy (another udp-edge or app is listening)") from e
            raise IngestError(f"UDP {host}:{port}: cannot bind ({e.strerror})") from e
        for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, opt, rcvbuf)
                break
            except OSError:
                continue
        self.rcvbuf = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            self.counts_drops = True
        except OSError:
            self.counts_drops = False
        # Arrival times from the kernel: a reader held up (a slow Poser frame, a busy CPU) reads a backlog
        # late, and stamping it with the read time would bend every tag's clock fit and the frame grid.
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self.kernel_stamps = True
        except OSError:
            self.kernel_stamps = False
        self.sock.setblocking(False)
        self._poll = select.poll()
        self._poll.register(self.sock, select.POLLIN)
        self.timeout_ms, self.drain = int(timeout * 1000), drain
        self._cmsg = socket.CMSG_SPACE(4) + socket.CMSG_SPACE(16)
        self._inode = str(os.fstat(self.sock.fileno()).st_ino)
        self._cmsg_drops = 0
        self._proc_drops, self._proc_read = 0, -1.0
        self.datagrams = 0
        self.disconnects = 0

    @property
    def kernel_drops(self) -> int:
        """Datagrams the kernel dropped for this socket. SO_RXQ_OVFL reports the count only on datagrams
        queued after a drop, so the socket's own counter in /proc/net/udp (Linux) is read too, at most
        every 0.5 s."""
        now = time.monotonic()
        if now - self._proc_read >= 0.5:
            self._proc_read = now
            self._proc_drops = max(self._proc_drops, _proc_udp_drops(self._inode))
        return max(self._cmsg_drops, self._proc_drops)

    def refresh_drops(self) -> int:
        self._proc_read = -1.0
        return self.kernel_drops

    @property
    def address(self):
        return self.sock.getsockname()

    def read(self) -> list[tuple[bytes, tuple]]:
        return [(data, sender) for data, sender, _ in self.read_stamped()]

    def read_stamped(self) -> list[tuple[bytes, tuple, int | None]]:
        out = []
        if not self._poll.poll(self.timeout_ms):
            return out
        while len(out) < self.drain:
            try:
                data, anc, _, sender = self.sock.recvmsg(65536, self._cmsg)
            except (BlockingIOError, InterruptedError):
                break
            stamp = None
            for level, kind, value in anc:
                if level != socket.SOL_SOCKET:
                    continue
                if kind == SO_RXQ_OVFL and len(value) >= 4:
                    self._cmsg_drops = struct.unpack("I", value[:4])[0]
                elif kind == SO_TIMESTAMPNS and len(value) >= 16:
                    sec, nsec = struct.unpack("qq", value[:16])
                    stamp = sec * 1_000_000_000 + nsec
            out.append((data, sender, stamp))
        self.datagrams += len(out)
        if out and any(st is not None for _, _, st in out):
            # CLOCK_REALTIME stamps -> the monotonic clock, through both clocks read now; never later than
            # now, nor (a wall-clock step) more than 2 s before this read
            mono, real = time.monotonic_ns(), time.time_ns()
            out = [(d, snd, None if st is None else min(mono, max(mono - 2_000_000_000, mono - (real - st))))
                   for d, snd, st in out]
        return out

    def close(self):
        self.sock.close()


def _proc_udp_drops(inode: str) -> int:
    """The ``drops`` column of /proc/net/udp for the socket with this inode (0 where there is no procfs)."""
    try:
        with open("/proc/net/udp") as f:
            for line in f:
                p = line.split()
                if len(p) > 12 and p[9] == inode:
                    return int(p[12])
    except (OSError, ValueError):
        pass
    return 0


class ReplaySource(Source):
    """Replay a capture: as fast as possible (``speed=None``) or at ``speed`` × recorded timing.

    Every session of the file is replayed in order; arrival times are rebased to each session's origin
    (recording.capture_sessions) and sessions follow each other with a gap of ``session_gap_s``, so the
    frame grid pauses between them and the Poser re-primes.
    """

    recorded = True

    def __init__(self, path, speed: float | None = None, session_gap_s: float = 2.0):
        path = Path(path)
        if speed is not None and not (speed > 0 and speed < float("inf")):
            raise IngestError(f"--replay-speed: expected a positive factor (1 = recorded timing), got {speed}")
        if not path.exists():
            raise IngestError(f"{path}: no such capture file")
        try:
            self.reader = CaptureReader(path)  # read lazily: a long recording is not held in memory
        except ValueError as e:
            raise IngestError(str(e)) from e
        self.sessions, self.complete = self.reader.sessions, self.reader.complete
        if not self.sessions:
            self.reader.close()
            raise IngestError(f"{path}: capture holds no records (only its header)" if self.complete else
                              f"{path}: capture is truncated before its first record")
        self.n_records = sum(x.records for x in self.sessions)
        self._offset = np.cumsum([0.0] + [x.duration_s + session_gap_s for x in self.sessions[:-1]])
        self.path, self.speed = path, speed
        self._it = iter(self.reader)
        self._next = next(self._it, None)
        self._pace = None
        self.disconnects = 0

    @property
    def done(self) -> bool:
        return self._next is None

    def read_records(self) -> list[tuple[float, bytes]]:
        """The next records that share one arrival time (a live read that returned several datagrams)."""
        if self._next is None:
            return []
        k, _, t, data = self._next
        out = [(t + self._offset[k], data)]
        self._next = next(self._it, None)
        while self._next is not None and self._next[0] == k and self._next[2] == t:
            out.append((t + self._offset[k], self._next[3]))
            self._next = next(self._it, None)
        if self.speed:
            if self._pace is None or self._pace[2] != k:  # pace each session from its own start
                self._pace = (time.monotonic(), t, k)
            wait = (t - self._pace[1]) / self.speed - (time.monotonic() - self._pace[0])
            if wait > 0:
                time.sleep(wait)
        return out

    def close(self):
        self.reader.close()


@dataclass
class IngestStats:
    """What the ingest dropped or saw go wrong (the decoder and assembler count the rest)."""

    kernel_drops: int = 0  # datagrams the kernel dropped (receive queue full)
    foreign_datagrams: dict = field(default_factory=dict)  # "host:port" -> datagrams not from this stream's sender
    uid_conflicts: int = 0  # HELLOs with a tag id another device (uid) already has
    sender: str | None = None

    @property
    def foreign_total(self) -> int:
        return sum(self.foreign_datagrams.values())


def _tags(mask) -> str:
    return " ".join(SENSOR_NAMES[k] for k in range(len(mask)) if mask[k])


class Ingest:
    """Source -> Decoder -> FrameAssembler, optionally recording the raw bytes.

    One stream is one suit: over UDP it follows the first sender (address:port) whose datagram holds a
    valid packet and drops other senders' datagrams whole (counted per sender, announced once); if that
    sender is silent for ``takeover_s`` the next valid sender takes over (a hub that rebooted).
    """

    def __init__(self, source, assembler: FrameAssembler | None = None, record: str | Path | None = None,
                 record_mode: str = "new", silent_tag_s: float = 1.0, takeover_s: float = 2.0):
        self.source = source
        self.decoder = Decoder()
        self.assembler = assembler or FrameAssembler(t0=0.0)
        self.replay = bool(source.recorded)
        try:
            self.recorder = CaptureWriter(record, mode=record_mode) if record else None
        except OSError as e:
            raise IngestError(f"--record {record}: cannot write the capture ({e.strerror or e})") from None
        self.record_error: OSError | None = None  # a capture that failed mid-session (a full disk): the stream goes on
        self._mono0 = time.monotonic_ns()
        self.stats = IngestStats()
        self.events: deque[str] = deque(maxlen=64)  # one line each, for the caller to show; bounded
        self.silent_tag_s, self.takeover_s = silent_tag_s, takeover_s
        self._silent = None
        self._sender, self._sender_seen = None, -float("inf")
        self._uids: dict[int, int] = {}
        self._versions_said: set[int] = set()
        self._was_paused = False

    def now(self) -> float:
        """Seconds on the ingest's clock (replay: the capture's time)."""
        if self.replay:
            return self.assembler.newest if self.assembler.newest > -float("inf") else 0.0
        return (time.monotonic_ns() - self._mono0) * 1e-9

    def idle_for(self) -> float:
        """Seconds since the last packet (since the start if none came yet)."""
        newest = self.assembler.newest
        return self.now() - (newest if newest > -float("inf") else 0.0)

    # -------------------------------------------------------------------------------- input

    def _accept(self, data: bytes, sender, arrival: float) -> bool:
        """One suit per stream: datagrams of the sender it follows, or of a new one if it has none."""
        if sender is None:
            return True
        if sender == self._sender:
            self._sender_seen = arrival
            return True
        if self._sender is not None and arrival - self._sender_seen <= self.takeover_s:
            name = f"{sender[0]}:{sender[1]}"
            n = self.stats.foreign_datagrams.get(name, 0)
            if n == 0:
                self.events.append(f"ignoring datagrams from {name}: this stream follows {self.stats.sender} "
                                   f"(one suit per stream: run another udp-edge stream on another port)")
            if n or len(self.stats.foreign_datagrams) < 64:  # bounded, even when a scan sweeps many ports
                self.stats.foreign_datagrams[name] = n + 1
            return False
        probe = Decoder()
        if not probe.feed(data):  # only a valid packet claims the stream (not a port scan's junk)
            self._say_versions(probe.stats.other_versions, sender)  # ... but a hub of another version is said
            return False
        if self._sender is not None:
            self.events.append(f"sender {self.stats.sender} silent for {arrival - self._sender_seen:.1f} s: "
                               f"following {sender[0]}:{sender[1]}")
        self._sender, self._sender_seen = sender, arrival
        self.stats.sender = f"{sender[0]}:{sender[1]}"
        return True

    def _consume(self, data: bytes, arrival_ns: int, sender=None) -> None:
        arrival = arrival_ns * 1e-9
        if not data or not self._accept(data, sender, arrival):
            return
        if self.recorder:
            self._record(data, arrival_ns)
        for p in self.decoder.feed(data):
            if isinstance(p, pc.Hello):
                self._check_uid(p)
            self.assembler.feed(p, arrival)
        self._say_versions(self.decoder.stats.other_versions, sender)
        if sender is not None:
            self.decoder.end_datagram()

    def _record(self, data: bytes, arrival_ns: int) -> None:
        """One record into the capture; a failed write ends the capture (said once), not the stream: the live
        poses go on, and the capture holds every record before the failure (each is whole: the writer
        appends records, and a reader stops at a cut one)."""
        try:
            self.recorder.write(data, arrival_ns)
        except OSError as e:
            self.record_error = e
            n = self.recorder.records
            try:
                self.recorder.close()
            except OSError:
                pass  # the disk is still full: what reached the file is what the capture holds
            self.events.append(f"--record {self.recorder.path}: cannot write ({e.strerror or e}): the capture ends "
                               f"after {n} records, the stream goes on")
            self.recorder = None

    def _say_versions(self, versions: dict, sender) -> None:
        """Once per protocol version: intact packets of another version arrive (a hub with newer or older
        firmware). They decode to nothing, so without this line the stream only waits and counts bad frames."""
        for v in versions:
            if v not in self._versions_said:
                self._versions_said.add(v)
                where = f" from {sender[0]}:{sender[1]}" if sender else ""
                self.events.append(f"intact packets of protocol version {v} arrive{where}; this udp-edge reads version "
                                   f"{pc.VERSION}: they are dropped until the hub's firmware or udp-edge is updated")

    def _check_uid(self, p) -> None:
        old = self._uids.setdefault(p.tag, p.uid)
        if old != p.uid:
            self.stats.uid_conflicts += 1
            if self.stats.uid_conflicts == 1:
                self.events.append(f"tag id {p.tag}: HELLO from uid {old:#010x} and {p.uid:#010x}: two devices share "
                                   f"one tag id (their readings are mixed; give each suit its own ids or port)")
            self._uids[p.tag] = p.uid

    def poll(self) -> list:
        """Read what is available now and return the frames that became ready."""
        if self.replay:
            recs = self.source.read_records()
            if not recs:
                return self.assembler.flush()
            for t, data in recs:
                self._consume(data, int(round(t * 1e9)))
            out = self.assembler.frames()
            self._watch(recs[-1][0])
            return out
        chunks = self.source.read_stamped()
        now_ns = time.monotonic_ns() - self._mono0
        for data, sender, stamp in chunks:
            self._consume(data, now_ns if stamp is None else max(0, stamp - self._mono0), sender)  # queued before start: 0
        self.update_drops()
        out = self.assembler.frames() if chunks else self.assembler.pause_if_idle(now_ns * 1e-9)
        self._watch(now_ns * 1e-9)
        return out

    def update_drops(self, refresh: bool = False) -> int:
        """Take the source's kernel drop count into :attr:`stats` (announced once); ``refresh`` reads the
        kernel's counter now instead of at most every 0.5 s (the closing summary)."""
        drops = self.source.refresh_drops() if refresh else self.source.kernel_drops
        if drops > self.stats.kernel_drops:
            if self.stats.kernel_drops == 0:
                self.events.append("the kernel dropped datagrams (receive queue full): the process reads too slowly "
                                   "for this packet rate")
            self.stats.kernel_drops = drops
        return self.stats.kernel_drops

    def _watch(self, now: float) -> None:
        """One line when the input pauses and when it is back; one when single tags go silent or return."""
        asm = self.assembler
        if asm.paused and not self._was_paused:
            seen = asm.tag_arrival > -float("inf")
            self.events.append(f"no packets for {asm.idle_s:g} s (silent: {_tags(seen) or 'all tags'}): "
                               f"poses paused until packets return")
            self._pause_t = asm.newest
        elif self._was_paused and not asm.paused:
            self.events.append(f"packets are back after {now - self._pause_t:.1f} s: poses resume (re-primed)")
        self._was_paused = asm.paused
        if asm.paused:
            return
        silent = asm.silent_tags(now, self.silent_tag_s)
        if self._silent is not None:
            new, back = silent & ~self._silent, self._silent & ~silent
            if new.any():
                self.events.append(f"tag {_tags(new)} silent for {self.silent_tag_s:g} s: its readings are missing")
            if back.any():
                self.events.append(f"tag {_tags(back)} is back")
        self._silent = silent

    def frames(self):
        """Frames as they become ready; for a replay, ends after the last one (live sources never end)."""
        while not (self.replay and self.source.done):
            yield from self.poll()
        if self.replay:
            yield from self.assembler.flush()

    def close(self):
        try:
            self.source.close()
        finally:
            if self.recorder:
                self.recorder.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
