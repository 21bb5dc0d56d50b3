"""The output refinement as a graph: one Gauss–Newton iteration of :func:`udp_edge.map_guidance.refine`.

    python -m export.refine_graph MODEL_DIR      # add map_refine.onnx to an exported model (no checkpoint needed)

The numpy reference costs ~30 small numpy operations per iteration whatever the batch, which at one frame
is its whole cost (about 0.7 ms per iteration on a good 2-core machine); the same arithmetic in one
onnxruntime call reuses the fused sampler's lean MAP pieces (:class:`export.sampler_graph.MapCorrection`).
The graph has no weights: the skeleton and tag placement it was written for are the manifest's (the
neutral body and the default placement, scaled at run time by ``scale``), so it can be added to any model
exported by this project, the shipped default included.

Inputs / outputs (N poses; pairs in ``udp_edge.placement.PAIRS`` order, J = 16 chain joints):
``x0 (N,147)`` the sampled poses, ``xc (N,J·3)`` the current total correction (the prior's mean at the
first iteration), ``mean (N,J·3)`` the prior's mean, ``dist/pmask/damping (N,15)`` (damping σ_d²/σ²),
``ori (N,6,3,3)`` and ``omask (N,6)``, ``ori_damping (6,)`` (σ_o²/σ²), ``scale (N,)``, ``max_step (1,)`` (rad: the
most any joint's correction may change in the iteration, :func:`udp_edge.map_guidance.step_scale`) -> ``x (N,147)`` the
poses at the new total correction (translation as given) and that correction ``xc (N,J·3)``, to feed the
next iteration. Chain joint i of the correction is the manifest entry's ``joints[i]``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch import nn

from .graph_io import export_graph
from .sampler_graph import INVERSE_DOMAIN, DistanceJacobian, MapCorrection, register_inverse

GRAPH = "map_refine.onnx"
INPUTS = "udp-edge-refine/3"


class RefineStep(nn.Module):
    """One iteration of :func:`udp_edge.map_guidance.refine` over the chain joints (the reference's other
    columns are zero, so their correction stays 0): linearise at ``R₀ exp(x_c)``, then the new total
    correction ``x = m − Jᵀ (J Jᵀ + diag μ)⁻¹ (r − J (x_c − m))`` about the prior's mean ``m`` (the
    reference's ``μ − σ² Jᵀ (σ² J Jᵀ + W⁻¹)⁻¹ (r − J (d − μ))``; ``m = 0`` without a stream's previous one)."""

    def __init__(self):
        super().__init__()
        self.map = MapCorrection(DistanceJacobian())

    def forward(self, x0, xc, mean, dist, pmask, damping, ori, omask, ori_damping, scale, max_step):
        m = self.map
        lin = m.rotate(x0, xc @ m.spread)
        # one frame per pose: MapCorrection.linearise takes (B, S, ·) inputs with a body scale per B
        Jm, r = m.linearise(lin, dist[:, None], pmask[:, None], ori[:, None], omask[:, None], scale)
        b = r - (Jm @ (xc - mean)[..., None])[..., 0]
        mu = damping @ m.pad_pairs + ori_damping @ m.pad_tags  # (N, 33)
        x = mean - m.solve(Jm, b, mu)
        # the trust region of map_guidance.step_scale: the whole step shrunk so no joint turns past max_step
        step = x - xc
        big = torch.linalg.vector_norm(step.reshape(step.shape[0], -1, 3), dim=-1).amax(-1)
        x = xc + torch.clamp(max_step / big.clamp_min(1e-12), max=1.0)[:, None] * step
        return m.rotate(x0, x @ m.spread), x


def chain_dims() -> int:
    """Length of the correction ``xc``: 3 per joint on a tag's chain."""
    return 3 * len(DistanceJacobian().order)


def export_refine(path, opset: int) -> dict:
    """Write the refinement step graph to ``path``; returns the manifest's ``refine`` entry."""
    register_inverse(opset)
    N = 2
    args = (torch.randn(N, 147), torch.zeros(N, chain_dims()), torch.zeros(N, chain_dims()), torch.rand(N, 15) + 0.3, torch.ones(N, 15),
            torch.full((N, 15), 1e-3), torch.eye(3).repeat(N, 6, 1, 1), torch.ones(N, 6), torch.full((6,), 0.04),
            torch.ones(N), torch.full((1,), 0.35))
    names = ["x0", "xc", "mean", "dist", "pmask", "damping", "ori", "omask", "ori_damping", "scale", "max_step"]
    n = {0: "batch"}
    dynamic = {k: n for k in names if k not in ("ori_damping", "max_step")} | {"x": n, "xc_out": n}
    export_graph(RefineStep().eval(), args, path, names, ["x", "xc_out"], dynamic, opset,
                 custom_opsets={INVERSE_DOMAIN: 1})
    return {"graph": Path(path).name, "inputs": INPUTS, "joints": [int(j) for j in DistanceJacobian().order]}


def add_to_model(model_dir) -> dict:
    """Write ``map_refine.onnx`` into an exported model and list it (entry and sha256) in its manifest."""
    from .onnx import OPSET, sha256

    model_dir = Path(model_dir)
    man_path = model_dir / "manifest.json"
    manifest = json.loads(man_path.read_text())
    entry = export_refine(model_dir / GRAPH, OPSET)
    manifest["refine"] = entry
    manifest["graphs"][GRAPH] = {"sha256": sha256(model_dir / GRAPH)}
    man_path.write_text(json.dumps(manifest, indent=1) + "\n")
    return entry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path, help="an exported model (a folder with manifest.json)")
    args = ap.parse_args(argv)
    if not (args.model_dir / "manifest.json").is_file():
        print(f"error: {args.model_dir}: no manifest.json (expected an exported model folder)", file=sys.stderr)
        return 2
    entry = add_to_model(args.model_dir)
    print(f"{args.model_dir / entry['graph']}: written and listed in the manifest")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
