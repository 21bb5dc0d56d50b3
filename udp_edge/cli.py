"""The ``udp-edge`` command line."""
from __future__ import annotations

import argparse
import os
import platform
import sys

import numpy as np
from pathlib import Path

from . import __version__
from .jsonio import dumps_json


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _cmd_info(args) -> int:
    import numpy as np

    from .model import DEFAULT_MODEL_DIR, read_manifest, verify

    info = {"udp_edge": __version__, "python": platform.python_version(), "numpy": np.__version__}
    try:
        import onnxruntime as ort

        info["onnxruntime"] = ort.__version__
    except ImportError:
        info["onnxruntime"] = None
    model_dir = Path(args.model) if args.model else DEFAULT_MODEL_DIR
    man = read_manifest(model_dir)
    sums = verify(model_dir, man)  # raises on a mismatch
    cfg = man["model"]
    tr = man.get("training", {})
    info["model"] = {"dir": str(model_dir), "config": cfg["name"], "latent": cfg["latent"], "layers": cfg["layers"],
                     "segment": cfg["segment"], "history": cfg["history"], "diffusion_steps": cfg["diffusion_steps"],
                     "trained_steps": tr.get("step"), "sha256_ok": {g: h[:12] for g, h in sums.items()},
                     "precisions": sorted({e.get("lstm_weights", "fp32") for e in man.get("samplers", [])} | {"fp32"})}
    if args.json:
        print(dumps_json(info, indent=2))
    else:
        for k, v in info.items():
            if isinstance(v, dict):
                print(k)
                for kk, vv in v.items():
                    print(f"  {kk:16s} {vv}")
            else:
                print(f"{k:16s} {v if v is not None else '(none)'}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    s = run_demo(args.out, args.model, steps=args.steps, seed=args.seed, render=not args.no_render,
                 uwb_noise=args.uwb_noise)
    a = s["accuracy_vs_truth"]
    print(f"{s['frames']} frames in {s['wall_s']} s ({s['rate_frames_per_s']:.0f} frames/s); per-frame compute "
          f"p50 {s['latency_ms']['p50']:.2f} ms, p99 {s['latency_ms']['p99']:.2f} ms")
    print(f"vs simulated truth: JPE {a['JPE_cm']:.1f} cm, SIP {a['SIP_deg']:.1f} deg, UWB residual "
          f"{a['uwb_residual_cm']:.1f} cm; outputs in {args.out}: {', '.join(s['outputs'])}, summary.json")
    return 0


def _whole_number(text: str, lo: int, hi: int | None = None, what: str = "a whole number") -> int:
    """An integer option's value in ``lo..hi`` (no upper bound where ``hi`` is None), or argparse's error."""
    try:
        n = int(text)
    except ValueError:
        n = lo - 1
    if n < lo or (hi is not None and n > hi):
        bounds = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise argparse.ArgumentTypeError(f"expected {what} {bounds}, got {text!r}")
    return n


def _refine_arg(text: str) -> int:
    """``--refine N``: 0..MAX_REFINE_ITERS iterations."""
    from .map_guidance import MAX_REFINE_ITERS

    return _whole_number(text, 0, MAX_REFINE_ITERS, "a whole number of iterations")


def _temporal_arg(text: str):
    """``--refine-temporal DEG | off`` -> degrees (0 for off)."""
    if text == "off":
        return 0.0
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (np.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected degrees >= 0 or 'off', got {text!r}")
    return v


def _positive_deg_arg(text: str) -> float:
    """Degrees > 0."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected degrees > 0, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    """A whole number >= 1."""
    return _whole_number(text, 1)


def _degrees_or_off_arg(text: str):
    """``--refine-max-step`` / ``--recover``: ``DEG | off`` -> degrees > 0 or ``'off'``."""
    if text == "off":
        return text
    return _positive_deg_arg(text)


def _add_refine_arg(s) -> None:
    """``--refine N``, ``--refine-temporal DEG``, ``--refine-prior DEG``, ``--refine-max-step DEG`` and
    ``--sampler-guidance`` for the subcommands that build a Poser (evaluate, stream)."""
    s.add_argument("--refine", dest="refine_iters", type=_refine_arg, default=None, metavar="N",
                   help="Gauss-Newton iterations refining each output pose toward its frame's distances and "
                   "orientations (0: off; default: the model's with orientation-aware guidance, else 0)")
    s.add_argument("--refine-temporal", dest="refine_temporal_deg", type=_temporal_arg, default=None, metavar="DEG",
                   help="keep each refinement within DEG degrees per joint of the stream's previous one, so it "
                   "follows the measurements over time instead of each frame's noise ('off' or 0: frame by "
                   "frame; default: the model's)")
    s.add_argument("--refine-prior", dest="refine_prior_deg", type=_positive_deg_arg, default=None, metavar="DEG",
                   help="the refinement's prior std per joint around the sampled pose, degrees (default: the model's)")
    s.add_argument("--refine-max-step", dest="refine_max_step_deg", type=_degrees_or_off_arg, default=None, metavar="DEG",
                   help="the refinement's trust region: the most any joint's correction may change per iteration, "
                   "degrees ('off': no limit; default: the model's)")
    s.add_argument("--recover", dest="recover_deg", type=_degrees_or_off_arg, default=None, metavar="DEG",
                   help="a refined pose with a segment more than DEG degrees from its tag (a limb in the wrong "
                   "place) is refined again from the last pose and from one rebuilt from the tags, and the "
                   "better kept ('off': never; default: the model's)")
    s.add_argument("--sampler-guidance", choices=("map", "distance"), default=None,
                   help="with orientation-aware guidance, what the sampler's guided steps pull toward: 'map' "
                   "(distances and orientations) or 'distance' (distances only, cheaper; orientations through the "
                   "refinement alone); default: the model's")


def _ori_noise_arg(text: str):
    """``--ori-noise DEG | D1,...,D6 | off`` -> degrees (a float, or a list of 6 in tag order) or ``'off'``."""
    if text == "off":
        return "off"
    from .stream import parse_floats

    v = parse_floats(text) or [float("nan")]
    if len(v) not in (1, 6) or not all(np.isfinite(x) and x > 0 for x in v):
        raise argparse.ArgumentTypeError(f"expected degrees > 0 (one, or six in tag order lw,rw,lk,rk,head,root) "
                                         f"or 'off', got {text!r}")
    return v[0] if len(v) == 1 else v


def _xyz_arg(text: str) -> str:
    """``X,Y,Z`` (three finite numbers), kept as given: ``--hmd-offset``'s metres."""
    from .stream import parse_floats

    v = parse_floats(text)
    if v is None or len(v) != 3 or not all(np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres (three numbers), got {text!r}")
    return text


def _headset_noise(spec):
    """``--headset CM,DEG`` -> (position std m, rotation std rad), or None."""
    if spec is None:
        return None
    from .stream import parse_floats

    v = parse_floats(spec)
    if v is None or len(v) != 2:
        raise CliError(f"--headset {spec!r}: expected CM,DEG (noise of the headset's position and rotation)")
    cm, deg = v
    if not (cm >= 0 and deg >= 0 and np.isfinite(cm) and np.isfinite(deg)):
        raise CliError(f"--headset {spec!r}: expected noise >= 0")
    return cm / 100.0, np.deg2rad(deg)


def _synthetic_headset(m, noise, seed: int):
    """A VR headset on ``m``: its head joint positions ``(T, 3)`` and head rotations ``(T, 3, 3)`` plus noise."""
    from .rotations import axis_angle_to_matrix

    g, j = m.fk()
    rng = np.random.default_rng((seed, 7))
    pos = j[:, 15] + rng.normal(0.0, noise[0], j[:, 15].shape)
    rot = g[:, 15] @ axis_angle_to_matrix(rng.normal(0.0, noise[1] / np.sqrt(3), (len(g), 3)))
    return pos, rot


def _cmd_evaluate(args) -> int:
    from tqdm import tqdm

    from .anchoring import HeadsetAnchor
    from .metrics import combine, pose_metrics, segment_orientation_deg, uwb_residual_cm
    from .poser import Poser
    from .synthesis import synthesize

    if args.batch < 1:
        raise CliError(f"--batch: expected a positive number of clips, got {args.batch}")
    if args.workers is None:
        args.workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if args.workers < 1:
        raise CliError(f"--workers: expected a positive number of threads, got {args.workers}")
    noise = None if args.uwb_noise == "clean" else args.uwb_noise
    hs = _headset_noise(args.headset)
    poser = Poser.load(args.model, steps=args.steps, guidance=0.0 if args.no_guidance else args.guidance,
                       seed=args.seed, sampler="ddpm" if args.steps == 50 and args.ddpm else "ddim",
                       uwb_noise=args.uwb_noise if args.guidance_noise is None else args.guidance_noise,
                       prior_std=args.prior_std, smoothing=args.smoothing, precision=args.precision,
                       ori_noise=args.ori_noise, refine_iters=args.refine_iters,
                       refine_temporal_deg=args.refine_temporal_deg, refine_prior_deg=args.refine_prior_deg,
                       sampler_guidance=args.sampler_guidance, refine_max_step_deg=args.refine_max_step_deg,
                       recover_deg=args.recover_deg)
    clips = {}
    # clips are named by their file name, or by the path as given where two share one (salsa/04, indian/04)
    base = [Path(x).name for x in args.motion]
    names = {x: b if base.count(b) == 1 else x for x, b in zip(args.motion, base)}
    bar = tqdm(total=len(args.motion), desc="clips", disable=True if len(args.motion) < 2 else None)  # terminals only
    for g in range(0, len(args.motion), args.batch):
        # Clips of a group run through the Poser together (Poser.estimate_batch): the same poses as one
        # at a time, several times faster.
        group = [(path, _load_motion(args, path)) for path in args.motion[g : g + args.batch]]
        sens = [synthesize(m, noise=noise, seed=args.seed) for _, m in group]
        hmds = [_synthetic_headset(m, hs, args.seed) for _, m in group] if hs is not None else [None] * len(group)
        ins = []
        for s, h in zip(sens, hmds):
            ori = s.ori
            if h is not None:  # the headset's orientation is the head tag's
                ori = ori.copy()
                ori[:, 4] = h[1]
            ins.append((s.acc, ori, s.dist, s.mask))
        outs = poser.estimate_batch(ins, workers=args.workers)
        for (path, m), s, out, h in zip(group, sens, outs, hmds):
            if h is not None:
                out = HeadsetAnchor(fps=m.fps).shift_sequence(out, h[0])
            r = pose_metrics(out.local_rot, out.translation, m.local_rot, m.root_pos)
            r["uwb_residual_cm"] = uwb_residual_cm(out.sensors, s.dist, s.mask)
            r["segment_ori_err_deg"] = segment_orientation_deg(out.local_rot, s.ori)
            r["ms_per_frame"] = float(np.mean(out.compute_ms))
            r["recovered_frac"] = float(np.mean(out.quality.recovered))  # frames recovered from the wrong basin
            clips[names[path]] = r
        bar.update(len(group))
    bar.close()
    overall = combine(clips)
    cols = ["SIP_deg", "GAE_deg", "JPE_cm", "jitter_km_s3", "TE2_m", "TE5_m", "uwb_residual_cm", "segment_ori_err_deg", "frames"]
    w = [max(14, len(c)) for c in cols]
    print(f"{'clip':28s} " + " ".join(f"{c:>{n}s}" for c, n in zip(cols, w)))
    for name, r in list(clips.items()) + [("OVERALL", overall)]:
        print(f"{name[:28]:28s} " + " ".join(f"{r[c]:{n}.3f}" if c != "frames" else f"{r[c]:{n}d}" for c, n in zip(cols, w)))
    if args.json:
        Path(args.json).write_text(dumps_json({"overall": overall, "clips": clips, "settings": {
            "steps": args.steps, "guidance": poser.guidance, "uwb_noise": args.uwb_noise,
            "guidance_noise": str(poser.uwb_noise), "prior_std": poser.prior_std, "smoothing": args.smoothing,
            "seed": args.seed, "precision": poser.model.precision, "headset": args.headset,
            "ori_noise": None if poser.ori_noise is None else np.degrees(poser.ori_noise).round(6).tolist(),
            "refine_iters": poser.refine_iters,
            "refine_temporal_deg": None if poser.refine_sigma_t is None else round(float(np.degrees(poser.refine_sigma_t)), 6),
            "refine_prior_deg": round(float(np.degrees(poser.refine_prior)), 6),
            "sampler_guidance": poser.sampler_guidance,
            "refine_max_step_deg": None if poser.refine_max_step is None else round(float(np.degrees(poser.refine_max_step)), 6),
            "recover_deg": None if poser.recover is None else round(float(np.degrees(poser.recover)), 6),
            "files": {n: x for x, n in names.items()},
            "model": str(poser.model.model_dir)}}, indent=1) + "\n")
    return 0


def _cmd_bench(args) -> int:
    import runpy
    import sys as _sys

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_poser.py"
    if not script.is_file():
        raise CliError("udp-edge bench runs benchmarks/bench_poser.py from a source checkout")
    argv = ([str(script)] + (["--model", args.model] if args.model else []) + ["--frames", str(args.frames)]
            + (["--run", args.run] if args.run else []) + (["--targets-only"] if args.targets_only else [])
            + (["--paced-only"] if args.paced_only else []) + (["--json", args.json] if args.json else [])
            + ["--reference-chunks", str(args.reference_chunks)])
    saved, _sys.argv = _sys.argv, argv
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        _sys.argv = saved
    return 0


def _cmd_render(args) -> int:
    from .render import render_motion

    out = Path(args.out)
    if out.suffix.lower() not in (".gif", ".png"):  # before loading and rendering anything
        raise CliError(f"--out {out}: expected a .gif or .png file name")
    if not out.parent.is_dir():
        raise CliError(f"--out {out}: folder {out.parent} does not exist")
    m = _load_motion(args, args.motion, source_fps=args.source_fps)
    if args.seconds:
        m = m.slice(0, int(args.seconds * m.fps))
    out = render_motion(m, args.out, max_frames=args.max_frames)
    print(f"wrote {out} ({len(m)} frames at {m.fps:g} fps)")
    return 0


def _cmd_simulate(args) -> int:
    import os
    import socket
    import time

    from .recording import capture_mode, check_new_output, file_key, write_simulated_capture
    from .simulator import SimConfig, simulate_bytes

    to = args.to
    if not (to == "pty" or to.startswith("udp://") or to.startswith("file:")):
        raise CliError(f"--to {to!r}: expected pty, udp://HOST:PORT or file:PATH")
    if to.startswith("file:"):
        if file_key(to[5:]) == file_key(args.motion):
            raise CliError(f"--to file:{to[5:]} is the motion being simulated: the capture would destroy it; give it its own file")
        check_new_output(to[5:], "--to file:", overwrite=args.overwrite, append=args.append)
    elif args.overwrite or args.append:
        raise CliError(f"{'--overwrite' if args.overwrite else '--append'} applies to --to file:PATH, not {to!r}: "
                       f"leave it out")
    if not (args.start_delay >= 0 and np.isfinite(args.start_delay)):
        raise CliError(f"--start-delay: expected seconds >= 0, got {args.start_delay}")
    cfg = SimConfig(rate_imu=args.rate_imu, rate_uwb=args.rate_uwb, loss=args.loss, jitter_ms=args.jitter_ms,
                    seconds=args.seconds, seed=args.seed, tag_frame=args.tag_frame)
    motion = _load_motion(args, args.motion)
    events = simulate_bytes(motion, cfg)
    if not events:
        raise CliError(f"{args.motion}: the simulation produced no packets (motion too short?)")
    if to.startswith("file:"):
        write_simulated_capture(to[5:], events, mode=capture_mode(args.overwrite, args.append))
        print(f"wrote {len(events)} packets ({events[-1][0]:.1f} s) to {to[5:]}")
        return 0
    dropped = [0]
    if to == "pty":
        master, slave = os.openpty()
        os.set_blocking(master, False)
        print(f"pty: {os.ttyname(slave)}", flush=True)

        def write(b):
            # Like a UART with nobody reading: bytes that do not fit are lost, the sender never blocks.
            try:
                os.write(master, b)
            except (BlockingIOError, OSError):
                dropped[0] += len(b)
    else:
        from .ingest import resolve_host
        from .stream import parse_hostport

        host, port = parse_hostport(to[6:], "--to udp://")
        addr = (resolve_host(host, port, "--to udp://"), port)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        write = lambda b: sock.sendto(b, addr)  # noqa: E731
    time.sleep(args.start_delay)
    t0 = time.monotonic()
    for t, b in events:
        wait = t - (time.monotonic() - t0)
        if wait > 0:
            time.sleep(wait)
        write(b)
    print(f"sent {len(events)} packets in {time.monotonic() - t0:.1f} s"
          + (f" ({dropped[0]} bytes dropped: nobody was reading)" if dropped[0] else ""), flush=True)
    return 0


class _InputAction(argparse.Action):
    """``--port`` / ``--udp`` / ``--replay``, each repeatable: the inputs in the order given."""

    def __call__(self, parser, ns, value, option_string=None):
        inputs = list(getattr(ns, "inputs", None) or [])
        inputs.append((self.dest, value))
        ns.inputs = inputs
        setattr(ns, self.dest, value)


PER_INPUT = ("jsonl", "npz", "bvh", "vmc", "vrchat", "record", "calibration", "hmd_vmc")  # once per input, in order
# Options that only shape another one's work: given without it they would do nothing, so they are refused
# (given -> what they need, one of). Left out, StreamConfig's defaults hold.
NEEDS = {"overwrite": ("record",), "append": ("record",), "bvh_units": ("bvh",), "bvh_names": ("bvh",),
         "npz_checkpoint_s": ("npz",), "hmd_offset": ("hmd_vmc",), "reset_pose": ("web", "control")}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def stream_configs(ns) -> list:
    """``udp-edge stream``'s options -> one :class:`~udp_edge.stream.StreamConfig` per input (several
    ``--port`` / ``--udp`` / ``--replay``: one suit each, its outputs paired with it by order)."""
    from .stream import StreamConfig

    inputs = getattr(ns, "inputs", None) or []
    n = max(len(inputs), 1)
    for k, needs in NEEDS.items():
        if getattr(ns, k, None) not in (None, False) and not any(getattr(ns, x, None) for x in needs):
            raise CliError(f"{_flag(k)} applies to {' or '.join(map(_flag, needs))}, "
                           f"{'which is not' if len(needs) == 1 else 'neither is'} given: add it, or leave {_flag(k)} out")
    for k in PER_INPUT:
        given = getattr(ns, k) or []
        if given and len(given) != n:
            raise CliError(f"{_flag(k)}: given {len(given)} time(s) for {n} input(s): give it once per "
                           f"input, in the inputs' order, or not at all")
    out = []
    for i in range(n):
        d = {k: v for k, v in vars(ns).items() if not (k in NEEDS and v is None)}  # left out: the config's default
        d["port"] = d["udp"] = d["replay"] = None
        if inputs:
            d[inputs[i][0]] = inputs[i][1]
        for k in PER_INPUT:
            given = getattr(ns, k) or []
            d[k] = given[i] if given else None
        out.append(StreamConfig.from_namespace(argparse.Namespace(**d)))
    return out


def _cmd_stream(args) -> int:
    from .stream import run_streams

    return run_streams(stream_configs(args))


def _cmd_calibrate(args) -> int:
    from .stream import CalibrateConfig, run_calibrate

    return run_calibrate(CalibrateConfig.from_namespace(args))


class _Fmt(argparse.RawDescriptionHelpFormatter):
    """An option's help ends in its default where it has one and does not already say it; the examples
    epilog keeps its lines."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "default" in h or not action.option_strings or action.default in (None, False, argparse.SUPPRESS):
            return h
        return h + " (default: %(default)s)"


_EXAMPLES = {'info': 'udp-edge info\n  udp-edge info --json --model my_model',
    'demo': 'udp-edge demo --out demo_out\n  udp-edge demo --out d --uwb-noise clean --no-render',
    'evaluate': 'udp-edge evaluate ../shared/data/mocap/atelier_cmu_daz/08/08_01.bvh.xz\n  udp-edge evaluate clips/*.bvh.xz --uwb-noise uip --json eval.json',
    'stream': 'udp-edge stream --port /dev/ttyUSB0 --vmc 127.0.0.1:39539\n  udp-edge stream --port /dev/ttyUSB0 --vmc 127.0.0.1:39539 --port /dev/ttyUSB1 --vmc 127.0.0.1:39540   # two suits\n  udp-edge stream --port /dev/ttyUSB0 --web --control --calibration calib.json   # live page, resets\n  udp-edge stream --udp 127.0.0.1:9450 --record take.udpcap --jsonl poses.jsonl --exit-on-idle 5\n  udp-edge stream --replay take.udpcap --bvh take.bvh --npz take.npz',
    'calibrate': 'udp-edge calibrate --port /dev/ttyUSB0 --pose tpose --seconds 3 --out calib.json',
    'bench': 'udp-edge bench --frames 300\n  udp-edge bench --targets-only --json bench.json',
    'render': 'udp-edge render ../shared/data/mocap/atelier_cmu_daz/08/08_01.bvh.xz --out walk.gif --seconds 3',
    'simulate': 'udp-edge simulate motion.npz --to udp://127.0.0.1:9450\n  udp-edge simulate motion.npz --to file:sim.udpcap --loss 0.02\n  udp-edge simulate motion.npz --to pty --start-delay 2'}


def _epilog(name: str) -> str:
    return "examples:\n  " + _EXAMPLES[name]


def _motion_args(s) -> None:
    """Options of every command that reads motion files."""
    s.add_argument("--joint-map", default=None, metavar="FILE.json",
                   help='BVH rigs not recognised: JSON {"pelvis": "Root", "left_hip": "LThigh", ...} (SMPL joint '
                   "name or index -> the file's joint; null where it has none)")
    s.add_argument("--unit-m", type=float, default=None, metavar="M",
                   help="metres per BVH unit (0.01: centimetres); default: known per rig, else told from the legs")
    s.add_argument("--index-csv", default=None, metavar="FILE",
                   help="frame rates from an index.csv (columns path, fps), e.g. ../shared/data/mocap/index.csv, "
                   "for files whose headers state the wrong rate")


def _read_joint_map(path) -> dict:
    import json

    try:
        jm = json.loads(Path(path).read_text())
    except OSError as e:
        raise CliError(f"--joint-map {path}: {e.strerror or e}") from None
    except ValueError as e:
        raise CliError(f"--joint-map {path}: not JSON ({e})") from None
    if not isinstance(jm, dict) or not all(v is None or isinstance(v, str) for v in jm.values()):
        raise CliError(f"--joint-map {path}: expected an object {{smpl_joint: bvh_joint_name or null}}")
    return jm


def _load_motion(args, path, source_fps=None):
    from .motion import index_fps, load_motion

    jm = _read_joint_map(args.joint_map) if args.joint_map else None
    if source_fps is None and args.index_csv:
        source_fps = index_fps(path, args.index_csv)
        if source_fps is None:  # said, not silently taken: some of those headers state the wrong rate
            print(f"udp-edge {args.command}: {path}: not listed in {args.index_csv}; its own header's frame rate is used",
                  file=sys.stderr)
    return load_motion(path, source_fps=source_fps, joint_map=jm, unit_m=args.unit_m)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="udp-edge", description="Full-body pose from six IMU + UWB tags (Ultra Diffusion Poser).")
    p.add_argument("--version", action="version", version=f"udp-edge {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    s = sub.add_parser("info", formatter_class=_Fmt, epilog=_epilog("info"), help="versions, model manifest and sha256 check")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.add_argument("--model", default=None, help="model directory (default: the packaged model)")
    s.set_defaults(func=_cmd_info)
    s = sub.add_parser("demo", formatter_class=_Fmt, epilog=_epilog("demo"), help="simulated tags -> protocol -> ingest -> Poser -> npz, BVH, GIF, summary.json")
    s.add_argument("--out", default="demo_out", help='output folder')
    s.add_argument("--model", default=None, help='model directory (default: the packaged model, udp_edge/models/default)')
    s.add_argument("--steps", type=int, default=5, help="diffusion steps (DDIM; 50 with --ddpm for the authors' sampler)")
    s.add_argument("--seed", type=int, default=0, help='seed of the sampler noise (and of the synthesized noise for evaluate/simulate)')
    s.add_argument("--uwb-noise", default="0.25", help="UWB error the guidance expects (default 0.25: held samples)")
    s.add_argument("--no-render", action="store_true", help='skip preview.gif')
    s.set_defaults(func=_cmd_demo)
    s = sub.add_parser("evaluate", formatter_class=_Fmt, epilog=_epilog("evaluate"), help="paper metrics on motion files with synthesized sensors")
    s.add_argument("motion", nargs="+", help='motion files (.bvh[.xz], .npz AMASS or udp-edge, DeepMimic/exp-map .txt[.xz])')
    s.add_argument("--model", default=None, help='model directory (default: the packaged model, udp_edge/models/default)')
    s.add_argument("--steps", type=int, default=5, help="diffusion steps (DDIM; 50 with --ddpm for the authors' sampler)")
    s.add_argument("--ddpm", action="store_true", help="with --steps 50: ancestral DDPM instead of DDIM")
    s.add_argument("--guidance", type=float, default=None, help="guidance strength: the fraction of the Gauss-Newton step for DDIM (default: the model's)")
    s.add_argument("--no-guidance", action="store_true", help='no UWB guidance (the denoiser alone)')
    s.add_argument("--uwb-noise", default="clean",
                   help="synthesized sensor error: clean | uip (UIP-DB UWB table) | realistic (the training preset: UIP table, "
                        "IMU noise and bias, NLOS outliers, 20 Hz hold, dropouts) | FLOAT (scale of the UIP table)")
    s.add_argument("--guidance-noise", default=None,
                   help="UWB error the guidance expects (clean | uip | FLOAT); default: the --uwb-noise synthesized")
    s.add_argument("--prior-std", type=float, default=None, help="guidance prior std (default: the model's)")
    s.add_argument("--smoothing", choices=["gaussian", "causal"], default=None, help='output smoothing: gaussian (paper, 8 frames of delay) or causal (EMA, no delay); default none')
    s.add_argument("--seed", type=int, default=0, help='seed of the sampler noise (and of the synthesized noise for evaluate/simulate)')
    s.add_argument("--json", default=None, help='write the results as JSON here')
    s.add_argument("--batch", type=int, default=32, help="clips estimated together (memory vs speed)")
    s.add_argument("--workers", type=int, default=None, help="threads over the clips of a batch (default: CPUs available)")
    s.add_argument("--precision", choices=("int8", "fp32"), default="int8",
                   help="LSTM graphs: 8-bit per-frame (as streamed; default) or float32 sequence (faster offline)")
    s.add_argument("--ori-noise", type=_ori_noise_arg, default=None, metavar="DEG|D1,..,D6|off",
                   help="orientation-aware guidance: the tags' orientations are trusted to DEG degrees (or one per tag, "
                   "lw,rw,lk,rk,head,root; 'off': distances only; default: the model's); the model's fused 'map' "
                   "sampler where it has one, else the per-step loop")
    _add_refine_arg(s)
    s.add_argument("--headset", nargs="?", const="0.5,1", default=None, metavar="CM,DEG",
                   help="anchor to a synthetic VR headset: the true head joint position and head rotation plus "
                   "Gaussian noise of CM (position) and DEG (rotation); default 0.5,1 when given without a value")
    _motion_args(s)
    s.set_defaults(func=_cmd_evaluate)
    s = sub.add_parser("stream", formatter_class=_Fmt, epilog=_epilog("stream"), help="live tags (serial, UDP or a capture) -> poses -> VMC / JSONL / npz / BVH")
    s.add_argument("--port", action=_InputAction, help="serial device of the tag hub, e.g. /dev/ttyUSB0")
    s.add_argument("--baud", type=int, default=921600, help='serial baud rate of the tag hub')
    s.add_argument("--udp", action=_InputAction, help="listen for tag packets on HOST:PORT (default host 127.0.0.1)")
    s.add_argument("--replay", action=_InputAction, help="a capture file (udp-edge stream --record / simulate --to file:)")
    s.add_argument("--replay-speed", default=None, metavar="FACTOR|max",
                   help="replay at FACTOR x the recorded timing, or max (as fast as possible); default: 1 (real "
                   "time) with --vmc / --vrchat, max otherwise")
    s.add_argument("--vmc", action="append", help="send VMC/OSC to HOST:PORT as a VMC Performer (VSeeFace, EVMC4U, VNyan listen on 127.0.0.1:39539)")
    s.add_argument("--vrchat", nargs="?", const="127.0.0.1:9000", default=None, metavar="HOST:PORT", action="append",
                   help="send VRChat OSC trackers (hip, chest, feet, knees, elbows, head) to HOST:PORT (given alone: 127.0.0.1:9000)")
    s.add_argument("--jsonl", action="append", help="JSON lines per frame to PATH, or - for stdout")
    s.add_argument("--npz", action="append", help="SMPL npz (AMASS keys); complete on exit, checkpointed while streaming")
    s.add_argument("--npz-checkpoint-s", type=float, default=None, metavar="SECONDS",
                   help="rewrite the npz every SECONDS (or 5%% of the session once longer; default 10), so a killed "
                   "process leaves the poses up to the last checkpoint")
    s.add_argument("--bvh", action="append", help="BVH, streamed (its frame count patched every second)")
    s.add_argument("--bvh-units", choices=("m", "cm"), default=None, help="BVH lengths in metres or centimetres (default: m)")
    s.add_argument("--bvh-names", choices=("smpl", "mixamo"), default=None,
                   help="BVH joint names: SMPL (pelvis, left_hip, ...) or Mixamo (mixamorig:Hips, ...) (default: smpl)")
    s.add_argument("--record", action="append", help="raw capture of the incoming bytes (refuses an existing file unless "
                   "--overwrite or --append)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--overwrite", action="store_true", help="--record: replace an existing capture")
    g.add_argument("--append", action="store_true", help="--record: add this session to an existing capture")
    s.add_argument("--exit-on-idle", type=float, default=None, metavar="SECONDS",
                   help="end the stream when no packet arrived for SECONDS (default: wait; poses pause after 0.75 s)")
    s.add_argument("--model", default=None, help='model directory (default: the packaged model, udp_edge/models/default)')
    s.add_argument("--steps", type=int, default=5, help="diffusion steps (DDIM; 50 with --ddpm for the authors' sampler)")
    s.add_argument("--guidance", type=float, default=None, help="guidance strength: the fraction of the Gauss-Newton step for DDIM (default: the model's)")
    s.add_argument("--uwb-noise", default=None, help="UWB error the guidance expects: clean | uip | FLOAT "
                   "(scale of the UIP table); default: the model's (uip)")
    s.add_argument("--smoothing", choices=["gaussian", "causal"], default=None, help='output smoothing: gaussian (paper, 8 frames of delay) or causal (EMA, no delay); default none')
    s.add_argument("--ori-noise", type=_ori_noise_arg, default=None, metavar="DEG|D1,..,D6|off",
                   help="orientation-aware guidance: trust the tags' orientations to DEG degrees (or one per tag, "
                   "lw,rw,lk,rk,head,root; 'off': distances only; default: the model's)")
    _add_refine_arg(s)
    s.add_argument("--calibration", default=None, action="append", help='calibration JSON (udp-edge calibrate: mounting, heading, UWB '
                   'biases, body scale), applied to every frame; each reset writes it back (a missing file: start '
                   'uncalibrated, the first reset creates it)')
    s.add_argument("--reset-pose", choices=["tpose", "npose"], default=None,
                   help="the pose held for a mounting or full reset from --web or --control (default: tpose)")
    s.add_argument("--control", nargs="?", const="127.0.0.1:9451", default=None, metavar="HOST:PORT",
                   help="OSC control port for resets: /udp_edge/reset/heading, /udp_edge/reset/mounting, "
                   "/udp_edge/reset/full; with several suits an int argument 1..N picks one, none: every suit "
                   "(default 127.0.0.1:9451 when given without a value)")
    s.add_argument("--hmd-vmc", action="append", nargs="?", const="127.0.0.1:39541", default=None, metavar="HOST:PORT",
                   help="VR headset anchoring: listen for the headset's pose as VMC /VMC/Ext/Hmd/Pos (Unity frame) on "
                   "HOST:PORT (default 127.0.0.1:39541 when given without a value; once per suit with several, "
                   "each headset on its own port)")
    s.add_argument("--hmd-offset", type=_xyz_arg, default=None, metavar="X,Y,Z",
                   help="--hmd-vmc: from the headset's origin to the head joint, metres in the head frame (default 0,0,0)")
    s.add_argument("--web", nargs="?", const="127.0.0.1:8765", default=None, metavar="HOST:PORT",
                   help="serve the live view (skeleton, tags' figures, reset buttons; /status.json) on HOST:PORT "
                   "(default 127.0.0.1:8765 when given without a value); needs the web extra")
    s.add_argument("--tag-frame", choices=("sdk", "enu", "ned"), default="sdk",
                   help="world frame of the tags' orientations and accelerations: sdk (y up, the protocol's), or "
                   "enu / ned (z up / down) from a hub that passes its IMU fusion's output on unconverted")
    s.add_argument("--seconds", type=float, default=None, help='stop after S seconds of frames')
    s.add_argument("--frames", type=int, default=None, help='stop after N frames')
    s.add_argument("--quiet", action="store_true", help="no live status line")
    s.set_defaults(func=_cmd_stream)
    s = sub.add_parser("calibrate", formatter_class=_Fmt, epilog=_epilog("calibrate"), help="tag mounting, heading, UWB bias and body scale from a still T- or N-pose")
    s.add_argument("--port", help='serial device of the tag hub, e.g. /dev/ttyUSB0')
    s.add_argument("--baud", type=int, default=921600, help='serial baud rate of the tag hub')
    s.add_argument("--udp", help='listen for tag packets on HOST:PORT (default host 127.0.0.1)')
    s.add_argument("--replay", help='a capture file (stream --record / simulate --to file:)')
    s.add_argument("--pose", choices=["tpose", "npose"], default="tpose", help='the still pose held: T-pose or N-pose (arms down 75 deg)')
    s.add_argument("--seconds", type=float, default=3.0, help='seconds of still pose to calibrate from')
    s.add_argument("--out", required=True, help='calibration JSON to write (e.g. calib.json)')
    s.add_argument("--tag-frame", choices=("sdk", "enu", "ned"), default="sdk",
                   help="world frame of the tags' orientations and accelerations: sdk (y up, the protocol's), or "
                   "enu / ned (z up / down) from a hub that passes its IMU fusion's output on unconverted")
    s.set_defaults(func=_cmd_calibrate)
    s = sub.add_parser("bench", formatter_class=_Fmt, epilog=_epilog("bench"), help="streaming/offline speed on this machine (benchmarks/bench_poser.py)")
    s.add_argument("--model", default=None, help='model directory (default: the packaged model, udp_edge/models/default)')
    s.add_argument("--frames", type=int, default=300, help='frames per streaming measurement')
    s.add_argument("--run", default=None, help="the model's training run (torch weights): adds the reference-style baseline")
    s.add_argument("--reference-chunks", type=_positive_int, default=2, metavar="N",
                   help="170-frame chunks the reference-style baseline is timed over (each ~10 s on 2 cores)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--targets-only", action="store_true", help="only the DDIM-5 guided rows the targets are stated on")
    g.add_argument("--paced-only", action="store_true", help="only the rows pushed at a live 60 Hz pace")
    s.add_argument("--json", default=None, help="write the results here")
    s.set_defaults(func=_cmd_bench)
    s = sub.add_parser("render", formatter_class=_Fmt, epilog=_epilog("render"), help="render a motion file (skeleton + sensors) to GIF or PNG")
    s.add_argument("motion", help="motion file (.bvh[.xz], .npz, DeepMimic/exp-map .txt[.xz])")
    s.add_argument("--out", required=True, help="output .gif or .png")
    s.add_argument("--seconds", type=float, default=None, help="only the first S seconds")
    s.add_argument("--max-frames", type=int, default=120, help="GIF frames at most (subsampled)")
    s.add_argument("--source-fps", type=float, default=None, help="override the file's frame rate")
    _motion_args(s)
    s.set_defaults(func=_cmd_render)
    s = sub.add_parser("simulate", formatter_class=_Fmt, epilog=_epilog("simulate"), help="simulated tags: a motion file -> protocol bytes (pty, UDP or capture file)")
    s.add_argument("motion", help='motion file the simulated tags are worn through')
    s.add_argument("--to", required=True, help="pty | udp://127.0.0.1:PORT | file:PATH")
    s.add_argument("--seconds", type=float, default=None, help='only the first S seconds of the motion')
    s.add_argument("--rate-imu", type=float, default=100.0, help='IMU packets per second per tag')
    s.add_argument("--rate-uwb", type=float, default=20.0, help='UWB ranges per second per pair')
    s.add_argument("--loss", type=float, default=0.0, help="packet loss probability")
    s.add_argument("--jitter-ms", type=float, default=3.0, help='transport jitter (ms, half-normal)')
    s.add_argument("--seed", type=int, default=0, help='seed of the sampler noise (and of the synthesized noise for evaluate/simulate)')
    s.add_argument("--start-delay", type=float, default=0.0, help="wait before sending (s), to let a reader connect")
    s.add_argument("--tag-frame", choices=("sdk", "enu", "ned"), default="sdk",
                   help="world frame the simulated tags report in (enu / ned: as an IMU fusion chip's raw output)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--overwrite", action="store_true", help="file: replace an existing capture")
    g.add_argument("--append", action="store_true", help="file: add a session to an existing capture")
    _motion_args(s)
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
    except KeyboardInterrupt:
        print(f"udp-edge {args.command}: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, OSError, RuntimeError) as e:
        print(f"udp-edge {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
