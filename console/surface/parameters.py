"""Parameter documents: the live parameters as JSON, and a JSON change as a checked request.

One schema for ``GET|PUT /api/params``, the Virtual fixture panel and the replay: see
``docs/architecture.md`` (what crosses between threads: a request is validated here, queued
in the :class:`~console.control.params.ParamStore` and applied by the loop between ticks).
"""

from __future__ import annotations

import dataclasses

from ..control.admittance import AdmittanceGains
from ..control.params import LiveParams
from ..control.virtual_fixture import MODES, FixtureParams, preset_params
from .values import CommandError, as_bool, as_number

#: The gains' names in a parameter document.
GAIN_KEYS = tuple(f.name for f in dataclasses.fields(AdmittanceGains))


def params_to_doc(p: LiveParams, preset_name: str) -> dict:
    """The live parameters ``p`` as the ``/api/params`` document."""
    return {
        "preset": preset_name,
        "vf_on": p.vf_on,
        "mode": p.mode,
        "burr_radius_mm": p.burr_radius_mm,
        "drill_on": p.drill_on,
        "gains": dataclasses.asdict(p.gains),
        "anatomies": {n: {"enabled": on, "tau0_mm": f.tau0_mm, "tauf_mm": f.tauf_mm,
                          "lam": f.lam}
                      for n, f, on in zip(p.names, p.fixture, p.enabled, strict=True)},
    }


def param_changes(doc: dict, cur: LiveParams, geometry_known: bool = True) -> dict:
    """The :class:`~console.control.params.ParamStore` request of a (partial) parameter
    document (the :func:`params_to_doc` schema) against the parameters ``cur`` in force.

    ``preset`` applies a preset's τ0/τf/λ to every anatomy first. ``geometry_known``: False
    while no calibration is applied (turning the fixture on is then refused). Raises
    :class:`CommandError` naming the field that is wrong.
    """
    known = {"preset", "vf_on", "mode", "burr_radius_mm", "drill_on", "gains", "anatomies"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise CommandError(f"unknown parameter(s) {unknown}; known: {sorted(known)}")
    changes: dict = {}
    for key in ("vf_on", "drill_on"):
        if key in doc:
            changes[key] = as_bool(doc[key], key)
    if changes.get("vf_on") and not geometry_known:
        raise CommandError("vf_on: no calibration is applied yet (--calibrate), so where "
                           "the burr is in the image is unknown; finish the calibration "
                           "and apply it first")
    if "mode" in doc:
        if doc["mode"] not in MODES:
            raise CommandError(f"mode {doc['mode']!r}: valid {', '.join(MODES)}")
        changes["mode"] = doc["mode"]
    if "burr_radius_mm" in doc:
        changes["burr_radius_mm"] = as_number(doc["burr_radius_mm"], "burr_radius_mm")
    if "gains" in doc:
        g = doc["gains"]
        if not isinstance(g, dict) or set(g) - set(GAIN_KEYS):
            raise CommandError(f"gains must be an object with keys among {list(GAIN_KEYS)}")
        values = dataclasses.asdict(cur.gains)
        values.update({k: as_number(v, f"gains.{k}") for k, v in g.items()})
        try:
            changes["gains"] = AdmittanceGains(**values)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
    fixture = dict(zip(cur.names, cur.fixture, strict=True))
    touched: set[str] = set()
    if "preset" in doc:
        try:
            per = preset_params(doc["preset"], cur.names)  # built-in or a preset file
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        fixture = dict(zip(cur.names, per, strict=True))
        touched = set(cur.names)
    if "anatomies" in doc:
        per = doc["anatomies"]
        if not isinstance(per, dict):
            raise CommandError("anatomies must be an object {name: {...}}")
        enabled = {}
        for name, fields in per.items():
            if name not in cur.names:
                raise CommandError(f"anatomies: no anatomy {name!r}; anatomies: "
                                   f"{', '.join(cur.names)}")
            if not isinstance(fields, dict) or set(fields) - {"enabled", "tau0_mm",
                                                              "tauf_mm", "lam"}:
                raise CommandError(f"anatomies[{name!r}] must be an object with keys among "
                                   "enabled, tau0_mm, tauf_mm, lam")
            if "enabled" in fields:
                enabled[name] = as_bool(fields["enabled"], f"anatomies[{name!r}].enabled")
            f = fixture[name]
            vals = {k: as_number(fields.get(k, getattr(f, k)), f"anatomies[{name!r}].{k}")
                    for k in ("tau0_mm", "tauf_mm", "lam")}
            if any(k in fields for k in vals):
                try:
                    fixture[name] = FixtureParams(**vals)
                except ValueError as exc:
                    raise CommandError(f"anatomies[{name!r}]: {exc}") from None
                touched.add(name)
        if enabled:
            changes["enabled"] = enabled
    if touched:
        changes["fixture"] = {n: fixture[n] for n in cur.names if n in touched}
    return changes
