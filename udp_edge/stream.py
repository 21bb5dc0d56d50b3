"""``udp-edge stream``: tags (serial, UDP or a capture) -> Poser -> any combination of outputs; several
inputs (suits) in one process share one loaded model (:func:`run_streams`).

Ends cleanly, with every output complete (outputs.py), on the end of a replay, ``--frames`` /
``--seconds``, ``--exit-on-idle``, Ctrl-C (exit 130), SIGTERM (143) and SIGHUP (129). Each output is a
separate sink: one that fails (disk full, closed pipe) is reported once and the others go on.
"""
from __future__ import annotations

import math
import queue
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .assembler import FrameAssembler
from .frames import to_sdk_matrix
from .ingest import Ingest, ReplaySource, SerialSource, UdpSource, check_port
from .outputs import BvhWriter, JsonlWriter, NpzWriter, VmcSender, VrchatSender
from .poser import Poser, SensorFrame
from .recording import capture_mode, check_new_output, file_key

MAX_QUAT_NORM_ERR = 0.1  # a headset quaternion within this of unit length is normalised; further off it is no rotation


def parse_floats(text: str) -> list[float] | None:
    """``"a,b,c"`` -> its numbers (inf and nan as float reads them), None where one is no number: the comma
    lists of the options (``--hmd-offset``, ``--ori-noise``, ``--headset``), each caller checking count and range."""
    try:
        return [float(x) for x in str(text).split(",")]
    except ValueError:
        return None


def parse_hostport(s: str, what: str) -> tuple[str, int]:
    host, sep, port = s.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"{what} {s!r}: expected HOST:PORT")
    return host or "127.0.0.1", check_port(int(port), what)


class Status:
    """A one-line live status on stderr (frame rate, latency, per-tag loss and battery, stale pairs, drops)."""

    def __init__(self, ing: Ingest, enabled: bool, every_s: float = 0.5, label: str = ""):
        self.ing, self.enabled, self.every = ing, enabled and sys.stderr.isatty(), every_s
        self.label = label  # "suit 2: " with several inputs
        self.t0 = self.last = time.monotonic()
        self.frames = 0
        self.ms: deque[float] = deque(maxlen=300)  # bounded: a long session must not grow
        self.rejected = 0
        self.recovered = 0  # poses replaced by the recovery from the wrong basin (Poser's recover_deg)
        self.pose_times: deque[float] = deque(maxlen=240)  # when the last poses came out (rate)
        self.masks: deque[np.ndarray] = deque(maxlen=120)  # the last 2 s of valid pairs (pair quality)
        self.tag_age = np.full(6, np.inf)  # of the newest frame
        self._rx: deque[tuple[float, dict]] = deque(maxlen=64)  # (time, packets per tag id): packet rates
        self.resets: list[str] = []

    def observe(self, frame) -> None:
        """An assembled input frame: its pair mask and tags' ages feed the figures."""
        self.masks.append(np.asarray(frame.mask, bool))
        self.tag_age = np.asarray(frame.tag_age, float)

    def figures(self) -> dict:
        """The live figures (the web page and ``/status.json``): pose rate and compute time, per tag packets,
        packet rate, loss, last seen and battery, per UWB pair the share of valid frames in the last 2 s."""
        from .placement import DEFAULT_PLACEMENT

        ing, now = self.ing, time.monotonic()
        st, ast = ing.decoder.stats, ing.assembler.stats
        counts = {t: c.received for t, c in list(st.tags.items())}
        self._rx.append((now, counts))
        t_old, old = next(((t, c) for t, c in self._rx if now - t <= 2.0), self._rx[0])
        roles = dict(ing.assembler.roles)  # tag id -> sensor index
        ms = np.array(self.ms) if self.ms else None
        pt = list(self.pose_times)
        rate = (len(pt) - 1) / (pt[-1] - pt[0]) if len(pt) > 1 and pt[-1] > pt[0] else None
        names = DEFAULT_PLACEMENT.names
        tags = []
        for k in range(6):
            tid = next((t for t, v in roles.items() if v == k), None)
            c = st.tags.get(tid) if tid is not None else None
            got, lost = (c.received, c.lost) if c is not None else (0, 0)
            dt = now - t_old
            tags.append({"tag": names[k], "id": tid, "packets": got, "lost": lost,
                         "loss_pct": round(100.0 * lost / (got + lost), 2) if got + lost else None,
                         "rate_hz": round((got - old.get(tid, 0)) / dt, 2) if dt > 0.2 and tid is not None else None,
                         "last_seen_s": round(float(self.tag_age[k]), 3) if np.isfinite(self.tag_age[k]) else None,
                         "battery_pct": ast.battery_pct.get(k)})
        pairs = []
        if self.masks:
            valid = np.mean(np.stack(self.masks), 0)
            for a in range(6):
                for b in range(a + 1, 6):
                    pairs.append({"a": names[a], "b": names[b], "valid_pct": round(100.0 * float(valid[a, b]), 1)})
        p50 = None if ms is None else round(float(np.percentile(ms, 50)), 3)
        return {"frames": self.frames, "pose_rate_hz": None if rate is None else round(rate, 2),
                "compute_ms_p50": p50, "compute_ms_p99": None if ms is None else round(float(np.percentile(ms, 99)), 3),
                # a frame waits for its packets for the assembler's latency, then the Poser computes it
                "latency_ms": None if p50 is None else round(1e3 * ing.assembler.latency_s + p50, 1),
                "tags": tags, "pairs": pairs, "bad_crc": st.bad_crc, "bad_frames": st.bad_frames,
                "stale_pair_frames": ast.stale_pair_frames, "rejected_readings": self.rejected, "recovered_poses": self.recovered,
                "resets": list(self.resets)}

    def update(self, pose) -> None:
        self.frames += 1
        self.pose_times.append(time.monotonic())
        self.ms.append(pose.compute_ms)
        self.rejected += int(pose.quality.rejected_readings)
        self.recovered += int(pose.quality.recovered)
        now = time.monotonic()
        if self.enabled and now - self.last > self.every:
            self.last = now
            sys.stderr.write("\r" + self.line() + "   ")
            sys.stderr.flush()

    def say(self, msg: str, label: str | None = None) -> None:
        """One event line (after ``label``, this suit's by default), on its own line even while the status
        line is live."""
        sys.stderr.write(("\n" if self.enabled else "") + f"udp-edge stream: {self.label if label is None else label}{msg}\n")
        sys.stderr.flush()

    def line(self) -> str:
        ing = self.ing
        st, ast = ing.decoder.stats, ing.assembler.stats
        rate = self.frames / max(time.monotonic() - self.t0, 1e-9)
        ms = np.array(self.ms) if self.ms else np.zeros(1)
        loss = " ".join(f"{t}:{100 * c.lost / max(c.received + c.lost, 1):.0f}%" for t, c in sorted(st.tags.items()))
        bat = " ".join(f"{k}:{v}%" for k, v in sorted(ast.battery_pct.items()))
        src = ing.source
        kernel = (f"kernel drops {ing.stats.kernel_drops} (rcvbuf {src.rcvbuf // 1024} kB)"
                  if src.rcvbuf else None)
        parts = [f"{self.frames} frames {rate:5.1f} fps", f"compute p50 {np.percentile(ms, 50):.1f} ms p99 "
                 f"{np.percentile(ms, 99):.1f} ms", f"loss {loss or '-'}", f"battery {bat or '-'}",
                 f"stale pair-frames {ast.stale_pair_frames}", f"bad crc {st.bad_crc} frames {st.bad_frames}"]
        if kernel:
            parts.append(kernel)
        if ing.stats.foreign_total:
            parts.append(f"other senders' datagrams {ing.stats.foreign_total}")
        if ast.idle_gaps:
            ongoing = ing.idle_for() if ing.assembler.paused else 0.0
            parts.append(f"idle {ast.idle_gaps}x {ast.idle_s + ongoing:.1f} s")
        if self.rejected:
            parts.append(f"impossible readings {self.rejected}")
        if self.recovered:
            parts.append(f"recovered poses {self.recovered}")
        return " | ".join(parts)


class ResetQueue:
    """Reset requests from other threads (the web page, the OSC control port), run by the stream's own
    thread between frames: a stream is used by one thread at a time."""

    KINDS = ("heading", "mounting", "full")

    def __init__(self, poser):
        import queue

        self.poser, self._q = poser, queue.SimpleQueue()
        self.done: list[str] = []

    def request(self, kind: str) -> None:
        if kind not in self.KINDS:
            raise ValueError(f"reset {kind!r}: expected one of {', '.join(self.KINDS)}")
        self._q.put(kind)

    def run(self) -> list[str]:
        """Run what was requested; one line per reset for the status output."""
        from .calibration import CalibrationError

        out = []
        while not self._q.empty():
            kind = self._q.get()
            try:
                cal = getattr(self.poser, f"reset_{kind}")()
            except CalibrationError as e:
                out.append(f"{kind} reset failed: {e}")
                continue
            except OSError as e:  # applied (the calibration is set before it is saved); its file could not be written
                self.done.append(kind)
                out.append(f"{kind} reset applied, but {self.poser.calibration.path} could not be written "
                           f"({e.strerror or e}); the next reset writes it again")
                continue
            self.done.append(kind)
            where = f", saved to {self.poser.calibration.path}" if self.poser.calibration.path else ""
            out.append(f"{kind} reset: heading {np.degrees(np.arctan2(cal.heading[0, 2], cal.heading[0, 0])):+.1f}°, "
                       f"body scale {cal.scale:.3f}{where}")
        return out


class _OscListener:
    """An OSC/UDP server (python-osc) on its own thread, handing each address to its handler.

    What it cannot use is refused, never dropped unsaid: a message to an address it does not take, or one its
    handler refuses (raises ``ValueError`` with what follows the address, e.g. ``": why"``), is counted in
    :attr:`refused_messages` and queued in :attr:`refused` for the stream to say (it owns stderr's status line).
    With ``say_once`` only the first refusal per address is said: a 90 Hz sender of bad poses is counted, not
    echoed 90 times a second."""

    def __init__(self, host: str, port: int, handlers: dict, name: str, flag: str, say_once: bool = False):
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import BlockingOSCUDPServer

        self.flag, self.say_once = flag, say_once
        self.refused = queue.SimpleQueue()  # lines to say
        self.refused_messages = 0
        self._said: set = set()
        d = Dispatcher()
        for addr, fn in handlers.items():
            d.map(addr, lambda a, *args, fn=fn: self._call(fn, a, args))
        expected = ", ".join(handlers)
        d.set_default_handler(lambda a, *args: self._refuse(a, f": not an address this port takes (expected {expected})"))
        try:
            self.server = BlockingOSCUDPServer((host, port), d)
        except OSError as e:  # a port another app holds, an address this machine does not have
            raise OSError(f"{flag} {host}:{port}: cannot listen ({e.strerror or e})") from None
        self.address = self.server.server_address[:2]
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True,
                                        name=name)
        self._thread.start()

    def _call(self, fn, addr: str, args: tuple) -> None:
        try:
            fn(addr, *args)
        except ValueError as e:  # the handler's reason; anything else is a bug and is raised
            self._refuse(addr, str(e))

    def _refuse(self, addr: str, why: str) -> None:
        self.refused_messages += 1
        if not self.say_once:
            self.refused.put(f"{self.flag}: {addr}{why}; ignored")
        elif addr not in self._said:
            self._said.add(addr)
            self.refused.put(f"{self.flag}: {addr}{why}; ignored (further refused ones are counted, not said)")

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class ControlServer(_OscListener):
    """OSC control port (python-osc, loopback by default): ``/udp_edge/reset/heading``, ``…/mounting``,
    ``…/full`` queue a reset: with no argument for every suit, with an int ``K`` for suit K (1-based) of
    ``resets`` (one :class:`ResetQueue` per suit). A suit out of range is refused and said, not dropped."""

    ADDRESSES = tuple(f"/udp_edge/reset/{k}" for k in ResetQueue.KINDS)

    def __init__(self, host: str, port: int, resets: list):
        self.resets = list(resets)
        handlers = {f"/udp_edge/reset/{k}": (lambda addr, *a, k=k: self._on(addr, k, a)) for k in ResetQueue.KINDS}
        super().__init__(host, port, handlers, "udp-edge-control", "--control")

    def _on(self, addr: str, kind: str, args: tuple) -> None:
        if not args:
            for q in self.resets:
                q.request(kind)
            return
        n = len(self.resets)
        suit = args[0]
        if isinstance(suit, int) and not isinstance(suit, bool) and 1 <= suit <= n:
            self.resets[suit - 1].request(kind)
        else:
            raise ValueError(f" {suit!r}: expected no argument (every suit) or a suit 1..{n}")


class HmdReceiver(_OscListener):
    """A VR headset's pose over VMC/OSC (``/VMC/Ext/Hmd/Pos (serial)(p.xyz)(q.xyzw)``, Unity's frame, as
    VMC-protocol overlays and SlimeVR send it) for headset anchoring: the newest pose, converted to the SDK
    frame and moved by ``offset (3,)`` (head frame, m: from the headset's origin to the head joint); None
    when none came for ``stale_s`` (the headset is lost). A message that is no pose (other arguments, NaN, a
    quaternion that is not of unit length) is refused and said (:class:`_OscListener`), the last good pose
    kept until it goes stale."""

    def __init__(self, host: str, port: int, offset=(0.0, 0.0, 0.0), stale_s: float = 0.2):
        self.offset, self.stale_s = np.asarray(offset, float), stale_s
        self._latest: tuple | None = None
        self.received = 0
        super().__init__(host, port, {"/VMC/Ext/Hmd/Pos": self._on_pose}, "udp-edge-hmd", "--hmd-vmc", say_once=True)

    def _on_pose(self, _addr, *args) -> None:
        from .outputs import from_unity
        from .rotations import quaternion_to_matrix

        nums = args[1:]
        if len(args) != 8 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in nums):
            raise ValueError(f": expected (serial, px, py, pz, qx, qy, qz, qw) with 7 numbers, got {len(args)} "
                             f"argument(s) of types {', '.join(type(v).__name__ for v in args) or 'none'}")
        pos, q = from_unity(np.array(nums[:3], float), np.array([nums[6], *nums[3:6]], float))
        norm = float(np.sqrt(np.sum(q * q)))
        if not (np.all(np.isfinite(pos)) and abs(norm - 1.0) <= MAX_QUAT_NORM_ERR):
            raise ValueError(": position not finite or quaternion not of unit length (|q| = "
                             f"{norm:.3g}); a pose needs finite numbers and a rotation")
        rot = quaternion_to_matrix(q / norm)
        self._latest = (pos + rot @ self.offset, rot, time.monotonic())
        self.received += 1

    def pose(self):
        """``(head joint position (3,), head rotation (3, 3))`` or None (none yet, or stale)."""
        x = self._latest
        if x is None or time.monotonic() - x[2] > self.stale_s:
            return None
        return x[0], x[1]


class _Sink:
    """One output; a failure is reported once and ends only this output."""

    def __init__(self, name: str, writer, status: Status):
        self.name, self.writer, self.status, self.failed = name, writer, status, False

    @property
    def ended(self) -> bool:
        """Failed, or its reader went away (``--jsonl - | head``): nothing more is written to it."""
        return self.failed or getattr(self.writer, "reader_gone", False)

    def write(self, pose) -> None:
        if self.ended:
            return
        try:
            self.writer.write(pose)
        except (OSError, ValueError) as e:
            if getattr(self.writer, "reader_gone", False):
                self.status.say(f"{self.name}: the reader of stdout closed it; this output ends here")
                return
            self.failed = True
            self.status.say(f"{self.name}: output failed ({e}); the other outputs go on")

    def close(self) -> bool:
        try:
            self.writer.close()
        except (OSError, ValueError) as e:
            self.status.say(f"{self.name}: cannot finish the output ({e})")
            return False
        failed = getattr(self.writer, "failed_checkpoints", 0)  # npz: the final save made the file complete
        if failed:
            self.status.say(f"{self.name}: {failed} checkpoint(s) failed while streaming (last: {self.writer.error}); "
                            "the file written on close is complete")
        return not self.failed


class _Stop(Exception):
    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class _Signals:
    """SIGTERM / SIGHUP end the stream like Ctrl-C does (outputs closed, not lost); while outputs are being
    closed, further signals are noted and ignored so they cannot cut the files short."""

    def __init__(self):
        self.main = threading.current_thread() is threading.main_thread()
        self.closing = False
        self.received: list[int] = []
        self._old = {}
        self._held = False  # inside one pose's writes: a signal waits, so every output gets that pose or none
        self._pending: int | None = None

    def __enter__(self):
        if self.main:
            for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        self.received.append(signum)
        if self.closing:
            return
        if self._held:
            self._pending = signum
            return
        self._raise(signum)

    def _raise(self, signum: int):
        self.closing = True
        raise KeyboardInterrupt if signum == signal.SIGINT else _Stop(signum)

    def hold(self) -> None:
        self._held = True

    def release(self) -> None:
        """End of a pose's writes: a signal that came during them takes effect now."""
        self._held = False
        if self._pending is not None and not self.closing:
            self._raise(self._pending)

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


@dataclass
class TagInput:
    """Where the tags' bytes come from: exactly one of a serial ``port``, a ``udp`` ``HOST:PORT`` listener or a
    ``replay`` capture file, and the world frame their readings are in (``tag_frame``: :mod:`udp_edge.frames`)."""

    port: str | None = None
    baud: int = 921600
    udp: str | None = None
    replay: str | None = None
    replay_speed: float | str | None = None  # factor, "max", or None: 1 with a live receiver, else max
    tag_frame: str = "sdk"

    @classmethod
    def from_namespace(cls, ns):
        """From an argparse namespace (or any object) holding these names; missing ones keep their defaults."""
        return cls(**{f.name: getattr(ns, f.name) for f in fields(cls) if hasattr(ns, f.name)})


@dataclass
class StreamConfig(TagInput):
    """Everything ``udp-edge stream`` does, as :func:`run_stream` takes it (the CLI builds one from its options).

    Outputs (any combination; paths are checked before streaming starts): ``jsonl`` (a path or ``-``),
    ``npz`` (AMASS, checkpointed every ``npz_checkpoint_s``), ``bvh`` (``bvh_units`` ``m``/``cm``, ``bvh_names``
    ``smpl``/``mixamo``), ``vmc`` and ``vrchat`` (``HOST:PORT``), ``record`` (raw capture; an existing file
    needs ``overwrite`` or ``append``). Model: ``model`` (None: packaged), ``steps``, ``guidance``,
    ``uwb_noise``, ``ori_noise`` (orientation-aware guidance, degrees), ``refine_iters`` (the output's MAP
    refinement; None: the model's), ``refine_temporal_deg`` (its prior on the stream's previous correction),
    ``refine_prior_deg`` (its prior around the sampled pose), ``refine_max_step_deg`` (its trust region per
    iteration), ``recover_deg`` (recovery of poses far off their tags, ``'off'``), ``sampler_guidance``
    (``'map'`` / ``'distance'``: what the sampler's guided steps pull toward),
    ``smoothing``, ``calibration`` (JSON from ``udp-edge calibrate``; resets write it back).
    Resets (heading, mounting, full; in ``reset_pose``) from an OSC ``control`` port ``HOST:PORT`` and from the
    live page of ``web`` (``HOST:PORT``, :mod:`udp_edge.web`). VR headset anchoring from a VMC
    ``/VMC/Ext/Hmd/Pos`` sender on ``hmd_vmc`` (``hmd_offset``: ``X,Y,Z`` m from the headset to the head joint,
    head frame). Ending: ``seconds`` or
    ``frames`` of input, ``exit_on_idle`` seconds without packets; ``quiet``: no live status line."""

    jsonl: str | None = None
    npz: str | None = None
    npz_checkpoint_s: float = 10.0
    bvh: str | None = None
    bvh_units: str = "m"
    bvh_names: str = "smpl"
    vmc: str | None = None
    vrchat: str | None = None
    record: str | None = None
    overwrite: bool = False
    append: bool = False
    model: str | None = None
    steps: int = 5
    guidance: float | None = None
    uwb_noise: str | None = None
    ori_noise: float | list[float] | str | None = None  # degrees, one or six (tag order); "off"
    refine_iters: int | None = None  # Gauss-Newton iterations refining each pose; None: the model's
    refine_temporal_deg: float | None = None  # the refinement's prior on the previous one (0: off); None: the model's
    refine_prior_deg: float | None = None  # the refinement's prior around the sampled pose; None: the model's
    sampler_guidance: str | None = None  # 'map' / 'distance': what the sampler's guided steps pull toward; None: the model's
    refine_max_step_deg: float | str | None = None  # the refinement's trust region per iteration ('off': none); None: the model's
    recover_deg: float | str | None = None  # recovery from the wrong basin past this many degrees ('off'); None: the model's
    smoothing: str | None = None
    calibration: str | None = None
    reset_pose: str = "tpose"
    control: str | None = None
    web: str | None = None
    hmd_vmc: str | None = None
    hmd_offset: str | None = None
    seconds: float | None = None
    frames: int | None = None
    exit_on_idle: float | None = None
    quiet: bool = False



@dataclass
class CalibrateConfig(TagInput):
    """``udp-edge calibrate``: hold ``pose`` (``tpose`` / ``npose``) still for ``seconds``; writes ``out``."""

    out: str = "calib.json"
    pose: str = "tpose"
    seconds: float = 3.0


def _positive(args, name: str, integer: bool = False) -> None:
    v = getattr(args, name, None)
    if v is None:
        return
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0) or (integer and int(v) != v):
        raise ValueError(f"--{name.replace('_', '-')}: expected a {'whole number' if integer else 'number'} > 0, got {v}")


def open_source(port: str | None = None, udp: str | None = None, replay: str | None = None, *, baud: int = 921600,
                replay_speed: float | None = None):
    """The one input of ``stream`` / ``calibrate``: a serial ``port``, a ``udp`` ``HOST:PORT`` listener or a
    capture ``replay`` (at ``replay_speed`` × the recorded timing; None: as fast as possible)."""
    if sum(bool(x) for x in (port, udp, replay)) != 1:
        raise ValueError("give exactly one input: --port DEVICE, --udp HOST:PORT or --replay FILE")
    if port:
        return SerialSource(port, baud)
    if udp:
        return UdpSource(*parse_hostport(udp, "--udp"))
    return ReplaySource(replay, speed=replay_speed)


def replay_speed(requested, live_outputs: bool) -> float | None:
    """``--replay-speed``: a factor, ``max`` (as fast as possible) or unset: real time (1×) when poses go to
    a live receiver (VMC, VRChat), which would otherwise see a capture played at hundreds of Hz, and as fast
    as possible when they only go to files."""
    if requested is None:
        return 1.0 if live_outputs else None
    if requested == "max":
        return None
    try:
        v = float(requested)
    except ValueError:
        v = math.nan
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"--replay-speed: expected a positive factor (1 = recorded timing) or max, got {requested!r}")
    return v


def tag_frame_matrix(frame: str) -> np.ndarray | None:
    """``--tag-frame``: the rotation into the SDK world frame of the tags' readings, None for the SDK's own."""
    if frame is None or frame.lower() == "sdk":
        return None
    try:
        return to_sdk_matrix(frame)
    except ValueError as e:
        raise ValueError(f"--tag-frame: {e}") from None


def run_calibrate(args: CalibrateConfig) -> int:
    from .calibration import calibrate

    _positive(args, "seconds")
    if args.replay and file_key(args.replay) == file_key(args.out):
        raise ValueError(f"--replay and --out name the same file {args.out}: the calibration would overwrite the "
                         "capture it is made from; give --out its own file")
    check_new_output(args.out, "--out", overwrite=True)
    source = open_source(args.port, args.udp, args.replay, baud=args.baud, replay_speed=replay_speed(args.replay_speed, False))
    ing = Ingest(source)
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
    acc, ori = st("acc"), st("ori")
    C = tag_frame_matrix(args.tag_frame)
    if C is not None:
        acc, ori = acc @ C.T, C @ ori
    cal = calibrate(acc, ori, st("dist"), st("mask"), pose=args.pose)
    cal.save(args.out)
    print(f"wrote {args.out}: body scale {cal.scale:.3f}, UWB tag biases (cm) "
          f"{' '.join(f'{100 * b:+.1f}' for b in cal.tag_bias_m)}, distance fit RMS {cal.residual_cm:.1f} cm")
    return 0


# the files a stream reads or writes, by option; an output named twice, or naming the capture being replayed,
# would truncate or interleave it: a `--jsonl take.udpcap` emptied the very recording it replayed
_FILE_FLAGS = ("replay", "calibration", "record", "jsonl", "npz", "bvh")


def _clash(a: str, b: str) -> str | None:
    """Why two options (``--flag`` names) may not share one file; None where they may (two suits replaying
    one capture only read it)."""
    if a == b == "replay":
        return None
    if "replay" in (a, b):
        other = b if a == "replay" else a
        return ("a reset would write over the capture being replayed" if other == "calibration"
                else "the output would destroy the capture being replayed")
    if a == b == "calibration":
        return "each suit's resets would write over the other's calibration"
    if "calibration" in (a, b):
        return "the output would write over the calibration file the resets keep"
    return "two outputs would write over each other"


def check_distinct_files(configs: list, suit_label: bool = False) -> None:
    """No file is named twice among every input's capture, calibration file and outputs (resolved: a relative
    path, a symbolic link or a hard link to the same file count as the same); else one ValueError naming both."""
    seen: dict = {}  # file -> the options naming it so far, as (flag, "--flag (suit K)")
    for k, args in enumerate(configs):
        for flag in _FILE_FLAGS:
            path = getattr(args, flag, None)
            if not path or (flag == "jsonl" and str(path) == "-"):
                continue
            key = file_key(path)
            who = f"--{flag}" + (f" (suit {k + 1})" if suit_label else "")
            for other_flag, other in seen.get(key, []):
                why = _clash(other_flag, flag)
                if why:
                    raise ValueError(f"{other} and {who} name the same file {path}: {why}; give each its own file")
            seen.setdefault(key, []).append((flag, who))


def _check_outputs(args) -> None:
    """Every output path before anything starts: a bad one is found now, not after the session."""
    if args.bvh and str(args.bvh).lower().endswith(".xz"):  # load_motion reads a .xz name as xz
        raise ValueError(f"--bvh {args.bvh}: a streamed BVH is written uncompressed, and a file named .xz is read "
                         "as xz-compressed; name it .bvh (and compress it afterwards if you like)")
    for flag in ("jsonl", "npz", "bvh"):
        path = getattr(args, flag)
        if path and not (flag == "jsonl" and path == "-"):
            check_new_output(path, f"--{flag}", overwrite=True, stream_ok=flag == "jsonl")
    if args.record:
        check_new_output(args.record, "--record", overwrite=args.overwrite, append=args.append)


class _Person:
    """One input of ``stream``: its source and ingest, its stream of the model, its outputs and status."""

    def __init__(self, args: StreamConfig, poser, label: str):
        self.args, self.poser, self.label = args, poser, label
        self.resets = ResetQueue(poser)
        # the headset's listener first: a refused offset or a busy port leaves no output or input opened
        self.hmd = HmdReceiver(*parse_hostport(args.hmd_vmc, "--hmd-vmc"), offset=_hmd_offset(args)) if args.hmd_vmc else None
        try:
            self._open(args, poser, label)
        except BaseException:
            if self.hmd is not None:
                self.hmd.close()
            raise
        if self.hmd is not None:
            self.status.say(f"headset pose from VMC /VMC/Ext/Hmd/Pos on {self.hmd.address[0]}:{self.hmd.address[1]}")

    def _open(self, args: StreamConfig, poser, label: str) -> None:
        live = []
        if args.vmc:
            live.append(("--vmc", VmcSender(*parse_hostport(args.vmc, "--vmc"), offsets=poser.skeleton.offsets)))
        if args.vrchat:
            live.append(("--vrchat", VrchatSender(*parse_hostport(args.vrchat, "--vrchat"))))
        self.source = open_source(args.port, args.udp, args.replay, baud=args.baud,
                                  replay_speed=replay_speed(args.replay_speed, bool(live)))
        self.replay = self.source.recorded
        try:
            self.ing = Ingest(self.source, FrameAssembler(t0=0.0), record=args.record,
                              record_mode=capture_mode(args.overwrite, args.append))
        except BaseException:
            self.source.close()
            raise
        # several inputs: no live status lines overwriting each other, one summary line each at the end
        self.status = Status(self.ing, not args.quiet and not label, label=label)
        ckpt = args.npz_checkpoint_s
        writers = [("--jsonl", JsonlWriter, args.jsonl), ("--npz", lambda p: NpzWriter(p, checkpoint_s=ckpt), args.npz),
                   ("--bvh", lambda p: BvhWriter(p, offsets=poser.skeleton.offsets, units=args.bvh_units,
                                                  names=args.bvh_names), args.bvh)]
        self.sinks = [_Sink(flag, make(path), self.status) for flag, make, path in writers if path]
        self.sinks += [_Sink(flag, sender, self.status) for flag, sender in live]
        self.C = tag_frame_matrix(args.tag_frame)
        self.queue: deque = deque()
        self.n = 0
        self.max_frames = args.frames or (int(args.seconds * 60) if args.seconds else None)
        self.finished = False
        self.ok: list[bool] = []

    def frame(self, f) -> SensorFrame:
        self.status.observe(f)
        acc, ori = (f.acc, f.ori) if self.C is None else (f.acc @ self.C.T, self.C @ f.ori)
        return SensorFrame(acc, ori, f.dist, f.mask, f.t, None if self.hmd is None else self.hmd.pose())


def _hmd_offset(args: StreamConfig) -> list:
    """``--hmd-offset X,Y,Z`` (metres, head frame; none: 0, 0, 0) as three numbers, or a ValueError naming it."""
    off = parse_floats(args.hmd_offset) if args.hmd_offset else [0.0, 0.0, 0.0]
    if off is None or len(off) != 3 or not all(map(math.isfinite, off)):
        raise ValueError(f"--hmd-offset {args.hmd_offset!r}: expected X,Y,Z in metres (head frame)")
    return off


def _load_people(configs: list) -> list:
    """Each input's stream: the one-person Poser, or with several inputs one PoseModel and a stream each."""
    from .calibration import Calibration, LiveCalibration
    from .pose_model import PoseModel

    c0 = configs[0]
    settings = ("steps", "guidance", "smoothing", "uwb_noise", "ori_noise", "refine_iters", "refine_temporal_deg",
                "refine_prior_deg", "sampler_guidance", "refine_max_step_deg", "recover_deg")  # Poser.load's
    shared = ("model",) + settings
    for c in configs[1:]:
        for k in shared:
            if getattr(c, k) != getattr(c0, k):
                raise ValueError(f"stream: every input runs the same model: {k} differs ({getattr(c0, k)!r} vs {getattr(c, k)!r})")
    model = None
    streams = []
    for c in configs:
        path = Path(c.calibration) if c.calibration else None
        # An existing calibration file is read and every reset writes it back; a missing one is created by
        # the first reset (the session starts uncalibrated).
        cal = Calibration.load(path) if path is not None and path.exists() else None
        live_cal = LiveCalibration(cal, pose=c.reset_pose, path=path)
        if len(configs) == 1:
            streams.append(Poser.load(c.model, calibration=live_cal, **{k: getattr(c, k) for k in settings}))
            continue
        if model is None:
            model = PoseModel.load(c.model, **{k: getattr(c, k) for k in settings})
        s = model.create_stream(seed=0, scale=cal.scale if cal else None)
        s.calibration = live_cal
        streams.append(s)
    return streams, model


def run_stream(args: StreamConfig) -> int:
    """Stream tags to poses and outputs until the input ends, a limit is reached or a signal comes; the exit
    code: 0, 130 (SIGINT), 143 (SIGTERM), 129 (SIGHUP), 1 (an output failed), 2 (a truncated capture)."""
    return run_streams([args])


def run_streams(configs: list) -> int:
    """Several inputs (suits) in one process, each with its own stream and outputs (:class:`StreamConfig`
    each; the model settings must agree): one loaded model, and the frames the inputs have ready at the same
    time advanced together (:meth:`PoseModel.push_many`). Ends when every input has ended (or on a signal,
    for all); the exit code as :func:`run_stream`'s, the worst of the inputs'."""
    configs = list(configs)
    if not configs:
        raise ValueError("stream: give at least one input")
    several = len(configs) > 1
    for args in configs:
        for name in ("seconds", "exit_on_idle", "npz_checkpoint_s"):
            _positive(args, name)
        _positive(args, "frames", integer=True)
        _check_outputs(args)
    check_distinct_files(configs, suit_label=several)
    streams, model = _load_people(configs)
    people: list[_Person] = []
    try:
        for k, (c, s) in enumerate(zip(configs, streams)):
            people.append(_Person(c, s, f"suit {k + 1}: " if several else ""))
    except BaseException:  # a later input refused (a busy port, a bad capture): the earlier ones' sockets closed
        for p in people:
            p.ing.close()
            if p.hmd is not None:
                p.hmd.close()
        raise
    args0 = configs[0]
    for p in people:
        if not p.sinks and not p.args.record:
            p.status.say("no output given (--jsonl, --npz, --bvh, --vmc, --vrchat or --record): poses are computed and dropped")
    web = control = None
    p0 = people[0]
    if args0.web:
        from .web import WebView

        web = WebView(*parse_hostport(args0.web, "--web"), suits=tuple(f"suit {k + 1}" for k in range(len(people))),
                      on_reset=lambda kind, suit: people[suit - 1].resets.request(kind))
        p0.status.say(f"live view on http://{web.address[0]}:{web.address[1]}/ (figures: /status.json"
                      + (f"?suit=1..{len(people)})" if several else ")"))
    if args0.control:
        control = ControlServer(*parse_hostport(args0.control, "--control"), [p.resets for p in people])
        p0.status.say(f"resets on OSC {control.address[0]}:{control.address[1]} ({', '.join(ControlServer.ADDRESSES)}"
                      + (f"; an int argument 1..{len(people)} picks the suit, none: every suit)" if several else ")"))
    for p in people:
        if isinstance(p.source, UdpSource) and not p.args.quiet:
            host, port = p.source.address
            p.status.say(f"waiting for tag packets on UDP {host}:{port}")
        if p.replay and len(p.source.sessions) > 1:
            p.status.say(f"{p.source.path} holds {len(p.source.sessions)} sessions: replaying each in turn (re-primed between)")
    code = 0
    sig = _Signals()
    last_pub = [0.0] * len(people)
    suit_of = {id(p): k for k, p in enumerate(people)}  # a person's 0-based suit, without a search per pose

    def emit(p: _Person, pose):
        sig.hold()
        try:
            for o in p.sinks:
                o.write(pose)
        finally:
            sig.release()
        p.status.update(pose)
        now = time.monotonic()
        k = suit_of[id(p)]
        if web is not None and now - last_pub[k] >= 1.0 / 30:  # the page draws at up to 30 Hz
            last_pub[k] = now
            web.publish(pose.joints, p.status.figures(), suit=k + 1)

    def after(p: _Person, pose) -> None:
        for msg in p.resets.run():  # requests from the page or the control port, between frames
            p.status.say(msg)
            p.status.resets = list(p.resets.done)
        p.n += 1
        if pose is not None:
            emit(p, pose)
            if p.sinks and all(o.ended for o in p.sinks) and not p.args.record and web is None:
                # nothing would see another pose (a `| head` that has read its lines, a disk that filled up)
                p.status.say("every output of this input has ended: stopping it")
                p.finished = True
                p.queue.clear()
        if p.max_frames is not None and p.n >= p.max_frames:
            p.finished = True
            p.queue.clear()

    def run_queues() -> None:
        """Every queued frame: one frame of each input that has one at a time, those pushed together."""
        while True:
            batch = [p for p in people if p.queue and not p.finished]
            if not batch:
                return
            frames = [p.frame(p.queue.popleft()) for p in batch]
            if model is None or len(batch) == 1:
                poses = [p.poser.push(f) for p, f in zip(batch, frames)]
            else:
                poses = model.push_many([p.poser for p in batch], frames)
            for p, pose in zip(batch, poses):
                after(p, pose)

    with sig:
        try:
            while not all(p.finished for p in people):
                for p in people:
                    if not p.finished:
                        p.queue.extend(p.ing.poll())
                run_queues()
                while control is not None and not control.refused.empty():
                    p0.status.say(control.refused.get(), label="")
                for p in people:
                    while p.hmd is not None and not p.hmd.refused.empty():
                        p.status.say(p.hmd.refused.get())
                for p in people:
                    while p.ing.events:
                        p.status.say(p.ing.events.popleft())
                    if p.finished:
                        continue
                    if p.replay and p.source.done:
                        p.queue.extend(p.ing.assembler.flush())
                        run_queues()
                        p.finished = True
                    elif p.args.exit_on_idle and not p.replay and p.ing.idle_for() > p.args.exit_on_idle:
                        p.status.say(f"no packets for {p.args.exit_on_idle:g} s: ending the stream (--exit-on-idle)")
                        p.finished = True
        except KeyboardInterrupt:
            code = 130
        except _Stop as e:
            code = 128 + e.signum
        finally:
            sig.closing = True
            for p in people:
                try:
                    for pose in p.poser.flush():
                        emit(p, pose)
                finally:
                    p.ok = [o.close() for o in p.sinks]
                    p.ing.close()
                    if p.hmd is not None:
                        p.hmd.close()
                        if p.hmd.refused_messages:
                            p.status.say(f"--hmd-vmc: {p.hmd.refused_messages} message(s) refused in all")
            if control is not None:
                control.close()
                if control.refused_messages:
                    p0.status.say(f"--control: {control.refused_messages} message(s) refused in all", label="")
            if web is not None:
                web.close()
            if any(p.status.enabled for p in people):
                sys.stderr.write("\n")
    truncated = failed = False
    for p in people:
        if code:
            name = {130: "interrupted (SIGINT)", 143: "stopped (SIGTERM)", 129: "stopped (SIGHUP)"}.get(code, f"signal {code - 128}")
            p.status.say(f"{name}: {p.n} frames, every output closed")
        p.ing.update_drops(refresh=True)
        print(p.label + p.status.line(), file=sys.stderr)
        if p.replay and not p.source.complete:
            print(f"udp-edge stream: error: {p.source.path}: capture is truncated after {p.source.n_records} records "
                  f"(replayed up to the cut)", file=sys.stderr)
            truncated = True
        failed |= not all(p.ok) or p.ing.record_error is not None
    if truncated:
        return 2
    if failed:
        return code or 1
    return code


__all__ = ["StreamConfig", "CalibrateConfig", "TagInput", "run_stream", "run_streams", "run_calibrate", "open_source", "replay_speed",
           "parse_hostport", "Status", "ResetQueue", "ControlServer", "HmdReceiver"]
