"""Export a trained run to the ONNX graphs and manifest the runtime loads.

    python -m export.onnx RUN_DIR --out MODEL_DIR [--checkpoint best|last]

Graphs (dynamic batch and sequence length, LSTM states as inputs and outputs):

* ``rotation_estimator.onnx``: (feat (B,S,145), X, Xbar (B,S,6,3), h0, c0) -> (P, Pbar, h, c)
* ``denoiser_prefix.onnx``: (t (B,), history (B,H,147), ar (B,)) -> (h, c) after [e_t ; history]
* ``denoiser.onnx``: (x_t (B,S,147), cond (B,S,145), t (B,), h0, c0) -> (x0 (B,S,147), h, c)
* ``fk_jacobian.onnx``: (pose6d (B,144), scale (B,1)) -> (sensors (B,6,3), jac (B,18,144))
* ``sampler_ddim<K>.onnx`` (one per ``--fused-steps`` entry, default 5): the fused per-frame DDIM sampler
  with Gauss–Newton guidance of ``export/sampler_graph.py``; ``sampler_ddim<K>_map.onnx`` the same with the
  MAP step over distances and segment orientations (``ori``, ``omask``, ``ori_damping`` inputs too), which
  a Poser with ``ori_noise`` runs
* ``map_refine.onnx``: one Gauss–Newton iteration of the output refinement (``export/refine_graph.py``;
  weight-free, so ``python -m export.refine_graph MODEL_DIR`` adds it to a model exported before it)

Two precisions (``--lstm-weights int8``, the default): next to the float32 graphs, which take whole
sequences per call (fastest for batched offline work), ``sampler_ddim<K>_int8.onnx`` has 8-bit LSTM
products and takes one frame per call (fastest for streaming; ``export/sampler_graph.py``), and so does
``rotation_estimator_int8.onnx`` when the estimator's float32 LSTM weights exceed 2 MB (the `paper`
config's 25 MB; `edge`'s 1 MB fits L2). A Poser runs one precision throughout, so its ``push`` and
``estimate`` agree. ``--lstm-weights fp32`` writes the float32 graphs only. ``manifest.json`` records dims,
schedule, config, placement, skeleton, provenance and each graph's sha256.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import torch

from udp_edge import __version__
from udp_edge.diffusion import Schedule
from udp_edge.features import COND_DIM, IMU_DIM, MOTION_DIM, RE_DIM
from udp_edge.map_guidance import REFINE_MAX_STEP_DEG
from udp_edge.recovery import RECOVER_DEG
from udp_edge.placement import DEFAULT_PLACEMENT
from udp_edge.skeleton import Skeleton

from .data import ATTRIBUTION, CMU_LICENCE
from .fk_jacobian import FKJacobian
from .graph_io import export_graph
from .models import ModelConfig, PrefixGraph, StepGraph, UDPModel, load_checkpoint
from .refine_graph import GRAPH as REFINE_GRAPH
from .refine_graph import export_refine
from .sampler_graph import ESTIMATOR_INT8_MIN_BYTES, GUIDANCE, estimator_lstm_bytes, export_estimator_step, export_sampler

OPSET = 17


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_run(run_dir: Path, checkpoint: str = "best") -> tuple[UDPModel, dict]:
    ck_path = Path(run_dir) / f"{checkpoint}.pt"
    if not ck_path.is_file():
        ck_path = Path(run_dir) / "last.pt"
    if not ck_path.is_file():
        raise FileNotFoundError(f"{run_dir}: no {checkpoint}.pt or last.pt (a run folder of python -m export.train)")
    ck = load_checkpoint(ck_path)
    cfg = ModelConfig(**ck["config"])
    model = UDPModel(cfg)
    model.load_state_dict(ck["model"])
    return model.eval(), {"checkpoint": ck_path.name, "step": ck["step"], "best_val_loss": ck["best"]}


def _export(module, args, path, inputs, outputs, dynamic):
    export_graph(module, args, path, inputs, outputs, dynamic, OPSET)


LSTM_WEIGHTS = ("int8", "fp32")


def export_model(model: UDPModel, out: Path, provenance: dict | None = None, fused_steps=(5,),
                 lstm_weights: str = "int8", estimator_int8_min_bytes: int = ESTIMATOR_INT8_MIN_BYTES,
                 ori_noise: float | None = 3.0, ori_prior_deg: float = 10.0, refine_iters: int = 1,
                 refine_temporal_deg: float = 4.0, refine_prior_deg: float = 15.0,
                 refine_max_step_deg: float = REFINE_MAX_STEP_DEG, recover_deg: float = RECOVER_DEG) -> dict:
    """Write the graphs and ``manifest.json`` of ``model`` to ``out``. ``ori_noise`` / ``ori_prior_deg``: the
    manifest's orientation-aware guidance default (None: distances only unless a Poser asks);
    ``refine_iters`` / ``refine_temporal_deg`` / ``refine_prior_deg``: the Gauss–Newton iterations refining
    each output pose, their prior on the stream's previous correction and around the sampled pose, and their
    trust region per iteration (:func:`udp_edge.map_guidance.refine`; chosen on the unseen-category split,
    MODEL_CARD.md); ``recover_deg``: the Poser's recovery from the wrong basin (:mod:`udp_edge.recovery`)."""
    if lstm_weights not in LSTM_WEIGHTS:
        raise ValueError(f"lstm_weights: expected one of {LSTM_WEIGHTS}, got {lstm_weights!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    est, den = model.estimator, model.denoiser
    B, S = 2, 3
    st = {1: "batch"}
    bs = {0: "batch", 1: "seq"}
    h = torch.zeros(est.layers, B, est.hidden)
    _export(est, (torch.randn(B, S, RE_DIM), torch.randn(B, S, 6, 3), torch.randn(B, S, 6, 3), h, h),
            out / "rotation_estimator.onnx", ["feat", "X", "Xbar", "h0", "c0"], ["P", "Pbar", "h", "c"],
            {"feat": bs, "X": bs, "Xbar": bs, "h0": st, "c0": st, "P": bs, "Pbar": bs, "h": st, "c": st})
    hd = torch.zeros(den.layers, B, den.latent)
    t = torch.tensor([3, 7])
    _export(PrefixGraph(den), (t, torch.randn(B, cfg.history, MOTION_DIM), torch.tensor([0.0, 1.0])),
            out / "denoiser_prefix.onnx", ["t", "history", "ar"], ["h", "c"],
            {"t": {0: "batch"}, "history": {0: "batch", 1: "hist"}, "ar": {0: "batch"}, "h": st, "c": st})
    _export(StepGraph(den), (torch.randn(B, S, MOTION_DIM), torch.randn(B, S, COND_DIM), t, hd, hd),
            out / "denoiser.onnx", ["x_t", "cond", "t", "h0", "c0"], ["x0", "h", "c"],
            {"x_t": bs, "cond": bs, "t": {0: "batch"}, "h0": st, "c0": st, "x0": bs, "h": st, "c": st})
    _export(FKJacobian(), (torch.randn(B, 144), torch.ones(B, 1)), out / "fk_jacobian.onnx", ["pose6d", "scale"],
            ["sensors", "jac"], {"pose6d": {0: "batch"}, "scale": {0: "batch"}, "sensors": {0: "batch"}, "jac": {0: "batch"}})
    graphs = ["rotation_estimator.onnx", "denoiser_prefix.onnx", "denoiser.onnx", "fk_jacobian.onnx"]
    samplers, extra = [], {}
    for k in fused_steps:
        for guidance in GUIDANCE:
            for w in ("fp32", "int8") if lstm_weights == "int8" else ("fp32",):
                name = f"sampler_ddim{k}{'_map' if guidance == 'map' else ''}{'_int8' if w == 'int8' else ''}.onnx"
                samplers.append({"graph": name, **export_sampler(den, out / name, k, cfg.guidance_t_start,
                                                                 cfg.diffusion_steps, OPSET, w, guidance)})
                graphs.append(name)
    # the output refinement's step graph (weight-free): map_guidance.refine in one call per iteration
    extra["refine"] = export_refine(out / REFINE_GRAPH, OPSET)
    graphs.append(REFINE_GRAPH)
    if lstm_weights == "int8" and estimator_lstm_bytes(est) >= estimator_int8_min_bytes:
        export_estimator_step(est, out / "rotation_estimator_int8.onnx", OPSET)
        extra["estimator_int8"] = {"graph": "rotation_estimator_int8.onnx", "frames_per_call": 1}
        graphs.append("rotation_estimator_int8.onnx")
    manifest = {
        "format": "udp-edge-model/1",
        "udp_edge_version": __version__,
        "model": cfg.to_dict(),
        "dims": {"imu": IMU_DIM, "estimator_input": RE_DIM, "cond": COND_DIM, "motion": MOTION_DIM,
                 "denoiser_latent": den.latent, "denoiser_layers": den.layers,
                 "estimator_hidden": est.hidden, "estimator_layers": est.layers},
        "schedule": Schedule.linear_alpha_bar(cfg.diffusion_steps).to_dict(),
        # DDIM: full MAP Gauss-Newton step (fraction 1) damped by the assumed UWB noise (UIP-DB table) over
        # the x0 prior std; with the tags' orientations too (ori_noise degrees per tag, prior ori_prior_deg
        # per joint: the fused 'map' sampler; refine_iters Gauss-Newton iterations on each output pose).
        # ori_noise tuned on the validation split, the prior and refine_iters on the unseen-category split,
        # all with realistic sensor noise (MODEL_CARD.md).
        "guidance": {"lambda": cfg.guidance_lambda, "ddim_fraction": 1.0, "t_start": cfg.guidance_t_start,
                     "prior_std": 0.05, "uwb_noise": "uip",
                     **({} if ori_noise is None else {"ori_noise": float(ori_noise), "ori_prior_deg": float(ori_prior_deg),
                                                      "refine_iters": int(refine_iters),
                                                      "refine_temporal_deg": float(refine_temporal_deg),
                                                      "refine_prior_deg": float(refine_prior_deg),
                                                      "refine_max_step_deg": float(refine_max_step_deg),
                                                      "recover_deg": float(recover_deg)})},
        "normalization": {"acc_unit_m_s2": 9.81, "uwb_unit": "m", "layout": "see udp_edge.features"},
        "placement": DEFAULT_PLACEMENT.to_dict(),
        "skeleton": Skeleton.neutral().to_dict(),
        "training": provenance or {},
        "samplers": samplers,
        **extra,
        "graphs": {g: {"sha256": sha256(out / g)} for g in graphs},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.onnx", description="export a run to ONNX + manifest")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--checkpoint", choices=["best", "last"], default="best")
    p.add_argument("--fused-steps", default="5",
                   help="comma-separated DDIM step counts to export fused per-frame samplers for ('' for none)")
    p.add_argument("--lstm-weights", choices=LSTM_WEIGHTS, default="int8",
                   help="LSTM weights of the fused samplers (int8: a quarter of the memory traffic, one frame per call)")
    a = p.parse_args(argv)
    try:
        fused = tuple(int(k) for k in a.fused_steps.split(",") if k.strip())
    except ValueError:
        p.error(f"--fused-steps: expected comma-separated integers, got {a.fused_steps!r}")
    try:
        model, ck = load_run(a.run_dir, a.checkpoint)
    except (ValueError, OSError) as e:
        print(f"python -m export.onnx: error: {e}", file=sys.stderr)
        return 2
    cfg_path = a.run_dir / "config.json"
    run_cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    data_meta = {}
    if run_cfg.get("data") and (Path(run_cfg["data"]) / "meta.json").is_file():
        meta = json.loads((Path(run_cfg["data"]) / "meta.json").read_text())
        clips = meta["clips"]
        data_meta = {"sources": meta["sources"], "train_frames": sum(c["frames"] for c in clips if c["split"] == "train"),
                     "val_frames": sum(c["frames"] for c in clips if c["split"] == "val"),
                     "val_takes": sorted({c["take"] for c in clips if c["split"] == "val"})}
    prov = {**ck, "run": run_cfg, "data": data_meta, "licence": CMU_LICENCE, "attribution": ATTRIBUTION}
    m = export_model(model, a.out, prov, fused, a.lstm_weights)
    print(f"wrote {len(m['graphs'])} graphs and manifest.json to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
