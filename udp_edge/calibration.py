"""Calibration from a few seconds standing still in a known pose (T-pose or N-pose).

Model of what the tags report while the body is in the known pose with segment orientations ``G_s``::

    R_meas_s = H · G_s · M_s        a_meas = H · a        d_ij = scale · d_pose_ij + b_i + b_j

* ``M_s``: each tag's mounting on its segment (recovered per tag);
* ``H``: the common heading between the tags' world frame and the body (a yaw). Heading is not
  observable from orientations alone, so, as in the TransPose/PIP live demos where a reference IMU defines
  it, it is taken from the **pelvis tag**: wear it with its x axis level (any tilt is absorbed into its
  mounting, its yaw defines "forward");
* ``scale``: body size relative to the neutral SMPL body; ``b_i``: per-tag UWB ranging bias (antenna
  delay), so each pair's bias is ``b_i + b_j``. 7 unknowns from 15 pair distances, least squares.

Applying a calibration: ``R = Hᵀ R_meas M_sᵀ`` (the segment's orientation), ``a = Hᵀ a_meas``,
``d_ij −= b_i + b_j``, and the Poser runs with ``scale``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .placement import DEFAULT_PLACEMENT, NUM_SENSORS, PAIRS, ROOT
from .rotations import angle_between_rotations, axis_angle_to_matrix, is_rotation, project_to_rotation
from .skeleton import BODY_SCALE_RANGE, REST_OFFSETS, forward_kinematics
from .synthesis import pairwise_distances

NPOSE_SHOULDER_DEG = 75.0
CALIBRATION_POSES = ("tpose", "npose")
MAX_TAG_BIAS_M = 1.0  # a UWB antenna delay is centimetres; a metre is no bias a tag has (a file's, checked on load)


class CalibrationError(ValueError):
    pass


def pose_rotations(pose: str) -> np.ndarray:
    """Local rotations ``(24, 3, 3)`` of the calibration pose (``tpose`` or ``npose``, arms down by 75°)."""
    R = np.broadcast_to(np.eye(3), (24, 3, 3)).copy()
    if pose == "npose":
        a = np.deg2rad(NPOSE_SHOULDER_DEG)
        R[16] = axis_angle_to_matrix(np.array([0.0, 0.0, -a]))
        R[17] = axis_angle_to_matrix(np.array([0.0, 0.0, a]))
    elif pose != "tpose":
        raise CalibrationError(f"--pose {pose!r}: expected 'tpose' or 'npose'")
    return R


def _yaw(R: np.ndarray) -> np.ndarray:
    """Rotation about y that best matches ``R``'s heading (its x axis projected on the ground)."""
    x = R[:, 0]
    ang = np.arctan2(-x[2], x[0])
    return axis_angle_to_matrix(np.array([0.0, ang, 0.0]))


@dataclass
class Calibration:
    heading: np.ndarray  # (3, 3) H
    mounting: np.ndarray  # (6, 3, 3) M_s
    tag_bias_m: np.ndarray  # (6,) b_i
    scale: float
    pose: str
    residual_cm: float  # RMS of the distance fit

    @property
    def pair_bias_m(self) -> np.ndarray:
        b = self.tag_bias_m[:, None] + self.tag_bias_m[None, :]
        np.fill_diagonal(b, 0.0)
        return b

    def apply(self, acc: np.ndarray, ori: np.ndarray, dist: np.ndarray):
        """Correct ``acc (..., 6, 3)``, ``ori (..., 6, 3, 3)``, ``dist (..., 6, 6)`` readings."""
        Ht = self.heading.T
        ori_c = Ht @ ori @ np.swapaxes(self.mounting, -1, -2)
        acc_c = acc @ self.heading  # (Hᵀ a) as row vectors
        return acc_c, ori_c, dist - self.pair_bias_m

    def to_dict(self) -> dict:
        return {"format": "udp-edge-calibration/1", "pose": self.pose, "scale": self.scale,
                "heading": self.heading.tolist(), "mounting": self.mounting.tolist(),
                "tag_bias_m": self.tag_bias_m.tolist(), "residual_cm": self.residual_cm}

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path) -> "Calibration":
        """A calibration file (:meth:`save`'s), every field checked: a file edited by hand or written by another
        tool is refused with the field it gets wrong, never applied half-read (a heading that is no rotation
        would turn every tag reading into one the Poser rejects)."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise CalibrationError(f"{path}: cannot read calibration ({e})") from e
        if not isinstance(d, dict):
            raise CalibrationError(f"{path}: expected a JSON object (udp-edge calibrate's output), got a {type(d).__name__}")
        if d.get("format") != "udp-edge-calibration/1":
            raise CalibrationError(f"{path}: field 'format': expected 'udp-edge-calibration/1', got {d.get('format')!r}")

        def field(name: str, shape: tuple, what: str) -> np.ndarray:
            if name not in d:
                raise CalibrationError(f"{path}: field {name!r} is missing (expected {what})")
            try:
                a = np.asarray(d[name], float)
            except (TypeError, ValueError):
                raise CalibrationError(f"{path}: field {name!r}: expected {what}, got {json.dumps(d[name])[:60]}") from None
            if a.shape != shape:
                raise CalibrationError(f"{path}: field {name!r}: expected {what}, got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise CalibrationError(f"{path}: field {name!r}: expected finite numbers, got {json.dumps(d[name])[:60]}")
            return a

        heading = field("heading", (3, 3), "a 3×3 rotation matrix")
        mounting = field("mounting", (NUM_SENSORS, 3, 3), f"{NUM_SENSORS} rotation matrices, one per tag")
        bias = field("tag_bias_m", (NUM_SENSORS,), f"{NUM_SENSORS} UWB biases in metres, one per tag")
        scale = float(field("scale", (), "the body scale, a number"))
        residual = float(field("residual_cm", (), "the distance fit's RMS residual in cm, a number"))
        if not is_rotation(heading):
            raise CalibrationError(f"{path}: field 'heading': not a rotation matrix (RᵀR ≠ I or det ≤ 0)")
        bad = [DEFAULT_PLACEMENT.names[s] for s in np.flatnonzero(~is_rotation(mounting))]
        if bad:
            raise CalibrationError(f"{path}: field 'mounting': tag {', '.join(bad)}: not a rotation matrix (RᵀR ≠ I or det ≤ 0)")
        if np.abs(bias).max() > MAX_TAG_BIAS_M:
            raise CalibrationError(f"{path}: field 'tag_bias_m': expected biases within ±{MAX_TAG_BIAS_M:g} m, "
                                   f"got {np.abs(bias).max():.3f} m")
        lo, hi = BODY_SCALE_RANGE
        if not lo < scale < hi:
            raise CalibrationError(f"{path}: field 'scale': expected a body-scale factor in {lo}..{hi}, got {scale:g}")
        if d.get("pose") not in CALIBRATION_POSES:
            raise CalibrationError(f"{path}: field 'pose': expected one of {', '.join(CALIBRATION_POSES)}, got {d.get('pose')!r}")
        return cls(heading, mounting, bias, scale, d["pose"], residual)


def calibrate(acc: np.ndarray, ori: np.ndarray, dist: np.ndarray, mask: np.ndarray | None = None, pose: str = "tpose",
              max_rot_std_deg: float = 3.0, max_dist_std_m: float = 0.05, min_valid: float = 0.8) -> Calibration:
    """Estimate a :class:`Calibration` from ``(T, ...)`` readings of a still, known pose."""
    T = acc.shape[0]
    if T < 30:
        raise CalibrationError(f"calibration needs at least 0.5 s of frames, got {T}")
    tag_ok = np.all(np.isfinite(acc), -1) & np.all(np.isfinite(ori), (-1, -2))
    frac = tag_ok.mean(0)
    if np.any(frac < min_valid):
        bad = [DEFAULT_PLACEMENT.names[i] for i in np.nonzero(frac < min_valid)[0]]
        raise CalibrationError(f"incomplete calibration: tags {bad} were missing in more than "
                               f"{100 * (1 - min_valid):.0f}% of the frames")
    m = np.isfinite(dist) if mask is None else (np.asarray(mask, bool) & np.isfinite(dist))
    pair_frac = m[:, PAIRS[:, 0], PAIRS[:, 1]].mean(0)
    if np.any(pair_frac < 0.5):
        bad = [f"{DEFAULT_PLACEMENT.names[a]}-{DEFAULT_PLACEMENT.names[b]}" for (a, b), f in zip(PAIRS, pair_frac) if f < 0.5]
        raise CalibrationError(f"incomplete calibration: no distance for pairs {bad} in most frames")
    # mean orientation per tag (chordal mean) and stillness
    R_mean = np.stack([project_to_rotation(np.nanmean(ori[tag_ok[:, s], s], 0)) for s in range(NUM_SENSORS)])
    spread = np.array([np.degrees(angle_between_rotations(ori[tag_ok[:, s], s], R_mean[s])).std() for s in range(NUM_SENSORS)])
    d_mean = np.array([np.nanmean(np.where(m[:, a, b], dist[:, a, b], np.nan)) for a, b in PAIRS])
    d_std = np.array([np.nanstd(np.where(m[:, a, b], dist[:, a, b], np.nan)) for a, b in PAIRS])
    if spread.max() > max_rot_std_deg or d_std.max() > max_dist_std_m:
        worst = DEFAULT_PLACEMENT.names[int(spread.argmax())]
        raise CalibrationError(f"moving during calibration: tag {worst} turned {spread.max():.1f}° (std) and "
                               f"distances varied {100 * d_std.max():.1f} cm; stand still in the {pose} for the whole time")
    local = pose_rotations(pose)
    G, J = forward_kinematics(local, np.zeros(3), REST_OFFSETS)
    G_s = DEFAULT_PLACEMENT.sensor_orientations(G)
    H = _yaw(R_mean[ROOT] @ G_s[ROOT].T)  # heading from the pelvis tag
    M = np.swapaxes(G_s, -1, -2) @ H.T @ R_mean
    # distances: d = scale * d_pose + b_i + b_j
    d_pose = pairwise_distances(DEFAULT_PLACEMENT.sensor_positions(G, J))[PAIRS[:, 0], PAIRS[:, 1]]
    A = np.zeros((len(PAIRS), 1 + NUM_SENSORS))
    A[:, 0] = d_pose
    A[np.arange(len(PAIRS)), 1 + PAIRS[:, 0]] = 1.0
    A[np.arange(len(PAIRS)), 1 + PAIRS[:, 1]] = 1.0
    x, *_ = np.linalg.lstsq(A, d_mean, rcond=None)
    resid = float(np.sqrt(np.mean((A @ x - d_mean) ** 2)) * 100)
    scale = float(x[0])
    if not 0.6 < scale < 1.4:
        raise CalibrationError(f"calibration distances imply a body scale of {scale:.2f}; is the pose really a {pose}?")
    return Calibration(H, M, x[1:], scale, pose, resid)


def _still_mean(ori: np.ndarray) -> np.ndarray:
    """Chordal mean ``(6, 3, 3)`` of ``(T, 6, 3, 3)`` tag orientations over the frames each tag is finite in."""
    out = np.empty((NUM_SENSORS, 3, 3))
    for s in range(NUM_SENSORS):
        ok = np.all(np.isfinite(ori[:, s]), (-1, -2))
        if not ok.any():
            raise CalibrationError(f"reset: tag {DEFAULT_PLACEMENT.names[s]} sent no orientation in the last frames")
        out[s] = project_to_rotation(ori[ok, s].mean(0))
    return out


def _is_identity(cal: Calibration) -> bool:
    return bool(np.array_equal(cal.heading, np.eye(3)) and np.array_equal(cal.mounting, np.broadcast_to(np.eye(3), (6, 3, 3)))
                and not np.any(cal.tag_bias_m))


class LiveCalibration:
    """One person's calibration during a session, and the resets SlimeVR users know, without restarting.

    Applies the current :class:`Calibration` (None: identity mounting and heading, no biases, scale 1) to each
    frame of raw readings, and keeps the last ``keep_s`` seconds of them so a reset can re-estimate from what
    the person just did:

    * :meth:`reset_heading`: the person faces forward (any pose): the heading ``H`` becomes the pelvis
      segment's current yaw; mounting, biases and scale stay.
    * :meth:`reset_mounting`: the person stands in the calibration ``pose``: each tag's mounting ``M_s`` is
      re-estimated under the current heading; heading, biases and scale stay.
    * :meth:`reset_full`: the person stands still in ``pose``: everything (:func:`calibrate`) is re-estimated.

    Each reset returns the new calibration and, with ``path``, saves it there (the file ``--calibration``
    reads). Not thread-safe: call the resets from the thread that feeds the stream (``udp-edge stream`` queues
    the page's and the control port's requests and runs them between frames).
    """

    def __init__(self, calibration: Calibration | None = None, pose: str = "tpose", keep_s: float = 3.0,
                 fps: float = 60.0, path=None):
        pose_rotations(pose)  # checks the name
        self.pose, self.path = pose, path
        self.calibration = calibration or Calibration(np.eye(3), np.broadcast_to(np.eye(3), (6, 3, 3)).copy(),
                                                      np.zeros(NUM_SENSORS), 1.0, pose, 0.0)
        from collections import deque

        self._raw: deque = deque(maxlen=max(1, int(round(keep_s * fps))))
        self.fps = float(fps)
        self.resets: list[str] = []  # what was reset, in order

    def apply(self, acc: np.ndarray, ori: np.ndarray, dist: np.ndarray, mask=None):
        """One frame's raw ``acc (6, 3)``, ``ori (6, 3, 3)``, ``dist (6, 6)`` -> calibrated, remembered for resets."""
        self._raw.append((np.array(acc, float), np.array(ori, float), np.array(dist, float),
                          None if mask is None else np.array(mask, bool)))
        if self._identity:  # uncalibrated: nothing to correct (spares the streamed frame the products)
            return acc, ori, dist
        return self.calibration.apply(acc, ori, dist)

    def _recent(self, seconds: float):
        n = min(len(self._raw), max(1, int(round(seconds * self.fps))))
        if n < 1 or not self._raw:
            raise CalibrationError("reset: no frames yet")
        rows = list(self._raw)[-n:]
        acc, ori, dist = (np.stack([r[k] for r in rows]) for k in range(3))
        mask = None if any(r[3] is None for r in rows) else np.stack([r[3] for r in rows])
        return acc, ori, dist, mask

    @property
    def calibration(self) -> Calibration:
        return self._cal

    @calibration.setter
    def calibration(self, cal: Calibration) -> None:
        self._cal, self._identity = cal, _is_identity(cal)

    def _done(self, what: str, cal: Calibration) -> Calibration:
        self.calibration = cal
        self.resets.append(what)
        if self.path is not None:
            cal.save(self.path)
        return cal

    def reset_heading(self, seconds: float = 0.25) -> Calibration:
        """Facing forward now: the pelvis segment's yaw over the last ``seconds`` becomes the heading."""
        from dataclasses import replace

        _, ori, _, _ = self._recent(seconds)
        R = _still_mean(ori)[ROOT] @ self.calibration.mounting[ROOT].T  # world-from-pelvis segment
        return self._done("heading", replace(self.calibration, heading=_yaw(R)))

    def reset_mounting(self, pose: str | None = None, seconds: float = 1.0) -> Calibration:
        """Standing in ``pose`` (the calibration pose by default) for the last ``seconds``: new mountings."""
        from dataclasses import replace

        pose = pose or self.pose
        _, ori, _, _ = self._recent(seconds)
        G, _ = forward_kinematics(pose_rotations(pose), np.zeros(3), REST_OFFSETS)
        G_s = DEFAULT_PLACEMENT.sensor_orientations(G)
        M = np.swapaxes(G_s, -1, -2) @ self.calibration.heading.T @ _still_mean(ori)
        return self._done("mounting", replace(self.calibration, mounting=M, pose=pose))

    def reset_full(self, pose: str | None = None, seconds: float = 1.0) -> Calibration:
        """Standing still in ``pose`` for the last ``seconds`` (at least 0.5 s): heading, mountings, UWB biases
        and body scale re-estimated (:func:`calibrate`)."""
        acc, ori, dist, mask = self._recent(seconds)
        return self._done("full", calibrate(acc, ori, dist, mask, pose=pose or self.pose))
