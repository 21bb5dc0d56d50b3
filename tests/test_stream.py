"""udp-edge stream: each input path, every output's round trip, one-line errors."""
import json
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import ROOT, cli
from udp_edge.motion import load_motion

SAMPLE = ROOT / "udp_edge" / "data" / "sample_motion.npz"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    f = tmp_path_factory.mktemp("cap") / "sim.udpcap"
    r = cli("simulate", str(SAMPLE), "--to", f"file:{f}", "--seconds", "2")
    assert r.returncode == 0, r.stderr
    return f


def test_stream_replay_all_outputs_and_vmc(tiny_run, capture, tmp_path):
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer

    bones, roots, oks = [], [], []
    disp = Dispatcher()
    disp.map("/VMC/Ext/Bone/Pos", lambda a, *v: bones.append(v))
    disp.map("/VMC/Ext/Root/Pos", lambda a, *v: roots.append(v))
    disp.map("/VMC/Ext/OK", lambda a, *v: oks.append(v))
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), disp)
    port = server.server_address[1]
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    out = {k: tmp_path / f"o.{k}" for k in ("jsonl", "npz", "bvh", "udpcap")}
    r = cli("stream", "--replay", str(capture), "--model", str(tiny_run["model_dir"]), "--jsonl", str(out["jsonl"]),
             "--npz", str(out["npz"]), "--bvh", str(out["bvh"]), "--record", str(out["udpcap"]), "--vmc",
             f"127.0.0.1:{port}")
    time.sleep(0.3)
    server.shutdown()
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in out["jsonl"].read_text().splitlines()]
    n = len(lines)
    assert 115 <= n <= 121
    assert {"t", "frame", "translation", "local_rot_quat_wxyz", "joints", "quality"} <= set(lines[0])
    assert len(lines[0]["local_rot_quat_wxyz"]) == 24 and len(lines[0]["joints"]) == 24
    d = np.load(out["npz"])
    assert d["poses"].shape == (n, 156) and d["trans"].shape == (n, 3) and str(d["gender"]) == "neutral"
    assert float(d["mocap_framerate"]) == 60.0 and d["betas"].shape == (16,)
    # BVH read back reproduces the npz poses
    a, b = load_motion(out["npz"]), load_motion(out["bvh"])
    from udp_edge.rotations import angle_between_rotations
    assert np.degrees(angle_between_rotations(a.local_rot, b.local_rot)).max() < 0.01
    np.testing.assert_allclose(a.root_pos, b.root_pos, atol=1e-5)
    # the raw bytes were recorded losslessly
    from udp_edge.recording import read_capture_file
    assert b"".join(x for _, x in read_capture_file(out["udpcap"])[0]) == b"".join(x for _, x in read_capture_file(capture)[0])
    # VMC: every humanoid bone of every frame decoded (values: test_app_outputs.py), Hips left-handed (x mirrored)
    names = {v[0] for v in bones}
    assert len(names) == 22 and {"Hips", "LeftUpperArm", "RightLowerLeg", "Head", "UpperChest"} <= names
    assert len(bones) == 22 * n and len(roots) == n and len(oks) == n
    hips = [v for v in bones if v[0] == "Hips"]
    np.testing.assert_allclose(hips[-1][1], -lines[-1]["translation"][0], atol=1e-4)
    q = np.array([v[4:8] for v in bones])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-4)


def test_stream_udp_loopback(tiny_run, tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    j = tmp_path / "u.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "udp_edge", "stream", "--udp", f"127.0.0.1:{port}", "--model",
                          str(tiny_run["model_dir"]), "--jsonl", str(j), "--frames", "60", "--quiet"], cwd=ROOT,
                         stderr=subprocess.PIPE, text=True)
    from udp_edge.ingest import wait_for_udp_listener

    assert wait_for_udp_listener(port, alive=lambda: p.poll() is None)
    time.sleep(0.3)
    r = cli("simulate", str(SAMPLE), "--to", f"udp://127.0.0.1:{port}", "--seconds", "2")
    assert r.returncode == 0
    p.wait(timeout=60)
    assert p.returncode == 0, p.stderr.read()
    assert len(j.read_text().splitlines()) == 60


def test_stream_serial_port_on_pty(tiny_run, tmp_path):
    sim = subprocess.Popen([sys.executable, "-m", "udp_edge", "simulate", str(SAMPLE), "--to", "pty", "--seconds", "2",
                            "--start-delay", "4.0"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    path = sim.stdout.readline().strip()[5:]
    j = tmp_path / "p.jsonl"
    r = cli("stream", "--port", path, "--model", str(tiny_run["model_dir"]), "--jsonl", str(j), "--frames", "60",
             "--quiet")
    sim.wait(timeout=30)
    assert r.returncode == 0, r.stderr
    assert len(j.read_text().splitlines()) == 60


def test_stream_errors(tiny_run, capture, tmp_path):
    r = cli("stream", "--port", "/dev/ttyNOPE9")
    assert r.returncode == 2 and r.stderr.strip() == "udp-edge stream: error: serial port /dev/ttyNOPE9: no such device (is the hub plugged in?)"
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    r = cli("stream", "--udp", f"127.0.0.1:{busy.getsockname()[1]}")
    busy.close()
    assert r.returncode == 2 and "port busy" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = cli("stream", "--replay", str(capture), "--model", str(tmp_path / "nomodel"))
    assert r.returncode == 2 and r.stderr.strip().endswith("model directory does not exist")
    cut = tmp_path / "cut.udpcap"
    cut.write_bytes(capture.read_bytes()[:-7])
    j = tmp_path / "cut.jsonl"
    r = cli("stream", "--replay", str(cut), "--model", str(tiny_run["model_dir"]), "--jsonl", str(j))
    assert r.returncode == 2 and "capture is truncated after" in r.stderr and "replayed up to the cut" in r.stderr
    assert len(j.read_text().splitlines()) > 100  # everything before the cut was still processed
    r = cli("stream", "--jsonl", str(tmp_path / "none.jsonl"))  # no input at all (several are allowed: suits)
    assert r.returncode == 2 and "give exactly one input" in r.stderr
    r = cli("stream", "--replay", str(capture), "--model", str(tiny_run["model_dir"]), "--uwb-noise", "loud")
    assert r.returncode == 2 and "noise preset 'loud'" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_vmc_bundles_stay_under_the_mtu():
    from udp_edge.outputs import VmcSender
    from udp_edge.pose import Pose, Quality

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(1.0)
    s = VmcSender("127.0.0.1", rx.getsockname()[1], mtu=1400)
    q = Quality(True, False, 15, 6, False, False, 0.0)
    pose = Pose(np.broadcast_to(np.eye(3), (24, 3, 3)), np.array([0.1, 0.9, 0.2]), np.zeros((24, 3)),
                np.zeros((6, 3)), 1.0, 1.0, 0, q)
    s.write(pose)
    sizes = []
    try:
        while True:
            sizes.append(len(rx.recv(65535)))
    except socket.timeout:
        pass
    assert len(sizes) == s.sent_bundles >= 2 and max(sizes) <= 1400


def test_ctrl_c_flushes_every_output(tiny_run, capture, tmp_path):
    import signal

    out = {k: tmp_path / f"c.{k}" for k in ("jsonl", "npz", "bvh")}
    p = subprocess.Popen([sys.executable, "-m", "udp_edge", "stream", "--replay", str(capture), "--replay-speed", "1",
                          "--model", str(tiny_run["model_dir"]), "--jsonl", str(out["jsonl"]), "--npz", str(out["npz"]),
                          "--bvh", str(out["bvh"]), "--quiet"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    # at least 10 poses in (the JSONL is line-buffered; a 1-frame BVH is no motion)
    while time.monotonic() < deadline and (not out["jsonl"].exists() or out["jsonl"].read_text().count("\n") < 10):
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    p.wait(timeout=30)
    assert p.returncode == 130, p.stderr.read()
    n = len(out["jsonl"].read_text().splitlines())
    assert 0 < n < 118  # stopped early ...
    d = np.load(out["npz"])
    assert d["poses"].shape == (n, 156)  # ... and every output holds all frames seen
    assert len(load_motion(out["bvh"], fps=None)) == n


def test_two_suits_in_one_process_equal_two_processes(tiny_run, tmp_path):
    """Two --replay inputs with their own --jsonl (paired by order): each file holds the poses a one-input
    run of that capture gives (≤ 1e-4 m; the streams run batched through push_many); outputs given a wrong
    number of times are refused with one line."""
    import json

    caps = []
    for k, secs in enumerate(("2", "3")):
        c = tmp_path / f"s{k}.udpcap"
        r = cli("simulate", str(SAMPLE), "--to", f"file:{c}", "--seconds", secs, "--seed", str(k))
        assert r.returncode == 0, r.stderr
        caps.append(c)
    both = [tmp_path / "a.jsonl", tmp_path / "b.jsonl"]
    r = cli("stream", "--replay", caps[0], "--jsonl", both[0], "--replay", caps[1], "--jsonl", both[1],
            "--model", tiny_run["model_dir"], "--quiet")
    assert r.returncode == 0, r.stderr
    assert "suit 1: " in r.stderr and "suit 2: " in r.stderr
    for cap, out in zip(caps, both):
        alone = tmp_path / f"alone_{cap.stem}.jsonl"
        r = cli("stream", "--replay", cap, "--jsonl", alone, "--model", tiny_run["model_dir"], "--quiet")
        assert r.returncode == 0, r.stderr
        a = [json.loads(x) for x in out.read_text().splitlines()]
        b = [json.loads(x) for x in alone.read_text().splitlines()]
        assert len(a) == len(b) > 100
        assert np.abs(np.array([x["joints"] for x in a]) - np.array([x["joints"] for x in b])).max() <= 1e-4
        assert [x["frame"] for x in a] == [x["frame"] for x in b]
    r = cli("stream", "--replay", caps[0], "--replay", caps[1], "--jsonl", both[0], "--model", tiny_run["model_dir"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "--jsonl: given 1 time(s) for 2 input(s)" in r.stderr
    # a headset belongs to one suit: one --hmd-vmc port per suit (one port for two would be bound twice)
    r = cli("stream", "--replay", caps[0], "--replay", caps[1], "--hmd-vmc", "127.0.0.1:0", "--model", tiny_run["model_dir"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--hmd-vmc: given 1 time(s) for 2 input(s)" in r.stderr


def test_stream_passes_the_refinement_settings(capture, tmp_path):
    """``stream --refine-temporal / --refine-prior`` reach the packaged model's stream: the manifest's values
    given explicitly give the default's poses, other values other poses, and a bad value argparse's usage and one error line."""
    def poses(*flags):
        j = tmp_path / f"r{len(list(tmp_path.iterdir()))}.jsonl"
        r = cli("stream", "--replay", str(capture), "--jsonl", str(j), "--quiet", *flags)
        assert r.returncode == 0, r.stderr
        return np.array([x["local_rot_quat_wxyz"] for x in map(json.loads, j.read_text().splitlines())])

    g = json.loads((ROOT / "udp_edge" / "models" / "default" / "manifest.json").read_text())["guidance"]
    base = poses()
    explicit = poses("--refine-temporal", str(g["refine_temporal_deg"]), "--refine-prior", str(g["refine_prior_deg"]))
    np.testing.assert_array_equal(explicit, base)
    for flags in (("--refine-temporal", "off"), ("--refine-prior", "5")):
        other = poses(*flags)
        assert other.shape == base.shape
        # each setting moves the poses (by far more than the 1e-6 of the JSON's rounding)
        assert np.abs(np.abs((other * base).sum(-1)) - 1).max() > 1e-5, flags
    r = cli("stream", "--replay", str(capture), "--refine-prior", "0")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
        "udp-edge stream: error: argument --refine-prior: expected degrees > 0, got '0'"), r.stderr
