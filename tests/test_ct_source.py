"""The CT browser's allowed roots."""

from __future__ import annotations

from app.ct_source import AllowedRoots


def test_roots_with_the_same_name_are_listed_apart(tmp_path):
    a, b, c = tmp_path / "site1" / "ct", tmp_path / "site2" / "ct", tmp_path / "other"
    for p in (a, b, c):
        p.mkdir(parents=True)
    entries = AllowedRoots([a, b, c]).browse()
    assert [e.name for e in entries] == [str(a), str(b), "other"]
    assert [e.path for e in entries] == [str(a), str(b), str(c)]
