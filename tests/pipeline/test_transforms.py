"""Tests of ``app.pipeline.transforms``: rigid 4x4 ``a_T_b`` matrices (``p_a = a_T_b @ p_b``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.pipeline.transforms import (
    TransformError,
    check_transform,
    invert_transform,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_about_axis,
    transform_points,
    transform_vectors,
)

PROPS = settings(max_examples=50, derandomize=True, deadline=None)

_coord = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
# Axes well away from zero so normalising them is well conditioned.
axes = st.tuples(_coord, _coord, _coord).map(np.array).filter(lambda a: np.linalg.norm(a) > 0.1)
angles = st.floats(-2 * np.pi, 2 * np.pi, allow_nan=False, allow_infinity=False)
translations = st.tuples(
    *[st.floats(-500.0, 500.0, allow_nan=False, allow_infinity=False)] * 3
).map(np.array)
rotations = st.builds(rotation_about_axis, axes, angles)
transforms = st.builds(make_transform, rotations, translations)
quaternions = (
    st.tuples(_coord, _coord, _coord, _coord)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
)
point_sets = st.integers(0, 2**32 - 1).map(
    lambda seed: np.random.default_rng(seed).uniform(-300.0, 300.0, size=(7, 3))
)


def _rigid(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


# --- invert_transform ------------------------------------------------------------------------


@PROPS
@given(transforms)
def test_inverse_composes_to_identity_both_ways(a_T_b):
    b_T_a = invert_transform(a_T_b)
    np.testing.assert_allclose(b_T_a @ a_T_b, np.eye(4), rtol=0, atol=1e-9)
    np.testing.assert_allclose(a_T_b @ b_T_a, np.eye(4), rtol=0, atol=1e-9)


@PROPS
@given(transforms)
def test_invert_twice_is_original(a_T_b):
    np.testing.assert_allclose(invert_transform(invert_transform(a_T_b)), a_T_b, rtol=0, atol=1e-9)


@PROPS
@given(transforms, point_sets)
def test_inverse_maps_points_back(a_T_b, p_b):
    p_a = transform_points(a_T_b, p_b)
    np.testing.assert_allclose(transform_points(invert_transform(a_T_b), p_a), p_b, atol=1e-9)


@PROPS
@given(transforms)
def test_inverse_matches_general_matrix_inverse(a_T_b):
    np.testing.assert_allclose(invert_transform(a_T_b), np.linalg.inv(a_T_b), atol=1e-9)


def test_inverse_known_answer():
    # a_T_b: rotate +90 deg about z, then translate by (10, 0, 0). Hand-derived inverse:
    # R^T = rotation by -90 deg about z = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]];
    # -R^T t = -R^T (10, 0, 0) = -(0, -10, 0) = (0, 10, 0).
    a_T_b = make_transform(rotation_about_axis([0, 0, 1], np.pi / 2), [10.0, 0.0, 0.0])
    expected = np.array(
        [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 10.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1]]
    )
    np.testing.assert_allclose(invert_transform(a_T_b), expected, atol=1e-12)


def test_invert_rejects_non_rigid():
    with pytest.raises(TransformError, match=r"a_T_b rotation block is not a proper rotation"):
        invert_transform(np.diag([2.0, 1.0, 1.0, 1.0]))


# --- composition -----------------------------------------------------------------------------


@PROPS
@given(transforms, transforms, transforms, point_sets)
def test_composition_chain_equals_sequential_application(a_T_b, b_T_c, c_T_d, p_d):
    a_T_d = a_T_b @ b_T_c @ c_T_d
    sequential = transform_points(a_T_b, transform_points(b_T_c, transform_points(c_T_d, p_d)))
    np.testing.assert_allclose(transform_points(a_T_d, p_d), sequential, atol=1e-9)
    # The composition is itself rigid, and its inverse is the reversed chain of inverses.
    check_transform(a_T_d)
    np.testing.assert_allclose(
        invert_transform(a_T_d),
        invert_transform(c_T_d) @ invert_transform(b_T_c) @ invert_transform(a_T_b),
        atol=1e-9,
    )


def test_composition_known_answer():
    # b_T_c: translate by (1, 2, 3). a_T_b: rotate 90 deg about z (x -> y, y -> -x).
    # p_c = (1, 0, 0) -> p_b = (2, 2, 3) -> p_a = (-2, 2, 3).
    a_T_b = make_transform(rotation_about_axis([0, 0, 1], np.pi / 2), [0, 0, 0])
    b_T_c = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    p_a = transform_points(a_T_b @ b_T_c, np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(p_a, [[-2.0, 2.0, 3.0]], atol=1e-12)
    # The other order differs: rotate first (1,0,0) -> (0,1,0), then translate -> (1, 3, 3).
    p_other = transform_points(b_T_c @ a_T_b, np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(p_other, [[1.0, 3.0, 3.0]], atol=1e-12)


def test_transform_points_translation_known_answer():
    m = make_transform(np.eye(3), [10.0, -5.0, 2.5])
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    np.testing.assert_allclose(transform_points(m, pts), [[10.0, -5.0, 2.5], [11.0, -3.0, 5.5]])


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((2, 4)), np.zeros((1, 2, 3))])
def test_transform_points_rejects_bad_shapes(bad):
    with pytest.raises(ValueError, match=r"points_b must have shape \(N, 3\)"):
        transform_points(np.eye(4), bad)
    with pytest.raises(ValueError, match=r"vectors_b must have shape \(N, 3\)"):
        transform_vectors(np.eye(4), bad)


# --- transform_vectors -----------------------------------------------------------------------


@PROPS
@given(rotations, translations, translations, point_sets)
def test_transform_vectors_ignores_translation(r, t1, t2, v):
    out1 = transform_vectors(make_transform(r, t1), v)
    out2 = transform_vectors(make_transform(r, t2), v)
    np.testing.assert_allclose(out1, out2, atol=1e-12)
    np.testing.assert_allclose(out1, v @ r.T, atol=1e-9)
    # A vector is a difference of points: transforming both points and subtracting agrees.
    m = make_transform(r, t1)
    origin = np.zeros((1, 3))
    diff = transform_points(m, v) - transform_points(m, origin)
    np.testing.assert_allclose(out1, diff, atol=1e-9)
    # Rotations keep lengths.
    np.testing.assert_allclose(np.linalg.norm(out1, axis=1), np.linalg.norm(v, axis=1), rtol=1e-12)


def test_transform_vectors_known_answer():
    # 90 deg about z maps (1, 0, 0) -> (0, 1, 0); the translation (100, 100, 100) is ignored.
    m = make_transform(rotation_about_axis([0, 0, 1], np.pi / 2), [100.0, 100.0, 100.0])
    out = transform_vectors(m, [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(out, [[0.0, 1.0, 0.0]], atol=1e-12)


# --- rotation_about_axis ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("axis", "v", "expected"),
    [
        # Right-handed: +90 deg about each axis maps the next axis in the cycle x -> y -> z -> x.
        ([0, 0, 1], [1, 0, 0], [0, 1, 0]),
        ([0, 0, 1], [0, 1, 0], [-1, 0, 0]),
        ([1, 0, 0], [0, 1, 0], [0, 0, 1]),
        ([1, 0, 0], [0, 0, 1], [0, -1, 0]),
        ([0, 1, 0], [0, 0, 1], [1, 0, 0]),
        ([0, 1, 0], [1, 0, 0], [0, 0, -1]),
        # About -z is the opposite sense: x -> -y.
        ([0, 0, -1], [1, 0, 0], [0, -1, 0]),
        # Axis length does not matter.
        ([0, 0, 7.5], [1, 0, 0], [0, 1, 0]),
    ],
)
def test_rotation_90_degrees_known_answers(axis, v, expected):
    r = rotation_about_axis(axis, np.pi / 2)
    np.testing.assert_allclose(r @ np.array(v, float), expected, atol=1e-12)


def test_rotation_about_diagonal_permutes_axes():
    # 120 deg about (1, 1, 1) is the cyclic permutation x -> y -> z -> x.
    r = rotation_about_axis([1, 1, 1], 2 * np.pi / 3)
    expected = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(r, expected, atol=1e-12)


def test_rotation_45_degrees_known_answer():
    # 45 deg about z: (1, 0, 0) -> (cos 45, sin 45, 0) = (sqrt(2)/2, sqrt(2)/2, 0).
    h = np.sqrt(0.5)
    np.testing.assert_allclose(
        rotation_about_axis([0, 0, 1], np.pi / 4) @ [1.0, 0.0, 0.0], [h, h, 0.0], atol=1e-12
    )


@PROPS
@given(axes, angles)
def test_rotation_is_orthonormal_proper_and_fixes_axis(axis, angle):
    r = rotation_about_axis(axis, angle)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    n = axis / np.linalg.norm(axis)
    np.testing.assert_allclose(r @ n, n, atol=1e-12)
    # The rotation angle is recovered from the trace: tr R = 1 + 2 cos(angle).
    assert np.trace(r) == pytest.approx(1 + 2 * np.cos(angle), abs=1e-9)


@PROPS
@given(axes, angles)
def test_rotation_is_right_handed(axis, angle):
    # For a vector u perpendicular to the axis n, R u = cos(a) u + sin(a) (n x u).
    n = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    expected = np.cos(angle) * u + np.sin(angle) * np.cross(n, u)
    np.testing.assert_allclose(rotation_about_axis(axis, angle) @ u, expected, atol=1e-12)


@PROPS
@given(axes, angles, angles)
def test_rotations_about_one_axis_add_angles(axis, a1, a2):
    np.testing.assert_allclose(
        rotation_about_axis(axis, a1) @ rotation_about_axis(axis, a2),
        rotation_about_axis(axis, a1 + a2),
        atol=1e-12,
    )
    np.testing.assert_allclose(
        rotation_about_axis(axis, -a1), rotation_about_axis(axis, a1).T, atol=1e-12
    )


@pytest.mark.parametrize(
    "axis", [[0.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [np.inf, 0.0, 0.0], [1.0, 0.0], [[1, 0, 0]]]
)
def test_rotation_rejects_bad_axis(axis):
    with pytest.raises(ValueError, match=r"axis must be a non-zero finite 3-vector"):
        rotation_about_axis(axis, 0.3)


# --- quaternions -----------------------------------------------------------------------------


def test_quaternion_known_answers():
    # Identity quaternion.
    np.testing.assert_allclose(quaternion_to_matrix([1.0, 0.0, 0.0, 0.0]), np.eye(3), atol=1e-15)
    # 90 deg about z: q = (cos 45, 0, 0, sin 45).
    h = np.sqrt(0.5)
    rz90 = rotation_about_axis([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(quaternion_to_matrix([h, 0.0, 0.0, h]), rz90, atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(rz90), [h, 0.0, 0.0, h], atol=1e-12)
    # 180 deg about x: q = (0, 1, 0, 0) and R = diag(1, -1, -1).
    np.testing.assert_allclose(
        quaternion_to_matrix([0.0, 1.0, 0.0, 0.0]), np.diag([1.0, -1.0, -1.0]), atol=1e-15
    )
    # Not normalised input is normalised first: (2, 0, 0, 0) is the identity.
    np.testing.assert_allclose(quaternion_to_matrix([2.0, 0.0, 0.0, 0.0]), np.eye(3), atol=1e-15)


@PROPS
@given(axes, angles)
def test_quaternion_agrees_with_axis_angle(axis, angle):
    # q = (cos(a/2), sin(a/2) n) is the same right-handed rotation as Rodrigues' formula.
    n = axis / np.linalg.norm(axis)
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * n])
    expected = rotation_about_axis(axis, angle)
    np.testing.assert_allclose(quaternion_to_matrix(q), expected, atol=1e-12)


@PROPS
@given(quaternions)
def test_quaternion_matrix_round_trip(q):
    r = quaternion_to_matrix(q)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    # q and -q are the same rotation.
    np.testing.assert_allclose(quaternion_to_matrix(-q), r, atol=1e-15)
    out = matrix_to_quaternion(r)
    assert out.shape == (4,)
    assert out[0] >= 0.0
    assert np.linalg.norm(out) == pytest.approx(1.0, abs=1e-12)
    unit = q / np.linalg.norm(q)
    if unit[0] < 0:
        unit = -unit
    if unit[0] > 1e-6:
        np.testing.assert_allclose(out, unit, atol=1e-9)
    else:  # w == 0: q and -q both have w >= 0.
        assert np.allclose(out, unit, atol=1e-9) or np.allclose(out, -unit, atol=1e-9)
    np.testing.assert_allclose(quaternion_to_matrix(out), r, atol=1e-12)


@PROPS
@given(rotations)
def test_matrix_quaternion_matrix_round_trip(r):
    q = matrix_to_quaternion(r)
    assert q[0] >= 0.0
    np.testing.assert_allclose(quaternion_to_matrix(q), r, atol=1e-12)


def test_matrix_to_quaternion_negative_w_is_flipped():
    # 270 deg about z has q = (cos 135, 0, 0, sin 135) = (-h, 0, 0, h); the canonical form
    # with w >= 0 is (h, 0, 0, -h), i.e. -90 deg about z.
    h = np.sqrt(0.5)
    q = matrix_to_quaternion(rotation_about_axis([0, 0, 1], 3 * np.pi / 2))
    np.testing.assert_allclose(q, [h, 0.0, 0.0, -h], atol=1e-12)


def test_quaternion_to_matrix_batch_matches_single():
    rng = np.random.default_rng(7)
    qs = rng.normal(size=(5, 4))
    batch = quaternion_to_matrix(qs)
    assert batch.shape == (5, 3, 3)
    for q, r in zip(qs, batch, strict=True):
        np.testing.assert_allclose(r, quaternion_to_matrix(q), atol=1e-15)


@pytest.mark.parametrize("bad", [[1.0, 0.0, 0.0], np.zeros((2, 3))])
def test_quaternion_rejects_bad_shape(bad):
    with pytest.raises(ValueError, match=r"quaternions must have shape \(N, 4\)"):
        quaternion_to_matrix(bad)


@pytest.mark.parametrize("bad", [[0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0], [np.inf, 0, 0, 0]])
def test_quaternion_rejects_zero_or_non_finite(bad):
    with pytest.raises(ValueError, match=r"quaternions must be finite and non-zero"):
        quaternion_to_matrix(bad)


def test_matrix_to_quaternion_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"rotation must have shape \(3, 3\), got \(4, 4\)"):
        matrix_to_quaternion(np.eye(4))


# --- check_transform / make_transform --------------------------------------------------------


@PROPS
@given(transforms)
def test_check_transform_accepts_rigid_and_returns_float64(m):
    out = check_transform(m.tolist())
    assert out.dtype == np.float64
    assert out.shape == (4, 4)
    np.testing.assert_array_equal(out, m)


def test_check_transform_rejects_wrong_shape():
    with pytest.raises(TransformError, match=r"pose must have shape \(4, 4\), got \(3, 4\)"):
        check_transform(np.eye(4)[:3], "pose")


def test_check_transform_rejects_nan():
    m = np.eye(4)
    m[0, 3] = np.nan
    with pytest.raises(TransformError, match=r"transform has non-finite values"):
        check_transform(m)


def test_check_transform_rejects_inf():
    m = np.eye(4)
    m[1, 3] = np.inf
    with pytest.raises(TransformError, match=r"transform has non-finite values"):
        check_transform(m)


def test_check_transform_rejects_bad_last_row():
    m = np.eye(4)
    m[3] = [0.0, 0.0, 0.1, 1.0]
    with pytest.raises(TransformError, match=r"last row must be \[0, 0, 0, 1\]"):
        check_transform(m)


def test_check_transform_rejects_reflection():
    # Orthonormal but det = -1 (a mirror through z = 0).
    m = _rigid(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(TransformError, match=r"rotation block is not a proper rotation"):
        check_transform(m)


def test_check_transform_rejects_non_orthonormal():
    # A 1 % scale: R^T R = 1.0201 I is off the identity by far more than the tolerance.
    m = _rigid(1.01 * np.eye(3), np.zeros(3))
    with pytest.raises(TransformError, match=r"rotation block is not a proper rotation"):
        check_transform(m)


def test_check_transform_rejects_shear():
    r = np.eye(3)
    r[0, 1] = 0.05
    with pytest.raises(TransformError, match=r"rotation block is not a proper rotation"):
        check_transform(_rigid(r, np.zeros(3)))


def test_transform_error_is_a_value_error():
    assert issubclass(TransformError, ValueError)


def test_make_transform_known_answer():
    r = rotation_about_axis([1, 0, 0], np.pi / 2)
    m = make_transform(r, [1.0, 2.0, 3.0])
    assert m.dtype == np.float64
    np.testing.assert_allclose(m[:3, :3], r)
    np.testing.assert_array_equal(m[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(m[3], [0.0, 0.0, 0.0, 1.0])


def test_make_transform_rejects_rotation_shape():
    with pytest.raises(TransformError, match=r"rotation must have shape \(3, 3\), got \(4, 4\)"):
        make_transform(np.eye(4), [0.0, 0.0, 0.0])


def test_make_transform_rejects_translation_shape():
    with pytest.raises(TransformError, match=r"translation_mm must have shape \(3,\), got \(4,\)"):
        make_transform(np.eye(3), [0.0, 0.0, 0.0, 1.0])


def test_make_transform_rejects_reflection():
    with pytest.raises(
        TransformError, match=r"make_transform result rotation block is not a proper rotation"
    ):
        make_transform(np.diag([-1.0, 1.0, 1.0]), [0.0, 0.0, 0.0])


def test_make_transform_rejects_non_orthonormal():
    with pytest.raises(
        TransformError, match=r"make_transform result rotation block is not a proper rotation"
    ):
        make_transform(np.diag([1.0, 2.0, 1.0]), [0.0, 0.0, 0.0])


def test_make_transform_rejects_non_finite_translation():
    with pytest.raises(TransformError, match=r"make_transform result has non-finite values"):
        make_transform(np.eye(3), [0.0, np.nan, 0.0])
