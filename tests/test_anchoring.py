"""Headset anchoring: a VR headset's pose pins the body's translation and gives the head's orientation;
when it is lost the body neither jumps nor stops; evaluate measures what it buys (TE)."""
import json

import numpy as np
import pytest

from conftest import MOCAP, cli
from udp_edge import SAMPLE_MOTION, Poser, SensorFrame, load_motion, synthesize
from udp_edge.anchoring import HeadsetAnchor
from udp_edge.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def walk():
    m = load_motion(SAMPLE_MOTION).slice(0, 360)
    g, j = m.fk()
    return m, synthesize(m, noise=None), j[:, 15], g[:, 15]


def _run(s, head=None, lost=(), ori_head=None):
    p = Poser.load()
    out, p.offsets = [], []
    for i in range(len(s.acc)):
        ori = s.ori[i] if ori_head is None else np.concatenate([s.ori[i][:4], ori_head[None], s.ori[i][5:]])
        hp = None if head is None or i in lost else (head[0][i], head[1][i])
        out.append(p.push(SensorFrame(s.acc[i], ori, s.dist[i], s.mask[i], i / 60, hp)))
        p.offsets.append(np.zeros(3) if p.anchor.offset is None else p.anchor.offset.copy())
    return p, out


def test_headset_pins_the_head_and_keeps_the_pose(walk):
    """With the headset the head joint is on it every frame, the body's shape (joints relative to the pelvis)
    is the unanchored one exactly, and the head tag's orientation is not used."""
    m, s, head_pos, head_rot = walk
    _, free = _run(s)
    p, held = _run(s, (head_pos, head_rot))
    err = np.array([np.linalg.norm(q.joints[15] - head_pos[i]) for i, q in enumerate(held)])
    assert err.max() < 1e-9 and p.anchor.anchored_frames == len(held)
    for a, b in zip(free, held):
        np.testing.assert_allclose(b.joints - b.translation, a.joints - a.translation, atol=1e-9)
        np.testing.assert_allclose(b.sensors - b.joints[:1], a.sensors - a.joints[:1], atol=1e-9)
    # a head tag 90° off changes nothing while the headset gives the head's orientation
    wrong = s.ori[0][4] @ axis_angle_to_matrix(np.array([0.0, np.pi / 2, 0.0]))
    _, held_wrong = _run(s, (head_pos, head_rot), ori_head=wrong)
    for a, b in zip(held, held_wrong):
        np.testing.assert_allclose(a.local_rot, b.local_rot, atol=1e-12)


def test_losing_the_headset_keeps_the_offset_and_recovers(walk):
    """Lost for 2 s (frames 130-249): when it goes the body moves on as the model moves it (its step between
    frames is the unanchored model's, within 1 cm: no jump), the offset is held and counted; when it returns
    the body glides back (its offset moves ≤ 1 m/s) and is on the headset again within 1 s."""
    m, s, head_pos, head_rot = walk
    lost = set(range(130, 250))
    _, free = _run(s)
    p, out = _run(s, (head_pos, head_rot), lost=lost)
    step = lambda seq: np.linalg.norm(np.diff(np.array([q.translation for q in seq]), axis=0), axis=-1)  # noqa: E731
    s_held, s_free = step(out), step(free)
    assert np.all(s_held[129:249] <= s_free[129:249] + 1e-9)  # lost: the body moves exactly as the model's
    d_off = np.linalg.norm(np.diff(np.array(p.offsets), axis=0), axis=-1)
    assert np.all(d_off[129:249] == 0)  # lost: the offset is held
    assert d_off[249] > 0 and d_off[249:249 + 20].max() <= 1.0 / 60 + 1e-9  # gliding back at ≤ 1 m/s
    err = np.array([np.linalg.norm(q.joints[15] - head_pos[i]) for i, q in enumerate(out)])
    assert err[310:].max() < 1e-9 and err[249] > 0.01 and p.anchor.lost_frames == 0 and p.anchor.anchored_frames == 360 - 120
    a = HeadsetAnchor()
    a.update(np.zeros(3), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(a.update(np.zeros(3), None), [1.0, 2.0, 3.0])
    assert a.lost_frames == 1
    np.testing.assert_array_equal(a.update(np.zeros(3), np.full(3, np.nan)), [1.0, 2.0, 3.0])  # NaN: lost too


def test_bad_head_pose_is_named(walk):
    _, s, head_pos, head_rot = walk
    p = Poser.load()
    with pytest.raises(ValueError, match="SensorFrame.head_pose: expected"):
        p.push(SensorFrame(s.acc[0], s.ori[0], s.dist[0], None, 0.0, (head_pos[0][:2], head_rot[0])))
    with pytest.raises(ValueError, match="not a rotation"):
        p.push(SensorFrame(s.acc[0], s.ori[0], s.dist[0], None, 0.0, (head_pos[0], 2 * head_rot[0])))


def test_evaluate_with_a_headset_cuts_the_drift(tmp_path):
    """``evaluate --headset`` (0.5 cm, 1° noise) on a Daz take: TE@2m far below the tags-only run, the pose
    (root-aligned JPE) unchanged within 0.1 cm."""
    clip = MOCAP / "atelier_cmu_daz/08/08_02.bvh.xz"
    res = {}
    for name, extra in (("tags", []), ("headset", ["--headset"])):
        j = tmp_path / f"{name}.json"
        r = cli("evaluate", str(clip), "--index-csv", str(MOCAP / "index.csv"), "--json", str(j), *extra, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        res[name] = json.loads(j.read_text())["overall"]
    assert res["headset"]["TE2_m"] < 0.5 * res["tags"]["TE2_m"], res
    assert abs(res["headset"]["JPE_cm"] - res["tags"]["JPE_cm"]) < 0.1


def test_stream_takes_the_headset_pose_over_vmc(tmp_path):
    """``stream --hmd-vmc``: a VMC sender (python-osc) sends /VMC/Ext/Hmd/Pos in Unity's frame at 60 Hz; every
    pose the stream writes while it does has its head joint at that position in the SDK frame (x mirrored),
    moved by --hmd-offset in the head frame."""
    import re
    import threading
    import time

    from pythonosc.udp_client import SimpleUDPClient

    from conftest import start_stream

    cap = tmp_path / "s.udpcap"
    r = cli("simulate", str(SAMPLE_MOTION), "--to", f"file:{cap}", "--seconds", "3")
    assert r.returncode == 0, r.stderr
    j = tmp_path / "p.jsonl"
    proc, line = start_stream("--replay", cap, "--replay-speed", "1", "--hmd-vmc", "127.0.0.1:0", "--hmd-offset",
                              "0,-0.1,0", "--jsonl", j, until="/VMC/Ext/Hmd/Pos on")
    stop = threading.Event()
    try:
        port = int(re.search(r"on 127\.0\.0\.1:(\d+)", line).group(1))
        osc = SimpleUDPClient("127.0.0.1", port)

        def send():
            while not stop.is_set():  # Unity frame: x mirrored; rotation identity (x, y, z, w)
                osc.send_message("/VMC/Ext/Hmd/Pos", ["hmd", -0.3, 1.7, 2.0, 0.0, 0.0, 0.0, 1.0])
                time.sleep(1 / 60)

        threading.Thread(target=send, daemon=True).start()
        err = proc.communicate(timeout=60)[1]
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    heads = np.array([json.loads(x)["joints"][15] for x in j.read_text().splitlines()])
    assert len(heads) > 150
    pinned = np.linalg.norm(heads - [0.3, 1.6, 2.0], axis=-1) < 2e-5  # JSONL rounds to 10 µm
    assert pinned[60:].all(), np.nonzero(~pinned)[0][:10]


def _wait(cond, what, timeout=5.0):
    import time

    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_headset_messages_that_are_no_pose_are_refused_said_once_and_counted():
    """A broken VMC sender (a real python-osc client on loopback): wrong arguments, a string, NaN, a zero or
    stretched quaternion are refused, not taken and not raised in the server thread (that printed a traceback).
    The first is said, all are counted, and the last good pose is kept; a quaternion within 0.1 of unit length
    is normalised."""
    from pythonosc.udp_client import SimpleUDPClient

    from udp_edge.stream import HmdReceiver

    hmd = HmdReceiver("127.0.0.1", 0, stale_s=60.0)
    try:
        osc = SimpleUDPClient(*hmd.address)
        osc.send_message("/VMC/Ext/Hmd/Pos", ["hmd", -0.3, 1.7, 2.0, 0.0, 0.0, 0.0, 1.05])  # unit to within 0.1
        _wait(lambda: hmd.received == 1, "the good pose")
        good = hmd.pose()
        np.testing.assert_allclose(good[0], [0.3, 1.7, 2.0], atol=1e-6)
        np.testing.assert_allclose(good[1], np.eye(3), atol=1e-6)
        bad = [["hmd", 0.0, 1.6, 0.0], ["hmd", "x", 1.6, 0.0, 0.0, 0.0, 0.0, 1.0], ["hmd", float("nan"), 1.6, 0, 0, 0, 0, 1.0],
               ["hmd", 0.0, 1.6, 0.0, 0.0, 0.0, 0.0, 0.0], ["hmd", 0.0, 1.6, 0.0, 0.0, 0.0, 0.0, 2.0]]
        for args in bad:
            osc.send_message("/VMC/Ext/Hmd/Pos", args)
        osc.send_message("/VMC/Ext/Hmd/Rot", [])  # not an address it takes
        _wait(lambda: hmd.refused_messages == 6, "six refusals")
        said = []
        while not hmd.refused.empty():
            said.append(hmd.refused.get())
        assert said == [
            "--hmd-vmc: /VMC/Ext/Hmd/Pos: expected (serial, px, py, pz, qx, qy, qz, qw) with 7 numbers, got 4 argument(s) "
            "of types str, float, float, float; ignored (further refused ones are counted, not said)",
            "--hmd-vmc: /VMC/Ext/Hmd/Rot: not an address this port takes (expected /VMC/Ext/Hmd/Pos); ignored (further "
            "refused ones are counted, not said)"]
        assert hmd.received == 1 and hmd.pose()[0].tolist() == good[0].tolist()
    finally:
        hmd.close()


def test_control_port_says_every_refused_command():
    from pythonosc.udp_client import SimpleUDPClient

    from udp_edge.stream import ControlServer, ResetQueue

    q = ResetQueue(poser=None)
    ctl = ControlServer("127.0.0.1", 0, [q])
    try:
        osc = SimpleUDPClient(*ctl.address)
        for addr, args in [("/udp_edge/reset/headng", []), ("/udp_edge/reset/heading", 2), ("/udp_edge/reset/heading", 2)]:
            osc.send_message(addr, args)
        _wait(lambda: ctl.refused_messages == 3, "three refusals")
        said = [ctl.refused.get() for _ in range(3)]
        assert said[0] == ("--control: /udp_edge/reset/headng: not an address this port takes (expected "
                           "/udp_edge/reset/heading, /udp_edge/reset/mounting, /udp_edge/reset/full); ignored")
        assert said[1] == said[2] == "--control: /udp_edge/reset/heading 2: expected no argument (every suit) or a suit 1..1; ignored"
        osc.send_message("/udp_edge/reset/heading", 1)
        _wait(lambda: not q._q.empty(), "the good request")
        assert q._q.get() == "heading" and ctl.refused_messages == 3
    finally:
        ctl.close()


def test_osc_listener_on_a_busy_port_names_its_option():
    import socket

    from udp_edge.stream import ControlServer, HmdReceiver

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        port = busy.getsockname()[1]
        for make, flag in [(lambda: HmdReceiver("127.0.0.1", port), "--hmd-vmc"), (lambda: ControlServer("127.0.0.1", port, []), "--control")]:
            with pytest.raises(OSError, match=rf"^{flag} 127\.0\.0\.1:{port}: cannot listen \(Address already in use\)$"):
                make()
    finally:
        busy.close()


def test_stream_config_hmd_offset_that_is_no_xyz_is_one_error(tmp_path):
    """The API path (StreamConfig, no argparse): the same one line as the CLI's."""
    from udp_edge.stream import StreamConfig, run_stream

    cap = tmp_path / "s.udpcap"
    assert cli("simulate", str(SAMPLE_MOTION), "--to", f"file:{cap}", "--seconds", "0.5").returncode == 0
    for bad in ("a,b,c", "0,0", "0,nan,0"):
        with pytest.raises(ValueError, match=rf"^--hmd-offset '{bad}': expected X,Y,Z in metres \(head frame\)$"):
            run_stream(StreamConfig(replay=str(cap), hmd_vmc="127.0.0.1:0", hmd_offset=bad, jsonl=str(tmp_path / "o.jsonl"), quiet=True))
    assert not (tmp_path / "o.jsonl").exists()  # refused before any output is opened
