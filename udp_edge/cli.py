"""The ``udp-edge`` command line."""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

from . import __version__


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _cmd_info(args) -> int:
    import numpy as np

    info = {"udp_edge": __version__, "python": platform.python_version(), "numpy": np.__version__}
    try:
        import onnxruntime as ort

        info["onnxruntime"] = ort.__version__
    except ImportError:
        info["onnxruntime"] = None
    models = Path(__file__).parent / "models"
    info["packaged_models"] = sorted(p.name for p in models.iterdir() if (p / "manifest.json").is_file()) if models.is_dir() else []
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for k, v in info.items():
            print(f"{k:16s} {v if v not in (None, []) else '(none)'}")
    return 0


def _cmd_render(args) -> int:
    from .motion import load_motion
    from .render import render_motion

    m = load_motion(args.motion, source_fps=args.source_fps)
    if args.seconds:
        m = m.slice(0, int(args.seconds * m.fps))
    out = render_motion(m, args.out, max_frames=args.max_frames)
    print(f"wrote {out} ({len(m)} frames at {m.fps:g} fps)")
    return 0


def _cmd_simulate(args) -> int:
    import os
    import socket
    import time

    from .motion import load_motion
    from .recording import CaptureWriter
    from .simulator import SimConfig, simulate_bytes

    motion = load_motion(args.motion)
    cfg = SimConfig(rate_imu=args.rate_imu, rate_uwb=args.rate_uwb, loss=args.loss, jitter_ms=args.jitter_ms,
                    seconds=args.seconds, seed=args.seed)
    events = simulate_bytes(motion, cfg)
    to = args.to
    if to.startswith("file:"):
        with CaptureWriter(to[5:]) as w:
            for t, b in events:
                w.write(b, int(t * 1e9))
        print(f"wrote {len(events)} packets ({events[-1][0]:.1f} s) to {to[5:]}")
        return 0
    if to == "pty":
        master, slave = os.openpty()
        print(f"pty: {os.ttyname(slave)}", flush=True)
        write = lambda b: os.write(master, b)  # noqa: E731
    elif to.startswith("udp://"):
        host, _, port = to[6:].rpartition(":")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        write = lambda b: sock.sendto(b, (host or "127.0.0.1", int(port)))  # noqa: E731
    else:
        raise CliError(f"--to {to!r}: expected pty, udp://HOST:PORT or file:PATH")
    time.sleep(args.start_delay)
    t0 = time.monotonic()
    for t, b in events:
        wait = t - (time.monotonic() - t0)
        if wait > 0:
            time.sleep(wait)
        write(b)
    print(f"sent {len(events)} packets in {time.monotonic() - t0:.1f} s", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="udp-edge", description="Full-body pose from six IMU + UWB tags (Ultra Diffusion Poser).")
    p.add_argument("--version", action="version", version=f"udp-edge {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    s = sub.add_parser("info", help="versions and packaged models")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=_cmd_info)
    s = sub.add_parser("render", help="render a motion file (skeleton + sensors) to GIF or PNG")
    s.add_argument("motion", help="motion file (.bvh[.xz], .npz, DeepMimic/exp-map .txt[.xz])")
    s.add_argument("--out", required=True, help="output .gif or .png")
    s.add_argument("--seconds", type=float, default=None, help="only the first S seconds")
    s.add_argument("--max-frames", type=int, default=120, help="GIF frames at most (subsampled)")
    s.add_argument("--source-fps", type=float, default=None, help="override the file's frame rate")
    s.set_defaults(func=_cmd_render)
    s = sub.add_parser("simulate", help="simulated tags: a motion file -> protocol bytes (pty, UDP or capture file)")
    s.add_argument("motion")
    s.add_argument("--to", required=True, help="pty | udp://127.0.0.1:PORT | file:PATH")
    s.add_argument("--seconds", type=float, default=None)
    s.add_argument("--rate-imu", type=float, default=100.0)
    s.add_argument("--rate-uwb", type=float, default=20.0)
    s.add_argument("--loss", type=float, default=0.0, help="packet loss probability")
    s.add_argument("--jitter-ms", type=float, default=3.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--start-delay", type=float, default=0.0, help="wait before sending (s), to let a reader connect")
    s.set_defaults(func=_cmd_simulate)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (CliError, ValueError, FileNotFoundError, PermissionError, RuntimeError) as e:
        print(f"udp-edge {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
