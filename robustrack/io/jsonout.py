"""Strict JSON out: every non-finite float becomes null, so any JSON parser reads what robustrack writes."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

__all__ = ["dumps", "finite"]


def finite(obj: Any) -> Any:
    """``obj`` with NaN and infinities (also inside lists, tuples, dicts and numpy scalars) replaced by None."""
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps(obj: Any, indent: int | None = None) -> str:
    """``json.dumps`` of :func:`finite` of ``obj``, strict (``allow_nan=False``); undecodable text replaced."""
    text = json.dumps(finite(obj), indent=indent, allow_nan=False, ensure_ascii=False)
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "replace")
