"""Optional output smoothing, identical in streaming and offline use.

* ``"gaussian"``: the paper's σ = 2 Gaussian over 6D rotations and translation, truncated at 4σ (17 taps),
  applied causally with a **delay of 4σ = 8 frames** (133 ms at 60 Hz): a frame is emitted once its 8
  successors are in. The first frames see the first frame repeated in the past and :meth:`flush`
  repeats the last one, i.e. ``scipy.ndimage.gaussian_filter1d(mode='nearest')``.
* ``"causal"``: exponential moving average with time constant σ frames; no delay.

Rotations are re-orthonormalised (Gram–Schmidt) and FK is re-run on the smoothed values.
"""
from __future__ import annotations

import numpy as np

from .placement import DEFAULT_PLACEMENT
from .rotations import matrix_to_axis_angle, matrix_to_rotation_6d, rotation_6d_to_matrix
from .skeleton import forward_kinematics


def gaussian_kernel(sigma: float = 2.0, truncate: float = 4.0) -> np.ndarray:
    r = int(truncate * sigma + 0.5)
    x = np.arange(-r, r + 1)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


class Smoother:
    def __init__(self, kind: str, offsets: np.ndarray, sigma: float = 2.0, fps: float = 60.0, placement=None):
        if kind not in ("gaussian", "causal"):
            raise ValueError(f"smoothing {kind!r}: expected None, 'gaussian' or 'causal'")
        self.kind, self.offsets, self.fps = kind, offsets, fps
        self.placement = placement or DEFAULT_PLACEMENT
        self.kernel = gaussian_kernel(sigma)
        self.r = len(self.kernel) // 2
        self.alpha = 1.0 - np.exp(-1.0 / sigma)
        self.delay = self.r if kind == "gaussian" else 0
        self._rows: list = []  # raw PoseSequence chunks not emitted yet
        self._buf: np.ndarray | None = None  # 6D+translation of the window: r past frames + pending ones
        self._ema = None

    def _finish(self, vec: np.ndarray, seq, idx: np.ndarray):
        """Rebuild a PoseSequence from smoothed vectors ``(S, 147)`` and the raw rows ``idx`` of ``seq``."""
        from .poser import PoseSequence

        local = rotation_6d_to_matrix(vec[:, :144].reshape(-1, 24, 6))
        trans = vec[:, 144:147]
        g, joints = forward_kinematics(local, trans, self.offsets)
        sensors = self.placement.sensor_positions(g, joints)
        q = {k: v[idx] for k, v in seq.quality.items()}
        return PoseSequence(local, matrix_to_axis_angle(local).reshape(-1, 72), trans, joints, sensors,
                            seq.timestamp[idx], seq.compute_ms[idx], q, seq.fps)

    def __call__(self, seq):
        """Raw chunk -> smoothed chunk (possibly shorter by the delay)."""
        vec = np.concatenate([matrix_to_rotation_6d(seq.local_rot).reshape(len(seq), 144), seq.translation], -1)
        if self.kind == "causal":
            out = np.empty_like(vec)
            e = vec[0] if self._ema is None else self._ema
            for i, v in enumerate(vec):  # a 147-vector recurrence: negligible next to the model
                e = e + self.alpha * (v - e)
                out[i] = e
            self._ema = e
            return self._finish(out, seq, np.arange(len(seq)))
        from .poser import _concat

        if self._buf is None:  # 'nearest' padding: the first frame repeated into the past
            self._buf = np.repeat(vec[:1], self.r, 0)
        self._rows.append(seq)
        self._buf = np.concatenate([self._buf, vec])
        return self._drain(_concat(self._rows, seq.fps), final=False)

    def _drain(self, pending, final: bool):
        r = self.r
        buf = self._buf
        if final:
            buf = np.concatenate([buf, np.repeat(buf[-1:], r, 0)])
        n_out = len(buf) - 2 * r
        if n_out <= 0:
            return None
        win = np.lib.stride_tricks.sliding_window_view(buf, 2 * r + 1, axis=0)[:n_out]  # (n, 147, 17)
        sm = win @ self.kernel
        res = self._finish(sm, pending, np.arange(n_out))
        from .poser import PoseSequence

        keep = np.arange(n_out, len(pending))
        self._rows = [PoseSequence(*(getattr(pending, k)[keep] for k in ("local_rot", "axis_angle", "translation",
                                                                           "joints", "sensors", "timestamp",
                                                                           "compute_ms")),
                                   {k: v[keep] for k, v in pending.quality.items()}, pending.fps)] if len(keep) else []
        self._buf = self._buf[n_out:]
        return res

    def flush(self):
        if self.kind != "gaussian" or not self._rows:
            return None
        from .poser import _concat

        return self._drain(_concat(self._rows, self._rows[0].fps), final=True)
