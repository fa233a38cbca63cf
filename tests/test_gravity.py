"""Drill + cable load compensation (console/calibration/gravity.py).

The simulated check drives the real simulator (teleport for the sweep, move_jp for the
held-out poses, measured_cf, no hand) and holds the fit to docs/calibration.md (0.02–0.03 N
held-out;
asserted ≤ 0.05 N against the sensor's own noisy readings). Hypothesis: the physics part is
exact on noise-free physics data for any mass, centre of mass and bias; the 1 kHz kernel
equals the vectorised prediction. Refusals: too few poses, too small a sweep, spin,
extrapolation.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.calibration.errors import CalibrationError
from console.calibration.gravity import (
    GravityModel,
    GravityThresholds,
    fit_gravity,
    plan_sweep,
    roll_tilt_from_pose,
)
from console.frames import axis_angle_to_matrix, make_transform
from console.loop import LoopConfig
from console.robots.sim import SimulatedREMS

ROLL, TILT = (-0.6, 0.6), (-0.5, 0.5)  # rad: the sweep box


def _pose(roll, tilt, p=(0.0, 0.0, -400.0)):
    R = axis_angle_to_matrix([1, 0, 0], roll) @ axis_angle_to_matrix([0, 1, 0], tilt)
    return make_transform(R, p)


def _read(sim, samples):
    """Mean of ``samples`` fresh sensor readings (one per simulator tick), ee frame."""
    acc = np.zeros(6)
    for _ in range(samples):
        sim.advance(0.001)
        acc += sim.measured_cf().wrench
    return acc / samples


def _sweep(sim, roll_tilt, samples=20):
    T, W = [], []
    for r, t in roll_tilt:
        sim.teleport(np.array([0.0, 0.0, 0.0, r, t]))
        W.append(_read(sim, samples))
        T.append(sim.measured_cp().T)
    return np.array(T), np.array(W)


@pytest.fixture(scope="module")
def sim_fit():
    sim = SimulatedREMS()
    T, W = _sweep(sim, plan_sweep(ROLL, TILT, 7, 7))
    return sim, fit_gravity(T, W)


def test_fit_against_the_simulator(sim_fit):
    sim, fit = sim_fit
    assert fit.degree in (2, 3) and set(fit.cv_rms_force_n) == {2, 3}
    assert fit.heldout_rms_force_n <= 0.03 and fit.heldout_method == "k-fold (k=5)"
    assert fit.physics_rms_force_n > 5 * fit.rms_force_n  # the cable needs the residual
    # Held-out poses the sweep never visited, reached with move_jp; single raw readings
    # (the sensor's 0.02 N per axis noise ≈ 0.035 N 3-D is in them).
    rng = np.random.default_rng(1)
    sim.state_command("enable")
    model = fit.model
    err, err_truth = [], []
    for r, t in zip(rng.uniform(*ROLL, 25), rng.uniform(*TILT, 25), strict=True):
        sim.move_jp(np.array([0.0, 0.0, 0.0, r, t]), speed=1.0)
        while sim.is_busy:
            sim.advance(0.001)
        sim.advance(0.001)
        cp, cf = sim.measured_cp(), sim.measured_cf()  # frozen (read-only) arrays
        w = model.compensate(cp.T, cf.wrench)
        assert model.last_in_range
        err.append(w[:3])
        truth = sim.ground_truth_load(cp.T) + sim.sensor_bias()
        err_truth.append(model.predict(cp.T)[:3] - truth[:3])
    sim.state_command("disable")
    rms = float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))
    rms_truth = float(np.sqrt(np.mean(np.sum(np.square(err_truth), axis=1))))
    assert rms <= 0.05, rms
    assert rms_truth <= 0.02, rms_truth
    assert model.out_of_range_count == 0


def test_hook_plugs_into_the_loop_and_is_cheap(sim_fit):
    sim, fit = sim_fit
    cfg = LoopConfig(gravity=fit.model.compensate)
    sim.teleport(np.array([0.0, 0.0, 0.0, 0.1, -0.2]))
    sim.advance(0.001)
    T, w = sim.measured_cp().T, sim.measured_cf().wrench
    out = cfg.gravity(T, w)
    assert out.shape == (6,) and np.all(np.isfinite(out))
    assert np.allclose(out, w - fit.model.predict(T))
    n = 5000
    t0 = time.perf_counter()
    for _ in range(n):
        cfg.gravity(T, w)
    per_call_us = (time.perf_counter() - t0) / n * 1e6
    assert per_call_us < 50.0, per_call_us  # ≈1–3 µs measured; loose for a busy machine


def test_refuses_to_extrapolate(sim_fit):
    _, fit = sim_fit
    model = GravityModel.from_dict(fit.model.to_dict())
    inside, outside = _pose(0.2, 0.1), _pose(0.7, 0.0)
    assert model.in_range(inside) and not model.in_range(outside)
    out = model.compensate(outside, np.ones(6))
    assert np.all(np.isnan(out)) and not model.last_in_range
    assert model.out_of_range_count == 1
    assert np.all(np.isfinite(model.compensate(inside, np.ones(6)))) and model.last_in_range
    with pytest.raises(CalibrationError, match="outside the fitted box.*refusing to extrapolate"):
        model.predict(outside)
    with pytest.raises(CalibrationError, match="pose 1 .*outside"):
        model.predict(np.stack([inside, _pose(0.0, -0.6)]))
    spun = inside.copy()
    spun[:3, :3] = spun[:3, :3] @ axis_angle_to_matrix([0, 0, 1], 0.1)
    assert np.all(np.isnan(model.compensate(spun, np.ones(6))))
    with pytest.raises(CalibrationError, match="not Rx"):
        model.predict(spun)


def test_as_dict_names(sim_fit):
    _, fit = sim_fit
    d = fit.as_dict()
    for key in ("mass_kg", "com_ee_mm", "bias_force_n", "bias_moment_nmm", "degree",
                "rms_force_n", "heldout_rms_force_n", "heldout_rms_moment_nmm",
                "heldout_method", "cv_rms_force_n", "roll_range_rad", "tilt_range_rad",
                "n_poses", "model"):
        assert key in d
    assert d["roll_range_rad"] == pytest.approx(list(ROLL))


# --------------------------------------------------------------------------- pure math


def _grid_poses():
    return np.stack([_pose(r, t) for r, t in plan_sweep(ROLL, TILT, 6, 6)])


_GRID = _grid_poses()


@settings(max_examples=25)
@given(m=st.floats(0.05, 2.0), c=st.lists(st.floats(-100, 100), min_size=3, max_size=3),
       b=st.lists(st.floats(-5, 5), min_size=6, max_size=6))
def test_physics_exact_on_physics_data(m, c, b):
    c, b = np.array(c), np.array(b)
    g = -9.80665 * _GRID[:, 2, :3]  # gravity in ee axes
    W = np.concatenate([m * g + b[:3], np.cross(c, m * g) + b[3:]], axis=1)
    fit = fit_gravity(_GRID, W)
    assert fit.mass_kg == pytest.approx(m, rel=1e-9, abs=1e-9)
    assert np.allclose(fit.com_ee_mm, c, atol=1e-6)
    assert np.allclose(fit.bias_force_n, b[:3], atol=1e-9)
    assert np.allclose(fit.bias_moment_nmm, b[3:], atol=1e-6)
    assert fit.rms_force_n < 1e-9 and fit.heldout_rms_force_n < 1e-8


@settings(max_examples=30)
@given(r=st.floats(*ROLL), t=st.floats(*TILT), w=st.lists(st.floats(-20, 20), min_size=6,
                                                           max_size=6))
def test_kernel_equals_prediction(sim_fit, r, t, w):
    model = sim_fit[1].model
    T, w = _pose(r, t), np.array(w)
    assert np.allclose(model.compensate(T, w), w - model.predict(T), atol=1e-12)
    assert roll_tilt_from_pose(T) == pytest.approx([r, t])


def test_refusals():
    W = np.zeros((len(_GRID), 6))
    with pytest.raises(CalibrationError, match="24 poses, need ≥ 25"):
        fit_gravity(_GRID[:24], W[:24])
    small = np.stack([_pose(r, t) for r, t in plan_sweep((-0.05, 0.05), TILT, 6, 6)])
    with pytest.raises(CalibrationError, match="roll range 5.7°"):
        fit_gravity(small, W)
    bad = W.copy()
    bad[7, 2] = np.nan
    with pytest.raises(CalibrationError, match=r"w_ee\[7\] is not finite"):
        fit_gravity(_GRID, bad)
    with pytest.raises(CalibrationError, match=r"w_ee must have shape \(36, 6\)"):
        fit_gravity(_GRID, W[:, :3])
    spun = _GRID.copy()
    spun[3, :3, :3] = spun[3, :3, :3] @ axis_angle_to_matrix([0, 0, 1], 0.2)
    with pytest.raises(CalibrationError, match="pose 3 is not Rx"):
        fit_gravity(spun, W)
    with pytest.raises(CalibrationError, match="degrees"):
        GravityThresholds(degrees=(9,))
    with pytest.raises(CalibrationError, match="missing field"):
        GravityModel.from_dict({"theta": [0] * 10})
