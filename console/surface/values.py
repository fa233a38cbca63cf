"""What crosses the command surface: validation errors, checked values, bounds, JSON-safe docs.

The viser panels (``console/ui``), the REST API (``console/api``) and both command surfaces
(:class:`~console.surface.console.Console`, :class:`~console.surface.replay.ReplayConsole`)
import this module; it imports neither of them.
"""

from __future__ import annotations

from ..control.admittance import AdmittanceGains
from ..control.params import LiveParams
from ..control.virtual_fixture import FixtureParams
from ..jsonsafe import (
    finite_number,
    finite_or_none,  # noqa: F401 (the surface's JSON-safe docs)
)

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
    x = finite_number(v)
    if x is not None:
        return x
    text = (f"an integer of {v.bit_length()} bits"
            if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 10 ** 20 else repr(v))
    raise CommandError(f"{name} must be a finite number, got {text}")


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


#: What the safety layer's condition codes mean, for people (``docs/safety.md``).
CONDITION_WORDS = {
    "estop": "E-STOP",
    "force_invalid": "force sensor invalid",
    "force_saturated": "force sensor saturated",
    "pose_invalid": "robot pose invalid",
    "tracker_invalid": "reference marker unusable",
    "overrun_stall": "control loop stalled",
    "overrun_sustained": "control loop overrunning",
    "command_invalid": "command not a number",
    "velocity_hard": "commanded speed above the hard limit",
    "force_hard": "commanded force above the hard limit",
    "distance_invalid": "distance to an anatomy not a number",
    "overspeed": "measured tip speed above the hard limit",
}

#: Class names of the validators, which an operator should not have to read.
_INTERNAL_PREFIXES = ("FixtureParams.", "AdmittanceGains.", "LiveParams.", "SafetyConfig.",
                      "LoopConfig.")


def plain_words(message: str) -> str:
    """A validator's message without class names: ``FixtureParams.tauf_mm (3.0) must be >
    tau0_mm (4.0)`` → ``tauf_mm (3.0) must be > tau0_mm (4.0)`` (the fields keep their unit
    suffix)."""
    for prefix in _INTERNAL_PREFIXES:
        message = message.replace(prefix, "")
    return message


def fault_text(message: str) -> str:
    """A latched fault's message for people: each ``code: detail`` part with the code in
    words, once (``estop: e-stop engaged`` → ``E-STOP: e-stop engaged``)."""
    parts = []
    for part in str(message).split("; "):
        code, sep, detail = part.partition(": ")
        if sep and code in CONDITION_WORDS:
            parts.append(f"{CONDITION_WORDS[code]}: {detail}")
        else:
            parts.append(part)
    return "; ".join(parts)
