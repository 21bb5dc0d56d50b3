"""Pose outputs: JSON lines, SMPL npz (AMASS keys), BVH, and the VMC protocol over OSC.

Every writer has ``write(pose)`` and ``close()``; file writers stream (JSONL) or write whole on close
(npz, BVH), so Ctrl-C in ``udp-edge stream`` still flushes everything.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .bvh import write_bvh
from .motion import Motion, save_motion
from .rotations import matrix_to_quaternion

# SMPL joint -> Unity humanoid bone (VMC /VMC/Ext/Bone/Pos names). Hands 22/23 have no humanoid bone.
UNITY_BONES = {
    0: "Hips", 1: "LeftUpperLeg", 2: "RightUpperLeg", 3: "Spine", 4: "LeftLowerLeg", 5: "RightLowerLeg", 6: "Chest",
    7: "LeftFoot", 8: "RightFoot", 9: "UpperChest", 10: "LeftToes", 11: "RightToes", 12: "Neck", 13: "LeftShoulder",
    14: "RightShoulder", 15: "Head", 16: "LeftUpperArm", 17: "RightUpperArm", 18: "LeftLowerArm", 19: "RightLowerArm",
    20: "LeftHand", 21: "RightHand",
}


def to_unity(pos: np.ndarray, quat_wxyz: np.ndarray):
    """Right-handed y-up (SMPL) -> Unity's left-handed y-up: mirror x; (w, x, y, z) -> (x, −y, −z, w) order xyzw."""
    p = pos * np.array([-1.0, 1.0, 1.0])
    w, x, y, z = np.moveaxis(quat_wxyz, -1, 0)
    return p, np.stack([x, -y, -z, w], -1)


class JsonlWriter:
    def __init__(self, path):
        self._f = sys.stdout if str(path) == "-" else open(path, "w")

    def write(self, pose) -> None:
        q = pose.quality
        rec = {"t": round(pose.timestamp, 6), "frame": pose.frame, "translation": np.round(pose.translation, 5).tolist(),
               "local_rot_quat_wxyz": np.round(matrix_to_quaternion(pose.local_rot), 6).tolist(),
               "joints": np.round(pose.joints, 5).tolist(), "compute_ms": round(pose.compute_ms, 3),
               "quality": {k: (v.item() if hasattr(v, "item") else v) for k, v in vars(q).items()}}
        self._f.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        self._f.flush()
        if self._f is not sys.stdout:
            self._f.close()


class _Collect:
    def __init__(self, path):
        self.path = Path(path)
        self.rot, self.trans = [], []

    def write(self, pose) -> None:
        self.rot.append(pose.local_rot)
        self.trans.append(pose.translation)

    def motion(self) -> Motion | None:
        return Motion(np.stack(self.rot), np.stack(self.trans), 60.0, self.path.stem) if self.rot else None


class NpzWriter(_Collect):
    def close(self) -> None:
        m = self.motion()
        if m is not None:
            save_motion(self.path, m)


class BvhWriter(_Collect):
    def close(self) -> None:
        m = self.motion()
        if m is not None:
            write_bvh(self.path, m.local_rot, m.root_pos, 60.0)


class VmcSender:
    """VMC over OSC (python-osc, ``vmc`` extra). Bundles stay under ``mtu`` bytes."""

    def __init__(self, host: str = "127.0.0.1", port: int = 39539, mtu: int = 1400):
        try:
            from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
            from pythonosc.osc_message_builder import OscMessageBuilder
            from pythonosc.udp_client import SimpleUDPClient
        except ImportError as e:  # pragma: no cover
            raise RuntimeError("VMC output needs python-osc: pip install 'udp-edge[vmc]'") from e
        self._B, self._M, self._now = OscBundleBuilder, OscMessageBuilder, IMMEDIATELY
        self.client = SimpleUDPClient(host, port)
        self.mtu = mtu
        self.sent_bundles = 0

    def _msg(self, addr, args):
        m = self._M(address=addr)
        for a in args:
            m.add_arg(a)
        return m.build()

    def write(self, pose) -> None:
        quat = matrix_to_quaternion(pose.local_rot)
        msgs = []
        p, q = to_unity(pose.translation, quat[0])
        msgs.append(self._msg("/VMC/Ext/Root/Pos", ["root", *map(float, p), *map(float, q)]))
        _, qs = to_unity(np.zeros((24, 3)), quat)
        for j, name in UNITY_BONES.items():
            if j == 0:
                continue
            msgs.append(self._msg("/VMC/Ext/Bone/Pos", [name, 0.0, 0.0, 0.0, *map(float, qs[j])]))
        msgs.append(self._msg("/VMC/Ext/OK", [1]))
        msgs.append(self._msg("/VMC/Ext/T", [float(pose.timestamp)]))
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
