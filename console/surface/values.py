"""What crosses the command surface: validation errors, checked values, bounds, JSON-safe docs.

The viser panels (``console/ui``), the REST API (``console/api``) and both command surfaces
(:class:`~console.surface.console.Console`, :class:`~console.surface.replay.ReplayConsole`)
import this module; it imports neither of them.
"""

from __future__ import annotations

import math

import numpy as np

from ..control.admittance import AdmittanceGains
from ..control.params import LiveParams
from ..control.virtual_fixture import FixtureParams

#: Slider bounds the panels and the API share: the validators' hard bounds themselves (one
#: source: a value beyond them is refused by the validator, a 422 naming the bound).
PARAM_BOUNDS = {**FixtureParams.BOUNDS, **LiveParams.BOUNDS, **AdmittanceGains.BOUNDS}


class CommandError(ValueError):
    """A command or parameter document the console refuses; the message names the field."""


def as_bool(v, name: str) -> bool:
    """``v`` if it is a JSON boolean, else :class:`CommandError` naming ``name``."""
    if not isinstance(v, bool):
        raise CommandError(f"{name} must be true or false, got {v!r}")
    return v


def as_number(v, name: str) -> float:
    """``v`` as a float if it is a finite JSON number, else :class:`CommandError`."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CommandError(f"{name} must be a finite number, got {v!r}")
    return float(v)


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


def hex_color(rgb) -> str:
    """``#rrggbb`` of an RGB triple in 0..1."""
    r, g, b = (min(255, max(0, round(float(c) * 255))) for c in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"


def anatomies_doc(seg, stats: dict, critical) -> list[dict]:
    """Every segment of ``seg``: name, label, colour (hex), drillable, whether it has a field
    (``critical``: the fields' names) and its volume (``stats``: name → segment stats)."""
    crit = set(critical)
    return [{"name": s.name, "label": int(s.label), "color": hex_color(s.color),
             "drillable": bool(s.drillable), "critical": s.name in crit,
             "volume_mm3": stats[s.name].volume_mm3 if s.name in stats else None}
            for s in seg.segments]


def nearest_doc(snap, names) -> dict | None:
    """The status's ``nearest``: the snapshot's nearest anatomy, its distance (mm) and
    ``beyond_field`` (farther than the field reaches: the distance is a lower bound)."""
    if snap is None or snap.nearest is None:
        return None
    k = list(names).index(snap.nearest)
    return {"name": snap.nearest, "distance_mm": float(snap.distances_mm[k]),
            "beyond_field": bool(snap.far[k])}
