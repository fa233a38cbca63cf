"""JSON for people and tools alike: never ``NaN`` or ``Infinity`` (not JSON), never a number
that is not there turned into 0.

:func:`finite_or_none` makes a document JSON-safe (non-finite numbers → None, numpy scalars →
Python). :func:`dumps` writes strict JSON and, where it replaced a non-finite number, says so
in a top-level ``"non_finite"`` object: the path of each replaced value → ``"nan"``,
``"inf"`` or ``"-inf"``, so a reader can tell "no value" from "infinitely far".
"""

from __future__ import annotations

import json
import math

import numpy as np


def finite_number(v) -> float | None:
    """``v`` as a float if it is a finite JSON number (int or float, not a bool), else None.
    (A JSON integer can be too large for a float: that is not a finite number either.)"""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        x = float(v)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def finite_or_none(x):
    """JSON-ready copy: NaN/inf → None (JSON has no NaN; None says "no value", never 0)."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite_or_none(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _non_finite(x, path: str, out: dict) -> None:
    if isinstance(x, dict):
        for k, v in x.items():
            _non_finite(v, f"{path}.{k}" if path else str(k), out)
    elif isinstance(x, list | tuple):
        for i, v in enumerate(x):
            _non_finite(v, f"{path}[{i}]", out)
    elif isinstance(x, float | np.floating) and not math.isfinite(x):
        out[path] = "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def dumps(doc, **kwargs) -> str:
    """Strict JSON of ``doc`` (``allow_nan=False``): non-finite numbers written as null and
    listed in a top-level ``"non_finite"`` (for a dict document; a list document gets no
    flag, its nulls only)."""
    flags: dict = {}
    _non_finite(doc, "", flags)
    safe = finite_or_none(doc)
    if flags and isinstance(safe, dict):
        safe = {**safe, "non_finite": flags}
    return json.dumps(safe, allow_nan=False, **kwargs)
