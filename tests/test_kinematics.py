"""Tests of console.robots.kinematics: the REMS model (linear delta + roll + tilt).

Known answers, FK/IK round trips, the Jacobian against finite differences, unreachable
inputs, limits, geometry validation and the numba kernels against the numpy functions.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from console import frames as fr
from console.robots import kinematics as kin

GEOM = kin.RemsGeometry()
LO, HI = GEOM.limits()
EZ = np.array([0.0, 0.0, 1.0])

# Float64 FK of ~500 mm chains is good to ~1e-13 mm; these leave room and stay far below 1 nm.
ATOL_MM = 1e-9
ATOL_RAD = 1e-12

# Carriages drawn as a common height plus spreads of at most 150 mm: always reachable with
# the default arms (spreads up to 250 mm were all reachable in a 2000-sample sweep) and
# inside the limits. A uniform draw from the joint box is not: about 45 % of it puts an arm
# above its carriage (the joint box is larger than the workspace).
SPREAD = 75.0
heights = st.floats(LO[0] + SPREAD, HI[0] - SPREAD)
spreads = st.floats(-SPREAD, SPREAD)
rolls = st.floats(LO[3], HI[3])
tilts = st.floats(LO[4], HI[4])


@st.composite
def carriages(draw):
    base = draw(heights)
    return base + np.array([draw(spreads), draw(spreads), draw(spreads)])


@st.composite
def joints(draw):
    """A reachable q (5,) within the joint limits."""
    return np.concatenate([draw(carriages()), [draw(rolls), draw(tilts)]])


def rot_log(R) -> np.ndarray:
    """Rotation vector (3,), rad, of a rotation matrix (the matrix logarithm, vee'd)."""
    return Rotation.from_matrix(R).as_rotvec()


# --------------------------------------------------------------------------- geometry


def test_default_geometry_numbers():
    g = GEOM
    assert (g.rail_radius, g.platform_radius, g.arm_length) == (175.0, 50.0, 300.0)
    assert g.effective_radius == 125.0
    assert g.home_depth == pytest.approx(math.sqrt(300.0**2 - 125.0**2))
    np.testing.assert_allclose(np.degrees(g.rail_angles_rad), [90.0, 210.0, 330.0])
    np.testing.assert_allclose(g.q_min, [-270, -270, -270, -1.57, -1.04])
    np.testing.assert_allclose(g.q_max, [260, 260, 260, 1.57, 0.96])
    np.testing.assert_allclose(g.qdot_max, [50, 50, 50, 1, 1])
    np.testing.assert_allclose(g.T_ee_tip(), fr.make_transform(np.eye(3), [0, 0, -150.0]))
    # The rails' unit directions, 120° apart, first one along +y.
    u = g.rail_directions()
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0)
    np.testing.assert_allclose(u[0], [0.0, 1.0, 0.0], atol=1e-15)


def test_geometry_accepts_arrays_and_is_frozen():
    g = kin.RemsGeometry(q_min=np.array(GEOM.q_min), p_ee_tip=np.array([0.0, 0.0, -120.0]))
    assert isinstance(g.q_min, tuple) and g.p_ee_tip == (0.0, 0.0, -120.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.arm_length = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"arm_length": 120.0}, "arm_length"),  # shorter than rail − platform = 125
        ({"arm_length": -300.0}, "arm_length"),
        ({"rail_radius": 0.0}, "rail_radius"),
        ({"platform_radius": -1.0}, "platform_radius"),
        ({"platform_radius": 175.0}, "platform_radius"),
        ({"arm_length": float("nan")}, "finite"),
        ({"arm_length": True}, "number"),
        ({"rail_angles_rad": (0.0, 0.01, 0.02)}, "line"),
        ({"rail_angles_rad": (0.0, 1.0)}, "3 entries"),
        ({"p_ee_tip": (0.0, 0.0)}, "p_ee_tip"),
        ({"q_min": (-270, -270, 300, -1.57, -1.04)}, r"q_min\[2\]"),
        ({"q_max": (260, 260, 260, 1.57, 1.6)}, "tilt limits"),
        ({"q_min": (-270, -270, -270, -3.5, -1.04)}, "roll limits"),
        ({"qdot_max": (50, 50, 0, 1, 1)}, r"qdot_max\[2\]"),
        ({"qdot_max": 5.0}, "sequence"),
    ],
)
def test_geometry_validation(changes, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(GEOM, **changes)


# --------------------------------------------------------------------------- known answers


@pytest.mark.parametrize("c", [-270.0, -100.0, 0.0, 123.4, 260.0])
def test_home_platform_on_axis(c):
    """All carriages equal: the platform hangs on the z axis, home_depth below them."""
    p = kin.delta_forward([c, c, c], GEOM)
    np.testing.assert_allclose(p, [0.0, 0.0, c - GEOM.home_depth], atol=ATOL_MM)
    np.testing.assert_allclose(kin.delta_inverse(p, GEOM), [c, c, c], atol=ATOL_MM)


@settings(max_examples=60, deadline=None)
@given(carriages(), st.floats(-200.0, 200.0))
def test_equal_carriage_offsets_translate_along_z(c, dz):
    p = kin.delta_forward(c, GEOM)
    np.testing.assert_allclose(kin.delta_forward(c + dz, GEOM), p + dz * EZ, atol=ATOL_MM)


@settings(max_examples=60, deadline=None)
@given(joints())
def test_arms_keep_their_length_and_point_down(q):
    top, bottom = kin.arm_pivots(q[:3], GEOM)
    np.testing.assert_allclose(np.linalg.norm(top - bottom, axis=1), GEOM.arm_length)
    assert np.all(top[:, 2] > bottom[:, 2])
    # The platform does not rotate: its pivots keep their layout about its centre.
    p = kin.delta_forward(q[:3], GEOM)
    np.testing.assert_allclose(bottom - p, GEOM.platform_radius * GEOM.rail_directions(),
                               atol=ATOL_MM)


def test_zero_roll_tilt_tool_straight_down():
    q = np.array([30.0, 30.0, 30.0, 0.0, 0.0])
    T = kin.frame_transforms(q, GEOM)
    p = np.array([0.0, 0.0, 30.0 - GEOM.home_depth])
    np.testing.assert_allclose(T["platform"][:3, 3], p, atol=ATOL_MM)
    for name in ("platform", "roll", "tilt", "ee", "tip"):
        np.testing.assert_allclose(T[name][:3, :3], np.eye(3), atol=ATOL_RAD)
    # roll axis 40 below the platform, tilt axis 60 below that, flange 30, burr 150.
    np.testing.assert_allclose(T["ee"][:3, 3], p - 130.0 * EZ, atol=ATOL_MM)
    np.testing.assert_allclose(T["tip"][:3, 3], p - 280.0 * EZ, atol=ATOL_MM)
    np.testing.assert_allclose(kin.forward(q, GEOM), T["ee"])
    np.testing.assert_allclose(kin.forward_tip(q, GEOM), T["tip"])
    np.testing.assert_allclose(kin.tool_axis_from_roll_tilt(0.0, 0.0), -EZ)


def test_roll_half_pi_points_tool_along_plus_y():
    q = np.array([0.0, 0.0, 0.0, math.pi / 2, 0.0])
    T = kin.frame_transforms(q, GEOM)
    p = T["platform"][:3, 3]
    np.testing.assert_allclose(-T["ee"][:3, 2], [0.0, 1.0, 0.0], atol=ATOL_RAD)
    np.testing.assert_allclose(T["ee"][:3, 0], [1.0, 0.0, 0.0], atol=ATOL_RAD)  # roll axis
    # The roll axis point stays put; everything below it swings from −z to +y.
    np.testing.assert_allclose(T["roll"][:3, 3], p - 40.0 * EZ, atol=ATOL_MM)
    np.testing.assert_allclose(T["tip"][:3, 3], p + [0.0, 240.0, -40.0], atol=ATOL_MM)
    np.testing.assert_allclose(kin.tool_axis_from_roll_tilt(math.pi / 2, 0.0), [0, 1, 0],
                               atol=ATOL_RAD)


@pytest.mark.parametrize("tilt", [-1.0, -0.3, 0.5, 0.9])
def test_tilt_swings_tool_about_y(tilt):
    q = np.array([0.0, 0.0, 0.0, 0.0, tilt])
    T = kin.frame_transforms(q, GEOM)
    axis = [-math.sin(tilt), 0.0, -math.cos(tilt)]
    np.testing.assert_allclose(-T["tip"][:3, 2], axis, atol=ATOL_RAD)
    np.testing.assert_allclose(T["tilt"][:3, 3], T["platform"][:3, 3] - 100.0 * EZ, atol=ATOL_MM)
    np.testing.assert_allclose(T["tip"][:3, 3], T["tilt"][:3, 3] + 180.0 * np.array(axis),
                               atol=ATOL_MM)


@settings(max_examples=60, deadline=None)
@given(joints())
def test_orientation_is_rx_roll_ry_tilt(q):
    T = kin.forward(q, GEOM)
    R = fr.axis_angle_to_matrix([1, 0, 0], q[3]) @ fr.axis_angle_to_matrix([0, 1, 0], q[4])
    np.testing.assert_allclose(T[:3, :3], R, atol=ATOL_RAD)
    assert fr.is_rigid(T, 1e-12)
    np.testing.assert_allclose(kin.tool_axis_from_roll_tilt(q[3], q[4]), -T[:3, 2],
                               atol=ATOL_RAD)
    # The tool axis gives back roll and tilt (unique for |tilt| < π/2).
    np.testing.assert_allclose(kin.roll_tilt_from_tool_axis(-3.0 * T[:3, 2]), q[3:],
                               atol=1e-12)


# --------------------------------------------------------------------------- round trips


@settings(max_examples=100, deadline=None)
@given(joints())
def test_ik_of_fk_gives_the_joints(q):
    np.testing.assert_allclose(kin.delta_inverse(kin.delta_forward(q[:3], GEOM), GEOM), q[:3],
                               atol=ATOL_MM)
    np.testing.assert_allclose(kin.inverse(kin.forward(q, GEOM), GEOM), q, atol=1e-9)
    T_tip = kin.forward_tip(q, GEOM)
    np.testing.assert_allclose(kin.inverse_tip(T_tip[:3, 3], q[3], q[4], GEOM), q, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 100.0), st.floats(-math.pi, math.pi), st.floats(-480.0, -60.0),
       rolls, tilts)
def test_fk_of_ik_gives_the_tip(r, phi, z, roll, tilt):
    """Platform anywhere in a 100 mm-radius cylinder, wrist anywhere within its limits."""
    p = np.array([r * math.cos(phi), r * math.sin(phi), z])
    wrist = kin.frame_transforms(np.array([0.0, 0.0, 0.0, roll, tilt]), GEOM)
    p_tip = p + wrist["tip"][:3, 3] - wrist["platform"][:3, 3]
    q = kin.inverse_tip(p_tip, roll, tilt, GEOM, check_limits=False)
    np.testing.assert_allclose(kin.delta_forward(q[:3], GEOM), p, atol=ATOL_MM)
    T = kin.forward_tip(q, GEOM)
    np.testing.assert_allclose(T[:3, 3], p_tip, atol=ATOL_MM)
    np.testing.assert_allclose(kin.roll_tilt_from_tool_axis(-T[:3, 2]), [roll, tilt],
                               atol=1e-12)
    # And through the tool-axis form of the target.
    roll2, tilt2 = kin.roll_tilt_from_tool_axis(kin.tool_axis_from_roll_tilt(roll, tilt))
    q2 = kin.inverse_tip(p_tip, roll2, tilt2, GEOM, check_limits=False)
    np.testing.assert_allclose(q2, q, atol=1e-9)


def test_inverse_refuses_unreachable_orientation():
    T = kin.forward(np.array([0.0, 10.0, -20.0, 0.3, 0.2]), GEOM)
    T_yawed = fr.compose(T, fr.make_transform(fr.axis_angle_to_matrix([0, 0, 1], 0.1),
                                              np.zeros(3)))
    with pytest.raises(ValueError, match="not reachable by roll/tilt"):
        kin.inverse(T_yawed, GEOM)
    q = kin.inverse(T_yawed, GEOM, tol_rad=0.2)  # a looser tolerance accepts the nearest
    assert q.shape == (5,)
    with pytest.raises(ValueError, match="rigid"):
        kin.inverse(np.diag([1.0, 1.0, -1.0, 1.0]), GEOM)  # a reflection


def test_inverse_checks_limits_and_names_the_joint():
    p_tip = kin.forward_tip(np.zeros(5), GEOM)[:3, 3]
    with pytest.raises(ValueError, match=r"tilt = 1\.2 rad not in \[-1\.04, 0\.96\]"):
        kin.inverse_tip(p_tip, 0.0, 1.2, GEOM)
    q = kin.inverse_tip(p_tip, 0.0, 1.2, GEOM, check_limits=False)
    assert q[4] == 1.2
    # Carriages below their limit: a tip 400 mm below home.
    with pytest.raises(ValueError, match="carriage1 = .* not in"):
        kin.inverse_tip(p_tip - 400.0 * EZ, 0.0, 0.0, GEOM)


# --------------------------------------------------------------------------- Jacobian


def _fd_jacobian(q, point, h_pos=1e-5, h_rot=1e-7):
    """Central differences for v, forward rotation-log differences for ω (6, 5)."""
    J = np.zeros((6, 5))
    T0 = kin.frame_transforms(q, GEOM)[point]
    for j in range(5):
        dq = np.zeros(5)
        dq[j] = h_pos
        xp = kin.frame_transforms(q + dq, GEOM)[point][:3, 3]
        xm = kin.frame_transforms(q - dq, GEOM)[point][:3, 3]
        J[:3, j] = (xp - xm) / (2 * h_pos)
        dq[j] = h_rot
        R1 = kin.frame_transforms(q + dq, GEOM)[point][:3, :3]
        J[3:, j] = rot_log(R1 @ T0[:3, :3].T) / h_rot
    return J


@settings(max_examples=40, deadline=None)
@given(joints(), st.sampled_from(["tip", "ee"]))
def test_jacobian_matches_finite_differences(q, point):
    J = kin.jacobian(q, GEOM, point=point)
    J_fd = _fd_jacobian(q, point)
    # Measured over 500 reachable poses: v within 8e-11 (relative), ω within 2e-9.
    np.testing.assert_allclose(J[:3], J_fd[:3], atol=1e-7 * max(1.0, np.abs(J[:3]).max()))
    np.testing.assert_allclose(J[3:], J_fd[3:], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(joints())
def test_jacobian_structure_and_rank(q):
    J_tip = kin.jacobian(q, GEOM)
    J_ee = kin.jacobian(q, GEOM, point="ee")
    np.testing.assert_array_equal(J_tip[3:, :3], 0.0)  # carriages do not rotate the tool
    np.testing.assert_allclose(J_tip[3:, 3], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(J_tip[3:, 4], [0.0, math.cos(q[3]), math.sin(q[3])])
    # Rigid-body velocity transfer: v_tip = v_ee + ω × (p_tip − p_ee).
    T = kin.frame_transforms(q, GEOM)
    r = T["tip"][:3, 3] - T["ee"][:3, 3]
    np.testing.assert_allclose(J_tip[:3], J_ee[:3] + np.cross(J_ee[3:].T, r).T, atol=1e-9)
    # Away from singularities (all drawn poses): full rank 5, well conditioned once the
    # units agree (mm rows and carriage columns scaled by 100 mm: 0.059 was the worst of
    # 3000 drawn poses, 0.098 the median).
    assert np.linalg.matrix_rank(J_tip) == 5
    scaled = np.diag([1e-2, 1e-2, 1e-2, 1, 1, 1]) @ J_tip @ np.diag([100, 100, 100, 1, 1])
    s = np.linalg.svd(scaled, compute_uv=False)
    assert s[-1] > 0.03 * s[0]
    # The delta block inverts the IK's derivative: ∂c/∂p · ∂p/∂c = I.
    p = kin.delta_forward(q[:3], GEOM)
    h = 1e-5
    dc_dp = np.column_stack([
        (kin.delta_inverse(p + h * e, GEOM) - kin.delta_inverse(p - h * e, GEOM)) / (2 * h)
        for e in np.eye(3)
    ])
    np.testing.assert_allclose(dc_dp @ kin.delta_jacobian(q[:3], GEOM), np.eye(3), atol=1e-7)


def test_jacobian_equal_carriages_move_platform_vertically():
    J = kin.jacobian(np.array([0.0, 0.0, 0.0, 0.2, -0.3]), GEOM)
    np.testing.assert_allclose(J[:3, :3] @ np.ones(3), EZ, atol=1e-12)


def test_jacobian_rejects_unknown_point():
    with pytest.raises(ValueError, match="point"):
        kin.jacobian(np.zeros(5), GEOM, point="flange")


# --------------------------------------------------------------------------- unreachable


@pytest.mark.parametrize(
    ("c", "match"),
    [
        ([0.0, 0.0, 600.0], r"c = \[0, 0, 600\] mm are not reachable"),
        ([0.0, 600.0, 600.0], "cannot meet"),
        ([200.0, -200.0, -200.0], r"not below carriage\(s\) \[2, 3\]"),
        ([260.0, -270.0, -270.0], r"c = \[260, -270, -270\]"),
    ],
)
def test_delta_forward_unreachable(c, match):
    with pytest.raises(ValueError, match=match):
        kin.delta_forward(c, GEOM)
    with pytest.raises(ValueError, match=match):
        kin.forward(np.concatenate([c, [0.0, 0.0]]), GEOM)


def test_delta_inverse_unreachable():
    with pytest.raises(ValueError, match=r"p = \[0, -430, -100\] mm is out of reach of arm"):
        kin.delta_inverse([0.0, -430.0, -100.0], GEOM)
    with pytest.raises(ValueError, match="out of reach"):
        kin.inverse_tip([500.0, 0.0, -300.0], 0.0, 0.0, GEOM)


@pytest.mark.parametrize(
    "call",
    [
        lambda: kin.delta_forward([0.0, 0.0], GEOM),
        lambda: kin.delta_forward([0.0, np.nan, 0.0], GEOM),
        lambda: kin.forward(np.zeros(4), GEOM),
        lambda: kin.forward(np.zeros(5), "geometry"),
        lambda: kin.inverse_tip([0.0, 0.0, -500.0], np.inf, 0.0, GEOM),
        lambda: kin.inverse(np.eye(3), GEOM),
        lambda: kin.roll_tilt_from_tool_axis([0.0, 0.0, 0.0]),
        lambda: kin.roll_tilt_from_tool_axis([1.0, 0.0, 0.0]),
        lambda: kin.within_limits(np.zeros(6), GEOM),
    ],
)
def test_bad_inputs_raise(call):
    with pytest.raises(ValueError):
        call()


# --------------------------------------------------------------------------- limits


def test_within_limits_and_clamp():
    assert kin.within_limits(np.zeros(5), GEOM)
    assert kin.within_limits(LO, GEOM) and kin.within_limits(HI, GEOM)
    q = np.array([261.0, 0.0, -271.0, 0.0, 0.97])
    assert not kin.within_limits(q, GEOM)
    assert kin.within_limits(q, GEOM, tol=1.0 + 1e-9)
    bad = kin.limit_violations(q, GEOM)
    assert len(bad) == 3
    assert bad[0].startswith("carriage1 = 261 mm") and bad[2].startswith("tilt = 0.97 rad")
    np.testing.assert_array_equal(kin.clamp_to_limits(q, GEOM), [260.0, 0.0, -270.0, 0.0, 0.96])
    np.testing.assert_array_equal(q, [261.0, 0.0, -271.0, 0.0, 0.97])  # input untouched
    assert kin.within_limits(kin.clamp_to_limits(q, GEOM), GEOM)


def test_scale_to_velocity_limits_keeps_direction():
    qdot = np.array([100.0, -20.0, 10.0, 0.5, -0.1])
    scaled, s = kin.scale_to_velocity_limits(qdot, GEOM)
    assert s == pytest.approx(0.5)
    np.testing.assert_allclose(scaled, 0.5 * qdot)
    assert np.all(np.abs(scaled) <= np.array(GEOM.qdot_max) + 1e-12)
    slow = np.array([1.0, 2.0, 3.0, 0.1, 0.2])
    scaled, s = kin.scale_to_velocity_limits(slow, GEOM)
    assert s == 1.0
    np.testing.assert_array_equal(scaled, slow)


# --------------------------------------------------------------------------- numba kernels

PARAMS = kin.kernel_params(GEOM)


@settings(max_examples=60, deadline=None)
@given(joints())
def test_kernels_agree_with_numpy(q):
    T = np.empty((4, 4))
    J = np.empty((6, 5))
    assert kin.forward_tip_into(q, PARAMS, T) == kin.KIN_OK
    np.testing.assert_allclose(T, kin.forward_tip(q, GEOM), atol=ATOL_MM)
    for code, point in ((kin.POINT_TIP, "tip"), (kin.POINT_EE, "ee")):
        assert kin.jacobian_into(q, PARAMS, code, J) == kin.KIN_OK
        np.testing.assert_allclose(J, kin.jacobian(q, GEOM, point), atol=1e-9, rtol=1e-9)
    T2 = np.empty((4, 4))
    J2 = np.empty((6, 5))
    assert kin.forward_tip_jacobian_into(q, PARAMS, T2, J2) == kin.KIN_OK
    np.testing.assert_array_equal(T2, T)
    np.testing.assert_allclose(J2, kin.jacobian(q, GEOM), atol=1e-9, rtol=1e-9)


def test_kernels_follow_a_changed_geometry():
    g = dataclasses.replace(GEOM, arm_length=320.0, rail_radius=180.0, p_ee_tip=(5, -3, -140))
    q = np.array([20.0, -40.0, 35.0, -0.4, 0.7])
    T = np.empty((4, 4))
    J = np.empty((6, 5))
    assert kin.forward_tip_jacobian_into(q, kin.kernel_params(g), T, J) == kin.KIN_OK
    np.testing.assert_allclose(T, kin.forward_tip(q, g), atol=ATOL_MM)
    np.testing.assert_allclose(J, kin.jacobian(q, g), atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize(
    ("c", "status"),
    [([0.0, 0.0, 600.0], kin.KIN_UNREACHABLE), ([200.0, -200.0, -200.0], kin.KIN_ARM_UP)],
)
def test_kernels_report_failure_with_nan(c, status):
    q = np.concatenate([c, [0.0, 0.0]])
    T = np.zeros((4, 4))
    J = np.zeros((6, 5))
    assert kin.forward_tip_into(q, PARAMS, T) == status
    assert kin.jacobian_into(q, PARAMS, kin.POINT_TIP, J) == status
    assert np.all(np.isnan(T)) and np.all(np.isnan(J))
    assert "arm" in kin.kin_status_message(status)
