"""AMAPT data: tube-model scenes rebuilt from a plan's centerline tree."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline
from app.pipeline.amapt._dataset_tubes import (
    TubeConfig,
    draw_tube_mesh,
    grown_airways,
    pruned_subtrees,
    tree_cones,
)
from app.pipeline.amapt.dataset import (
    AppearanceConfig,
    DatasetConfig,
    FrameGenerator,
    LabelMaker,
    LumenScene,
    PoseConfig,
    ShapeConfig,
    branch_weights,
    camera_pose,
    mesh_signed_distance,
    scene_base,
)
from app.pipeline.phantom import cones_mesh
from app.pipeline.render import CameraModel, EndoscopeRenderer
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
        m, _ = draw_tube_mesh(np.random.default_rng(3), tree,
                              TubeConfig(wall_offset_mm=(off, off), **base))
        depth[off] = -mesh_signed_distance(m.vertices, m.faces)(axis)
    np.testing.assert_allclose(depth[0.5] - depth[0.0], 0.5, atol=0.1)
    with pytest.raises(ValueError, match="wall_offset_mm"):
        TubeConfig(wall_offset_mm=(-0.1, 0.5))


def test_drawn_tube_models_differ_from_copy_to_copy_and_hold_the_tree():
    tree = _y_tree()
    cfg = TubeConfig()
    (a, gone), (b, _) = (draw_tube_mesh(np.random.default_rng(k), tree, cfg) for k in (1, 2))
    again, _ = draw_tube_mesh(np.random.default_rng(1), tree, cfg)
    assert gone == frozenset()  # nothing left out by default
    np.testing.assert_array_equal(a.vertices, again.vertices)
    assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)
    for m in (a, b):
        assert m.is_watertight
        axis = np.concatenate([br.points[4:-4] for br in tree.branches])
        assert mesh_signed_distance(m.vertices, m.faces)(axis).max() < -2.0
    for bad in (dict(fraction=1.5), dict(spacing_mm=(2.0, 1.0)), dict(step_mm=(0.0, 1.0)),
                dict(radius_factor=(-1.0, 1.0)), dict(radius_smoothing_mm=(3.0, 2.0)),
                dict(prune_probability=1.5), dict(prune_from_generation=0)):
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


def test_pruning_leaves_out_whole_subtrees_from_the_given_generation_on():
    # a binary tree of generations 0-4, breadth first: branch k's children are 2k+1 and 2k+2
    n = 31
    gen = [int(math.log2(k + 1)) for k in range(n)]
    tree = type("T", (), {"branches": [
        type("B", (), {"id": k, "parent_id": None if k == 0 else (k - 1) // 2,
                       "generation": gen[k]})() for k in range(n)]})()
    assert pruned_subtrees(np.random.default_rng(0), tree, 0.0, 2) == frozenset()
    assert pruned_subtrees(np.random.default_rng(0), tree, 1.0, 2) == frozenset(
        k for k in range(n) if gen[k] >= 2)
    sizes = set()
    for seed in range(40):
        gone = pruned_subtrees(np.random.default_rng(seed), tree, 0.5, 3)
        assert all(gen[k] >= 3 for k in gone)
        assert all(c in gone for k in gone for c in (2 * k + 1, 2 * k + 2) if c < n)
        sizes.add(len(gone))
    assert len(sizes) > 3  # the draws differ


def test_a_pruned_tube_model_lacks_its_left_out_branches_and_its_frames_never_show_them():
    tree = _y_tree()
    cfg = TubeConfig(prune_probability=1.0, prune_from_generation=1, step_mm=(0.5, 0.5))
    mesh, gone = draw_tube_mesh(np.random.default_rng(0), tree, cfg)
    assert gone == frozenset({1, 2})
    sdf = mesh_signed_distance(mesh.vertices, mesh.faces)
    assert sdf(tree.branches[0].points[2:-12]).max() < -2.0  # the trachea is built
    assert sdf(np.array([tree.branches[1].points[-1], tree.branches[2].points[-1]])).min() > 5.0
    # looking down the trachea at the carina: the daughters are seen unless left out
    camera = CameraModel(48, 48, math.radians(60))
    full = cones_mesh(tuple(_exact_y()), 0.5)
    pose = camera_pose(np.array([0.0, 0.0, 12.0]), np.array([0.0, 0.0, 1.0]), 0.0)
    depth = EndoscopeRenderer(full.vertices, full.faces, camera=camera).render(pose).depth_mm
    seen = LabelMaker(tree, camera)(pose, depth)
    assert seen.is_vis[:3].all() and seen.sub_vis[0]
    pruned = LabelMaker(tree, camera, absent=gone)(pose, depth)
    assert pruned.is_vis[0] and not pruned.is_vis[1:3].any() and not pruned.sub_vis[0]
    w = branch_weights(tree, PoseConfig(), absent=gone)
    assert w[0] == pytest.approx(1.0) and not w[1:].any()
    # the data set's copies: the scene records what it leaves out; no pose, no label there
    plan_mesh = cones_mesh(tuple(_exact_y()), 0.7)
    scene = LumenScene(tree, np.asarray(plan_mesh.vertices), np.asarray(plan_mesh.faces), "y")
    shape = ShapeConfig(frames_per_shape=2, tubes=replace(cfg, fraction=1.0))
    assert scene_base(scene, shape, 3, 0).absent == gone
    gen = FrameGenerator(scene, DatasetConfig(camera=CameraModel(32, 24, math.radians(60)),
                                              frames_per_shard=3, shape=shape,
                                              appearance=AppearanceConfig(enabled=False)))
    frames = [gen.frame(5, k) for k in range(4)]
    assert all(fr.pose.branch_id == 0 and not fr.labels.is_vis[1:3].any() for fr in frames)


def test_grown_airways_continue_only_the_copys_leaves_past_their_ends():
    tree = _y_tree()
    rng = np.random.default_rng(0)
    assert grown_airways(rng, tree, 0.0, 1) == ()  # off: nothing, and no draw
    assert rng.random() == np.random.default_rng(0).random()
    grown = grown_airways(np.random.default_rng(1), tree, 1.0, 1)
    starts = {c.a for c in grown}
    # every stem starts at a daughter's end (both are leaves), none at the trachea's
    ends = {tuple(b.points[-1]) for b in tree.branches[1:]}
    assert ends <= starts and tuple(tree.branches[0].points[-1]) not in starts
    for b in tree.branches[1:]:
        stem = [c for c in grown if c.a == tuple(b.points[-1])]
        d = np.asarray(stem[0].b) - b.points[-1]
        # onward: within the stem's bend of the leaf's last tangent, and narrower than the leaf
        assert np.degrees(np.arccos(d @ b.tangents[-1] / np.linalg.norm(d))) <= 15.0 + 1e-6
        assert stem[0].r_a < b.radii[-1]
    tips = np.array([c.b for c in grown])
    assert union_sdf(tips, _exact_y()).min() > 0  # everything grown lies past the plan's lumen
    # a leaf with a built child does not grow; with its children left out it does
    assert grown_airways(np.random.default_rng(1), tree, 1.0, 0, frozenset({1, 2}))[0].a == \
        tuple(tree.branches[0].points[-1])
    assert not grown_airways(np.random.default_rng(1), tree, 1.0, 2)  # too shallow to grow
    # in a tube model the growth is lumen: open past the daughters' ends
    cfg = TubeConfig(grow_probability=1.0, grow_from_generation=1, step_mm=(0.5, 0.5),
                     radius_factor=(1.0, 1.0), wall_offset_mm=(0.0, 0.0))
    mesh, gone = draw_tube_mesh(np.random.default_rng(2), tree, cfg)
    assert gone == frozenset() and mesh.is_watertight
    sdf = mesh_signed_distance(mesh.vertices, mesh.faces)
    past = [b.points[-1] + 4.0 * b.tangents[-1] for b in tree.branches[1:]]
    assert sdf(np.array(past)).max() < 0  # 4 mm past each plan leaf's end: inside the lumen
    plain, _ = draw_tube_mesh(np.random.default_rng(2), tree, replace(cfg, grow_probability=0.0))
    assert mesh_signed_distance(plain.vertices, plain.faces)(np.array(past)).min() > 0
    with pytest.raises(ValueError, match="grow_probability"):
        TubeConfig(grow_probability=1.5)
