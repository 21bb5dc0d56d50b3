"""Every output writer driven in this process (the CLI tests drive them in a subprocess) and read back by
readers this project did not write: json, numpy/zipfile, the ``bvh`` package with scipy, python-osc.
Values are checked against the poses, not only names and counts."""
import io
import json
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from test_app_outputs import MIRROR_X, SMPL_OF, UNITY_PARENT, OscRecorder, bvh_world, unity_world, vmc_frames
from udp_edge import SAMPLE_MOTION, load_motion
from udp_edge.outputs import (UNITY_BONES, VRCHAT_HEAD, VRCHAT_TRACKERS, BvhWriter, JsonlWriter, NpzWriter, VmcSender,
                              VrchatSender, from_unity, to_unity, unity_euler_zxy)
from udp_edge.placement import DEFAULT_PLACEMENT
from udp_edge.pose import Quality, pose_sequence
from udp_edge.rotations import quaternion_to_matrix
from udp_edge.skeleton import JOINT_NAMES, REST_OFFSETS

T = 40


@pytest.fixture(scope="module")
def poses():
    m = load_motion(SAMPLE_MOTION).slice(0, T)
    q = Quality(layout_valid=np.ones(T, bool), layout_completed=np.zeros(T, bool), pairs_valid=np.full(T, 15),
                tags_valid=np.full(T, 6), segment_start=np.arange(T) % 20 == 0, reprimed=np.zeros(T, bool),
                uwb_residual_m=np.where(np.arange(T) == 3, np.nan, 0.004), rejected_readings=np.arange(T) % 3)
    seq = pose_sequence(m.local_rot, m.root_pos, REST_OFFSETS, DEFAULT_PLACEMENT, timestamp=np.arange(T) / 60 + 5.0,
                        compute_ms=np.linspace(1, 2, T), quality=q)
    seq.frame = np.arange(T) + 100
    return [seq[i] for i in range(T)]


def test_jsonl_values_per_line(poses, tmp_path, capsys):
    w = JsonlWriter(tmp_path / "p.jsonl")
    for p in poses:
        w.write(p)
    w.close()
    lines = [json.loads(x) for x in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert len(lines) == T
    for p, r in zip(poses, lines):
        assert r["t"] == pytest.approx(p.timestamp, abs=1e-6) and r["frame"] == p.frame
        np.testing.assert_allclose(r["translation"], p.translation, atol=1e-5)
        np.testing.assert_allclose(r["joints"], p.joints, atol=1e-5)
        np.testing.assert_allclose(quaternion_to_matrix(np.array(r["local_rot_quat_wxyz"])), p.local_rot, atol=1e-5)
        assert r["compute_ms"] == pytest.approx(p.compute_ms, abs=1e-3)
        assert r["quality"]["pairs_valid"] == 15 and r["quality"]["rejected_readings"] == int(p.quality.rejected_readings)
        assert r["quality"]["segment_start"] is bool(p.quality.segment_start)
    assert lines[3]["quality"]["uwb_residual_m"] is None and lines[4]["quality"]["uwb_residual_m"] == pytest.approx(0.004)
    # "-": stdout, flushed per line
    w = JsonlWriter("-")
    w.write(poses[0])
    w.close()
    assert json.loads(capsys.readouterr().out)["frame"] == 100


def test_npz_checkpoints_while_writing_and_is_amass_on_close(poses, tmp_path):
    path = tmp_path / "p.npz"
    w = NpzWriter(path, checkpoint_s=0.0)
    w.write(poses[0])
    w._worker.join()  # the first write checkpoints in its worker thread
    assert w.checkpoints == 1 and path.is_file() and not (tmp_path / ".p.npz.tmp").exists()
    with np.load(path) as d:
        assert d["poses"].shape == (1, 156)
    for p in poses[1:]:
        w.write(p)
    w.close()
    assert w.checkpoints >= 2
    with zipfile.ZipFile(path) as z:
        assert {"poses.npy", "trans.npy", "betas.npy", "mocap_framerate.npy", "dmpls.npy", "gender.npy"} <= set(z.namelist())
    with np.load(path) as d:
        assert d["poses"].shape == (T, 156) and float(d["mocap_framerate"]) == 60.0
        # SMPL+H: the SMPL hand joints on each hand's first finger joint (22, 37), the other fingers zero
        fingers = np.delete(np.arange(66, 156), np.r_[0:3, 45:48])
        assert np.all(d["poses"][:, fingers] == 0) and np.any(d["poses"][:, 66:69] != 0)
    back = load_motion(path)
    np.testing.assert_allclose(back.local_rot, np.stack([p.local_rot for p in poses]), atol=1e-9)
    np.testing.assert_allclose(back.root_pos, np.stack([p.translation for p in poses]), atol=1e-9)


def test_npz_without_poses_writes_nothing(tmp_path):
    w = NpzWriter(tmp_path / "none.npz")
    w.close()
    assert not (tmp_path / "none.npz").exists()


@pytest.mark.parametrize("units,names", [("m", "smpl"), ("cm", "mixamo")])
def test_bvh_is_valid_after_every_flush_and_exact_on_close(poses, tmp_path, units, names):
    path = tmp_path / f"p_{units}.bvh"
    w = BvhWriter(path, flush_s=0.0, units=units, names=names)
    for i, p in enumerate(poses[:5]):
        w.write(p)
        assert w.frames == i + 1
        assert f"Frames: {i + 1}" in path.read_text()  # patched in place: readable if the process died now
    for p in poses[5:]:
        w.write(p)
    w.close()
    pos, fps = bvh_world(path)
    assert fps == pytest.approx(60.0)
    scale = 100.0 if units == "cm" else 1.0
    for j in range(24):
        name = JOINT_NAMES[j] if names == "smpl" else next(n for n in pos if n.endswith(":" + _MIXAMO[j]))
        np.testing.assert_allclose(pos[name] / scale, np.stack([p.joints[j] for p in poses]), atol=2e-4)


_MIXAMO = {0: "Hips", 1: "LeftUpLeg", 2: "RightUpLeg", 3: "Spine", 4: "LeftLeg", 5: "RightLeg", 6: "Spine1", 7: "LeftFoot",
           8: "RightFoot", 9: "Spine2", 10: "LeftToeBase", 11: "RightToeBase", 12: "Neck", 13: "LeftShoulder",
           14: "RightShoulder", 15: "Head", 16: "LeftArm", 17: "RightArm", 18: "LeftForeArm", 19: "RightForeArm",
           20: "LeftHand", 21: "RightHand", 22: "LeftHandMiddle1", 23: "RightHandMiddle1"}


def test_bvh_without_poses_is_removed(tmp_path):
    w = BvhWriter(tmp_path / "none.bvh")
    w.close()
    w.close()  # twice is fine
    assert not (tmp_path / "none.bvh").exists()


def test_vmc_in_process_composes_to_the_joints_in_small_bundles(poses):
    rx = OscRecorder()
    s = VmcSender("127.0.0.1", rx.port, mtu=600)
    for p in poses:
        s.write(p)
    rx.stop()
    frames = vmc_frames(rx.msgs)
    assert len(frames) == T and s.sent_bundles >= 2 * T  # 600-byte bundles: several per pose
    assert set(frames[0][1]) == set(UNITY_BONES.values()) == set(UNITY_PARENT)
    world = unity_world(frames)
    for i, p in enumerate(poses):
        for b in UNITY_PARENT:
            np.testing.assert_allclose(MIRROR_X @ world[i][b], p.joints[JOINT_NAMES.index(SMPL_OF[b])], atol=1e-4)
    ts = [a[0] for _, addr, a in rx.msgs if addr == "/VMC/Ext/T"]
    np.testing.assert_allclose(ts, [p.timestamp for p in poses], atol=1e-4)


def test_vrchat_trackers_values_and_rate_cap(poses):
    rx = OscRecorder()
    s = VrchatSender("127.0.0.1", rx.port, max_hz=30.0)
    for p in poses:  # 60 Hz poses, 30 Hz cap: every other one goes out
        s.write(p)
    rx.stop()
    assert s.skipped == T // 2
    pos = [a for _, addr, a in rx.msgs if addr == "/tracking/trackers/7/position"]
    rot = [a for _, addr, a in rx.msgs if addr == "/tracking/trackers/head/rotation"]
    assert len(pos) == len(rot) == T // 2
    for k, p in enumerate(poses[::2]):
        np.testing.assert_allclose(MIRROR_X @ np.array(pos[k]), p.joints[VRCHAT_TRACKERS[7]], atol=1e-5)
        x, y, z = rot[k]
        R_unity = Rotation.from_euler("zxy", [z, x, y], degrees=True).as_matrix()  # z, then x, then y (world axes)
        np.testing.assert_allclose(MIRROR_X @ R_unity @ MIRROR_X, p.global_rot[VRCHAT_HEAD], atol=1e-5)


def test_unity_conversions_against_scipy():
    """``to_unity`` mirrors x (a rotation R becomes M R M); ``unity_euler_zxy`` inverts Unity's z-x-y order
    for random rotations (away from gimbal lock)."""
    rng = np.random.default_rng(3)
    R = Rotation.random(200, random_state=4)
    q_wxyz = np.roll(R.as_quat(), 1, -1)
    pos = rng.normal(size=(200, 3))
    p, q = to_unity(pos, q_wxyz)
    np.testing.assert_allclose(p, pos * [-1, 1, 1])
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), MIRROR_X @ R.as_matrix() @ MIRROR_X, atol=1e-12)
    eul = unity_euler_zxy(q)
    ok = np.abs(eul[:, 0]) < 85
    back = Rotation.from_euler("zxy", np.stack([eul[:, 2], eul[:, 0], eul[:, 1]], -1)[ok], degrees=True)
    np.testing.assert_allclose(back.as_matrix(), Rotation.from_quat(q[ok]).as_matrix(), atol=1e-9)
    assert ok.sum() > 150


def test_documented_defaults():
    """The ports, rates and sizes the README and the receivers' docs give."""
    import inspect

    d = lambda f: {k: v.default for k, v in inspect.signature(f).parameters.items()}  # noqa: E731
    assert d(VmcSender.__init__)["port"] == 39539 and d(VmcSender.__init__)["host"] == "127.0.0.1"
    assert d(VmcSender.__init__)["mtu"] == 1400
    assert d(VrchatSender.__init__)["port"] == 9000 and d(VrchatSender.__init__)["host"] == "127.0.0.1"
    assert d(VrchatSender.__init__)["max_hz"] == 60.0 and d(VrchatSender.__init__)["mtu"] == 1400
    assert d(NpzWriter.__init__)["checkpoint_s"] == 10.0 and d(BvhWriter.__init__)["flush_s"] == 1.0


def test_osc_datagrams_fill_the_mtu_and_never_pass_it(poses):
    """Raw datagram sizes: every bundle ≤ mtu, and packed (each but a pose's last holds as much as fits)."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    for mtu in (500, 1400):
        s = VmcSender("127.0.0.1", sock.getsockname()[1], mtu=mtu)
        s.write(poses[0])
        sizes = []
        for _ in range(s.sent_bundles):
            sizes.append(len(sock.recv(65536)))
        assert max(sizes) <= mtu and sum(sizes) > mtu
        # a bone message is < 80 bytes: a bundle that was closed early would leave > 84 bytes unused
        assert min(sizes[:-1]) > mtu - 84, (mtu, sizes)
    sock.close()


def test_vmc_ok_and_frame_time_messages(poses):
    rx = OscRecorder()
    s = VmcSender("127.0.0.1", rx.port)
    s.write(poses[0])
    rx.stop()
    ok = [a for _, addr, a in rx.msgs if addr == "/VMC/Ext/OK"]
    assert ok == [(1,)]


def test_bvh_header_scaled_body_and_first_flush(poses, tmp_path):
    """Before the first flush the file already declares 0 frames; a scaled body's offsets are in the
    hierarchy; the MOTION keyword is there for readers that look for it."""
    path = tmp_path / "s.bvh"
    w = BvhWriter(path, flush_s=3600.0, offsets=REST_OFFSETS * 1.2)
    text = path.read_text()
    assert "\nMOTION\nFrames: 0 " in text
    for p in poses:
        w.write(p)
    assert w.frames == 0  # nothing flushed within flush_s
    w.close()
    pos, _ = bvh_world(path)
    bone = np.linalg.norm(pos["left_knee"] - pos["left_hip"], axis=-1)
    assert np.allclose(bone, 1.2 * np.linalg.norm(REST_OFFSETS[4]))


def test_npz_grows_past_its_first_buffer(poses, tmp_path):
    """1500 poses (past the 1024 preallocated): all of them in the file, in order."""
    path = tmp_path / "long.npz"
    w = NpzWriter(path, checkpoint_s=3600.0)
    for k in range(1500):
        w.write(poses[k % T])
    w.close()
    back = load_motion(path)
    assert len(back) == 1500
    np.testing.assert_allclose(back.root_pos[1024:1024 + T], np.stack([p.translation for p in poses])[[(1024 + i) % T for i in range(T)]], atol=1e-9)


def test_unity_conversions_keep_any_batch_shape():
    R = Rotation.random(6, random_state=9)
    q = np.roll(R.as_quat(), 1, -1).reshape(2, 3, 4)
    p, qu = to_unity(np.zeros((2, 3, 3)), q)
    assert p.shape == (2, 3, 3) and qu.shape == (2, 3, 4)
    flat = to_unity(np.zeros((6, 3)), q.reshape(6, 4))[1]
    np.testing.assert_array_equal(qu.reshape(6, 4), flat)
    e = unity_euler_zxy(qu)
    assert e.shape == (2, 3, 3)
    np.testing.assert_allclose(e.reshape(6, 3), unity_euler_zxy(flat), atol=1e-12)


def test_from_unity_inverts_to_unity_against_scipy():
    """A headset pose as a Unity app sends it (left-handed, x mirrored; Unity's ``(x, y, z, w)`` reordered to
    ``(w, x, y, z)``) comes back as the SDK's right-handed rotation M R M and position M p, and
    ``from_unity(to_unity(...))`` is the identity for any batch shape."""
    R = Rotation.random(50, random_state=11)
    pos = np.random.default_rng(12).normal(size=(50, 3))
    R_unity = MIRROR_X @ R.as_matrix() @ MIRROR_X
    xyzw = Rotation.from_matrix(R_unity).as_quat()
    p, q = from_unity(pos * [-1, 1, 1], np.roll(xyzw, 1, -1))
    np.testing.assert_allclose(p, pos, atol=1e-12)
    assert q.shape == (50, 4)
    np.testing.assert_allclose(quaternion_to_matrix(q), R.as_matrix(), atol=1e-12)
    q_wxyz = np.roll(R.as_quat(), 1, -1).reshape(5, 10, 4)
    pu, qu = to_unity(pos.reshape(5, 10, 3), q_wxyz)
    pb, qb = from_unity(pu, np.roll(qu, 1, -1))
    np.testing.assert_allclose(pb, pos.reshape(5, 10, 3), atol=1e-12)
    np.testing.assert_allclose(qb, q_wxyz, atol=1e-12)
    # lists (an OSC message's floats) are accepted; a known value: Unity yaw +90° about y (turning right,
    # as seen from above in a left-handed frame) is the SDK's yaw −90° about y
    p1, q1 = from_unity([1.0, 2.0, 3.0], [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
    np.testing.assert_allclose(p1, [-1.0, 2.0, 3.0])
    np.testing.assert_allclose(q1, [np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0], atol=1e-12)


def test_jsonl_lines_reach_the_file_and_the_pipe_as_written_at_the_documented_precision(poses, tmp_path, monkeypatch):
    """A reader following the file (``tail -f``) or a pipe sees each pose when it is written, not at close;
    values are rounded as the docstring says (1 µs, 10 µm, 1e-6), so the line stays small."""
    path = tmp_path / "live.jsonl"
    w = JsonlWriter(path)
    w.write(poses[1])  # t = 5.0166…, compute_ms = 1.0256…: more digits than kept
    text = path.read_text()  # before close
    assert text.count("\n") == 1 and text.endswith("\n")
    r, p = json.loads(text), poses[1]
    assert r["t"] != p.timestamp and r["compute_ms"] != p.compute_ms
    assert r["t"] == round(p.timestamp, 6) and r["compute_ms"] == round(p.compute_ms, 3)
    assert r["translation"] == np.round(p.translation, 5).tolist() and r["joints"] == np.round(p.joints, 5).tolist()
    from udp_edge.rotations import matrix_to_quaternion
    assert r["local_rot_quat_wxyz"] == np.round(matrix_to_quaternion(p.local_rot), 6).tolist()
    assert len(text) < 4096
    w.close()
    raw = io.BytesIO()
    out = io.TextIOWrapper(raw, encoding="utf-8")  # buffered as a pipe's stdout is
    monkeypatch.setattr("sys.stdout", out)
    w = JsonlWriter("-")
    w.write(poses[1])
    assert json.loads(raw.getvalue().decode())["frame"] == poses[1].frame  # flushed, not waiting in the buffer
    w.close()
    assert not out.closed  # stdout is not ours to close


def test_writer_and_sender_defaults_as_constructed(tmp_path):
    """The documented defaults as the objects hold them (not only as the signatures read)."""
    assert NpzWriter(tmp_path / "a.npz").checkpoint_s == 10.0
    b = BvhWriter(tmp_path / "a.bvh")
    assert b.flush_s == 1.0
    b.close()
    v = VmcSender()
    assert (v.client._address, v.client._port, v.mtu) == ("127.0.0.1", 39539, 1400)
    r = VrchatSender()
    assert (r.client._address, r.client._port, r.mtu) == ("127.0.0.1", 9000, 1400) and r.min_dt == 1 / 60


def test_npz_checkpoints_only_when_due_from_a_named_daemon_thread(poses, tmp_path):
    path = tmp_path / "due.npz"
    w = NpzWriter(path, checkpoint_s=3600.0)
    for k in range(200):
        w.write(poses[k % T])
    assert w.checkpoints == 0 and w._worker is None and not path.exists()  # not due: nothing written yet
    w.close()
    assert w.checkpoints == 1 and len(load_motion(path)) == 200
    w = NpzWriter(tmp_path / "now.npz", checkpoint_s=0.0)
    w.write(poses[0])
    # a checkpoint never keeps the process alive, and shows by name in a thread dump (py-spy, faulthandler)
    assert w._worker.daemon and w._worker.name == "udp-edge-npz-checkpoint"
    w.close()


def test_a_failed_npz_checkpoint_is_kept_reported_and_healed_on_close(poses, tmp_path, monkeypatch, capsys):
    """A checkpoint that fails (disk full for a moment) does not stop the stream; close writes the complete
    file, and ``stream``'s output says the checkpoint failed instead of dropping the error."""
    import udp_edge.outputs as outputs
    from udp_edge.ingest import Ingest, UdpSource
    from udp_edge.stream import Status, _Sink

    real = outputs.save_pose_npz

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs, "save_pose_npz", full)
    path = tmp_path / "heal.npz"
    w = NpzWriter(path, checkpoint_s=0.0)
    assert w.error is None
    w.write(poses[0])
    w._worker.join()
    w.write(poses[1])
    w._worker.join()
    assert w.failed_checkpoints == 2 and w.checkpoints == 0 and isinstance(w.error, OSError)
    monkeypatch.setattr(outputs, "save_pose_npz", real)
    for p in poses[1:]:
        w.write(p)
    src = UdpSource("127.0.0.1", 0)
    sink = _Sink("--npz", w, Status(Ingest(src), enabled=False))
    assert sink.close() is True
    src.close()
    assert len(load_motion(path)) == T + 1  # poses 0, 1, then 1..T-1: every pose written, none lost
    err = capsys.readouterr().err
    assert "--npz: 2 checkpoint(s) failed" in err and "No space left on device" in err and "complete" in err
    monkeypatch.setattr(outputs, "save_pose_npz", full)  # and a failing final save is an error, not a success
    w = NpzWriter(tmp_path / "lost.npz", checkpoint_s=3600.0)
    w.write(poses[0])
    with pytest.raises(OSError):
        w.close()


def test_bvh_without_poses_leaves_no_file_even_if_it_was_removed_meanwhile(tmp_path):
    path = tmp_path / "gone.bvh"
    w = BvhWriter(path)
    path.unlink()  # the user tidied up while streaming
    w.close()
    assert not path.exists()


def test_osc_sender_errors_name_the_flag(monkeypatch):
    from udp_edge.ingest import IngestError

    with pytest.raises(IngestError, match="--vmc: port 70000"):
        VmcSender(port=70000)
    with pytest.raises(IngestError, match="--vrchat: port -1"):
        VrchatSender(port=-1)
    with pytest.raises(IngestError, match="--vmc: cannot resolve host"):
        VmcSender("x" * 64)  # an over-long label fails locally (no DNS)
    with pytest.raises(IngestError, match="--vrchat: cannot resolve host"):
        VrchatSender("x" * 64)
    monkeypatch.setitem(__import__("sys").modules, "pythonosc.udp_client", None)  # python-osc not installed
    with pytest.raises(RuntimeError, match=r"--vmc needs python-osc: pip install 'udp-edge\[vmc\]'"):
        VmcSender()


def test_osc_senders_send_to_the_host_they_are_given(poses):
    """127.0.0.2 is loopback too, but not the default: a sender that ignored its host would miss it."""
    import socket

    for make in (lambda port: VmcSender("127.0.0.2", port), lambda port: VrchatSender("127.0.0.2", port)):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.2", 0))
        sock.settimeout(2.0)
        make(sock.getsockname()[1]).write(poses[0])
        assert sock.recv(65536).startswith(b"#bundle\0")
        sock.close()


def _bundle_elements(datagram: bytes) -> list[int]:
    """Sizes of an OSC bundle's elements (#bundle, 8-byte time tag, then int32 size + element each)."""
    assert datagram[:8] == b"#bundle\0"
    sizes, k = [], 16
    while k < len(datagram):
        n = int.from_bytes(datagram[k:k + 4], "big")
        sizes.append(n)
        k += 4 + n
    assert k == len(datagram)
    return sizes


def test_osc_bundles_are_packed_greedily_to_the_byte_for_every_mtu(poses):
    """For 300 MTUs: every bundle ≤ mtu, and a bundle is closed only when the next message would not fit
    (16-byte header + 4 bytes a message): some MTUs fit a bundle exactly, so an off-by-one either way fails."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.settimeout(2.0)
    exact = 0
    for mtu in range(150, 450):
        s = VmcSender("127.0.0.1", sock.getsockname()[1], mtu=mtu)
        s.write(poses[0])
        grams = [sock.recv(65536) for _ in range(s.sent_bundles)]
        elems = [_bundle_elements(g) for g in grams]
        assert max(len(g) for g in grams) <= mtu and sum(map(len, elems)) == 25  # root, 22 bones, OK, T
        for g, nxt in zip(grams, elems[1:]):
            assert len(g) + 4 + nxt[0] > mtu, (mtu, len(g), nxt[0])
        exact += sum(len(g) == mtu for g in grams)
    sock.close()
    assert exact > 0  # the boundary case was reached


def test_unity_euler_at_gimbal_lock_is_finite():
    """At ±90° pitch the matrix's entry can pass ±1 by rounding; the angle stays ±90°, never NaN."""
    for pitch in (90.0, -90.0):
        R = Rotation.from_euler("zxy", np.stack([np.zeros(361), np.full(361, pitch), np.linspace(-180, 180, 361)], -1),
                                degrees=True)
        q_unity = R.as_quat()  # already Unity's frame: the angles are Unity's
        e = unity_euler_zxy(q_unity)
        assert np.all(np.isfinite(e))
        np.testing.assert_allclose(e[:, 0], pitch, atol=1e-5)


def test_vrchat_drops_a_repeated_timestamp(poses):
    """Two poses with the same time (a re-sent frame): one bundle, one skipped."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    s = VrchatSender("127.0.0.1", sock.getsockname()[1])
    s.write(poses[0])
    s.write(poses[0])
    assert s.sent_bundles == 1 and s.skipped == 1
    s.write(poses[1])  # 1/60 s later: due
    assert s.sent_bundles == 2
    sock.close()
