"""Anatomical names and registration landmarks for an unnamed airway tree.

Rules (LPS: +x patient left, +y posterior, +z superior), after the lobar labelling of peer
tools, each applied only when the topology allows it:

- the root is the trachea; its two largest children (by subtree length) are the main bronchi,
  the right one (RMB) on the -x side;
- unless the trachea's first branching is a side branch: a child whose subtree holds under a
  quarter of the length below the trachea while the other child divides into two subtrees
  lying to either side of it (each centroid at least 10 mm off it in x). That child is a
  tracheal bronchus (or a blind spur: unnamed when it is shorter than 10 mm and does not
  divide), the other the distal trachea, whose end is the main carina;
- RMB -> RUL (subtree centroid highest) and BronInt (the other, larger remaining subtree);
- BronInt -> RML (subtree centroid most anterior, -y) and RLL;
- LMB -> LUL (subtree centroid higher) and LLL;
- LUL -> Lingula (subtree centroid lower) and the upper division (unnamed).

Below the lobar bronchi, segmental names where confident (:mod:`app.pipeline.segmental_names`).
Landmarks are the bifurcations at the distal ends of the
trachea (the distal trachea when there is one), RMB, BronInt, LMB and LUL.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree, Branch
from app.pipeline.segmental_names import name_segments

__all__ = ["CARINA_BRANCHES", "Landmark", "NamingResult", "carina_branch", "name_branches"]

#: The names of the branch whose distal end is the main carina, the first one named wins: the
#: distal trachea below a tracheal bronchus, else the trachea.
CARINA_BRANCHES = ("Distal trachea", "Trachea")


@dataclass(frozen=True)
class Landmark:
    """A registration landmark: a bifurcation point (LPS mm) at the end of ``branch_id``."""

    key: str
    description: str
    branch_id: int
    point_ct: tuple[float, float, float]


@dataclass(frozen=True)
class NamingResult:
    tree: AirwayTree
    landmarks: tuple[Landmark, ...]
    notes: tuple[str, ...]


_LANDMARKS = (
    ("carina", "main carina", "Trachea"),
    ("rmb_bifurcation", "right upper lobe carina (RUL / bronchus intermedius)", "RMB"),
    ("bronint_bifurcation", "right middle lobe carina (RML / RLL)", "BronInt"),
    ("lmb_bifurcation", "left secondary carina (LUL / LLL)", "LMB"),
    ("lul_bifurcation", "lingular carina (upper division / lingula)", "LUL"),
)


def carina_branch(tree: AirwayTree) -> Branch:
    """The branch of a named ``tree`` that ends at the main carina (KeyError if none)."""
    for name in CARINA_BRANCHES:
        try:
            return tree.by_name(name)
        except KeyError:
            continue
    raise KeyError("no branch ends at the main carina (no trachea named)")


def _subtree_length(tree: AirwayTree, bid: int) -> float:
    return sum(tree[b].length_mm for b in tree.subtree(bid))


def _centroid(tree: AirwayTree, bid: int) -> NDArray[np.float64]:
    return tree.subtree_points(bid).mean(axis=0)


#: A side branch of the trachea holds less than this share of the length below the trachea.
SIDE_BRANCH_SHARE = 0.25
#: The main bronchi's subtrees lie at least this far to either side of the carina (x, mm).
MAIN_BRONCHI_SPREAD_MM = 10.0
#: A side branch shorter than this that does not divide is a spur, not a bronchus (mm).
SPUR_MM = 10.0


def _side_branch_of_trachea(tree: AirwayTree) -> tuple[int, int] | None:
    """(distal trachea, side branch) when the trachea's first branching is not the carina
    (see the module rules), else None."""
    kids = sorted(tree[0].child_ids, key=lambda c: _subtree_length(tree, c), reverse=True)
    if len(kids) != 2:
        return None
    big, side = kids
    below = _subtree_length(tree, big) + _subtree_length(tree, side)
    if _subtree_length(tree, side) >= SIDE_BRANCH_SHARE * below:
        return None
    grand = sorted(tree[big].child_ids, key=lambda c: _subtree_length(tree, c), reverse=True)
    if len(grand) < 2:
        return None
    x = float(tree[big].points[-1][0])
    cx = sorted(float(_centroid(tree, g)[0]) for g in grand[:2])
    if not (cx[0] <= x - MAIN_BRONCHI_SPREAD_MM and cx[1] >= x + MAIN_BRONCHI_SPREAD_MM):
        return None
    return big, side


def name_branches(tree: AirwayTree) -> NamingResult:
    """Return ``tree`` with anatomical names, its landmarks, and notes on what was not named."""
    names: dict[int, str] = {0: "Trachea"}
    notes: list[str] = []
    carina_branch, carina_name = 0, "Trachea"
    side = _side_branch_of_trachea(tree)
    if side is not None:
        carina_branch, spur = side
        carina_name = names[carina_branch] = CARINA_BRANCHES[0]
        where = "right" if _centroid(tree, spur)[0] < tree[0].points[-1][0] else "left"
        if tree[spur].child_ids or tree[spur].length_mm >= SPUR_MM:
            names[spur] = "Tracheal bronchus"
            notes.append(f"a tracheal bronchus ({where}) leaves the trachea "
                         f"{tree[carina_branch].length_mm:.0f} mm above the main carina; check "
                         "it in the 3D view")
        else:
            notes.append(f"a short blind branch ({tree[spur].length_mm:.0f} mm, {where}) leaves "
                         "the trachea above the main carina (a diverticulum?); left unnamed")

    def two_largest(bid: int) -> list[int] | None:
        kids = list(tree[bid].child_ids)
        if len(kids) < 2:
            notes.append(f"{names.get(bid, bid)} does not bifurcate: names below it not assigned")
            return None
        if len(kids) > 2:
            notes.append(f"{names[bid]} has {len(kids)} children; naming the two largest")
        return sorted(kids, key=lambda c: _subtree_length(tree, c), reverse=True)[:2]

    main = two_largest(carina_branch)
    if main:
        rmb, lmb = sorted(main, key=lambda c: _centroid(tree, c)[0])
        names[rmb], names[lmb] = "RMB", "LMB"
        rules = (
            (rmb, "RUL", "BronInt", lambda c: -_centroid(tree, c)[2]),
            (lmb, "LUL", "LLL", lambda c: -_centroid(tree, c)[2]),
        )
        for parent, first, second, key in rules:
            kids = two_largest(parent)
            if kids:
                a, b = sorted(kids, key=key)
                names[a], names[b] = first, second
        rul = next((k for k, v in names.items() if v == "RUL"), None)
        if rul is not None and _centroid(tree, rul)[2] <= tree[rmb].points[-1][2]:
            # the upper lobe's bronchus rises from the RMB's end; one that does not is another
            # lobe's (after a right upper lobectomy, or with a tracheal bronchus)
            for k in [k for k, v in names.items() if v in ("RUL", "BronInt")]:
                del names[k]
            why = ("the upper lobe on the tracheal bronchus, or a right upper lobectomy"
                   if "Tracheal bronchus" in names.values()
                   else "a right upper lobectomy, or a tracheal bronchus?")
            notes.append(f"the right main bronchus's upper branch does not rise ({why}): RUL, "
                         "BronInt and the right lobes below them are not named, nor the RMB's "
                         "bifurcation a landmark; check the airway in the 3D view")
        if "BronInt" in names.values():
            bi = next(k for k, v in names.items() if v == "BronInt")
            kids = two_largest(bi)
            if kids:
                rml, rll = sorted(kids, key=lambda c: _centroid(tree, c)[1])
                names[rml], names[rll] = "RML", "RLL"
        if "LUL" in names.values():
            lul = next(k for k, v in names.items() if v == "LUL")
            kids = two_largest(lul)
            if kids:
                names[min(kids, key=lambda c: _centroid(tree, c)[2])] = "Lingula"
    segments, segment_notes = name_segments(tree, names)
    names.update(segments)
    notes.extend(segment_notes)
    named = AirwayTree(tuple(replace(b, name=names.get(b.id)) for b in tree.branches))
    by_name = named.names
    # the RMB's end is the RUL / BronInt carina only when its upper branch is the RUL
    wanted = [(key, text, carina_name if name == "Trachea" else name)
              for key, text, name in _LANDMARKS
              if not (name == "RMB" and "RUL" not in by_name)]
    landmarks = tuple(
        Landmark(key, text, by_name[name], tuple(float(v) for v in named[by_name[name]].points[-1]))
        for key, text, name in wanted if name in by_name and named[by_name[name]].child_ids
    )
    return NamingResult(named, landmarks, tuple(notes))
