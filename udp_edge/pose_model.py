"""One model, many people: a shared, read-only :class:`PoseModel` and a stream per person.

    model = PoseModel.load()                       # graphs, sampler settings, manifest: loaded once
    a, b = model.create_stream(seed=0), model.create_stream(seed=1)
    pose = a.push(frame)                           # one person, as Poser.push
    poses = model.push_many([a, b], [fa, fb])      # everyone's next frame, one onnxruntime call per graph

A stream is a :class:`~udp_edge.poser.Poser` that shares the model's onnxruntime sessions and holds only its
person's state (layout, LSTM states, history, noise, smoother). Thread safety, as onnxruntime's sessions
allow: the model may be shared by any number of threads; each stream is used by one thread at a time.
"""
from __future__ import annotations

import copy
import time

import numpy as np

from .calibration import LiveCalibration
from .pose import Pose
from .poser import Poser, SensorFrame, _finish_streams, _prepare_streams, _sample_streams


class PoseModel:
    """The loaded model and the sampler settings every stream made from it shares (read-only)."""

    def __init__(self, template: Poser):
        self._template = template
        self.ort = template.model
        self._worker = None  # push_many's segment starts, one at a time: one thread, whatever the number of people

    @classmethod
    def load(cls, model_dir=None, **settings) -> "PoseModel":
        """As :meth:`Poser.load` (same settings: steps, guidance, uwb_noise, smoothing, precision, ...);
        ``seed`` and ``scale`` are per stream (:meth:`create_stream`)."""
        return cls(Poser.load(model_dir, **settings))

    @property
    def manifest(self) -> dict:
        return self.ort.manifest

    def create_stream(self, seed: int = 0, scale: float | None = None) -> Poser:
        """A new person's stream (its own state, the model's sessions); ``scale``: this body's size."""
        s = copy.copy(self._template)
        s.seed, s._worker = int(seed), None
        # a person's own calibration and the frames its resets use, not the template's
        s.calibration = LiveCalibration(copy.deepcopy(self._template.calibration.calibration), fps=s.fps)
        if scale is not None:
            s._set_scale(scale)
        s.reset()
        s._model_of = self
        return s

    def push_many(self, streams: list[Poser], frames: list[SensorFrame | None]) -> list[Pose | None]:
        """Each stream's next frame (None: that stream has none this tick) -> each one's pose, as its own
        ``push`` would return it: one onnxruntime call per graph for all the streams with a frame, whatever their
        place in their segment and their body scale. The same poses to float32 rounding (≤ 1e-4 m) with
        float32 LSTM weights; with the 8-bit ones (the packaged model) a rounding apart at batch B and batch 1
        now and then crosses a quantization step, after which that person's poses sit about 1 mm from their
        own ``push``'s (tests/test_pose_model.py)."""
        if len(streams) != len(frames):
            raise ValueError(f"push_many: {len(streams)} streams but {len(frames)} frames")
        for s in streams:
            if getattr(s, "_model_of", None) is not self:
                raise ValueError("push_many: every stream must come from this model's create_stream")
        t0 = time.perf_counter()
        out: list[Pose | None] = [None] * len(streams)
        begun = {}
        for i, (s, f) in enumerate(zip(streams, frames)):
            if f is not None:
                begun[i] = s._begin(f)
        idx = list(begun)
        if not idx:
            return out
        # Every stream with a frame runs in the one batch, wherever it is in its segment and whatever its
        # body's size: streams that joined at different times, skipped a tick or re-primed after a gap are
        # out of step for good, and grouping by segment place would split them into calls of one.
        group = [streams[i] for i in idx]
        inputs = [(f.acc[None], f.ori[None], f.dist[None], None if f.mask is None else np.asarray(f.mask)[None])
                  for f, _ in (begun[i] for i in idx)]
        chunks = _prepare_streams(group, inputs, [np.array([begun[i][1]]) for i in idx])
        if group[0]._fused is not None:
            xs = _sample_streams(group, chunks)
        else:
            xs = [p._sample_steps(c.noise, c.cond, c.lay.dist, c.m, c.ori) for p, c in zip(group, chunks)]
        raws = _finish_streams(group, chunks, xs)
        wrapped = [p for p in group if p._st.n == 0]  # their next frame starts a segment
        if wrapped and group[0].prefetch:
            wrapped[0]._prefetch(wrapped, owner=self)
        for i, p, raw in zip(idx, group, raws):
            out[i] = p._end(raw, t0, share=len(begun))
        return out


__all__ = ["PoseModel"]
