"""Byte sources (serial, UDP, capture replay) -> decoder -> frame assembler -> frames.

Errors a user can hit (missing port, permission denied, busy UDP port, truncated capture) raise
:class:`IngestError` with a one-line message. A serial port that disappears is counted in
``disconnects`` and reopened until it returns.
"""
from __future__ import annotations

import errno
import socket
import time
from pathlib import Path

from firmware_protocol.codec import Decoder

from .assembler import FrameAssembler
from .recording import CaptureWriter, read_capture_file


class IngestError(RuntimeError):
    pass


class SerialSource:
    def __init__(self, port: str, baud: int = 921600, timeout: float = 0.05, reopen_s: float = 0.2):
        import serial

        self._serial_mod = serial
        self.port, self.baud, self.timeout, self.reopen_s = port, baud, timeout, reopen_s
        self.disconnects = 0
        self._s = None
        self._open(first=True)

    def _open(self, first=False):
        serial = self._serial_mod
        try:
            self._s = serial.Serial(self.port, self.baud, timeout=self.timeout)
        except serial.SerialException as e:
            if not first:
                self._s = None
                return
            err = getattr(e, "errno", None)
            if err == errno.ENOENT or "No such file" in str(e) or "could not open port" in str(e) and "No such" in str(e):
                raise IngestError(f"serial port {self.port}: no such device (is the hub plugged in?)") from e
            if err == errno.EACCES or "Permission denied" in str(e):
                raise IngestError(f"serial port {self.port}: permission denied (add yourself to the 'dialout' group)") from e
            raise IngestError(f"serial port {self.port}: cannot open ({e})") from e

    def read(self) -> bytes:
        if self._s is None:
            time.sleep(self.reopen_s)
            self._open()
            return b""
        try:
            return self._s.read(4096)
        except (self._serial_mod.SerialException, OSError):
            self.disconnects += 1
            try:
                self._s.close()
            except Exception:  # noqa: BLE001 - the port is gone either way
                pass
            self._s = None
            return b""

    def close(self):
        if self._s is not None:
            self._s.close()


class UdpSource:
    def __init__(self, host: str = "127.0.0.1", port: int = 9450, timeout: float = 0.05):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            if e.errno == errno.EADDRINUSE:
                raise IngestError(f"UDP {host}:{port}: port busy (another udp-edge or app is listening)") from e
            raise IngestError(f"UDP {host}:{port}: cannot bind ({e.strerror})") from e
        self.sock.settimeout(timeout)
        self.disconnects = 0

    @property
    def address(self):
        return self.sock.getsockname()

    def read(self) -> bytes:
        try:
            return self.sock.recv(65536)
        except socket.timeout:
            return b""

    def close(self):
        self.sock.close()


class ReplaySource:
    """Replay a capture: as fast as possible (``speed=None``) or at ``speed`` × recorded timing."""

    def __init__(self, path, speed: float | None = None):
        path = Path(path)
        if not path.is_file():
            raise IngestError(f"{path}: no such capture file")
        try:
            self.records, self.complete = read_capture_file(path)
        except ValueError as e:
            raise IngestError(str(e)) from e
        self.path, self.speed = path, speed
        self._i = 0
        self._t0 = None
        self.disconnects = 0

    @property
    def done(self) -> bool:
        return self._i >= len(self.records)

    def read_record(self):
        if self.done:
            return None
        t_ns, data = self.records[self._i]
        self._i += 1
        if self.speed:
            if self._t0 is None:
                self._t0 = (time.monotonic(), t_ns)
            wait = (t_ns - self._t0[1]) * 1e-9 / self.speed - (time.monotonic() - self._t0[0])
            if wait > 0:
                time.sleep(wait)
        return t_ns * 1e-9, data


class Ingest:
    """Source -> Decoder -> FrameAssembler, optionally recording the raw bytes."""

    def __init__(self, source, assembler: FrameAssembler | None = None, record: str | Path | None = None):
        self.source = source
        self.decoder = Decoder()
        self.assembler = assembler or FrameAssembler()
        self.recorder = CaptureWriter(record) if record else None
        self._t0 = time.monotonic()

    def _consume(self, data: bytes, arrival: float) -> None:
        if self.recorder and data:
            self.recorder.write(data)
        for p in self.decoder.feed(data):
            self.assembler.feed(p, arrival)

    def poll(self) -> list:
        """Read what is available now and return the frames that became ready."""
        if isinstance(self.source, ReplaySource):
            rec = self.source.read_record()
            if rec is None:
                return self.assembler.flush()
            self._consume(rec[1], rec[0])
            return self.assembler.frames()
        data = self.source.read()
        now = time.monotonic() - self._t0
        if data:
            self._consume(data, now)
        return self.assembler.frames(now) if self.assembler.next_t is not None or data else []

    def frames(self):
        """Frames as they become ready; for a replay, ends after the last one (live sources never end)."""
        replay = isinstance(self.source, ReplaySource)
        while not (replay and self.source.done):
            yield from self.poll()
        if replay:
            yield from self.assembler.flush()

    def close(self):
        self.source.close() if hasattr(self.source, "close") else None
        if self.recorder:
            self.recorder.close()
