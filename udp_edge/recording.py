"""Lossless capture files (raw protocol bytes with arrival times) and frame npz files.

Format (firmware_protocol/PROTOCOL.md §7): magic ``UDPCAP1\\n``, then records ``t_ns u64 | len u32 |
bytes | crc32 u32``. A record of length 0 starts a *session*: its ``t_ns`` is the session's origin
(wall-clock ns when recording started; 0 for simulated captures), and each data record after it carries
``origin + arrival`` where arrival is the receiver's own monotonic time since that origin, in ns. So a
replay sees exactly the arrival times the live session saw (it rebases every session to its origin),
whatever the wall clock did meanwhile.

Each record is written and flushed whole, so a capture cut off at any byte (kill -9, power loss)
replays up to the last complete record; memory stays bounded (nothing is buffered beyond one record).
A file holds one session unless it was written with ``append=True``; a replay plays every session.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_protocol.codec import CAPTURE_MAGIC, capture_record, iter_capture

# Captures written before session markers existed: a jump back in time by more than this starts a new
# session (an appended file), and times above this are wall-clock (a live recording), rebased to the first.
_LEGACY_SESSION_BACKSTEP_NS = 1_000_000_000
_LEGACY_WALL_CLOCK_NS = 10**15  # ~11.6 days: no simulated capture is that long


class CaptureExistsError(FileExistsError):
    pass


def file_key(path):
    """What makes two paths one file: the (device, inode) of one that exists (through symbolic and hard links),
    else the resolved path (a relative and an absolute name of a file not yet written)."""
    p = Path(path)
    if p.exists():
        st = p.stat()
        return st.st_dev, st.st_ino
    return str(p.resolve())


def check_new_output(path, what: str, overwrite: bool = False, append: bool = False, stream_ok: bool = False) -> Path:
    """Refuse a directory, a missing parent or (without ``overwrite``/``append``) an existing file; one line.
    An existing path that is no regular file (a device, a pipe) is refused unless ``stream_ok`` (a JSONL stream
    may go to a FIFO): the npz is moved into place (as root that replaced ``/dev/full`` itself), the BVH and
    captures are patched and re-read in place."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path}: is a directory, expected a file path")
    if path.exists() and not path.is_file() and not stream_ok:
        raise ValueError(f"{what} {path}: not a regular file (a device, pipe or socket); this output is written as a "
                         "file (moved into place or patched in place), give a file path")
    if not path.parent.is_dir():
        raise ValueError(f"{what} {path}: folder {path.parent} does not exist")
    if path.exists() and not (overwrite or append):
        raise CaptureExistsError(f"{what} {path}: file exists (pass --overwrite to replace it"
                                 + (", --append to add a session)" if what in ("--record", "--to file:") else ")"))
    if not os.access(path.parent, os.W_OK):
        raise ValueError(f"{what} {path}: folder {path.parent} is not writable")
    return path


def capture_mode(overwrite: bool = False, append: bool = False) -> str:
    """:class:`CaptureWriter` mode from the ``--overwrite`` / ``--append`` flags (argparse makes them exclusive)."""
    return "append" if append else "overwrite" if overwrite else "new"


class CaptureWriter:
    """Append-only capture writer. ``t_ns`` given to :meth:`write` is the arrival time since the session's
    origin (ns); without it, the writer's own monotonic clock since :meth:`__init__` is used.

    ``mode``: ``"new"`` refuses an existing file, ``"overwrite"`` truncates it, ``"append"`` adds a session.
    ``origin_ns``: the session marker's wall-clock time (default now; 0 for simulated captures).
    """

    def __init__(self, path, fsync_every: int = 256, mode: str = "new", origin_ns: int | None = None):
        if mode not in ("new", "overwrite", "append"):
            raise ValueError(f"CaptureWriter mode {mode!r}: expected new, overwrite or append")
        self.path = Path(path)
        if self.path.is_dir():
            raise ValueError(f"{self.path}: is a directory, expected a capture file path")
        if mode == "append" and self.path.exists() and self.path.stat().st_size:
            with open(self.path, "rb") as f:
                if f.read(len(CAPTURE_MAGIC)) != CAPTURE_MAGIC:
                    raise ValueError(f"{self.path}: cannot append, not a udp-edge capture")
        try:
            self._f = open(self.path, {"new": "xb", "overwrite": "wb", "append": "ab"}[mode], buffering=0)
        except FileExistsError as e:
            raise CaptureExistsError(f"{self.path}: capture exists (overwrite or append it explicitly)") from e
        except OSError as e:
            raise ValueError(f"{self.path}: cannot write the capture ({e.strerror})") from e
        if self._f.tell() == 0:
            self._f.write(CAPTURE_MAGIC)
        self._mono0 = time.monotonic_ns()
        self.origin_ns = time.time_ns() if origin_ns is None else int(origin_ns)
        self._f.write(capture_record(self.origin_ns, b""))  # session marker
        self.records = 0
        self.bytes = 0
        self.fsync_every = fsync_every

    def write(self, data: bytes, t_ns: int | None = None) -> None:
        """One record; ``t_ns``: arrival since the session origin (ns)."""
        rel = time.monotonic_ns() - self._mono0 if t_ns is None else int(t_ns)
        self._f.write(capture_record(self.origin_ns + rel, data))
        self.records += 1
        self.bytes += len(data)
        if self.fsync_every and self.records % self.fsync_every == 0:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            os.fsync(self._f.fileno())
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_simulated_capture(path, events, mode: str = "new") -> None:
    """Simulator output ``[(arrival_s, bytes)]`` -> a capture whose session origin is the simulator's t = 0."""
    with CaptureWriter(path, mode=mode, origin_ns=0) as w:
        for t, b in events:
            w.write(b, int(round(t * 1e9)))


def _map_capture(path: Path):
    """``(file, mmap)`` of a capture file, or a one-line ValueError naming it."""
    import mmap

    try:
        f = open(path, "rb")
    except IsADirectoryError as e:
        raise ValueError(f"{path}: is a directory, expected a capture file") from e
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror})") from e
    if os.fstat(f.fileno()).st_size < len(CAPTURE_MAGIC):
        f.close()
        raise ValueError(f"{path}: not a udp-edge capture (expected magic {CAPTURE_MAGIC!r})")
    return f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)


class _Records:
    """Raw ``(t_ns, data)`` records of a capture buffer; ``complete`` (False: a torn tail) is set once an
    iteration has run to the end."""

    def __init__(self, buf):
        self.buf, self.complete = buf, False

    def __iter__(self):
        gen = iter_capture(self.buf)
        try:
            while True:
                yield next(gen)
        except StopIteration as stop:
            self.complete = bool(stop.value)


def read_capture_file(path) -> tuple[list[tuple[int, bytes]], bool]:
    """``([(t_ns, bytes)], complete)`` with the raw records (session markers included, as zero-length
    records); ``complete`` is False when the file ends in a torn record."""
    path = Path(path)
    f, mm = _map_capture(path)
    try:
        recs = _Records(mm)
        try:
            out = list(recs)
        except ValueError as e:  # raised on the first step: the file is not a capture
            raise ValueError(f"{path}: {e}") from e
        return out, recs.complete
    finally:
        mm.close()
        f.close()


@dataclass
class CaptureSession:
    origin_ns: int  # wall-clock ns at the session's start (0: simulated or unknown)
    records: list  # [(arrival_s since origin, bytes)]


def _sessions(records):
    """``(t_ns, data)`` records -> ``(session index, origin_ns, arrival s since origin, data)``.

    Marked sessions (a zero-length record first) rebase to the marker. Older files without markers start a
    new session where time steps back by more than 1 s; their origin is 0 for simulated times and the
    first record for wall-clock times. Sessions without data records get no index.
    """
    k, origin, last, marked, open_ = -1, 0, None, False, False
    for t_ns, data in records:
        if not data:
            origin, last, marked, open_ = t_ns, None, True, False
            continue
        if not marked and (last is None or t_ns < last - _LEGACY_SESSION_BACKSTEP_NS):
            origin, open_ = (t_ns if t_ns > _LEGACY_WALL_CLOCK_NS else 0), False
        if not open_:
            k, open_ = k + 1, True
        yield k, origin, (t_ns - origin) * 1e-9, data
        last = t_ns


def capture_sessions(records: list[tuple[int, bytes]]) -> list[CaptureSession]:
    """Raw records -> sessions with arrival times in s since each session's origin (:func:`_sessions`)."""
    out: list[CaptureSession] = []
    for k, origin, t, data in _sessions(records):
        if k == len(out):
            out.append(CaptureSession(origin, []))
        out[k].records.append((t, data))
    return out


@dataclass
class SessionInfo:
    origin_ns: int
    records: int
    duration_s: float  # arrival of its last record, s since its origin


class CaptureReader:
    """A capture file read lazily through ``mmap``: memory stays flat however long the recording. One pass
    over the records (headers and CRCs) finds the sessions up front; iterating yields
    ``(session index, arrival s since its origin, bytes)``."""

    def __init__(self, path):
        self.path = Path(path)
        self._file, self._mm = _map_capture(self.path)
        self._records = _Records(self._mm)
        self.sessions: list[SessionInfo] = []
        try:
            for k, origin, t, _ in _sessions(self._records):
                if k == len(self.sessions):
                    self.sessions.append(SessionInfo(origin, 0, 0.0))
                self.sessions[k].records += 1
                self.sessions[k].duration_s = t
        except ValueError as e:
            self.close()
            raise ValueError(f"{self.path}: {e}") from e
        self.complete = self._records.complete

    def __iter__(self):
        return _sessions(self._records)

    def close(self) -> None:
        if not self._mm.closed:
            self._mm.close()
        self._file.close()


def save_frames(path, frames) -> None:
    """Assembled frames -> npz (``acc, ori, dist, mask, age, tag_age, tag_valid, t``)."""
    keys = ("acc", "ori", "dist", "mask", "age", "tag_age", "tag_valid", "t")
    np.savez(path, **{k: np.stack([np.asarray(getattr(f, k)) for f in frames]) for k in keys})
