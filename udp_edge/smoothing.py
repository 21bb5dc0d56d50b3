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
from .pose import PoseSequence, pose_sequence
from .rotations import matrix_to_rotation_6d, rotation_6d_to_matrix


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
        self._pending: PoseSequence | None = None  # raw frames not emitted yet
        self._buf: np.ndarray | None = None  # 6D+translation of the window: r past frames + pending ones
        self._ema = None

    def _finish(self, vec: np.ndarray, raw: PoseSequence) -> PoseSequence:
        """Smoothed vectors ``(S, 147)`` with the timestamps and flags of the raw frames ``raw``."""
        local = rotation_6d_to_matrix(vec[:, :144].reshape(-1, 24, 6))
        out = pose_sequence(local, vec[:, 144:147], self.offsets, self.placement, raw.timestamp, raw.compute_ms,
                            raw.quality, raw.fps)
        out.frame = raw.frame
        return out

    def __call__(self, seq: PoseSequence) -> PoseSequence | None:
        """Raw chunk -> smoothed chunk (shorter by the delay while the window fills)."""
        vec = np.concatenate([matrix_to_rotation_6d(seq.local_rot).reshape(len(seq), 144), seq.translation], -1)
        if self.kind == "causal":
            out = np.empty_like(vec)
            e = vec[0] if self._ema is None else self._ema
            for i, v in enumerate(vec):  # a 147-vector recurrence: negligible next to the model
                e = e + self.alpha * (v - e)
                out[i] = e
            self._ema = e
            return self._finish(out, seq)
        if self._buf is None:  # 'nearest' padding: the first frame repeated into the past
            self._buf = np.repeat(vec[:1], self.r, 0)
        self._buf = np.concatenate([self._buf, vec])
        self._pending = seq if self._pending is None else PoseSequence.concat([self._pending, seq], seq.fps)
        return self._drain(final=False)

    def _drain(self, final: bool) -> PoseSequence | None:
        r = self.r
        buf = np.concatenate([self._buf, np.repeat(self._buf[-1:], r, 0)]) if final else self._buf
        n_out = len(buf) - 2 * r
        if n_out <= 0:
            return None
        win = np.lib.stride_tricks.sliding_window_view(buf, 2 * r + 1, axis=0)[:n_out]  # (n, 147, 17)
        res = self._finish(win @ self.kernel, self._pending.take(slice(0, n_out)))
        rest = self._pending.take(slice(n_out, None))
        self._pending = rest if len(rest) else None
        self._buf = self._buf[n_out:]
        return res

    def flush(self) -> PoseSequence | None:
        if self.kind != "gaussian" or self._pending is None:
            return None
        return self._drain(final=True)
