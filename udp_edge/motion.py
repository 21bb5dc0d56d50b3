"""SMPL-24 motion clips and loaders for the formats users have.

``load_motion(path)`` dispatches on the file:

* ``.bvh`` / ``.bvh.xz``: any hierarchy of a known rig (cgspeed Daz 43-joint, CC3 with or without
  ``RL_BoneRoot``, cgspeed CMU 31-joint), retargeted to SMPL-24 (:mod:`udp_edge.retarget`);
* ``.txt`` / ``.txt.xz``: DeepMimic humanoid3d JSON or the CMU exp-map CSV (:mod:`udp_edge.mocap_formats`);
* ``.npz``: AMASS (SMPL+H ``poses (N, 156)`` or SMPL-X stage-ii ``(N, 165)``, z-up), as :func:`save_motion`
  writes it too; older udp-edge npz (``poses (N, 72)``, marked ``up_axis = 'y'``) still load.

Every loaded clip is y-up, metres, resampled to ``fps`` (60 by default; slerp for rotations).
Mocap sources are placed on a floor at y = 0 (see :data:`FOOT_JOINT_HEIGHT`).
"""
from __future__ import annotations

import csv
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import bvh as _bvh
from .frames import to_sdk_matrix
from .mocap_formats import SourceClip, read_deepmimic, read_expmap, read_text
from .retarget import detect_bvh_rig, resolve_joint_map, retarget, rig_bind, source_fk
from .rotations import (axis_angle_to_matrix, matrix_to_axis_angle, resample_grid, resample_rotations,
                        rotation_between)
from .skeleton import NUM_JOINTS, REST_JOINTS, Skeleton, forward_kinematics

# Height of the SMPL foot (toe-base) joints above the sole when standing, m (approximate; from the
# neutral rest pose, toe joint about 4.5 cm above the lowest foot vertex).
FOOT_JOINT_HEIGHT = 0.045
# AMASS is Z-up; (x, y, z) -> (x, z, -y) brings it to the y-up frame (udp_reference_spec.md §9): the ENU
# conversion of udp_edge.frames.
ZUP_TO_YUP = to_sdk_matrix("enu")
_BVH_UNITS = {"daz_hip43": 0.01, "cc3": 0.01, "cmu31": 0.0254 / 0.45}  # known units of the shared rigs
_UNIT_CANDIDATES = (1.0, 0.01, 0.001, 0.0254)  # m, cm, mm, inch: what exporters write
_LEG_M = 0.80  # hip-to-ankle length of an adult, m, to tell the units of an unknown rig apart


@dataclass
class Motion:
    """An SMPL-24 motion clip.

    ``local_rot (T, 24, 3, 3)`` (joint 0 = global root orientation), ``root_pos (T, 3)`` pelvis joint
    position (m, y-up), ``fps``, ``name``, and optional body shape: SMPL ``betas (10,)`` and/or a scaled
    :class:`Skeleton`.
    """

    local_rot: np.ndarray
    root_pos: np.ndarray
    fps: float = 60.0
    name: str = "motion"
    betas: np.ndarray | None = None
    skeleton: Skeleton | None = None

    def __post_init__(self):
        self.local_rot = np.asarray(self.local_rot, dtype=np.float64)
        self.root_pos = np.asarray(self.root_pos, dtype=np.float64)
        T = self.local_rot.shape[0]
        if self.local_rot.shape != (T, NUM_JOINTS, 3, 3):
            raise ValueError(f"Motion {self.name!r}: local_rot must be (T, 24, 3, 3), got {self.local_rot.shape}")
        if self.root_pos.shape != (T, 3):
            raise ValueError(f"Motion {self.name!r}: root_pos must be ({T}, 3), got {self.root_pos.shape}")
        if self.fps <= 0:
            raise ValueError(f"Motion {self.name!r}: fps must be > 0, got {self.fps}")

    def __len__(self) -> int:
        return self.local_rot.shape[0]

    @property
    def num_frames(self) -> int:
        return len(self)

    @property
    def offsets(self) -> np.ndarray:
        return (self.skeleton or Skeleton.neutral()).offsets

    def fk(self):
        """``(global_rot (T, 24, 3, 3), joints (T, 24, 3))``."""
        return forward_kinematics(self.local_rot, self.root_pos, self.offsets)

    def axis_angle(self) -> np.ndarray:
        """``(T, 72)`` SMPL pose vector."""
        return matrix_to_axis_angle(self.local_rot).reshape(len(self), 72)

    def resample(self, fps: float) -> "Motion":
        if abs(fps - self.fps) < 1e-9:
            return self
        _, i0, i1, w = resample_grid(len(self), self.fps, fps)
        rot = resample_rotations(self.local_rot, self.fps, fps)
        pos = (1 - w)[:, None] * self.root_pos[i0] + w[:, None] * self.root_pos[i1]
        return replace(self, local_rot=rot, root_pos=pos, fps=fps)

    def slice(self, start: int, stop: int | None = None) -> "Motion":
        return replace(self, local_rot=self.local_rot[start:stop], root_pos=self.root_pos[start:stop])


# ---------------------------------------------------------------------------------------------- loading

def load_motion(path, source_fps: float | None = None, fps: float | None = 60.0, *,
                joint_map: dict | None = None, unit_m: float | None = None) -> Motion:
    """Load any supported motion file as a y-up SMPL-24 :class:`Motion` at ``fps`` (None: the source rate).

    Args:
        source_fps: the file's true frame rate where its header is wrong (e.g. from an ``index.csv``:
            :func:`index_fps`); default: the file's own.
        joint_map: for a BVH rig that is not recognised: ``{smpl_joint: bvh_joint_name}`` with SMPL joint
            indices (0..23) or names (``"left_knee"``) as keys and None for joints the rig lacks; it must
            cover the pelvis, hips, knees, shoulders and elbows (see :data:`udp_edge.retarget.NAMING_CONVENTIONS`
            for the rigs recognised without one).
        unit_m: metres per BVH unit (0.01 for centimetres); default: known per rig, else told from the
            legs' length.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such motion file")
    suffixes = [s.lower() for s in path.suffixes]
    stem = suffixes[-2] if suffixes and suffixes[-1] == ".xz" and len(suffixes) > 1 else (suffixes[-1] if suffixes else "")
    name = path.name.split(".")[0]
    if stem == ".npz":
        motion = _from_npz(path, name)
        if source_fps is not None:
            motion = replace(motion, fps=float(source_fps))
    elif stem in (".bvh", ".txt", ".json", ".csv"):
        clip, rest_offsets = read_source(path, joint_map=joint_map, unit_m=unit_m)
        motion = _from_source_clip(clip, source_fps, name, str(path), rest_offsets)
    else:
        raise ValueError(f"{path}: unsupported motion format {''.join(path.suffixes)!r}; "
                         "expected .bvh[.xz], .npz (AMASS or udp-edge), DeepMimic .txt[.xz] or exp-map .txt[.xz]")
    _check_frames(path, motion)
    return motion if fps is None else motion.resample(fps)


def _check_frames(path: Path, motion: Motion) -> None:
    """A loaded motion has frames, and every one holds numbers: a NaN or an infinity (a converter's gap) would
    go on into every metric and every synthesized reading as NaN, so it is refused with the frames it is in."""
    if len(motion) == 0:
        raise ValueError(f"{path}: the motion holds no frames")
    bad = ~(np.isfinite(motion.local_rot).all((1, 2, 3)) & np.isfinite(motion.root_pos).all(1))
    if bad.any():
        i = np.flatnonzero(bad)
        raise ValueError(f"{path}: {len(i)} of {len(bad)} frames hold values that are not finite (NaN or inf), "
                         f"the first frame {i[0]}: a motion file needs a number in every channel of every frame")


def index_fps(path, index_csv) -> float | None:
    """The frame rate an ``index.csv`` (columns ``path, fps``, paths relative to its folder; as in
    ``../shared/data/mocap``) gives for ``path``, or None where it does not list the file. Pass it to
    :func:`load_motion` as ``source_fps``: some of those files' headers state the wrong rate."""
    index_csv = Path(index_csv)
    if not index_csv.is_file():
        raise FileNotFoundError(f"{index_csv}: no such index file")
    with open(index_csv, newline="") as f:
        rows = csv.DictReader(f)
        if not {"path", "fps"} <= set(rows.fieldnames or ()):
            raise ValueError(f"{index_csv}: expected the columns path and fps, got {', '.join(rows.fieldnames or ()) or 'none'}")
        try:
            rel = Path(path).resolve().relative_to(index_csv.resolve().parent).as_posix()
        except ValueError:
            return None  # not under the index's folder: not one of its files
        for row in rows:
            if row["path"] == rel and row["fps"]:
                try:
                    fps = float(row["fps"])
                except ValueError:
                    fps = float("nan")
                if not (np.isfinite(fps) and fps > 0):
                    raise ValueError(f"{index_csv}: line {rows.line_num}: fps {row['fps']!r} for {rel}: expected frames "
                                     "per second > 0")
                return fps
    return None


def _up_rotation(P: np.ndarray, jmap: dict[int, int]) -> np.ndarray:
    """Rotation that turns the clip's median foot-to-head direction into +y (handles Z-up rigs)."""
    up = np.median(P[:, jmap[15 if 15 in jmap else 12]] - 0.5 * (P[:, jmap[4]] + P[:, jmap[5]]), axis=0)
    axis = np.zeros(3)
    k = int(np.argmax(np.abs(up)))
    axis[k] = np.sign(up[k])
    return rotation_between(axis, np.array([0.0, 1.0, 0.0]))


def _bvh_unit(data: _bvh.BvhData, jmap: dict) -> float:
    """Metres per unit of a BVH from its rest legs: the candidate unit nearest (in ratio) to an adult's."""
    idx = {n: i for i, n in enumerate(data.names)}

    def bone(a: int, b: int) -> float:  # rest distance between two mapped joints, through the hierarchy
        pos = np.zeros((len(data.names), 3))
        for i, p in enumerate(data.parents):
            pos[i] = data.offsets[i] + (pos[p] if p >= 0 else 0.0)
        return float(np.linalg.norm(pos[idx[jmap[b]]] - pos[idx[jmap[a]]]))

    leg = bone(1, 4) + (bone(4, 7) if jmap.get(7) else bone(1, 4))
    if not leg > 0:
        raise ValueError(f"{data.path}: the rest pose has zero-length legs; give unit_m (metres per BVH unit)")
    return min(_UNIT_CANDIDATES, key=lambda u: abs(np.log(u * leg / _LEG_M)))


def read_source(path, joint_map: dict | None = None, unit_m: float | None = None) -> tuple[SourceClip, np.ndarray | None]:
    """The source skeleton of a mocap file as stored (before retargeting) and its BVH rest offsets
    (``joint_map``, ``unit_m``: as in :func:`load_motion`)."""
    path = Path(path)
    suffixes = [s.lower() for s in path.suffixes]
    if unit_m is not None and not (np.isfinite(unit_m) and unit_m > 0):
        raise ValueError(f"{path}: unit_m: expected metres per unit > 0, got {unit_m}")
    if ".bvh" in suffixes:
        data = _bvh.read_bvh(path)
        if joint_map is not None:
            rig, jmap = "custom", resolve_joint_map(joint_map, data.names, str(path))
        else:
            rig, jmap = detect_bvh_rig(data.names, str(path))
        unit = unit_m or _BVH_UNITS.get(rig) or _bvh_unit(data, jmap)
        rot, trans = data.local_transforms()
        # cgspeed files prepend a synthetic T-pose with zero root rotation; drop it.
        rcols = [i for i, c in enumerate(data.channels[0]) if c.endswith("rotation")]
        drop = rig in ("daz_hip43", "cmu31") and len(data.motion) > 1 and bool(np.all(np.abs(data.motion[0, rcols]) < 1e-9))
        return SourceClip(data.names, data.parents, rot, trans, data.fps, rig, unit, drop, jmap), data.offsets
    if joint_map is not None:
        raise ValueError(f"{path}: joint_map applies to BVH files (this format has a fixed skeleton)")
    text = read_text(path)
    clip = read_deepmimic(path, text) if text.lstrip()[:1] == "{" else read_expmap(path, text)
    return clip, None


def source_world(clip: SourceClip) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World rotations ``(T, J, 3, 3)``, positions ``(T, J, 3)`` (m, y-up, synthetic frame 0 dropped) of a
    source clip, and the up-axis rotation applied."""
    rot, trans = clip.local_rot, clip.local_trans
    if clip.drop_first and len(rot) > 1:
        rot, trans = rot[1:], trans[1:]
    G, P = source_fk(clip.parents, rot, trans * clip.unit_m)
    if clip.rig == "smpl24":  # written by udp-edge, y-up by construction: guessing would turn odd poses over
        return G, P, np.eye(3)
    jmap = {j: clip.names.index(n) for j, n in clip.smpl_map.items() if n is not None and n in clip.names}
    U = _up_rotation(P, jmap)
    return U @ G, P @ U.T, U


def _from_source_clip(clip: SourceClip, source_fps: float | None, name: str, source: str,
                      rest_trans: np.ndarray | None = None) -> Motion:
    if len(clip.local_rot) - int(clip.drop_first) < 2:
        raise ValueError(f"{source}: needs at least 2 motion frames, got {len(clip.local_rot) - int(clip.drop_first)}")
    fps = float(source_fps or clip.fps)
    G, P, U = source_world(clip)
    if not (np.all(np.isfinite(G)) and np.all(np.isfinite(P))):
        raise ValueError(f"{source}: non-finite values in the motion data")
    jmap_names = clip.smpl_map
    if clip.rig == "smpl24":  # udp-edge's own BVH: SMPL's hierarchy and rest offsets, its rotations are SMPL's
        idx = [clip.names.index(jmap_names[j]) for j in range(NUM_JOINTS)]
        rot = clip.local_rot[int(clip.drop_first):]
        local = np.concatenate([G[:, idx[:1]], rot[:, idx[1:]]], 1)
        return Motion(local, P[:, idx[0]], fps, name)
    # The rig's rest: the file's synthetic first frame where it has one (cgspeed T-pose, the exp-map files'
    # zero row: the ASF rest pose), else its zero-rotation pose (BVH rest offsets, the text formats' fixed
    # offsets). The retargeting's T-pose reference when it is one (udp_edge.retarget.reference_pose).
    if clip.drop_first:
        Gr, Pr = source_fk(clip.parents, clip.local_rot[:1], clip.local_trans[:1] * clip.unit_m)
    else:
        J = len(clip.names)
        offs = rest_trans if rest_trans is not None else clip.local_trans[0]
        Gr, Pr = source_fk(clip.parents, np.broadcast_to(np.eye(3), (1, J, 3, 3)), offs[None] * clip.unit_m)
    rest = (U @ Gr[0], Pr[0] @ U.T)
    bind = rig_bind(clip.rig)  # None for rigs without a calibrated bind (and for user joint maps: "custom")
    local, root = retarget(G, P, clip.names, jmap_names, rest=rest, source=source, bind=bind)
    return place_on_floor(Motion(local, root, fps, name))


def place_on_floor(motion: Motion, percentile: float = 5.0) -> Motion:
    """Shift ``root_pos`` vertically so the feet stand on y = 0.

    The floor is the ``percentile``-th percentile of the per-frame lowest foot joint, so brief
    foot-skating below the floor or jumps do not move it.
    """
    _, joints = motion.fk()
    lowest = joints[:, [7, 8, 10, 11], 1].min(axis=1)
    shift = FOOT_JOINT_HEIGHT - np.percentile(lowest, percentile)
    return replace(motion, root_pos=motion.root_pos + [0.0, shift, 0.0])


# ------------------------------------------------------------------------------------------------ npz

def _npz_scalar(d, key, default=None):
    if key not in d:
        return default
    v = d[key]
    return v.item() if getattr(v, "shape", None) == () else v


def _from_npz(path: Path, name: str) -> Motion:
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except ValueError as e:
        if "pickle" in str(e):
            raise ValueError(f"{path}: npz holds pickled objects, which are never loaded ({e})") from e
        raise ValueError(f"{path}: not a readable npz ({e})") from e
    except (EOFError, OSError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable npz ({type(e).__name__}: {e or 'empty file'})") from e
    keys = set(d)
    if "poses" not in keys or "trans" not in keys:
        raise ValueError(f"{path}: npz needs 'poses' and 'trans' (AMASS keys); found {sorted(keys)}")
    poses = np.asarray(d["poses"], dtype=np.float64)
    trans = np.asarray(d["trans"], dtype=np.float64)
    fr = _npz_scalar(d, "mocap_framerate", _npz_scalar(d, "mocap_frame_rate"))
    if fr is None:
        raise ValueError(f"{path}: npz lacks 'mocap_framerate' / 'mocap_frame_rate'")
    try:
        fr = float(fr)
    except (TypeError, ValueError):
        fr = float("nan")
    if not (np.isfinite(fr) and fr > 0):
        raise ValueError(f"{path}: field 'mocap_framerate': expected frames per second > 0, got "
                         f"{_npz_scalar(d, 'mocap_framerate', _npz_scalar(d, 'mocap_frame_rate'))!r}")
    if poses.ndim != 2 or trans.shape != (poses.shape[0], 3):
        raise ValueError(f"{path}: 'poses' must be (N, D) and 'trans' (N, 3); got {poses.shape} and {trans.shape}")
    N = poses.shape[0]
    up = str(_npz_scalar(d, "up_axis", "z"))
    betas = np.asarray(d["betas"], dtype=np.float64)[:10] if "betas" in keys else None
    if poses.shape[1] == 72:
        aa = poses.reshape(N, 24, 3)
    elif poses.shape[1] == 156:  # SMPL+H: 22 body joints, hand joints 22 (left_index1) and 37 (right_index1)
        p = poses.reshape(N, 52, 3)
        aa = np.concatenate([p[:, :22], p[:, 22:23], p[:, 37:38]], 1)
    elif poses.shape[1] == 165:  # SMPL-X: root, 21 body, jaw, 2 eyes, 15+15 hand joints
        p = poses.reshape(N, 55, 3)
        aa = np.concatenate([p[:, :22], p[:, 25:26], p[:, 40:41]], 1)
    else:
        raise ValueError(f"{path}: 'poses' has {poses.shape[1]} values per frame; expected 72, 156 (SMPL+H) or 165 (SMPL-X)")
    local = axis_angle_to_matrix(aa)
    # AMASS 'trans' is smplx transl: the pelvis sits at transl + J0 (rotation is about the pelvis).
    pelvis = trans + REST_JOINTS[0]
    if up == "z":
        local[:, 0] = ZUP_TO_YUP @ local[:, 0]
        pelvis = (trans + REST_JOINTS[0]) @ ZUP_TO_YUP.T
    elif up != "y":
        raise ValueError(f"{path}: field 'up_axis': expected 'y' or 'z', got {up!r}")
    nm = str(_npz_scalar(d, "name", name))
    return Motion(local, pelvis, float(fr), nm, betas)


def save_motion(path, motion: Motion, gender: str = "neutral") -> None:
    """Write ``motion`` as an AMASS npz (:func:`save_pose_npz`)."""
    save_pose_npz(path, motion.axis_angle(), motion.root_pos, motion.fps, motion.betas, gender)


AMASS_BETAS = 16  # SMPL+H shape coefficients in AMASS files
AMASS_DMPLS = 8


def save_pose_npz(path, poses: np.ndarray, root_pos: np.ndarray, fps: float, betas=None,
                  gender: str = "neutral") -> None:
    """An AMASS npz, as AMASS's own loaders (``amass``/``human_body_prior``, ``smplx``, Blender's SMPL-X
    add-on) read it, from axis-angle ``poses (T, 72)`` and pelvis positions ``root_pos (T, 3)`` (y-up).

    Keys: ``poses (T, 156)`` SMPL+H (root, 21 body joints, 2 × 15 hand joints: each SMPL hand joint's
    rotation on its hand's first joint, where :func:`load_motion` reads it back, the other fingers zero),
    ``trans (T, 3)``, ``betas (16,)``, ``gender``, ``mocap_framerate``, ``dmpls (T, 8)`` (zero). The world
    is AMASS's z-up: the root orientation and ``trans`` are turned from y-up by :data:`ZUP_TO_YUP`ᵀ, and
    ``trans`` follows smplx (the pelvis sits at ``trans + J0``, J0 the rest pelvis, which the axis change
    does not turn). ``path``: a file name or an open binary file.
    """
    poses = np.asarray(poses, dtype=np.float64)
    T = poses.shape[0]
    aa = poses.reshape(T, 24, 3).copy()
    aa[:, 0] = matrix_to_axis_angle(ZUP_TO_YUP.T @ axis_angle_to_matrix(aa[:, 0]))
    full = np.zeros((T, 52, 3))
    full[:, :22], full[:, 22], full[:, 37] = aa[:, :22], aa[:, 22], aa[:, 23]
    b = np.zeros(AMASS_BETAS)
    if betas is not None:
        b[: min(len(betas), AMASS_BETAS)] = np.asarray(betas, dtype=np.float64)[:AMASS_BETAS]
    np.savez(
        path,
        poses=full.reshape(T, 156),
        trans=(np.asarray(root_pos, dtype=np.float64) @ ZUP_TO_YUP - REST_JOINTS[0]),
        betas=b,
        gender=np.str_(gender),
        mocap_framerate=np.float64(fps),
        dmpls=np.zeros((T, AMASS_DMPLS)),
    )


_MIRROR = np.diag([-1.0, 1.0, 1.0])


def mirror_motion(motion: Motion) -> Motion:
    """Left/right mirror (x -> −x): ``R' = M R M`` with left and right joints swapped."""
    from .skeleton import MIRROR_JOINTS

    rot = _MIRROR @ motion.local_rot[:, MIRROR_JOINTS] @ _MIRROR
    return replace(motion, local_rot=rot, root_pos=motion.root_pos @ _MIRROR, name=f"{motion.name}_mirror")
