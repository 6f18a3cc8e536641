"""Surfaces from masks: marching cubes on the blurred mask, then Taubin smoothing."""

from __future__ import annotations

import numpy as np
import pytest

from app.pipeline.surface import mesh_from_mask, smooth_surface

SPACING = np.array([0.8, 0.8, 1.0])  # a chest CT's anisotropic voxels


def _grid(shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    ct_T_ijk = np.diag([*SPACING, 1.0])
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    return ijk * SPACING, ct_T_ijk


def _sphere(radius: float = 8.0):
    pts, ct_T_ijk = _grid((30, 30, 24))
    centre = np.array([12.0, 12.1, 11.9])
    return np.linalg.norm(pts - centre, axis=-1) <= radius, ct_T_ijk, centre, radius


def _normal_error_deg(mesh, true_normals: np.ndarray) -> np.ndarray:
    cos = np.clip(np.sum(mesh.vertex_normals * true_normals, axis=1), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def test_taubin_smoothing_brings_a_mask_sphere_closer_to_the_sphere():
    """The voxel relief goes (normals nearer the sphere's), the size stays (no shrinking)."""
    mask, ct_T_ijk, c, r = _sphere()
    raw = mesh_from_mask(mask, ct_T_ijk, smoothing_mm=0.6)
    smooth = mesh_from_mask(mask, ct_T_ijk, smoothing_mm=0.6, taubin_iterations=150)
    np.testing.assert_array_equal(raw.faces, smooth.faces)
    errors = []
    for m in (raw, smooth):
        radial = m.vertices - c
        errors.append(_normal_error_deg(m, radial / np.linalg.norm(radial, axis=1,
                                                                    keepdims=True)))
    assert np.median(errors[1]) < 0.6 * np.median(errors[0])
    r_raw = np.linalg.norm(raw.vertices - c, axis=1)
    r_smooth = np.linalg.norm(smooth.vertices - c, axis=1)
    assert abs(r_smooth.mean() - r) <= abs(r_raw.mean() - r) + 0.02  # Taubin does not shrink
    assert r_smooth.std() < r_raw.std()
    true_volume = 4.0 / 3.0 * np.pi * r ** 3
    assert abs(smooth.volume / true_volume - 1.0) < 0.02
    assert smooth.is_watertight


def test_taubin_smoothing_removes_the_terraces_of_a_tilted_tube():
    """A tube crossing the voxel grid obliquely (the trachea, the main bronchi) gets terraces
    from the grid: rings under the endoscope's light. Smoothing evens the distance to the axis
    and keeps its mean."""
    pts, ct_T_ijk = _grid((34, 34, 40))
    origin = np.array([13.0, 13.0, 20.0])
    axis = np.array([np.sin(0.3), 0.1, np.cos(0.3)])
    axis /= np.linalg.norm(axis)
    radius = 6.3

    def distance_to_axis(p):
        d = p - origin
        return np.linalg.norm(d - np.outer(d @ axis, axis) if d.ndim == 2
                              else d - (d @ axis)[..., None] * axis, axis=-1)

    mask = distance_to_axis(pts) <= radius
    mask[..., :2] = mask[..., -2:] = False  # closed ends
    raw = mesh_from_mask(mask, ct_T_ijk, smoothing_mm=0.6)
    smooth = mesh_from_mask(mask, ct_T_ijk, smoothing_mm=0.6, taubin_iterations=150)
    spread = []
    for m in (raw, smooth):
        v = np.asarray(m.vertices)
        mid = np.abs((v - origin) @ axis) < 8.0  # away from the caps
        rho = distance_to_axis(v[mid])
        spread.append(np.std(rho))
        assert abs(np.mean(rho) - radius) < 0.25
    assert spread[1] < 0.7 * spread[0]


def test_smooth_surface_copies_and_checks_its_argument():
    mask, ct_T_ijk, _, _ = _sphere(5.0)
    raw = mesh_from_mask(mask, ct_T_ijk)
    same = smooth_surface(raw, 0)
    assert same is not raw
    np.testing.assert_array_equal(same.vertices, raw.vertices)
    moved = smooth_surface(raw, 10)
    assert not np.allclose(moved.vertices, raw.vertices)
    np.testing.assert_array_equal(np.asarray(raw.vertices), np.asarray(same.vertices))
    with pytest.raises(ValueError, match="iterations"):
        smooth_surface(raw, -1)
