"""Hard bounds of the values an operator or a file can set: one check, one message.

Each validator that owns a tunable value (``AdmittanceGains``, ``FixtureParams``,
``LiveParams``, ``SafetyConfig``) lists its bounds in a ``BOUNDS`` table ``{field: (lowest,
highest)}`` and refuses a value beyond them with :func:`check_bounds`'s message, which
names the field and the bound. The console's sliders and the API take their ranges from the
same tables (``console/surface/values.py``, ``PARAM_BOUNDS``), so a value the sliders cannot
reach is one the API refuses too (docs/safety.md).
"""

from __future__ import annotations

__all__ = ["check_bounds"]


def check_bounds(obj, owner: str, bounds: dict) -> None:
    """ValueError naming the field and its bound for the first field of ``obj`` outside
    ``bounds`` (``field: (lo, hi)``, inclusive). The fields are numbers already (the
    validator checked their type and finiteness first)."""
    for name, (lo, hi) in bounds.items():
        value = getattr(obj, name)
        if not lo <= value <= hi:
            raise ValueError(f"{owner}.{name} {value!r} is beyond its bound [{lo:g}, {hi:g}]")
