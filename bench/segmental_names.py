"""Benchmark: segmental names (``app.pipeline.segmental_names``) on perturbed true airway trees.

``python bench/segmental_names.py --seeds 40 --draws 5`` takes the phantom's true airway tree
for each seed (no CT is built), strips its segmental names, and names it again, as it is and
after perturbations a plan of a real patient shows:

- ``turned``: the whole tree turned by up to 15 degrees about a random axis (the patient's
  position, a scanner's tilt);
- ``cut``: every branch deeper than generation 4-6 removed (a segmentation stops early);
- ``lost``: one segment's whole subtree removed (a segment the segmentation missed), besides
  the cut;
- ``merged``: each unnamed branch between a lobar bronchus and its segments taken out with
  chance one half, its children leaving its parent's end with its centerline in front of
  theirs (two close bifurcations read as a trifurcation), besides the cut;
- ``all``: all of the above.

Per perturbation it prints how many segment names were assigned (of those whose branch is
still in the tree), how many of them name the right branch (precision: a wrong name is worse
than none) and the time per tree, and writes ``bench/out/segmental_names.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents
from app.pipeline.phantom import PhantomConfig, phantom_airway_tree
from app.pipeline.segmental_names import SEGMENTAL_NAMES, name_segments
from app.pipeline.transforms import rotation_about_axis

PERTURBATIONS = ("none", "turned", "cut", "lost", "merged", "all")


def _rebuild(tree: AirwayTree, drop: set[int], merge: set[int]) -> tuple[AirwayTree, dict]:
    """``tree`` without the subtrees of ``drop`` and with each branch of ``merge`` joined to
    its parent (its points appended, its children its parent's); returns the tree and, per
    new id, the old id whose name it carries."""
    points = {b.id: b.points for b in tree.branches}
    radii = {b.id: b.radii for b in tree.branches}
    kids: dict[int, list[int]] = {b.id: list(b.child_ids) for b in tree.branches}
    gone = set()
    for b in tree.branches:  # parents first
        if b.id in drop or (b.parent_id is not None and b.parent_id in gone):
            gone.add(b.id)
    for b in tree.branches:
        if b.id in gone:
            kids[b.id] = []
        else:
            kids[b.id] = [c for c in kids[b.id] if c not in gone]
    names = {b.id: b.name for b in tree.branches}
    for m in sorted(merge - gone, reverse=True):  # deepest first
        p = tree[m].parent_id
        if p is None or p in gone or len(kids[p]) != 2 or not kids[m]:
            continue
        for c in kids[m]:  # m's children now leave p's end, beside m's sibling
            points[c] = np.concatenate([points[m], points[c][1:]])
            radii[c] = np.concatenate([radii[m], radii[c][1:]])
        kids[p] = [c for c in kids[p] if c != m] + kids[m]
        gone.add(m)
    for b in tree.branches:  # a branch left with one child is one airway with it, as a plan
        while b.id not in gone and b.id != 0 and len(kids[b.id]) == 1:  # would have it
            (c,) = kids[b.id]
            points[b.id] = np.concatenate([points[b.id], points[c][1:]])
            radii[b.id] = np.concatenate([radii[b.id], radii[c][1:]])
            names[b.id] = names[b.id] or names[c]  # the trunk and a segment: the segment
            kids[b.id] = kids[c]
            gone.add(c)
    order, old_of = [0], {}
    i = 0
    while i < len(order):
        order.extend(kids[order[i]])
        i += 1
    new_id = {old: new for new, old in enumerate(order)}
    branches, parent = [], {0: None}
    for old in order:
        for c in kids[old]:
            parent[c] = new_id[old]
    gen = {0: 0}
    for old in order:
        for c in kids[old]:
            gen[c] = gen[old] + 1
    for old in order:
        pts = points[old]
        branches.append(Branch(new_id[old], parent[old], tuple(new_id[c] for c in kids[old]),
                               gen[old], names[old], pts, polyline_tangents(pts),
                               radii[old]))
        old_of[new_id[old]] = old
    return AirwayTree(tuple(branches)), old_of


def _perturbed(tree: AirwayTree, kind: str, rng: np.random.Generator) -> AirwayTree:
    names = {b.id: b.name for b in tree.branches}
    drop: set[int] = set()
    merge: set[int] = set()
    if kind in ("cut", "lost", "merged", "all"):
        deepest = int(rng.integers(4, 7))
        drop |= {b.id for b in tree.branches if b.generation > deepest}
    if kind in ("lost", "all"):
        segs = [b.id for b in tree.branches if names[b.id] in SEGMENTAL_NAMES]
        drop.add(int(rng.choice(segs)))
    if kind in ("merged", "all"):
        for b in tree.branches:
            below_seg = any(names[a] in SEGMENTAL_NAMES for a in tree.ancestors(b.id))
            if (b.name is None and not below_seg and b.child_ids
                    and any(names[c] in SEGMENTAL_NAMES for c in b.child_ids)
                    and rng.random() < 0.5):
                merge.add(b.id)
    out, _ = _rebuild(tree, drop, merge)
    if kind in ("turned", "all"):
        r = rotation_about_axis(rng.normal(size=3), np.radians(rng.uniform(0, 15)))
        c = out[0].points[-1]
        out = AirwayTree(tuple(replace(b, points=(b.points - c) @ r.T + c,
                                       tangents=b.tangents @ r.T) for b in out.branches))
    return out


def score(tree: AirwayTree) -> dict:
    """Name ``tree`` (its lobar names kept, segmental names stripped) and score the result
    against its own segmental names."""
    truth = {b.id: b.name for b in tree.branches if b.name in SEGMENTAL_NAMES}
    lobar = {b.id: b.name for b in tree.branches if b.name and b.name not in SEGMENTAL_NAMES}
    t = time.perf_counter()
    got, _ = name_segments(tree, lobar)
    dt = time.perf_counter() - t
    right = sum(truth.get(b) == n for b, n in got.items())
    return {"present": len(truth), "assigned": len(got), "right": right, "time_s": dt,
            "wrong": sorted(f"{n} on {truth.get(b, '#' + str(b))}" for b, n in got.items()
                            if truth.get(b) != n)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40, help="phantom seeds 0..N-1")
    ap.add_argument("--draws", type=int, default=5, help="perturbation draws per seed")
    args = ap.parse_args()
    rows = {k: [] for k in PERTURBATIONS}
    for seed in range(args.seeds):
        tree = phantom_airway_tree(PhantomConfig(seed=seed))
        rng = np.random.default_rng([seed, 77])
        for kind in PERTURBATIONS:
            for _ in range(1 if kind == "none" else args.draws):
                rows[kind].append(score(_perturbed(tree, kind, rng) if kind != "none" else tree))
    print(f"{'perturbation':12s} {'trees':>5s} {'present':>7s} {'assigned':>8s} {'right':>6s} "
          f"{'precision':>9s} {'ms/tree':>7s}")
    summary = {}
    for kind, rs in rows.items():
        present, assigned, right = (sum(r[k] for r in rs) for k in ("present", "assigned",
                                                                    "right"))
        ms = 1000 * float(np.mean([r["time_s"] for r in rs]))
        summary[kind] = {"trees": len(rs), "present": present, "assigned": assigned,
                         "right": right, "ms_per_tree": ms,
                         "wrong": [w for r in rs for w in r["wrong"]]}
        print(f"{kind:12s} {len(rs):5d} {present:7d} {assigned:8d} {right:6d} "
              f"{right / max(assigned, 1):9.1%} {ms:7.1f}")
        for w in summary[kind]["wrong"][:6]:
            print(f"    wrong: {w}")
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    (out / "segmental_names.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
