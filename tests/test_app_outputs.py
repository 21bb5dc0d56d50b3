"""Outputs against receivers and readers this project did not write: python-osc as a VMC Marionette composing
the bones as a Unity avatar does, python-osc as VRChat's tracker input, the ``bvh`` package with scipy's
rotations for BVH, numpy's npz reader for AMASS files."""
import json
import socket
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import ROOT, cli

SAMPLE = ROOT / "udp_edge" / "data" / "sample_motion.npz"

# Unity HumanBodyBones parent of each bone the humanoid needs (Unity's avatar definition, written out here
# rather than taken from the project), and the SMPL joint each one sits on.
UNITY_PARENT = {
    "Hips": None, "Spine": "Hips", "Chest": "Spine", "UpperChest": "Chest", "Neck": "UpperChest", "Head": "Neck",
    "LeftShoulder": "UpperChest", "LeftUpperArm": "LeftShoulder", "LeftLowerArm": "LeftUpperArm", "LeftHand": "LeftLowerArm",
    "RightShoulder": "UpperChest", "RightUpperArm": "RightShoulder", "RightLowerArm": "RightUpperArm",
    "RightHand": "RightLowerArm", "LeftUpperLeg": "Hips", "LeftLowerLeg": "LeftUpperLeg", "LeftFoot": "LeftLowerLeg",
    "LeftToes": "LeftFoot", "RightUpperLeg": "Hips", "RightLowerLeg": "RightUpperLeg", "RightFoot": "RightLowerLeg",
    "RightToes": "RightFoot",
}
SMPL_OF = {"Hips": "pelvis", "Spine": "spine1", "Chest": "spine2", "UpperChest": "spine3", "Neck": "neck", "Head": "head",
           "LeftShoulder": "left_collar", "LeftUpperArm": "left_shoulder", "LeftLowerArm": "left_elbow",
           "LeftHand": "left_wrist", "RightShoulder": "right_collar", "RightUpperArm": "right_shoulder",
           "RightLowerArm": "right_elbow", "RightHand": "right_wrist", "LeftUpperLeg": "left_hip",
           "LeftLowerLeg": "left_knee", "LeftFoot": "left_ankle", "LeftToes": "left_foot", "RightUpperLeg": "right_hip",
           "RightLowerLeg": "right_knee", "RightFoot": "right_ankle", "RightToes": "right_foot"}
FEET = ("left_ankle", "right_ankle", "left_foot", "right_foot")
MIRROR_X = np.diag([-1.0, 1.0, 1.0])  # Unity (left-handed) <-> right-handed, y up, +z forward


class OscRecorder:
    """A python-osc UDP server on loopback that keeps every message with its arrival time."""

    def __init__(self):
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import BlockingOSCUDPServer

        self.msgs: list[tuple[float, str, tuple]] = []
        d = Dispatcher()
        d.set_default_handler(lambda addr, *args: self.msgs.append((time.monotonic(), addr, args)))
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), d)  # one datagram after another: arrival order kept
        # A 4 MB receive buffer, as a real receiver on a busy PC should have: with the default ~200 kB a
        # loaded machine (2 cores, the sender and this thread sharing them) drops whole VMC bundles.
        self.server.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def stop(self):
        time.sleep(0.3)
        self.server.shutdown()
        self.server.server_close()


def bvh_world(path):
    """World joint positions ``{name: (F, 3)}`` of a BVH via the ``bvh`` package and scipy (intrinsic Euler in
    the file's channel order): nothing of udp-edge's own reader or FK."""
    from bvh import Bvh

    with open(path) as f:
        mocap = Bvh(f.read())
    names = mocap.get_joints_names()
    F = mocap.nframes
    rot, pos = {}, {}
    for n in names:
        chans = mocap.joint_channels(n)
        vals = np.array(mocap.frames_joint_channels(n, chans), dtype=float).reshape(F, len(chans))
        order = "".join(c[0] for c in chans if c.endswith("rotation"))
        r = Rotation.from_euler(order.upper(), vals[:, [i for i, c in enumerate(chans) if c.endswith("rotation")]], degrees=True)
        off = np.array(mocap.joint_offset(n), dtype=float)
        parent = mocap.joint_parent(n)
        if parent is None:
            pos[n] = off + vals[:, [chans.index(c) for c in ("Xposition", "Yposition", "Zposition")]]
            rot[n] = r
        else:
            pos[n] = pos[parent.name] + rot[parent.name].apply(np.tile(off, (F, 1)))
            rot[n] = rot[parent.name] * r
    return pos, 1.0 / mocap.frame_time


def unity_world(frames):
    """Compose one frame's received VMC transforms as a Unity receiver does: Root, then each bone's local
    position and rotation under its parent's world transform. Returns ``{bone: world position (3,)}``."""
    out = []
    for root, bones in frames:
        root_p, root_q = np.array(root[1:4]), Rotation.from_quat(root[4:8])
        wp, wr = {}, {}
        for name in UNITY_PARENT:  # parents come first in the table
            p, q = np.array(bones[name][:3]), Rotation.from_quat(bones[name][3:7])
            pp, pr = (root_p, root_q) if UNITY_PARENT[name] is None else (wp[UNITY_PARENT[name]], wr[UNITY_PARENT[name]])
            wp[name], wr[name] = pp + pr.apply(p), pr * q
        out.append(wp)
    return out


def vmc_frames(msgs):
    frames, cur = [], None
    for _, addr, args in msgs:
        if addr == "/VMC/Ext/Root/Pos":
            cur = (args, {})
            frames.append(cur)
        elif addr == "/VMC/Ext/Bone/Pos":
            cur[1][args[0]] = args[1:]
    return frames


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    f = tmp_path_factory.mktemp("cap") / "sim.udpcap"
    r = cli("simulate", str(SAMPLE), "--to", f"file:{f}", "--seconds", "2")
    assert r.returncode == 0, r.stderr
    return f


def test_vmc_as_a_unity_avatar_composes_it_matches_the_bvh(capture, tmp_path):
    """The packaged model, a replay with --vmc and --bvh (paced in real time by default): rebuilding the world
    skeleton from the VMC messages alone, as Unity composes local transforms, gives the BVH's joints within
    1 cm, left is left, Hips is sent, and the feet stand on the floor."""
    rx = OscRecorder()
    bvh_path, jl = tmp_path / "o.bvh", tmp_path / "o.jsonl"
    t0 = time.monotonic()
    r = cli("stream", "--replay", capture, "--vmc", f"127.0.0.1:{rx.port}", "--bvh", bvh_path, "--jsonl", jl, "--quiet")
    rx.stop()
    assert r.returncode == 0, r.stderr
    frames = vmc_frames(rx.msgs)
    n = len(jl.read_text().splitlines())
    assert len(frames) == n > 100
    assert set(frames[0][1]) == set(UNITY_PARENT)  # every humanoid bone, Hips included
    ok = [a for _, addr, a in rx.msgs if addr == "/VMC/Ext/OK"]
    ts = [a[0] for _, addr, a in rx.msgs if addr == "/VMC/Ext/T"]
    assert len(ok) == n and all(a == (1,) for a in ok) and len(ts) == n and np.all(np.diff(ts) > 0)
    # paced: a 2 s capture's poses arrive over ~2 s, not in a burst (the default with a live receiver)
    arrivals = [t for t, addr, _ in rx.msgs if addr == "/VMC/Ext/Root/Pos"]
    assert arrivals[-1] - arrivals[0] > 1.5 and arrivals[0] > t0
    world = unity_world(frames)
    bvh_pos, fps = bvh_world(bvh_path)
    assert fps == pytest.approx(60.0)
    err = [np.linalg.norm(MIRROR_X @ world[i][b] - bvh_pos[SMPL_OF[b]][i]) for i in range(n) for b in UNITY_PARENT]
    assert max(err) < 0.01, max(err)
    # left is the body's left: the LeftHand bone sits at the SMPL left wrist of the JSONL pose
    lines = [json.loads(x) for x in jl.read_text().splitlines()]
    for i in (0, n // 2, n - 1):
        np.testing.assert_allclose(MIRROR_X @ world[i]["LeftHand"], lines[i]["joints"][20], atol=1e-3)
    # the floor is y = 0: the lowest foot joint stands a few cm above it (it is inside the foot; the model's
    # root height is off by a few cm more: 10.3 cm measured with the default orientation-aware guidance, 9 cm
    # before), far from a floor at the pelvis (~0.9 m) or below the feet
    lowest = np.array([min(w[b][1] for b in ("LeftFoot", "RightFoot", "LeftToes", "RightToes")) for w in world])
    assert 0.0 < np.median(lowest) < 0.15, np.median(lowest)


def test_vmc_sender_values_for_a_known_pose():
    """One pose with a bent left elbow: the LeftLowerArm message carries that rotation (x mirrored into Unity)
    and this body's rest offset; the Root is the identity and Hips carries the pelvis."""
    from udp_edge.outputs import VmcSender
    from udp_edge.pose import Pose, Quality
    from udp_edge.rotations import axis_angle_to_matrix
    from udp_edge.skeleton import REST_OFFSETS, forward_kinematics

    rx = OscRecorder()
    rot = np.broadcast_to(np.eye(3), (24, 3, 3)).copy()
    rot[18] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.2]))  # left elbow about +z
    rot[0] = axis_angle_to_matrix(np.array([0.0, 0.7, 0.0]))  # body turned left
    offsets = REST_OFFSETS * 1.1
    _, joints = forward_kinematics(rot, np.array([0.2, 0.95, -0.4]), offsets)
    pose = Pose(rot, np.array([0.2, 0.95, -0.4]), joints, np.zeros((6, 3)), 3.5, 1.0, 0, Quality(True, False, 15, 6, False, False, 0.0))
    s = VmcSender("127.0.0.1", rx.port, offsets=offsets)
    s.write(pose)
    rx.stop()
    (root, bones), = vmc_frames(rx.msgs)
    assert root == ("root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    np.testing.assert_allclose(bones["Hips"][:3], [-0.2, 0.95, -0.4], atol=1e-6)
    np.testing.assert_allclose(bones["LeftLowerArm"][:3], MIRROR_X @ offsets[18], atol=1e-6)
    R_unity = Rotation.from_quat(bones["LeftLowerArm"][3:7]).as_matrix()
    np.testing.assert_allclose(MIRROR_X @ R_unity @ MIRROR_X, rot[18], atol=1e-6)
    np.testing.assert_allclose(MIRROR_X @ Rotation.from_quat(bones["Hips"][3:7]).as_matrix() @ MIRROR_X, rot[0], atol=1e-6)
    np.testing.assert_allclose(Rotation.from_quat(bones["RightLowerArm"][3:7]).as_matrix(), np.eye(3), atol=1e-6)
    assert [a for _, addr, a in rx.msgs if addr == "/VMC/Ext/T"] == [(3.5,)]
    # composed as Unity does, the left wrist lands where the pose has it
    world = unity_world([(root, bones)])[0]
    np.testing.assert_allclose(MIRROR_X @ world["LeftHand"], joints[20], atol=1e-6)


def test_vrchat_trackers_match_the_pose(capture, tmp_path):
    """stream --vrchat to a python-osc receiver: 8 body trackers and the head, positions the pose's joints
    (Unity frame), rotations as Unity Euler angles (z, then x, then y, about world axes) of the joints' world
    rotations; one bundle per pose at 60 Hz."""
    from udp_edge.outputs import VRCHAT_TRACKERS
    from udp_edge.rotations import quaternion_to_matrix
    from udp_edge.skeleton import forward_kinematics

    rx = OscRecorder()
    jl = tmp_path / "v.jsonl"
    r = cli("stream", "--replay", capture, "--vrchat", f"127.0.0.1:{rx.port}", "--jsonl", jl, "--quiet",
            "--replay-speed", "4")
    rx.stop()
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in jl.read_text().splitlines()]
    by = {}
    for _, addr, args in rx.msgs:
        by.setdefault(addr, []).append(args)
    want = {f"/tracking/trackers/{k}/{w}" for k in [*range(1, 9), "head"] for w in ("position", "rotation")}
    assert set(by) == want
    assert all(len(v) == len(lines) for v in by.values())
    joints = np.array([x["joints"] for x in lines])
    q = np.array([x["local_rot_quat_wxyz"] for x in lines])
    glob, _ = forward_kinematics(quaternion_to_matrix(q))
    for k, j in [*VRCHAT_TRACKERS.items(), ("head", 15)]:
        pos = MIRROR_X @ np.array(by[f"/tracking/trackers/{k}/position"]).T
        np.testing.assert_allclose(pos.T, joints[:, j], atol=2e-4)
        eul = np.array(by[f"/tracking/trackers/{k}/rotation"])  # x, y, z degrees
        R = Rotation.from_euler("YXZ", eul[:, [1, 0, 2]], degrees=True).as_matrix()  # Ry·Rx·Rz
        ang = np.degrees(np.arccos(np.clip((np.trace(MIRROR_X @ R @ MIRROR_X @ np.swapaxes(glob[:, j], 1, 2),
                                                     axis1=1, axis2=2) - 1) / 2, -1, 1)))
        assert ang.max() < 0.05, (k, ang.max())
    # trackers that mean what their names say: hip above knees above feet, head on top
    assert np.all(joints[:, 15, 1] > joints[:, 0, 1]) and np.all(joints[:, 0, 1] > joints[:, 7, 1])
    hip_y = np.array(by["/tracking/trackers/1/position"])[:, 1]
    foot_y = np.array(by["/tracking/trackers/3/position"])[:, 1]
    assert np.all(hip_y - foot_y > 0.6)


def test_vrchat_sends_at_most_60_hz():
    from udp_edge.outputs import VrchatSender
    from udp_edge.pose import Pose, Quality
    from udp_edge.skeleton import forward_kinematics

    rx = OscRecorder()
    s = VrchatSender("127.0.0.1", rx.port)
    rot = np.broadcast_to(np.eye(3), (24, 3, 3))
    _, joints = forward_kinematics(rot)
    for i in range(120):  # one second of poses at 120 Hz
        s.write(Pose(rot, joints[0], joints, np.zeros((6, 3)), i / 120, 1.0, i, Quality(True, False, 15, 6, False, False, 0.0)))
    rx.stop()
    assert s.sent_bundles == 60 and s.skipped == 60
    assert len([1 for _, a, _ in rx.msgs if a == "/tracking/trackers/head/position"]) == 60


def test_amass_npz_is_z_up_smplh(tmp_path):
    """save_motion writes what AMASS holds: poses (N, 156), trans, betas (16,), gender, mocap_framerate,
    dmpls (N, 8), in AMASS's z-up world; read with numpy alone, the standing body's up axis is +z and the
    pelvis (trans + J0) is about a standing pelvis' height up; load_motion reads it back exactly."""
    from udp_edge.motion import load_motion, save_motion
    from udp_edge.rotations import angle_between_rotations
    from udp_edge.skeleton import REST_JOINTS

    m = load_motion(SAMPLE)
    f = tmp_path / "walk.npz"
    save_motion(f, m)
    with np.load(f, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    T = len(m)
    assert set(d) == {"poses", "trans", "betas", "gender", "mocap_framerate", "dmpls"}
    assert d["poses"].shape == (T, 156) and d["trans"].shape == (T, 3) and d["betas"].shape == (16,)
    assert d["dmpls"].shape == (T, 8) and str(d["gender"]) == "neutral" and float(d["mocap_framerate"]) == 60.0
    assert np.all(d["poses"][:, 66:][:, [i for i in range(90) if i // 3 not in (0, 15)]] == 0)  # fingers zero
    up = Rotation.from_rotvec(d["poses"][:, :3]).apply([0.0, 1.0, 0.0])  # SMPL's body up, in the world
    assert np.median(up[:, 2]) > 0.95  # +z: standing, not lying down
    pelvis_z = d["trans"][:, 2] + REST_JOINTS[0, 2]  # smplx: the pelvis is at trans + J0
    assert 0.8 < np.median(pelvis_z) < 1.1
    back = load_motion(f)
    assert np.degrees(angle_between_rotations(back.local_rot, m.local_rot)).max() < 1e-4
    np.testing.assert_allclose(back.root_pos, m.root_pos, atol=1e-9)
