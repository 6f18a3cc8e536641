"""AMAPT data: tube-model scenes rebuilt from a plan's centerline tree."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline
from app.pipeline.amapt._dataset_tubes import TubeConfig, draw_tube_mesh, tree_cones
from app.pipeline.amapt.dataset import (
    AppearanceConfig,
    DatasetConfig,
    FrameGenerator,
    LumenScene,
    ShapeConfig,
    mesh_signed_distance,
    scene_base,
)
from app.pipeline.phantom import cones_mesh
from app.pipeline.render import CameraModel
from app.pipeline.sdf import RoundCone, union_sdf


def _y_tree(radii=(5.0, 3.0, 3.0)) -> AirwayTree:
    """Trachea 0 along +z to z = 30, daughters 1 and 2 leaving at +-30 deg, 20 mm long."""
    s, c = math.sin(math.radians(30)), math.cos(math.radians(30))
    end = np.array([0.0, 0.0, 30.0])
    segs = [(np.zeros(3), end), (end, end + [20 * s, 0, 20 * c]), (end, end + [-20 * s, 0, 20 * c])]
    out = []
    for i, ((a, b), r) in enumerate(zip(segs, radii, strict=True)):
        pts = resample_polyline(np.array([a, b]), 0.5)
        out.append(Branch(i, None if i == 0 else 0, (1, 2) if i == 0 else (), min(i, 1), None,
                          pts, polyline_tangents(pts), np.full(len(pts), float(r))))
    return AirwayTree(tuple(out))


def _exact_y(radii=(5.0, 3.0, 3.0)) -> list[RoundCone]:
    t = _y_tree(radii)
    return [RoundCone(tuple(b.points[0]), tuple(b.points[-1]), r, r)
            for b, r in zip(t.branches, radii, strict=True)]


def test_a_tube_model_is_the_union_of_the_trees_tubes_carina_crease_included():
    """On a tree of constant radii the tube model is the exact union of its branches' tubes,
    the crease between the daughters included (what a segmentation rounds off), and every
    centerline point lies inside it a radius from the wall."""
    tree = _y_tree()
    mesh = cones_mesh(tree_cones(tree, spacing_mm=1.5, smoothing_mm=4.0), 0.5)
    assert mesh.is_watertight
    exact = _exact_y()
    off = np.abs(union_sdf(mesh.vertices, exact))
    assert np.percentile(off, 99) < 0.1  # mm
    crease = np.array([0.0, 0.0, 30.0 + 3.0 / math.sin(math.radians(30))])  # where the walls meet
    assert abs(union_sdf(crease[None], exact)[0]) < 1e-9
    assert np.linalg.norm(mesh.vertices - crease, axis=1).min() < 0.5
    sdf = mesh_signed_distance(mesh.vertices, mesh.faces)
    for b in tree.branches:
        inner = b.points[8:-8]  # away from the caps and the junction
        np.testing.assert_allclose(sdf(inner), -b.radii[8:-8], atol=0.1)


def test_tube_radii_are_filtered_smoothed_and_scaled_per_branch():
    """A distance-transform radius jumps by a voxel: a 5-point median takes a one-point spike
    out, a Gaussian smooths a step, and each branch's factor multiplies its radii."""
    tree = _y_tree()
    b0 = tree.branches[0]
    radii = np.full(len(b0.points), 5.0)
    radii[20] = 9.0  # a spike
    radii[40:] = 6.0  # a step
    spiky = AirwayTree((replace(b0, radii=radii), *tree.branches[1:]))
    trachea = [c for c in tree_cones(spiky, spacing_mm=0.5) if c.a[2] < 29.9]
    assert max(c.r_a for c in trachea) == pytest.approx(6.0)  # the spike is gone, the step not
    steps = np.abs(np.diff([c.r_a for c in trachea]))
    smooth = [c for c in tree_cones(spiky, spacing_mm=0.5, smoothing_mm=3.0) if c.a[2] < 29.9]
    assert np.abs(np.diff([c.r_a for c in smooth])).max() < 0.3 * steps.max()
    scaled = tree_cones(tree, spacing_mm=2.0, radius_factors=np.array([1.0, 1.2, 0.5]))
    ends = {round(c.b[0], 6): c.r_b for c in scaled if abs(c.b[2] - 47.320508) < 1e-3}
    assert sorted(ends.values()) == pytest.approx([3.0 * 0.5, 3.0 * 1.2])
    with pytest.raises(ValueError, match="spacing_mm"):
        tree_cones(tree, spacing_mm=0.0)


def test_a_wall_offset_widens_every_tube_after_its_factor():
    """The offset is added to every radius after the branch's factor (a segmentation short of
    the wall by a fraction of a voxel everywhere), and a tube model drawn with an offset of
    0.5 mm has its axis 0.5 mm deeper inside than the same draw without; a negative offset is
    refused."""
    tree = _y_tree()
    wide = tree_cones(tree, spacing_mm=2.0, radius_factors=np.array([1.0, 1.2, 0.5]),
                      radius_offset_mm=0.5)
    ends = {round(c.b[0], 6): c.r_b for c in wide if abs(c.b[2] - 47.320508) < 1e-3}
    assert sorted(ends.values()) == pytest.approx([3.0 * 0.5 + 0.5, 3.0 * 1.2 + 0.5])
    base = dict(radius_factor=(1.0, 1.0), spacing_mm=(1.0, 1.0), radius_smoothing_mm=(2.0, 2.0),
                step_mm=(0.4, 0.4))
    axis = np.concatenate([br.points[8:-8] for br in tree.branches])
    depth = {}
    for off in (0.0, 0.5):
        m = draw_tube_mesh(np.random.default_rng(3), tree,
                           TubeConfig(wall_offset_mm=(off, off), **base))
        depth[off] = -mesh_signed_distance(m.vertices, m.faces)(axis)
    np.testing.assert_allclose(depth[0.5] - depth[0.0], 0.5, atol=0.1)
    with pytest.raises(ValueError, match="wall_offset_mm"):
        TubeConfig(wall_offset_mm=(-0.1, 0.5))


def test_drawn_tube_models_differ_from_copy_to_copy_and_hold_the_tree():
    tree = _y_tree()
    cfg = TubeConfig()
    a = draw_tube_mesh(np.random.default_rng(1), tree, cfg)
    b = draw_tube_mesh(np.random.default_rng(2), tree, cfg)
    again = draw_tube_mesh(np.random.default_rng(1), tree, cfg)
    np.testing.assert_array_equal(a.vertices, again.vertices)
    assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)
    for m in (a, b):
        assert m.is_watertight
        axis = np.concatenate([br.points[4:-4] for br in tree.branches])
        assert mesh_signed_distance(m.vertices, m.faces)(axis).max() < -2.0
    for bad in (dict(fraction=1.5), dict(spacing_mm=(2.0, 1.0)), dict(step_mm=(0.0, 1.0)),
                dict(radius_factor=(-1.0, 1.0)), dict(radius_smoothing_mm=(3.0, 2.0))):
        with pytest.raises(ValueError):
            TubeConfig(**bad)


def test_a_share_of_the_reshaped_copies_starts_from_a_tube_model():
    """``tubes.fraction`` of the copies start from a tube model of the plan's tree (same tree,
    its own mesh); none with 0 or with reshaping off; frames of a tube copy are labelled."""
    tree = _y_tree()
    plan_mesh = cones_mesh(tuple(_exact_y()), 0.7)
    scene = LumenScene(tree, np.asarray(plan_mesh.vertices), np.asarray(plan_mesh.faces), "y")
    half = ShapeConfig()
    bases = [scene_base(scene, half, 3, k) for k in range(24)]
    tubes = [b for b in bases if b.faces is not scene.faces]
    assert 6 <= len(tubes) <= 18
    assert all(b.tree is tree and len(b.faces) != len(scene.faces) for b in tubes)
    never = replace(half, tubes=TubeConfig(fraction=0.0), wall_offset_mm=(0.0, 0.0))
    assert all(scene_base(scene, never, 3, k) is scene for k in range(24))
    assert scene_base(scene, ShapeConfig(enabled=False, tubes=TubeConfig(fraction=1.0)), 3, 0) \
        is scene
    cfg = DatasetConfig(camera=CameraModel(32, 24, math.radians(60)), frames_per_shard=3,
                        appearance=AppearanceConfig(enabled=False),
                        shape=ShapeConfig(frames_per_shape=2, tubes=TubeConfig(fraction=1.0)))
    gen = FrameGenerator(scene, cfg)
    frames = [gen.frame(5, k) for k in range(4)]
    assert all(fr.labels.is_vis[:3].any() for fr in frames)
    assert all(fr.branch_id_at_center in (-1, 0, 1, 2) for fr in frames)
    assert any(fr.branch_id_at_center >= 0 for fr in frames)
