"""``udp-edge stream``: tags (serial, UDP or a capture) -> Poser -> any combination of outputs."""
from __future__ import annotations

import sys
import time

import numpy as np

from .assembler import FrameAssembler
from .ingest import Ingest, ReplaySource, SerialSource, UdpSource
from .outputs import BvhWriter, JsonlWriter, NpzWriter, VmcSender
from .poser import Poser, SensorFrame


def parse_hostport(s: str, what: str) -> tuple[str, int]:
    host, sep, port = s.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"{what} {s!r}: expected HOST:PORT")
    return host or "127.0.0.1", int(port)


class Status:
    """A one-line live status on stderr (frame rate, latency, per-tag loss and battery, stale pairs)."""

    def __init__(self, ing: Ingest, enabled: bool, every_s: float = 0.5):
        self.ing, self.enabled, self.every = ing, enabled and sys.stderr.isatty(), every_s
        self.t0 = self.last = time.monotonic()
        self.frames = 0
        self.ms: list[float] = []

    def update(self, pose) -> None:
        self.frames += 1
        self.ms.append(pose.compute_ms)
        now = time.monotonic()
        if self.enabled and now - self.last > self.every:
            self.last = now
            sys.stderr.write("\r" + self.line() + "   ")
            sys.stderr.flush()

    def line(self) -> str:
        st = self.ing.decoder.stats
        rate = self.frames / max(time.monotonic() - self.t0, 1e-9)
        ms = np.array(self.ms[-300:]) if self.ms else np.zeros(1)
        loss = " ".join(f"{t}:{100 * c.lost / max(c.received + c.lost, 1):.0f}%" for t, c in sorted(st.tags.items()))
        bat = " ".join(f"{k}:{v}%" for k, v in sorted(self.ing.assembler.stats.battery_pct.items()))
        return (f"{self.frames} frames {rate:5.1f} fps | compute p50 {np.percentile(ms, 50):.1f} ms p99 "
                f"{np.percentile(ms, 99):.1f} ms | loss {loss or '-'} | battery {bat or '-'} | stale pair-frames "
                f"{self.ing.assembler.stats.stale_pair_frames}")


def open_source(args):
    """The one input of ``stream`` / ``calibrate``: serial port, UDP listener or capture replay."""
    if sum(bool(x) for x in (args.port, args.udp, args.replay)) != 1:
        raise ValueError("give exactly one input: --port DEVICE, --udp HOST:PORT or --replay FILE")
    if args.port:
        return SerialSource(args.port, args.baud)
    if args.udp:
        return UdpSource(*parse_hostport(args.udp, "--udp"))
    return ReplaySource(args.replay, speed=getattr(args, "replay_speed", None))


def run_calibrate(args) -> int:
    from .calibration import calibrate

    source = open_source(args)
    ing = Ingest(source, FrameAssembler(t0=0.0 if args.replay else None))
    frames, need = [], int(args.seconds * 60)
    try:
        for f in ing.frames():
            frames.append(f)
            if len(frames) >= need:
                break
    finally:
        ing.close()
    frames = frames[:need]
    if len(frames) < need:
        raise ValueError(f"calibration needs {args.seconds:g} s of frames, the input gave {len(frames) / 60:.1f} s")
    st = lambda k: np.stack([getattr(f, k) for f in frames])  # noqa: E731
    cal = calibrate(st("acc"), st("ori"), st("dist"), st("mask"), pose=args.pose)
    cal.save(args.out)
    print(f"wrote {args.out}: body scale {cal.scale:.3f}, UWB tag biases (cm) "
          f"{' '.join(f'{100 * b:+.1f}' for b in cal.tag_bias_m)}, distance fit RMS {cal.residual_cm:.1f} cm")
    return 0


def run_stream(args) -> int:
    source = open_source(args)
    cal = None
    if args.calibration:
        from .calibration import Calibration

        cal = Calibration.load(args.calibration)
    poser = Poser.load(args.model, steps=args.steps, guidance=args.guidance, smoothing=args.smoothing,
                       scale=cal.scale if cal else 1.0, uwb_noise=getattr(args, "uwb_noise", None))
    outputs = []
    if args.jsonl:
        outputs.append(JsonlWriter(args.jsonl))
    if args.npz:
        outputs.append(NpzWriter(args.npz))
    if args.bvh:
        outputs.append(BvhWriter(args.bvh))
    if args.vmc:
        outputs.append(VmcSender(*parse_hostport(args.vmc, "--vmc")))
    ing = Ingest(source, FrameAssembler(t0=0.0 if args.replay else None), record=args.record)
    status = Status(ing, not args.quiet)
    max_frames = args.frames or (int(args.seconds * 60) if args.seconds else None)
    n = 0
    interrupted = False

    def emit(pose):
        for o in outputs:
            o.write(pose)
        status.update(pose)

    try:
        for f in ing.frames():
            acc, ori, dist = cal.apply(f.acc, f.ori, f.dist) if cal else (f.acc, f.ori, f.dist)
            pose = poser.push(SensorFrame(acc, ori, dist, f.mask, f.t))
            n += 1
            if pose is not None:
                emit(pose)
            if max_frames is not None and n >= max_frames:
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        for pose in poser.flush():
            emit(pose)
        for o in outputs:
            o.close()
        ing.close()
        if status.enabled:
            sys.stderr.write("\n")
    print(status.line(), file=sys.stderr)
    if isinstance(source, ReplaySource) and not source.complete:
        print(f"udp-edge stream: error: {source.path}: capture is truncated after {len(source.records)} records "
              f"(replayed up to the cut)", file=sys.stderr)
        return 2
    return 130 if interrupted else 0
