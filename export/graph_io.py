"""``torch.onnx.export`` with the project's settings (TorchScript exporter, warnings silenced)."""
from __future__ import annotations

import warnings

import torch


def export_graph(module, args, path, inputs, outputs, dynamic, opset: int, **kwargs) -> None:
    """Write ``module(*args)`` to ``path`` with named ``inputs``/``outputs`` and ``dynamic`` axes."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), input_names=inputs, output_names=outputs, dynamic_axes=dynamic,
                          opset_version=opset, dynamo=False, **kwargs)
