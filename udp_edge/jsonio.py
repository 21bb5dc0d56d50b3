"""JSON that every reader parses: NaN and ±inf (no value: a metric over nothing) become ``null``, numpy scalars
and arrays become numbers and lists. Python's ``json`` would write ``NaN``, which ``JSON.parse`` rejects."""
from __future__ import annotations

import json
import math

import numpy as np


def plain(obj):
    """``obj`` with NaN/inf floats as None and numpy values as Python ones (dicts, lists, tuples recursed)."""
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps_json(obj, **kw) -> str:
    """``json.dumps`` of :func:`plain` ``(obj)``, refusing any NaN left (``allow_nan=False``)."""
    return json.dumps(plain(obj), allow_nan=False, **kw)
