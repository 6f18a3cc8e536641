"""Anatomical names on hand-made trees: the usual anatomy, and one the rules must not name."""

from __future__ import annotations

from app.pipeline.airway_names import name_branches
from tests.pipeline.test_traversal import small_tree

# after a right upper lobectomy: both branches of the right main bronchus go down
_NO_RUL = {
    0: ("Trachea", None, (0, 0, 0), (0, 0, -100)),
    1: ("RMB", 0, (0, 0, -100), (-15, 0, -115)),
    2: ("LMB", 0, (0, 0, -100), (25, 0, -130)),
    3: ("RML", 1, (-15, 0, -115), (-25, -10, -130)),
    4: ("RLL", 1, (-15, 0, -115), (-20, 0, -150)),
    5: ("LUL", 2, (25, 0, -130), (40, 0, -115)),
    6: ("LLL", 2, (25, 0, -130), (30, 0, -160)),
}


def test_the_usual_anatomy_is_named():
    named = name_branches(small_tree())
    assert named.tree[3].name == "RUL" and named.tree[4].name == "BronInt"
    assert not any("lobectomy" in n for n in named.notes)


def test_a_right_main_bronchus_without_a_rising_branch_names_no_upper_lobe():
    named = name_branches(small_tree(_NO_RUL))
    names = set(named.tree.names)
    assert {"Trachea", "RMB", "LMB", "LUL", "LLL"} <= names
    assert not names & {"RUL", "BronInt", "RML", "RLL"}  # rather unnamed than misnamed
    assert any("lobectomy" in n for n in named.notes)
    # the RMB's end is the middle and lower lobes' carina: not the RUL / BronInt landmark
    assert {lm.key for lm in named.landmarks} == {"carina", "lmb_bifurcation"}


# a tracheal bronchus: the trachea's first branching, 30 mm above the main carina, is a
# right upper branch that divides; breadth-first ids as the planner makes them
_TRACHEAL_BRONCHUS = {
    0: ("", None, (0, 0, 0), (0, 0, -70)),
    1: ("", 0, (0, 0, -70), (0, 0, -100)),
    2: ("", 0, (0, 0, -70), (-18, 0, -62)),
    3: ("", 1, (0, 0, -100), (-15, 0, -115)),
    4: ("", 1, (0, 0, -100), (25, 0, -130)),
    5: ("", 2, (-18, 0, -62), (-28, 0, -52)),
    6: ("", 2, (-18, 0, -62), (-26, 5, -70)),
    7: ("", 3, (-15, 0, -115), (-30, 0, -105)),
    8: ("", 3, (-15, 0, -115), (-20, 0, -135)),
    9: ("", 4, (25, 0, -130), (40, 0, -115)),
    10: ("", 4, (25, 0, -130), (30, 0, -160)),
    11: ("", 8, (-20, 0, -135), (-30, -10, -145)),  # RML: anterior
    12: ("", 8, (-20, 0, -135), (-22, 0, -165)),
}


def test_a_tracheal_bronchus_moves_the_carina_to_the_distal_trachea():
    named = name_branches(small_tree(_TRACHEAL_BRONCHUS))
    got = {b.id: b.name for b in named.tree.branches}
    assert got == {0: "Trachea", 1: "Distal trachea", 2: "Tracheal bronchus", 3: "RMB",
                   4: "LMB", 5: None, 6: None, 7: "RUL", 8: "BronInt", 9: "LUL", 10: "LLL",
                   11: "RML", 12: "RLL"}
    carina = next(lm for lm in named.landmarks if lm.key == "carina")
    assert carina.branch_id == 1 and carina.point_ct == (0.0, 0.0, -100.0)
    from app.survey import target_points

    assert target_points(named.tree)["Trachea"] == [0.0, 0.0, -100.0]  # the main carina
    assert any("tracheal bronchus (right)" in n and "30 mm above" in n for n in named.notes)


def test_a_short_blind_spur_off_the_trachea_is_left_unnamed():
    layout = {k: v for k, v in _TRACHEAL_BRONCHUS.items() if k not in (5, 6)}
    layout[2] = ("", 0, (0, 0, -70), (-6, 0, -70))  # 6 mm, no children
    layout = {new: layout[old] for new, old in enumerate(sorted(layout))}
    layout = {k: (n, {None: None, 7: 5, 8: 6}.get(p, p), a, b) for k, (n, p, a, b) in
              layout.items()}  # parents after renumbering: 7 -> 5, 8 -> 6
    named = name_branches(small_tree(layout))
    got = {b.id: b.name for b in named.tree.branches}
    assert got[0] == "Trachea" and got[1] == "Distal trachea" and got[2] is None
    assert {got[3], got[4]} == {"RMB", "LMB"}
    assert any("diverticulum" in n for n in named.notes)


def test_a_small_left_lung_is_not_taken_for_a_tracheal_bronchus():
    """A left main bronchus with little below it (a collapsed lobe) leaves a right main
    bronchus whose two subtrees both lie to the right: still the usual carina."""
    small = {0: ("", None, (0, 0, 0), (0, 0, -100)),
             1: ("", 0, (0, 0, -100), (-15, 0, -115)),
             2: ("", 0, (0, 0, -100), (8, 0, -106)),
             3: ("", 1, (-15, 0, -115), (-30, 0, -105)),
             4: ("", 1, (-15, 0, -115), (-20, 0, -135)),
             5: ("", 4, (-20, 0, -135), (-30, -10, -145)),
             6: ("", 4, (-20, 0, -135), (-22, 0, -165))}
    named = name_branches(small_tree(small))
    got = {b.id: b.name for b in named.tree.branches}
    assert got == {0: "Trachea", 1: "RMB", 2: "LMB", 3: "RUL", 4: "BronInt", 5: "RML",
                   6: "RLL"}
    assert next(lm for lm in named.landmarks if lm.key == "carina").branch_id == 0


def test_a_whole_upper_lobe_on_a_tracheal_bronchus_names_no_rul_and_no_rmb_landmark():
    # the tracheal bronchus carries the right upper lobe (bronchus suis); the RMB then divides
    # into the middle and lower lobes only, both going down
    layout = {k: v for k, v in _TRACHEAL_BRONCHUS.items() if k <= 10}
    layout[7] = ("", 3, (-15, 0, -115), (-25, -10, -130))  # the RMB's upper branch goes down
    layout[8] = ("", 3, (-15, 0, -115), (-20, 0, -150))  # (and ends: no BronInt division)
    named = name_branches(small_tree(layout))
    got = {b.id: b.name for b in named.tree.branches}
    assert got[1] == "Distal trachea" and got[2] == "Tracheal bronchus" and got[3] == "RMB"
    assert not set(got.values()) & {"RUL", "BronInt", "RML", "RLL"}
    assert {lm.key for lm in named.landmarks} == {"carina", "lmb_bifurcation"}
    assert any("upper lobe on the tracheal bronchus" in n for n in named.notes)
