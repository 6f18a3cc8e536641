"""Tests of ``app.pipeline.sdf``: exact signed distance to round cones (negative inside, mm)."""

from __future__ import annotations

import numpy as np
import pytest

from app.pipeline.sdf import RoundCone, round_cone_sdf, union_sdf


def brute_force_sdf(points: np.ndarray, cone: RoundCone, n: int = 2001) -> np.ndarray:
    """Signed distance to the union of spheres c(t) = a + t (b - a), r(t) = r_a + t (r_b - r_a).

    f(t) = |p - c(t)| - r(t) is convex in t (a norm of an affine map minus an affine map), so
    the true minimum lies within one grid step of the best of ``n`` samples; a second grid of
    ``n`` samples over that bracket then pins it down to (2 / n**2) * |b - a| in t, far below
    1e-3 mm. For a round cone (the convex hull of its end balls, whose medial axis is the
    segment) min_t f(t) is the exact signed distance inside as well as outside.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    a, b = np.asarray(cone.a, float), np.asarray(cone.b, float)

    def f(t):  # t: (N, M)
        c = a + t[..., None] * (b - a)
        return np.linalg.norm(p[:, None, :] - c, axis=-1) - (cone.r_a + t * (cone.r_b - cone.r_a))

    coarse = np.broadcast_to(np.linspace(0.0, 1.0, n), (len(p), n))
    best = coarse[np.arange(len(p)), np.argmin(f(coarse), axis=1)]
    h = 1.0 / (n - 1)
    lo, hi = np.clip(best - h, 0, 1), np.clip(best + h, 0, 1)
    fine = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, n)
    return f(fine).min(axis=1)


def _points_around(cone: RoundCone, rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform points in the cone's bounding box plus 3 mm, and points close to its surface."""
    lo, hi = cone.bounds(3.0)
    box = rng.uniform(lo, hi, size=(n, 3))
    a, b = np.asarray(cone.a, float), np.asarray(cone.b, float)
    t = rng.uniform(-0.1, 1.1, size=n)
    axis_pts = a + t[:, None] * (b - a)
    offset = rng.normal(size=(n, 3))
    offset *= (max(cone.r_a, cone.r_b) * rng.uniform(0.5, 1.5, size=n)
               / np.linalg.norm(offset, axis=1))[:, None]
    return np.concatenate([box, axis_pts + offset])


CONES = {
    "tapering": RoundCone((1.0, -2.0, 3.0), (8.0, 4.0, -6.0), 3.0, 1.0),  # r_a > r_b
    "widening": RoundCone((-5.0, 0.0, 0.0), (5.0, 2.0, 1.0), 0.5, 2.5),  # r_a < r_b
    "capsule": RoundCone((0.0, 0.0, 0.0), (0.0, 6.0, 6.0), 1.5, 1.5),  # r_a == r_b
    "steep": RoundCone((0.0, 0.0, 0.0), (0.0, 0.0, 3.0), 4.0, 1.5),  # |r_a - r_b| near length
}


@pytest.mark.parametrize("name", sorted(CONES))
def test_matches_union_of_spheres(name, rng):
    cone = CONES[name]
    pts = _points_around(cone, rng, 600)
    exact = round_cone_sdf(pts, cone)
    brute = brute_force_sdf(pts, cone)
    assert np.max(np.abs(exact - brute)) < 1e-3
    # Both signs were exercised.
    assert np.sum(brute < -0.1) > 50 and np.sum(brute > 0.1) > 50


@pytest.mark.parametrize("name", sorted(CONES))
def test_sign_is_negative_inside(name, rng):
    cone = CONES[name]
    pts = _points_around(cone, rng, 400)
    a, b = np.asarray(cone.a, float), np.asarray(cone.b, float)
    t = np.linspace(0.0, 1.0, 4001)
    centres = a + t[:, None] * (b - a)
    radii = cone.r_a + t * (cone.r_b - cone.r_a)
    # Inside iff some sphere of the sweep holds the point (the grid of 4001 spheres can miss
    # only a sliver near the surface, so those points are left out).
    margin = np.min(np.linalg.norm(pts[:, None] - centres[None], axis=2) - radii[None], axis=1)
    d = round_cone_sdf(pts, cone)
    clear = np.abs(margin) > 1e-2
    assert np.all((d[clear] < 0) == (margin[clear] < 0))
    # Every axis point is inside, by at least the smaller radius.
    np.testing.assert_array_less(round_cone_sdf(centres, cone), -min(cone.r_a, cone.r_b) + 1e-9)


# Cone along +z from the origin, length 10, radii 2 -> 1. Its lateral surface is tangent to
# both end spheres; the half-angle phi has sin(phi) = (r_a - r_b) / L = 0.1, the outward
# normal is n = (cos phi, 0, sin phi) in the xz plane, and the lateral line is {q: q.n = 2}
# (tangent to the radius-2 sphere at the origin) between tangent points at z = 2 sin(phi) = 0.2
# and z = 10 + 1 * sin(phi) = 10.1.
TAPER = RoundCone((0.0, 0.0, 0.0), (0.0, 0.0, 10.0), 2.0, 1.0)
COS_PHI = np.sqrt(1 - 0.1**2)


@pytest.mark.parametrize(
    ("point", "expected"),
    [
        ((0, 0, 0), -2.0),  # centre of the big end sphere: depth r_a
        ((0, 0, 10), -1.0),  # centre of the small end sphere: depth r_b
        ((0, 0, 5), -1.5),  # on the axis, depth is the swept radius 2 - 5/10
        ((0, 0, 2.5), -1.75),  # 2 - 2.5/10
        ((0, 0, 13), 2.0),  # 3 mm past b on the axis: 3 - r_b
        ((0, 0, -4), 2.0),  # 4 mm behind a on the axis: 4 - r_a
        ((2, 0, 0), 0.0),  # on the big sphere below its tangent circle (z = 0 < 0.2)
        ((0, -1, 10.5), 0.5 * np.sqrt(5) - 1),  # beyond b's tangent circle: |p - b| - r_b
        ((5, 0, 0), 3.0),  # foot of the normal to the side falls below z = 0.2: |p| - r_a
        ((5, 0, 5), 5 * COS_PHI + 5 * 0.1 - 2),  # beside the cone: p.n - 2, foot at z ~ 4.65
        ((0, 7, 5), 7 * COS_PHI + 5 * 0.1 - 2),  # same by symmetry about the axis
        ((0.5, 0, 5), 0.5 * COS_PHI + 0.5 - 2),  # inside, nearest the side: p.n - 2 < 0
    ],
)
def test_known_answers(point, expected):
    assert round_cone_sdf(np.array([point], float), TAPER)[0] == pytest.approx(expected, abs=1e-9)


def test_docstring_example():
    out = round_cone_sdf(np.array([[0, 0, 0], [5, 0, 0], [0, 0, 13]]), TAPER)
    np.testing.assert_allclose(out, [-2.0, 3.0, 2.0], atol=1e-9)


def test_capsule_is_distance_to_segment_minus_radius(rng):
    a, b, r = np.array([1.0, 2.0, 3.0]), np.array([-4.0, 6.0, 0.5]), 1.25
    cone = RoundCone(tuple(a), tuple(b), r, r)
    pts = rng.uniform(-10, 10, size=(500, 3))
    t = np.clip((pts - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    expected = np.linalg.norm(pts - (a + t[:, None] * (b - a)), axis=1) - r
    np.testing.assert_allclose(round_cone_sdf(pts, cone), expected, atol=1e-9)


def test_swapping_ends_gives_same_distance(rng):
    cone = CONES["tapering"]
    flipped = RoundCone(cone.b, cone.a, cone.r_b, cone.r_a)
    pts = _points_around(cone, rng, 300)
    np.testing.assert_allclose(round_cone_sdf(pts, flipped), round_cone_sdf(pts, cone), atol=1e-9)


def test_rigid_motion_invariance(rng):
    # Rotating and translating points and cone together leaves distances unchanged.
    from app.pipeline.transforms import rotation_about_axis

    rot = rotation_about_axis([0.3, -1.0, 0.5], 1.1)
    shift = np.array([10.0, -20.0, 5.0])
    a, b = rot @ np.array(TAPER.a) + shift, rot @ np.array(TAPER.b) + shift
    moved = RoundCone(tuple(a), tuple(b), TAPER.r_a, TAPER.r_b)
    pts = _points_around(TAPER, rng, 300)
    np.testing.assert_allclose(
        round_cone_sdf(pts @ rot.T + shift, moved), round_cone_sdf(pts, TAPER), atol=1e-9
    )


def test_accepts_any_leading_shape():
    grid = np.stack(np.meshgrid(np.arange(4.0), np.arange(5.0), [5.0], indexing="ij"), axis=-1)
    grid = grid[:, :, 0, :]  # (4, 5, 3)
    out = round_cone_sdf(grid, TAPER)
    assert out.shape == (4, 5)
    np.testing.assert_allclose(out.ravel(), round_cone_sdf(grid.reshape(-1, 3), TAPER))
    assert out[0, 0] == pytest.approx(-1.5)  # (0, 0, 5) on the axis


@pytest.mark.parametrize(("r_a", "r_b"), [(2.0, 2.0), (2.0, 3.0), (3.0, 2.0)])
def test_zero_length_cone_is_sphere_of_larger_radius(r_a, r_b, rng):
    # Both end spheres share the centre; the union is the bigger one.
    centre = np.array([1.0, -2.0, 0.5])
    cone = RoundCone(tuple(centre), tuple(centre), r_a, r_b)
    pts = rng.uniform(-6, 6, size=(200, 3))
    expected = np.linalg.norm(pts - centre, axis=1) - max(r_a, r_b)
    np.testing.assert_allclose(round_cone_sdf(pts, cone), expected, atol=1e-12)
    assert round_cone_sdf(centre[None], cone)[0] == pytest.approx(-max(r_a, r_b))


@pytest.mark.parametrize(
    ("length", "r_a", "r_b"), [(1.0, 3.0, 1.0), (1e-6, 2.0, 3.0), (2.0, 1.0, 3.0)]
)
def test_one_end_sphere_inside_the_other(length, r_a, r_b, rng):
    # |r_a - r_b| >= |b - a|: the smaller end sphere lies inside the larger, so the union of the
    # sweep is the larger sphere alone. Near-zero lengths must agree with the zero-length case.
    a = np.array([0.0, 0.0, 0.0])
    b = np.array([0.0, 0.0, length])
    cone = RoundCone(tuple(a), tuple(b), r_a, r_b)
    big = a if r_a >= r_b else b
    pts = np.concatenate([rng.uniform(-5, 5, size=(200, 3)), a[None], b[None]])
    expected = np.linalg.norm(pts - big, axis=1) - max(r_a, r_b)
    d = round_cone_sdf(pts, cone)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(d, expected, atol=1e-9)
    np.testing.assert_allclose(d, brute_force_sdf(pts, cone), atol=1e-3)


# --- union_sdf ------------------------------------------------------------------------------


def test_union_is_minimum_over_cones(rng):
    cones = list(CONES.values())
    pts = rng.uniform(-8, 10, size=(500, 3))
    expected = np.min(np.stack([round_cone_sdf(pts, c) for c in cones]), axis=0)
    out = union_sdf(pts, cones)
    assert out.shape == (500,)
    np.testing.assert_array_equal(out, expected)
    # Each cone wins somewhere, so the minimum really mixes them.
    winners = np.argmin(np.stack([round_cone_sdf(pts, c) for c in cones]), axis=0)
    assert set(winners.tolist()) == set(range(len(cones)))


def test_union_known_answer():
    # Two unit capsules along x at y = 0 and y = 10; the midpoint (0, 5, 0) is 5 - 1 = 4 from
    # both, and (0, 1, 0) is on the first one's surface.
    cones = [
        RoundCone((-5, 0, 0), (5, 0, 0), 1.0, 1.0),
        RoundCone((-5, 10, 0), (5, 10, 0), 1.0, 1.0),
    ]
    out = union_sdf(np.array([[0, 5, 0], [0, 1, 0], [0, 10, 0], [0, 0.5, 0]], float), cones)
    np.testing.assert_allclose(out, [4.0, 0.0, -1.0, -0.5], atol=1e-12)


def test_union_of_nothing_is_infinite_and_single_point_reshaped():
    assert np.all(np.isinf(union_sdf(np.zeros((3, 3)), [])))
    out = union_sdf([0.0, 0.0, 5.0], [TAPER])
    assert out.shape == (1,)
    assert out[0] == pytest.approx(-1.5)


# --- RoundCone ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CONES))
def test_list_round_trip(name):
    cone = CONES[name]
    v = cone.to_list()
    assert v == [*cone.a, *cone.b, cone.r_a, cone.r_b]
    assert len(v) == 8
    back = RoundCone.from_list(v)
    assert back == cone
    assert isinstance(back.a, tuple) and isinstance(back.b, tuple)


def test_from_list_known_answer():
    c = RoundCone.from_list([1, 2, 3, 4, 5, 6, 7, 8])
    assert c.a == (1, 2, 3) and c.b == (4, 5, 6) and (c.r_a, c.r_b) == (7.0, 8.0)


@pytest.mark.parametrize("v", [[], [1.0] * 7, [1.0] * 9])
def test_from_list_rejects_wrong_length(v):
    with pytest.raises(ValueError, match=rf"a round cone needs 8 numbers, got {len(v)}"):
        RoundCone.from_list(v)


def test_bounds_known_answer():
    lo, hi = TAPER.bounds()
    np.testing.assert_allclose(lo, [-2, -2, -2])  # a - max(r)
    np.testing.assert_allclose(hi, [2, 2, 12])  # b + max(r)
    lo, hi = TAPER.bounds(margin_mm=1.5)
    np.testing.assert_allclose(lo, [-3.5, -3.5, -3.5])
    np.testing.assert_allclose(hi, [3.5, 3.5, 13.5])


@pytest.mark.parametrize("name", sorted(CONES))
@pytest.mark.parametrize("margin", [0.0, 2.0])
def test_bounds_contain_the_cone(name, margin, rng):
    cone = CONES[name]
    lo, hi = cone.bounds(margin)
    # Sample a box far larger than the bounds; every point within `margin` of the cone
    # (sdf <= margin) must be inside the box.
    big_lo, big_hi = cone.bounds(margin + 5.0)
    pts = rng.uniform(big_lo, big_hi, size=(20000, 3))
    near = round_cone_sdf(pts, cone) <= margin
    assert near.sum() > 100
    assert np.all(pts[near] >= lo - 1e-9) and np.all(pts[near] <= hi + 1e-9)
    # And the extreme points of the end spheres along each axis lie in the box.
    for centre, r in ((cone.a, cone.r_a), (cone.b, cone.r_b)):
        for k in range(3):
            for s in (-1, 1):
                p = np.array(centre, float)
                p[k] += s * (r + margin)
                assert np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9)


def test_scaled():
    c = TAPER.scaled(1.5)
    assert (c.a, c.b, c.r_a, c.r_b) == (TAPER.a, TAPER.b, 3.0, 1.5)
    assert round_cone_sdf(np.array([[0.0, 0.0, 0.0]]), c)[0] == pytest.approx(-3.0)
