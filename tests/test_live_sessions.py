"""Live sessions as users run them: a live UDP recording replayed, signals sent to a real process, an unplugged
pty, UDP floods on loopback, two suits on one port, impossible readings, bad arguments (issue #16)."""
import json
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import ROOT, cli
from firmware_protocol import codec as pc
from udp_edge.ingest import Ingest, UdpSource, wait_for_udp_listener
from udp_edge.motion import load_motion
from udp_edge.recording import CaptureWriter, read_capture_file, write_simulated_capture
from udp_edge.simulator import SimConfig, simulate_bytes, simulate_packets

SAMPLE = ROOT / "udp_edge" / "data" / "sample_motion.npz"
CLI = [sys.executable, "-m", "udp_edge"]


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _wait_bound(port: int, proc, timeout: float = 60.0) -> None:
    assert wait_for_udp_listener(port, timeout=timeout, alive=lambda: proc.poll() is None), \
        f"the stream never bound UDP port {port}: {proc.poll()}"


def _jsonl(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def _assert_same_frames_and_poses(live, replayed):
    """A live session's JSONL poses and its recording's replay: the same frame grid, on the recording's own
    clock, and the same poses (arrival times are replayed exactly)."""
    assert len(live) == len(replayed)
    assert [x["t"] for x in live] == [x["t"] for x in replayed]
    ja, jb = np.array([x["joints"] for x in live]), np.array([x["joints"] for x in replayed])
    assert np.abs(ja - jb).max() < 1e-3


@pytest.fixture(scope="module")
def motion():
    return load_motion(SAMPLE)


# ----------------------------------------------------------------------------- 1. live record -> replay

def test_live_udp_recording_replays_with_the_same_poses(tiny_run, tmp_path):
    port = _free_udp_port()
    rec, live_j, replay_j = tmp_path / "live.udpcap", tmp_path / "live.jsonl", tmp_path / "replay.jsonl"
    model = str(tiny_run["model_dir"])
    live = subprocess.Popen([*CLI, "stream", "--udp", f"127.0.0.1:{port}", "--model", model, "--record", str(rec),
                             # 4 s: the simulator's own start (a Python process) can take over 1.5 s on a busy
                             # 2-core CI machine, and the stream would end before the first packet
                             "--jsonl", str(live_j), "--exit-on-idle", "4", "--quiet"], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True)
    _wait_bound(port, live)
    time.sleep(0.5)  # the recording's session starts before the first packet, as in real use
    r = cli("simulate", SAMPLE, "--to", f"udp://127.0.0.1:{port}", "--seconds", "2", "--loss", "0.02")
    assert r.returncode == 0, r.stderr
    _, err = live.communicate(timeout=60)
    assert live.returncode == 0, err
    assert "--exit-on-idle" in err and "poses paused" in err
    raw, complete = read_capture_file(rec)
    assert complete and raw[0][1] == b"" and raw[0][0] > 1.6e18  # a session marker at wall-clock time (ns)
    assert raw[1][0] - raw[0][0] > 0.4e9  # arrivals count from the session's start, not from the first packet
    t0 = time.monotonic()
    r = cli("stream", "--replay", rec, "--model", model, "--jsonl", replay_j, "--quiet", timeout=60)
    assert r.returncode == 0, r.stderr
    assert time.monotonic() - t0 < 30  # the replay's runtime bound: seconds, not a 1e11-frame grid
    a, b = _jsonl(live_j), _jsonl(replay_j)
    assert 100 <= len(a) <= 125
    _assert_same_frames_and_poses(a, b)
    assert a[0]["t"] > 0.4


def test_two_live_suits_out_of_step_pose_as_each_alone(tiny_run, tmp_path):
    """Two suits over real UDP sockets into one ``stream`` process, the second switched on about a second after
    the first, so their streams sit at other places of a diffusion segment and are batched out of step through
    ``push_many``. Each suit's live poses equal those of its own recording replayed alone in another process."""
    ports = [_free_udp_port(), _free_udp_port()]
    rec = [tmp_path / f"suit{k}.udpcap" for k in range(2)]
    live_j = [tmp_path / f"suit{k}.jsonl" for k in range(2)]
    argv = [*CLI, "stream", "--model", str(tiny_run["model_dir"]), "--exit-on-idle", "4", "--quiet"]
    for k in range(2):
        argv += ["--udp", f"127.0.0.1:{ports[k]}", "--record", str(rec[k]), "--jsonl", str(live_j[k])]
    live = subprocess.Popen(argv, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    for port in ports:
        _wait_bound(port, live)
    # both senders start together; suit 2 waits 1.1 s before its first packet (its own seed: other noise)
    senders = [subprocess.Popen([*CLI, "simulate", str(SAMPLE), "--to", f"udp://127.0.0.1:{port}", "--seconds", secs,
                                 "--seed", str(k), "--start-delay", delay], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
               for k, (port, secs, delay) in enumerate(zip(ports, ("3", "2"), ("0", "1.1")))]
    for s in senders:
        _, err = s.communicate(timeout=60)
        assert s.returncode == 0, err
    _, err = live.communicate(timeout=60)
    assert live.returncode == 0, err
    a = [_jsonl(j) for j in live_j]
    ta, tb = (np.array([x["t"] for x in s]) for s in a)
    # both sessions start with the process, so the recordings' clocks are one clock: suit 2 began ~1.1 s late
    # and the two were live together for over a second (those frames were pushed in the same ticks)
    assert 0.5 < tb[0] - ta[0] < 1.9
    assert min(ta[-1], tb[-1]) - max(ta[0], tb[0]) > 1.0
    for k in range(2):
        replay_j = tmp_path / f"alone{k}.jsonl"
        r = cli("stream", "--replay", rec[k], "--model", tiny_run["model_dir"], "--jsonl", replay_j, "--quiet", timeout=60)
        assert r.returncode == 0, r.stderr
        assert len(a[k]) >= 100
        _assert_same_frames_and_poses(a[k], _jsonl(replay_j))


def test_legacy_wall_clock_capture_replays_quickly(tiny_run, motion, tmp_path):
    """Captures recorded before session markers stored wall-clock arrivals (~1.8e9 s): rebased, not gridded from 0."""
    events = simulate_bytes(motion, SimConfig(seconds=1.0, seed=3))
    cap = tmp_path / "legacy.udpcap"
    base = 1_800_000_000 * 10**9
    with open(cap, "wb") as f:
        f.write(pc.CAPTURE_MAGIC + b"".join(pc.capture_record(base + int(t * 1e9), b) for t, b in events))
    j = tmp_path / "legacy.jsonl"
    r = cli("stream", "--replay", cap, "--model", tiny_run["model_dir"], "--jsonl", j, "--quiet", timeout=60)
    assert r.returncode == 0, r.stderr
    assert 55 <= len(_jsonl(j)) <= 62


def test_examples_replay_a_live_style_capture(tmp_path, motion):
    """examples/replay_to_bvh_npz.py on a capture whose session origin is a wall-clock time."""
    cap = tmp_path / "take.udpcap"
    with CaptureWriter(cap, origin_ns=1_800_000_000 * 10**9) as w:
        for t, b in simulate_bytes(motion, SimConfig(seconds=1.0, seed=4)):
            w.write(b, int(t * 1e9))
    r = subprocess.run([sys.executable, "examples/replay_to_bvh_npz.py", str(cap), "--out", str(tmp_path / "take")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert 55 <= len(load_motion(tmp_path / "take.npz", fps=None)) <= 62


# ----------------------------------------------------------------------------- 2. signals

@pytest.fixture(scope="module")
def long_capture(tmp_path_factory):
    f = tmp_path_factory.mktemp("cap") / "long.udpcap"
    write_simulated_capture(f, simulate_bytes(load_motion(SAMPLE), SimConfig(seconds=8.0, seed=5)))
    return f


def _paced_stream(tiny_run, capture, out, *extra):
    return subprocess.Popen([*CLI, "stream", "--replay", str(capture), "--replay-speed", "1", "--model",
                             str(tiny_run["model_dir"]), "--jsonl", str(out["jsonl"]), "--npz", str(out["npz"]),
                             "--bvh", str(out["bvh"]), "--quiet", *extra], cwd=ROOT, stderr=subprocess.PIPE, text=True)


def _independent_bvh(path, jsonl=None):
    """Frame count of a BVH as a reader this project did not write sees it (the ``bvh`` package): header count
    = rows present, 24 joints, 75 channels a row; the last row's pelvis equals the JSONL's translation."""
    from bvh import Bvh

    b = Bvh(path.read_text())
    assert b.nframes == len(b.frames) and len(b.get_joints_names()) == 24
    assert all(len(row) == 75 for row in b.frames)
    if jsonl:
        last = jsonl[b.nframes - 1]["translation"]
        got = [b.frame_joint_channel(b.nframes - 1, "pelvis", c) for c in ("Xposition", "Yposition", "Zposition")]
        np.testing.assert_allclose(got, last, atol=2e-5)
    return b.nframes


def _wait_lines(path, n, proc, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and path.read_text().count("\n") >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path}: fewer than {n} lines")


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129), (signal.SIGINT, 130)])
def test_signals_leave_every_output_complete(tiny_run, long_capture, tmp_path, sig, code):
    out = {k: tmp_path / f"s.{k}" for k in ("jsonl", "npz", "bvh")}
    p = _paced_stream(tiny_run, long_capture, out)
    _wait_lines(out["jsonl"], 90, p)
    p.send_signal(sig)
    _, err = p.communicate(timeout=30)
    assert p.returncode == code, err
    assert "Traceback" not in err and "every output closed" in err
    lines = _jsonl(out["jsonl"])
    n = len(lines)
    assert 90 <= n < 400
    d = np.load(out["npz"])
    assert d["poses"].shape == (n, 156)
    assert len(load_motion(out["bvh"], fps=None)) == n == _independent_bvh(out["bvh"], lines)


def test_kill_9_leaves_readable_outputs_up_to_their_last_checkpoint(tiny_run, long_capture, tmp_path):
    out = {k: tmp_path / f"k.{k}" for k in ("jsonl", "npz", "bvh")}
    p = _paced_stream(tiny_run, long_capture, out, "--npz-checkpoint-s", "1")
    _wait_lines(out["jsonl"], 180, p)
    p.kill()
    p.communicate(timeout=30)
    lines = _jsonl(out["jsonl"])  # JSONL: every line written is complete
    n = len(lines)
    bvh = len(load_motion(out["bvh"], fps=None))  # BVH: its header count declares only rows already written
    assert _independent_bvh(out["bvh"], lines) == bvh
    npz = np.load(out["npz"])["poses"].shape[0]  # npz: the last atomic checkpoint
    assert n - 70 <= bvh <= n and n - 130 <= npz <= n and npz >= 60
    assert not list(tmp_path.glob(".k.npz.tmp")) or npz > 0


# ----------------------------------------------------------------------------- 3. dead input

def test_unplugged_pty_stops_poses_warns_once_and_exits_on_idle(tiny_run, tmp_path):
    sim = subprocess.Popen([*CLI, "simulate", str(SAMPLE), "--to", "pty", "--seconds", "1.5", "--start-delay", "2.0"],
                           cwd=ROOT, stdout=subprocess.PIPE, text=True)
    path = sim.stdout.readline().strip()[5:]
    j = tmp_path / "dead.jsonl"
    t0 = time.monotonic()
    r = cli("stream", "--port", path, "--model", tiny_run["model_dir"], "--jsonl", j, "--exit-on-idle", "4",
             "--quiet", timeout=90)
    sim.wait(timeout=30)  # the simulator exits: the pty is gone mid-stream
    assert r.returncode == 0, r.stderr
    lines = _jsonl(j)
    assert 70 <= len(lines) <= 100  # ~1.5 s of poses, none for the 4 s of silence after
    paused = [x for x in r.stderr.splitlines() if "poses paused" in x]
    assert len(paused) == 1 and "lw rw lk rk head root" in paused[0]
    assert time.monotonic() - t0 < 60


# ----------------------------------------------------------------------------- 4. floods

def _send_paced(sock, addr, events, speed=1.0, span=None):
    """Send each event at its time; ``span`` (a list) gets the wall seconds the sending took."""
    t0 = time.monotonic()
    for t, b in events:
        w = t / speed - (time.monotonic() - t0)
        if w > 0:
            time.sleep(w)
        sock.sendto(b, addr)
    if span is not None:
        span.append(time.monotonic() - t0)


def _paced_flood(motion, cfg: SimConfig):
    """A UDP ingest on loopback and a thread sending ``cfg``'s simulated packets to it at their times ->
    ``(source, ingest, events, thread, span)``; ``span`` gets the sender's wall seconds when it is done."""
    src = UdpSource("127.0.0.1", 0)
    ing = Ingest(src)
    events = simulate_bytes(motion, cfg)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    span = []
    th = threading.Thread(target=_send_paced, args=(tx, src.address, events), kwargs={"span": span})
    th.start()
    return src, ing, events, th, span


def test_twice_the_normal_rate_loses_nothing(motion):
    src, ing, events, th, span = _paced_flood(motion, SimConfig(seconds=3.0, seed=11, rate_imu=200.0, rate_uwb=40.0))
    frames, end = 0, time.monotonic() + 3.0 + 1.5
    while time.monotonic() < end:
        got = ing.poll()
        frames += len(got)
        time.sleep(0.004 * len(got))  # a Poser frame's compute on this machine, per frame emitted
    th.join()
    ing.close()
    assert src.counts_drops and ing.stats.kernel_drops == 0
    assert src.datagrams == len(events) and ing.decoder.stats.packets == len(events)
    # 3 s of data at 60 Hz: at least 170 frames; at most one per 1/60 s of the host time the sending took
    # and a frame or two of clock-fit slack (read-time stamps on a busy 2-core VM gave 186-228 frames: the
    # arrival times now come from the kernel). A grid that invents or repeats frames gives far more.
    assert ing.decoder.stats.lost() == 0 and 170 <= frames <= span[0] * 60 + 3, (frames, span)


def test_a_reader_held_up_keeps_the_kernels_arrival_times(motion):
    """A consumer that reads only every 0.4 s (a Poser far too slow for the rate) gets each datagram's kernel
    receive time, not the time of its read: every tag's clock fit still sees the transport's delay (the
    minimum per window within 20 ms of each other), and the grid the 2 s of input it was sent. Stamped
    with the read time, the window minima would spread over the 0.4 s the datagrams waited."""
    src, ing, events, th, span = _paced_flood(motion, SimConfig(seconds=2.0, seed=5))
    assert src.kernel_stamps
    frames, end = 0, time.monotonic() + 2.0 + 1.5
    while time.monotonic() < end:
        frames += len(ing.poll())
        time.sleep(0.4)
    th.join()
    ing.close()
    assert ing.decoder.stats.lost() == 0 and src.datagrams == len(events)
    for tag, clk in ing.assembler.clocks.items():
        mins = [d for _, d in clk.mins]
        assert len(mins) >= 3 and max(mins) - min(mins) < 0.02, (tag, mins)
    assert 115 <= frames <= span[0] * 60 + 3, (frames, span)


def test_kernel_drops_are_counted_exactly():
    src = UdpSource("127.0.0.1", 0, rcvbuf=64 * 1024)
    pkt = pc.encode(pc.Imu(0, 0, 0, (1.0, 0, 0, 0), (0, 0, 0)))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 5000
    for _ in range(sent):  # far more than 64 kB holds: the kernel drops most, nobody reads yet
        tx.sendto(pkt, src.address)
    ing = Ingest(src)
    received, deadline = 0, time.monotonic() + 10
    while time.monotonic() < deadline:
        chunks = src.read()
        if not chunks:
            break
        received += len(chunks)
    drops = src.refresh_drops()
    src.close()
    assert drops > 0 and received + drops == sent


def test_status_line_reports_kernel_drops_and_receive_buffer(tiny_run):
    from udp_edge.stream import Status

    src = UdpSource("127.0.0.1", 0)
    ing = Ingest(src)
    ing.stats.kernel_drops = 7
    line = Status(ing, enabled=False).line()
    src.close()
    assert "kernel drops 7" in line and f"rcvbuf {src.rcvbuf // 1024} kB" in line and src.rcvbuf >= 1 << 20


# ----------------------------------------------------------------------------- 5. two suits on one port

def test_second_sender_is_dropped_and_named(motion):
    src = UdpSource("127.0.0.1", 0)
    ing = Ingest(src)
    a = simulate_bytes(motion, SimConfig(seconds=1.0, seed=1))
    b = simulate_bytes(motion, SimConfig(seconds=1.0, seed=2, heading_deg=90.0))
    ta, tb = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ta.sendto(a[0][1], src.address)  # suit A is first
    time.sleep(0.05)
    ing.poll()
    for (_, x), (_, y) in zip(a[1:], b):
        ta.sendto(x, src.address)
        tb.sendto(y, src.address)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and src.datagrams < len(a) + len(b) - 1:
        ing.poll()
    ing.close()
    name = f"127.0.0.1:{tb.getsockname()[1]}"
    assert ing.stats.sender == f"127.0.0.1:{ta.getsockname()[1]}"
    assert ing.stats.foreign_datagrams == {name: len(a) - 1}
    assert ing.decoder.stats.packets == len(a) and ing.decoder.stats.lost() == 0
    assert sum(name in e and "ignoring" in e for e in ing.events) == 1


def test_two_devices_with_one_tag_id_are_announced():
    from udp_edge.ingest import ReplaySource

    ing = Ingest(ReplaySource.__new__(ReplaySource))
    ing._check_uid(pc.Hello(3, 0, 0, role=3, uid=0xA))
    ing._check_uid(pc.Hello(3, 1, 0, role=3, uid=0xA))
    assert ing.stats.uid_conflicts == 0
    ing._check_uid(pc.Hello(3, 2, 0, role=3, uid=0xB))
    assert ing.stats.uid_conflicts == 1 and "tag id 3" in ing.events[-1] and "0x0000000b" in ing.events[-1]


# ----------------------------------------------------------------------------- 7. bounded memory

def test_status_keeps_a_bounded_window(tiny_run):
    from udp_edge.pose import Quality
    from udp_edge.stream import Status

    class P:
        compute_ms = 1.0
        quality = Quality(True, False, 15, 6, False, False, 0.0)

    st = Status(Ingest(UdpSource("127.0.0.1", 0)), enabled=False)
    for _ in range(5000):
        st.update(P())
    assert len(st.ms) == 300 and st.frames == 5000


# ----------------------------------------------------------------------------- 8. impossible readings

def test_impossible_readings_are_gated_like_missing_ones(tiny_run):
    from udp_edge.poser import Poser, SensorFrame
    from udp_edge.synthesis import synthesize

    s = synthesize(load_motion(SAMPLE).slice(0, 40))
    bad_d = s.dist.copy()
    bad_d[20:, 0, 4] = bad_d[20:, 4, 0] = -5.0
    bad_d[20:, 1, 3] = bad_d[20:, 3, 1] = 1e9
    bad_a, bad_o = s.acc.copy(), s.ori.copy()
    bad_a[25:, 2] = 1e6
    bad_o[30:, 5] *= 3.0  # not a rotation (det 27)
    miss_d, miss_a, miss_o = bad_d.copy(), bad_a.copy(), bad_o.copy()
    miss_d[20:, 0, 4] = miss_d[20:, 4, 0] = miss_d[20:, 1, 3] = miss_d[20:, 3, 1] = np.nan
    miss_a[25:, 2] = np.nan
    miss_o[30:, 5] = np.nan
    p1, p2 = Poser.load(tiny_run["model_dir"]), Poser.load(tiny_run["model_dir"])
    for t in range(40):
        a = p1.push(SensorFrame(bad_a[t], bad_o[t], bad_d[t], None, t / 60))
        b = p2.push(SensorFrame(miss_a[t], miss_o[t], miss_d[t], None, t / 60))
        np.testing.assert_allclose(a.joints, b.joints, atol=1e-9)
        want = (2 if t >= 20 else 0) + (1 if t >= 25 else 0) + (1 if t >= 30 else 0)
        assert a.quality.rejected_readings == want and b.quality.rejected_readings == 0
        assert a.quality.tags_valid == b.quality.tags_valid


def test_push_rejects_malformed_frames_with_the_field_named(tiny_run):
    from udp_edge.poser import Poser, SensorFrame

    p = Poser.load(tiny_run["model_dir"])
    ok = (np.zeros((6, 3)), np.broadcast_to(np.eye(3), (6, 3, 3)).copy(), np.ones((6, 6)) - np.eye(6))
    assert p.push(SensorFrame(ok[0].tolist(), ok[1].tolist(), ok[2].tolist(), None, 0.0)) is not None  # lists work
    with pytest.raises(ValueError, match=r"^SensorFrame.acc: expected shape \(6, 3\), got \(5, 3\)$"):
        p.push(SensorFrame(np.zeros((5, 3)), ok[1], ok[2], None, 1 / 60))
    with pytest.raises(ValueError, match=r"^SensorFrame.ori: expected shape \(6, 3, 3\), got \(6, 9\)$"):
        p.push(SensorFrame(ok[0], np.zeros((6, 9)), ok[2], None, 1 / 60))
    with pytest.raises(ValueError, match=r"^SensorFrame.dist: expected numbers"):
        p.push(SensorFrame(ok[0], ok[1], [["a"] * 6] * 6, None, 1 / 60))
    with pytest.raises(ValueError, match=r"^SensorFrame.mask: expected shape \(6, 6\), got \(15,\)$"):
        p.push(SensorFrame(ok[0], ok[1], ok[2], np.ones(15, bool), 1 / 60))
    with pytest.raises(ValueError, match=r"^SensorFrame.t: expected a finite timestamp, got nan$"):
        p.push(SensorFrame(*ok, None, float("nan")))
    with pytest.raises(ValueError, match=r"^SensorFrame.t: -1.000000 s is not after the previous frame's 0.000000 s$"):
        p.push(SensorFrame(*ok, None, -1.0))
    assert p.push(SensorFrame(*ok, None, 1 / 60)).frame == 1  # the stream is intact after refused frames


# ----------------------------------------------------------------------------- 9. existing files, appended sessions

def test_record_refuses_an_existing_file_and_appended_sessions_all_replay(tiny_run, motion, tmp_path):
    cap = tmp_path / "s.udpcap"
    r = cli("simulate", SAMPLE, "--to", f"file:{cap}", "--seconds", "1")
    assert r.returncode == 0, r.stderr
    before = cap.read_bytes()
    r = cli("simulate", SAMPLE, "--to", f"file:{cap}", "--seconds", "1")
    assert r.returncode == 2 and "file exists" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert cap.read_bytes() == before
    r = cli("stream", "--replay", cap, "--model", tiny_run["model_dir"], "--record", cap, "--quiet")
    assert r.returncode == 2 and "--record" in r.stderr and "file exists" in r.stderr
    r = cli("simulate", SAMPLE, "--to", f"file:{cap}", "--seconds", "1.5", "--seed", "3", "--append")
    assert r.returncode == 0, r.stderr
    j = tmp_path / "both.jsonl"
    r = cli("stream", "--replay", cap, "--model", tiny_run["model_dir"], "--jsonl", j, "--quiet")
    assert r.returncode == 0, r.stderr
    assert "holds 2 sessions" in r.stderr
    lines = _jsonl(j)
    reprimed = [i for i, x in enumerate(lines) if x["quality"]["reprimed"]]
    assert len(reprimed) == 1 and lines[reprimed[0]]["t"] > 2.5  # the second session starts after the gap
    first, second = reprimed[0], len(lines) - reprimed[0]
    assert 58 <= first <= 64 and 88 <= second <= 95  # 1 s and 1.5 s: each session whole
    r = cli("simulate", SAMPLE, "--to", f"file:{cap}", "--seconds", "1", "--overwrite")
    assert r.returncode == 0 and len(read_capture_file(cap)[0]) < len(read_capture_file(cap)[0]) + 1
    from udp_edge.recording import capture_sessions
    assert len(capture_sessions(read_capture_file(cap)[0])) == 1


def test_legacy_appended_capture_is_split_into_sessions(motion):
    from udp_edge.recording import capture_sessions

    a = [(int(t * 1e9), b) for t, b in simulate_bytes(motion, SimConfig(seconds=1.0, seed=1))]
    b = [(int(t * 1e9), b) for t, b in simulate_bytes(motion, SimConfig(seconds=0.5, seed=2))]
    sess = capture_sessions(a + b)  # no markers: an old file appended to, its time starts again at 0
    assert [len(s.records) for s in sess] == [len(a), len(b)]


# ----------------------------------------------------------------------------- 11. loss column in wire order

@pytest.mark.parametrize("loss", [0.0, 0.02])
def test_sequence_numbers_follow_the_wire_and_loss_is_right(motion, loss):
    pk = simulate_packets(motion, SimConfig(seconds=4.0, seed=7, loss=loss, jitter_ms=0.0))
    for k in range(6):  # without jitter, arrival order is send order: seq strictly increases per tag
        seqs = [p.seq for _, p in pk if p.tag == k]
        assert all((b - a) & 0xFFFF >= 1 for a, b in zip(seqs, seqs[1:]))
    dec = pc.Decoder()
    for _, p in simulate_packets(motion, SimConfig(seconds=4.0, seed=7, loss=loss)):
        dec.feed(pc.encode(p))
    for k, c in dec.stats.tags.items():
        rate = c.lost / (c.received + c.lost)
        assert c.lost >= 0 and (rate == 0.0 if loss == 0 else 0.005 < rate < 0.045), (k, rate)


# ----------------------------------------------------------------------------- 6. bad inputs: one line, exit 2

@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, tiny_run):
    import hashlib
    import shutil

    d = tmp_path_factory.mktemp("bad")
    write_simulated_capture(d / "ok.udpcap", simulate_bytes(load_motion(SAMPLE), SimConfig(seconds=0.5, seed=1)))
    (d / "empty.npz").write_bytes(b"")
    (d / "header_only.udpcap").write_bytes(pc.CAPTURE_MAGIC)
    (d / "garbage.bvh").write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n}\n"
                                   "MOTION\nFrames: 1\nFrame Time: 0.01\nfoo bar baz\n")
    (d / "notcap.udpcap").write_text("hello\n")
    (d / "adir").mkdir()
    m = d / "model"
    shutil.copytree(tiny_run["model_dir"], m)
    man = json.loads((m / "manifest.json").read_text())
    g = next(iter(man["graphs"]))
    (m / g).write_bytes((m / g).read_bytes()[:1000])  # truncated, and its hash made to match
    man["graphs"][g]["sha256"] = hashlib.sha256((m / g).read_bytes()).hexdigest()
    (m / "manifest.json").write_text(json.dumps(man))
    return d


BAD = [  # (argv with {d} for the fixture folder and {m} for the tiny model, what the one line must name)
    (["stream", "--replay", "{d}/ok.udpcap", "--jsonl", "{d}/adir", "--model", "{m}"], "--jsonl {d}/adir: is a directory"),
    (["stream", "--replay", "{d}/ok.udpcap", "--record", "{d}/adir", "--model", "{m}"], "--record {d}/adir: is a directory"),
    (["simulate", str(SAMPLE), "--to", "file:{d}/adir"], "--to file: {d}/adir: is a directory"),
    (["stream", "--replay", "{d}/ok.udpcap", "--npz", "{d}/nofolder/x.npz", "--model", "{m}"], "folder {d}/nofolder does not exist"),
    (["simulate", "{d}/empty.npz", "--to", "file:{d}/x.udpcap"], "{d}/empty.npz: not a readable npz"),
    (["render", "{d}/empty.npz", "--out", "{d}/x.gif"], "{d}/empty.npz: not a readable npz"),
    (["stream", "--replay", "{d}/ok.udpcap", "--model", "{d}/model"], "onnxruntime cannot load this graph"),
    (["stream", "--replay", "{d}/ok.udpcap", "--vmc", "127.0.0.1:99999", "--model", "{m}"], "--vmc: port 99999: expected 0..65535"),
    (["stream", "--udp", "127.0.0.1:99999", "--model", "{m}"], "--udp: port 99999: expected 0..65535"),
    (["simulate", str(SAMPLE), "--to", "file:{d}/l.udpcap", "--loss", "2"], "--loss: expected a packet-loss probability"),
    (["simulate", str(SAMPLE), "--to", "file:{d}/r.udpcap", "--rate-imu", "0"], "--rate-imu: expected a rate > 0 Hz, got 0.0"),
    (["stream", "--replay", "{d}/ok.udpcap", "--seconds", "-1", "--model", "{m}"], "--seconds: expected a number > 0, got -1.0"),
    (["stream", "--replay", "{d}/ok.udpcap", "--frames", "-5", "--model", "{m}"], "--frames: expected a whole number > 0, got -5"),
    (["stream", "--replay", "{d}/ok.udpcap", "--uwb-noise", "-1", "--model", "{m}"], "noise scale '-1': expected a finite number >= 0"),
    (["stream", "--replay", "{d}/ok.udpcap", "--uwb-noise", "nan", "--model", "{m}"], "noise scale 'nan': expected a finite number >= 0"),
    (["stream", "--replay", "{d}/ok.udpcap", "--replay-speed", "-1", "--model", "{m}"], "--replay-speed: expected a positive factor"),
    (["stream", "--replay", "{d}/header_only.udpcap", "--model", "{m}"], "{d}/header_only.udpcap: capture holds no records"),
    (["stream", "--replay", "{d}/notcap.udpcap", "--model", "{m}"], "{d}/notcap.udpcap: not a udp-edge capture"),
    (["render", "{d}/garbage.bvh", "--out", "{d}/g.gif"], "{d}/garbage.bvh: "),
]


@pytest.mark.parametrize("argv,want", BAD, ids=[f"{a[0]}-{w.split(':')[0][-24:]}" for a, w in BAD])
def test_bad_input_is_one_line_and_exit_2(bad_files, tiny_run, argv, want):
    fmt = lambda x: x.format(d=bad_files, m=tiny_run["model_dir"])  # noqa: E731
    r = cli(*map(fmt, argv), timeout=60)
    err = r.stderr.strip()
    assert r.returncode == 2 and "Traceback" not in err, err
    assert len(err.splitlines()) == 1 and fmt(want) in err, err


def test_unresolvable_vmc_host_is_one_line(monkeypatch, capsys, bad_files, tiny_run):
    """In process, with the resolver patched: the test sends no DNS query anywhere."""
    from udp_edge import cli

    def fail(*a, **k):
        raise socket.gaierror(-2, "Name or service not known")

    monkeypatch.setattr(socket, "getaddrinfo", fail)
    code = cli.main(["stream", "--replay", str(bad_files / "ok.udpcap"), "--model", str(tiny_run["model_dir"]),
                     "--vmc", "no-such-host.invalid:39539", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err == ("udp-edge stream: error: --vmc: cannot resolve host 'no-such-host.invalid' "
                                 "(Name or service not known)")


# ----------------------------------------------------------------------------- outputs checked first, sinks independent

def test_bad_output_path_is_found_before_streaming(tiny_run, bad_files, tmp_path):
    ok = tmp_path / "ok.bvh"
    r = cli("stream", "--replay", bad_files / "ok.udpcap", "--model", tiny_run["model_dir"], "--npz",
            tmp_path / "nofolder" / "x.npz", "--bvh", ok, "--quiet", timeout=60)
    assert r.returncode == 2 and "--npz" in r.stderr and "does not exist" in r.stderr
    assert not ok.exists()  # nothing was opened before every path was checked


def test_a_failing_output_is_reported_once_and_the_others_go_on(capsys):
    from udp_edge.pose import Quality
    from udp_edge.stream import Status, _Sink

    class Flaky:
        def __init__(self):
            self.n = 0

        def write(self, pose):
            self.n += 1
            if self.n >= 3:
                raise OSError(28, "No space left on device")

        def close(self):
            pass

    class Keep:
        def __init__(self):
            self.poses = []

        def write(self, pose):
            self.poses.append(pose)

        def close(self):
            pass

    class P:
        compute_ms = 1.0
        quality = Quality(True, False, 15, 6, False, False, 0.0)

    src = UdpSource("127.0.0.1", 0)
    st = Status(Ingest(src), enabled=False)
    flaky, keep = Flaky(), Keep()
    sinks = [_Sink("--npz", flaky, st), _Sink("--jsonl", keep, st)]
    for _ in range(10):
        for s in sinks:
            s.write(P())
    src.close()
    assert flaky.n == 3 and len(keep.poses) == 10  # the failed one stops, the other never misses a pose
    assert [s.close() for s in sinks] == [False, True]
    err = capsys.readouterr().err
    assert err.count("--npz: output failed") == 1 and "No space left on device" in err


def test_stream_without_any_output_says_so(tiny_run, bad_files):
    r = cli("stream", "--replay", bad_files / "ok.udpcap", "--model", tiny_run["model_dir"], "--quiet", timeout=60)
    assert r.returncode == 0 and "no output given" in r.stderr and "poses are computed and dropped" in r.stderr


def test_a_live_stream_piped_into_head_ends_when_head_does(tiny_run):
    """``udp-edge stream --udp … --jsonl - | head -n 3``: a real sender, a real stream process and a reader that
    closes the pipe after three lines. The stream ends by itself (it ran on with no output left, forever with a
    live input), exit 0, without a BrokenPipeError or a traceback; a reader's going is no output failure."""
    port = _free_udp_port()
    live = subprocess.Popen([*CLI, "stream", "--udp", f"127.0.0.1:{port}", "--model", str(tiny_run["model_dir"]),
                             "--jsonl", "-", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sender = None
    try:
        _wait_bound(port, live)
        sender = subprocess.Popen([*CLI, "simulate", SAMPLE, "--to", f"udp://127.0.0.1:{port}", "--seconds", "15"], cwd=ROOT,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        lines = [json.loads(live.stdout.readline()) for _ in range(3)]
        assert [x["frame"] for x in lines] == [0, 1, 2]
        live.stdout.close()  # head exits
        errs = []
        reader = threading.Thread(target=lambda: errs.append(live.stderr.read()), daemon=True)
        reader.start()
        live.wait(timeout=30)  # a stream that runs on after its last output is gone fails here
        reader.join(10)
        err = errs[0]
        assert sender.poll() is None  # the stream ended while packets were still coming, not at their end
    finally:
        for p in (live, sender):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
    assert live.returncode == 0, err
    assert "--jsonl: the reader of stdout closed it; this output ends here" in err
    assert "every output of this input has ended: stopping it" in err
    assert "Traceback" not in err and "BrokenPipeError" not in err and "output failed" not in err


def test_an_output_naming_the_capture_it_replays_is_refused_and_the_capture_survives(tmp_path):
    """``stream --replay take.udpcap --jsonl take.udpcap`` emptied the recording it read (a real process here);
    now every file named twice is refused before anything is opened, through links too."""
    cap = tmp_path / "take.udpcap"
    assert cli("simulate", SAMPLE, "--to", f"file:{cap}", "--seconds", "0.5").returncode == 0
    before = cap.read_bytes()
    r = cli("stream", "--replay", cap, "--jsonl", cap, "--quiet")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"udp-edge stream: error: --replay and --jsonl name the same file {cap}: the output would destroy the "
        "capture being replayed; give each its own file"]
    r = cli("calibrate", "--replay", cap, "--out", cap)
    assert r.returncode == 2 and "--replay and --out name the same file" in r.stderr
    assert cap.read_bytes() == before


def test_files_named_twice_across_options_links_and_suits(tmp_path):
    import os

    from udp_edge.stream import StreamConfig, check_distinct_files

    d = tmp_path
    (d / "take.udpcap").write_bytes(b"x")
    os.link(d / "take.udpcap", d / "hard.udpcap")
    (d / "soft.udpcap").symlink_to(d / "take.udpcap")

    def refused(*configs):
        try:
            check_distinct_files(list(configs), suit_label=len(configs) > 1)
        except ValueError as e:
            return str(e)
        return None

    cap = str(d / "take.udpcap")
    assert refused(StreamConfig(replay=cap, record=str(d / "hard.udpcap"), append=True)).startswith("--replay and --record")
    assert refused(StreamConfig(replay=cap, npz=str(d / "soft.udpcap"))).startswith("--replay and --npz")
    rel = os.path.relpath(d / "o.bvh")  # a relative and an absolute path to a file not yet there
    assert refused(StreamConfig(replay=cap, bvh=rel, jsonl=str(d / "o.bvh"))).endswith(
        "two outputs would write over each other; give each its own file")
    assert refused(StreamConfig(replay=cap, jsonl=str(d / "a")), StreamConfig(replay=cap, jsonl=str(d / "a"))).startswith(
        "--jsonl (suit 1) and --jsonl (suit 2) name the same file")
    assert refused(StreamConfig(replay=cap, calibration=str(d / "c.json")), StreamConfig(replay=cap, calibration=str(d / "c.json"))) \
        .endswith("each suit's resets would write over the other's calibration; give each its own file")
    # what may share a file: two suits replaying one capture, and stdout named by both
    assert refused(StreamConfig(replay=cap, jsonl="-"), StreamConfig(replay=str(d / "hard.udpcap"), jsonl="-")) is None


def test_a_capture_that_fills_the_disk_ends_there_and_the_stream_goes_on(motion, tmp_path):
    """Live UDP on loopback into an Ingest recording a capture; after 300 records its file's writes fail as a
    full disk's do (ENOSPC). The failure is said once, the capture ends with every record before it (a reader
    that is not the writer reads them), and the frames keep coming. It ended the whole stream, unnamed."""
    src = UdpSource("127.0.0.1", 0)
    cap = tmp_path / "full.udpcap"
    ing = Ingest(src, record=cap)

    class FullDisk:  # the capture's file object: writes fail once the disk is "full"
        def __init__(self, f, room):
            self.f, self.room = f, room

        def write(self, b):
            if self.room <= 0:
                raise OSError(28, "No space left on device")
            self.room -= 1
            return self.f.write(b)

        def __getattr__(self, k):
            return getattr(self.f, k)

    ing.recorder._f = FullDisk(ing.recorder._f, 300)
    events = simulate_bytes(motion, SimConfig(seconds=2.0, seed=3))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    th = threading.Thread(target=_send_paced, args=(tx, src.address, events))
    th.start()
    frames_before = frames_after = 0
    end = time.monotonic() + 2.0 + 1.5
    while time.monotonic() < end:
        got = len(ing.poll())
        if ing.recorder is not None:
            frames_before += got
        else:
            frames_after += got
        time.sleep(0.01)
    th.join()
    ing.close()
    said = [e for e in ing.events if e.startswith("--record")]
    assert said == [f"--record {cap}: cannot write (No space left on device): the capture ends after 300 records, "
                    "the stream goes on"]
    assert isinstance(ing.record_error, OSError) and ing.recorder is None
    assert frames_before > 0 and frames_after > 60  # a second and more of poses after the disk filled
    raw, _ = read_capture_file(cap)
    assert len(raw) == 1 + 300 and raw[1][1] == events[0][1]  # the session marker, then the records as they came


def test_a_capture_that_cannot_be_started_names_record(monkeypatch, tmp_path):
    import udp_edge.ingest as ingest_mod

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ingest_mod, "CaptureWriter", full)
    src = UdpSource("127.0.0.1", 0)
    try:
        with pytest.raises(ingest_mod.IngestError, match=r"^--record .*x\.udpcap: cannot write the capture \(No space left on device\)$"):
            Ingest(src, record=tmp_path / "x.udpcap")
    finally:
        src.close()
