"""Lossless, append-only capture files (raw protocol bytes with arrival times) and frame npz files.

Format (firmware_protocol.codec): magic ``UDPCAP1\\n``, then records ``t_ns u64 | len u32 | bytes |
crc32 u32``. Each record is written and flushed whole, so a capture cut off at any byte replays up to the
last complete record; memory stays bounded (nothing is buffered beyond one record).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from firmware_protocol.codec import CAPTURE_MAGIC, capture_record, iter_capture


class CaptureWriter:
    def __init__(self, path, fsync_every: int = 256):
        self.path = Path(path)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._f = open(self.path, "ab", buffering=0)
        if new:
            self._f.write(CAPTURE_MAGIC)
        self.records = 0
        self.bytes = 0
        self.fsync_every = fsync_every

    def write(self, data: bytes, t_ns: int | None = None) -> None:
        self._f.write(capture_record(time.time_ns() if t_ns is None else t_ns, data))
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


def read_capture_file(path) -> tuple[list[tuple[int, bytes]], bool]:
    """``([(t_ns, bytes)], complete)``; ``complete`` is False when the file ends in a torn record."""
    data = Path(path).read_bytes()
    try:
        it = iter_capture(data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    out = []
    while True:
        try:
            out.append(next(it))
        except StopIteration as stop:
            return out, bool(stop.value)


def save_frames(path, frames) -> None:
    """Assembled frames -> npz (``acc, ori, dist, mask, age, tag_age, tag_valid, t``)."""
    keys = ("acc", "ori", "dist", "mask", "age", "tag_age", "tag_valid", "t")
    np.savez(path, **{k: np.stack([np.asarray(getattr(f, k)) for f in frames]) for k in keys})
