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
