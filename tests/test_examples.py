"""Every example runs (with the tiny model where it needs one)."""
import subprocess
import sys
import time

from conftest import ROOT


def _run(args, cwd):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_replay_to_bvh_npz(tiny_run, tmp_path):
    r = _run([str(ROOT / "examples/replay_to_bvh_npz.py"), "--out", str(tmp_path / "take"), "--model",
              str(tiny_run["model_dir"])], tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "take.npz").is_file() and (tmp_path / "take.bvh").is_file()


def test_embed_poser(tiny_run, tmp_path):
    r = _run([str(ROOT / "examples/embed_poser.py"), "--seconds", "1", "--model", str(tiny_run["model_dir"])], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "60 frames, worst compute" in r.stdout


def test_stream_to_vmc(tiny_run, tmp_path):
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer
    import threading

    got, roots = [], []
    d = Dispatcher()
    d.map("/VMC/Ext/Bone/Pos", lambda a, *v: got.append(v[0]))
    d.map("/VMC/Ext/Root/Pos", lambda a, *v: roots.append(time.monotonic()))
    srv = ThreadingOSCUDPServer(("127.0.0.1", 0), d)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    r = _run([str(ROOT / "examples/stream_to_vmc.py"), "--vmc", f"127.0.0.1:{srv.server_address[1]}", "--seconds",
              "0.5", "--model", str(tiny_run["model_dir"])], tmp_path)
    srv.shutdown()
    assert r.returncode == 0, r.stderr
    assert len(got) == 22 * 30 and {"Hips", "LeftHand"} <= set(got)
    assert roots[-1] - roots[0] > 0.35  # paced at 60 Hz: 30 poses over half a second, not a burst


def test_custom_placement(tmp_path):
    r = _run([str(ROOT / "examples/custom_placement.py"), "--out", str(tmp_path / "m.json")], tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "m.json").is_file() and "(yours)" in r.stdout


def test_two_suits(tiny_run, tmp_path):
    r = _run([str(ROOT / "examples/two_suits.py"), "--seconds", "1", "--model", str(tiny_run["model_dir"])], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "60 ticks for 2 people" in r.stdout and r.stdout.count("person 1: head y") == 2


def test_vr_headset_anchoring(tmp_path):
    """The packaged model: the pelvis stays within a few cm of the truth, through a second without tracking."""
    import re

    r = _run([str(ROOT / "examples/vr_headset_anchoring.py"), "--seconds", "3", "--lose", "1,2"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "LOST" in r.stdout and "anchored 120 frames" in r.stdout
    med = float(re.search(r"pelvis error median ([\d.]+) cm", r.stdout).group(1))
    assert med < 15.0, r.stdout
