"""BVH reading (any hierarchy) and writing (SMPL-24 hierarchy).

The reader returns the source skeleton as it is; retargeting to SMPL-24 lives in :mod:`udp_edge.retarget`.
End Sites become joints named ``<parent>_End`` with no channels, because head tops and toe tips are
useful bone ends for retargeting.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .rotations import euler_to_matrix, matrix_to_euler
from .skeleton import CHILDREN, JOINT_NAMES, REST_OFFSETS

_ROT = {"Xrotation": "X", "Yrotation": "Y", "Zrotation": "Z"}
_POS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}


@dataclass
class BvhData:
    """A parsed BVH file.

    ``names (J,)``, ``parents (J,)``, ``offsets (J, 3)`` in file units, ``channels`` per joint (list of
    channel names), ``motion (F, C)`` raw channel values (degrees / file units), ``frame_time`` in s.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    motion: np.ndarray
    frame_time: float
    path: str = "<bvh>"

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        return self.names.index(name)

    def local_transforms(self):
        """Per-frame local rotations ``(F, J, 3, 3)`` and local translations ``(F, J, 3)`` (file units)."""
        F, J = self.motion.shape[0], len(self.names)
        rot = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        trans = np.broadcast_to(self.offsets, (F, J, 3)).copy()
        col = 0
        for j, chans in enumerate(self.channels):
            order, rcols = "", []
            for c in chans:
                if c in _ROT:
                    order += _ROT[c]
                    rcols.append(col)
                elif c in _POS:
                    trans[:, j, _POS[c]] += self.motion[:, col]
                else:
                    raise ValueError(f"{self.path}: joint {self.names[j]!r} has unknown channel {c!r}")
                col += 1
            if order:
                rot[:, j] = euler_to_matrix(np.deg2rad(self.motion[:, rcols]), order)
        return rot, trans


def read_bvh(path) -> BvhData:
    from .mocap_formats import read_text

    path = Path(path)
    return parse_bvh(read_text(path), str(path))


def parse_bvh(text: str, source: str = "<bvh>") -> BvhData:
    head, sep, motion_txt = text.partition("MOTION")
    if not sep:
        raise ValueError(f"{source}: no MOTION section (not a BVH file?)")
    tokens = head.split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise ValueError(f"{source}: expected 'HIERARCHY' at the start, got {tokens[:1]}")
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    i, pending = 1, None
    while i < len(tokens):
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            pending = tokens[i + 1]
            i += 2
        elif t == "End":
            pending = f"{names[stack[-1]]}_End"
            i += 2
        elif t == "{":
            names.append(pending)
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            stack.append(len(names) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            offsets[stack[-1]] = [float(v) for v in tokens[i + 1 : i + 4]]
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            channels[stack[-1]] = tokens[i + 2 : i + 2 + n]
            i += 2 + n
        else:
            raise ValueError(f"{source}: unexpected token {t!r} in HIERARCHY")
    if not names:
        raise ValueError(f"{source}: HIERARCHY defines no joints")
    m = re.search(r"Frames:\s*(\d+)\s*Frame Time:\s*([0-9.eE+-]+)", motion_txt)
    if not m:
        raise ValueError(f"{source}: MOTION section lacks 'Frames:' / 'Frame Time:'")
    frames, frame_time = int(m.group(1)), float(m.group(2))
    if frame_time <= 0:
        raise ValueError(f"{source}: Frame Time must be > 0, got {frame_time}")
    n_ch = sum(len(c) for c in channels)
    try:
        values = np.array(motion_txt[m.end():].split(), dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{source}: MOTION data is not numbers ({e})") from None
    if values.size != frames * n_ch:
        got = values.size / max(n_ch, 1)
        raise ValueError(f"{source}: header says {frames} frames x {n_ch} channels, file holds {got:g} frames")
    return BvhData(names, np.array(parents), np.array(offsets, dtype=np.float64), channels,
                   values.reshape(frames, n_ch), frame_time, source)


# ---------------------------------------------------------------------------------------------- writer

_SMPL_ORDER = "ZYX"


_UNITS = {"m": 1.0, "cm": 100.0}


def bvh_scale(units: str) -> float:
    """File units per metre for ``units`` ``m`` or ``cm``."""
    if units not in _UNITS:
        raise ValueError(f"BVH units {units!r}: expected one of {', '.join(_UNITS)}")
    return _UNITS[units]


def bvh_names(names: str) -> tuple[str, ...]:
    """Joint names of a written BVH: ``smpl`` (``pelvis``, ``left_hip``, ...) or ``mixamo`` (``mixamorig:Hips``, ...)."""
    from .retarget import MIXAMO_NAMES

    table = {"smpl": JOINT_NAMES, "mixamo": MIXAMO_NAMES}
    if names not in table:
        raise ValueError(f"BVH joint names {names!r}: expected one of {', '.join(table)}")
    return table[names]


def write_bvh(path, local_rot: np.ndarray, root_pos: np.ndarray, fps: float = 60.0,
              offsets: np.ndarray = REST_OFFSETS, units: str = "m", names: str = "smpl") -> None:
    """Write an SMPL-24 motion as BVH (``(T, 24, 3, 3)``, ``(T, 3)``) in ``units`` ``m`` or ``cm`` with
    ``names`` ``smpl`` or ``mixamo``.

    Offsets are the skeleton's rest offsets; the root OFFSET is zero and its position channels hold the
    pelvis position, so :func:`udp_edge.motion.load_motion` reads the poses back unchanged (either names,
    either units). Hands are written as End Sites-free joints so every SMPL joint keeps its rotation.
    """
    T = local_rot.shape[0]
    scale = bvh_scale(units)
    lines = bvh_hierarchy(offsets, bvh_names(names), scale) + ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / fps:.8f}"]
    Path(path).write_text("\n".join(lines) + "\n" + bvh_rows(local_rot, np.asarray(root_pos) * scale))


def bvh_hierarchy(offsets: np.ndarray = REST_OFFSETS, names: tuple[str, ...] = JOINT_NAMES,
                  scale: float = 1.0) -> list[str]:
    """The HIERARCHY section of the SMPL-24 skeleton as lines (channels in :func:`bvh_rows` order), offsets
    times ``scale`` (file units per metre)."""
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        kind = "ROOT" if j == 0 else "JOINT"
        off = [0.0, 0.0, 0.0] if j == 0 else np.asarray(offsets[j]) * scale
        lines.append(f"{ind}{kind} {names[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        rch = " ".join(f"{a}rotation" for a in _SMPL_ORDER)
        lines.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition {rch}" if j == 0 else f"{ind}  CHANNELS 3 {rch}")
        for c in CHILDREN[j]:
            emit(c, depth + 1)
        if not CHILDREN[j]:
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET 0.000000 0.000000 0.000000")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(0, 0)
    return lines


def bvh_rows(local_rot: np.ndarray, root_pos: np.ndarray) -> str:
    """MOTION rows for ``(T, 24, 3, 3)``, ``(T, 3)``, each ending in a newline."""
    T = local_rot.shape[0]
    eul = np.rad2deg(matrix_to_euler(local_rot[:, _dfs_order()], _SMPL_ORDER))  # (T, 24, 3)
    data = np.concatenate([root_pos.reshape(T, 3), eul.reshape(T, -1)], 1)
    return "".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in data)


def _dfs_order() -> list[int]:
    out: list[int] = []

    def visit(j: int) -> None:
        out.append(j)
        for c in CHILDREN[j]:
            visit(c)

    visit(0)
    return out
