"""Loading an exported model directory (manifest + ONNX graphs) into onnxruntime sessions.

Every graph is checked against the sha256 in ``manifest.json`` before a session is created. Besides the
four graphs every model has, a manifest may list fused samplers (``"samplers"``): all K DDIM steps of a
frame with their UWB guidance in one graph (``export/sampler_graph.py``), which the Poser uses when its
step count and guidance start match. Samplers (and ``"estimator_int8"``) with 8-bit LSTM weights take one
frame per call; :meth:`OrtModel.run_sampler` steps them through the frames. ``OrtModel.load(precision=)``
picks the 8-bit graphs (``'int8'``, the default: fastest per streamed frame) or the float32 ones
(``'fp32'``: fastest for batched offline estimation); a model without 8-bit graphs runs float32.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .diffusion import Schedule

GRAPHS = ("rotation_estimator.onnx", "denoiser_prefix.onnx", "denoiser.onnx", "fk_jacobian.onnx")
PRECISIONS = ("int8", "fp32")
REFINE_INPUTS = "udp-edge-refine/3"  # export/refine_graph.py (/2: before its trust region; run in numpy)
DEFAULT_MODEL_DIR = Path(__file__).parent / "models" / "default"
NO_STEP_LIMIT = 1e6  # rad: the refinement graph's max_step when the step is not limited


class _Session:
    """A graph on ``threads`` intra-op threads with a twin for one-row calls (one stream, one frame).

    A streamed frame's nodes are small: waking a sleeping second thread for each parallel node costs more
    than it saves (edge, 2 cores: 2.45 ms per frame with both sessions of a frame on the non-spinning 2-thread
    sessions, 1.80 with one-thread twins; BENCHMARKS.md), while batched and sequence calls do gain from the
    threads. With ``frame_threads`` > 1 the twin's threads spin between a frame's nodes and stop when the call
    returns (:func:`_options`): frames back to back then gain for large graphs (the `paper` config), while at
    a live pace the split frames are slower on the 2-core VM (BENCHMARKS.md), hence one thread by default.
    Same graph, same arithmetic per row, same results.
    """

    def __init__(self, path: Path, opts, one_opts):
        self.many, self.one = _open(path, opts), _open(path, one_opts)
        self.first = self.many.get_inputs()[0].name

    def get_inputs(self):
        return self.many.get_inputs()

    def run(self, outputs, feed: dict):
        x = feed[self.first]
        rows = int(np.prod(x.shape[:-1])) if x.ndim > 1 else len(x)
        return (self.one if rows == 1 else self.many).run(outputs, feed)


def _options(threads: int, frame: bool = False):
    """Session options: ``threads`` intra-op threads, sequential, quiet. With threads > 1 the workers do not
    spin between runs; a ``frame`` session's spin within a run and stop when it returns."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    if threads > 1 and frame:
        # A frame call is a chain of small nodes: a sleeping worker woken for each parallel node costs more
        # than the split saves (spinning wins: BENCHMARKS.md, frame_threads), and a worker still spinning
        # after the call would take the core from the caller's numpy and the next session.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1")
        opts.add_session_config_entry("session.force_spinning_stop", "1")
    elif threads > 1:
        # Idle workers spinning between the many small nodes cost the caller's core: without spinning the
        # float32 graphs run faster offline and streaming loses its p99 tail (BENCHMARKS.md).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return opts


def _open(path: Path, opts):
    import onnxruntime as ort

    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ModelError(f"{path}: onnxruntime cannot load this graph ({type(e).__name__}: {msg[:200]})") from None


class ModelError(ValueError):
    """A model directory that cannot be used (missing file, bad manifest, checksum mismatch)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# What the runtime reads from a manifest without a default (section -> its fields, each a number unless a str is
# named): a model exported by hand or by an older tool that lacks one is refused on load, naming it, not with a
# KeyError halfway through building the Poser.
REQUIRED = {"model": {"name": str, "latent": int, "layers": int, "segment": int, "history": int, "diffusion_steps": int},
            "dims": {"estimator_layers": int, "estimator_hidden": int, "denoiser_layers": int, "denoiser_latent": int},
            "schedule": {"kind": str, "T": int}}


def _check_required(mf: Path, manifest: dict) -> None:
    for section, keys in REQUIRED.items():
        sec = manifest.get(section)
        if not isinstance(sec, dict):
            raise ModelError(f"{mf}: field {section!r}: expected an object with {', '.join(keys)}, got "
                             f"{'nothing' if sec is None else type(sec).__name__}")
        for key, kind in keys.items():
            v = sec.get(key)
            ok = isinstance(v, str) if kind is str else (isinstance(v, (int, float)) and not isinstance(v, bool)
                                                          and float(v).is_integer() and v > 0)
            if not ok:
                want = "a name" if kind is str else "a whole number > 0"
                raise ModelError(f"{mf}: field '{section}.{key}': expected {want}, got {json.dumps(v)}")
    if not isinstance(manifest.get("graphs"), dict):
        raise ModelError(f"{mf}: field 'graphs': expected each graph's sha256, got {json.dumps(manifest.get('graphs'))[:60]}")


def read_manifest(model_dir) -> dict:
    """A model directory's ``manifest.json``, its format and the fields the runtime needs checked."""
    model_dir = Path(model_dir)
    mf = model_dir / "manifest.json"
    if not model_dir.is_dir():
        raise ModelError(f"{model_dir}: model directory does not exist")
    if not mf.is_file():
        raise ModelError(f"{model_dir}: no manifest.json (is this an exported udp-edge model?)")
    try:
        manifest = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise ModelError(f"{mf}: not valid JSON ({e})") from e
    if not isinstance(manifest, dict):
        raise ModelError(f"{mf}: expected a JSON object, got a {type(manifest).__name__}")
    if manifest.get("format") != "udp-edge-model/1":
        raise ModelError(f"{mf}: field 'format': expected 'udp-edge-model/1', got {manifest.get('format')!r}")
    _check_required(mf, manifest)
    return manifest


def verify(model_dir, manifest: dict | None = None) -> dict:
    """Check every graph's sha256 against the manifest; returns ``{graph: sha256}``."""
    model_dir = Path(model_dir)
    manifest = manifest or read_manifest(model_dir)
    out = {}
    extra = [x["graph"] for x in manifest.get("samplers", [])]
    for key in ("estimator_int8", "refine"):
        if key in manifest:
            extra.append(manifest[key]["graph"])
    for g in list(GRAPHS) + extra:
        path = model_dir / g
        if not path.is_file():
            raise ModelError(f"{model_dir}: missing graph {g}")
        want = manifest["graphs"].get(g, {}).get("sha256")
        if want is None:
            raise ModelError(f"{model_dir / 'manifest.json'}: field 'graphs': no sha256 for {g}")
        got = _sha256(path)
        if want != got:
            raise ModelError(f"{path}: sha256 mismatch (manifest {str(want)[:12]}…, file {got[:12]}…)")
        out[g] = got
    return out


@dataclass
class OrtModel:
    """The four sessions of an exported model plus its manifest and schedule."""

    manifest: dict
    schedule: Schedule
    estimator: object
    prefix: object
    denoiser: object
    fk_jacobian: object
    model_dir: Path
    samplers: list = field(default_factory=list)  # [(manifest entry, session)] of the chosen precision
    precision: str = "fp32"
    estimator_per_frame: bool = False  # the 8-bit one-frame Rotation Estimator graph is loaded
    refiner: object = None  # the output refinement's step graph (manifest "refine"), if the model ships one
    refine_cols: np.ndarray | None = None  # (J·3,) the 72 correction entries its chain joints fill, in its order

    @classmethod
    def load(cls, model_dir=None, threads: int = 2, precision: str = "int8", frame_threads: int = 1) -> "OrtModel":
        """Sessions with ``threads`` intra-op threads; calls of one row (a streamed frame) run on a twin with
        ``frame_threads`` threads (:class:`_Session`)."""
        if frame_threads < 1 or threads < 1:
            raise ModelError(f"threads: expected >= 1, got threads={threads}, frame_threads={frame_threads}")
        model_dir = Path(model_dir) if model_dir is not None else DEFAULT_MODEL_DIR
        manifest = read_manifest(model_dir)
        verify(model_dir, manifest)
        opts = _options(threads)

        def sess(name):
            path = model_dir / name
            return _open(path, opts) if frame_threads == threads == 1 else _Session(path, opts, _options(frame_threads, frame=True))

        if precision not in PRECISIONS:
            raise ModelError(f"precision: expected one of {PRECISIONS}, got {precision!r}")
        entries = manifest.get("samplers", [])
        if precision == "int8" and not any(e.get("lstm_weights") == "int8" for e in entries) and "estimator_int8" not in manifest:
            precision = "fp32"  # a float32-only export
        samplers = [(e, sess(e["graph"])) for e in entries if e.get("lstm_weights", "fp32") == precision]
        est = manifest["estimator_int8"]["graph"] if precision == "int8" and "estimator_int8" in manifest else GRAPHS[0]
        ref = manifest.get("refine", {})
        refiner, cols = None, None
        if ref.get("inputs") == REFINE_INPUTS:
            refiner = sess(ref["graph"])
            cols = (3 * np.asarray(ref["joints"], int)[:, None] + np.arange(3)).reshape(-1)
        return cls(manifest, Schedule.from_dict(manifest["schedule"]), sess(est), sess(GRAPHS[1]),
                   sess(GRAPHS[2]), sess(GRAPHS[3]), model_dir, samplers, precision, est != GRAPHS[0], refiner, cols)

    def fused_sampler(self, timesteps, t_start: int, guidance: str = "distance"):
        """The fused sampler session for exactly these DDIM ``timesteps``, guidance start and ``guidance``
        (``'distance'``: UWB distances; ``'map'``: distances and segment orientations), else None."""
        inputs = {"distance": "udp-edge-sampler/2", "map": "udp-edge-sampler-map/1"}[guidance]
        for entry, s in self.samplers:
            if (entry.get("sampler") == "ddim" and entry.get("inputs") == inputs
                    and list(entry["timesteps"]) == [int(t) for t in timesteps] and int(entry["t_start"]) == int(t_start)):
                return s
        return None

    @property
    def config(self) -> dict:
        return self.manifest["model"]

    def run_estimator(self, feat, X, Xbar, h, c):
        """``feat (B,S,145), X/Xbar (B,S,6,3), h/c (layers,B,H)`` -> ``P, Pbar (B,S,6,3), h, c``."""
        return _run_frames(self.estimator, {"feat": feat.astype(np.float32), "X": X.astype(np.float32),
                                            "Xbar": Xbar.astype(np.float32), "h0": h, "c0": c}, ("feat", "X", "Xbar"))

    def run_prefix(self, t, history, ar):
        return self.prefix.run(None, {"t": np.asarray(t, dtype=np.int64), "history": history.astype(np.float32),
                                      "ar": np.asarray(ar, dtype=np.float32)})

    def run_denoiser(self, x_t, cond, t, h, c):
        return self.denoiser.run(None, {"x_t": x_t.astype(np.float32), "cond": cond.astype(np.float32),
                                        "t": np.asarray(t, dtype=np.int64), "h0": h, "c0": c})

    def run_fk_jacobian(self, pose6d, scale):
        return self.fk_jacobian.run(None, {"pose6d": pose6d.astype(np.float32), "scale": scale.astype(np.float32)})

    @staticmethod
    def run_sampler(session, x_T, cond, h0, c0, dist, pmask, damping, fraction, scale, ori=None, ori_damping=None):
        """``x_T (B,S,147), cond (B,S,145), h0/c0 (K,layers,B,L), dist/pmask (B,S,15)``, damping broadcast to
        (B,S,15) -> ``x0 (B,S,147), h, c``; a one-frame-per-call graph is run frame after frame. A ``'map'``
        sampler also takes the measured segment orientations ``ori (B,S,6,3,3)`` (NaN: missing tag) and
        their damping ``ori_damping (6,)``."""
        feed = {"x_T": x_T.astype(np.float32), "cond": cond.astype(np.float32), "h0": h0, "c0": c0,
                "dist": dist.astype(np.float32), "pmask": pmask.astype(np.float32),
                "damping": np.broadcast_to(damping, pmask.shape).astype(np.float32),
                "fraction": np.array([fraction], np.float32), "scale": np.asarray(scale, np.float32)}
        per_frame = ("x_T", "cond", "dist", "pmask", "damping")
        if ori is not None:
            ok = np.all(np.isfinite(ori), (-1, -2))
            feed["ori"] = np.where(ok[..., None, None], ori, np.eye(3)).astype(np.float32)
            feed["omask"] = ok.astype(np.float32)
            feed["ori_damping"] = np.asarray(ori_damping, np.float32)
            per_frame += ("ori", "omask")
        return _run_frames(session, feed, per_frame)


    def run_refine(self, x0, dist, pmask, damping, ori, ori_damping, scale, iters: int, mean=None, max_step=None):
        """``iters`` iterations of the output refinement's graph (:func:`udp_edge.map_guidance.refine`) on the
        sampled poses ``x0 (N,147)``: ``dist/pmask (N,15)`` in PAIRS order, ``damping (15,)`` σ_d²/σ²,
        ``ori (N,6,3,3)`` (NaN: missing tag), ``ori_damping (6,)`` σ_o²/σ², ``scale (N,)``, the prior's mean
        ``mean (N,72)`` (None: 0), the trust region ``max_step`` (rad per iteration; None: none) -> the refined
        poses ``(N,147)`` (float64; translation as given) and their total correction ``(N,72)``
        (:func:`~udp_edge.map_guidance.refine`'s ``x``)."""
        N = len(x0)
        ok = np.all(np.isfinite(ori), (-1, -2))
        cols = self.refine_cols
        m = np.zeros((N, len(cols)), np.float32) if mean is None else np.asarray(mean, np.float32)[:, cols]
        feed = {"x0": x0.astype(np.float32), "xc": m, "mean": m,
                "dist": dist.astype(np.float32), "pmask": pmask.astype(np.float32),
                "damping": np.broadcast_to(damping, pmask.shape).astype(np.float32),
                "ori": np.where(ok[..., None, None], ori, np.eye(3)).astype(np.float32), "omask": ok.astype(np.float32),
                "ori_damping": np.broadcast_to(ori_damping, ok.shape[-1:]).astype(np.float32),
                "scale": np.asarray(scale, np.float32),
                "max_step": np.array([NO_STEP_LIMIT if max_step is None else max_step], np.float32)}
        x = feed["x0"]
        for _ in range(int(iters)):
            x, feed["xc"] = self.refiner.run(None, feed)
        corr = np.zeros((N, 72))
        corr[:, cols] = feed["xc"]
        return x.astype(np.float64), corr


def _run_frames(session, feed: dict, per_frame: tuple):
    """``session.run`` for inputs ``(B, S, ...)``; a one-frame-per-call graph (8-bit LSTM products) is run
    frame after frame, its LSTM state (``h0``/``c0`` in, the last two outputs out) carried along.
    Outputs with a frame axis come back as ``(B, S, ...)``."""
    S = feed[per_frame[0]].shape[1]
    if S == 1 or session.get_inputs()[0].shape[1] != 1:
        return session.run(None, feed)
    # the LSTM state runs from frame to frame, so the frames are sequential by nature
    outs, h, c = [], feed["h0"], feed["c0"]
    for f in range(S):
        one = {k: (v[:, f : f + 1] if k in per_frame else v) for k, v in feed.items()}
        one["h0"], one["c0"] = h, c
        *y, h, c = session.run(None, one)
        outs.append(y)
    return [np.concatenate(parts, 1) for parts in zip(*outs)] + [h, c]
