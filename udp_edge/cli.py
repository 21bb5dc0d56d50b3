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
