"""Parameter documents: the live parameters as JSON, and a JSON change as a checked request.

One schema for ``GET|PUT /api/params``, the Virtual fixture panel and the replay: see
``docs/architecture.md`` (what crosses between threads: a request is validated here, queued
in the :class:`~console.control.params.ParamStore` and applied by the loop between ticks).
"""

from __future__ import annotations

import dataclasses
import re

from ..control.admittance import AdmittanceGains
from ..control.params import LiveParams
from ..control.virtual_fixture import MODES, FixtureParams, preset_params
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
    document (the :func:`params_to_doc` schema), checked against ``cur`` (the parameters as
    they will be: ``ParamStore.pending``). The request names only the fields the document
    changes (the gains and the τ0/τf/λ it gives), never a whole object copied from ``cur``.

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
        given: dict[str, float] = {}
        named: dict[str, str] = {}
        for key, v in g.items():
            field = _GAIN_FIELD[key]
            if field in named:
                raise CommandError(f"gains: {named[field]} and {key} are the same gain; "
                                   "give one")
            named[field] = key
            given[field] = as_number(v, f"gains.{key}")
        try:
            AdmittanceGains(**{**dataclasses.asdict(cur.gains), **given})  # checked now
        except ValueError as exc:
            raise CommandError(_gain_words(plain_words(str(exc)), named)) from None
        changes["gains"] = given  # only these: merged into the gains in force when applied
    fixture = dict(zip(cur.names, cur.fixture, strict=True))
    whole: set[str] = set()  # anatomies whose three fields all change (a preset)
    partial: dict[str, dict] = {}  # anatomy -> only the fields the document gives
    if "preset" in doc:
        if not isinstance(doc["preset"], str):
            raise CommandError(f"preset must be a preset's name, got {doc['preset']!r}")
        try:
            per = preset_params(doc["preset"], cur.names)  # built-in or a preset file
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        fixture = dict(zip(cur.names, per, strict=True))
        whole = set(cur.names)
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
                    fixture[name] = FixtureParams(**vals)  # checked now, as it will be
                except ValueError as exc:
                    raise CommandError(f"anatomies[{name!r}]: {plain_words(str(exc))}") \
                        from None
                partial[name] = {k: vals[k] for k in vals if k in fields}
        if enabled:
            changes["enabled"] = enabled
    if whole or partial:
        # A preset replaces all three fields; otherwise only the given ones travel, merged
        # into the anatomy's parameters in force when the loop applies them (a concurrent
        # change of another field is kept: docs/architecture.md).
        changes["fixture"] = {n: fixture[n] if n in whole else partial[n]
                              for n in cur.names if n in whole or n in partial}
    return changes


def _gain_words(message: str, named: dict[str, str]) -> str:
    """``message`` of :class:`AdmittanceGains` with each gain called as the document calls
    it: the name the client sent (``named``: field → key), else its name with units."""
    for field, doc_name in {**GAIN_NAMES, **named}.items():
        message = re.sub(rf"\b{field}\b", doc_name, message)
    return message
