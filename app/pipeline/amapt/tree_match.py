"""Which airway tree a set of AMAPT weights belongs to.

The network's heads are indexed by airway id, and an id means a branch of the tree its
training frames were labelled from. On any other tree the same id names another airway (or
none), so weights must not drive a patient whose plan is not the one they were trained on.

A model file therefore carries the *signature* of its training tree: the tree's SHA-256
(:func:`~app.pipeline.amapt.dataset.tree_sha256`, exact), its parent list and the two end
points of every branch. :func:`match_tree` accepts a plan whose tree has the same SHA-256, or
failing that the same topology with every branch end within ``tol_mm`` (the same CT planned by
another build of the libraries moves centerline points by fractions of a millimetre; another
patient changes the branch count or moves ends by centimetres).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.pipeline.airway_tree import AirwayTree

__all__ = ["END_TOLERANCE_MM", "match_tree", "tree_signature", "validate_signature"]

#: How far a branch end may lie from the training tree's for the ids still to mean the same.
END_TOLERANCE_MM = 2.0


def tree_signature(tree: AirwayTree) -> dict[str, Any]:
    """JSON-ready signature of ``tree``: ``tree_sha256``, ``parents`` (one per branch, None for
    the root) and ``ends_mm`` (per branch its first and last centerline point, LPS mm)."""
    from app.pipeline.amapt.dataset import tree_sha256

    ends = [[round(float(v), 3) for v in (*b.points[0], *b.points[-1])] for b in tree.branches]
    return {"tree_sha256": tree_sha256(tree),
            "parents": [b.parent_id for b in tree.branches], "ends_mm": ends}


def validate_signature(sig: Any) -> dict[str, Any]:
    """``sig`` if it is a well-formed signature (the SHA-256 alone is one), else ValueError."""
    if not isinstance(sig, dict):
        raise ValueError(f"not a tree signature: {type(sig).__name__}")
    sha = sig.get("tree_sha256")
    if not (isinstance(sha, str) and len(sha) == 64):
        raise ValueError(f"bad tree_sha256 {sha!r}")
    parents, ends = sig.get("parents"), sig.get("ends_mm")
    if (parents is None) != (ends is None):
        raise ValueError("parents and ends_mm come together")
    if parents is not None:
        if not (isinstance(parents, list) and all(p is None or isinstance(p, int)
                                                  for p in parents)):
            raise ValueError("parents must be a list of ints or None")
        arr = np.asarray(ends, dtype=np.float64)
        if arr.shape != (len(parents), 6) or not np.isfinite(arr).all():
            raise ValueError(f"ends_mm must be ({len(parents)}, 6) finite numbers")
    return sig


def match_tree(sig: dict[str, Any], tree: AirwayTree, *,
               tol_mm: float = END_TOLERANCE_MM) -> str | None:
    """None when weights of signature ``sig`` name ``tree``'s airways, else why not."""
    mine = tree_signature(tree)
    if sig["tree_sha256"] == mine["tree_sha256"]:
        return None
    if sig.get("parents") is None:
        return "the weights record only their tree's SHA-256, and this tree's differs"
    if sig["parents"] != mine["parents"]:
        return (f"the weights' tree has {len(sig['parents'])} branches, this plan's "
                f"{len(mine['parents'])}, with another branching")
    d = np.linalg.norm((np.asarray(sig["ends_mm"]) - np.asarray(mine["ends_mm"])
                        ).reshape(-1, 2, 3), axis=-1).max(axis=1)
    worst = int(np.argmax(d))
    if d[worst] > tol_mm:
        return (f"branch {worst} ends {d[worst]:.1f} mm from where it did in the weights' tree "
                f"(at most {tol_mm:g} mm)")
    return None
