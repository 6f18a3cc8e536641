"""The endoluminal renderer on shapes with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from app.pipeline.render import CameraModel, EndoscopeRenderer, label_faces_by_branch

R_MM, LENGTH_MM = 5.0, 60.0


def _tube():
    """A closed cylinder of radius 5 mm along +z from z=0 to z=60 (LPS mm)."""
    mesh = trimesh.creation.cylinder(radius=R_MM, height=LENGTH_MM, sections=256)
    mesh.apply_translation([0.0, 0.0, LENGTH_MM / 2])
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=2.0)
    return trimesh.Trimesh(v, f)


def _pose(position, forward, down=(0.0, 1.0, 0.0)):
    z = np.asarray(forward, dtype=float)
    z /= np.linalg.norm(z)
    y = np.asarray(down, dtype=float) - np.dot(down, z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    t = np.eye(4)
    t[:3, :3] = np.stack([x, y, z], axis=1)
    t[:3, 3] = position
    return t


@pytest.fixture(scope="module")
def tube_view():
    mesh = _tube()
    cam = CameraModel(129, 129, math.radians(60))  # odd size: a pixel on the optical axis
    r = EndoscopeRenderer(mesh.vertices, mesh.faces, camera=cam)
    return cam, r.render(_pose([0.0, 0.0, 10.0], [0.0, 0.0, 1.0]))


def test_depth_on_the_axis_is_the_distance_to_the_far_cap(tube_view):
    cam, res = tube_view
    c = cam.width // 2
    assert res.depth_mm[c, c] == pytest.approx(LENGTH_MM - 10.0, abs=1e-3)


def test_depth_off_axis_matches_the_wall(tube_view):
    cam, res = tube_view
    c = cam.width // 2
    # the ray through pixel (c, c + n) leaves the axis at angle atan(n / fx); it meets the wall
    # r = 5 mm at z = r / tan(angle) (linear depth), unless the cap comes first
    for n in (30, 50, 64):
        z = R_MM / (n / cam.fx)
        expected = min(z, LENGTH_MM - 10.0)
        assert res.depth_mm[c, c + n] == pytest.approx(expected, rel=2e-3)


def test_image_is_centred_and_symmetric(tube_view):
    _, res = tube_view
    grey = res.rgb.astype(float).mean(axis=2)
    np.testing.assert_allclose(grey, grey[:, ::-1], atol=3.0)
    np.testing.assert_allclose(grey, grey[::-1, :], atol=3.0)
    np.testing.assert_allclose(grey, grey.T, atol=3.0)
    # the far cap is darker than the near wall (inverse-square falloff)
    c = grey.shape[0] // 2
    assert grey[c, c] < grey[c, 0]


def test_image_axes_follow_opencv():
    # a small box to the camera's right (+x) and one below (+y); camera at the origin looking +z
    right = trimesh.creation.box(extents=[2, 2, 2])
    right.apply_translation([6.0, 0.0, 20.0])
    below = trimesh.creation.box(extents=[2, 2, 2])
    below.apply_translation([0.0, 6.0, 20.0])
    mesh = trimesh.util.concatenate([right, below])
    ids = np.repeat([7, 9], [len(right.faces), len(below.faces)])
    cam = CameraModel(64, 48, math.radians(60))
    res = EndoscopeRenderer(mesh.vertices, mesh.faces, face_branch_ids=ids,
                            camera=cam).render(np.eye(4))
    rows, cols = np.nonzero(res.branch_id == 7)
    assert cols.min() > cam.width / 2 and abs(rows.mean() - (cam.height - 1) / 2) < 1
    rows, cols = np.nonzero(res.branch_id == 9)
    assert rows.min() > cam.height / 2 and abs(cols.mean() - (cam.width - 1) / 2) < 1
    assert np.all(np.isinf(res.depth_mm[res.branch_id == -1]))


def test_branch_ids_match_the_mesh():
    # two tubes: branch 0 along +z to z=30, branch 1 continuing to z=60; faces labelled by the
    # nearest centerline; looking down the axis the centre pixel sees branch 1's far cap and the
    # border pixels see branch 0's wall
    from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline

    pts0 = resample_polyline(np.array([[0, 0, 0.0], [0, 0, 30.0]]), 0.5)
    pts1 = resample_polyline(np.array([[0, 0, 30.0], [0, 0, 60.0]]), 0.5)
    tree = AirwayTree((
        Branch(0, None, (1,), 0, "Trachea", pts0, polyline_tangents(pts0), np.full(len(pts0), 5.0)),
        Branch(1, 0, (), 1, None, pts1, polyline_tangents(pts1), np.full(len(pts1), 5.0)),
    ))
    mesh = _tube()
    ids = label_faces_by_branch(mesh.vertices, mesh.faces, tree)
    cam = CameraModel(65, 65, math.radians(90))
    res = EndoscopeRenderer(mesh.vertices, mesh.faces, face_branch_ids=ids,
                            camera=cam).render(_pose([0.0, 0.0, 5.0], [0.0, 0.0, 1.0]))
    assert res.branch_id[32, 32] == 1
    assert res.branch_id[32, 0] == 0 and res.branch_id[0, 32] == 0
    # a pixel's id agrees with where its hit lies: depth beyond 30 - 5 = 25 mm is branch 1
    hit = res.branch_id >= 0
    far = res.depth_mm > 25.5
    near = res.depth_mm < 24.5
    assert np.all(res.branch_id[hit & far] == 1) and np.all(res.branch_id[hit & near] == 0)


def test_bad_inputs_are_refused():
    mesh = _tube()
    with pytest.raises(ValueError, match="faces"):
        EndoscopeRenderer(mesh.vertices, np.zeros((0, 3), dtype=int))
    with pytest.raises(ValueError, match="face_branch_ids"):
        EndoscopeRenderer(mesh.vertices, mesh.faces, face_branch_ids=np.zeros(3))
    r = EndoscopeRenderer(mesh.vertices, mesh.faces, camera=CameraModel(8, 8))
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="ct_T_cam"):
        r.render(bad)
    with pytest.raises(ValueError, match="fov_rad"):
        CameraModel(fov_rad=4.0)


@pytest.mark.parametrize("smooth", [True, False])
def test_smooth_shading_interpolates_the_surface_normal(smooth):
    # an octagonal prism: its flat faces are 22.5 deg off the round tube's normal at their edges
    mesh = trimesh.creation.cylinder(radius=R_MM, height=LENGTH_MM, sections=8)
    mesh.apply_translation([0.0, 0.0, LENGTH_MM / 2])
    cam = CameraModel(65, 65, math.radians(90))
    r = EndoscopeRenderer(mesh.vertices, mesh.faces, camera=cam, smooth=smooth)
    dist, prim, normals, dirs = r.cast(_pose([0.0, 0.0, 20.0], [0.0, 0.0, 1.0]))
    points = np.array([0.0, 0.0, 20.0]) + dist[:, None] * dirs
    wall = (prim >= 0) & (points[:, 2] > 25.0) & (points[:, 2] < 50.0)  # away from the caps
    radial = points[wall] * [1.0, 1.0, 0.0]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    n = normals[wall]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    err = np.degrees(np.arccos(np.clip(np.abs((n * radial).sum(axis=1)), 0.0, 1.0)))
    if smooth:
        assert err.mean() < 3.0 and err.max() < 6.0, (err.mean(), err.max())
    else:  # the faces' own normals
        assert err.mean() > 8.0 and err.max() > 20.0, (err.mean(), err.max())
