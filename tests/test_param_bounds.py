"""Hard bounds on every gain, λ, damping, burr radius and speed limit (docs/safety.md): they
live in the validators, the sliders and the API share them (``PARAM_BOUNDS``), and a value
beyond them is a 422 naming the bound — the values the API used to accept included."""

from __future__ import annotations

import pytest
from api_helpers import operator_client

from console.control.admittance import AdmittanceGains
from console.control.params import LiveParams
from console.control.safety import SafetyConfig
from console.control.virtual_fixture import FixtureParams
from console.surface import Console
from console.surface.values import PARAM_BOUNDS

LAB = "Bony Labyrinth"


@pytest.fixture()
def console(phantom):
    seg, fields = phantom
    c = Console(seg, fields, source="phantom")
    yield c
    c.stop()


def test_the_sliders_bounds_are_the_validators_bounds():
    for owner in (FixtureParams, LiveParams, AdmittanceGains):
        for name, bound in owner.BOUNDS.items():
            assert PARAM_BOUNDS[name] == bound
    # Every slider the panels draw has its bound (console/ui/panels.py reads these keys).
    assert {"tau0_mm", "tauf_mm", "lam", "burr_radius_mm", "translation_gain",
            "rotation_gain", "max_linear_speed"} <= set(PARAM_BOUNDS)
    # And every speed/force limit of the safety layer has one too.
    assert {"linear_speed_soft", "linear_speed_hard", "angular_speed_soft",
            "angular_speed_hard", "force_soft_n", "force_hard_n"} == set(SafetyConfig.BOUNDS)


@pytest.mark.parametrize("body, words", [
    ({"gains": {"translation_gain_mm_s_per_n": 100.0}},
     ["translation_gain_mm_s_per_n", "bound [0, 5]"]),
    ({"gains": {"max_linear_speed_mm_s": 100.0}}, ["max_linear_speed_mm_s", "bound [0.5, 20]"]),
    ({"gains": {"damping": 1e-300}}, ["damping", "bound [0.001, 1]"]),
    ({"gains": {"translation_gain_mm_s_per_n": 1e9}}, ["translation_gain_mm_s_per_n", "bound"]),
    ({"gains": {"rotation_gain_rad_s_per_nmm": 1e9}}, ["rotation_gain_rad_s_per_nmm", "bound"]),
    ({"gains": {"translation_gain": 1e9}}, ["translation_gain", "bound"]),  # the old name
    ({"anatomies": {LAB: {"lam": 1e300}}}, ["lam", "bound [0.05, 10]"]),
    ({"anatomies": {LAB: {"tau0_mm": 0.0, "tauf_mm": 0.05}}}, ["tauf_mm", "bound"]),
    ({"burr_radius_mm": 0.01}, ["burr_radius_mm", "bound [0.1, 2]"]),
])
def test_values_beyond_the_bounds_are_a_422_naming_the_bound(console, body, words):
    client = operator_client(console)
    before = client.get("/api/params").json()
    r = client.put("/api/params", json=body)
    assert r.status_code == 422, r.text
    for w in words:
        assert w in r.json()["detail"], r.json()["detail"]
    console.loop.tick()
    assert client.get("/api/params").json() == before  # nothing applied


def test_values_at_the_bounds_are_accepted(console):
    client = operator_client(console)
    lo, hi = PARAM_BOUNDS["translation_gain"]
    r = client.put("/api/params", json={"gains": {"translation_gain_mm_s_per_n": hi,
                                                  "max_linear_speed_mm_s": 20.0}})
    assert r.status_code == 200, r.text
    console.loop.tick()
    assert console.params.current.gains.translation_gain == hi
    assert console.backend.config.gains.translation_gain == hi  # the robot's own law too
