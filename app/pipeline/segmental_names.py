"""Segmental bronchus names (RB1-RB10, LB1+2-LB10) below named lobar bronchi, where confident.

The segments of a lobe are told apart by where they go, and which branching of the lobe's
subtree holds them varies from patient to patient (the right upper lobe's bronchus may
trifurcate or divide in two first, the basal trunk divides in any order). So the rule is
mostly geometric:

1. A *cut* of a lobe is a set of branches below its lobar bronchus, at most
   :data:`MAX_DEPTH` branchings down, that holds every airway of the lobe's subtree exactly
   once (a branch stands for its whole subtree). Leaves shorter than :data:`SPUR_MM` are left
   out first: they are segmentation spurs, not segments; and a cut goes down only where a
   branch divides (a branch with one child left is one airway with it).
2. Each branch of a cut points from its start to the centroid of its subtree's centerline
   points. A *labelling* gives the lobe's textbook segment directions (:data:`SEGMENTS`, LPS)
   to the branches of a cut of as many branches, or of one fewer (a segment the segmentation
   missed, at a cost of :data:`MISSING_COST`), and scores the summed cosines. Every branch
   must lie within about 60 degrees of its segment's direction (:data:`MIN_COSINE`), and the
   superior segments of the lower lobes must be the lobe's first branches
   (:data:`FIRST_BRANCHES`): that is the one topological fact the rule uses.
3. The best labelling over every cut names a branch only when every labelling that gives
   that name to another airway (a branch neither above nor below it), or to none, scores at
   least :data:`MARGIN` less. Otherwise the name is left out and the plan's note says so.
4. The whole lobe is left unnamed when a daughter of one of the chosen branches points some
   segment's way better than the branch chosen for it (by :data:`CLASH_MARGIN`): the chosen
   branch is then likely the trunk of two segments, and the count was filled with another
   segment's daughters.

The directions are the textbook's (apical up, posterior back, anterior forward, the basal
segments down and medial, anterior, lateral or back), not fitted to any data set. What the
rule gets wrong (``bench/segmental_names.py``): where the segmentation missed a segment, a
neighbour's two daughters can take its name and the neighbour's.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree

__all__ = ["CLASH_MARGIN", "FIRST_BRANCHES", "MARGIN", "MAX_DEPTH", "MIN_COSINE",
           "SEGMENTAL_NAMES", "SEGMENTS", "name_segments"]

#: Per lobe (the name of its lobar branch; "LUL upper division" is the LUL's branch that is
#: not the lingula): its segments and their directions (LPS: +x left, +y posterior, +z up).
SEGMENTS: Mapping[str, tuple[tuple[str, tuple[float, float, float]], ...]] = {
    "RUL": (("RB1", (-0.1, 0.0, 1.0)), ("RB2", (-0.5, 0.8, 0.3)), ("RB3", (-0.5, -0.8, 0.1))),
    "RML": (("RB4", (-0.8, -0.5, -0.2)), ("RB5", (0.1, -0.8, -0.5))),
    "RLL": (("RB6", (-0.1, 1.0, 0.2)), ("RB7", (0.4, 0.0, -0.9)),
            ("RB8", (-0.3, -0.6, -0.75)), ("RB9", (-0.75, 0.1, -0.65)),
            ("RB10", (-0.1, 0.75, -0.65))),
    "LUL upper division": (("LB1+2", (0.2, 0.45, 0.9)), ("LB3", (0.3, -0.9, 0.2))),
    "Lingula": (("LB4", (0.8, -0.5, 0.0)), ("LB5", (0.2, -0.7, -0.7))),
    "LLL": (("LB6", (0.1, 1.0, 0.2)), ("LB7+8", (0.1, -0.6, -0.8)),
            ("LB9", (0.75, 0.1, -0.65)), ("LB10", (0.1, 0.75, -0.65))),
}
#: Every segmental name, right lung first.
SEGMENTAL_NAMES = tuple(name for segs in SEGMENTS.values() for name, _ in segs)

#: How many branchings below the lobar bronchus a segment may start.
MAX_DEPTH = 4
#: A leaf shorter than this is a spur of the segmentation, left out of every cut (mm).
SPUR_MM = 5.0
#: A segment's branch points within about 60 degrees of its textbook direction.
MIN_COSINE = 0.5
#: How much better (summed cosine) the chosen labelling must be than any that names it otherwise.
MARGIN = 0.3
#: A daughter of a named branch that points another segment's way better than that segment's
#: branch by this much (cosine) makes the lobe's labelling doubtful: it is left unnamed.
CLASH_MARGIN = 0.1
#: What a segment missing from a labelling costs (summed cosine).
MISSING_COST = 0.5
#: Segments whose bronchus is the first branch of the lobe's (the superior segments of the
#: lower lobes leave the lower lobe bronchus's back wall before it divides into the basal ones).
FIRST_BRANCHES = ("RB6", "LB6")


def _kept_children(tree: AirwayTree, bid: int) -> list[int]:
    return [c for c in tree[bid].child_ids
            if tree[c].child_ids or tree[c].length_mm >= SPUR_MM]


def _first_division(tree: AirwayTree, bid: int) -> list[int]:
    """The kept children of ``bid``, or of the branch it continues into where it has one
    (a lobar bronchus with a spur off it divides further on)."""
    kids = _kept_children(tree, bid)
    while len(kids) == 1:
        kids = _kept_children(tree, kids[0])
    return kids


def _cuts(tree: AirwayTree, bid: int, depth: int, budget: int) -> list[tuple[int, ...]]:
    """Every cut of ``bid``'s subtree of at most ``budget`` branches: itself, or (where it
    divides, ``depth`` divisions below the lobar bronchus) a cut of each kept child."""
    out: list[tuple[int, ...]] = [(bid,)]
    kids = _kept_children(tree, bid)
    if depth < MAX_DEPTH and 2 <= len(kids) <= budget:  # a cut goes down at divisions only
        out.extend(_joint_cuts(tree, kids, depth + 1, budget))
    return out


def _joint_cuts(tree: AirwayTree, roots: Sequence[int], depth: int, budget: int
                ) -> list[tuple[int, ...]]:
    """Every union of one cut per branch of ``roots`` with at most ``budget`` branches."""
    if not roots:
        return [()]
    out = []
    for part in _cuts(tree, roots[0], depth, budget - (len(roots) - 1)):
        out.extend(part + rest for rest in _joint_cuts(tree, roots[1:], depth,
                                                        budget - len(part)))
    return out


def _labellings(cos: NDArray[np.float64], k: int):
    """(score, assignment) for each way to give len(cut) of the k segments to the cut's
    branches (``cos``: branches x segments); assignment[i] is branch i's segment."""
    m = cos.shape[0]
    for perm in itertools.permutations(range(k), m):
        yield float(cos[np.arange(m), perm].sum()) - MISSING_COST * (k - m), perm


def _unit_direction(tree: AirwayTree, b: int) -> NDArray[np.float64]:
    v = tree.subtree_points(b).mean(axis=0) - tree[b].points[0]
    return v / max(float(np.linalg.norm(v)), 1e-9)


def _clash(tree: AirwayTree, labelling: Mapping[int, int], protos: NDArray[np.float64],
           segments: Sequence[tuple[str, Sequence[float]]]) -> str | None:
    """Why ``labelling`` (segment index -> branch) is doubtful, or None: a daughter of one
    named branch points a segment's way better than the branch given that segment's name
    (the named branch is then likely a trunk of two segments, and the labelling has filled
    the lobe's count with another segment's daughters), or a daughter points the way of a
    segment the labelling did not find at least :data:`CLASH_MARGIN` past
    :data:`MIN_COSINE` (the same, one segment short)."""
    own = {p: float(_unit_direction(tree, b) @ protos[p]) for p, b in labelling.items()}
    for q, parent in labelling.items():
        for c in _kept_children(tree, parent):
            d = _unit_direction(tree, c)
            for p in range(len(segments)):
                if p == q:
                    continue
                if p not in labelling:  # a segment not found, whose way a daughter points
                    if float(d @ protos[p]) >= MIN_COSINE + CLASH_MARGIN:
                        return (f"a branch inside {segments[q][0]} points the way of "
                                f"{segments[p][0]}, which was not found")
                elif float(d @ protos[p]) > own[p] + CLASH_MARGIN:
                    return (f"a branch inside {segments[q][0]} points {segments[p][0]}'s way "
                            f"better than the branch that would be {segments[p][0]}")
    return None


Segment = tuple[str, Sequence[float]]


def _name_lobe(tree: AirwayTree, roots: Sequence[int], segments: Sequence[Segment]
               ) -> tuple[dict[int, str], str | None]:
    """Names for the segments of one lobe whose first branches are ``roots`` (the kept
    children of its lobar bronchus), and why some were not named (None if all were)."""
    k = len(segments)
    protos = np.array([s[1] for s in segments], dtype=np.float64)
    protos /= np.linalg.norm(protos, axis=1, keepdims=True)
    if len(roots) < 2:
        return {}, "does not divide"
    cuts = [c for c in _joint_cuts(tree, roots, 1, k) if len(c) >= k - 1]
    if not cuts:
        return {}, f"has no {k} branches that could be its segments"
    direction = {b: _unit_direction(tree, b) for b in {b for c in cuts for b in c}}
    first_only = [segments[p][0] in FIRST_BRANCHES for p in range(k)]
    solutions: list[tuple[float, dict[int, int]]] = []  # score, segment index -> branch
    for cut in cuts:
        cos = np.array([direction[b] for b in cut]) @ protos.T
        first = [b in roots for b in cut]
        for score, perm in _labellings(cos, k):
            if all(cos[i, p] >= MIN_COSINE and (first[i] or not first_only[p])
                   for i, p in enumerate(perm)):
                solutions.append((score, {p: cut[i] for i, p in enumerate(perm)}))
    if not solutions:
        return {}, f"no {k} branches point the segments' ways (within about 60 degrees)"
    best_score, best = max(solutions, key=lambda s: s[0])
    clash = _clash(tree, best, protos, segments)
    if clash is not None:
        return {}, clash
    names: dict[int, str] = {}
    unsure = []
    for p, b in best.items():  # a rival names another airway: not b, nor above or below it
        line = set(tree.subtree(b)) | set(tree.ancestors(b))
        rival = max((s for s, sol in solutions if sol.get(p) not in line), default=-np.inf)
        if best_score - rival >= MARGIN:
            names[b] = segments[p][0]
        else:
            unsure.append(segments[p][0])
    missing = [segments[p][0] for p in range(k) if p not in best]
    why = []
    if unsure:
        why.append(f"{', '.join(unsure)} not sure (another labelling is nearly as good)")
    if missing:
        why.append(f"{', '.join(missing)} not found")
    return names, "; ".join(why) or None


def name_segments(tree: AirwayTree, names: Mapping[int, str]) -> tuple[dict[int, str], list[str]]:
    """Segmental names for the branches below the lobar bronchi named in ``names`` (branch id
    -> name; the LUL's upper division is the LUL's child that is not the lingula), and a note
    saying how many were assigned and why the others were not (none without a lobe named)."""
    by_name = {v: k for k, v in names.items()}
    lobes = {n: _first_division(tree, by_name[n]) for n in SEGMENTS if n in by_name}
    notes_extra = []
    if "LUL" in by_name and "Lingula" in by_name:
        upper = [c for c in _kept_children(tree, by_name["LUL"]) if c != by_name["Lingula"]]
        if len(upper) == 1:  # the upper division: its segments are below it
            lobes["LUL upper division"] = _first_division(tree, upper[0])
        elif len(upper) > 1:  # the LUL divides in three or more: they are its first branches
            lobes["LUL upper division"] = upper
        else:
            notes_extra.append("LUL upper division: not found")
    out: dict[int, str] = {}
    why_not = []
    for lobe_name, roots in lobes.items():
        got, why = _name_lobe(tree, roots, SEGMENTS[lobe_name])
        out.update(got)
        if why is not None:
            why_not.append(f"{lobe_name}: {why}")
    why_not += notes_extra
    if not lobes:
        return out, []
    wanted = sum(len(SEGMENTS[n]) for n in lobes) + 2 * len(notes_extra)
    note = f"segmental names: {len(out)} of {wanted} assigned"
    return out, [note + (f" (left unnamed where not confident: {'; '.join(why_not)})"
                         if why_not else "")]
