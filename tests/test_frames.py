"""Property and known-answer tests of console.frames (transforms, quaternions, LPS/RAS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from console import frames as fr

# Translations up to a metre in mm: float64 products are good to ~1e-13 relative, so 1e-9 mm
# absolute is generous yet far below anything physical (1 nm).
ATOL_MM = 1e-9
ATOL_ROT = 1e-12

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
mm = st.floats(-1000.0, 1000.0, allow_nan=False, allow_infinity=False)


@st.composite
def quats(draw):
    """A non-degenerate, not necessarily unit, quaternion (w, x, y, z)."""
    q = np.array(draw(st.tuples(finite, finite, finite, finite)))
    if np.linalg.norm(q) < 0.1:
        q = q + np.array([1.0, 0.0, 0.0, 0.0])  # keep it well away from zero
    return q


@st.composite
def rotations(draw):
    return fr.quat_to_matrix(draw(quats()))


@st.composite
def rigid_transforms(draw):
    t = np.array(draw(st.tuples(mm, mm, mm)))
    return fr.make_transform(draw(rotations()), t)


@st.composite
def affine_transforms(draw):
    """Well-conditioned general affines (rotation · scale/shear · rotation), like T_image_ijk."""
    scales = np.array(draw(st.tuples(*[st.floats(0.1, 10.0)] * 3)))
    shear = draw(st.floats(-0.5, 0.5))
    A = draw(rotations()) @ np.diag(scales) @ np.array([[1, shear, 0], [0, 1, 0], [0, 0, 1]])
    return fr.make_transform(A @ draw(rotations()), np.array(draw(st.tuples(mm, mm, mm))))


transforms = st.one_of(rigid_transforms(), affine_transforms())


@st.composite
def points(draw):
    """A point (3,) or a cloud (N, 3), mm."""
    if draw(st.booleans()):
        return np.array(draw(st.tuples(mm, mm, mm)))
    n = draw(st.integers(0, 6))
    return np.array([draw(st.tuples(mm, mm, mm)) for _ in range(n)]).reshape(n, 3)


# --------------------------------------------------------------------------- transforms


@given(transforms)
def test_compose_with_inverse_is_identity(T):
    T_inv = fr.invert(T)
    assert np.allclose(fr.compose(T, T_inv), np.eye(4), atol=ATOL_MM)
    assert np.allclose(fr.compose(T_inv, T), np.eye(4), atol=ATOL_MM)


@given(rigid_transforms())
def test_rigid_inverse_is_exact_rigid_form(T):
    T_inv = fr.invert_rigid(T)
    assert np.allclose(T_inv, np.linalg.inv(T), atol=ATOL_MM)
    assert np.array_equal(T_inv[:3, :3], T[:3, :3].T)  # Rᵀ, not a numerical inverse
    assert np.array_equal(fr.invert(T), T_inv)  # invert() takes the rigid path
    assert fr.is_rigid(T) and fr.is_rigid(T_inv)


@given(transforms, transforms, points())
def test_apply_of_composition_is_nested_apply(A, B, p):
    lhs = fr.apply(fr.compose(A, B), p)
    rhs = fr.apply(A, fr.apply(B, p))
    assert lhs.shape == p.shape
    assert np.allclose(lhs, rhs, atol=1e-7)  # affines scale by ≤ 100: 1e-7 mm


@given(transforms, transforms, transforms)
def test_compose_is_left_to_right_product(A, B, C):
    assert np.allclose(fr.compose(A, B, C), A @ B @ C, atol=ATOL_MM)
    assert np.array_equal(fr.compose(A), A)


@given(transforms, points())
def test_apply_matches_homogeneous_product(T, p):
    P = np.atleast_2d(p)
    homogeneous = (T @ np.c_[P, np.ones(len(P))].T).T[:, :3]
    assert np.allclose(np.atleast_2d(fr.apply(T, p)), homogeneous, atol=1e-7)


@given(transforms, points())
def test_apply_vector_ignores_translation(T, v):
    out = fr.apply_vector(T, v)
    assert out.shape == v.shape
    assert np.allclose(out, fr.apply(T, v) - T[:3, 3], atol=1e-7)


def test_is_rigid_rejects_scale_and_reflection():
    assert fr.is_rigid(np.eye(4))
    assert not fr.is_rigid(np.diag([2.0, 1.0, 1.0, 1.0]))
    assert not fr.is_rigid(np.diag([-1.0, 1.0, 1.0, 1.0]))  # orthonormal but a reflection
    with pytest.raises(ValueError):
        fr.invert_rigid(np.diag([2.0, 1.0, 1.0, 1.0]))


def test_invert_general_affine_known_answer():
    # A voxel grid of 0.5 × 0.5 × 2 mm spacing whose voxel (0,0,0) sits at (10, 20, 30) mm.
    T_image_ijk = fr.make_transform(np.diag([0.5, 0.5, 2.0]), [10.0, 20.0, 30.0])
    T_ijk_image = fr.invert(T_image_ijk)
    assert np.allclose(fr.apply(T_ijk_image, [11.0, 21.0, 34.0]), [2.0, 2.0, 2.0])


# --------------------------------------------------------------------------- LPS / RAS


def test_ras_to_lps_flips_x_and_y():
    assert np.array_equal(fr.ras_to_lps_points([1.0, 2.0, 3.0]), [-1.0, -2.0, 3.0])
    pts = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    assert np.array_equal(fr.ras_to_lps_points(pts), [[-1, -2, 3], [4, -5, -6]])
    assert np.array_equal(fr.apply(fr.T_LPS_RAS, pts), fr.ras_to_lps_points(pts))
    assert np.array_equal(fr.lps_to_ras_points(fr.ras_to_lps_points(pts)), pts)


def test_T_LPS_RAS_is_its_own_inverse_and_read_only():
    assert np.array_equal(fr.T_LPS_RAS, np.diag([-1.0, -1.0, 1.0, 1.0]))
    assert np.array_equal(fr.compose(fr.T_LPS_RAS, fr.T_LPS_RAS), np.eye(4))
    with pytest.raises(ValueError):
        fr.T_LPS_RAS[0, 0] = 1.0


# --------------------------------------------------------------------------- quaternions


def _same_rotation_quat(q1, q2, atol=1e-12):
    """Unit quaternions equal up to sign (q and −q are the same rotation)."""
    return np.allclose(q1, q2, atol=atol) or np.allclose(q1, -q2, atol=atol)


@given(quats())
def test_quat_to_matrix_is_proper_rotation(q):
    R = fr.quat_to_matrix(q)
    assert np.allclose(R.T @ R, np.eye(3), atol=ATOL_ROT)
    assert math.isclose(np.linalg.det(R), 1.0, abs_tol=ATOL_ROT)


@given(quats())
def test_quat_matrix_quat_round_trip_up_to_sign(q):
    q_unit = q / np.linalg.norm(q)
    q_back = fr.matrix_to_quat(fr.quat_to_matrix(q))
    assert math.isclose(np.linalg.norm(q_back), 1.0, abs_tol=1e-14)
    assert q_back[0] >= 0.0  # canonical
    assert _same_rotation_quat(q_back, q_unit)


@given(rotations())
def test_matrix_quat_matrix_round_trip(R):
    assert np.allclose(fr.quat_to_matrix(fr.matrix_to_quat(R)), R, atol=ATOL_ROT)


@given(
    st.tuples(finite, finite, finite).filter(lambda a: np.linalg.norm(a) > 0.1),
    st.floats(0.0, 1e-6),
)
def test_matrix_to_quat_near_180_degrees(axis, eps):
    # Near π, w → 0: the branch Shepperd/Markley pick keeps full precision there.
    R = fr.axis_angle_to_matrix(axis, math.pi - eps)
    q = fr.matrix_to_quat(R)
    assert np.allclose(fr.quat_to_matrix(q), R, atol=ATOL_ROT)
    assert q[0] >= 0.0


def test_matrix_to_quat_exact_180_sign_is_deterministic():
    q = fr.matrix_to_quat(np.diag([-1.0, -1.0, 1.0]))  # 180° about z
    assert np.allclose(q, [0.0, 0.0, 0.0, 1.0])


@given(quats())
def test_xyzw_wxyz_round_trip(q):
    assert np.array_equal(fr.quat_xyzw_to_wxyz(fr.quat_wxyz_to_xyzw(q)), q)
    assert np.array_equal(fr.quat_wxyz_to_xyzw(fr.quat_xyzw_to_wxyz(q)), q)


def test_xyzw_wxyz_order_known_answer():
    assert np.array_equal(fr.quat_xyzw_to_wxyz([1.0, 2.0, 3.0, 4.0]), [4.0, 1.0, 2.0, 3.0])
    assert np.array_equal(fr.quat_wxyz_to_xyzw([4.0, 1.0, 2.0, 3.0]), [1.0, 2.0, 3.0, 4.0])
    batch = np.arange(8.0).reshape(2, 4)
    assert fr.quat_xyzw_to_wxyz(batch).shape == (2, 4)


@given(quats(), quats())
def test_quat_multiply_matches_matrix_product(q1, q2):
    R12 = fr.quat_to_matrix(fr.quat_multiply(q1, q2))
    assert np.allclose(R12, fr.quat_to_matrix(q1) @ fr.quat_to_matrix(q2), atol=ATOL_ROT)


def test_ninety_degrees_about_z_maps_x_to_y():
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    R_axis = fr.axis_angle_to_matrix([0.0, 0.0, 2.0], math.pi / 2)  # axis need not be unit
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    R_quat = fr.quat_to_matrix(q)
    assert np.allclose(R_axis @ x, y, atol=1e-15)
    assert np.allclose(R_quat @ x, y, atol=1e-15)
    assert np.allclose(fr.matrix_to_quat(R_axis), q, atol=1e-15)
    T = fr.make_transform(R_axis, [0.0, 0.0, 5.0])
    assert np.allclose(fr.apply(T, x), [0.0, 1.0, 5.0])
    assert np.allclose(fr.apply_vector(T, x), y)


@given(rotations(), st.tuples(finite, finite, finite), st.floats(0.0, math.pi))
def test_rotation_angle_between_known_angle(R, axis, angle):
    if np.linalg.norm(axis) < 0.1:
        axis = (0.0, 0.0, 1.0)
    R2 = R @ fr.axis_angle_to_matrix(axis, angle)
    assert math.isclose(fr.rotation_angle_between(R, R2), angle, abs_tol=1e-7)
    assert math.isclose(fr.rotation_angle_between(R2, R), angle, abs_tol=1e-7)


def test_rotation_angle_between_small_angle_precision():
    R = fr.axis_angle_to_matrix([1.0, 1.0, 0.0], 1e-9)
    assert math.isclose(fr.rotation_angle_between(np.eye(3), R), 1e-9, rel_tol=1e-6)


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "call",
    [
        lambda: fr.make_transform(np.eye(2), [0, 0, 0]),
        lambda: fr.make_transform(np.eye(3), [0, 0]),
        lambda: fr.make_transform(np.eye(3), [0, np.nan, 0]),
        lambda: fr.compose(),
        lambda: fr.compose(np.eye(4), np.eye(3)),
        lambda: fr.compose(np.eye(4), np.full((4, 4), np.inf)),
        lambda: fr.apply(np.ones((4, 4)), [0, 0, 0]),  # last row not [0, 0, 0, 1]
        lambda: fr.apply(np.eye(4), [0, 0]),
        lambda: fr.apply(np.eye(4), np.zeros((2, 4))),
        lambda: fr.apply(np.eye(4), [0, np.inf, 0]),
        lambda: fr.apply_vector(np.eye(4), np.zeros((3, 3, 3))),
        lambda: fr.invert(np.diag([1.0, 1.0, 0.0, 1.0])),  # singular
        lambda: fr.quat_to_matrix([0.0, 0.0, 0.0, 0.0]),
        lambda: fr.quat_to_matrix([1.0, np.nan, 0.0, 0.0]),
        lambda: fr.quat_to_matrix([1.0, 0.0, 0.0]),
        lambda: fr.matrix_to_quat(2 * np.eye(3)),  # not orthonormal
        lambda: fr.matrix_to_quat(np.diag([1.0, 1.0, -1.0])),  # reflection
        lambda: fr.matrix_to_quat(np.eye(4)),
        lambda: fr.quat_xyzw_to_wxyz([1.0, 2.0, 3.0]),
        lambda: fr.quat_wxyz_to_xyzw([1.0, 2.0, np.inf, 0.0]),
        lambda: fr.quat_multiply([1.0, 0.0, 0.0, 0.0], [1.0, 0.0]),
        lambda: fr.axis_angle_to_matrix([0.0, 0.0, 0.0], 1.0),
        lambda: fr.axis_angle_to_matrix([0.0, 0.0, 1.0], np.nan),
        lambda: fr.rotation_angle_between(np.eye(3), 3 * np.eye(3)),
        lambda: fr.ras_to_lps_points([1.0, 2.0]),
    ],
)
def test_bad_input_raises_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_error_messages_name_the_problem():
    with pytest.raises(ValueError, match=r"R must have shape \(3, 3\)"):
        fr.make_transform(np.eye(2), [0, 0, 0])
    with pytest.raises(ValueError, match="t must be finite"):
        fr.make_transform(np.eye(3), [0, np.nan, 0])
    with pytest.raises(ValueError, match="zero norm"):
        fr.quat_to_matrix([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="reflection"):
        fr.matrix_to_quat(np.diag([1.0, 1.0, -1.0]))
