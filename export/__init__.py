"""Training side of udp-edge (torch, onnx): models, datasets, training, evaluation and ONNX export.

Mirrors the numpy reference math in :mod:`udp_edge`; never imported by the runtime.
"""
