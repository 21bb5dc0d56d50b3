"""The Poser: six tags' readings in, SMPL-24 poses out, causally, on onnxruntime.

Streaming reformulation of the reference (udp_reference_spec.md §10): the Rotation Estimator and the
denoiser LSTM keep one state per diffusion step and advance one frame at a time, so output frame k is
ready right after input frame k. ``push`` feeds one frame; ``estimate`` feeds a whole recording in
chunks of up to one segment through the *same* code path (one LSTM call per chunk instead of per
frame), so both give the same poses for the same seed.

Segments (``segment`` frames, from the model config) start from the previous ``history`` output frames
(inpainting with real history content, fixing spec §11.1); the Rotation Estimator is re-warmed over the
history frames' inputs, as in training. Translation is chained across segments: x, z of a segment are
relative to the last history frame (or to its first frame when there is no history); y is absolute.

Live use: a ``push`` that ends a segment hands the next segment's start (history prefix of every step, the
estimator's state) to a worker thread and returns, so it runs in the time before the next frame arrives
instead of stalling that frame (``prefetch=True``, the default; same arithmetic, same poses).

Robustness: NaN or missing tag readings hold the tag's last valid sample; missing pairs are completed in
the layout and skipped by the guidance; a gap longer than ``gap_s`` (by timestamps) re-primes the stream
without history. Every pose carries :class:`Quality` flags.
"""
from __future__ import annotations

import copy
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from dataclasses import dataclass

import numpy as np

from .diffusion import (ddim_step, ddim_timesteps, ddpm_step, distance_loss_grad, gauss_newton_step, guidance_damping,
                        guidance_gradient)
from .features import MOTION_DIM, TRANS_DIMS, condition, estimator_input, imu_features, motion_to_vector, vector_to_motion
from .layout import LayoutState, forward_fill, spatial_layout, spatial_layout_frames
from .model import OrtModel
from .pose import Pose, PoseSequence, Quality, pose_sequence
from .skeleton import BODY_SCALE_RANGE, NUM_JOINTS, Skeleton
from .smoothing import Smoother
from .placement import DEFAULT_PLACEMENT, HEAD, NUM_SENSORS, PAIRS, Placement
from .anchoring import HeadsetAnchor, check_head_pose
from .map_guidance import MAX_REFINE_ITERS, REFINE_MAX_STEP_DEG, combined_prior, map_step, refine
from .recovery import RECOVER_DEG, RECOVER_ITERS, RECOVER_PRIOR_DEG, measurement_cost, recover, worst_orientation_error
from .rotations import is_rotation, matrix_to_axis_angle


NOISE_BLOCK = 16  # frames of sampler noise drawn at once
SAMPLER_GUIDANCE = ("map", "distance")  # what the sampler's guided steps pull toward (Poser.load's sampler_guidance)
# Readings no tag on one body can give: treated as missing and counted in Quality.rejected_readings.
MAX_PAIR_DISTANCE_M = 3.0  # two tags on one person (fingertip to toe of a 2.2 m body is < 2.6 m)
# 100 g: far past the ±16-32 g range of any body-worn IMU (the wire format itself stops at ±65.5 m/s² per
# axis), yet above the finite-difference spikes (up to ~90 g) that synthesized training and evaluation data
# hold, which the model has learnt to see and which must not be gated.
MAX_ACC_M_S2 = 100 * 9.80665


@dataclass
class SensorFrame:
    """One frame of tag readings: ``acc (6, 3)`` m/s² world frame, ``ori (6, 3, 3)``, ``dist (6, 6)`` m (a pair
    may be given in one direction, e.g. the upper triangle with NaN below, or in both, which are averaged),
    ``mask (6, 6)`` valid pairs (None: every finite pair), ``t`` timestamp in s (None: frame count / fps);
    ``head_pose``: a VR headset's ``(position (3,), rotation (3, 3))`` this frame, None when there is none
    or it lost tracking (:mod:`udp_edge.anchoring`)."""

    acc: np.ndarray
    ori: np.ndarray
    dist: np.ndarray
    mask: np.ndarray | None = None
    t: float | None = None
    head_pose: tuple | None = None  # VR headset: (head joint position (3,), head rotation (3, 3)), SDK world


class _Stream:
    """Everything the causal pass carries between frames."""

    def __init__(self, model: OrtModel):
        md = model.manifest["dims"]
        self.re_shape = (md["estimator_layers"], 1, md["estimator_hidden"])
        self.den_shape = (md["denoiser_layers"], 1, md["denoiser_latent"])
        self.layout = LayoutState.initial()
        self.n = 0  # position in the current segment
        self.frame = 0
        self.hist_out: list[np.ndarray] = []  # world-frame motion vectors
        self.hist_in: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (feat, X, Xbar)
        self.origin = np.zeros(3)
        self.world = np.zeros(3)  # last output translation (world)
        self.re_h = self.re_c = None
        self.den_h = self.den_c = None  # (K, layers, 1, L): one denoiser state per diffusion step
        self.last_acc = np.zeros((NUM_SENSORS, 3))
        self.last_ori = np.broadcast_to(np.eye(3), (NUM_SENSORS, 3, 3)).copy()
        self.last_t: float | None = None
        self.reprimed = False
        self.noise_block: tuple[int, np.ndarray] | None = None  # (block index, (NOISE_BLOCK, 1 or K + 1, 147))
        self.warm_h = self.warm_c = None  # estimator re-warm for the next segment, advanced over its history frames
        self.pending = None  # Future of this stream's next segment start, computed in the idle time after a push
        self.meas_ori = None  # (S, 6, 3, 3) the current chunk's measured orientations (NaN: invalid tag)
        self.ar = False  # the current segment continues from history
        self.seam: np.ndarray | None = None  # (3,) this segment's first-frame translation offset (see _seam)
        self.refine_x: np.ndarray | None = None  # (72,) the last pose's refinement correction (refine_temporal_deg)
        self.last_local: np.ndarray | None = None  # (24, 3, 3) the last emitted pose's rotations (recovery's start)
        self.tracking = False  # the refinement's memory holds a recovered pose (see _refine_streams)


class Poser:
    """Causal UDP pose estimation on onnxruntime. Build with :meth:`load`."""

    def __init__(self, model: OrtModel, steps: int = 5, sampler: str = "ddim", guidance: float | None = None,
                 guidance_start: int | None = None, seed: int = 0, scale: float = 1.0, gap_s: float = 0.5,
                 fps: float = 60.0, smoothing: str | None = None, fused: bool = True, uwb_noise=None,
                 prior_std: float | None = None, prefetch: bool = True, calibration=None, ori_noise=None,
                 ori_prior_deg: float | None = None, refine_iters: int | None = None, refine_temporal_deg=None,
                 refine_prior_deg: float | None = None, sampler_guidance: str | None = None,
                 refine_max_step_deg=None, recover_deg=None):
        cfg = model.config
        self.model = model
        self.T = int(model.schedule.T)
        if sampler == "ddpm":
            if steps != self.T:
                raise ValueError(f"DDPM runs all {self.T} steps; got steps={steps} (use sampler='ddim' to respace)")
            self.timesteps = np.arange(self.T)[::-1].copy()
        elif sampler == "ddim":
            self.timesteps = ddim_timesteps(self.T, steps)
        else:
            raise ValueError(f"sampler {sampler!r}: expected 'ddim' or 'ddpm'")
        self.sampler = sampler
        g = model.manifest.get("guidance", {})
        default = g.get("ddim_fraction", 0.5) if sampler == "ddim" else g.get("lambda", 800.0)
        self.guidance = float(default if guidance is None else guidance)
        if sampler == "ddim" and not 0.0 <= self.guidance <= 1.0:
            raise ValueError(f"guidance: DDIM takes a fraction of the Gauss-Newton step in 0..1, got {self.guidance}")
        self.guidance_start = int(g.get("t_start", 20) if guidance_start is None else guidance_start)
        # Noise-aware guidance: the expected UWB error per pair damps that pair's pull (MAP step).
        self.uwb_noise = g.get("uwb_noise", "clean") if uwb_noise is None else uwb_noise
        self.prior_std = float(g.get("prior_std", 0.05) if prior_std is None else prior_std)
        if not self.prior_std > 0:
            raise ValueError(f"prior_std: expected > 0, got {self.prior_std}")
        self.damping = guidance_damping(_uwb_sigma(self.uwb_noise), self.prior_std)
        # Orientation-aware guidance (map_guidance): the tags' orientations are trusted to ``ori_noise``
        # degrees (scalar or per tag); the model's 'map' fused sampler runs it where it ships one.
        ori_noise = g.get("ori_noise") if ori_noise is None else ori_noise  # the manifest's default, if any
        self.ori_noise = None if ori_noise is None or (isinstance(ori_noise, str) and ori_noise == "off") else _ori_sigma(ori_noise)
        prior_deg = float(g.get("ori_prior_deg", 10.0) if ori_prior_deg is None else ori_prior_deg)
        if not (np.isfinite(prior_deg) and prior_deg > 0):
            raise ValueError(f"ori_prior_deg: expected degrees > 0, got {ori_prior_deg!r}")
        self.ori_prior = float(np.deg2rad(prior_deg))
        # The output's MAP refinement (map_guidance.refine): the manifest's iterations with orientation-aware
        # guidance; distances-only streams (chosen for speed) refine only when asked to.
        if refine_iters is None:
            refine_iters = g.get("refine_iters", 0) if self.ori_noise is not None else 0
        if not (isinstance(refine_iters, (int, np.integer)) and not isinstance(refine_iters, bool)
                and 0 <= refine_iters <= MAX_REFINE_ITERS):
            raise ValueError(f"refine_iters: expected a whole number of iterations 0..{MAX_REFINE_ITERS}, got {refine_iters!r}")
        self.refine_iters = int(refine_iters)
        # A stream's refinement keeps its previous correction as a second prior (map_guidance.refine's
        # sigma_t): the manifest's guidance.refine_temporal_deg, 'off' / 0: each frame on its own.
        temporal = g.get("refine_temporal_deg") if refine_temporal_deg is None else refine_temporal_deg
        if temporal is None or (isinstance(temporal, str) and temporal == "off"):
            temporal = 0.0
        t = float(temporal) if isinstance(temporal, (int, float, np.number)) and not isinstance(temporal, bool) else np.nan
        if not (np.isfinite(t) and t >= 0):
            raise ValueError(f"refine_temporal_deg: expected degrees > 0, 0 or 'off', got {refine_temporal_deg!r}")
        self.refine_sigma_t = float(np.deg2rad(t)) if t > 0 else None
        # the refinement's prior around the sampled pose: the manifest's guidance.refine_prior_deg, else the
        # sampler's (ori_prior_deg)
        rp = g.get("refine_prior_deg", prior_deg) if refine_prior_deg is None else refine_prior_deg
        if not _is_degrees(rp):
            raise ValueError(f"refine_prior_deg: expected degrees > 0, got {refine_prior_deg!r}")
        self.refine_prior = float(np.deg2rad(rp))
        # The refinement's trust region (map_guidance.step_scale): no joint's correction changes by more than
        # this per iteration, where the linearisation holds. Without it a frame far off its tags (a segment
        # start after a fast turn) took a 136° step into a wrong pose that the stream's memory then kept
        # (MODEL_CARD.md). The manifest's guidance.refine_max_step_deg, else REFINE_MAX_STEP_DEG; 'off': none.
        self.refine_max_step = _radians_or_off(
            g.get("refine_max_step_deg", REFINE_MAX_STEP_DEG) if refine_max_step_deg is None else refine_max_step_deg,
            "refine_max_step_deg", refine_max_step_deg)
        # Recovery from the wrong basin (udp_edge.recovery): a refined pose with a segment more than this far
        # from its tag is tried again from the stream's last pose and from one rebuilt from the tags, and the
        # one that agrees best with the measurements is kept. The manifest's guidance.recover_deg, else
        # RECOVER_DEG; 'off': never. It needs the refinement and orientation-aware guidance.
        rc = _radians_or_off(g.get("recover_deg", RECOVER_DEG) if recover_deg is None else recover_deg,
                             "recover_deg", recover_deg)
        self.recover = rc if self.refine_iters and self.ori_noise is not None else None
        # Where the orientations enter: 'map' (the sampler's guided steps take the MAP step over distances and
        # orientations, and the refinement after), or 'distance' (the sampler's steps pull toward the distances
        # only, the cheaper graph; the orientations enter through the refinement alone).
        sg = g.get("sampler_guidance", "map") if sampler_guidance is None else sampler_guidance
        if sg not in SAMPLER_GUIDANCE:
            raise ValueError(f"sampler_guidance: expected one of {SAMPLER_GUIDANCE}, got {sampler_guidance!r}")
        self.sampler_guidance = sg if self.ori_noise is not None else "distance"
        self._map_sampler = self.sampler_guidance == "map"
        sig = _uwb_sigma(self.uwb_noise)
        iu = np.triu_indices(NUM_SENSORS, 1)
        # an exact-distance pair still gets 5 mm: the step is a MAP step, not an exact constraint
        self._pair_sigma = np.full(15, 0.005) if sig is None else np.maximum(sig[iu], 0.005)
        # One onnxruntime call per frame when the model ships a fused graph for these DDIM steps.
        use_fused = fused and sampler == "ddim"
        self._fused = (model.fused_sampler(self.timesteps, self.guidance_start,
                                           "map" if self._map_sampler else "distance") if use_fused else None)
        if self.ori_noise is not None:  # the MAP step's damping σ²/σ_p² per residual (map_guidance.map_step)
            self._map_damping = np.square(self._pair_sigma) / self.ori_prior**2
            self._ori_damping = np.square(self.ori_noise) / self.ori_prior**2
        # The refinement's graph where the model ships one (the sampler's graph path; the per-step loop and
        # DDPM keep the numpy reference, which the graph mirrors: tests/test_model_export.py)
        self._refiner = model.refiner if use_fused else None
        self.seed = int(seed)
        self._set_scale(scale)
        self.H = int(cfg["history"])
        self.N = int(cfg["segment"])
        self.gap_s = float(gap_s)
        self.fps = float(fps)
        self.smoothing = smoothing
        # Start the next segment (history prefix, estimator state) in a worker thread as soon as a push has
        # returned the segment's last pose, in the time before the next frame arrives (live use only).
        self.prefetch = bool(prefetch)
        self._worker = None
        self.calibration = _live_calibration(calibration, fps)
        if calibration is not None and scale == 1.0:
            self._set_scale(self.calibration.calibration.scale)
        self.reset()

    def _set_scale(self, scale: float) -> None:
        """The body: the skeleton and tag placement the model was trained and exported with (its manifest),
        scaled uniformly as in training (bones and tag offsets grow together)."""
        lo, hi = BODY_SCALE_RANGE
        if not lo < scale < hi:
            raise ValueError(f"scale: expected a body-scale factor in {lo}..{hi}, got {scale}")
        self.scale = float(scale)
        man = self.model.manifest
        skel = Skeleton.from_dict(man["skeleton"]) if "skeleton" in man else Skeleton.neutral()
        place = Placement.from_dict(man["placement"], "model manifest placement") if "placement" in man else DEFAULT_PLACEMENT
        self.skeleton = Skeleton(skel.offsets * self.scale)
        self.placement = Placement(place.joints, place.offsets * self.scale)

    @classmethod
    def load(cls, model_dir=None, *, steps: int = 5, sampler: str = "ddim", guidance: float | None = None,
             guidance_start: int | None = None, uwb_noise=None, prior_std: float | None = None, seed: int = 0,
             scale: float = 1.0, smoothing: str | None = None, gap_s: float = 0.5, fps: float = 60.0,
             fused: bool = True, prefetch: bool = True, threads: int = 1, precision: str = "int8",
             frame_threads: int = 1, calibration=None, ori_noise=None, ori_prior_deg: float | None = None,
             refine_iters: int | None = None, refine_temporal_deg=None, refine_prior_deg: float | None = None,
             sampler_guidance: str | None = None, refine_max_step_deg=None, recover_deg=None) -> "Poser":
        """Poser on the packaged default model (``model_dir=None``) or an exported model directory.

        Sampling: ``steps`` diffusion steps of ``sampler`` (``'ddim'``, or ``'ddpm'`` with 50 steps for the
        authors' procedure); guidance from step ``guidance_start`` down (None: the manifest's). ``seed`` seeds
        the sampler's noise. ``scale``: body size relative to the neutral SMPL body (bones and tag offsets
        together; ``udp-edge calibrate`` measures it). ``smoothing``: None, ``'gaussian'`` (the paper's,
        8 frames of delay) or ``'causal'`` (EMA). ``gap_s``: a timestamp gap longer than this restarts the
        stream. ``fps``: the frame rate pushed. ``fused``: the fused per-frame DDIM + guidance graph (False:
        one onnxruntime call per step, guidance in numpy; the same poses). ``prefetch``: start the next
        segment's work in a worker thread in the idle time after a push. ``prior_std``: the guidance prior's
        std (None: the manifest's).

        ``threads`` is onnxruntime's intra-op thread count for batched and sequence calls (2 helps long
        offline ``estimate`` calls); a streamed frame's calls run on ``frame_threads`` (default 1: a frame's
        nodes are too small to split, and live frames split over 2 cores are slower; frames back to back of
        the `paper`-size config gain from 2, BENCHMARKS.md).
        ``guidance=None`` uses the manifest's default (DDIM: fraction of the Gauss–Newton step; DDPM: λ);
        0 disables guidance. ``uwb_noise`` is the UWB error the DDIM guidance expects (``'clean'``,
        ``'uip'``: the UIP-DB per-pair table, a float scaling it, or a ``(6, 6)`` std array in m; None: the
        manifest's, ``'uip'`` for the packaged model): noisier pairs pull the pose less. ``precision``:
        ``'int8'`` runs the 8-bit per-frame graphs (fastest streaming), ``'fp32'`` the float32 sequence
        graphs (fastest :meth:`estimate_batch`); their poses differ by the quantization (~2 mm), while
        ``push`` and ``estimate`` of one Poser always agree.

        ``calibration``: this person's :class:`~udp_edge.calibration.Calibration` (or a path to its JSON, or a
        :class:`~udp_edge.calibration.LiveCalibration`), applied to every frame before the model; its body
        scale is used unless ``scale`` is given. The resets (:meth:`reset_heading`, :meth:`reset_mounting`,
        :meth:`reset_full`) work with or without one.

        ``ori_noise``: degrees (one, or one per tag) of orientation error to expect; the DDIM guidance then
        pulls each pose toward the six measured segment orientations as well as the distances
        (:mod:`udp_edge.map_guidance`): in the model's fused ``'map'`` sampler when it ships one for these
        steps (the packaged model does, for DDIM-5), else in the per-step loop; DDPM's x̂₀ then gets the same
        MAP step in place of λ-guidance's distance gradient. None: the manifest's
        ``guidance.ori_noise`` (distances only where it has none); ``'off'``: distances only.
        ``ori_prior_deg``: the MAP step's prior std per joint rotation around the denoiser's x̂₀ (degrees;
        default the manifest's ``guidance.ori_prior_deg``, else 10): smaller trusts the denoiser more.
        ``refine_iters``: Gauss–Newton iterations of the output's MAP refinement
        (:func:`udp_edge.map_guidance.refine`: each pose moved to agree with its frame's distances and
        orientations, within the same prior around the sampled pose; the model's own history is left as
        sampled). None: the manifest's ``guidance.refine_iters`` with orientation-aware guidance, 0 with
        distances only; 0: off. It runs in the model's ``map_refine.onnx`` graph where it ships one (the
        packaged model does), else in numpy (BENCHMARKS.md has the cost of each).
        ``refine_temporal_deg``: a stream's refinement also keeps near its previous frame's correction, within
        this many degrees per joint (:func:`udp_edge.map_guidance.refine`'s ``sigma_t``): the correction then
        follows the measurements over time instead of each frame's noise. None: the manifest's
        ``guidance.refine_temporal_deg`` (off where it has none); 0 or ``'off'``: each frame on its own.
        ``refine_prior_deg``: the refinement's prior std per joint around the sampled pose (degrees; None: the
        manifest's ``guidance.refine_prior_deg``, else ``ori_prior_deg``).
        ``sampler_guidance``: with orientation-aware guidance, what the sampler's guided steps pull toward:
        ``'map'`` (distances and orientations, then the refinement) or ``'distance'`` (distances only, the
        cheaper fused graph; the orientations then enter through the refinement alone). None: the manifest's
        ``guidance.sampler_guidance``, else ``'map'``.
        ``refine_max_step_deg``: the refinement's trust region, the most any joint's correction may change in
        one iteration (degrees; None: the manifest's ``guidance.refine_max_step_deg``, else
        :data:`~udp_edge.map_guidance.REFINE_MAX_STEP_DEG`; ``'off'``: no limit).
        ``recover_deg``: a refined pose with a segment more than this many degrees from its tag is in the wrong
        basin (a limb on the wrong side of the body, which the refinement's local search cannot leave); it is
        refined again from the stream's last pose and from a pose rebuilt from the tags
        (:func:`udp_edge.recovery.recover`), and the one that agrees best with the frame's measurements is
        emitted (``pose.quality.recovered``). The model's history is left as sampled. None: the manifest's
        ``guidance.recover_deg``, else :data:`RECOVER_DEG`; ``'off'``: never. Only with the refinement.
        """
        model = OrtModel.load(model_dir, threads=threads, precision=precision, frame_threads=frame_threads)
        return cls(model, steps=steps, sampler=sampler, guidance=guidance, guidance_start=guidance_start, seed=seed,
                   scale=scale, gap_s=gap_s, fps=fps, smoothing=smoothing, fused=fused, uwb_noise=uwb_noise,
                   prior_std=prior_std, prefetch=prefetch, calibration=calibration, ori_noise=ori_noise,
                   ori_prior_deg=ori_prior_deg, refine_iters=refine_iters, refine_temporal_deg=refine_temporal_deg,
                   refine_prior_deg=refine_prior_deg, sampler_guidance=sampler_guidance,
                   refine_max_step_deg=refine_max_step_deg, recover_deg=recover_deg)

    def reset(self) -> None:
        """Forget the stream (new recording)."""
        self._st = _Stream(self.model)
        self._smoother = None if self.smoothing is None else Smoother(self.smoothing, self.skeleton.offsets, fps=self.fps,
                                                                        placement=self.placement)
        self._held: deque[Pose] = deque()  # poses drained from the smoother at a gap, handed out by push
        self.anchor = HeadsetAnchor(fps=self.fps)
        self._hmd: dict[int, np.ndarray] = {}  # frame -> headset position, until that frame's pose is out

    @property
    def delay_frames(self) -> int:
        """Frames between an input and its pose: 8 with ``smoothing='gaussian'``, else 0."""
        return 0 if self._smoother is None else self._smoother.delay

    def _smooth(self, seq: PoseSequence) -> PoseSequence | None:
        return seq if self._smoother is None else self._smoother(seq)

    def flush(self) -> list[Pose]:
        """End of stream: the poses still held back by look-ahead smoothing (with their own frame numbers)."""
        rest = self._smoother.flush() if self._smoother is not None else None
        out = list(self._held) + ([] if rest is None else [rest[i] for i in range(len(rest))])
        self._held.clear()
        return out

    # ------------------------------------------------------------------------------------ public API

    def reset_heading(self, seconds: float = 0.25):
        """Heading (yaw) reset: the person faces forward now. Returns the new calibration (saved to its file
        when the stream has one); mounting, UWB biases and body scale stay."""
        return self.calibration.reset_heading(seconds)

    def reset_mounting(self, pose: str | None = None, seconds: float = 1.0):
        """Mounting reset: the person has stood in the calibration ``pose`` for the last ``seconds``."""
        return self.calibration.reset_mounting(pose, seconds)

    def reset_full(self, pose: str | None = None, seconds: float = 1.0):
        """Full reset: the person has stood still in ``pose`` for the last ``seconds``: heading, mountings, UWB
        biases and body scale re-estimated; the stream goes on with the new body scale."""
        cal = self.calibration.reset_full(pose, seconds)
        self._set_scale(cal.scale)
        return cal

    def push(self, frame: SensorFrame) -> Pose | None:
        """Feed one frame; returns its pose (never raises on missing or NaN readings).

        With ``smoothing='gaussian'`` the pose returned is the one of the frame :attr:`delay_frames`
        earlier (None while the first ones fill the window; :meth:`flush` returns the rest).
        """
        t0 = time.perf_counter()
        frame, ts = self._begin(frame)
        seq = self._run(frame.acc[None], frame.ori[None], frame.dist[None],
                        None if frame.mask is None else np.asarray(frame.mask)[None], np.array([ts]))
        if self.prefetch and self._st.n == 0:
            self._prefetch([self])
        return self._end(seq, t0)

    def _begin(self, frame: SensorFrame) -> tuple[SensorFrame, float]:
        """A pushed frame checked, its timestamp, and the stream re-primed after a gap."""
        st = self._st
        frame = _check_frame(frame, st.last_t)
        acc, ori, dist = self.calibration.apply(frame.acc, frame.ori, frame.dist, frame.mask)
        if frame.head_pose is not None:  # a tracked headset: its orientation is the head's
            ori = ori.copy()
            ori[HEAD] = frame.head_pose[1]
            self._hmd[st.frame] = frame.head_pose[0]
        frame = SensorFrame(acc, ori, dist, frame.mask, frame.t, frame.head_pose)
        ts = frame.t if frame.t is not None else st.frame / self.fps
        if st.last_t is not None and ts - st.last_t > self.gap_s:
            drained = self._reprime()
            if drained is not None:  # the new window fills for delay_frames pushes: hand these out meanwhile
                self._held.extend(drained[i] for i in range(len(drained)))
        self._st.last_t = ts
        return frame, ts

    def _end(self, raw: PoseSequence, t0: float, share: int = 1) -> Pose | None:
        """A pushed frame's raw pose through the smoother and the queue of poses held back at a gap."""
        seq = self._smooth(raw)
        if seq is not None:
            p = seq[0]
            if self._hmd or self.anchor.offset is not None:  # headset anchoring (this pose's own frame's)
                p = self.anchor.shift(p, self._hmd.pop(int(p.frame), None))
                for k in [k for k in self._hmd if k < p.frame]:
                    del self._hmd[k]
            p.compute_ms = (time.perf_counter() - t0) * 1e3 / share
            if not self._held:
                return p
            self._held.append(p)
        return self._held.popleft() if self._held else None

    def _prefetch(self, posers: list, owner=None) -> None:
        """Start these streams' next segment in the worker thread of ``owner`` (this Poser, or the PoseModel
        whose ``push_many`` advances them), in the idle time before their next frame."""
        owner = self if owner is None else owner
        if owner._worker is None:
            owner._worker = ThreadPoolExecutor(1, thread_name_prefix="udp-edge-segment")
        fut = owner._worker.submit(_start_segments, self, [p._st for p in posers])
        for p in posers:
            p._st.pending = fut

    def estimate(self, acc: np.ndarray, ori: np.ndarray, dist: np.ndarray, mask: np.ndarray | None = None,
                 t: np.ndarray | None = None) -> PoseSequence:
        """Whole recording ``acc (T, 6, 3)``, ``ori (T, 6, 3, 3)``, ``dist (T, 6, 6)`` -> :class:`PoseSequence`.

        Continues the current stream (call :meth:`reset` first for a new recording).
        """
        acc, ori, dist = _check_recording(acc, ori, dist, "estimate")
        acc, ori, dist = self.calibration.calibration.apply(acc, ori, dist)
        T = acc.shape[0]
        if T == 0:
            raise ValueError("estimate: the recording holds no frames (T = 0)")
        ts = np.arange(T) / self.fps + (0.0 if self._st.last_t is None else self._st.last_t + 1 / self.fps) if t is None else np.asarray(t, float)
        parts = [PoseSequence.from_poses(list(self._held), self.fps)] if self._held else []
        self._held.clear()
        i = 0
        while i < T:
            # Chunks never cross a segment boundary or a timestamp gap.
            n = min(T - i, self.N - self._st.n)
            if self._st.last_t is not None and ts[i] - self._st.last_t > self.gap_s:
                parts.append(self._reprime())
                n = min(T - i, self.N)
            gaps = np.nonzero(np.diff(ts[i : i + n]) > self.gap_s)[0]
            if len(gaps):
                n = int(gaps[0]) + 1
            parts.append(self._smooth(self._run(acc[i : i + n], ori[i : i + n], dist[i : i + n],
                                                None if mask is None else np.asarray(mask)[i : i + n], ts[i : i + n])))
            self._st.last_t = float(ts[i + n - 1])
            i += n
        if self._smoother is not None:
            parts.append(self._smoother.flush())
        return PoseSequence.concat([p for p in parts if p is not None], self.fps)

    def estimate_batch(self, recordings, workers: int = 1) -> list[PoseSequence]:
        """Independent recordings ``[(acc, ori, dist[, mask]), ...]`` (fixed frame rate), all at once.

        Each result equals ``reset(); estimate(...)`` on that recording alone (same seed, ≤ 1e-4). With a
        fused sampler every chunk of every recording goes through one onnxruntime call, so the LSTM runs
        as a matrix product over the recordings instead of a vector product per recording: this is the
        fast offline path (``udp-edge evaluate`` uses it). ``workers > 1`` splits the recordings over that
        many threads (onnxruntime releases the GIL; use one intra-op thread per worker, the default).
        ``compute_ms`` is the batch's time per frame. The Poser's own stream is left as it was.
        """
        recs = []  # checked before any split over workers, so an error names the caller's index
        for i, r in enumerate(recordings):
            if len(r) not in (3, 4):
                raise ValueError(f"estimate_batch: recording {i}: expected (acc, ori, dist[, mask]), got {len(r)} items")
            acc, ori, dist = _check_recording(*r[:3], f"estimate_batch: recording {i}")
            if len(acc) == 0:  # as estimate refuses one (there is no pose to give it)
                raise ValueError(f"estimate_batch: recording {i} holds no frames (T = 0)")
            mask = None if len(r) == 3 or r[3] is None else np.asarray(r[3], bool)
            recs.append((acc, ori, dist, mask))
        if workers > 1 and len(recs) > 1:
            # balance the groups by frame count, longest recordings first
            order = sorted(range(len(recs)), key=lambda i: -len(recs[i][0]))
            groups: list[list[int]] = [[] for _ in range(min(workers, len(recs)))]
            load = [0] * len(groups)
            for i in order:
                g = load.index(min(load))
                groups[g].append(i)
                load[g] += len(recs[i][0])
            with ThreadPoolExecutor(len(groups)) as ex:
                parts = list(ex.map(lambda g: self._estimate_checked([recs[i] for i in g]), groups))
            out: list = [None] * len(recs)
            for g, res in zip(groups, parts):
                for i, r in zip(g, res):
                    out[i] = r
            return out
        return self._estimate_checked(recs)

    def _estimate_checked(self, recs: list) -> list[PoseSequence]:
        """:meth:`estimate_batch` of recordings already checked (``(acc, ori, dist, mask)`` arrays each), in this
        thread."""
        streams = []
        for _ in recs:
            p = copy.copy(self)
            p.reset()
            streams.append(p)
        if self._fused is None:  # no batched sampler: one recording after another
            return [p.estimate(*r) for p, r in zip(streams, recs)]
        recs = [(*self.calibration.calibration.apply(a, o, d), m) for a, o, d, m in recs]  # as estimate does
        lengths = np.array([len(r[0]) for r in recs])
        parts: list[list[PoseSequence]] = [[] for _ in recs]
        pos = 0
        while np.any(lengths > pos):
            active = np.nonzero(lengths > pos)[0]
            # every stream started together, so all sit at the same place in their segment
            S = int(min(self.N - streams[active[0]]._st.n, (lengths[active] - pos).min()))
            t0 = time.perf_counter()
            sl = slice(pos, pos + S)
            ts = np.arange(pos, pos + S) / self.fps
            group = [streams[i] for i in active]
            chunks = _prepare_streams(group, [(recs[i][0][sl], recs[i][1][sl], recs[i][2][sl],
                                               None if recs[i][3] is None else recs[i][3][sl]) for i in active], ts)
            x = _sample_streams(group, chunks)
            for j, i in enumerate(active):
                out = streams[i]._finish(chunks[j], x[j])
                streams[i]._st.last_t = float(ts[-1])
                parts[i].append(streams[i]._smooth(out))
            dt_ms = (time.perf_counter() - t0) * 1e3 / (S * len(active))
            for i in active:
                if parts[i][-1] is not None:
                    parts[i][-1].compute_ms = np.full(len(parts[i][-1]), dt_ms)
            pos += S
        results = []
        for p, pr in zip(streams, parts):
            if p._smoother is not None:
                pr.append(p._smoother.flush())
            results.append(PoseSequence.concat([q for q in pr if q is not None], self.fps))
        return results

    # ------------------------------------------------------------------------------------ internals

    def _reprime(self) -> PoseSequence | None:
        """A new stream after a gap, at the same place and frame count; returns the poses the smoother
        still held (drained first, so a gap loses none)."""
        st = self._st
        world = st.world.copy()
        frame = st.frame
        drained = self._smoother.flush() if self._smoother is not None else None
        held = self._held
        self.reset()
        self._held = held
        self._st.origin = world * [1.0, 0.0, 1.0]
        self._st.world = world
        self._st.frame = frame
        self._st.reprimed = True
        return drained

    def _inputs(self, acc, ori, dist, mask):
        """Hold invalid tag samples, build layout and x_imu for ``S`` frames."""
        st = self._st
        tag_ok, rejected = _gate_tags(acc, ori)
        acc = forward_fill(np.where(tag_ok[..., None], acc, 0.0), tag_ok[..., None].repeat(3, -1), st.last_acc)
        ori = forward_fill(np.where(tag_ok[..., None, None], ori, 0.0),
                           np.broadcast_to(tag_ok[..., None, None], ori.shape), st.last_ori)
        st.last_acc, st.last_ori = acc[-1].copy(), ori[-1].copy()
        st.meas_ori = np.where(tag_ok[..., None, None], ori, np.nan)  # what orientation guidance pulls toward
        m = np.isfinite(dist) if mask is None else (np.asarray(mask, bool) & np.isfinite(dist))
        dist, m, d_bad, rejected = _gate_pairs(dist, m, tag_ok, rejected)
        lay = spatial_layout(np.where(d_bad, np.nan, dist), m, st.layout)
        st.layout = lay.state
        x_imu = imu_features(acc, ori, lay.dist)
        return x_imu, lay, m, tag_ok, rejected

    def _noise(self, frames: np.ndarray) -> np.ndarray:
        """Noise that depends only on (seed, frame index): ``(S, n, 147)`` for consecutive ``frames``, with
        n = 1 for DDIM (x_T only) and K + 1 for DDPM (x_T and each step's noise).

        Drawn in blocks of :data:`NOISE_BLOCK` frames (one generator per block: creating a generator
        costs more than the draws of a frame); the stream keeps the last block for the next frames.
        """
        st = self._st
        out = []
        for blk in range(int(frames[0]) // NOISE_BLOCK, int(frames[-1]) // NOISE_BLOCK + 1):
            if st.noise_block is None or st.noise_block[0] != blk:
                rng = np.random.default_rng((self.seed, blk))
                n = 1 if self.sampler == "ddim" else len(self.timesteps) + 1
                st.noise_block = (blk, rng.standard_normal((NOISE_BLOCK, n, MOTION_DIM)))
            lo = max(int(frames[0]), blk * NOISE_BLOCK)
            hi = min(int(frames[-1]) + 1, (blk + 1) * NOISE_BLOCK)
            out.append(st.noise_block[1][lo - blk * NOISE_BLOCK : hi - blk * NOISE_BLOCK])
        return out[0] if len(out) == 1 else np.concatenate(out)

    def _guidance(self, x0, dist, mask):
        """x₀-space correction ``(S, 147)``: Gauss–Newton step (DDIM) or gradient ``g`` (DDPM)."""
        ps, jac = self.model.run_fk_jacobian(x0[:, :144], np.full((len(x0), 1), self.scale))
        ps, jac = ps.astype(np.float64), jac.astype(np.float64)
        if self.sampler == "ddim":
            return gauss_newton_step(ps, dist, mask, jac, MOTION_DIM, self.damping)
        _, gp = distance_loss_grad(ps, dist, mask)
        return guidance_gradient(jac, gp, MOTION_DIM)

    def _sample_steps(self, noise, cond, dist, m, ori=None):
        """One onnxruntime call per diffusion step, guidance in numpy (any sampler and step count); with
        ``ori_noise`` the DDIM guidance is the MAP step over distances and orientations (map_guidance)."""
        st, model, sch = self._st, self.model, self.model.schedule
        x = noise[:, 0]
        K = len(self.timesteps)
        for k, t in enumerate(self.timesteps):
            x0, st.den_h[k], st.den_c[k] = model.run_denoiser(x[None], cond[None], [t], st.den_h[k], st.den_c[k])
            x0 = x0[0].astype(np.float64)
            guided = self.guidance > 0 and t <= self.guidance_start
            t_prev = int(self.timesteps[k + 1]) if k + 1 < K else -1
            if self.sampler == "ddim":
                if guided and self._map_sampler:
                    x0 = map_step(x0, dist, m, ori, self._pair_sigma, self.ori_noise, self.ori_prior,
                                  self.skeleton.offsets, self.placement, fraction=self.guidance)
                elif guided:
                    x0 = x0 + self.guidance * self._guidance(x0, dist, m)
                x = ddim_step(sch, x, x0, int(t), t_prev)
            else:
                shift = None
                if guided and self._map_sampler:
                    # x̂₀ corrected by the MAP step (distances and orientations), as DDIM's: a gradient term
                    # added to λ-guidance instead (ε = Σ r_d² + Σ σ̄_d²/σ_o² |r_s|²) barely moved the segments
                    # (23.1° -> 21.1° on the sample clip) and raised SIP (9.5° -> 13.3°); MODEL_CARD.md
                    x0 = map_step(x0, dist, m, ori, self._pair_sigma, self.ori_noise, self.ori_prior,
                                  self.skeleton.offsets, self.placement)
                elif guided:
                    shift = self.guidance * sch.posterior_var[t] * self._guidance(x0, dist, m)
                x = ddpm_step(sch, x, x0, int(t), noise[:, k + 1], shift)
        return x

    def _prepare(self, acc, ori, dist, mask, ts) -> "_Chunk":
        """Everything before the sampler for frames within one segment (advances layout and estimator)."""
        return _prepare_streams([self], [(acc, ori, dist, mask)], ts)[0]

    def _run(self, acc, ori, dist, mask, ts) -> PoseSequence:
        """Frames within one segment -> poses."""
        c = self._prepare(acc, ori, dist, mask, ts)
        x = self._sample_steps(c.noise, c.cond, c.lay.dist, c.m, c.ori) if self._fused is None else _sample_streams([self], [c])[0]
        return self._finish(c, x)

    def _finish(self, c: "_Chunk", x: np.ndarray) -> PoseSequence:
        return _finish_streams([self], [c], [x])[0]


def _finish_streams(posers: list, chunks: list, xs: list) -> list:
    """:meth:`Poser._finish` for streams of ``S`` frames each (of one model's settings; any place in their
    segments, any body scale): sampled x̂₀ ``(S, 147)`` each -> each stream's poses; the pose math (FK, tag
    points, UWB residual, the refinement) batched over them, by body where the scales differ."""
    p0 = posers[0]
    S = xs[0].shape[0]
    X = np.concatenate(xs)  # (B·S, 147)
    if p0.refine_iters and p0._refiner is not None:  # the graph refines from X: the sampled rotations are not needed
        local, trans = None, X[..., TRANS_DIMS]
    else:
        local, trans = vector_to_motion(X)
    for b, p in enumerate(posers):
        trans[b * S:(b + 1) * S] -= _seam(p._st, trans[b * S:(b + 1) * S], p.H)
    trans = trans + np.repeat(np.stack([p._st.origin for p in posers]), S, 0)
    m = np.concatenate([c.m for c in chunks])
    dist = np.concatenate([c.lay.dist for c in chunks])
    if p0.refine_iters:  # the emitted poses only: the history (hist_out) keeps the model's own samples
        local, recovered = _refine_streams(posers, chunks, X, local, trans, dist, m)
    else:
        recovered = np.zeros(len(X), bool)
    joints, sensors = np.empty((len(X), NUM_JOINTS, 3)), np.empty((len(X), NUM_SENSORS, 3))
    for rows, p in _bodies(posers, S):
        seq = pose_sequence(local[rows], trans[rows], p.skeleton.offsets, p.placement)
        joints[rows], sensors[rows] = seq.joints, seq.sensors
    dh = np.linalg.norm(sensors[:, :, None] - sensors[:, None], axis=-1)
    n_valid = m.sum((1, 2))
    resid_sum = np.where(m, np.abs(dh - dist), 0.0).sum((1, 2))
    resid_m = np.where(n_valid > 0, resid_sum / np.maximum(n_valid, 1), np.nan)
    out = []
    for b, (p, c) in enumerate(zip(posers, chunks)):
        sl = slice(b * S, (b + 1) * S)
        st, lay = p._st, c.lay
        # bookkeeping
        st.hist_out.extend(np.concatenate([X[sl, :144], trans[sl]], -1))
        st.hist_in.extend(zip(c.feat, lay.resolved, lay.mirrored))
        del st.hist_out[: -p.H], st.hist_in[: -p.H]
        st.world = trans[sl][-1].copy()
        st.frame += S
        st.n = (st.n + S) % p.N
        reprimed = np.zeros(S, bool)
        reprimed[0] = st.reprimed
        st.reprimed = False
        dt_ms = (time.perf_counter() - c.t0) * 1e3 / S
        q = Quality(layout_valid=lay.valid, layout_completed=lay.completed,
                    pairs_valid=(m[sl].sum((1, 2)) // 2).astype(int), tags_valid=c.tag_ok.sum(1).astype(int),
                    segment_start=c.seg_start, reprimed=reprimed, uwb_residual_m=resid_m[sl],
                    rejected_readings=c.rejected.astype(int), recovered=recovered[sl])
        o = PoseSequence(local[sl], trans[sl], joints[sl], sensors[sl], np.asarray(c.ts, float), np.full(S, dt_ms),
                         q, p.fps)
        o.frame = np.arange(st.frame - S, st.frame)
        out.append(o)
    return out


def _refine_streams(posers: list, chunks: list, X, local, trans, dist, m):
    """The refined local rotations ``(B·S, 24, 3, 3)`` of the streams' sampled poses ``X (B·S, 147)`` (``local``,
    their rotations, is read by the numpy refinement only: None where the model's graph refines)
    (:func:`udp_edge.map_guidance.refine`, in the model's graph where it ships one): all frames at once,
    or with ``refine_temporal_deg`` frame after frame, each prior centred on the stream's previous
    correction (the streams of a frame in one call). Frames left far off their tags then go through the
    recovery (``recover_deg``), frame after frame. Returns ``(local_rot, recovered (B·S,) bool)``."""
    p0 = posers[0]
    B, S = len(posers), len(X) // len(posers)
    ori = np.concatenate([c.ori for c in chunks])
    sigma_o = 1.0 if p0.ori_noise is None else p0.ori_noise
    s2, w = combined_prior(p0.refine_prior, p0.refine_sigma_t)
    scale = np.repeat([p.scale for p in posers], S)
    if p0._refiner is not None:
        dp, pm = np.concatenate([c.dp for c in chunks]), np.concatenate([c.pm for c in chunks])
        damp, odamp = np.square(p0._pair_sigma) / s2, np.square(sigma_o) / s2

        def one(rows, prev):
            x, corr = p0.model.run_refine(X[rows], dp[rows], pm[rows], damp, ori[rows], odamp, scale[rows],
                                          p0.refine_iters, None if prev is None else w * prev, p0.refine_max_step)
            return vector_to_motion(x)[0], corr

        def refine_starts(rows, starts):
            """The recovery's refinement (its wider prior, more iterations) in the graph: ``starts`` for
            ``rows``, one set of rows after another."""
            rr, s2r = np.tile(rows, len(starts) // len(rows)), np.deg2rad(RECOVER_PRIOR_DEG) ** 2
            x, _ = p0.model.run_refine(motion_to_vector(starts, X[rr, TRANS_DIMS]), dp[rr], pm[rr],
                                       np.square(p0._pair_sigma) / s2r, ori[rr], np.square(sigma_o) / s2r,
                                       scale[rr], RECOVER_ITERS, None, p0.refine_max_step)
            return vector_to_motion(x)[0]
    else:
        refine_starts = None  # recover's own numpy refinement

        def one(rows, prev):
            out, corr = np.empty((len(rows), NUM_JOINTS, 3, 3)), np.empty((len(rows), 72))
            for sub, p in _bodies([posers[r // S] for r in rows], 1):  # the numpy FK takes one body at a time
                r = rows[sub]
                out[sub], corr[sub] = refine(local[r], trans[r], dist[r], m[r], ori[r], p0._pair_sigma, sigma_o,
                                             p0.refine_prior, p0.refine_iters, p.skeleton.offsets, p.placement,
                                             prev=None if prev is None else prev[sub], sigma_t=p0.refine_sigma_t,
                                             return_correction=True, max_step=p0.refine_max_step)
            return out, corr
    recovered = np.zeros(len(X), bool)

    def cost(rows, L):
        """Each row's :func:`~udp_edge.recovery.measurement_cost` (rows of one frame, one per stream)."""
        c = np.empty(len(rows))
        for sub, p in _bodies([posers[r // S] for r in rows], 1):
            r = rows[sub]
            c[sub] = measurement_cost(L[sub], trans[r], dist[r], m[r], ori[r], p0._pair_sigma, sigma_o,
                                      p.skeleton.offsets, p.placement)
        return c

    def far(rows, out):
        """Which of ``rows`` have a segment more than ``recover_deg`` from its tag (rotations only: any body)."""
        if p0.recover is None:
            return np.zeros(len(rows), bool)
        return worst_orientation_error(out[rows], ori[rows], p0.placement) > p0.recover

    def recover_rows(rows, out) -> np.ndarray:
        """Rows far off their tags, at most one per stream and each after its stream's earlier frames are
        final: recovered in place in ``out``. Returns the rows replaced."""
        def before(i):  # row i's stream's pose before it: its own on the stream's first frame
            last = out[i - 1] if i % S else posers[i // S]._st.last_local
            return out[i] if last is None else last

        for sub, p in _bodies([posers[r // S] for r in rows], 1):
            r = rows[sub]
            prev = np.stack([before(i) for i in r])
            new, replaced = recover(out[r], trans[r], dist[r], m[r], ori[r], p0._pair_sigma, sigma_o, prev,
                                    p.skeleton.offsets, p.placement, p0.refine_max_step,
                                    None if refine_starts is None else partial(refine_starts, r))
            out[r], recovered[r] = new, replaced
        return rows[recovered[rows]]

    if p0.refine_sigma_t is None:
        out = one(np.arange(len(X)), None)[0]
        bad = np.flatnonzero(far(np.arange(len(X)), out))
        for f in np.unique(bad % S):  # in order: a frame's start is the one before it, once recovered
            recover_rows(bad[bad % S == f], out)
    else:
        out = np.empty((len(X), NUM_JOINTS, 3, 3))
        for f in range(S):  # sequential by nature: each frame's prior is the previous frame's correction
            rows = np.arange(B) * S + f
            prev = np.stack([np.zeros(72) if p._st.refine_x is None else p._st.refine_x for p in posers])
            out[rows], corr = one(rows, prev)
            # A memory holding a recovered pose tracks it while the sample stays in the wrong basin; once the
            # sample's own refinement agrees with the tags at least as well, the memory lets go of it (else a
            # stale correction drags good samples off their tags).
            k = np.flatnonzero([p._st.tracking for p in posers])
            if len(k):
                alt, alt_corr = one(rows[k], np.zeros((len(k), 72)))
                fresh = cost(rows[k], alt) <= cost(rows[k], out[rows[k]])
                out[rows[k[fresh]]], corr[k[fresh]] = alt[fresh], alt_corr[fresh]
                for b in k[fresh]:
                    posers[b]._st.tracking = False
            bad = far(rows, out)
            rk = recover_rows(rows[bad], out) if bad.any() else rows[:0]
            if len(rk):  # a recovered pose's correction from its sample: the next frame's prior follows it
                R0 = vector_to_motion(X[rk])[0]
                corr[rk // S] = matrix_to_axis_angle(np.swapaxes(R0, -1, -2) @ out[rk]).reshape(len(rk), -1)
                for b in rk // S:
                    posers[b]._st.tracking = True
            for p, c in zip(posers, corr):
                p._st.refine_x = c
    for b, p in enumerate(posers):
        p._st.last_local = out[b * S + S - 1].copy()
    return out, recovered


def _bodies(posers: list, S: int) -> list:
    """The rows of streams with ``S`` frames each (``B·S`` rows, stream after stream), by body:
    ``[(rows, a Poser of that scale)]``; one entry, all rows as a slice, when every stream has the same scale
    (the usual case)."""
    scales = [p.scale for p in posers]
    if all(x == scales[0] for x in scales):
        return [(slice(None), posers[0])]
    rows = np.arange(len(posers) * S).reshape(len(posers), S)
    return [(rows[[j for j, x in enumerate(scales) if x == v]].reshape(-1), posers[scales.index(v)])
            for v in dict.fromkeys(scales)]


def _seam(st: _Stream, trans: np.ndarray, blend: int) -> np.ndarray:
    """Correction ``(S, 3)`` to subtract from a chunk's sampled translations ``(S, 3)`` (relative to the
    segment origin) so that a segment continues from its history without a jump.

    The denoiser sees the history but nothing in training ties its first frame to the last history frame,
    so a segment's first translation lands 5–17 cm off the constant-velocity continuation (measured on the
    sample walk), where every other frame moves ≤ 4 cm. At the first frame of a segment with history the
    offset from that continuation is kept for the whole segment: x, z are chained (only their increments
    carry information, and the offset is the model's error), y is absolute (height above the floor), so
    its offset fades out over ``blend`` frames. Segments without history (the first, after a gap) are
    left as sampled.
    """
    S = trans.shape[0]
    if st.n == 0:
        st.seam = None
        if st.ar and len(st.hist_out) >= 2:
            last, before = st.hist_out[-1][144:147], st.hist_out[-2][144:147]
            st.seam = trans[0] - (2 * last - before - st.origin)
    if st.seam is None:
        return np.zeros((S, 3))
    out = np.empty((S, 3))
    out[:] = st.seam
    out[:, 1] *= np.clip(1.0 - (st.n + np.arange(S)) / blend, 0.0, 1.0)
    return out


def _join(states: list, axis: int) -> np.ndarray:
    """Per-stream LSTM states (batch 1 along ``axis``) -> one batch for an onnxruntime call."""
    return states[0] if len(states) == 1 else np.concatenate(states, axis)


def _split(batch: np.ndarray, axis: int) -> list:
    """One call's batched LSTM state -> each stream's own (batch 1 along ``axis``, contiguous)."""
    if batch.shape[axis] == 1:  # streaming: onnxruntime's output is a fresh array already
        return [batch]
    lead = (slice(None),) * axis
    return [np.ascontiguousarray(batch[lead + (slice(j, j + 1),)]) for j in range(batch.shape[axis])]


def _sampler_args(posers: list, chunks: list) -> tuple:
    """The arguments of :meth:`OrtModel.run_sampler` for these streams' chunks (Posers configured as
    ``posers[0]``): the distance graph's, and for the ``'map'`` graph the measured orientations and the MAP
    step's damping too."""
    p0, st = posers[0], [p._st for p in posers]
    args = (p0._fused, np.stack([ch.noise[:, 0] for ch in chunks]), np.stack([ch.cond for ch in chunks]),
            _join([x.den_h for x in st], 2), _join([x.den_c for x in st], 2),
            np.stack([ch.dp for ch in chunks]), np.stack([ch.pm for ch in chunks]))
    if not p0._map_sampler:
        return args + (p0.damping, p0.guidance, np.array([p.scale for p in posers]))
    return args + (p0._map_damping, p0.guidance, np.array([p.scale for p in posers]), np.stack([ch.ori for ch in chunks]),
                   p0._ori_damping)


def _sample_streams(posers: list, chunks: list) -> list:
    """The fused sampler for streams of ``S`` frames each (any place in their segments, each row its own body
    scale), in one onnxruntime call per frame for all of them; advances each stream's denoiser states ->
    each stream's x̂₀ ``(S, 147)``."""
    st = [p._st for p in posers]
    x, h, c = posers[0].model.run_sampler(*_sampler_args(posers, chunks))
    for x_, hj, cj in zip(st, _split(h, 2), _split(c, 2)):
        x_.den_h, x_.den_c = hj, cj
    return list(x.astype(np.float64))


def _start_segments(p0: Poser, streams: list) -> None:
    """Start a segment in each of these streams (of Posers configured as ``p0``): history prefix of every
    diffusion step and the Rotation Estimator re-warmed over the history inputs, in one onnxruntime call each
    for all of them. Touches only the streams' segment-start fields, so it may run in a worker thread between
    a segment's last push and the next one (:attr:`Poser.prefetch`)."""
    model, K, H = p0.model, len(p0.timesteps), p0.H
    hists, ars, warm = [], [], []  # warm: streams whose estimator re-warms over their history now
    for st in streams:
        st.ar = len(st.hist_out) >= H
        if not st.ar:
            hist = np.zeros((H, MOTION_DIM))
            st.re_h = st.re_c = np.zeros(st.re_shape, np.float32)
        else:
            st.origin = st.hist_out[-1][144:147] * [1.0, 0.0, 1.0]
            hist = np.stack(st.hist_out[-H:]).copy()
            hist[:, 144:147] -= st.origin
            if st.warm_h is None:
                warm.append(st)
            else:  # re-warmed frame by frame already (_advance_warm)
                st.re_h, st.re_c, st.warm_h, st.warm_c = st.warm_h, st.warm_c, None, None
        hists.append(np.broadcast_to(hist, (K, H, MOTION_DIM)))
        ars.append(float(st.ar))
    if warm:
        feat, X, Xb = (np.stack([np.stack([h[i] for h in st.hist_in[-H:]]) for st in warm]) for i in range(3))
        z = np.zeros((streams[0].re_shape[0], len(warm), streams[0].re_shape[2]), np.float32)
        _, _, h, c = model.run_estimator(feat, X, Xb, z, z)
        for st, hj, cj in zip(warm, _split(h, 1), _split(c, 1)):
            st.re_h, st.re_c = hj, cj
    h, c = model.run_prefix(np.tile(p0.timesteps, len(streams)), np.concatenate(hists), np.repeat(ars, K))
    for j, st in enumerate(streams):  # (layers, B·K, L) -> this stream's (K, layers, 1, L)
        st.den_h = np.ascontiguousarray(np.swapaxes(h[:, j * K : (j + 1) * K], 0, 1)[:, :, None])
        st.den_c = np.ascontiguousarray(np.swapaxes(c[:, j * K : (j + 1) * K], 0, 1)[:, :, None])


def _claim_prefetched(st: _Stream) -> bool:
    """Whether the worker has this stream's segment start done (waiting for it if it is running); a start the
    worker has not begun (frames back to back) is cancelled, for the caller to run: waiting for it while this
    thread holds the GIL costs up to 5 ms."""
    fut, st.pending = st.pending, None
    if fut is None or fut.cancel():
        return False
    fut.result()  # re-raises what the worker raised
    return True


def _advance_warm(posers: list, feat: list, pre: list) -> None:
    """Re-warm the Rotation Estimator for the next segment over the frames of this chunk that will be its
    history (the last ``H`` of the segment), from a zero state at the first of them.

    Only for the 8-bit one-frame estimator graph: there the re-warm costs one call per history frame, which
    at a segment start would stall that frame (≈ 20 ms for the `paper` config); spread over the frames it is
    the same arithmetic, call for call. The denoiser's history prefix cannot be spread this way: its history
    translations are relative to the last history frame.
    """
    S, N, H = len(feat[0]), posers[0].N, posers[0].H
    by_start: dict[int, list] = {}  # first history frame in this chunk -> the streams whose window is open
    for j, p in enumerate(posers):
        i0 = max(0, N - H - p._st.n)
        if p._st.n + S > N - H and i0 < S:
            by_start.setdefault(i0, []).append(j)
    for i0, js in by_start.items():
        st = [posers[j]._st for j in js]
        z = np.zeros((st[0].re_shape[0], 1, st[0].re_shape[2]), np.float32)
        # the history window starts in this chunk: from a zero state; else where the last chunk left it
        h0 = _join([z if x.n <= N - H else x.warm_h for x in st], 1)
        c0 = _join([z if x.n <= N - H else x.warm_c for x in st], 1)
        _, _, h, c = posers[0].model.run_estimator(np.stack([feat[j][i0:] for j in js]),
                                                   np.stack([pre[j][1].resolved[i0:] for j in js]),
                                                   np.stack([pre[j][1].mirrored[i0:] for j in js]), h0, c0)
        for x, hj, cj in zip(st, _split(h, 1), _split(c, 1)):
            x.warm_h, x.warm_c = hj, cj


def _gate_tags(acc: np.ndarray, ori: np.ndarray):
    """Which tag readings ``acc (N, 6, 3)``, ``ori (N, 6, 3, 3)`` are usable -> ``(tag_ok (N, 6), rejected (N,))``:
    missing (NaN) or impossible (|acc| past 100 g, an orientation that is no rotation); the impossible ones
    are counted, then held like missing ones."""
    a_ok = np.all(np.isfinite(acc), -1)
    o_fin = np.isfinite(ori)
    o0 = np.where(o_fin, ori, 0.0)
    o_fin = np.all(o_fin, (-1, -2))
    o_ok = o_fin & is_rotation(o0)
    a_bad = a_ok & (np.linalg.norm(np.where(a_ok[..., None], acc, 0.0), axis=-1) > MAX_ACC_M_S2)
    return a_ok & ~a_bad & o_ok, (a_bad | (o_fin & ~o_ok)).sum(-1)


def _gate_pairs(dist: np.ndarray, m: np.ndarray, tag_ok: np.ndarray, rejected: np.ndarray):
    """Usable pairs of ``dist (N, 6, 6)`` given the finite/masked ones ``m`` and the usable tags: impossible
    distances (< 0, > 3 m) counted into ``rejected`` -> ``(dist, m, d_bad, rejected)``.

    A pair usable in one direction only (an app's upper-triangular matrix with NaN below, or one direction
    impossible) is that pair in both: the layout takes a pair only when both directions are valid, so such a
    matrix lost every distance while ``pairs_valid`` said 7. The ingest's frames are symmetric already and pass
    through unchanged."""
    off = ~np.eye(NUM_SENSORS, dtype=bool)
    d_bad = m & off & ((np.where(m, dist, 0.0) < 0) | (np.where(m, dist, 0.0) > MAX_PAIR_DISTANCE_M))
    rejected = rejected + (d_bad | np.swapaxes(d_bad, -1, -2)).sum((-1, -2)) // 2  # pairs with a bad reading
    m = m & ~d_bad & tag_ok[:, :, None] & tag_ok[:, None, :] & off
    mt = np.swapaxes(m, -1, -2)
    one_way = mt & ~m  # usable in the other direction only (missing, masked or impossible in this one)
    if one_way.any():
        dist, m = np.where(one_way, np.swapaxes(dist, -1, -2), dist), m | mt
        d_bad = d_bad & ~m
    return dist, m, d_bad, rejected


def _inputs_frames(posers: list, inputs: list) -> list:
    """:meth:`Poser._inputs` for one frame of each stream, the per-frame math batched over the streams (each
    stream's result is the one its own ``_inputs`` gives, bit for bit: the same operations, rows apart)."""
    sts = [p._st for p in posers]
    acc = np.stack([x[0][0] for x in inputs]).astype(np.float64)
    ori = np.stack([x[1][0] for x in inputs]).astype(np.float64)
    dist = np.stack([x[2][0] for x in inputs]).astype(np.float64)
    tag_ok, rejected = _gate_tags(acc, ori)
    # one frame's forward fill: the stream's last valid sample where this one is not
    acc = np.where(tag_ok[..., None], acc, np.stack([st.last_acc for st in sts]))
    ori = np.where(tag_ok[..., None, None], ori, np.stack([st.last_ori for st in sts]))
    meas = np.where(tag_ok[..., None, None], ori, np.nan)
    for b, st in enumerate(sts):
        st.last_acc, st.last_ori = acc[b].copy(), ori[b].copy()
        st.meas_ori = meas[b : b + 1]
    fin = np.isfinite(dist)
    m = np.stack([fin[b] if x[3] is None else (np.asarray(x[3][0], bool) & fin[b]) for b, x in enumerate(inputs)])
    dist, m, d_bad, rejected = _gate_pairs(dist, m, tag_ok, rejected)
    lays = spatial_layout_frames(np.where(d_bad, np.nan, dist), m, [st.layout for st in sts])
    for st, lay in zip(sts, lays):
        st.layout = lay.state
    x_imu = imu_features(acc, ori, np.concatenate([lay.dist for lay in lays]))
    return [(x_imu[b : b + 1], lays[b], m[b : b + 1], tag_ok[b : b + 1], rejected[b : b + 1]) for b in range(len(posers))]


def _prepare_streams(posers: list, inputs: list, ts) -> list:
    """:meth:`Poser._prepare` for streams of ``S`` frames each (anywhere in their segments; a chunk never
    crosses a segment boundary), given ``(acc, ori, dist, mask)`` each and the frames' timestamps ``ts`` (one
    ``(S,)`` array for all, or a list of one per stream): layouts per stream, the segment starts of those at
    one and the Rotation Estimator batched over the streams. Each stream's result is the one it gets alone
    (the graphs treat batch rows independently)."""
    t0 = time.perf_counter()
    ts_of = ts if isinstance(ts, list) else [ts] * len(posers)
    S = len(ts_of[0])
    starting = [p for p in posers if p._st.n == 0]
    todo = [p._st for p in starting if not _claim_prefetched(p._st)]
    if todo:
        _start_segments(posers[0], todo)
    if S == 1 and len(posers) > 1:
        pre = _inputs_frames(posers, inputs)
    else:
        pre = [p._inputs(*x) for p, x in zip(posers, inputs)]
    scale = [np.float64(p.scale) for p in posers]
    feat = [estimator_input(x_imu, lay.resolved, lay.mirrored, s) for (x_imu, lay, *_), s in zip(pre, scale)]
    st = [p._st for p in posers]
    P, Pb, h, c = posers[0].model.run_estimator(np.stack(feat), np.stack([q[1].resolved for q in pre]),
                                                np.stack([q[1].mirrored for q in pre]), _join([x.re_h for x in st], 1),
                                                _join([x.re_c for x in st], 1))
    if posers[0].model.estimator_per_frame:
        _advance_warm(posers, feat, pre)
    for x, hj, cj in zip(st, _split(h, 1), _split(c, 1)):
        x.re_h, x.re_c = hj, cj
    out = []
    for j, (p, (x_imu, lay, m, tag_ok, rejected)) in enumerate(zip(posers, pre)):
        cond = condition(x_imu, P[j].astype(np.float64), Pb[j].astype(np.float64), scale[j])
        seg_start = np.zeros(S, bool)
        seg_start[0] = st[j].n == 0
        pm = m[:, PAIRS[:, 0], PAIRS[:, 1]]
        dp = np.where(pm, lay.dist[:, PAIRS[:, 0], PAIRS[:, 1]], 0.0)  # completed distances: finite
        out.append(_Chunk(t0, lay, m, tag_ok, feat[j], cond, p._noise(st[j].frame + np.arange(S)), seg_start, ts_of[j],
                          pm, dp, rejected, st[j].meas_ori))
    return out


def _live_calibration(calibration, fps: float):
    """A stream's :class:`~udp_edge.calibration.LiveCalibration` from None, a Calibration, a path or one."""
    from .calibration import Calibration, LiveCalibration

    if isinstance(calibration, LiveCalibration):
        return calibration
    if calibration is None or isinstance(calibration, Calibration):
        return LiveCalibration(calibration, fps=fps)
    return LiveCalibration(Calibration.load(calibration), fps=fps, path=calibration)


def _is_degrees(v) -> bool:
    """Whether ``v`` is an angle setting: a finite number > 0 (degrees), not a bool."""
    return not isinstance(v, bool) and isinstance(v, (int, float, np.number)) and bool(np.isfinite(v) and v > 0)


def _radians_or_off(v, name: str, given) -> float | None:
    """A setting of degrees > 0 or ``'off'`` (``v``: the one in force, ``given``: what the caller passed, for
    the message) -> radians, or None for ``'off'``."""
    if isinstance(v, str) and v == "off":
        return None
    if not _is_degrees(v):
        raise ValueError(f"{name}: expected degrees > 0 or 'off', got {given!r}")
    return float(np.deg2rad(v))


def _ori_sigma(ori_noise) -> np.ndarray:
    """``ori_noise`` (degrees, scalar or 6 per tag) -> per-tag std in radians ``(6,)``."""
    v = np.broadcast_to(np.asarray(ori_noise, float), (NUM_SENSORS,)) if np.ndim(ori_noise) == 0 else np.asarray(ori_noise, float)
    if v.shape != (NUM_SENSORS,) or np.any(~np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"ori_noise: expected degrees > 0, one or one per tag (6), got {ori_noise!r}")
    return np.deg2rad(v)


def _uwb_sigma(noise) -> np.ndarray | None:
    """Per-pair UWB std ``(6, 6)`` m from a preset name / UIP-table scale / NoiseModel / array; None if clean."""
    from .synthesis import NoiseModel

    if isinstance(noise, np.ndarray) or (isinstance(noise, (list, tuple)) and len(noise) == 6):
        sig = np.asarray(noise, float)
        if sig.shape != (6, 6) or np.any(~np.isfinite(sig)) or np.any(sig < 0):
            raise ValueError(f"uwb_noise: expected a (6, 6) array of per-pair std >= 0 in m, got shape {sig.shape}")
        return sig
    nm = NoiseModel.coerce(noise)
    sig = nm.uwb_std * nm.uwb_scale
    return None if not np.any(sig > 0) else sig


_FRAME_SHAPES = {"acc": (6, 3), "ori": (6, 3, 3), "dist": (6, 6), "mask": (6, 6)}


def _check_frame(frame, last_t: float | None) -> SensorFrame:
    """A :class:`SensorFrame` with arrays of the documented shapes (lists accepted), or a ValueError that
    names the field. NaN readings are allowed (missing); the timestamp must be finite and increasing."""
    if not isinstance(frame, SensorFrame):
        raise ValueError(f"push: expected a SensorFrame, got {type(frame).__name__}")
    arrs = {}
    for k, shape in _FRAME_SHAPES.items():
        v = getattr(frame, k)
        if v is None and k == "mask":
            arrs[k] = None
            continue
        try:
            a = np.asarray(v, bool if k == "mask" else float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"SensorFrame.{k}: expected numbers of shape {shape}, got {type(v).__name__} ({e})") from None
        if a.shape != shape:
            raise ValueError(f"SensorFrame.{k}: expected shape {shape}, got {a.shape}")
        arrs[k] = a
    t = frame.t
    if t is not None:
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"SensorFrame.t: expected seconds (a number), got {frame.t!r}") from None
        if not np.isfinite(t):
            raise ValueError(f"SensorFrame.t: expected a finite timestamp, got {t}")
        if last_t is not None and t <= last_t:
            raise ValueError(f"SensorFrame.t: {t:.6f} s is not after the previous frame's {last_t:.6f} s")
    return SensorFrame(arrs["acc"], arrs["ori"], arrs["dist"], arrs["mask"], t, check_head_pose(frame.head_pose))


def _check_recording(acc, ori, dist, what: str):
    acc, ori, dist = np.asarray(acc, float), np.asarray(ori, float), np.asarray(dist, float)
    T = acc.shape[0] if acc.ndim else 0
    if acc.shape != (T, 6, 3) or ori.shape != (T, 6, 3, 3) or dist.shape != (T, 6, 6):
        raise ValueError(f"{what}: expected acc (T, 6, 3), ori (T, 6, 3, 3), dist (T, 6, 6); got "
                         f"{acc.shape}, {ori.shape}, {dist.shape}")
    return acc, ori, dist


@dataclass
class _Chunk:
    """One chunk's sampler inputs and what :meth:`Poser._finish` needs afterwards."""

    t0: float
    lay: object
    m: np.ndarray
    tag_ok: np.ndarray
    feat: np.ndarray
    cond: np.ndarray
    noise: np.ndarray
    seg_start: np.ndarray
    ts: np.ndarray
    pm: np.ndarray  # (S, 15) valid pairs
    dp: np.ndarray  # (S, 15) distances, 0 where invalid
    rejected: np.ndarray  # (S,) readings rejected as physically impossible
    ori: np.ndarray | None = None  # (S, 6, 3, 3) measured segment orientations, NaN where a tag is invalid
