"""Tests of the admittance law: DLS properties, limits, the 5-DOF dropped direction, kernel.

Jacobians are built from a seed as ``U diag(σ) Vᵀ`` with known singular values (so the
conditioning, and hence the tolerances, are controlled), or REMS-like: three prismatic
columns ``[R_p; 0]`` and two revolute ones ``[a × r; a]`` with lever arms of ~100 mm.
"""

from __future__ import annotations

import math
import re

import numba
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from console.control import admittance as ad
from console.control.admittance import AdmittanceGains

SEEDS = st.integers(0, 2**32 - 1)
GAINS = AdmittanceGains()


def orthonormal(rng, n):
    Q, R = np.linalg.qr(rng.standard_normal((n, n)))
    return Q * np.sign(np.diag(R))


def svd_jacobian(seed, n=5, smin=0.2, smax=200.0):
    """(J (6, n), U (6, 6)) with singular values in [smin, smax]; U[:, n:] spans range(J)⟂."""
    rng = np.random.default_rng(seed)
    U, V = orthonormal(rng, 6), orthonormal(rng, n)
    sigma = np.exp(rng.uniform(np.log(smin), np.log(smax), n))
    return U[:, :n] @ np.diag(sigma) @ V.T, U


def rems_like_jacobian(seed):
    """A (6, 5) Jacobian shaped like the REMS: delta stage + roll + tilt, tool ~100 mm away."""
    rng = np.random.default_rng(seed)
    J = np.zeros((6, 5))
    J[:3, :3] = orthonormal(rng, 3) @ np.diag(rng.uniform(0.5, 2.0, 3))  # carriages → v
    a_roll = np.array([0.0, 0.0, 1.0])
    roll = rng.uniform(-1.57, 1.57)  # the tilt axis turns with roll, ⟂ the roll axis
    a_tilt = np.array([math.cos(roll), math.sin(roll), 0.0])
    for col, axis in ((3, a_roll), (4, a_tilt)):
        r = rng.uniform(60.0, 160.0) * rng.standard_normal(3) / math.sqrt(3)  # joint → tool
        J[:3, col] = np.cross(axis, r)
        J[3:, col] = axis
    return J


@st.composite
def wrenches(draw, max_f=50.0, max_m=2000.0):
    f = [draw(st.floats(-max_f, max_f)) for _ in range(3)]
    m = [draw(st.floats(-max_m, max_m)) for _ in range(3)]
    return np.array(f + m)


@st.composite
def gains(draw):
    return AdmittanceGains(
        translation_gain=draw(st.floats(0.1, 5.0)),
        rotation_gain=draw(st.floats(1e-5, 5e-3)),
        damping=draw(st.floats(1e-3, 0.1)),
    )


def dls_tol(J, x):
    """Tolerance for a DLS solve: rounding × condition × size."""
    return 1e-10 * np.linalg.cond(J) * (1.0 + float(np.max(np.abs(x))))


# --------------------------------------------------------------------------- gains


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"translation_gain": -1.0}, "translation_gain"),
        ({"rotation_gain": math.nan}, "rotation_gain"),
        ({"damping": 0.0}, "damping"),
        ({"max_linear_speed": 0.0}, "max_linear_speed"),
        ({"max_angular_speed": math.inf}, "max_angular_speed"),
        ({"translation_gain": True}, "translation_gain"),
        ({"rotation_gain": "1"}, "rotation_gain"),
    ],
)
def test_gains_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        AdmittanceGains(**kwargs)


@pytest.mark.parametrize("kwargs, words", [
    ({"translation_gain": 100.0}, "translation_gain 100.0 is beyond its bound [0, 5]"),
    ({"translation_gain": 1e9}, "translation_gain"),
    ({"rotation_gain": 1e9}, "rotation_gain 1000000000.0 is beyond its bound [0, 0.005]"),
    ({"damping": 1e-300}, "damping 1e-300 is beyond its bound [0.001, 1]"),
    ({"max_linear_speed": 100.0}, "max_linear_speed 100.0 is beyond its bound [0.5, 20]"),
    ({"max_angular_speed": 5.0}, "max_angular_speed"),
])
def test_gains_beyond_their_hard_bounds_are_refused_naming_the_bound(kwargs, words):
    """The values the API used to accept (docs/safety.md): refused, the bound named."""
    with pytest.raises(ValueError) as err:
        AdmittanceGains(**kwargs)
    assert words in str(err.value)
    lo, hi = AdmittanceGains.BOUNDS[next(iter(kwargs))]
    AdmittanceGains(**{next(iter(kwargs)): hi})  # the bounds themselves are accepted
    with pytest.raises(ValueError, match="damping"):
        ad.admittance_qdot(np.eye(6)[:, :5], np.zeros(6), GAINS, damping=0.0)


def test_gains_defaults_and_diagonal():
    g = AdmittanceGains()
    assert (g.translation_gain, g.rotation_gain, g.damping) == (1.0, 5e-4, 0.01)
    assert np.array_equal(g.diagonal(), [1.0, 1.0, 1.0, 5e-4, 5e-4, 5e-4])
    # The documented equivalent grip: a push and a twist at ~45 mm feel the same.
    assert math.isclose(math.sqrt(g.translation_gain / g.rotation_gain), 44.72, rel_tol=1e-3)
    with pytest.raises(AttributeError):
        g.damping = 1.0  # frozen
    assert AdmittanceGains(translation_gain=0, rotation_gain=0).translation_gain == 0.0


# --------------------------------------------------------------------------- DLS properties


@given(seed=SEEDS, g=gains())
def test_zero_wrench_gives_zero_motion(seed, g):
    J, _ = svd_jacobian(seed)
    assert np.array_equal(ad.admittance_qdot(J, np.zeros(6), g), np.zeros(5))
    step = ad.admittance_step(J, np.zeros(6), g, np.zeros(5), -np.ones(5), np.ones(5),
                              np.ones(5), 1e-3)
    assert np.array_equal(step.q, np.zeros(5)) and np.array_equal(step.qdot, np.zeros(5))


@given(seed=SEEDS, g=gains(), w1=wrenches(), w2=wrenches(), a=st.floats(-3, 3),
       b=st.floats(-3, 3))
def test_linear_in_the_wrench(seed, g, w1, w2, a, b):
    J, _ = svd_jacobian(seed)
    q1, q2 = ad.admittance_qdot(J, w1, g), ad.admittance_qdot(J, w2, g)
    q12 = ad.admittance_qdot(J, a * w1 + b * w2, g)
    tol = dls_tol(J, np.abs(a * q1) + np.abs(b * q2))
    assert np.allclose(q12, a * q1 + b * q2, rtol=0, atol=tol)


@given(seed=SEEDS, w=wrenches())
def test_exact_tracking_with_a_square_invertible_jacobian(seed, w):
    J, _ = svd_jacobian(seed, n=6, smin=0.5, smax=50.0)
    g, mu = GAINS, 1e-7  # (the solver's μ → 0 limit: below the live bound)
    target = g.diagonal() * w
    qdot = ad.admittance_qdot(J, w, g, damping=mu)
    assert np.allclose(J @ qdot, target, rtol=0, atol=1e-9 * (1 + np.max(np.abs(target))))


@given(seed=SEEDS, w=wrenches(), coeffs=st.lists(st.floats(-10, 10), min_size=5, max_size=5))
def test_exact_tracking_of_a_producible_twist_with_five_joints(seed, w, coeffs):
    J, U = svd_jacobian(seed, smin=0.5, smax=50.0)
    g, mu = GAINS, 1e-7  # (the solver's μ → 0 limit: below the live bound)
    target = U[:, :5] @ np.array(coeffs)  # a twist inside range(J)
    wrench = target / g.diagonal()
    assert np.allclose(J @ ad.admittance_qdot(J, wrench, g, damping=mu), target, rtol=0,
                       atol=1e-9 * (1 + np.max(np.abs(target))))


@given(seed=SEEDS, g=gains(), w=wrenches(), weighted=st.booleans(), data=st.data())
def test_normal_equations_hold_for_any_damping(seed, g, w, weighted, data):
    # The DLS solution satisfies Jᵀ W r = μ² q̇ exactly, r = G w − J q̇.
    J, _ = svd_jacobian(seed)
    W = np.ones(6)
    if weighted:
        W = np.array(data.draw(st.lists(st.floats(0.01, 100), min_size=6, max_size=6)))
    qdot = ad.admittance_qdot(J, w, g, weights=W)
    r = g.diagonal() * w - J @ qdot
    lhs, rhs = J.T @ (W * r), g.damping**2 * qdot
    # lhs − rhs = b − A q̇: a backward-stable solve leaves ≲ eps·|A||q̇| of it.
    A = J.T @ (W[:, None] * J) + g.damping**2 * np.eye(5)
    atol = 1e-13 * float(np.max(np.abs(A) @ np.abs(qdot))) + 1e-300
    assert np.allclose(lhs, rhs, rtol=0, atol=atol)


@given(seed=SEEDS, w=wrenches())
def test_residual_orthogonal_to_range_as_damping_vanishes(seed, w):
    J, U = svd_jacobian(seed, smin=0.5, smax=50.0)
    g, mu = GAINS, 1e-8  # (the solver's μ → 0 limit: below the live bound)
    r = g.diagonal() * w - J @ ad.admittance_qdot(J, w, g, damping=mu)
    basis = U[:, :5]  # orthonormal basis of range(J)
    assert np.max(np.abs(basis.T @ r)) <= 1e-9 * (1 + np.max(np.abs(g.diagonal() * w)))


@given(seed=SEEDS, w=wrenches())
def test_five_dof_drops_exactly_the_null_task_direction(seed, w):
    J, U = svd_jacobian(seed, smin=0.5, smax=50.0)
    n = U[:, 5]  # the one twist direction J cannot produce
    g, mu = GAINS, 1e-8  # (the solver's μ → 0 limit: below the live bound)
    target = g.diagonal() * w
    produced = J @ ad.admittance_qdot(J, w, g, damping=mu)
    expected = target - (n @ target) * n  # the projection onto range(J)
    assert np.allclose(produced, expected, rtol=0, atol=1e-9 * (1 + np.max(np.abs(target))))


def test_moment_about_tool_axis_moves_nothing():
    # A synthetic 5-DOF robot: x, y, z translation, rotation about x and y; the tool axis is
    # z and ω_z is the twist direction it cannot produce.
    J = np.zeros((6, 5))
    J[:3, :3] = np.eye(3)
    J[3, 3] = J[4, 4] = 1.0
    g, mu = GAINS, 1e-9  # (the solver's μ → 0 limit: below the live bound)
    assert np.allclose(ad.admittance_qdot(J, [0, 0, 0, 0, 0, 300.0], g, damping=mu), 0.0, atol=0)
    w = np.array([2.0, -1.0, 3.0, 100.0, -50.0, 300.0])
    qdot = ad.admittance_qdot(J, w, g, damping=mu)
    expected = g.diagonal() * w
    expected[5] = 0.0  # dropped; everything else tracked
    assert np.allclose(J @ qdot, expected, rtol=1e-12, atol=1e-15)


def test_damping_bounds_the_response_near_a_singularity():
    # Tilt nearly aligned with roll: it produces ω_y only with gain 1e-6.
    J = np.zeros((6, 5))
    J[:3, :3] = np.eye(3)
    J[3, 3] = J[3, 4] = 1.0
    J[4, 4] = 1e-6
    w = np.array([0, 0, 0, 0, 1000.0, 0])
    target = GAINS.diagonal() * w
    undamped = np.linalg.lstsq(J, target, rcond=None)[0]
    qdot = ad.admittance_qdot(J, w, GAINS)
    assert np.linalg.norm(undamped) > 1e5  # what μ = 0 would command
    # every singular direction gets σ/(σ² + μ²) ≤ 1/(2μ)
    assert np.linalg.norm(qdot) <= np.linalg.norm(target) / (2 * GAINS.damping)


@settings(deadline=None)  # may be the first to load (or compile) the kernel
@given(seed=SEEDS, w=wrenches())
def test_weights_equal_prescaled_unweighted_problem(seed, w):
    # What the kernel's docstring tells the caller to do for task weights.
    J, _ = svd_jacobian(seed)
    W = np.array([1.0, 1.0, 1.0, 2500.0, 2500.0, 2500.0])
    weighted = ad.admittance_qdot(J, w, GAINS, weights=W)
    sw = np.sqrt(W)
    G = sw * GAINS.diagonal()
    out_q, out_qdot = np.zeros(5), np.zeros(5)
    inf = np.full(5, np.inf)
    ad.admittance_step_into(np.ascontiguousarray(J * sw[:, None]), w, G, GAINS.damping, inf,
                            np.zeros(5), -inf, inf, 1e-3, out_q, out_qdot)
    assert np.allclose(out_qdot, weighted, rtol=0, atol=dls_tol(J * sw[:, None], weighted))


def redundant_x_jacobian():
    """Joints: v_x, v_y, v_z, v_x + ω_x, ω_x: joints 3 − 4 together also produce v_x."""
    J = np.zeros((6, 5))
    J[:3, :3] = np.eye(3)
    J[0, 3] = J[3, 3] = J[3, 4] = 1.0
    return J


def test_locked_joint_does_not_move_and_others_resolve():
    J = redundant_x_jacobian()
    g, mu = GAINS, 1e-9  # (the solver's μ → 0 limit: below the live bound)
    free = ad.admittance_qdot(J, [1.0, 0, 0, 0, 0, 0], g, damping=mu)
    locked = ad.admittance_qdot(J, [1.0, 0, 0, 0, 0, 0], g, damping=mu,
                                locked=np.array([True, False, False, False, False]))
    assert free[0] > 0 and locked[0] == 0.0
    assert np.allclose(J @ free, [1.0, 0, 0, 0, 0, 0], atol=1e-9)
    assert np.allclose(J @ locked, [1.0, 0, 0, 0, 0, 0], atol=1e-9)  # by joints 3 and 4
    assert np.allclose(locked, [0, 0, 0, 1.0, -1.0], atol=1e-9)


# --------------------------------------------------------------------------- limits


@given(qdot=st.lists(st.floats(-1e3, 1e3), min_size=5, max_size=5),
       qmax=st.lists(st.floats(0.01, 100.0), min_size=5, max_size=5))
def test_velocity_limit_respected_and_direction_kept(qdot, qmax):
    qdot, qmax = np.array(qdot), np.array(qmax)
    out = ad.limit_joint_velocity(qdot, qmax)
    assert np.all(np.abs(out) <= qmax)
    if np.all(np.abs(qdot) <= qmax):
        assert np.array_equal(out, qdot)
    else:
        s = np.max(np.abs(qdot) / qmax)
        assert np.allclose(out, qdot / s, rtol=1e-14, atol=0)  # one factor for all joints
        assert np.isclose(np.max(np.abs(out) / qmax), 1.0, rtol=1e-14)


def test_velocity_limit_accepts_inf():
    assert np.array_equal(ad.limit_joint_velocity([1.0, -2.0], [np.inf, 1.0]), [0.5, -1.0])


def test_position_limited_joints_flags_only_outward_crossings():
    q = np.array([0.0, 0.99, -0.99, 2.0, 2.0])
    qdot = np.array([1.0, 20.0, -20.0, -1.0, 1.0])
    lim = ad.position_limited_joints(q, qdot, -np.ones(5), np.ones(5), 1e-3)
    # joint 3 is outside but moving back in: allowed; joint 4 is outside moving out: locked
    assert lim.tolist() == [False, True, True, False, True]


@st.composite
def limited_steps(draw):
    seed = draw(SEEDS)
    J = rems_like_jacobian(seed) if draw(st.booleans()) else svd_jacobian(seed)[0]
    rng = np.random.default_rng(seed)
    q_min = -rng.uniform(0.0, 10.0, 5)
    q_max = rng.uniform(0.0, 10.0, 5)
    # positions inside the range, often right at a limit
    frac = np.array([draw(st.sampled_from([0.0, 1.0, 0.5, 0.999, 0.001])) for _ in range(5)])
    q = np.clip(q_min + frac * (q_max - q_min), q_min, q_max)  # frac = 1 may round past
    qdot_max = rng.uniform(0.1, 50.0, 5)
    dt = draw(st.sampled_from([1e-3, 5e-3, 0.1, 1.0]))
    return J, draw(wrenches()), draw(gains()), q, q_min, q_max, qdot_max, dt


@given(case=limited_steps())
def test_step_respects_velocity_and_position_limits(case):
    J, w, g, q, q_min, q_max, qdot_max, dt = case
    step = ad.admittance_step(J, w, g, q, q_min, q_max, qdot_max, dt)
    assert np.all(np.abs(step.qdot) <= qdot_max)
    assert np.all(step.q >= q_min) and np.all(step.q <= q_max)  # never crossed
    assert np.array_equal(step.q, ad.integrate(q, step.qdot, dt))
    assert np.all(step.qdot[step.locked] == 0.0)


@given(seed=SEEDS, w=wrenches(max_f=5.0, max_m=100.0))
def test_step_equals_unlimited_solution_below_limits(seed, w):
    J, _ = svd_jacobian(seed, smin=0.5, smax=50.0)
    inf = np.full(5, np.inf)
    step = ad.admittance_step(J, w, GAINS, np.zeros(5), -inf, inf, inf, 1e-3)
    assert np.array_equal(step.qdot, ad.admittance_qdot(J, w, GAINS))
    assert not np.any(step.locked)


def test_position_limit_locks_and_resolves():
    # Joint 0 at its upper limit pushed up; joints 3 and 4 also move along x: they take over.
    J = redundant_x_jacobian()
    g, mu = GAINS, 1e-9  # (the solver's μ → 0 limit: below the live bound)
    q = np.array([1.0, 0, 0, 0, 0])
    step = ad.admittance_step(J, [1.0, 0, 0, 0, 0, 0], g, q, -np.ones(5), np.ones(5),
                              np.full(5, 100.0), 1e-3, damping=mu)
    assert step.locked.tolist() == [True, False, False, False, False]
    assert step.qdot[0] == 0.0 and step.qdot[3] > 0.0
    assert np.allclose(J @ step.qdot, [1.0, 0, 0, 0, 0, 0], atol=1e-9)  # slides on the limit


def test_integrate_and_validation():
    assert np.array_equal(ad.integrate([1.0, 2.0], [10.0, -10.0], 0.1), [2.0, 1.0])
    with pytest.raises(ValueError, match="dt"):
        ad.integrate([1.0], [1.0], 0.0)
    with pytest.raises(ValueError, match="J"):
        ad.admittance_qdot(np.zeros((5, 5)), np.zeros(6), GAINS)
    with pytest.raises(ValueError, match="wrench"):
        ad.admittance_qdot(np.eye(6)[:, :5], [np.nan] * 6, GAINS)
    with pytest.raises(ValueError, match="gains"):
        ad.admittance_qdot(np.eye(6)[:, :5], np.zeros(6), 1.0)
    with pytest.raises(ValueError, match="q_min"):
        ad.position_limited_joints([0.0], [0.0], [1.0], [0.0], 1e-3)
    with pytest.raises(ValueError, match="qdot_max"):
        ad.limit_joint_velocity([1.0], [0.0])
    with pytest.raises(ValueError, match="weights"):
        ad.admittance_qdot(np.eye(6)[:, :5], np.zeros(6), GAINS, weights=np.zeros(6))
    with pytest.raises(ValueError, match="locked"):
        ad.admittance_qdot(np.eye(6)[:, :5], np.zeros(6), GAINS, locked=[0, 1, 0, 0, 0])


# --------------------------------------------------------------------------- Cartesian


@given(w=wrenches(max_f=500.0, max_m=1e5), g=gains())
def test_cartesian_velocity_is_gw_clamped_along_the_same_screw(w, g):
    twist = ad.cartesian_velocity(w, g)
    gw = g.diagonal() * w
    v, om = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
    assert v <= g.max_linear_speed * (1 + 1e-12) and om <= g.max_angular_speed * (1 + 1e-12)
    if np.linalg.norm(gw[:3]) <= g.max_linear_speed and np.linalg.norm(gw[3:]) \
            <= g.max_angular_speed:
        assert np.array_equal(twist, gw)
    else:
        s = min(g.max_linear_speed / max(np.linalg.norm(gw[:3]), 1e-300),
                g.max_angular_speed / max(np.linalg.norm(gw[3:]), 1e-300))
        assert np.allclose(twist, s * gw, rtol=1e-12, atol=0)


def test_cartesian_velocity_known_answer():
    g = AdmittanceGains()
    assert np.array_equal(ad.cartesian_velocity([5.0, 0, 0, 0, 0, 250.0], g),
                          [5.0, 0, 0, 0, 0, 0.125])
    assert np.allclose(ad.cartesian_velocity([30.0, 0, 0, 0, 0, 0], g), [10.0, 0, 0, 0, 0, 0])
    assert np.array_equal(ad.cartesian_velocity(np.zeros(6), g), np.zeros(6))


# --------------------------------------------------------------------------- kernel


def _kernel(J, w, g, q, q_min, q_max, qdot_max, dt):
    out_q, out_qdot = np.full(5, np.nan), np.full(5, np.nan)
    f64 = np.float64
    ad.admittance_step_into(
        np.ascontiguousarray(J, dtype=f64), np.asarray(w, dtype=f64), g.diagonal(),
        g.damping, np.asarray(qdot_max, dtype=f64), np.asarray(q, dtype=f64),
        np.asarray(q_min, dtype=f64), np.asarray(q_max, dtype=f64), dt, out_q, out_qdot,
    )
    return out_q, out_qdot


def _near_a_decision(J, w, g, q, q_min, q_max, qdot_max, dt, step):
    """True if rounding could flip a lock decision: a step ending just off a limit (a step
    ending exactly on it moved by less than rounding, and both sides agree there)."""
    for locked in (np.zeros(5, bool), step.locked):
        qdot = ad.limit_joint_velocity(ad.admittance_qdot(J, w, g, locked=locked), qdot_max)
        q_next = q + qdot * dt
        gap = np.minimum(np.abs(q_next - q_max), np.abs(q_next - q_min))
        if np.any((gap > 0) & (gap <= 1e-9 * (1 + np.abs(q_next)))):
            return True
    return False


@settings(deadline=None, max_examples=300)  # the first example loads (or compiles) the kernel
@given(case=limited_steps())
def test_kernel_matches_numpy(case):
    J, w, g, q, q_min, q_max, qdot_max, dt = case
    step = ad.admittance_step(J, w, g, q, q_min, q_max, qdot_max, dt)
    assume(not _near_a_decision(J, w, g, q, q_min, q_max, qdot_max, dt, step))
    k_q, k_qdot = _kernel(J, w, g, q, q_min, q_max, qdot_max, dt)
    tol = dls_tol(J, step.qdot)
    assert np.allclose(k_qdot, step.qdot, rtol=0, atol=tol)
    assert np.allclose(k_q, step.q, rtol=0, atol=tol * dt + 1e-12 * (1 + np.max(np.abs(q))))
    assert np.all(k_qdot[step.locked] == 0.0)
    assert np.all(np.abs(k_qdot) <= qdot_max)
    assert np.all(k_q >= q_min) and np.all(k_q <= q_max)


@settings(deadline=None)
@given(seed=SEEDS, w=wrenches(), g=gains())
def test_kernel_matches_unlimited_solution(seed, w, g):
    J, _ = svd_jacobian(seed)
    inf = np.full(5, np.inf)
    _, k_qdot = _kernel(J, w, g, np.zeros(5), -inf, inf, inf, 1e-3)
    expected = ad.admittance_qdot(J, w, g)
    assert np.allclose(k_qdot, expected, rtol=0, atol=dls_tol(J, expected))


def test_kernel_holds_on_nan_and_checks_shapes():
    J = rems_like_jacobian(1)
    q = np.arange(5.0)
    out_q, out_qdot = _kernel(J, [np.nan, 0, 0, 0, 0, 0], GAINS, q, q - 10, q + 10,
                              np.ones(5), 1e-3)
    assert np.array_equal(out_qdot, np.zeros(5)) and np.array_equal(out_q, q)
    z5, z6 = np.zeros(5), np.zeros(6)
    with pytest.raises(ValueError, match="J"):
        ad.admittance_step_into(np.zeros((6, 4)), z6, z6, 0.01, z5, z5, z5, z5, 1e-3, z5, z5)
    with pytest.raises(ValueError, match="wrench"):
        ad.admittance_step_into(np.zeros((6, 5)), z5, z6, 0.01, z5, z5, z5, z5, 1e-3,
                                z5.copy(), z5.copy())


@pytest.mark.parametrize(
    "func, args",
    [
        ("admittance_step_into", (rems_like_jacobian(0), np.ones(6), GAINS.diagonal(), 0.01,
                                  np.ones(5), np.zeros(5), -np.ones(5), np.ones(5), 1e-3,
                                  np.zeros(5), np.zeros(5))),
        ("_dls5_into", (rems_like_jacobian(0), np.ones(6), GAINS.diagonal(), 0.01, 3,
                        np.zeros(5))),
        ("_a", (rems_like_jacobian(0), 3, 1e-4, 1, 2)),
    ],
)
def test_kernel_allocates_nothing(func, args):
    # Cached code cannot be inspected: compile each function's Python source afresh and look
    # for NRT heap allocations in its LLVM IR (the array-adapting wrapper only incref/decrefs).
    fresh = numba.njit(nogil=True)(getattr(ad, func).py_func)
    fresh(*args)
    ir = fresh.inspect_llvm(fresh.signatures[0])
    calls = set(re.findall(r"@(NRT_\w+)", ir))
    assert not {c for c in calls if "alloc" in c.lower()}, calls
