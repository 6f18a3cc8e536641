"""Segmental names: true trees named again, turned, and where the rule must abstain."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.pipeline.airway_names import name_branches
from app.pipeline.airway_tree import AirwayTree
from app.pipeline.phantom import PhantomConfig, phantom_airway_tree
from app.pipeline.segmental_names import SEGMENTAL_NAMES, name_segments
from app.pipeline.transforms import rotation_about_axis
from tests.pipeline.test_traversal import small_tree


def _split(tree: AirwayTree) -> tuple[dict[int, str], dict[int, str]]:
    """The tree's lobar names and its segmental ones (branch id -> name)."""
    named = {b.id: b.name for b in tree.branches if b.name}
    segs = {b: n for b, n in named.items() if n in SEGMENTAL_NAMES}
    return {b: n for b, n in named.items() if b not in segs}, segs


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_the_true_trees_segments_are_named_again(seed):
    tree = phantom_airway_tree(PhantomConfig(seed=seed))
    lobar, truth = _split(tree)
    assert len(truth) == 18
    got, notes = name_segments(tree, lobar)  # (without the rule that the lower lobes'
    assert got == truth  # superior segments are their first branches, these trees misname)
    assert notes == ["segmental names: 18 of 18 assigned"]


def test_a_turned_patient_keeps_the_names():
    tree = phantom_airway_tree(PhantomConfig(seed=5))
    r = rotation_about_axis([1.0, 0.4, 0.2], np.radians(12.0))
    c = tree[0].points[-1]
    turned = AirwayTree(tuple(replace(b, points=(b.points - c) @ r.T + c, tangents=b.tangents @ r.T)
                              for b in tree.branches))
    lobar, truth = _split(turned)
    got, _ = name_segments(turned, lobar)
    assert len(got) >= 16 and all(truth[b] == n for b, n in got.items())


def test_a_lobe_whose_branches_point_alike_is_left_unnamed():
    tree = phantom_airway_tree(PhantomConfig(seed=0))
    lobar, truth = _split(tree)
    rml = next(b for b, n in lobar.items() if n == "RML")
    rb4, rb5 = tree[rml].child_ids
    # RB5 bent onto RB4's course: either could be either
    shift = tree[rb4].points[-1] - tree[rb5].points[-1]

    def moved(b):
        inside = b.id == rb5 or rb5 in tree.ancestors(b.id)
        if not inside:
            return b
        w = np.linspace(0, 1, len(b.points))[:, None] if b.id == rb5 else 1.0
        return replace(b, points=b.points + w * shift + 0.5)

    alike = AirwayTree(tuple(moved(b) for b in tree.branches))
    got, notes = name_segments(alike, lobar)
    assert not {"RB4", "RB5"} & set(got.values())
    assert "RML" in notes[0] and "RB4" in notes[0]
    assert {n for n in got.values()} == set(truth.values()) - {"RB4", "RB5"}


def test_the_plan_names_segments_and_keeps_the_lobar_names():
    tree = phantom_airway_tree(PhantomConfig(seed=2))
    lobar, truth = _split(tree)
    bare = AirwayTree(tuple(replace(b, name=None) for b in tree.branches))
    result = name_branches(bare)
    names = {b.id: b.name for b in result.tree.branches if b.name}
    assert {b: n for b, n in names.items() if n not in SEGMENTAL_NAMES} == lobar
    assert {b: n for b, n in names.items() if n in SEGMENTAL_NAMES} == truth
    assert any(n.startswith("segmental names: 18 of 18") for n in result.notes)


# a lower lobe whose LB9/LB10 trunk divides in three at once (as a plan's junction can read it),
# so that no one branch holds LB10: four branches are found only by splitting LB7+8 in two
_SPLIT_LOBE = {
    0: ("LLL", None, (0, 0, 0), (0, 0, -10)),
    1: (None, 0, (0, 0, -10), (2, 12, -8)),  # LB6, backwards
    2: (None, 0, (0, 0, -10), (2, 0, -18)),  # basal trunk
    3: (None, 2, (2, 0, -18), (2, -8, -26)),  # LB7+8, forwards and down
    4: (None, 2, (2, 0, -18), (4, 2, -24)),  # the LB9/LB10 trunk
    5: (None, 3, (2, -8, -26), (3, -14, -34)),  # LB7+8's two daughters
    6: (None, 3, (2, -8, -26), (8, -14, -32)),
    7: (None, 4, (4, 2, -24), (13, 3, -32)),  # LB9, out and down
    8: (None, 4, (4, 2, -24), (5, 10, -31)),  # LB10 in two pieces, back and down
    9: (None, 4, (4, 2, -24), (3, 11, -30)),
}


def test_a_count_filled_with_another_segments_daughters_leaves_the_lobe_unnamed():
    tree = small_tree(_SPLIT_LOBE)
    got, notes = name_segments(tree, {0: "LLL"})
    assert got == {}
    assert "LLL" in notes[0] and "points LB9's way better" in notes[0]


# a left upper lobe bronchus that divides in three at once: no branch holds the upper division
_LUL_IN_THREE = {
    0: ("LUL", None, (0, 0, 0), (10, -5, 5)),
    1: (None, 0, (10, -5, 5), (12, 1, 15)),  # LB1+2, up and back
    2: (None, 0, (10, -5, 5), (13, -15, 8)),  # LB3, forwards
    3: ("Lingula", 0, (10, -5, 5), (15, -12, -3)),
    4: (None, 1, (12, 1, 15), (13, 2, 17)),  # a 2 mm spur: not a segment
    5: (None, 3, (15, -12, -3), (25, -18, -3)),  # LB4, out and forwards
    6: (None, 3, (15, -12, -3), (17, -20, -11)),  # LB5, forwards and down
}


def test_an_upper_lobe_dividing_in_three_names_its_upper_segments_from_its_first_branches():
    tree = small_tree(_LUL_IN_THREE)
    got, notes = name_segments(tree, {0: "LUL", 3: "Lingula"})
    assert got == {1: "LB1+2", 2: "LB3", 5: "LB4", 6: "LB5"}
    assert notes == ["segmental names: 4 of 4 assigned"]
