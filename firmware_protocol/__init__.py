"""The udp-edge tag wire protocol (spec, codec, C reference and test vectors).

Installed with the package: ``PROTOCOL.md``, the C99 reference (``c/udpe_proto.[ch]``, ``c/proto_check.c``)
and the shared test vectors, so firmware developers can build against the exact files the host uses::

    cc -std=c99 -I "$(python -c 'import firmware_protocol as p; print(p.c_sources())')" ...
"""
from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent


def c_sources() -> Path:
    """Folder of the C99 reference encoder/decoder (``udpe_proto.h``, ``udpe_proto.c``, ``proto_check.c``)."""
    return _HERE / "c"


def spec() -> Path:
    """``PROTOCOL.md``, the wire protocol and capture-file specification."""
    return _HERE / "PROTOCOL.md"


def vectors_dir() -> Path:
    """Folder of the test vectors (``v1.txt``: frames and their fields; ``v1_rejected.txt``: frames to reject)."""
    return _HERE / "vectors"
