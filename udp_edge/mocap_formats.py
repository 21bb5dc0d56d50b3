"""Readers for the non-BVH CMU conversions in ``../shared/data/mocap``.

Each returns a :class:`SourceClip`: the source skeleton with per-frame local rotations and translations,
which :mod:`udp_edge.motion` runs through the generic FK and retargeting.
"""
from __future__ import annotations

import io
import json
import lzma
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .rotations import axis_angle_to_matrix, euler_to_matrix, quaternion_to_matrix


@dataclass
class SourceClip:
    """Source skeleton motion: ``local_rot (F, J, 3, 3)``, ``local_trans (F, J, 3)`` in source units."""

    names: list[str]
    parents: np.ndarray
    local_rot: np.ndarray
    local_trans: np.ndarray
    fps: float
    rig: str
    unit_m: float  # metres per source unit
    drop_first: bool  # frame 0 is a synthetic rest/T-pose frame
    joint_map: dict | None = None  # SMPL joint -> source name; None: the rig's built-in map (retarget.RIG_MAPS)

    @property
    def smpl_map(self) -> dict:
        from .retarget import RIG_MAPS

        return RIG_MAPS[self.rig] if self.joint_map is None else self.joint_map


def read_text(path: Path) -> str:
    opener = lzma.open if path.suffix == ".xz" else open
    try:
        with opener(path, "rt") as f:
            return f.read()
    except (lzma.LZMAError, EOFError) as e:
        raise ValueError(f"{path}: corrupt or truncated xz stream ({e})") from e


def _find_upwards(path: Path, name: str, levels: int = 4) -> Path | None:
    for d in list(path.parents)[:levels]:
        if (d / name).is_file():
            return d / name
    return None


# ------------------------------------------------------------------------------------------- DeepMimic

DEEPMIMIC_SKELETON = "humanoid3d_character_skeleton.txt"
# Per-joint layout of a DeepMimic humanoid3d frame after the dt column (name, number of values).
_DM_LAYOUT = (("root_pos", 3), ("root", 4), ("chest", 4), ("neck", 4), ("right_hip", 4), ("right_knee", 1),
              ("right_ankle", 4), ("right_shoulder", 4), ("right_elbow", 1), ("left_hip", 4), ("left_knee", 1),
              ("left_ankle", 4), ("left_shoulder", 4), ("left_elbow", 1))


def read_deepmimic(path: Path, text: str, skeleton_path: Path | None = None) -> SourceClip:
    skeleton_path = skeleton_path or _find_upwards(path, DEEPMIMIC_SKELETON)
    if skeleton_path is None:
        raise ValueError(f"{path}: DeepMimic motion needs {DEEPMIMIC_SKELETON} in its folder or a parent folder")
    try:
        joints = json.loads(read_text(skeleton_path))["Skeleton"]["Joints"]
        frames = np.asarray(json.loads(text)["Frames"], dtype=np.float64)
    except (KeyError, json.JSONDecodeError, ValueError) as e:
        raise ValueError(f"{path}: not a DeepMimic humanoid3d motion ({e})") from e
    n_expected = 1 + sum(n for _, n in _DM_LAYOUT)
    if frames.ndim != 2 or frames.shape[1] != n_expected:
        raise ValueError(f"{path}: field 'Frames': expected rows of {n_expected} numbers, got shape {frames.shape}")
    names = [j["Name"] for j in joints]
    parents = np.array([j["Parent"] for j in joints])
    F, J = frames.shape[0], len(names)
    rot = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
    trans = np.zeros((F, J, 3))
    for j, jd in enumerate(joints):
        trans[:, j] = [jd["AttachX"], jd["AttachY"], jd["AttachZ"]]
        attach = euler_to_matrix(np.array([jd["AttachThetaX"], jd["AttachThetaY"], jd["AttachThetaZ"]]), "XYZ")
        rot[:, j] = attach
    col = 1
    for name, n in _DM_LAYOUT:
        v = frames[:, col:col + n]
        col += n
        if name == "root_pos":
            trans[:, names.index("root")] = v
            continue
        j = names.index(name)
        if n == 4:
            r = quaternion_to_matrix(v)
        else:  # revolute joints turn about their local z axis (DeepMimic convention)
            r = axis_angle_to_matrix(np.concatenate([np.zeros((F, 2)), v], 1))
        rot[:, j] = rot[:, j] @ r
    dt = frames[:, 0]
    fps = 1.0 / float(np.median(dt[dt > 0])) if np.any(dt > 0) else 30.0
    return SourceClip(names, parents, rot, trans, fps, "deepmimic_humanoid3d", 1.0, False)


# --------------------------------------------------------------------------------- CMU exp-map (ASF)

EXPMAP_SKELETON = "skeleton.json"


def read_expmap(path: Path, text: str, skeleton_path: Path | None = None) -> SourceClip:
    skeleton_path = skeleton_path or _find_upwards(path, EXPMAP_SKELETON)
    if skeleton_path is None:
        raise ValueError(f"{path}: exp-map CSV needs {EXPMAP_SKELETON} (cmu_asf_expmap38) in its folder or a parent")
    sk = json.loads(skeleton_path.read_text())
    try:
        names, parents = list(sk["joint_names_inferred"]), np.array(sk["parents"])
        offsets = np.asarray(sk["offsets_raw"], dtype=np.float64)
    except KeyError as e:
        raise ValueError(f"{skeleton_path}: missing field {e}") from e
    try:
        data = np.loadtxt(io.StringIO(text), delimiter=",", ndmin=2, usecols=range(3 + 3 * len(names)))
    except ValueError as e:
        raise ValueError(f"{path}: not a {3 + 3 * len(names)}-column exp-map CSV ({e})") from e
    F, J = data.shape[0], len(names)
    expm = data[:, 3:].reshape(F, J, 3)
    # The source uses row vectors (G_j = R_j · G_p); for column vectors the local rotation is R_jᵀ.
    rot = np.swapaxes(axis_angle_to_matrix(expm), -1, -2)
    trans = np.broadcast_to(offsets, (F, J, 3)).copy()
    # Source reads the translation columns as x=col2, y=col1, z=col0 (skeleton.json fk_convention).
    trans[:, 0] = offsets[0] + data[:, [2, 1, 0]]
    return SourceClip(names, parents, rot, trans, 120.0, "cmu_asf_expmap38", 0.0254 / 0.45, True)
