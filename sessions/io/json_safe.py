"""Strict JSON of result documents: NaN and infinity become ``null``, numpy scalars and
arrays plain Python values. The one place the project turns a result into JSON text."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

__all__ = ["dumps", "json_safe"]


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None, recursively through dicts,
    lists and tuples, and numpy scalars and arrays turned into Python values."""
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def dumps(document: Any, *, compact: bool = False) -> str:
    """Strict JSON text of ``document`` (NaN -> null); ``compact`` drops the spaces."""
    separators = (",", ":") if compact else None
    return json.dumps(json_safe(document), allow_nan=False, separators=separators)
