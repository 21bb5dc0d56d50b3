"""Training data: clips from ../shared/data/mocap (and AMASS) -> per-clip arrays; windows with augmentation.

``python -m export.data --mocap ../shared/data/mocap [--amass DIR] --out data/cmu`` writes
``clips/*.npz`` (float32: 6D pose, pelvis position, clean sensor positions/orientations/accelerations, for
the clip and its mirror) and ``meta.json`` (split by CMU take, motion category, provenance, licence,
attribution). Sensors are synthesized once here; windows then add yaw, body-scale, playback-speed and
sensor-noise augmentation.

Splits, decided per CMU take so that one take in several conversions lands in one split:

- ``val``: a fixed 10 % hash of the take ids (``is_validation``), the split the project has always
  reported (``docs/validation_clips.txt``);
- ``unseen``: every other take whose motion category is in ``UNSEEN_CATEGORIES`` or that any conversion
  of which comes from a source in ``UNSEEN_SOURCES`` (a whole rig): motion unlike the rest, to judge
  how a model does on what it has never seen (``docs/unseen_clips.txt``, ``--list unseen``);
- ``train``: the rest. ``python -m export.train --train-splits train,unseen`` trains on both, which is
  the split every model before the unseen split was trained on.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from udp_edge.features import MOTION_DIM, imu_features, motion_to_vector
from udp_edge.layout import LayoutState, spatial_layout
from udp_edge.motion import Motion, load_motion, mirror_motion
from udp_edge.rotations import axis_angle_to_matrix, matrix_to_rotation_6d, rotation_6d_to_matrix
from udp_edge.synthesis import NoiseModel, apply_noise, clean_readings

ATTRIBUTION = ("The data used in this project was obtained from mocap.cs.cmu.edu. "
               "The database was created with funding from NSF EIA-0196217.")
CMU_LICENCE = ("CMU: free for use in research projects; may be included in commercially-sold products, "
               "but not resold directly, even in converted form.")


def take_key(row: dict) -> str:
    """CMU take id (``SS_TT``) so the same take in several conversions lands in one split."""
    desc, path = row.get("description", ""), row["path"]
    m = re.search(r"CMU (\d+)_(\d+)", desc)
    if m:
        return f"{int(m.group(1)):02d}_{int(m.group(2)):02d}"
    m = re.search(r"/(\d+)_(\d+)\.", path)
    if m:
        return f"{int(m.group(1)):02d}_{int(m.group(2)):02d}"
    m = re.search(r"salsa/(\d+)\.", path)
    if m:  # files NN and NN+15 are the two partners of one take (SOURCES.md)
        return f"salsa_{(int(m.group(1)) - 1) % 15:02d}"
    return path


# Motion categories from the index's descriptions, first match wins (fighting before jumping: "jump kick").
CATEGORY_RULES: tuple[tuple[str, str], ...] = (
    ("fighting", r"martial|swordplay|kick(?! ball)|punch|box|fight"),
    ("dance", r"dance|salsa|arabesque|pirouette|jete"),
    ("sports", r"basketball|soccer|golf|tennis|baseball"),
    ("household", r"drink|sit on|stool|laugh|wave|traffic|scoop|wash|sweep"),
    ("climbing", r"ladder|steps|climb"),
    ("acrobatics", r"cartwheel|flip|helicopter|roll|get up|dive|slip|twist|dangle|swing|fall"),
    ("locomotion", r"walk|run|jog|stride|stop"),
    ("jumping", r"jump|leap|hop"),
)
# Held out of ``train``: whole categories (fighting, sports, household, ladder/steps) and one whole rig,
# the CC3 re-export (its ballet and playground takes go with it). Dance stays in training: it is 40 % of
# the motion here, and a model that never saw it would be judged on too little.
UNSEEN_CATEGORIES: tuple[str, ...] = ("fighting", "sports", "household", "climbing")
UNSEEN_SOURCES: tuple[str, ...] = ("iclone_cmu",)


def motion_category(description: str) -> str:
    """Category of an ``index.csv`` description (``CATEGORY_RULES``), ``"other"`` when none matches."""
    d = description.lower()
    m = re.search(r'action "([a-z_]+)"', d)  # the exp-map benchmark names its action; the rest is boilerplate
    d = m.group(1).replace("_", " ") if m else d.split(";")[0]
    for name, pattern in CATEGORY_RULES:
        if re.search(pattern, d):
            return name
    return "other"


def index_splits(rows: list[dict]) -> list[str]:
    """``val`` / ``unseen`` / ``train`` for each ``index.csv`` row carrying its ``category`` (see the module
    docstring)."""
    keys = [take_key(r) for r in rows]
    held = {k for k, r in zip(keys, rows) if r["category"] in UNSEEN_CATEGORIES or r["source"] in UNSEEN_SOURCES}
    return ["val" if is_validation(k) else "unseen" if k in held else "train" for k in keys]


def read_index(mocap: Path) -> list[dict]:
    """Rows of ``MOCAP/index.csv`` that are motion clips, each with its ``category`` and ``split``."""
    with open(Path(mocap) / "index.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if "not a motion clip" not in r["description"]]
    for r in rows:
        r["category"] = motion_category(r["description"])
    for r, split in zip(rows, index_splits(rows)):
        r["split"] = split
    return rows


def is_validation(key: str, fraction: float = 0.1) -> bool:
    h = int(hashlib.sha256(key.encode()).hexdigest()[:8], 16)
    return (h % 1000) < fraction * 1000


def in_subset(key: str, fraction: float) -> bool:
    """Whether take ``key`` is in the ``fraction`` subset of the takes: a hash of its own (not the
    validation one), so the subsets are nested and spread over every source and category."""
    if fraction >= 1:
        return True
    h = int(hashlib.sha256(f"subset:{key}".encode()).hexdigest()[:8], 16)
    return (h % 10000) < fraction * 10000


def clip_arrays(m: Motion) -> dict:
    pos, ori, acc = clean_readings(m)
    return {
        "pose6d": motion_to_vector(m.local_rot, m.root_pos)[:, :144].astype(np.float32),
        "root": m.root_pos.astype(np.float32),
        "pos": pos.astype(np.float32),
        "ori": ori.astype(np.float32),
        "acc": acc.astype(np.float32),
    }


def build_dataset(mocap: Path | None, out: Path, amass: Path | None = None, min_frames: int = 60,
                  limit: int | None = None, progress: bool = True, strict: bool = False) -> dict:
    """Clip arrays of every motion in ``mocap``'s index and under ``amass`` -> ``out`` (``meta.json`` and
    ``clips/``). A file that cannot be read (a cut download, NaN frames, another format under the AMASS root)
    is skipped and listed in ``meta["skipped"]`` with its reason, so one bad file of thousands does not end a
    build hours in; ``strict`` raises on the first instead."""
    from tqdm import tqdm

    out = Path(out)
    (out / "clips").mkdir(parents=True, exist_ok=True)
    items = []
    if mocap is not None:
        for row in read_index(mocap):
            # the index's frame rate, not the header's: some headers state the wrong one (SOURCES.md)
            items.append((Path(mocap) / row["path"], take_key(row), row["source"], float(row["fps"]),
                          row["split"], row["category"], row["skeleton"]))
    if amass is not None:
        for p in sorted(Path(amass).rglob("*.npz")):
            if p.name.endswith(("shape.npz", "_stagei.npz")):
                continue
            key = str(p.relative_to(amass))
            items.append((p, key, "amass", None, "val" if is_validation(key) else "train", "amass", "smpl"))
    items = items[:limit] if limit else items
    clips, skipped = [], []
    for path, key, source, fps, split, category, rig in tqdm(items, desc="clips", disable=None if progress else True):
        try:
            m = load_motion(path, source_fps=fps)
        except (ValueError, OSError) as e:  # the loaders' one-line reasons (they name the file)
            if strict:
                raise
            skipped.append({"path": str(path), "reason": str(e)})
            continue
        if len(m) < min_frames:
            continue
        name = re.sub(r"[^A-Za-z0-9_]+", "_", str(path.relative_to(path.parents[2]) if len(path.parents) > 2 else path.name))
        for variant, mm in (("orig", m), ("mirror", mirror_motion(m))):
            np.savez(out / "clips" / f"{name}_{variant}.npz", **clip_arrays(mm))
            clips.append({"file": f"clips/{name}_{variant}.npz", "source": source, "path": str(path), "take": key,
                          "split": split, "category": category, "frames": len(mm), "variant": variant,
                          "skeleton": rig})
    if clips and not any(c["split"] == "val" for c in clips):
        for c in clips:  # tiny datasets: keep one take out for validation
            if c["take"] == clips[-1]["take"]:
                c["split"] = "val"
    meta = {"fps": 60, "clips": clips, "attribution": ATTRIBUTION, "licence": CMU_LICENCE,
            "sources": sorted({c["source"] for c in clips}), "skipped": skipped}
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def time_warped(c: dict, start: int, W: int, speed: float):
    """``W`` frames of clip arrays ``c`` played back ``speed`` times as fast, from frame ``start`` on.

    Frame ``i`` of the window is source time ``start + i * speed`` (linear interpolation; rotations
    through their 6D form, re-orthonormalised). Where the clip ends first the window starts earlier,
    and a clip too short for the speed is played as fast as it allows. Kinematic accelerations scale
    with ``speed²``. Returns ``pose6d (W, 144)``, ``root (W, 3)``, ``pos (W, 6, 3)``, ``ori (W, 6, 3, 3)``,
    ``acc (W, 6, 3)``.
    """
    T = len(c["root"])
    speed = min(speed, (T - 1) / (W - 1))
    start = min(float(start), T - 1 - (W - 1) * speed)
    t = start + np.arange(W) * speed
    i0 = np.minimum(np.floor(t).astype(int), T - 2)
    w = t - i0

    def lerp(a):
        ww = w.reshape((-1,) + (1,) * (a.ndim - 1))
        return a[i0] * (1 - ww) + a[i0 + 1] * ww

    pose6d = lerp(c["pose6d"]).reshape(W, -1, 6)
    pose6d = matrix_to_rotation_6d(rotation_6d_to_matrix(pose6d)).reshape(W, -1)
    ori = rotation_6d_to_matrix(lerp(matrix_to_rotation_6d(c["ori"])))
    return pose6d, lerp(c["root"]), lerp(c["pos"]), ori, lerp(c["acc"]) * speed**2


@dataclass
class Batch:
    x_imu: np.ndarray  # (B, W, 108)
    layout: np.ndarray  # (B, W, 6, 3)
    mirrored: np.ndarray  # (B, W, 6, 3)
    target: np.ndarray  # (B, N, 147)
    history: np.ndarray  # (B, H, 147)
    ar: np.ndarray  # (B,)
    scale: np.ndarray  # (B,)
    joint_weight: np.ndarray  # (B, 24): 0 where the clip's rig cannot express the joint (RIG_UNEXPRESSED)


# SMPL joints whose rotations a rig cannot express (docs/retargeting.md, "cannot express"): retargeting copies
# the parent there (no collars, head, toes or hands) or keeps a hinge without twist (elbows), so the SMPL
# rotation is an invention of the conversion, not the motion. ``WindowSampler(mask_unexpressed=True)``
# (``export.train --mask-unexpressed``) leaves them out of the rotation losses of that rig's clips.
RIG_UNEXPRESSED: dict[str, tuple[int, ...]] = {
    "deepmimic_humanoid3d": (10, 11, 13, 14, 15, 18, 19, 22, 23),  # toes, collars, head, elbows (twist), hands
}


class WindowSampler:
    """Random training windows of ``history + segment`` frames with augmentation."""

    def __init__(self, data_dir: Path, split: str | tuple[str, ...], history: int, segment: int,
                 noise: str | None = "realistic", augment: bool = True, seed: int = 0,
                 time_warp: tuple[float, float] | None = None, fraction: float = 1.0,
                 exclude_sources: tuple[str, ...] = (), mask_unexpressed: bool = False):
        """``split``: one split name or several (``("train", "unseen")``); ``time_warp=(lo, hi)`` plays each
        augmented window back at a uniform random speed in ``[lo, hi]`` (1 = as captured); ``fraction`` keeps
        that share of the CMU takes (``in_subset``: nested, 25 % ⊂ 50 % ⊂ 100 %), for learning curves;
        ``exclude_sources`` leaves out whole sources (``index.csv``'s ``source``), e.g. a rig whose segment
        orientations are not the body's (DeepMimic's hinge elbows: issue 18); ``mask_unexpressed`` gives the
        joints of :data:`RIG_UNEXPRESSED` weight 0 in :attr:`Batch.joint_weight` (the data must name each
        clip's ``skeleton``: built by this version of ``export.data``)."""
        meta = json.loads((Path(data_dir) / "meta.json").read_text())
        splits = (split,) if isinstance(split, str) else tuple(split)
        self.H, self.N = history, segment
        self.W = history + segment
        if time_warp is not None and not 0 < time_warp[0] <= time_warp[1]:
            raise ValueError(f"time_warp: expected 0 < lo <= hi, got {time_warp}")
        self.time_warp = time_warp
        self.clips = []
        if not 0 < fraction <= 1:
            raise ValueError(f"fraction: expected a share of the takes in (0, 1], got {fraction}")
        unknown = set(exclude_sources) - set(meta.get("sources", []))
        if unknown:
            raise ValueError(f"exclude_sources: {sorted(unknown)} not among {data_dir}'s sources {meta.get('sources')}")
        for c in meta["clips"]:
            if (c["split"] in splits and c["frames"] > self.W and in_subset(c["take"], fraction)
                    and c["source"] not in exclude_sources):
                with np.load(Path(data_dir) / c["file"]) as z:
                    clip = {k: z[k].astype(np.float64) for k in z.files}
                weight = np.ones(24)
                if mask_unexpressed:
                    if "skeleton" not in c:
                        raise ValueError(f"{data_dir}: mask_unexpressed needs each clip's skeleton: rebuild the data "
                                         f"with python -m export.data")
                    weight[list(RIG_UNEXPRESSED.get(c["skeleton"], ()))] = 0.0
                clip["joint_weight"] = weight
                self.clips.append(clip)
        if not self.clips:
            raise ValueError(f"{data_dir}: no {'/'.join(splits)} clips longer than {self.W} frames")
        self.lengths = np.array([len(c["root"]) for c in self.clips])
        self.noise = NoiseModel.preset(noise) if noise else None
        self.augment = augment
        self.rng = np.random.default_rng(seed)

    @property
    def frames(self) -> int:
        return int(self.lengths.sum())

    def sample(self, B: int) -> Batch:
        w = (self.lengths - self.W).astype(np.float64)
        ci = self.rng.choice(len(self.clips), size=B, p=w / w.sum())
        out = [self._window(self.clips[i], int(self.rng.integers(0, self.lengths[i] - self.W))) for i in ci]
        return Batch(*(np.stack([o[k] for o in out]) for k in range(8)))

    def _window(self, c: dict, s: int):
        rng, W, H = self.rng, self.W, self.H
        if self.augment and self.time_warp is not None:
            pose6d, root, pos, ori, acc = time_warped(c, s, W, float(rng.uniform(*self.time_warp)))
        else:
            sl = slice(s, s + W)
            pose6d, root = c["pose6d"][sl].copy(), c["root"][sl].copy()
            pos, ori, acc = c["pos"][sl].copy(), c["ori"][sl].copy(), c["acc"][sl].copy()
        scale = 1.0
        if self.augment:
            # Yaw about the vertical through the pelvis at frame 0, and a uniform body scale.
            Ry = axis_angle_to_matrix(np.array([0.0, rng.uniform(-np.pi, np.pi), 0.0]))
            pivot = root[0] * [1, 0, 1]
            root = (root - pivot) @ Ry.T + pivot
            pos = (pos - pivot) @ Ry.T + pivot
            acc = acc @ Ry.T
            ori = Ry @ ori
            R0 = rotation_6d_to_matrix(pose6d[:, :6])
            pose6d[:, :6] = matrix_to_rotation_6d(Ry @ R0)
            scale = float(rng.uniform(0.85, 1.15))
            root, pos, acc = root * scale, pos * scale, acc * scale
        noise = self.noise
        if noise is not None and self.augment:
            k = float(rng.uniform(0.0, 1.5))
            noise = NoiseModel(noise.acc_std * k, noise.ori_std * k, noise.ori_bias_std * k, noise.uwb_std, k,
                               noise.nlos_prob * k, noise.nlos_mean_m, noise.uwb_hold, noise.pair_dropout * k,
                               noise.tag_dropout * k)
        seq = apply_noise(pos, ori, acc, 60.0, noise, rng)
        lay = spatial_layout(seq.dist, seq.mask, LayoutState.initial())
        acc_f = np.nan_to_num(seq.acc)
        ori_f = np.where(np.isfinite(seq.ori), seq.ori, np.eye(3))
        x_imu = imu_features(acc_f, ori_f, lay.dist)
        ar = bool(rng.random() < 0.5)
        origin = root[H - 1] if ar else root[H]
        trans = root - origin * [1.0, 0.0, 1.0]
        vec = np.concatenate([pose6d, trans], -1)
        hist = vec[:H] if ar else np.zeros((H, MOTION_DIM))
        return (x_imu.astype(np.float32), lay.resolved.astype(np.float32), lay.mirrored.astype(np.float32),
                vec[H:].astype(np.float32), hist.astype(np.float32), np.float32(ar), np.float32(scale),
                c["joint_weight"].astype(np.float32))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.data", description=__doc__.splitlines()[0])
    p.add_argument("--mocap", type=Path, default=None, help="folder with index.csv (../shared/data/mocap)")
    p.add_argument("--amass", type=Path, default=None, help="AMASS root folder (optional)")
    p.add_argument("--limit", type=int, default=None, help="first N clips only (smoke tests)")
    p.add_argument("--strict", action="store_true", help="stop at the first file that cannot be read (default: skip "
                   "it, list it in meta.json 'skipped' and say so at the end)")
    p.add_argument("--out", type=Path, default=None, help="dataset folder to write")
    p.add_argument("--list", choices=["train", "val", "unseen"], default=None,
                   help="print the clip files of one split of --mocap (one per line) and write nothing")
    a = p.parse_args(argv)
    if a.list:
        if a.mocap is None:
            p.error("--list needs --mocap")
        print("\n".join(sorted(str(Path(a.mocap) / r["path"]) for r in read_index(a.mocap) if r["split"] == a.list)))
        return 0
    if a.out is None:
        p.error("give --out (or --list SPLIT)")
    if a.mocap is None and a.amass is None:
        p.error("give --mocap and/or --amass")
    try:
        meta = build_dataset(a.mocap, a.out, a.amass, limit=a.limit, strict=a.strict)
    except (ValueError, OSError) as e:
        print(f"build-data: error: {e}", file=sys.stderr)
        return 2
    if meta["skipped"]:
        print(f"skipped {len(meta['skipped'])} file(s) that cannot be read (listed in {a.out / 'meta.json'} 'skipped'), "
              f"the first: {meta['skipped'][0]['reason']}", file=sys.stderr)
    tr = sum(c["frames"] for c in meta["clips"] if c["split"] == "train")
    va = sum(c["frames"] for c in meta["clips"] if c["split"] == "val")
    un = sum(c["frames"] for c in meta["clips"] if c["split"] == "unseen")
    print(f"wrote {len(meta['clips'])} clip variants to {a.out}: {tr} train / {va} val / {un} unseen frames")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
