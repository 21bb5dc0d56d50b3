"""Pose outputs: JSON lines, SMPL npz (AMASS keys), BVH, and the VMC protocol over OSC.

Every writer has ``write(pose)`` and ``close()``. What each file holds if the process dies:

* JSONL: written and flushed line by line; complete up to the last pose after any signal or kill -9.
* BVH: streamed; rows are written and the header's frame count patched every ``flush_s`` (1 s), so after
  kill -9 it is a valid BVH of the poses up to the last second; complete after close.
* npz: rewritten atomically (temporary file + rename) every ``checkpoint_s`` (10 s, or 5 % of the
  session's length once that is longer, so a long session does not spend its time rewriting) in a
  worker thread, and on close; after kill -9 it holds the poses up to the last checkpoint, never a torn file.

``udp-edge stream`` closes every writer on Ctrl-C, SIGTERM and SIGHUP, so all of them are complete then.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .bvh import bvh_hierarchy, bvh_names, bvh_rows, bvh_scale
from .jsonio import dumps_json
from .motion import save_pose_npz
from .rotations import matrix_to_quaternion, quaternion_to_matrix
from .skeleton import REST_OFFSETS

# SMPL joint -> Unity humanoid bone (VMC /VMC/Ext/Bone/Pos names). Hands 22/23 have no humanoid bone.
UNITY_BONES = {
    0: "Hips", 1: "LeftUpperLeg", 2: "RightUpperLeg", 3: "Spine", 4: "LeftLowerLeg", 5: "RightLowerLeg", 6: "Chest",
    7: "LeftFoot", 8: "RightFoot", 9: "UpperChest", 10: "LeftToes", 11: "RightToes", 12: "Neck", 13: "LeftShoulder",
    14: "RightShoulder", 15: "Head", 16: "LeftUpperArm", 17: "RightUpperArm", 18: "LeftLowerArm", 19: "RightLowerArm",
    20: "LeftHand", 21: "RightHand",
}


def to_unity(pos: np.ndarray, quat_wxyz: np.ndarray):
    """Right-handed y-up (SMPL, +z forward, +x the body's left) -> Unity's left-handed y-up (+z forward,
    +x right): mirror x, so a body facing +z faces +z as a Unity avatar does; ``(w, x, y, z)`` ->
    ``(x, −y, −z, w)``. (Mirroring z, as SlimeVR does for its own frame, would turn the avatar round.)"""
    p = pos * np.array([-1.0, 1.0, 1.0])
    w, x, y, z = np.moveaxis(quat_wxyz, -1, 0)
    return p, np.stack([x, -y, -z, w], -1)


def from_unity(pos: np.ndarray, quat_wxyz_unity: np.ndarray):
    """Inverse of :func:`to_unity`: Unity's left-handed y-up position and ``(w, x, y, z)`` quaternion (of
    Unity's ``(x, y, z, w)`` reordered) -> the SDK's right-handed y-up position and ``(w, x, y, z)``."""
    p = np.asarray(pos, float) * np.array([-1.0, 1.0, 1.0])
    w, x, y, z = np.moveaxis(np.asarray(quat_wxyz_unity, float), -1, 0)
    return p, np.stack([w, x, -y, -z], -1)


class JsonlWriter:
    """One JSON object per pose and line (``path`` or ``-`` for stdout): ``t``, ``frame``, ``translation``,
    ``local_rot_quat_wxyz (24, 4)``, ``joints (24, 3)``, ``compute_ms``, ``quality``; NaN written as null.

    Rounded to what the measurements support, so a line stays ~2 kB at 60 Hz: times to 1 µs, positions
    (``translation``, ``joints``, metres) to 10 µm, quaternion components to 1e-6, ``compute_ms`` to 1 µs.
    Each line reaches the file (or the pipe) when it is written, so a reader following it sees every pose.
    """

    def __init__(self, path):
        self._f = sys.stdout if str(path) == "-" else open(path, "w", buffering=1)  # line-buffered
        self.reader_gone = False  # stdout's reader closed the pipe (``| head``): the normal end of this output

    def write(self, pose) -> None:
        q = pose.quality
        rec = {"t": round(pose.timestamp, 6), "frame": pose.frame, "translation": np.round(pose.translation, 5).tolist(),
               "local_rot_quat_wxyz": np.round(matrix_to_quaternion(pose.local_rot), 6).tolist(),
               "joints": np.round(pose.joints, 5).tolist(), "compute_ms": round(pose.compute_ms, 3),
               "quality": vars(q)}
        try:
            self._f.write(dumps_json(rec) + "\n")  # numpy values made plain; a NaN uwb_residual_m written as null
            if self._f is sys.stdout:
                self._f.flush()
        except BrokenPipeError:
            if self._f is not sys.stdout:
                raise
            self.reader_gone = True
            # What is still buffered can never be written: stdout goes to devnull, so the interpreter's own
            # flush at exit does not print a BrokenPipeError either (Python's docs, "Note on SIGPIPE").
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, sys.stdout.fileno())
            os.close(null)
            raise

    def close(self) -> None:
        if self.reader_gone:
            return
        self._f.flush()
        if self._f is not sys.stdout:
            self._f.close()


class _Frames:
    """Growing ``poses (N, 72)`` axis-angle and ``trans (N, 3)`` (600 B a frame; amortised doubling: no
    per-frame list of arrays, and a snapshot ``[:n]`` stays valid while later frames are added)."""

    def __init__(self):
        self.poses, self.trans, self.n = np.empty((1024, 72)), np.empty((1024, 3)), 0

    def add(self, pose) -> None:
        if self.n == len(self.poses):
            self.poses = np.concatenate([self.poses, np.empty_like(self.poses)])
            self.trans = np.concatenate([self.trans, np.empty_like(self.trans)])
        self.poses[self.n], self.trans[self.n] = pose.axis_angle, pose.translation
        self.n += 1


class NpzWriter:
    """An AMASS npz of the poses (:func:`udp_edge.motion.save_pose_npz`), checkpointed atomically while
    streaming (module docstring) and complete on :meth:`close`."""

    def __init__(self, path, checkpoint_s: float = 10.0, fps: float = 60.0):
        self.path, self.checkpoint_s, self.fps = Path(path), checkpoint_s, fps
        if self.path.exists() and not self.path.is_file():  # os.replace would put the npz in the device's place
            raise ValueError(f"{self.path}: not a regular file; an npz is written to a file and moved into place")
        self._frames = _Frames()
        self._t0 = self._last = time.monotonic()
        self._worker: threading.Thread | None = None
        self.checkpoints = self.failed_checkpoints = 0
        self.error: Exception | None = None  # the last failed checkpoint's (``udp-edge stream`` reports it)

    def write(self, pose) -> None:
        self._frames.add(pose)
        now = time.monotonic()
        if now - self._last >= max(self.checkpoint_s, 0.05 * (now - self._t0)) and not self._busy():
            self._last = now
            f = self._frames
            self._worker = threading.Thread(target=self._save_guarded, args=(f.poses, f.trans, f.n), daemon=True,
                                            name="udp-edge-npz-checkpoint")
            self._worker.start()

    def _busy(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    def _save_guarded(self, poses, trans, n) -> None:
        try:
            self._save(poses, trans, n)
        except OSError as e:  # the stream goes on; the next checkpoint or close tries again
            self.error = e
            self.failed_checkpoints += 1

    def _save(self, poses, trans, n) -> None:
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "wb") as fh:
            save_pose_npz(fh, poses[:n], trans[:n], self.fps)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)  # atomic: readers see the old or the new file, never half of one
        self.checkpoints += 1

    def close(self) -> None:
        if self._worker is not None:
            self._worker.join()
        if self._frames.n:  # a failure here raises: the file is not complete
            self._save(self._frames.poses, self._frames.trans, self._frames.n)


class BvhWriter:
    """BVH of the SMPL-24 hierarchy with this body's rest ``offsets``, in ``units`` ``m`` or ``cm`` (what Maya and
    MotionBuilder expect) with ``names`` ``smpl`` or ``mixamo`` (``mixamorig:Hips``, ..., which Mixamo-rigged
    characters and retargeting add-ons map without setup); streamed, its frame count patched every ``flush_s``."""

    _COUNT_WIDTH = 12  # "Frames: " then the count, space-padded so it can be patched in place

    def __init__(self, path, flush_s: float = 1.0, fps: float = 60.0, offsets: np.ndarray = REST_OFFSETS,
                 units: str = "m", names: str = "smpl"):
        self.path, self.flush_s = Path(path), flush_s
        self._scale = bvh_scale(units)
        hierarchy = bvh_hierarchy(offsets, names=bvh_names(names), scale=self._scale)
        self._f = open(self.path, "w")
        self._f.write("\n".join(hierarchy + ["MOTION"]) + "\n")
        self._count_at = self._f.tell() + len("Frames: ")
        self._f.write(f"Frames: {0:<{self._COUNT_WIDTH}d}\nFrame Time: {1.0 / fps:.8f}\n")
        self._f.flush()
        self._rot, self._trans = [], []
        self.frames = 0
        self._last = time.monotonic()

    def write(self, pose) -> None:
        self._rot.append(pose.local_rot)
        self._trans.append(pose.translation)
        if time.monotonic() - self._last >= self.flush_s:
            self._flush()

    def _flush(self) -> None:
        self._last = time.monotonic()
        if not self._rot:
            return
        self._f.write(bvh_rows(np.stack(self._rot), np.stack(self._trans) * self._scale))
        self.frames += len(self._rot)
        self._rot, self._trans = [], []
        self._f.flush()  # rows first, then the count that declares them
        end = self._f.tell()
        self._f.seek(self._count_at)
        self._f.write(f"{self.frames:<{self._COUNT_WIDTH}d}")
        self._f.seek(end)
        self._f.flush()

    def close(self) -> None:
        if self._f.closed:
            return
        self._flush()
        os.fsync(self._f.fileno())
        self._f.close()
        if self.frames == 0:
            self.path.unlink(missing_ok=True)  # no poses: no BVH (a 0-frame BVH is not a motion)


class _OscSender:
    """OSC over UDP (python-osc, ``vmc`` extra): bundles of messages kept under ``mtu`` bytes."""

    def __init__(self, host: str, port: int, flag: str, mtu: int):
        try:
            from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
            from pythonosc.osc_message_builder import OscMessageBuilder
            from pythonosc.udp_client import SimpleUDPClient
        except ImportError as e:
            raise RuntimeError(f"{flag} needs python-osc: pip install 'udp-edge[vmc]'") from e
        from .ingest import check_port, resolve_host

        check_port(port, flag)
        self._B, self._M, self._now = OscBundleBuilder, OscMessageBuilder, IMMEDIATELY
        self.client = SimpleUDPClient(resolve_host(host, port, flag), port)
        self.mtu = mtu
        self.sent_bundles = 0

    def _msg(self, addr, args):
        m = self._M(address=addr)
        for a in args:
            m.add_arg(a)
        return m.build()

    def _send_all(self, msgs) -> None:
        bundle, size = self._B(self._now), 16
        for m in msgs:
            if size + m.size + 4 > self.mtu:
                self._send(bundle)
                bundle, size = self._B(self._now), 16
            bundle.add_content(m)
            size += m.size + 4
        self._send(bundle)

    def _send(self, b) -> None:
        self.client.send(b.build())
        self.sent_bundles += 1

    def close(self) -> None:
        pass


class VmcSender(_OscSender):
    """VMC (Performer -> Marionette, port 39539) as VirtualMotionCapture sends it, so a receiver that copies
    bone positions (EVMC4U's default) and one that applies rotations only both get a standing avatar.

    Per pose, in bundles under ``mtu`` bytes: ``/VMC/Ext/Root/Pos`` the identity at the world origin (the
    floor under the tracking space), then ``/VMC/Ext/Bone/Pos`` for every humanoid bone *including Hips*
    with its **local** transform in Unity's frame: Hips' position is the pelvis in the world (so the feet
    stand on y = 0 as the model places them) and its rotation the body's orientation; every other bone's
    position is this body's rest offset from its parent (``offsets (24, 3)``: the Poser's skeleton) and its
    rotation the SMPL local rotation. SMPL's rest pose is a T-pose with identity rotations and +z forward,
    as a VRM-normalised avatar's, so the rotations need no per-bone retargeting. Then ``/VMC/Ext/OK 1`` and
    ``/VMC/Ext/T`` (the pose's time).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 39539, mtu: int = 1400,
                 offsets: np.ndarray = REST_OFFSETS):
        super().__init__(host, port, "--vmc", mtu)
        self._rest, _ = to_unity(np.asarray(offsets, dtype=np.float64), np.zeros((24, 4)))

    def write(self, pose) -> None:
        p, q = to_unity(pose.translation, matrix_to_quaternion(pose.local_rot))
        msgs = [self._msg("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])]
        for j, name in UNITY_BONES.items():
            pos = p if j == 0 else self._rest[j]
            msgs.append(self._msg("/VMC/Ext/Bone/Pos", [name, *map(float, pos), *map(float, q[j])]))
        msgs.append(self._msg("/VMC/Ext/OK", [1]))
        msgs.append(self._msg("/VMC/Ext/T", [float(pose.timestamp)]))
        self._send_all(msgs)


# VRChat OSC trackers (https://docs.vrchat.com/docs/osc-trackers): up to 8 body trackers, the same set a
# SlimeVR full-body setup gives (hip, chest, feet, knees, elbows), each at the SMPL joint it is worn on.
VRCHAT_TRACKERS = {1: 0, 2: 9, 3: 7, 4: 8, 5: 4, 6: 5, 7: 18, 8: 19}
VRCHAT_HEAD = 15


def unity_euler_zxy(quat_xyzw: np.ndarray) -> np.ndarray:
    """Unity Euler angles (degrees, ``(..., 3)`` as x, y, z) of Unity quaternions ``(..., 4)`` xyzw.

    Unity (and VRChat's tracker ``/rotation``) applies z, then x, then y about the world axes:
    ``R = Ry(y) · Rx(x) · Rz(z)``.
    """
    R = quaternion_to_matrix(np.concatenate([quat_xyzw[..., 3:], quat_xyzw[..., :3]], -1))
    x = np.arcsin(np.clip(-R[..., 1, 2], -1.0, 1.0))
    y = np.arctan2(R[..., 0, 2], R[..., 2, 2])
    z = np.arctan2(R[..., 1, 0], R[..., 1, 1])
    return np.rad2deg(np.stack([x, y, z], -1))


class VrchatSender(_OscSender):
    """VRChat OSC trackers (VRChat listens on 127.0.0.1:9000): ``/tracking/trackers/1..8/position`` and
    ``/rotation`` for :data:`VRCHAT_TRACKERS`, and ``/tracking/trackers/head/…`` so VRChat aligns the
    trackers with the headset. Positions in metres and rotations as Unity Euler degrees
    (:func:`unity_euler_zxy`), world frame converted to Unity's; at most ``max_hz`` bundles a second
    (VRChat reads trackers at up to 60 Hz; poses in between are skipped, never queued)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 9000, max_hz: float = 60.0, mtu: int = 1400):
        super().__init__(host, port, "--vrchat", mtu)
        self.min_dt = 1.0 / max_hz
        self._last_t: float | None = None
        self.skipped = 0

    def write(self, pose) -> None:
        t = float(pose.timestamp)
        if self._last_t is not None and 0.0 <= t - self._last_t < self.min_dt - 1e-6:
            self.skipped += 1
            return
        self._last_t = t
        p, q = to_unity(pose.joints, matrix_to_quaternion(pose.global_rot))
        eul = unity_euler_zxy(q)
        msgs = []
        for name, j in [*VRCHAT_TRACKERS.items(), ("head", VRCHAT_HEAD)]:
            msgs.append(self._msg(f"/tracking/trackers/{name}/position", list(map(float, p[j]))))
            msgs.append(self._msg(f"/tracking/trackers/{name}/rotation", list(map(float, eul[j]))))
        self._send_all(msgs)
