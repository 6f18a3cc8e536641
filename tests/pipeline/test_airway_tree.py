"""Tests of ``app.pipeline.airway_tree``: the breadth-first airway centerline tree and its JSON."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from app.pipeline.airway_tree import (
    AirwayTree,
    AirwayTreeError,
    Branch,
    polyline_tangents,
    resample_polyline,
)

# Hand-made tree (LPS mm, +x = patient left, +z = superior). Ids are breadth-first:
#
#   0 Trachea (gen 0) -> 1 RMB, 2 LMB (gen 1);  1 RMB -> 3 RUL, 4 BronInt (gen 2)
#
# Vertices and lengths (every segment is a 3-4-5 or axis-aligned step, so lengths are exact):
TRACHEA = [[0, 0, 0], [0, 0, -20]]  # 20 mm straight down
RMB = [[0, 0, -20], [-9, 0, -32]]  # (-9, 0, -12) = 3 * (-3, 0, -4): 15 mm to the right
LMB = [[0, 0, -20], [12, 0, -29], [12, 0, -39]]  # 15 mm along (4, 0, -3)/5 then 10 mm down
RUL = [[-9, 0, -32], [-15, 0, -24]]  # (-6, 0, 8): 10 mm up and right
BRONINT = [[-9, 0, -32], [-9, 0, -44]]  # 12 mm down
LENGTHS = {0: 20.0, 1: 15.0, 2: 25.0, 3: 10.0, 4: 12.0}  # total 82 mm
T, R, L, U, B = 0, 1, 2, 3, 4  # Trachea, RMB, LMB, RUL, BronInt


def _branch(bid, parent, children, generation, name, vertices, r0, r1):
    pts = resample_polyline(np.array(vertices, dtype=float), 0.5)
    return Branch(bid, parent, tuple(children), generation, name, pts, polyline_tangents(pts),
                  np.linspace(r0, r1, len(pts)))


_SPEC = {  # id: (parent, children, generation, name, vertices, radius at start, at end)
    T: (None, (R, L), 0, "Trachea", TRACHEA, 9.0, 8.0),
    R: (T, (U, B), 1, "RMB", RMB, 7.0, 6.0),
    L: (T, (), 1, "LMB", LMB, 6.5, 5.0),
    U: (R, (), 2, "RUL", RUL, 4.0, 3.5),
    B: (R, (), 2, "BronInt", BRONINT, 5.0, 4.5),
}
_FIELDS = ("parent", "children", "generation", "name")


def _branches(changes: dict | None = None) -> list[Branch]:
    """The five branches; ``changes`` maps an id to overrides of parent/children/generation/name."""
    out = []
    for bid, spec in _SPEC.items():
        values = dict(zip(_FIELDS, spec[:4], strict=True))
        values.update((changes or {}).get(bid, {}))
        out.append(_branch(bid, *(values[k] for k in _FIELDS), *spec[4:]))
    return out


@pytest.fixture(scope="module")
def tree() -> AirwayTree:
    return AirwayTree(tuple(_branches()))


# --- resample_polyline / polyline_tangents ---------------------------------------------------


def test_resample_known_answer_exact_division():
    # Length 2.0 at 0.5 mm: 4 steps, 5 points, step exactly 0.5 (not shrunk).
    out = resample_polyline([[0, 0, 0], [0, 0, 2.0]], 0.5)
    np.testing.assert_allclose(out, [[0, 0, z] for z in (0.0, 0.5, 1.0, 1.5, 2.0)], atol=1e-12)


def test_resample_known_answer_step_shrinks_to_divide_length():
    # Length 1.2 at 0.5 mm: ceil(2.4) = 3 steps of 0.4 mm.
    out = resample_polyline([[1, 1, 1], [1, 1, 2.2]], 0.5)
    np.testing.assert_allclose(out[:, 2], [1.0, 1.4, 1.8, 2.2], atol=1e-12)
    np.testing.assert_allclose(out[:, :2], 1.0)


def test_resample_known_answer_3_4_5_direction():
    # (0.9, 1.2, 0) has length 1.5 -> 3 steps of 0.5 mm along (0.6, 0.8, 0).
    out = resample_polyline([[0, 0, 0], [0.9, 1.2, 0]], 0.5)
    expected = [[0, 0, 0], [0.3, 0.4, 0], [0.6, 0.8, 0], [0.9, 1.2, 0]]
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_resample_known_answer_around_a_corner():
    # L-shape: 1.0 mm along x then 1.1 mm along y; arc length 2.1 -> ceil(4.2) = 5 steps of
    # 0.42 mm at arc 0, .42, .84 (on x), 1.26, 1.68 (0.26, 0.68 along y), 2.1.
    out = resample_polyline([[0, 0, 0], [1, 0, 0], [1, 1.1, 0]], 0.5)
    expected = [[0, 0, 0], [0.42, 0, 0], [0.84, 0, 0], [1, 0.26, 0], [1, 0.68, 0], [1, 1.1, 0]]
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_resample_short_polyline_keeps_only_end_points():
    # 0.3 mm < 0.5 mm: a single step.
    out = resample_polyline([[0, 0, 0], [0.3, 0, 0]], 0.5)
    np.testing.assert_allclose(out, [[0, 0, 0], [0.3, 0, 0]])


def test_resample_custom_step():
    out = resample_polyline([[0, 0, 0], [0, 1.0, 0]], 0.25)
    np.testing.assert_allclose(out[:, 1], [0.0, 0.25, 0.5, 0.75, 1.0], atol=1e-12)


def test_resample_random_polylines_properties(rng):
    for _ in range(20):
        verts = np.cumsum(rng.uniform(-5, 5, size=(rng.integers(2, 7), 3)), axis=0)
        out = resample_polyline(verts, 0.5)
        length = np.linalg.norm(np.diff(verts, axis=0), axis=1).sum()
        n_steps = int(np.ceil(length / 0.5 - 1e-9))
        assert len(out) == n_steps + 1
        # Both end points kept exactly.
        np.testing.assert_allclose(out[0], verts[0], atol=1e-12)
        np.testing.assert_allclose(out[-1], verts[-1], atol=1e-9)
        # Chords never exceed the arc step, which is length / n_steps <= 0.5 mm.
        chords = np.linalg.norm(np.diff(out, axis=0), axis=1)
        assert np.all(chords <= length / n_steps + 1e-9)
        assert length / n_steps <= 0.5 + 1e-12
        # Every output point lies on the input polyline (distance to its nearest segment ~0).
        for p in out:
            a, b = verts[:-1], verts[1:]
            t = np.clip(np.einsum("ij,ij->i", p - a, b - a) / np.einsum("ij,ij->i", b - a, b - a),
                        0, 1)
            assert np.min(np.linalg.norm(a + t[:, None] * (b - a) - p, axis=1)) < 1e-9


def test_resample_equal_steps_on_straight_line():
    out = resample_polyline([[0, 0, 0], [3.7, -2.0, 1.0]], 0.5)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    np.testing.assert_allclose(steps, steps[0], rtol=1e-12)
    assert steps[0] <= 0.5


@pytest.mark.parametrize(
    "bad", [[0.0, 0.0, 1.0], [[0.0, 0.0, 1.0]], [[0.0, 0.0], [1.0, 1.0]], np.zeros((2, 3, 1))]
)
def test_resample_rejects_bad_shapes(bad):
    with pytest.raises(ValueError, match=r"points must have shape \(N>=2, 3\)"):
        resample_polyline(bad)


@pytest.mark.parametrize("step", [0.0, -0.5])
def test_resample_rejects_non_positive_step(step):
    with pytest.raises(ValueError, match=r"step_mm must be positive"):
        resample_polyline([[0, 0, 0], [1, 0, 0]], step)


def test_resample_rejects_zero_length():
    with pytest.raises(ValueError, match=r"polyline has zero length"):
        resample_polyline([[1, 2, 3], [1, 2, 3], [1, 2, 3]])


def test_tangents_straight_line_known_answer():
    pts = resample_polyline([[0, 0, 0], [0.9, 1.2, 0]], 0.5)
    np.testing.assert_allclose(polyline_tangents(pts), [[0.6, 0.8, 0.0]] * 4, atol=1e-12)


def test_tangents_at_corner_known_answer():
    # Central difference at the corner of (0,0,0), (1,0,0), (1,1,0) is (1,1,0)/2 -> unit diagonal;
    # the ends use one-sided differences: (1,0,0) and (0,1,0).
    h = np.sqrt(0.5)
    out = polyline_tangents([[0, 0, 0], [1, 0, 0], [1, 1, 0]])
    np.testing.assert_allclose(out, [[1, 0, 0], [h, h, 0], [0, 1, 0]], atol=1e-12)


def test_tangents_reject_repeated_points():
    with pytest.raises(ValueError, match=r"polyline has repeated points"):
        polyline_tangents([[0, 0, 0], [0, 0, 0]])


def test_tangents_reject_bad_shape():
    with pytest.raises(ValueError, match=r"points must have shape \(N>=2, 3\)"):
        polyline_tangents([[0, 0, 0]])


# --- structure ------------------------------------------------------------------------------


def test_tree_basic_structure(tree):
    assert len(tree) == 5
    assert [br.id for br in tree.breadth_first()] == [0, 1, 2, 3, 4]
    assert tree[R].child_ids == (U, B)
    assert tree[U].parent_id == R
    assert [tree[i].generation for i in range(5)] == [0, 1, 1, 2, 2]
    assert tree.max_generation == 2
    assert tree.names == {"Trachea": 0, "RMB": 1, "LMB": 2, "RUL": 3, "BronInt": 4}


def test_leaves(tree):
    assert tree.leaves() == [L, U, B]


def test_ancestors(tree):
    assert tree.ancestors(T) == [T]
    assert tree.ancestors(R) == [R, T]
    assert tree.ancestors(U) == [U, R, T]
    assert tree.ancestors(B) == [B, R, T]


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        (U, L, [U, R, T, L]),  # right child -> left main bronchus, through the trachea
        (L, U, [L, T, R, U]),
        (U, B, [U, R, B]),  # siblings meet at their parent
        (T, B, [T, R, B]),  # straight down
        (B, T, [B, R, T]),  # straight up
        (R, U, [R, U]),
        (L, R, [L, T, R]),
    ],
)
def test_path_through_common_ancestor(tree, a, b, expected):
    assert tree.path(a, b) == expected


@pytest.mark.parametrize("x", [T, R, L, U, B])
def test_path_to_self(tree, x):
    assert tree.path(x, x) == [x]


@pytest.mark.parametrize(("a", "b"), [(5, 0), (0, 5), (-1, 0)])
def test_path_unknown_branch(tree, a, b):
    with pytest.raises(KeyError, match=r"no branch"):
        tree.path(a, b)


def test_by_name(tree):
    assert tree.by_name("RUL") is tree[U]
    assert tree.by_name("Trachea").id == 0
    with pytest.raises(KeyError, match=r"no branch named 'LUL'"):
        tree.by_name("LUL")


def test_unnamed_branch_label():
    branches = _branches({U: {"name": None}})
    t = AirwayTree(tuple(branches))
    assert t[U].label == "#3"
    assert t[R].label == "RMB"
    assert "RUL" not in t.names
    with pytest.raises(KeyError):
        t.by_name("RUL")


def test_branch_arrays_are_read_only(tree):
    with pytest.raises(ValueError):
        tree[0].points[0, 0] = 1.0


# --- geometry -------------------------------------------------------------------------------


def test_branch_points_spacing_and_ends(tree):
    for bid, verts in enumerate([TRACHEA, RMB, LMB, RUL, BRONINT]):
        br = tree[bid]
        np.testing.assert_allclose(br.points[0], verts[0], atol=1e-12)
        np.testing.assert_allclose(br.points[-1], verts[-1], atol=1e-9)
        # Every hand-made length is a multiple of 0.5 mm, so the count is length / 0.5 + 1.
        assert len(br.points) == int(round(LENGTHS[bid] / 0.5)) + 1
        steps = np.linalg.norm(np.diff(br.points, axis=0), axis=1)
        assert np.all(steps <= 0.5 + 1e-9)
        np.testing.assert_allclose(np.linalg.norm(br.tangents, axis=1), 1.0, atol=1e-12)


def test_branch_lengths_and_total_length(tree):
    for bid, length in LENGTHS.items():
        assert tree[bid].length_mm == pytest.approx(length, abs=1e-9)
    # 20 + 15 + 25 + 10 + 12 (the LMB corner lies on a 0.5 mm sample, so no chord is cut).
    assert tree.total_length_mm() == pytest.approx(82.0, abs=1e-9)


def test_tangents_point_distally(tree):
    # RMB runs along (-3, 0, -4) / 5.
    np.testing.assert_allclose(tree[R].tangents, np.tile([-0.6, 0.0, -0.8], (31, 1)), atol=1e-12)
    np.testing.assert_allclose(tree[T].tangents, np.tile([0.0, 0.0, -1.0], (41, 1)), atol=1e-12)


def test_all_points_order(tree):
    pts = tree.all_points()
    assert pts.shape == (sum(len(br.points) for br in tree.branches), 3)
    np.testing.assert_array_equal(pts[:41], tree[T].points)
    np.testing.assert_array_equal(pts[-len(tree[B].points):], tree[B].points)


def test_nearest_matches_brute_force(tree, rng):
    q = rng.uniform([-25, -10, -50], [25, 10, 5], size=(300, 3))
    res = tree.nearest(q)
    all_pts = np.concatenate([br.points for br in tree.branches])
    brute = np.min(np.linalg.norm(q[:, None, :] - all_pts[None, :, :], axis=2), axis=1)
    np.testing.assert_allclose(res.distance_mm, brute, atol=1e-9)
    # The reported branch / index / point agree with each other and with the distance.
    for i in range(len(q)):
        p = tree[int(res.branch_id[i])].points[int(res.point_index[i])]
        np.testing.assert_array_equal(res.point_ct[i], p)
    np.testing.assert_allclose(np.linalg.norm(q - res.point_ct, axis=1), res.distance_mm, atol=1e-9)


def test_nearest_known_answers(tree):
    # A point on the trachea's 11th sample (z = -5) and one 3 mm to the side of the RUL's
    # midpoint (-12, 0, -28), offset along y which is perpendicular to the whole tree's plane.
    res = tree.nearest(np.array([[0.0, 0.0, -5.0], [-12.0, 3.0, -28.0]]))
    np.testing.assert_allclose(res.distance_mm, [0.0, 3.0], atol=1e-9)
    assert res.branch_id.tolist() == [T, U]
    assert res.point_index.tolist() == [10, 10]
    # A single (3,) point is accepted too.
    one = tree.nearest([0.0, 0.0, 10.0])  # 10 mm above the trachea's top point
    assert one.distance_mm.shape == (1,)
    assert one.distance_mm[0] == pytest.approx(10.0)
    assert one.branch_id[0] == T and one.point_index[0] == 0


# --- serialisation ---------------------------------------------------------------------------


def test_json_round_trip(tree, tmp_path):
    path = tree.save(tmp_path / "tree.json")
    assert path == tmp_path / "tree.json"
    loaded = AirwayTree.load(path)
    assert len(loaded) == len(tree)
    for a, b in zip(tree.branches, loaded.branches, strict=True):
        assert (b.id, b.parent_id, b.child_ids, b.generation, b.name) == (
            a.id, a.parent_id, a.child_ids, a.generation, a.name
        )
        np.testing.assert_allclose(b.points, a.points, rtol=0, atol=1e-6)
        np.testing.assert_allclose(b.tangents, a.tangents, rtol=0, atol=1e-6)
        np.testing.assert_allclose(b.radii, a.radii, rtol=0, atol=1e-6)
        assert b.points.dtype == np.float64
    assert loaded.leaves() == tree.leaves()
    assert loaded.path(U, L) == [U, R, T, L]


def test_json_round_trip_keeps_micrometre_detail(tree, tmp_path):
    # Off-grid coordinates (the hand-made tree shifted by an irrational-looking offset) must come
    # back to 1e-6 mm: the file keeps 6 decimals.
    offset = np.array([0.1234567, -3.3333333, 2.7182818])
    shifted = AirwayTree(tuple(
        Branch(br.id, br.parent_id, br.child_ids, br.generation, br.name, br.points + offset,
               br.tangents, br.radii * 1.0123457)
        for br in tree.branches
    ))
    loaded = AirwayTree.load(shifted.save(tmp_path / "tree.json"))
    for a, b in zip(shifted.branches, loaded.branches, strict=True):
        np.testing.assert_allclose(b.points, a.points, rtol=0, atol=1e-6)
        np.testing.assert_allclose(b.radii, a.radii, rtol=0, atol=1e-6)
        np.testing.assert_allclose(b.tangents, a.tangents, rtol=0, atol=1e-6)


def test_json_layout(tree, tmp_path):
    doc = json.loads(tree.save(tmp_path / "tree.json").read_text())
    assert (doc["format"], doc["version"], doc["frame"], doc["unit"]) == (
        "spreg-airway-tree", 1, "LPS", "mm"
    )
    b0 = doc["branches"][0]
    assert b0["id"] == 0 and b0["parent"] is None and b0["children"] == [1, 2]
    assert b0["generation"] == 0 and b0["name"] == "Trachea"
    assert b0["points"][0] == [0.0, 0.0, 0.0] and b0["points"][-1] == [0.0, 0.0, -20.0]
    assert len(b0["radii"]) == len(b0["points"]) == len(b0["tangents"]) == 41


def test_save_is_atomic_no_stray_files(tree, tmp_path):
    target = tmp_path / "sub" / "tree.json"
    tree.save(target)
    tree.save(target)  # overwrite in place
    assert sorted(os.listdir(target.parent)) == ["tree.json"]
    assert json.loads(target.read_text())["format"] == "spreg-airway-tree"


def test_save_failure_keeps_old_file_and_removes_temp(tree, tmp_path, monkeypatch):
    target = tmp_path / "tree.json"
    target.write_text("previous contents")

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        tree.save(target)
    monkeypatch.undo()
    assert target.read_text() == "previous contents"
    assert sorted(os.listdir(tmp_path)) == ["tree.json"]


def _saved_doc(tree, tmp_path):
    return json.loads(tree.save(tmp_path / "tree.json").read_text())


def _write(tmp_path, doc):
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(doc))
    return p


def test_load_rejects_wrong_format(tree, tmp_path):
    doc = _saved_doc(tree, tmp_path)
    doc["format"] = "something-else"
    with pytest.raises(AirwayTreeError, match=r"not a spreg-airway-tree document"):
        AirwayTree.load(_write(tmp_path, doc))


def test_load_rejects_wrong_version(tree, tmp_path):
    doc = _saved_doc(tree, tmp_path)
    doc["version"] = 2
    with pytest.raises(AirwayTreeError, match=r"unsupported spreg-airway-tree version 2"):
        AirwayTree.load(_write(tmp_path, doc))


def test_load_rejects_wrong_frame(tree, tmp_path):
    doc = _saved_doc(tree, tmp_path)
    doc["frame"] = "RAS"
    with pytest.raises(AirwayTreeError, match=r"must be in frame LPS, unit mm"):
        AirwayTree.load(_write(tmp_path, doc))


def test_load_rejects_wrong_unit(tree, tmp_path):
    doc = _saved_doc(tree, tmp_path)
    doc["unit"] = "m"
    with pytest.raises(AirwayTreeError, match=r"must be in frame LPS, unit mm"):
        AirwayTree.load(_write(tmp_path, doc))


def test_load_error_names_the_file(tree, tmp_path):
    doc = _saved_doc(tree, tmp_path)
    doc["version"] = 0
    path = _write(tmp_path, doc)
    with pytest.raises(AirwayTreeError) as info:
        AirwayTree.load(path)
    assert str(path) in str(info.value)


def test_load_rejects_missing_field(tree, tmp_path):
    doc = _saved_doc(tree, tmp_path)
    del doc["branches"][2]["radii"]
    with pytest.raises(AirwayTreeError, match=r"branch entry lacks field 'radii'"):
        AirwayTree.load(_write(tmp_path, doc))


def test_load_rejects_invalid_json(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(AirwayTreeError, match=r"cannot read airway tree"):
        AirwayTree.load(p)


def test_load_rejects_missing_file(tmp_path):
    with pytest.raises(AirwayTreeError, match=r"cannot read airway tree"):
        AirwayTree.load(tmp_path / "absent.json")


def test_load_renormalises_rounded_tangents(tree, tmp_path):
    # Slightly non-unit tangents in a file (rounding) are renormalised on load.
    doc = _saved_doc(tree, tmp_path)
    doc["branches"][1]["tangents"] = (np.asarray(doc["branches"][1]["tangents"]) * 1.001).tolist()
    loaded = AirwayTree.load(_write(tmp_path, doc))
    np.testing.assert_allclose(loaded[R].tangents, tree[R].tangents, atol=1e-9)


def test_load_validates_structure(tree, tmp_path):
    doc = _saved_doc(tree, tmp_path)
    doc["branches"][3]["generation"] = 5
    with pytest.raises(AirwayTreeError, match=r"branch 3: generation 5 != parent's \+ 1"):
        AirwayTree.load(_write(tmp_path, doc))


# --- validation -----------------------------------------------------------------------------


def test_rejects_empty_tree():
    with pytest.raises(AirwayTreeError, match=r"needs at least one branch"):
        AirwayTree(())


def test_rejects_non_dense_ids():
    branches = _branches()
    branches[4] = _branch(7, R, (), 2, "BronInt", BRONINT, 5.0, 4.5)
    with pytest.raises(AirwayTreeError, match=r"branch ids must be dense 0\.\.4; found 7 at 4"):
        AirwayTree(tuple(branches))


def test_rejects_ids_out_of_position():
    branches = _branches()
    branches[3], branches[4] = branches[4], branches[3]
    with pytest.raises(AirwayTreeError, match=r"found 4 at 3"):
        AirwayTree(tuple(branches))


def test_rejects_trachea_with_parent():
    with pytest.raises(AirwayTreeError, match=r"branch 0 \(trachea\) must have no parent"):
        AirwayTree(tuple(_branches({T: {"parent": 1}})))


def test_rejects_trachea_generation_not_zero():
    with pytest.raises(AirwayTreeError, match=r"branch 0 \(trachea\) must have no parent and gen"):
        AirwayTree(tuple(_branches({T: {"generation": 1}})))


@pytest.mark.parametrize("parent", [None, 9, -1])
def test_rejects_invalid_parent(parent):
    with pytest.raises(AirwayTreeError, match=rf"branch 3 has invalid parent {parent}"):
        AirwayTree(tuple(_branches({U: {"parent": parent}})))


def test_rejects_wrong_generation():
    # RUL's parent RMB is generation 1, so RUL must be 2.
    with pytest.raises(AirwayTreeError, match=r"branch 3: generation 3 != parent's \+ 1"):
        AirwayTree(tuple(_branches({U: {"generation": 3}})))


def test_rejects_parent_not_listing_child():
    # BronInt says its parent is RMB, but RMB lists only RUL.
    with pytest.raises(AirwayTreeError, match=r"branch 4 not listed among its parent's children"):
        AirwayTree(tuple(_branches({R: {"children": (U,)}})))


def test_rejects_child_whose_parent_differs():
    # The trachea also claims RUL, whose parent is RMB.
    with pytest.raises(AirwayTreeError, match=r"branch 0 lists child 3 whose parent differs"):
        AirwayTree(tuple(_branches({T: {"children": (R, L, U)}})))


def test_rejects_unknown_child():
    with pytest.raises(AirwayTreeError, match=r"branch 2 lists child 8 whose parent differs"):
        AirwayTree(tuple(_branches({L: {"children": (8,)}})))


def test_rejects_non_breadth_first_order():
    # Listing the trachea's children as (LMB, RMB) makes breadth-first order 0, 2, 1, 3, 4.
    with pytest.raises(AirwayTreeError, match=r"branch ids are not in breadth-first order"):
        AirwayTree(tuple(_branches({T: {"children": (L, R)}})))


def test_rejects_depth_first_numbering():
    # Depth-first ids: 0 -> (1, 3), 1 -> (2,), the grandchild 2 numbered before uncle 3.
    pts = resample_polyline([[0, 0, 0], [0, 0, -2]])
    tan, rad = polyline_tangents(pts), np.ones(len(pts))
    branches = (
        Branch(0, None, (1, 3), 0, None, pts, tan, rad),
        Branch(1, 0, (2,), 1, None, pts, tan, rad),
        Branch(2, 1, (), 2, None, pts, tan, rad),
        Branch(3, 0, (), 1, None, pts, tan, rad),
    )
    with pytest.raises(AirwayTreeError, match=r"branch ids are not in breadth-first order"):
        AirwayTree(branches)


def test_rejects_duplicate_child_listing():
    with pytest.raises(AirwayTreeError, match=r"not in breadth-first order"):
        AirwayTree(tuple(_branches({T: {"children": (R, L, L)}})))


def test_branch_rejects_non_unit_tangents():
    pts = resample_polyline(np.array(RUL, float))
    with pytest.raises(AirwayTreeError, match=r"branch 3: tangents must be unit vectors"):
        Branch(3, 1, (), 2, "RUL", pts, 2.0 * polyline_tangents(pts), np.ones(len(pts)))


def test_branch_rejects_mismatched_radii_shape():
    pts = resample_polyline(np.array(RUL, float))
    with pytest.raises(AirwayTreeError, match=r"branch 3: tangents .* / radii .* do not match"):
        Branch(3, 1, (), 2, "RUL", pts, polyline_tangents(pts), np.ones(len(pts) - 1))


def test_branch_rejects_mismatched_tangents_shape():
    pts = resample_polyline(np.array(RUL, float))
    with pytest.raises(AirwayTreeError, match=r"do not match points"):
        Branch(3, 1, (), 2, "RUL", pts, polyline_tangents(pts)[:-1], np.ones(len(pts)))


@pytest.mark.parametrize("bad_radius", [0.0, -1.0])
def test_branch_rejects_non_positive_radii(bad_radius):
    pts = resample_polyline(np.array(RUL, float))
    radii = np.ones(len(pts))
    radii[5] = bad_radius
    with pytest.raises(AirwayTreeError, match=r"branch 3: radii must be positive"):
        Branch(3, 1, (), 2, "RUL", pts, polyline_tangents(pts), radii)


def test_branch_rejects_non_finite_values():
    pts = resample_polyline(np.array(RUL, float))
    radii = np.ones(len(pts))
    radii[2] = np.nan
    with pytest.raises(AirwayTreeError, match=r"branch 3: non-finite values"):
        Branch(3, 1, (), 2, "RUL", pts, polyline_tangents(pts), radii)


def test_branch_rejects_single_point():
    with pytest.raises(AirwayTreeError, match=r"points must be \(N>=2, 3\)"):
        Branch(0, None, (), 0, None, np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.ones(1))


def test_airway_tree_error_is_value_error():
    assert issubclass(AirwayTreeError, ValueError)
