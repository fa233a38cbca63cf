"""Property tests of the virtual-fixture law (docs/virtual-fixture.md), both modes, numpy API
and kernel.

Notation as in the module: ``a = F_H · u`` (negative = approaching), ``s = |F_SDF|``.
The helpers ``_approach_overshoot`` and ``_retreat_loss`` are the predicates of the main
properties; ``test_printed_case_order_fails_these_properties`` shows they reject the case
order the paper prints, so the properties can fail.
"""

from __future__ import annotations

import math
import re

import numba
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from console.control import virtual_fixture as vf
from console.control.virtual_fixture import FixtureParams

MODES = ("paper", "passive")
DENTAL = vf.PRESETS["dental_stone"]
TEMPORAL = vf.PRESETS["temporal_bone"]


def tol(f_hand) -> float:
    """Float tolerance (N) for sums of a few products of forces up to ~50 N."""
    return 1e-12 * (1.0 + float(np.linalg.norm(f_hand)))


def margin(f_hand) -> float:
    """|F_H·u| below this (N) is "sideways": the law recomputes u, and rounding may put the
    hand on either side of a = 0, where mode paper is discontinuous by design."""
    return 1e-9 * (1.0 + float(np.linalg.norm(f_hand)))


# --------------------------------------------------------------------------- strategies

unit_float = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def unit_vectors(draw):
    v = np.array(draw(st.tuples(unit_float, unit_float, unit_float)))
    n = np.linalg.norm(v)
    if n < 0.1:
        return np.array([0.0, 0.0, 1.0])
    return v / n


@st.composite
def hand_forces(draw, min_n=1e-3, max_n=50.0):
    """A hand force (3,) N, magnitude in [min_n, max_n]."""
    return draw(st.floats(min_n, max_n)) * draw(unit_vectors())


@st.composite
def fixture_params(draw):
    if draw(st.booleans()):
        return draw(st.sampled_from(list(vf.PRESETS.values())))
    tau0 = draw(st.floats(0.0, 3.0))
    tauf = draw(st.floats(max(tau0 + 0.05, FixtureParams.BOUNDS["tauf_mm"][0]),
                          vf.TAU_F_MAX_MM))
    return FixtureParams(tau0, tauf, draw(st.floats(0.1, 5.0)))


@st.composite
def scenes(draw, min_anatomies=0, max_anatomies=5, garbage_inactive=False):
    """(distances (A,), directions (A, 3), params list), distances around the thresholds."""
    k = draw(st.integers(min_anatomies, max_anatomies))
    params = [draw(fixture_params()) for _ in range(k)]
    d = [
        draw(
            st.one_of(
                st.floats(-5.0, 10.0),
                st.floats(p.tau0_mm, p.tauf_mm),  # the decaying band, most of the law
                st.sampled_from([p.tau0_mm, p.tauf_mm, math.inf]),
            )
        )
        for p in params
    ]
    n = np.array([draw(unit_vectors()) for _ in range(k)]).reshape(k, 3)
    d = np.array(d, dtype=np.float64)
    if garbage_inactive:  # where d ≥ τf the direction is ignored: may even be NaN
        tauf = np.array([p.tauf_mm for p in params])
        n[d >= tauf] = np.nan
    return d, n, params


def _u_and_s(f_sdf):
    s = float(np.linalg.norm(f_sdf))
    return (f_sdf / s if s > vf.F_SDF_ZERO_N else None), s


def _perpendicular(n, v):
    """A unit vector ⟂ n, from v when v is not (nearly) parallel to n."""
    t = v - (v @ n) * n
    if np.linalg.norm(t) < 0.1:
        t = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    return t / np.linalg.norm(t)


def _approaching(f_hand, u):
    """Same-magnitude hand force with F_H·u ≤ 0: reflect across the plane ⟂ u.

    F_SDF depends on F_H only through |F_H|, so the reflection leaves F_SDF and u unchanged.
    """
    a = f_hand @ u
    return f_hand - 2.0 * a * u if a > 0 else f_hand


def _approach_overshoot(f_hand, f_c, u):
    """(F_H + F_C)·u: > 0 means the total points back at the surgeon along u."""
    return float((f_hand + f_c) @ u)


def _retreat_loss(f_hand, f_c, u):
    """How much of a retreating hand's component along u the fixture removes (≤ 0 wanted)."""
    return float(f_hand @ u - (f_hand + f_c) @ u)


# --------------------------------------------------------------------------- known answers


def test_magnitude_factor_known_answers():
    f = vf.fixture_magnitude_factor
    assert f(0.5, 1.0, 4.0, 1.0) == 1.0  # inside τ0: full
    assert f(-3.0, 1.0, 4.0, 1.0) == 1.0  # inside the anatomy: full
    assert f(1.0, 1.0, 4.0, 1.0) == 1.0  # at τ0: exp(0)
    assert math.isclose(f(2.0, 1.0, 4.0, 1.0), math.exp(-1.0), rel_tol=1e-15)
    assert math.isclose(f(3.0, 0.5, 4.0, 2.0), math.exp(-5.0), rel_tol=1e-15)
    assert f(4.0, 1.0, 4.0, 1.0) == 0.0  # at τf: off
    assert f(math.inf, 1.0, 4.0, 1.0) == 0.0
    arr = f(np.array([0.0, 2.0, 5.0]), 1.0, 4.0, 1.0)
    assert np.allclose(arr, [1.0, math.exp(-1.0), 0.0])


@given(p=fixture_params(), d=st.floats(-10.0, 20.0))
def test_magnitude_factor_formula(p, d):
    expected = 1.0 if d < p.tau0_mm else math.exp(p.lam * (p.tau0_mm - d)) if d < p.tauf_mm else 0.0
    got = vf.fixture_magnitude_factor(d, p.tau0_mm, p.tauf_mm, p.lam)
    assert math.isclose(got, expected, rel_tol=1e-15, abs_tol=0.0)


@pytest.mark.parametrize("mode", MODES)
def test_dental_stone_two_mm_gives_exp_minus_one(mode):
    f_hand = np.array([3.0, 0.0, -4.0])  # |F_H| = 5 N
    n = np.array([0.0, 0.0, 1.0])
    f_sdf, _ = vf.virtual_fixture_force(f_hand, [2.0], [n], [DENTAL], mode)
    assert np.allclose(f_sdf, 5.0 * math.exp(-1.0) * n, rtol=1e-15, atol=0)


def test_compliance_known_answers():
    n = np.array([0.0, 0.0, 1.0])
    e = math.exp(-1.0)
    cases = [
        # (f_hand, d, paper F_C, passive F_C) at the dental-stone preset
        ([0, 0, -1.0], 2.0, e * n, e * n),  # strong approach (a = -1 < -s): reduced by s
        ([0, 0, -1.0], 0.5, n, n),  # a = -s exactly: both cases give s·u; total 0
        ([1.0, 0, -1.0], 0.5, n, n),  # weak approach (s = √2): cancelled, sideways kept
        ([0, 0, 1.0], 2.0, e * n, 0 * n),  # retreat: paper steers away, passive nothing
        ([1.0, 0, 0.0], 2.0, e * n, 0 * n),  # sideways (a = 0)
        ([0, 0, -1.0], 5.0, 0 * n, 0 * n),  # beyond τf
    ]
    for f_hand, d, paper, passive in cases:
        for mode, expected in (("paper", paper), ("passive", passive)):
            _, f_c = vf.virtual_fixture_force(f_hand, [d], [n], DENTAL, mode)
            assert np.allclose(f_c, expected, atol=1e-15), (f_hand, d, mode, f_c)


@pytest.mark.parametrize("mode", MODES)
def test_opposite_anatomies_cancel_to_zero(mode):
    # The burr between two anatomies: F_SDF = 0, u undefined, F_C must be 0 (not NaN).
    f_sdf, f_c = vf.virtual_fixture_force(
        [0.0, 0.0, -5.0], [0.0, 0.0], [[1.0, 0, 0], [-1.0, 0, 0]], DENTAL, mode
    )
    assert np.array_equal(f_sdf, np.zeros(3)) and np.array_equal(f_c, np.zeros(3))


@pytest.mark.parametrize("mode", MODES)
def test_no_anatomies_gives_zero(mode):
    f_sdf, f_c = vf.virtual_fixture_force([1.0, 2.0, 3.0], np.zeros(0), np.zeros((0, 3)), [], mode)
    assert np.array_equal(f_sdf, np.zeros(3)) and np.array_equal(f_c, np.zeros(3))


# --------------------------------------------------------------------------- properties


@pytest.mark.parametrize("mode", MODES)
@settings(deadline=None)  # may be the first to load (or compile) the kernel
@given(scene=scenes())
def test_zero_hand_force_gives_zero(mode, scene):
    d, n, params = scene
    f_sdf, f_c = vf.virtual_fixture_force(np.zeros(3), d, n, params, mode)
    assert np.array_equal(f_sdf, np.zeros(3))
    assert np.array_equal(f_c, np.zeros(3))
    assert all(np.array_equal(x, np.zeros(3)) for x in _kernel(np.zeros(3), d, n, params, mode))


@pytest.mark.parametrize("mode", MODES)
@given(scene=scenes(min_anatomies=1), f_hand=hand_forces(), data=st.data())
def test_every_anatomy_beyond_tauf_gives_zero(mode, scene, f_hand, data):
    _, n, params = scene
    beyond = st.one_of(st.just(0.0), st.floats(0.0, 20.0), st.just(math.inf))
    d = np.array([p.tauf_mm + data.draw(beyond) for p in params])
    f_sdf, f_c = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    assert np.array_equal(f_sdf, np.zeros(3))
    assert np.array_equal(f_c, np.zeros(3))


@pytest.mark.parametrize("mode", MODES)
@given(p=fixture_params(), n=unit_vectors(), f_hand=hand_forces(), data=st.data())
def test_inside_tau0_approach_cancelled_tangential_kept(mode, p, n, f_hand, data):
    d = data.draw(st.floats(-5.0, p.tau0_mm, exclude_max=True))
    f_hand = _approaching(f_hand, n)
    assume(f_hand @ n < -margin(f_hand))  # the hand pushes toward the anatomy
    _, f_c = vf.virtual_fixture_force(f_hand, [d], [n], [p], mode)
    total = f_hand + f_c
    assert abs(total @ n) <= tol(f_hand)  # approach component exactly 0
    tangential = lambda v: v - (v @ n) * n  # noqa: E731
    assert np.allclose(tangential(total), tangential(f_hand), rtol=0, atol=tol(f_hand))


@pytest.mark.parametrize("mode", MODES)
@given(scene=scenes(min_anatomies=1), f_hand=hand_forces())
def test_total_never_points_back_while_approaching(mode, scene, f_hand):
    d, n, params = scene
    f_sdf, _ = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    u, s = _u_and_s(f_sdf)
    assume(u is not None)
    f_hand = _approaching(f_hand, u)
    assume(f_hand @ u < -margin(f_hand))
    f_sdf2, f_c = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    assert np.allclose(f_sdf2, f_sdf, atol=tol(f_hand))  # reflection kept F_SDF
    assert _approach_overshoot(f_hand, f_c, u) <= tol(f_hand)
    # Stronger: while approaching both modes give (F_H + F_C)·u = min(a + s, 0): the approach
    # is reduced by at most |F_SDF| and cancelled only where it is weaker than the fixture.
    a = f_hand @ u
    assert math.isclose(_approach_overshoot(f_hand, f_c, u), min(a + s, 0.0), abs_tol=tol(f_hand))


@given(scene=scenes(min_anatomies=1), f_hand=hand_forces())
def test_modes_agree_while_approaching(scene, f_hand):
    d, n, params = scene
    f_sdf, _ = vf.virtual_fixture_force(f_hand, d, n, params)
    u, _ = _u_and_s(f_sdf)
    assume(u is not None)
    f_hand = _approaching(f_hand, u)
    assume(f_hand @ u < -margin(f_hand))
    _, paper = vf.virtual_fixture_force(f_hand, d, n, params, "paper")
    _, passive = vf.virtual_fixture_force(f_hand, d, n, params, "passive")
    assert np.allclose(paper, passive, rtol=0, atol=tol(f_hand))


@pytest.mark.parametrize("mode", MODES)
@given(scene=scenes(min_anatomies=1), f_hand=hand_forces())
def test_retreat_is_never_cancelled(mode, scene, f_hand):
    d, n, params = scene
    f_sdf, _ = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    u, _ = _u_and_s(f_sdf)
    assume(u is not None)
    f_hand = -_approaching(f_hand, u)  # F_H·u ≥ 0: moving away
    assume(f_hand @ u > margin(f_hand))
    _, f_c = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    assert _retreat_loss(f_hand, f_c, u) <= tol(f_hand)
    expected = f_sdf if mode == "paper" else np.zeros(3)  # paper steers away, passive not
    assert np.allclose(f_c, expected, rtol=0, atol=tol(f_hand))


@pytest.mark.parametrize("mode", MODES)
@given(scene=scenes(), f_hand=hand_forces())
def test_compliance_is_along_u_and_bounded_by_fsdf(mode, scene, f_hand):
    d, n, params = scene
    f_sdf, f_c = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    u, s = _u_and_s(f_sdf)
    assert np.linalg.norm(f_c) <= s + tol(f_hand)
    if u is not None:
        assert np.allclose(np.cross(f_c, u), 0.0, atol=tol(f_hand))


# --------------------------------------------------------------------------- continuity


@pytest.mark.parametrize("mode", MODES)
@given(
    p=fixture_params(),
    n=unit_vectors(),
    f_hand=hand_forces(),
    eps=st.floats(1e-12, 1e-3),
)
def test_compliance_continuous_at_tau0(mode, p, n, f_hand, eps):
    # One anatomy: u = n is fixed, s = |F_H|·factor(d), and F_C is 1-Lipschitz in s.
    below = vf.virtual_fixture_force(f_hand, [p.tau0_mm - eps], [n], [p], mode)[1]
    at = vf.virtual_fixture_force(f_hand, [p.tau0_mm], [n], [p], mode)[1]
    above = vf.virtual_fixture_force(f_hand, [p.tau0_mm + eps], [n], [p], mode)[1]
    bound = np.linalg.norm(f_hand) * p.lam * eps + tol(f_hand)
    assert np.linalg.norm(below - at) <= tol(f_hand)  # factor is exactly 1 up to τ0
    assert np.linalg.norm(above - at) <= bound


@pytest.mark.parametrize("mode", MODES)
@given(
    p=fixture_params(),
    n=unit_vectors(),
    t=unit_vectors(),
    mag=st.floats(0.01, 50.0),
    data=st.data(),
    delta=st.floats(1e-9, 1e-3),
)
def test_compliance_continuous_across_case_switch(mode, p, n, t, mag, data, delta):
    # Place the hand exactly on the switch a = -s of the paper rule, then rotate it by ±delta
    # in the plane (n, t): F_C must move by O(delta), not jump.
    t = _perpendicular(n, t)
    d = data.draw(st.floats(p.tau0_mm, p.tauf_mm, exclude_max=True))
    m = vf.fixture_magnitude_factor(d, p.tau0_mm, p.tauf_mm, p.lam)  # cos of switch angle
    theta = math.acos(min(m, 1.0))
    assume(theta + delta < math.pi / 2)  # stay on the approaching side (a < 0)
    hand = lambda th: mag * (-math.cos(th) * n + math.sin(th) * t)  # noqa: E731
    f_cs = [
        vf.virtual_fixture_force(hand(th), [d], [n], [p], mode)[1]
        for th in (theta - delta, theta, theta + delta)
    ]
    bound = 2.0 * mag * delta + 1e-12 * (1 + mag)
    assert np.linalg.norm(f_cs[0] - f_cs[1]) <= bound
    assert np.linalg.norm(f_cs[2] - f_cs[1]) <= bound


@pytest.mark.parametrize("mode", MODES)
@given(scene=scenes(min_anatomies=1), f1=hand_forces(), step=hand_forces(1e-9, 1.0))
def test_compliance_lipschitz_in_hand_force_while_approaching(mode, scene, f1, step):
    # u does not depend on F_H (F_max = |F_H| scales every F_a alike), s = M·|F_H| with
    # M = |Σ factor_a n_a|, and F_C = min(s, -a) u: Lipschitz with constant max(M, 1) over any
    # segment of approaching hand forces — including across the switch a = -s.
    d, n, params = scene
    f_sdf, _ = vf.virtual_fixture_force(f1, d, n, params, mode)
    u, s = _u_and_s(f_sdf)
    assume(u is not None)
    f1 = _approaching(f1, u)
    f2 = f1 + step
    assume(f1 @ u < -margin(f1) and f2 @ u < -margin(f2))
    c1 = vf.virtual_fixture_force(f1, d, n, params, mode)[1]
    c2 = vf.virtual_fixture_force(f2, d, n, params, mode)[1]
    lipschitz = max(s / np.linalg.norm(f1), 1.0)
    assert np.linalg.norm(c1 - c2) <= lipschitz * np.linalg.norm(step) * (1 + 1e-9) + tol(f1)


# --------------------------------------------------------------------------- discontinuities


@pytest.mark.parametrize(
    ("params", "expected"), [(DENTAL, math.exp(-3.0)), (TEMPORAL, math.exp(-7.0))]
)
def test_tauf_discontinuity_value(params, expected):
    just_below = np.nextafter(params.tauf_mm, -math.inf)
    f = vf.fixture_magnitude_factor
    assert math.isclose(
        f(just_below, params.tau0_mm, params.tauf_mm, params.lam), expected, rel_tol=1e-12
    )
    assert f(params.tauf_mm, params.tau0_mm, params.tauf_mm, params.lam) == 0.0
    f_sdf, _ = vf.virtual_fixture_force([0, 0, -10.0], [just_below], [[0, 0, 1.0]], params)
    assert math.isclose(np.linalg.norm(f_sdf), 10.0 * expected, rel_tol=1e-12)


def test_tauf_step_documented_figure():
    # docs/virtual-fixture.md's "5 %" is exp(-3) = 4.98 % at the dental stone; the docstring
    # states the figure.
    assert f"{100 * math.exp(-3.0):.2f} %" == "4.98 %"
    assert "4.98 %" in vf.__doc__ and "0.000912" in vf.__doc__


@given(n=unit_vectors(), t=unit_vectors(), mag=st.floats(0.01, 50.0), eps=st.floats(1e-9, 1e-3))
def test_paper_jumps_when_hand_component_changes_sign_passive_does_not(n, t, mag, eps):
    t = _perpendicular(n, t)
    d, s = 2.0, mag * math.exp(-1.0)  # dental stone at 2 mm
    toward = mag * (t - eps * n) / math.hypot(1, eps)
    away = mag * (t + eps * n) / math.hypot(1, eps)
    f_c = {
        (mode, side): vf.virtual_fixture_force(h, [d], [n], DENTAL, mode)[1]
        for mode in MODES
        for side, h in (("toward", toward), ("away", away))
    }
    assert np.linalg.norm(f_c["paper", "toward"]) <= mag * eps * 1.001  # −F_H∥ → 0
    assert np.allclose(f_c["paper", "away"], s * n, rtol=1e-12)  # F_SDF: a jump of s
    assert np.linalg.norm(f_c["passive", "toward"]) <= mag * eps * 1.001
    assert np.array_equal(f_c["passive", "away"], np.zeros(3))


def _printed_order_compliance(f_hand, f_sdf):
    """The paper's rule with its cases in the printed order (the one we must NOT implement)."""
    s = np.linalg.norm(f_sdf)
    u = f_sdf / s
    f_par = (f_hand @ u) * u
    return f_sdf if (f_hand + f_sdf) @ f_par < 0 else -f_par


def test_printed_case_order_fails_these_properties():
    # Sanity check of the tests themselves: the predicates used above reject the printed
    # order, while the implemented order passes them on the same inputs.
    n = np.array([0.0, 0.0, 1.0])
    weak_approach = np.array([1.0, 0.0, -0.5])  # inside τ0: s = |F_H| > 0.5
    retreat = np.array([0.0, 0.0, 1.0])
    for f_hand, predicate in ((weak_approach, _approach_overshoot), (retreat, _retreat_loss)):
        f_sdf, f_c = vf.virtual_fixture_force(f_hand, [0.5], [n], DENTAL, "paper")
        assert predicate(f_hand, f_c, n) <= tol(f_hand)
        assert predicate(f_hand, _printed_order_compliance(f_hand, f_sdf), n) > 0.1
    # ...and far from the anatomy it would cancel a strong approach entirely.
    strong = np.array([0.0, 0.0, -1.0])
    f_sdf, f_c = vf.virtual_fixture_force(strong, [3.9], [n], DENTAL, "paper")
    assert _approach_overshoot(strong, _printed_order_compliance(strong, f_sdf), n) == 0.0
    assert _approach_overshoot(strong, f_c, n) < -0.9  # only reduced by |F_SDF| ≈ 0.055 N


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(tau0_mm=math.nan, tauf_mm=4.0, lam=1.0), "tau0_mm"),
        (dict(tau0_mm=1.0, tauf_mm=math.inf, lam=1.0), "tauf_mm"),
        (dict(tau0_mm=1.0, tauf_mm=4.0, lam=math.nan), "lam"),
        (dict(tau0_mm=-0.1, tauf_mm=4.0, lam=1.0), "tau0_mm"),
        (dict(tau0_mm=4.0, tauf_mm=4.0, lam=1.0), "tauf_mm"),
        (dict(tau0_mm=5.0, tauf_mm=4.0, lam=1.0), "tauf_mm"),
        (dict(tau0_mm=1.0, tauf_mm=8.5, lam=1.0), "TAU_F_MAX_MM"),
        (dict(tau0_mm=1.0, tauf_mm=4.0, lam=0.0), "lam"),
        (dict(tau0_mm=1.0, tauf_mm=4.0, lam=-1.0), "lam"),
        (dict(tau0_mm="1", tauf_mm=4.0, lam=1.0), "tau0_mm"),
        (dict(tau0_mm=1.0, tauf_mm=True, lam=1.0), "tauf_mm"),
        (dict(tau0_mm=1.0, tauf_mm=4.0, lam=1e300),
         r"lam 1e\+300 is beyond its bound \[0.05, 10\]"),
        (dict(tau0_mm=0.0, tauf_mm=0.05, lam=1.0), r"tauf_mm 0.05 is beyond its bound"),
    ],
)
def test_fixture_params_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        FixtureParams(**kwargs)


def test_fixture_params_accepts_bounds_and_is_frozen():
    p = FixtureParams(0, vf.TAU_F_MAX_MM, 1)
    assert p.tau0_mm == 0.0 and isinstance(p.tau0_mm, float)
    with pytest.raises(AttributeError):
        p.lam = 2.0  # type: ignore[misc]


def test_presets():
    assert vf.preset("dental_stone") == FixtureParams(1.0, 4.0, 1.0)
    assert vf.preset("temporal_bone") == FixtureParams(0.5, 4.0, 2.0)
    with pytest.raises(ValueError, match="dental_stone, temporal_bone"):
        vf.preset("cadaver")


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: vf.virtual_fixture_force([0, 0], [1.0], [[0, 0, 1]], DENTAL), "f_hand"),
        (lambda: vf.virtual_fixture_force([0, 0, np.nan], [1.0], [[0, 0, 1]], DENTAL), "f_hand"),
        (lambda: vf.virtual_fixture_force([0, 0, 1], [[1.0]], [[0, 0, 1]], DENTAL), "distances"),
        (lambda: vf.virtual_fixture_force([0, 0, 1], [np.nan], [[0, 0, 1]], DENTAL), "distances"),
        (lambda: vf.virtual_fixture_force([0, 0, 1], [1.0], [0, 0, 1], DENTAL), "directions"),
        (lambda: vf.virtual_fixture_force([0, 0, 1], [1.0], [[0, 0, 2]], DENTAL), "unit"),
        (lambda: vf.virtual_fixture_force([0, 0, 1], [1.0], [[0, 0, 1]], [DENTAL] * 2), "2"),
        (lambda: vf.virtual_fixture_force([0, 0, 1], [1.0], [[0, 0, 1]], [1.0]), "FixtureParams"),
        (lambda: vf.virtual_fixture_force([0, 0, 1], [1.0], [[0, 0, 1]], DENTAL, "x"), "paper"),
        (lambda: vf.compliance_force([0, 0, 1], [0, 0, np.inf]), "f_sdf"),
        (lambda: vf.sdf_force([0, 0, 1], [1.0], [[0, 0, 1]], [1.0], [0.5], [1.0]), "tau0"),
        (lambda: vf.sdf_force([0, 0, 1], [1.0], [[0, 0, 1]], [1.0], [4.0], [1.0, 2.0]), "lam"),
    ],
)
def test_law_input_validation(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_directions_ignored_where_inactive():
    # Beyond τf the SDF may report any direction (even none): it must not matter.
    f_sdf, f_c = vf.virtual_fixture_force(
        [0, 0, -1.0], [9.0, math.inf], [[0, 0, 7.0], [np.nan] * 3], DENTAL
    )
    assert np.array_equal(f_sdf, np.zeros(3)) and np.array_equal(f_c, np.zeros(3))


# --------------------------------------------------------------------------- numba kernel


def _kernel(f_hand, d, n, params, mode):
    tau0, tauf, lam = vf.params_arrays(params, len(d))
    out_sdf, out_c = np.full(3, np.nan), np.full(3, np.nan)
    vf.vf_force_into(
        np.asarray(f_hand, dtype=np.float64),
        np.ascontiguousarray(d, dtype=np.float64),
        np.ascontiguousarray(n, dtype=np.float64),
        tau0,
        tauf,
        lam,
        vf.mode_to_int(mode),
        out_sdf,
        out_c,
    )
    return out_sdf, out_c


@pytest.mark.parametrize("mode", MODES)
@settings(deadline=None)  # the first example loads (or compiles) the kernel
@given(scene=scenes(garbage_inactive=True), f_hand=hand_forces(), side=st.integers(-1, 1))
def test_kernel_matches_numpy(mode, scene, f_hand, side):
    d, n, params = scene
    f_sdf, _ = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    u, _ = _u_and_s(f_sdf)
    if u is not None and side:  # cover approach (strong and weak) and retreat evenly
        f_hand = side * _approaching(f_hand, u)
    f_sdf, f_c = vf.virtual_fixture_force(f_hand, d, n, params, mode)
    k_sdf, k_c = _kernel(f_hand, d, n, params, mode)
    # Sums may be ordered differently: equal to rounding. Paper mode is discontinuous at
    # a = 0, where rounding may pick either side: leave out that measure-zero band there.
    u, _ = _u_and_s(f_sdf)
    if mode == "paper" and u is not None:
        assume(abs(f_hand @ u) > margin(f_hand))
    assert np.allclose(k_sdf, f_sdf, rtol=1e-12, atol=tol(f_hand))
    assert np.allclose(k_c, f_c, rtol=1e-12, atol=tol(f_hand))


@settings(deadline=None)
@given(d=st.floats(-5.0, 10.0), p=fixture_params())
def test_kernel_factor_matches_numpy_factor(d, p):
    f_sdf, _ = _kernel([0.0, 0.0, 1.0], [d], [[1.0, 0.0, 0.0]], [p], "paper")
    expected = vf.fixture_magnitude_factor(d, p.tau0_mm, p.tauf_mm, p.lam)
    assert math.isclose(f_sdf[0], expected, rel_tol=1e-14, abs_tol=0)


def test_kernel_rejects_unknown_mode():
    z = np.zeros(3)
    with pytest.raises(ValueError, match="mode"):
        vf.vf_force_into(z, np.zeros(1), np.zeros((1, 3)), z[:1], z[:1] + 1, z[:1] + 1, 7, z, z)


def test_kernel_allocates_nothing():
    # Cached code cannot be inspected: compile the same Python source afresh and look for
    # NRT heap allocations in its LLVM IR (the array-adapting wrapper only incref/decrefs).
    fresh = numba.njit(nogil=True)(vf.vf_force_into.py_func)
    tau0, tauf, lam = vf.params_arrays(DENTAL, 2)
    out = np.zeros(3), np.zeros(3)
    fresh(np.ones(3), np.ones(2), np.eye(3)[:2].copy(), tau0, tauf, lam, 0, *out)
    ir = fresh.inspect_llvm(fresh.signatures[0])
    calls = set(re.findall(r"@(NRT_\w+)", ir))
    assert not {c for c in calls if "alloc" in c.lower()}, calls
