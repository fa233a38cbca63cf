"""Pivot calibration: exact recovery, noise against the analytic covariance, the real
scikit-surgery set (published numbers), refusals."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.calibration.errors import CalibrationError
from console.calibration.pivot import (
    aos_system,
    calibrate_pivot,
    orientation_spread_deg,
    pivot_aos,
    pivot_ransac,
    pivot_sphere,
)
from console.frames import axis_angle_to_matrix

PIVOT_DIR = "calib/scikit-surgery_pivot/PivotCalibration"


def cone_rotations(rng, n, cone_deg, spin=False):
    """n rotations tilting the z axis by U(0, cone) about a random horizontal axis."""
    out = np.empty((n, 3, 3))
    for i in range(n):
        az = rng.uniform(0.0, 2.0 * np.pi)
        R = axis_angle_to_matrix([np.cos(az), np.sin(az), 0.0],
                                 rng.uniform(0.0, np.radians(cone_deg)))
        if spin:
            R = R @ axis_angle_to_matrix([0.0, 0.0, 1.0], rng.uniform(-np.pi, np.pi))
        out[i] = R
    return out


def make_poses(R, tip, pivot, noise_mm=0.0, rng=None):
    """T_tracker_marker (N, 4, 4) with R_i tip + p_i = pivot, p_i + N(0, noise²) per axis."""
    n = len(R)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.asarray(pivot) - R @ np.asarray(tip)
    if noise_mm:
        T[:, :3, 3] += rng.normal(0.0, noise_mm, (n, 3))
    return T


@pytest.fixture(scope="module")
def real_poses(shared_data):
    files = sorted((shared_data / PIVOT_DIR).glob("*.txt"))
    assert len(files) == 1151
    return np.stack([np.loadtxt(f) for f in files])


# --------------------------------------------------------------------------- exact recovery


vec = st.lists(st.floats(-300.0, 300.0), min_size=3, max_size=3)


@settings(max_examples=40)
@given(tip=vec, pivot=vec, seed=st.integers(0, 2**32 - 1), n=st.integers(6, 60))
def test_aos_and_sphere_recover_tip_and_pivot_exactly_without_noise(tip, pivot, seed, n):
    rng = np.random.default_rng(seed)
    R = cone_rotations(rng, n, 40.0, spin=True)
    R[0] = np.eye(3)
    R[1] = axis_angle_to_matrix([1.0, 0.0, 0.0], np.radians(30.0))
    T = make_poses(R, tip, pivot)
    t, P = pivot_aos(T)
    scale = 1.0 + np.abs(tip).max() + np.abs(pivot).max()
    np.testing.assert_allclose(t, tip, atol=1e-9 * scale)
    np.testing.assert_allclose(P, pivot, atol=1e-9 * scale)
    res = calibrate_pivot(T, "aos", n_bootstrap=0)
    assert res.rms_3d_mm < 1e-8 * scale and res.outliers == ()
    if np.linalg.norm(tip) > 20.0:            # a sphere needs a radius to be found
        ts, Ps, radius = pivot_sphere(T)
        np.testing.assert_allclose(Ps, pivot, atol=1e-6 * scale)
        np.testing.assert_allclose(ts, tip, atol=1e-6 * scale)
        assert radius == pytest.approx(np.linalg.norm(tip), rel=1e-9, abs=1e-6)


def test_ransac_finds_the_outliers_and_recovers_exactly():
    rng = np.random.default_rng(3)
    tip, pivot = np.array([3.0, -5.0, 160.0]), np.array([100.0, 20.0, -900.0])
    T = make_poses(cone_rotations(rng, 120, 35.0), tip, pivot)
    bad = rng.choice(120, 30, replace=False)
    T[bad, :3, 3] += rng.uniform(8.0, 30.0, (30, 3)) * rng.choice([-1, 1], (30, 3))
    res = calibrate_pivot(T, "ransac", ransac_threshold_mm=2.0, seed=1)
    np.testing.assert_allclose(res.tip_mm, tip, atol=1e-8)
    np.testing.assert_allclose(res.pivot_mm, pivot, atol=1e-8)
    assert set(res.outliers) == set(bad.tolist())
    assert len(res.inliers) == 90 and res.rms_3d_mm < 1e-8
    # The plain AOS is pulled off by the same outliers and flags (some of) them.
    aos = calibrate_pivot(T, "aos", n_bootstrap=0)
    assert np.linalg.norm(aos.tip_mm - tip) > 0.5
    assert set(aos.outliers) <= set(bad.tolist())


def test_ransac_is_reproducible_for_a_seed():
    rng = np.random.default_rng(4)
    T = make_poses(cone_rotations(rng, 80, 30.0), [0, 0, 120], [5, 5, 5], 0.3, rng)
    a = calibrate_pivot(T, "ransac", seed=7)
    b = calibrate_pivot(T, "ransac", seed=7)
    assert a.as_dict() == b.as_dict()


# ------------------------------------------------------------- noise (docs/calibration.md)


def test_simulated_tip_error_matches_the_analytic_covariance():
    """0.02 mm tracker noise, 200 poses, 30° cone (docs/calibration.md: tip error ≈ 0.013 mm).

    Noise model: isotropic 0.02 mm per axis on the marker position, exact rotations, tilt
    uniform in [0, 30°]. AOS is then linear least squares, so the expected RMS tip error is
    exactly σ·sqrt(trace[(AᵀA)⁻¹]_tt) (≈ 0.0103 mm for this draw of orientations: the same
    order as the design's 0.013 (docs/calibration.md), whose noise model is not written
    down). The test derives its
    tolerances from that number: the Monte Carlo RMS over 60 repeats within 20 % of it, every
    single calibration within 3.2× it (the chi(3) 99.99 % point is ≈ 3.0× the RMS), and the
    result's own uncertainty numbers consistent with it.
    """
    sigma, n = 0.02, 200
    rng = np.random.default_rng(2024)
    tip, pivot = np.array([1.5, -2.0, 180.0]), np.array([-50.0, 30.0, -1500.0])
    R = cone_rotations(rng, n, 30.0)
    R[0] = np.eye(3)                           # the spread is measured from the first pose
    A, _ = aos_system(make_poses(R, tip, pivot))
    expected_rms = sigma * np.sqrt(np.trace(np.linalg.inv(A.T @ A)[:3, :3]))
    assert 0.005 < expected_rms < 0.013 * 1.25
    errors = []
    for _ in range(60):
        T = make_poses(R, tip, pivot, sigma, rng)
        t, _ = pivot_aos(T)
        errors.append(np.linalg.norm(t - tip))
    errors = np.array(errors)
    assert np.sqrt(np.mean(errors ** 2)) == pytest.approx(expected_rms, rel=0.2)
    assert errors.max() < 3.2 * expected_rms
    res = calibrate_pivot(make_poses(R, tip, pivot, sigma, rng), "aos", seed=5)
    assert np.linalg.norm(res.tip_mm - tip) < 3.2 * expected_rms
    assert res.tip_se_mm == pytest.approx(expected_rms, rel=0.1)
    # 95 % of a 3-D Gaussian with per-axis σ_t = rms/√3 lies within 2.80 σ_t.
    assert res.tip_ci95_mm == pytest.approx(2.80 * expected_rms / np.sqrt(3), rel=0.3)
    assert res.rms_component_mm == pytest.approx(sigma, rel=0.1)
    assert res.rms_3d_mm == pytest.approx(np.sqrt(3) * res.rms_component_mm)
    assert 25.0 < res.orientation_spread_deg <= 30.0


def test_sphere_bootstrap_radius_matches_monte_carlo():
    """The sphere fit is worse conditioned than AOS on a cap (radius and centre trade off
    along the cone axis); its bootstrap radius must show that, as Monte Carlo does."""
    rng = np.random.default_rng(11)
    R = cone_rotations(rng, 150, 35.0, spin=True)
    tip = np.array([0.0, 0.0, 150.0])
    errors = [np.linalg.norm(pivot_sphere(make_poses(R, tip, [0, 0, 0], 0.05, rng))[0] - tip)
              for _ in range(80)]
    res = calibrate_pivot(make_poses(R, tip, [0, 0, 0], 0.05, rng), "sphere", seed=2)
    assert res.tip_ci95_mm == pytest.approx(np.percentile(errors, 95), rel=0.3)
    aos = calibrate_pivot(make_poses(R, tip, [0, 0, 0], 0.05, rng), "aos", seed=2)
    assert aos.tip_ci95_mm < res.tip_ci95_mm


# --------------------------------------------------------------------------- real data


def test_real_set_aos_reproduces_the_published_numbers(real_poses):
    res = calibrate_pivot(real_poses, "aos")
    np.testing.assert_allclose(res.tip_mm, [-14.476, 395.143, -7.558], atol=5e-4)
    np.testing.assert_allclose(res.pivot_mm, [-805.285, -85.448, -2112.066], atol=5e-4)
    assert res.rms_component_mm == pytest.approx(1.838, abs=5e-4)   # scikit-surgery "residual"
    assert res.rms_3d_mm == pytest.approx(3.184, abs=5e-4)
    assert res.mean_3d_mm == pytest.approx(2.531, abs=5e-4)
    pct = res.residual_percentiles_mm()
    assert [round(pct[k], 2) for k in ("p50", "p90", "p99", "max")] == [2.14, 4.04, 11.49,
                                                                         12.31]
    assert res.orientation_spread_deg == pytest.approx(31.3, abs=0.05)
    assert res.rank == 6 and res.condition < 20.0
    assert res.outliers and max(res.residuals_3d_mm) == pytest.approx(12.309, abs=1e-3)
    assert 0.2 < res.tip_ci95_mm < 1.5
    doc = json.loads(json.dumps(res.as_dict()))
    for key in ("tip_mm", "pivot_mm", "rms_3d_mm", "mean_3d_mm", "rms_component_mm",
                "outliers", "residuals_3d_mm", "rank", "condition", "orientation_spread_deg",
                "tip_ci95_mm"):
        assert key in doc
    assert len(doc["residuals_3d_mm"]) == 1151


def test_real_set_aos_does_not_depend_on_pose_order(real_poses):
    perm = np.random.default_rng(0).permutation(len(real_poses))
    t, P = pivot_aos(real_poses[perm])
    np.testing.assert_allclose(t, [-14.476, 395.143, -7.558], atol=5e-4)
    np.testing.assert_allclose(P, [-805.285, -85.448, -2112.066], atol=5e-4)


def test_real_set_sphere_fit_reproduces_the_published_numbers(real_poses):
    res = calibrate_pivot(real_poses, "sphere", n_bootstrap=0)
    np.testing.assert_allclose(res.tip_mm, [-16.653, 382.309, -7.279], atol=5e-4)
    assert res.rms_component_mm == pytest.approx(2.489, abs=5e-4)


def test_real_set_ransac_replaying_scikit_surgery_samples(real_poses):
    """scikit-surgery's RANSAC(10, 4 mm, 0.25) after random.seed(0): 914 inliers, 1.114,
    tip (-16.344, 393.145, -7.194). Its samples come from Python's `random`; replaying the
    same index triples through our RANSAC gives the same answer digit for digit."""
    random.seed(0)
    samples = [random.sample(range(len(real_poses)), 3) for _ in range(10)]
    res = calibrate_pivot(real_poses, "ransac", ransac_iterations=10, ransac_threshold_mm=4.0,
                          ransac_min_inlier_fraction=0.25, ransac_samples=samples,
                          n_bootstrap=0)
    assert len(res.inliers) == 914
    assert res.rms_component_mm == pytest.approx(1.114, abs=5e-4)
    np.testing.assert_allclose(res.tip_mm, [-16.344, 393.145, -7.194], atol=5e-4)


def test_real_set_ransac_with_our_seeded_stream(real_poses):
    """With numpy's seeded stream (not Python's) the samples differ, so the numbers do: the
    winner is still a consensus of most poses, and its fit is tighter than plain AOS."""
    res = calibrate_pivot(real_poses, "ransac", seed=0, n_bootstrap=0)
    aos = calibrate_pivot(real_poses, "aos", n_bootstrap=0)
    assert len(res.inliers) > 0.75 * len(real_poses)
    assert res.rms_component_mm < aos.rms_component_mm
    assert np.linalg.norm(res.tip_mm - aos.tip_mm) < 5.0
    assert max(res.residuals_3d_mm[list(res.inliers)]) < 6.0


def test_real_single_pose_is_rank_deficient(shared_data):
    T = np.loadtxt(shared_data / PIVOT_DIR / "1378476417807806000.txt")[None]
    with pytest.raises(CalibrationError, match="rank-deficient"):
        calibrate_pivot(T)


# --------------------------------------------------------------------------- refusals


def test_rotation_about_one_axis_is_rank_deficient():
    R = np.array([axis_angle_to_matrix([0.0, 1.0, 1.0], a)
                  for a in np.radians(np.linspace(-40, 40, 30))])
    T = make_poses(R, [0, 0, 100], [1, 2, 3])
    with pytest.raises(CalibrationError, match="rank-deficient"):
        calibrate_pivot(T)


def test_small_orientation_spread_is_refused_and_configurable():
    rng = np.random.default_rng(5)
    R = cone_rotations(rng, 40, 10.0)
    R[0] = np.eye(3)
    T = make_poses(R, [0, 0, 100], [1, 2, 3], 0.01, rng)
    assert orientation_spread_deg(T) < 15.0
    with pytest.raises(CalibrationError, match="orientation spread"):
        calibrate_pivot(T)
    res = calibrate_pivot(T, min_spread_deg=5.0, n_bootstrap=0)
    np.testing.assert_allclose(res.tip_mm, [0, 0, 100], atol=0.5)


def test_ill_conditioned_set_is_refused():
    R = np.array([axis_angle_to_matrix([0.0, 1.0, 0.0], a)
                  for a in np.radians(np.linspace(-30, 30, 30))])
    R[5] = R[5] @ axis_angle_to_matrix([1.0, 0.0, 0.0], 1e-4)
    T = make_poses(R, [0, 0, 100], [1, 2, 3])
    with pytest.raises(CalibrationError, match="ill-conditioned|rank-deficient"):
        calibrate_pivot(T)


@pytest.mark.parametrize("mutate, match", [
    (lambda T: T[:, :3], r"shape \(N, 4, 4\)"),
    (lambda T: T.__setitem__((3, 0, 3), np.nan) or T, r"\[3\] is not finite"),
    (lambda T: T.__setitem__((2, 3, 0), 0.5) or T, r"\[2\] has last row"),
    (lambda T: T.__setitem__((4, slice(0, 3), 0), 2 * T[4, :3, 0]) or T, "not orthonormal"),
    (lambda T: T.__setitem__((1, slice(0, 3), 0), -T[1, :3, 0]) or T, "reflection"),
])
def test_malformed_poses_are_refused(mutate, match):
    rng = np.random.default_rng(6)
    T = make_poses(cone_rotations(rng, 10, 30.0), [0, 0, 100], [0, 0, 0])
    with pytest.raises(CalibrationError, match=match):
        calibrate_pivot(mutate(T.copy()))


def test_bad_parameters_are_refused():
    rng = np.random.default_rng(7)
    T = make_poses(cone_rotations(rng, 30, 30.0), [0, 0, 100], [0, 0, 0])
    with pytest.raises(CalibrationError, match="unknown pivot method"):
        calibrate_pivot(T, "svd")
    with pytest.raises(CalibrationError, match="no model"):
        pivot_ransac(T + np.pad(rng.normal(0, 50, (30, 3, 1)), ((0, 0), (0, 1), (3, 0))),
                     threshold_mm=0.1, min_inlier_fraction=0.5)
    with pytest.raises(CalibrationError, match="distinct"):
        pivot_ransac(T, samples=[[0, 0, 1]])


def test_pivot_result_is_json_ready(tmp_path: Path):
    rng = np.random.default_rng(8)
    T = make_poses(cone_rotations(rng, 30, 30.0), [0, 0, 100], [0, 0, 0], 0.02, rng)
    doc = calibrate_pivot(T, "sphere").as_dict()
    (tmp_path / "r.json").write_text(json.dumps(doc))
    assert json.loads((tmp_path / "r.json").read_text())["method"] == "sphere"
