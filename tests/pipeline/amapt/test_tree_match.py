"""Weights belong to the airway tree they were trained on: signatures and matching."""

from __future__ import annotations

import json

import pytest

from app.pipeline.amapt.tree_match import match_tree, tree_signature, validate_signature
from tests.pipeline.amapt.test_dataset import _tree

Y = [((0, 0, 0), (0, 0, 40)), ((0, 0, 40), (10, 0, 55)), ((0, 0, 40), (-10, 0, 55))]


def test_a_tree_matches_its_own_signature_after_a_json_round_trip():
    tree = _tree(Y, [None, 0, 0], [6, 4, 4])
    sig = json.loads(json.dumps(tree_signature(tree)))
    assert validate_signature(sig) is sig and sig["parents"] == [None, 0, 0]
    assert match_tree(sig, tree) is None


def test_small_shifts_pass_and_another_tree_is_refused():
    sig = tree_signature(_tree(Y, [None, 0, 0], [6, 4, 4]))
    fork = (0, 0, 40.6)
    nudged = [((0, 0, 0), fork), (fork, (10.5, 0, 55)), (fork, (-10, 0, 55))]
    assert match_tree(sig, _tree(nudged, [None, 0, 0], [6, 4, 4])) is None  # 0.6 mm: same ids
    moved = [Y[0], ((0, 0, 40), (14, 0, 55)), Y[2]]  # branch 1 ends 4 mm away
    assert "branch 1 ends 4.0 mm" in match_tree(sig, _tree(moved, [None, 0, 0], [6, 4, 4]))
    longer = [*Y, ((10, 0, 55), (15, 0, 65))]
    grown = _tree(longer, [None, 0, 0, 1], [6, 4, 4, 2])
    assert "3 branches, this plan's 4" in match_tree(sig, grown)
    only_sha = {"tree_sha256": sig["tree_sha256"][::-1]}
    assert "SHA-256" in match_tree(only_sha, _tree(Y, [None, 0, 0], [6, 4, 4]))


@pytest.mark.parametrize("bad", [
    "abc", {"tree_sha256": "x"}, {"tree_sha256": "a" * 64, "parents": [None]},
    {"tree_sha256": "a" * 64, "parents": [None], "ends_mm": [[0, 0, 0, 1, 1]]},
    {"tree_sha256": "a" * 64, "parents": ["0"], "ends_mm": [[0] * 6]},
])
def test_malformed_signatures_are_refused(bad):
    with pytest.raises(ValueError):
        validate_signature(bad)
