"""A training checkpoint from an exported model's float32 graphs: its weights, read back.

    python -m export.recover MODEL_DIR --out RUN_DIR     # writes RUN_DIR/best.pt and config.json
    python -m export.onnx RUN_DIR --out NEW_MODEL_DIR    # then re-export it with this checkout's graphs

An exported model holds every weight of its :class:`export.models.UDPModel` in ``rotation_estimator.onnx``,
``denoiser_prefix.onnx`` and ``denoiser.onnx`` (float32): linear layers as MatMul/Gemm initializers, LSTMs as
ONNX LSTM nodes (gates i, o, f, c; torch's order is i, f, g, o; both biases in one row). Reading them back
gives the checkpoint the shipped default's training run did not keep, so a change to the fused sampler or
any other graph can be exported for it without retraining. The recovered model is checked against the
graphs it came from (onnxruntime on the same random inputs); a mismatch is an error, never a silent model.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from .models import ModelConfig, UDPModel

# ONNX LSTM gate blocks (i, o, f, c) in torch's order (i, f, g=c, o)
_TORCH_GATES = (0, 2, 3, 1)
TOLERANCE = 1e-4  # float32 graphs against torch on the same inputs


class RecoverError(ValueError):
    """A model directory whose graphs do not hold the weights this project's UDPModel expects."""


def _graph(path: Path):
    import onnx
    from onnx import numpy_helper

    if not path.is_file():
        raise RecoverError(f"{path}: missing (recovering needs the float32 graphs of an exported model)")
    g = onnx.load(str(path)).graph
    return g, {i.name: numpy_helper.to_array(i) for i in g.initializer}


def _gates(w: np.ndarray, hidden: int) -> np.ndarray:
    """ONNX LSTM rows (4H, ...) in gate order i, o, f, c -> torch's i, f, g, o."""
    return np.concatenate([w[k * hidden:(k + 1) * hidden] for k in _TORCH_GATES])


def _lstm(g, init: dict, prefix: str, hidden: int) -> dict:
    """The torch state of the graph's LSTM nodes, one per layer in node order."""
    out = {}
    nodes = [n for n in g.node if n.op_type == "LSTM"]
    for k, n in enumerate(nodes):
        W, R, B = (init[n.input[j]][0] for j in (1, 2, 3))
        out[f"{prefix}.weight_ih_l{k}"] = _gates(W, hidden)
        out[f"{prefix}.weight_hh_l{k}"] = _gates(R, hidden)
        out[f"{prefix}.bias_ih_l{k}"] = _gates(B[: 4 * hidden], hidden)
        out[f"{prefix}.bias_hh_l{k}"] = _gates(B[4 * hidden:], hidden)
    return out


def _matmul_weight(g, init: dict, data_input: str | None = None, shape: tuple | None = None) -> np.ndarray:
    """The torch ``Linear.weight`` (out, in) of the MatMul whose weight initializer has ``shape`` (in, out)."""
    found = [init[n.input[1]] for n in g.node if n.op_type == "MatMul" and n.input[1] in init
             and (shape is None or init[n.input[1]].shape == shape) and (data_input is None or n.input[0] == data_input)]
    if len(found) != 1:
        raise RecoverError(f"expected one MatMul with weights {shape}, found {len(found)}")
    return found[0].T


def recover(model_dir) -> tuple[UDPModel, dict]:
    """The :class:`UDPModel` whose graphs ``model_dir`` holds, and its manifest."""
    model_dir = Path(model_dir)
    mf = model_dir / "manifest.json"
    if not mf.is_file():
        raise RecoverError(f"{model_dir}: no manifest.json (expected an exported model folder)")
    manifest = json.loads(mf.read_text())
    try:
        cfg = ModelConfig(**manifest["model"])
    except (KeyError, TypeError) as e:
        raise RecoverError(f"{mf}: field 'model': not a model config ({e})") from None
    L, Hr = cfg.latent, cfg.re_hidden
    eg, ei = _graph(model_dir / "rotation_estimator.onnx")
    pg, pi = _graph(model_dir / "denoiser_prefix.onnx")
    dg, di = _graph(model_dir / "denoiser.onnx")
    try:
        sd = {"estimator.inp.weight": _matmul_weight(eg, ei, shape=(145, Hr)), "estimator.inp.bias": ei["inp.bias"],
              "estimator.out.weight": _matmul_weight(eg, ei, shape=(Hr, 24)), "estimator.out.bias": ei["out.bias"],
              **_lstm(eg, ei, "estimator.lstm", Hr),
              "denoiser.history_token": pi["den.history_token"], "denoiser.empty_token": pi["den.empty_token"],
              "denoiser.in_h.weight": _matmul_weight(pg, pi, "history"), "denoiser.in_h.bias": pi["den.in_h.bias"],
              "denoiser.in_x.weight": _matmul_weight(dg, di, "x_t"), "denoiser.in_x.bias": di["den.in_x.bias"],
              "denoiser.in_c.weight": _matmul_weight(dg, di, shape=(145, L)), "denoiser.in_c.bias": di["den.in_c.bias"],
              "denoiser.out.weight": _matmul_weight(dg, di, shape=(L, 147)), "denoiser.out.bias": di["den.out.bias"],
              **_lstm(dg, di, "denoiser.lstm", L)}
        for k in ("t_mlp.0.weight", "t_mlp.0.bias", "t_mlp.2.weight", "t_mlp.2.bias"):
            sd[f"denoiser.{k}"] = di[f"den.{k}"]
    except KeyError as e:
        raise RecoverError(f"{model_dir}: a graph lacks the weight {e} (not exported by this project?)") from None
    model = UDPModel(cfg)
    want = model.state_dict()
    missing = sorted(set(want) - set(sd))
    if missing:
        raise RecoverError(f"{model_dir}: no weights found for {', '.join(missing)}")
    for k, v in sd.items():
        if tuple(v.shape) != tuple(want[k].shape):
            raise RecoverError(f"{model_dir}: {k}: expected shape {tuple(want[k].shape)}, got {tuple(v.shape)}")
    model.load_state_dict({k: torch.from_numpy(np.array(v, np.float32)) for k, v in sd.items()})
    return model.eval(), manifest


def check(model: UDPModel, model_dir, seed: int = 0) -> float:
    """The largest difference between the recovered model and ``model_dir``'s float32 graphs (onnxruntime) on
    the same random inputs: one denoiser step, the history prefix and the Rotation Estimator."""
    import onnxruntime as ort

    from .models import PrefixGraph, StepGraph

    model_dir = Path(model_dir)
    g = torch.Generator().manual_seed(seed)
    cfg = model.cfg
    B, S = 2, 3

    def sess(name):
        return ort.InferenceSession(str(model_dir / name), providers=["CPUExecutionProvider"])

    def run(name, feed):
        return sess(name).run(None, {k: v.numpy() for k, v in feed.items()})

    def cmp(got, want):
        return max(float(np.abs(np.asarray(a) - b.detach().numpy()).max()) for a, b in zip(got, want))

    den = model.denoiser
    h0 = torch.randn(cfg.layers, B, cfg.latent, generator=g) * 0.3
    step = {"x_t": torch.randn(B, S, 147, generator=g), "cond": torch.randn(B, S, 145, generator=g),
            "t": torch.tensor([3, 17]), "h0": h0, "c0": torch.randn(cfg.layers, B, cfg.latent, generator=g) * 0.3}
    with torch.no_grad():
        d1 = cmp(run("denoiser.onnx", step), StepGraph(den)(**step))
        pre = {"t": torch.tensor([5, 40]), "history": torch.randn(B, cfg.history, 147, generator=g), "ar": torch.tensor([1.0, 0.0])}
        d2 = cmp(run("denoiser_prefix.onnx", pre), PrefixGraph(den)(**pre))
        est = model.estimator
        zr = torch.zeros(est.layers, B, est.hidden)
        e_in = {"feat": torch.randn(B, S, 145, generator=g), "X": torch.randn(B, S, 6, 3, generator=g),
                "Xbar": torch.randn(B, S, 6, 3, generator=g), "h0": zr, "c0": zr}
        d3 = cmp(run("rotation_estimator.onnx", e_in), est(e_in["feat"], e_in["X"], e_in["Xbar"], zr, zr))
    return max(d1, d2, d3)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path, help="an exported model (a folder with manifest.json)")
    ap.add_argument("--out", type=Path, required=True, help="run folder to write best.pt and config.json into")
    a = ap.parse_args(argv)
    try:
        model, manifest = recover(a.model_dir)
        diff = check(model, a.model_dir)
    except RecoverError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not diff < TOLERANCE:
        print(f"error: {a.model_dir}: the recovered model differs from its graphs by {diff:.2e} (> {TOLERANCE:g})",
              file=sys.stderr)
        return 2
    tr = manifest.get("training", {})
    a.out.mkdir(parents=True, exist_ok=True)
    torch.save({"config": model.cfg.to_dict(), "model": model.state_dict(), "step": tr.get("step"),
                "best": tr.get("best_val_loss"), "recovered_from": str(a.model_dir)}, a.out / "best.pt")
    (a.out / "config.json").write_text(json.dumps(model.cfg.to_dict(), indent=1) + "\n")
    print(f"{a.out / 'best.pt'}: recovered from {a.model_dir} (graphs reproduced within {diff:.1e})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
