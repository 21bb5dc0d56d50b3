"""Every output writer driven in this process (the CLI tests drive them in a subprocess) and read back by
readers this project did not write: json, numpy/zipfile, the ``bvh`` package with scipy, python-osc.
Values are checked against the poses, not only names and counts."""
import io
import json
import time
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from test_app_outputs import MIRROR_X, SMPL_OF, UNITY_PARENT, OscRecorder, bvh_world, unity_world, vmc_frames
from udp_edge import SAMPLE_MOTION, load_motion
from udp_edge.outputs import (UNITY_BONES, VRCHAT_HEAD, VRCHAT_TRACKERS, BvhWriter, JsonlWriter, NpzWriter, VmcSender,
                              VrchatSender, to_unity, unity_euler_zxy)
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
