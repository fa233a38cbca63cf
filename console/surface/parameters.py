"""Parameter documents: the live parameters as JSON, and a JSON change as a checked request.

One schema for ``GET|PUT /api/params``, the Virtual fixture panel and the replay: see
``docs/architecture.md`` (what crosses between threads: a request is validated here, queued
in the :class:`~console.control.params.ParamStore` and applied by the loop between ticks).
"""

from __future__ import annotations

import dataclasses

from ..control.admittance import AdmittanceGains
from ..control.params import LiveParams
from ..control.virtual_fixture import MODES, FixtureParams, preset
from .values import CommandError, as_bool, as_number, plain_words

#: The gains' names in a parameter document, with their units (field of
#: :class:`AdmittanceGains` → document name). The field names are accepted as aliases.
GAIN_NAMES = {
    "translation_gain": "translation_gain_mm_s_per_n",
    "rotation_gain": "rotation_gain_rad_s_per_nmm",
    "damping": "damping",
    "max_linear_speed": "max_linear_speed_mm_s",
    "max_angular_speed": "max_angular_speed_rad_s",
}
assert set(GAIN_NAMES) == {f.name for f in dataclasses.fields(AdmittanceGains)}
#: Document name (or alias) → field.
_GAIN_FIELD = {**{v: k for k, v in GAIN_NAMES.items()}, **{k: k for k in GAIN_NAMES}}


def params_to_doc(p: LiveParams, preset_name: str) -> dict:
    """The live parameters ``p`` as the ``/api/params`` document."""
    return {
        "preset": preset_name,
        "vf_on": p.vf_on,
        "mode": p.mode,
        "burr_radius_mm": p.burr_radius_mm,
        "drill_on": p.drill_on,
        "gains": {GAIN_NAMES[k]: v for k, v in dataclasses.asdict(p.gains).items()},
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
        if not isinstance(doc["mode"], str) or doc["mode"] not in MODES:
            raise CommandError(f"mode {doc['mode']!r}: valid {', '.join(MODES)}")
        changes["mode"] = doc["mode"]
    if "burr_radius_mm" in doc:
        changes["burr_radius_mm"] = as_number(doc["burr_radius_mm"], "burr_radius_mm")
    if "gains" in doc:
        g = doc["gains"]
        if not isinstance(g, dict) or set(g) - set(_GAIN_FIELD):
            raise CommandError(f"gains must be an object with keys among "
                               f"{list(GAIN_NAMES.values())}")
        values = dataclasses.asdict(cur.gains)
        given: dict[str, str] = {}
        for key, v in g.items():
            field = _GAIN_FIELD[key]
            if field in given:
                raise CommandError(f"gains: {given[field]} and {key} are the same gain; "
                                   "give one")
            given[field] = key
            values[field] = as_number(v, f"gains.{key}")
        try:
            changes["gains"] = AdmittanceGains(**values)
        except ValueError as exc:
            raise CommandError(plain_words(str(exc))) from None
    fixture = dict(zip(cur.names, cur.fixture, strict=True))
    touched: set[str] = set()
    if "preset" in doc:
        if not isinstance(doc["preset"], str):
            raise CommandError(f"preset must be a preset's name, got {doc['preset']!r}")
        try:
            p = preset(doc["preset"])
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        fixture = dict.fromkeys(cur.names, p)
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
                    raise CommandError(f"anatomies[{name!r}]: {plain_words(str(exc))}") \
                        from None
                touched.add(name)
        if enabled:
            changes["enabled"] = enabled
    if touched:
        changes["fixture"] = {n: fixture[n] for n in cur.names if n in touched}
    return changes
