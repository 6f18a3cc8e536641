"""Planning measures on hand-made trees and masks with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline
from app.pipeline.metrics import (
    branches_detected,
    centerline_distance_mm,
    compare_paired,
    leakage,
    name_accuracy,
    tree_length_detected,
)

# 1 mm voxels, origin at 0: voxel (i, j, k) is at (i, j, k) mm
M = np.eye(4)


def _branch(bid, parent, children, gen, name, a, b, r=1.0):
    pts = resample_polyline(np.array([a, b], dtype=float), 0.5)
    return Branch(bid, parent, children, gen, name, pts, polyline_tangents(pts),
                  np.full(len(pts), r))


@pytest.fixture
def tree():
    # trachea down z from (10,10,30) to (10,10,20) (10 mm), two children of 10 mm each
    return AirwayTree((
        _branch(0, None, (1, 2), 0, "Trachea", (10, 10, 30), (10, 10, 20)),
        _branch(1, 0, (), 1, "RMB", (10, 10, 20), (4, 10, 12)),
        _branch(2, 0, (), 1, "LMB", (10, 10, 20), (16, 10, 12)),
    ))


def _mask_along(tree, ids):
    mask = np.zeros((30, 30, 40), dtype=bool)
    for i in ids:
        idx = np.rint(tree[i].points).astype(int)
        mask[tuple(idx.T)] = True
    return mask


def test_tree_length_and_branches_detected(tree):
    only_trachea = _mask_along(tree, [0])
    # 63 reference points (21 per branch, 0.5 mm apart). Inside the trachea's voxels: its own 21
    # and, per child, the junction point and the next one ((9.7, 10, 19.6) rounds to
    # (10, 10, 20)); the child's third point (9.4, 10, 19.2) rounds outside. 25 of 63.
    assert tree_length_detected(tree, only_trachea, M) == pytest.approx(25 / 63)
    # the trachea is detected; the children are not (only their first point is inside)
    assert branches_detected(tree, only_trachea, M) == pytest.approx(1 / 3)
    full = _mask_along(tree, [0, 1, 2])
    assert tree_length_detected(tree, full, M) == 1.0
    assert branches_detected(tree, full, M) == 1.0
    # generations above the limit do not count
    assert branches_detected(tree, only_trachea, M, max_generation=0) == 1.0


def test_leakage_is_false_positive_over_true_volume():
    truth = np.zeros((10, 10, 10), dtype=bool)
    truth[2:6, 2:6, 2:6] = True  # 64 voxels
    mask = truth.copy()
    mask[7, 7, 7] = mask[8, 8, 8] = True  # 2 false positives
    mask[2, 2, 2] = False  # a miss does not count as leakage
    assert leakage(mask, truth) == pytest.approx(2 / 64)
    with pytest.raises(ValueError, match="shape"):
        leakage(mask[:5], truth)
    with pytest.raises(ValueError, match="empty"):
        leakage(mask, np.zeros_like(truth))


def test_centerline_distance_known_shift(tree):
    shifted = AirwayTree(tuple(
        Branch(b.id, b.parent_id, b.child_ids, b.generation, b.name,
               b.points + np.array([0.0, 0.7, 0.0]), b.tangents, b.radii)
        for b in tree.branches))
    # every point is 0.7 mm beside the reference (a shift along y, perpendicular to all branches)
    assert centerline_distance_mm(shifted, tree) == pytest.approx(0.7, abs=1e-9)


def test_name_accuracy_detects_swapped_names(tree):
    assert all(name_accuracy(tree, tree).values())
    swapped = AirwayTree(tuple(
        Branch(b.id, b.parent_id, b.child_ids, b.generation,
               {"RMB": "LMB", "LMB": "RMB"}.get(b.name, b.name), b.points, b.tangents, b.radii)
        for b in tree.branches))
    got = name_accuracy(swapped, tree)
    assert got == {"Trachea": True, "RMB": False, "LMB": False}


def test_surface_offset_is_signed_and_split_by_generation(tree):
    from app.pipeline.metrics import surface_offset_mm

    # the true lumen: capsules of radius 2 around each reference branch
    def capsule_sdf(points, r=2.0):
        p = np.asarray(points, dtype=float)
        d = [np.min(np.linalg.norm(p[:, None] - b.points[None], axis=2), axis=1) - r
             for b in tree.branches]
        return np.min(d, axis=0)

    # planned walls 0.3 mm inside around the trachea, 0.5 mm outside around the children
    rng = np.random.default_rng(0)
    verts = []
    for b, radius in ((tree[0], 1.7), (tree[1], 2.5), (tree[2], 2.5)):
        axis = b.points[-1] - b.points[0]
        axis /= np.linalg.norm(axis)
        side = np.cross(axis, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        up = np.cross(axis, side)
        for _ in range(200):
            c = b.points[rng.integers(5, len(b.points) - 5)]
            a = rng.uniform(0, 2 * np.pi)
            verts.append(c + radius * (np.cos(a) * side + np.sin(a) * up))
    rows = surface_offset_mm(np.array(verts), capsule_sdf, tree)
    assert [r.generation for r in rows] == [0, 1]  # no vertices beyond generation 1
    by_gen = {r.generation: r for r in rows}
    assert by_gen[0].median_mm == pytest.approx(-0.3, abs=0.02)
    assert by_gen[1].median_mm == pytest.approx(0.5, abs=0.02)
    assert by_gen[0].n == 200 and by_gen[1].n == 400
    assert by_gen[0].p10_mm <= by_gen[0].median_mm <= by_gen[0].p90_mm
    with pytest.raises(ValueError, match="no vertices"):
        surface_offset_mm(np.zeros((0, 3)), capsule_sdf, tree)


def test_compare_paired_against_a_hand_computed_example_and_drops_failed_pairs():
    a, b = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.0, 1.5, 1.0, 1.0])
    r = compare_paired(a, b)  # differences 1, 0.5, 2, 3: mean 1.625, SD 1.1087
    assert (r.n, r.n_dropped) == (4, 0)
    assert r.mean_difference == pytest.approx(1.625)
    assert r.sd_difference == pytest.approx(np.sqrt(3.6875 / 3))
    # t = 1.625 / (SD / 2) = 2.9313 with 3 degrees of freedom: p = 0.0609 (two-sided)
    assert r.t_test_p == pytest.approx(0.0609, abs=5e-4)
    assert r.wilcoxon_p == pytest.approx(0.125)  # all 4 positive: 2 / 2**4
    with_failed = compare_paired(np.append(a, np.nan), np.append(b, 2.0))
    assert (with_failed.n, with_failed.n_dropped) == (4, 1)
    assert with_failed.t_test_p == pytest.approx(r.t_test_p)
    missing = compare_paired([None, *a], [9.0, *b])  # a list with None for a failed case
    assert (missing.n, missing.n_dropped) == (4, 1)
    assert missing.t_test_p == pytest.approx(r.t_test_p)
    none = compare_paired(np.array([np.nan]), np.array([1.0]))
    assert none.n == 0 and np.isnan(none.mean_a) and np.isnan(none.t_test_p)


def test_compare_paired_gives_no_p_where_a_test_is_not_defined():
    # every difference the same: SD 0, t infinite; scipy says p = 0, which claims too much
    same = compare_paired(np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 2.0]))
    assert np.isnan(same.t_test_p) and same.sd_difference == 0.0
    assert same.wilcoxon_p == pytest.approx(0.25)  # 3 positive of 3: 2 / 2**3
    # differences of rounding only: no difference at all
    noise = compare_paired(np.array([0.1 + 0.2, 0.3]), np.array([0.3, 0.1 + 0.2]))
    assert noise.mean_difference == 0.0 and np.isnan(noise.t_test_p)
    assert np.isnan(noise.wilcoxon_p)
    one = compare_paired(np.array([1.0]), np.array([0.0]))  # one pair: its SD is not 0
    assert one.n == 1 and np.isnan(one.sd_difference) and np.isnan(one.t_test_p)


def test_a_segmental_name_is_right_where_its_airway_lies_in_that_segment():
    from dataclasses import replace

    from app.pipeline.metrics import segment_name_accuracy
    from app.pipeline.phantom import PhantomConfig, phantom_airway_tree

    truth = phantom_airway_tree(PhantomConfig(seed=0))
    names = truth.names
    assert all(segment_name_accuracy(truth, truth).values())
    assert len(segment_name_accuracy(truth, truth)) == 18
    rb4, rb5 = names["RB4"], names["RB5"]

    def scored(renamed: dict) -> dict[str, bool]:
        tree = AirwayTree(tuple(replace(b, name=renamed.get(b.id, b.name))
                                for b in truth.branches))
        return segment_name_accuracy(tree, truth)

    got = scored({rb4: "RB5", rb5: "RB4",  # swapped: both wrong
                  truth[names["RB9"]].child_ids[0]: "RB9", names["RB9"]: None})  # a daughter
    assert got["RB4"] is False and got["RB5"] is False
    assert got["RB9"] is True and got["RB1"] is True
    assert scored({names["RLL"]: "RB9", names["RB9"]: None})["RB9"] is False  # the lobe
