"""Centerline extraction, anatomical names and landmarks on masks with a known tree."""

from __future__ import annotations

import numpy as np
import pytest

from app.pipeline.airway_names import name_branches
from app.pipeline.centerline import CenterlineError, extract_centerline_tree
from app.pipeline.metrics import centerline_distance_mm, name_accuracy
from app.pipeline.phantom import PhantomConfig, build_phantom

LOBAR = ("Trachea", "RMB", "LMB", "RUL", "BronInt", "RML", "RLL", "LUL", "Lingula", "LLL")


@pytest.fixture(scope="module")
def phantom():
    return build_phantom(PhantomConfig(seed=0, spacing_mm=(1.0, 1.0, 1.25)))


@pytest.fixture(scope="module")
def extracted(phantom):
    mask = phantom.truth.lumen_mask(phantom.ct)
    return mask, extract_centerline_tree(mask, phantom.ct.ct_T_ijk)


def test_tree_follows_the_true_centerline(phantom, extracted):
    _, tree = extracted
    assert centerline_distance_mm(tree, phantom.tree) < 0.7
    # and the other way round: every true branch to generation 4 is followed closely
    truth_pts = np.concatenate([b.points for b in phantom.tree.branches if b.generation <= 4])
    assert np.median(tree.nearest(truth_pts).distance_mm) < 0.7


def test_topology_matches_truth_to_generation_four(phantom, extracted):
    _, tree = extracted
    for g in range(5):
        n_true = sum(b.generation == g for b in phantom.tree.branches)
        n_got = sum(b.generation == g for b in tree.branches)
        assert n_got == n_true, (g, n_got, n_true)


def test_root_is_the_trachea_top_and_points_are_ordered(phantom, extracted):
    _, tree = extracted
    top = phantom.tree[0].points[0]
    # the true trachea ends in a hemispherical cap: the skeleton stops inside it
    assert np.linalg.norm(tree[0].points[0] - top) < phantom.tree[0].radii[0]
    for b in tree.branches:
        steps = np.linalg.norm(np.diff(b.points, axis=0), axis=1)
        assert steps.max() <= 0.5 + 1e-6
        for c in b.child_ids:
            np.testing.assert_allclose(tree[c].points[0], b.points[-1], atol=1e-9)
        # tangents point distally: along the chord from first to last point
        chord = b.points[-1] - b.points[0]
        assert np.dot(b.tangents.mean(axis=0), chord) > 0


def test_radii_match_truth(phantom, extracted):
    _, tree = extracted
    trachea = tree[0]
    true_r = phantom.tree[0].radii.mean()
    mid = trachea.radii[len(trachea.radii) // 4: 3 * len(trachea.radii) // 4]
    assert abs(np.median(mid) - true_r) < 0.6


def test_names_and_landmarks(phantom, extracted):
    _, tree = extracted
    named = name_branches(tree)
    correct = name_accuracy(named.tree, phantom.tree, LOBAR)
    assert all(correct.values()), correct
    keys = {lm.key for lm in named.landmarks}
    assert keys == {"carina", "rmb_bifurcation", "bronint_bifurcation", "lmb_bifurcation",
                    "lul_bifurcation"}
    carina = next(lm for lm in named.landmarks if lm.key == "carina")
    assert np.linalg.norm(np.array(carina.point_ct) - phantom.tree[0].points[-1]) < 3.0


def test_same_tree_from_feet_first_scan():
    cfg = dict(seed=2, spacing_mm=(1.2, 1.2, 1.5))
    hfs = build_phantom(PhantomConfig(**cfg))
    ffs = build_phantom(PhantomConfig(**cfg, patient_position="FFS"))
    t1 = name_branches(extract_centerline_tree(hfs.truth.lumen_mask(hfs.ct), hfs.ct.ct_T_ijk)).tree
    t2 = name_branches(extract_centerline_tree(ffs.truth.lumen_mask(ffs.ct), ffs.ct.ct_T_ijk)).tree
    # thinning is not exactly flip-invariant: small distal spurs may differ, the anatomy may not
    assert abs(len(t1) - len(t2)) <= 0.1 * len(t1)
    # the two grids sample the anatomy at different sub-voxel offsets once resampled, so
    # junctions may move by up to about two voxels (1.2 mm here)
    for name in LOBAR:
        a, b = t1.by_name(name), t2.by_name(name)
        assert abs(a.length_mm - b.length_mm) < 3.0
        assert np.linalg.norm(a.points[-1] - b.points[-1]) < 3.0


def test_spurs_are_pruned():
    # a straight tube with a 2 mm bump on its side: no spur branch may survive
    mask = np.zeros((40, 40, 80), dtype=bool)
    ii, jj, kk = np.indices(mask.shape)
    mask |= (ii - 20) ** 2 + (jj - 20) ** 2 <= 25
    mask &= (kk > 2) & (kk < 77)
    mask |= ((ii - 26) ** 2 + (jj - 20) ** 2 + (kk - 40) ** 2) <= 4
    tree = extract_centerline_tree(mask, np.diag([0.5, 0.5, 0.5, 1.0]))
    assert len(tree) == 1
    assert abs(tree[0].length_mm - 34.0) < 4.0  # 74 slices x 0.5 mm, minus the rounded ends


def test_y_bifurcation_known_answer():
    # trachea along -z, two children at +-40 degrees in the x-z plane; spacing 0.5 mm
    from app.pipeline.sdf import RoundCone, union_sdf

    top, carina = np.array([0.0, 0.0, 40.0]), np.array([0.0, 0.0, 10.0])
    left = carina + 20 * np.array([np.sin(0.7), 0.0, -np.cos(0.7)])
    right = carina + 20 * np.array([-np.sin(0.7), 0.0, -np.cos(0.7)])
    cones = [RoundCone(tuple(top), tuple(carina), 4.0, 4.0),
             RoundCone(tuple(carina), tuple(left), 3.0, 3.0),
             RoundCone(tuple(carina), tuple(right), 3.0, 3.0)]
    m = np.diag([0.5, 0.5, 0.5, 1.0])
    m[:3, 3] = [-25.0, -8.0, -10.0]
    shape = (100, 32, 110)
    ijk = np.indices(shape).reshape(3, -1).T
    pts = ijk * 0.5 + m[:3, 3]
    mask = (union_sdf(pts, cones) < 0).reshape(shape)
    tree = extract_centerline_tree(mask, m)
    assert len(tree) == 3
    assert tree[0].child_ids == (1, 2)
    # children ordered from patient right (-x) to left (+x)
    assert tree[1].points[-1, 0] < 0 < tree[2].points[-1, 0]
    assert np.linalg.norm(tree[0].points[-1] - carina) < 3.0


def test_empty_mask_is_refused():
    with pytest.raises(CenterlineError, match="empty"):
        extract_centerline_tree(np.zeros((5, 5, 5), dtype=bool), np.eye(4))
