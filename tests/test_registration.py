"""Paired-point registration: exact recovery (never a reflection), predicted TRE against Monte
Carlo, leave-one-out, TRE map, unordered matching, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from console.calibration.registration import (
    RegistrationError,
    configuration_axes,
    match_unordered,
    mirror_fre,
    planar_refusal,
    predict_tre,
    register_points,
    rigid_fit,
    rigid_fit_batch,
    tre_map,
)
from console.frames import apply, invert, make_transform, quat_to_matrix

# A skull-base-like layout: 6 pins spread over ~80 × 60 × 40 mm (image frame, LPS mm).
FIDUCIALS = np.array([[-40.0, 10.0, 0.0], [35.0, 15.0, 5.0], [0.0, -30.0, 20.0],
                      [-10.0, 25.0, 35.0], [20.0, -10.0, -15.0], [5.0, 40.0, -5.0]])
TARGETS = np.array([[0.0, 0.0, 0.0], [10.0, -5.0, 40.0], [60.0, 50.0, -40.0],
                    [-20.0, 80.0, 10.0]])
T_TRUE = make_transform(quat_to_matrix([0.8, 0.2, -0.4, 0.4]), [120.0, -35.0, 410.0])


def measured_of(image_points, T_image_measured=T_TRUE):
    return apply(invert(T_image_measured), image_points)


# --------------------------------------------------------------------------- exact recovery

coord = st.floats(-200.0, 200.0)
point = st.tuples(coord, coord, coord)


@settings(max_examples=60)
@given(points=st.lists(point, min_size=3, max_size=12),
       q=st.tuples(*[st.floats(-1.0, 1.0)] * 4), t=point, planar=st.booleans())
def test_recovers_any_rigid_transform_exactly_and_never_a_reflection(points, q, t, planar):
    y = np.array(points)
    if planar:
        y[:, 2] = 7.0
    _, _, s, _ = configuration_axes(y)
    assume(s[1] > 1.0)                             # clearly non-collinear
    assume(np.linalg.norm(q) > 0.1)
    T = make_transform(quat_to_matrix(q), t)
    m = measured_of(y, T)
    T_est = rigid_fit(m, y)
    np.testing.assert_allclose(T_est, T, atol=1e-9 * (1.0 + np.abs(y).max() + np.abs(t).max()))
    assert np.linalg.det(T_est[:3, :3]) == pytest.approx(1.0)
    # Mirror the measured points: the best *rigid* fit is still a rotation.
    T_mirror = rigid_fit(m * np.array([1.0, 1.0, -1.0]), y)
    assert np.linalg.det(T_mirror[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(T_mirror[:3, :3].T @ T_mirror[:3, :3], np.eye(3), atol=1e-9)


def test_noise_free_result_and_json():
    res = register_points(FIDUCIALS, measured_of(FIDUCIALS), targets={"cochlea": TARGETS[1]},
                          labels=[f"pin{i}" for i in range(6)])
    np.testing.assert_allclose(res.T_image_measured, T_TRUE, atol=1e-9)
    assert res.fre_mm < 1e-9 and res.fle_source == "estimated_from_fre"
    assert np.nanmax(res.loo_errors_mm) < 1e-9
    doc = json.loads(json.dumps(res.as_dict()))
    assert set(doc) >= {"T_image_measured", "fre_mm", "fiducials", "tre_mm", "fle_mm",
                        "fle_source", "loo_rms_mm"}
    assert doc["fiducials"][2]["label"] == "pin2" and "loo_error_mm" in doc["fiducials"][2]
    assert doc["tre_mm"]["cochlea"] < 1e-9
    assert len(doc["T_image_measured"]) == 4


# --------------------------------------------------------------------------- TRE vs Monte Carlo


def _monte_carlo(y, targets, sigma, trials, rng):
    """RMS TRE at targets and mean FRE² over trials with isotropic N(0, σ²) FLE on the
    measured points (the image points exact)."""
    m = measured_of(y)
    noisy = m[None] + rng.normal(0.0, sigma, (trials,) + m.shape)
    T = rigid_fit_batch(noisy, np.broadcast_to(y, noisy.shape))
    tm = measured_of(targets)
    est = np.einsum("kij,mj->kmi", T[:, :3, :3], tm) + T[:, None, :3, 3]
    tre = np.sqrt(np.mean(np.sum((est - targets) ** 2, axis=2), axis=0))
    pred = noisy @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]
    fre2 = np.mean(np.sum((pred - y) ** 2, axis=2), axis=1)
    return tre, fre2.mean()


@pytest.mark.parametrize("layout", ["skull", "planar", "three"])
def test_predicted_tre_agrees_with_monte_carlo(layout):
    y = {"skull": FIDUCIALS,
         "planar": FIDUCIALS * np.array([1.0, 1.0, 0.0]),
         "three": FIDUCIALS[:3]}[layout]
    sigma = 0.4                                     # per axis; FLE (RMS 3-D) = √3 σ
    fle = np.sqrt(3.0) * sigma
    rng = np.random.default_rng(42)
    tre_mc, fre2 = _monte_carlo(y, TARGETS, sigma, 4000, rng)
    tre_pred = predict_tre(y, TARGETS, fle)
    np.testing.assert_allclose(tre_mc, tre_pred, rtol=0.10)
    # ⟨FRE²⟩ = (1 − 2/N) FLE², the relation the FLE estimate inverts.
    n = len(y)
    assert fre2 == pytest.approx((1.0 - 2.0 / n) * fle ** 2, rel=0.05)


def test_fle_estimated_from_fre_and_given():
    rng = np.random.default_rng(1)
    m = measured_of(FIDUCIALS) + rng.normal(0.0, 0.3, FIDUCIALS.shape)
    est = register_points(FIDUCIALS, m, targets={"a": TARGETS[0]})
    n = len(FIDUCIALS)
    assert est.fle_source == "estimated_from_fre"
    assert est.fle_mm == pytest.approx(est.fre_mm * np.sqrt(n / (n - 2)))
    given_ = register_points(FIDUCIALS, m, targets={"a": TARGETS[0]}, fle_mm=0.5)
    assert given_.fle_source == "given" and given_.fle_mm == 0.5
    assert given_.tre_mm["a"] == pytest.approx(predict_tre(FIDUCIALS, TARGETS[0], 0.5))
    assert est.tre_mm["a"] / given_.tre_mm["a"] == pytest.approx(est.fle_mm / 0.5)


def test_tre_formula_hand_checked_case():
    """Square-free layout on the axes: centroid 0, λ = (a², b², 0)·… computed by hand."""
    y = np.array([[10.0, 0, 0], [-10.0, 0, 0], [0, 5.0, 0], [0, -5.0, 0]])
    # λ (per-N covariance) = (50, 12.5, 0) along x, y, z → f² = (12.5, 50, 62.5).
    c, axes, s, f = configuration_axes(y)
    np.testing.assert_allclose(s ** 2, [50.0, 12.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(f ** 2, [12.5, 50.0, 62.5], atol=1e-12)
    r = np.array([0.0, 0.0, 20.0])                  # d² = (400, 400, 0)
    expected = np.sqrt(1.0 / 4 * (1 + (400 / 12.5 + 400 / 50.0 + 0.0) / 3))
    assert predict_tre(y, r, 1.0) == pytest.approx(expected)


def test_tre_map_over_a_grid():
    tmap = tre_map(FIDUCIALS, [-50, -50, -50], [50, 50, 50], 10.0, 1.0)
    assert tmap.tre_mm.shape == (11, 11, 11)
    i, j, k = 3, 7, 9
    p = [tmap.x_mm[i], tmap.y_mm[j], tmap.z_mm[k]]
    assert tmap.tre_mm[i, j, k] == pytest.approx(predict_tre(FIDUCIALS, p, 1.0))
    c, *_ = configuration_axes(FIDUCIALS)
    flat = np.argmin(tmap.tre_mm)
    best = np.array([tmap.x_mm, tmap.y_mm, tmap.z_mm], dtype=object)
    idx = np.unravel_index(flat, tmap.tre_mm.shape)
    near = np.array([best[a][idx[a]] for a in range(3)], dtype=float)
    assert np.linalg.norm(near - c) < 10.0          # smallest near the centroid
    assert tmap.tre_mm.min() >= 1.0 / np.sqrt(len(FIDUCIALS)) - 1e-12
    assert tmap.as_dict()["max_mm"] == pytest.approx(tmap.tre_mm.max())


# --------------------------------------------------------------------------- leave-one-out


def test_leave_one_out_points_at_the_displaced_fiducial():
    m = measured_of(FIDUCIALS)
    m[3] += [0.0, 2.0, 0.0]
    res = register_points(FIDUCIALS, m)
    assert int(np.nanargmax(res.loo_errors_mm)) == 3
    assert res.loo_errors_mm[3] > 1.5
    three = register_points(FIDUCIALS[:3], measured_of(FIDUCIALS[:3]), min_mirror_fre_mm=0.0)
    assert np.all(np.isnan(three.loo_errors_mm))
    assert three.as_dict()["fiducials"][0]["loo_error_mm"] is None


# --------------------------------------------------------------------------- unordered


def test_unordered_matching_recovers_the_order():
    rng = np.random.default_rng(9)
    perm = rng.permutation(len(FIDUCIALS))
    m = measured_of(FIDUCIALS)[perm] + rng.normal(0, 0.1, FIDUCIALS.shape)
    res = register_points(FIDUCIALS, m, unordered=True)
    np.testing.assert_allclose(apply(res.T_image_measured, measured_of(FIDUCIALS)), FIDUCIALS,
                               atol=0.5)
    assert res.matching["order"] == np.argsort(perm).tolist()
    assert res.fre_mm < 0.3


def test_unordered_matching_many_points_by_signatures():
    rng = np.random.default_rng(10)
    y = rng.uniform(-50, 50, (12, 3))
    perm = rng.permutation(12)
    m = measured_of(y)[perm] + rng.normal(0, 0.05, y.shape)
    order, info = match_unordered(y, m)
    assert order.tolist() == np.argsort(perm).tolist()
    assert "Hungarian" in info["method"]


def test_symmetric_layout_is_ambiguous():
    square = np.array([[20.0, 20, 0], [-20, 20, 0], [-20, -20, 0], [20, -20, 0]])
    with pytest.raises(RegistrationError, match="ambiguous"):
        register_points(square, measured_of(square)[[1, 2, 3, 0]], unordered=True,
                        min_mirror_fre_mm=0.0)


# --------------------------------------------------------------------------- planar sets

PLANAR = np.array([[-40.0, 10.0, 3.0], [35.0, 15.0, 3.0], [0.0, -30.0, 3.0],
                   [-10.0, 25.0, 3.0], [20.0, -10.0, 3.0]])


def test_planar_pins_cannot_tell_a_mirrored_image_and_are_refused():
    # The hazard: the image read with x flipped (a mirrored image). For planar pins that
    # mirrored set still registers with FRE ≈ 0, and an off-plane target lands on the wrong
    # side of the pins' plane.
    flipped = PLANAR * np.array([-1.0, 1.0, 1.0])
    target = np.array([5.0, 0.0, 43.0])                      # 40 mm off the plane z = 3
    bad = register_points(flipped, measured_of(PLANAR), min_mirror_fre_mm=0.0)
    assert bad.fre_mm < 1e-9
    true_flipped_target = target * [-1.0, 1.0, 1.0]          # where it is in that image
    mapped = apply(bad.T_image_measured, measured_of(target[None])[0])
    assert np.linalg.norm(mapped - true_flipped_target) > 70.0  # mirrored through the plane
    assert mirror_fre(PLANAR) < 1e-9
    with pytest.raises(RegistrationError, match="planar.*mirror.*one flipped axis"):
        register_points(PLANAR, measured_of(PLANAR))
    with pytest.raises(RegistrationError, match="planar"):
        register_points(FIDUCIALS[:3], measured_of(FIDUCIALS[:3]))   # 3 pins: always planar
    # The skull-base layout is far from planar: a flipped image shows FRE ≥ its mirror FRE,
    # which the FRE limit refuses.
    ok = register_points(FIDUCIALS, measured_of(FIDUCIALS))
    assert ok.mirror_fre_mm == pytest.approx(mirror_fre(FIDUCIALS)) and ok.mirror_fre_mm > 20
    assert ok.as_dict()["configuration"]["mirror_fre_mm"] == pytest.approx(ok.mirror_fre_mm)
    caught = register_points(FIDUCIALS * [-1.0, 1.0, 1.0], measured_of(FIDUCIALS), fle_mm=0.1)
    assert caught.fre_mm >= ok.mirror_fre_mm - 1e-9


def test_planar_refusal_says_how_far_off_the_plane_a_pin_must_go():
    why = planar_refusal(PLANAR, 2.0)
    assert why is not None and "min_mirror_fre_mm" in why
    need = float(why.split("Add a fiducial ≥ ")[1].split(" mm")[0])
    c = PLANAR.mean(axis=0)
    assert mirror_fre(np.vstack([PLANAR, c + [0, 0, 1.02 * need]])) >= 2.0
    assert mirror_fre(np.vstack([PLANAR, c + [0, 0, 0.9 * need]])) < 2.0
    assert planar_refusal(FIDUCIALS, 2.0) is None
    with pytest.raises(RegistrationError, match="min_mirror_fre_mm must be"):
        register_points(FIDUCIALS, measured_of(FIDUCIALS), min_mirror_fre_mm=float("nan"))


@settings(max_examples=40)
@given(points=st.lists(point, min_size=4, max_size=10), q=st.tuples(*[st.floats(-1.0, 1.0)] * 4),
       t=point, planar=st.booleans())
def test_mirror_fre_is_rigid_invariant_zero_when_planar_and_bounded_by_the_plane_distance(
        points, q, t, planar):
    y = np.array(points)
    if planar:
        y[:, 2] = -3.0
    _, _, s, _ = configuration_axes(y)
    assume(s[1] > 1.0)
    assume(np.linalg.norm(q) > 0.1)
    m = mirror_fre(y)
    scale = 1e-9 * (1.0 + np.abs(y).max() + np.abs(t).max())
    moved = apply(make_transform(quat_to_matrix(q), t), y)
    assert mirror_fre(moved) == pytest.approx(m, abs=1e3 * scale)
    # Mirroring through the best-fit plane moves each point by twice its distance to it.
    assert m <= 2.0 * s[2] + 1e3 * scale
    if planar:
        assert m <= 1e3 * scale


# --------------------------------------------------------------------------- refusals


def test_refusals():
    with pytest.raises(RegistrationError, match="needs ≥ 3"):
        register_points(FIDUCIALS[:2], measured_of(FIDUCIALS[:2]))
    line = np.array([[0.0, 0, 0], [10, 10, 10], [20, 20, 20], [35, 35, 35]])
    with pytest.raises(RegistrationError, match="collinear"):
        register_points(line, measured_of(line))
    with pytest.raises(RegistrationError, match="collinear"):
        predict_tre(line, [0, 0, 0], 1.0)
    thin = line + np.array([[0.0, 0.5, -0.5], [0, -0.5, 0.5], [0, 0.5, 0], [0, 0, 0.5]])
    with pytest.raises(RegistrationError, match="planar.*Spread the fiducials out of line"):
        register_points(thin, measured_of(thin), fle_mm=0.01)
    with pytest.raises(RegistrationError, match="near-degenerate"):
        register_points(thin, measured_of(thin), fle_mm=0.5, min_mirror_fre_mm=0.0)
    ok = register_points(thin, measured_of(thin), fle_mm=0.01,   # small against the layout
                         min_mirror_fre_mm=0.0)
    assert ok.fre_mm < 1e-9
    with pytest.raises(RegistrationError, match="pair one to one"):
        register_points(FIDUCIALS, measured_of(FIDUCIALS)[:5])
    bad = measured_of(FIDUCIALS)
    bad[2, 1] = np.nan
    with pytest.raises(RegistrationError, match=r"measured points\[2\] is not finite"):
        register_points(FIDUCIALS, bad)
    with pytest.raises(RegistrationError, match="FLE must be"):
        register_points(FIDUCIALS, measured_of(FIDUCIALS), fle_mm=-1.0)
    with pytest.raises(RegistrationError, match="labels"):
        register_points(FIDUCIALS, measured_of(FIDUCIALS), labels=["a"])
    with pytest.raises(RegistrationError, match="step"):
        tre_map(FIDUCIALS, [0, 0, 0], [1, 1, 1], 0.0, 1.0)
    assert issubclass(RegistrationError, ValueError)
