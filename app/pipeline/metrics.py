"""Evaluation measures against ground truth (planning now; traversal and registration later).

Planning measures follow the EXACT'09 / ATM'22 airway challenges:

- tree length detected (TD): the fraction of the reference centerline length that lies inside
  the segmentation (reference points are 0.5 mm apart, so a point fraction is a length fraction);
- branches detected (BD): the fraction of reference branches with at least 80 % of their
  centerline inside the segmentation (ATM'22's criterion);
- leakage: false-positive volume over the true lumen volume;
- centerline distance: mean distance (mm) from each extracted centerline point to the
  reference centerline;
- name accuracy: for each reference name, whether the branch given that name runs along the
  reference branch of that name (majority of its central points nearest to it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.pipeline.airway_tree import ANATOMICAL_NAMES, AirwayTree

__all__ = [
    "PlanningScores",
    "branches_detected",
    "centerline_distance_mm",
    "leakage",
    "name_accuracy",
    "score_planning",
    "tree_length_detected",
]


def _inside(mask: NDArray[np.bool_], ct_T_ijk: NDArray, points_ct: NDArray) -> NDArray[np.bool_]:
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    ijk = np.linalg.solve(m[:3, :3], (np.asarray(points_ct) - m[:3, 3]).T).T
    idx = np.rint(ijk).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(mask.shape)), axis=1)
    out = np.zeros(len(idx), dtype=bool)
    out[ok] = mask[tuple(idx[ok].T)]
    return out


def _branches(tree: AirwayTree, max_generation: int | None):
    return [b for b in tree.branches if max_generation is None or b.generation <= max_generation]


def tree_length_detected(reference: AirwayTree, mask: NDArray[np.bool_], ct_T_ijk: NDArray, *,
                         max_generation: int | None = 6) -> float:
    """TD: fraction (0-1) of the reference centerline inside ``mask``."""
    brs = _branches(reference, max_generation)
    pts = np.concatenate([b.points for b in brs])
    return float(_inside(mask, ct_T_ijk, pts).mean())


def branches_detected(reference: AirwayTree, mask: NDArray[np.bool_], ct_T_ijk: NDArray, *,
                      max_generation: int | None = 6, min_fraction: float = 0.8) -> float:
    """BD: fraction (0-1) of reference branches with >= ``min_fraction`` inside ``mask``."""
    brs = _branches(reference, max_generation)
    hits = [_inside(mask, ct_T_ijk, b.points).mean() >= min_fraction for b in brs]
    return float(np.mean(hits))


def leakage(mask: NDArray[np.bool_], truth_mask: NDArray[np.bool_]) -> float:
    """False-positive volume over true volume (0 = no leak)."""
    if mask.shape != truth_mask.shape:
        raise ValueError(f"mask shape {mask.shape} differs from truth shape {truth_mask.shape}")
    true_vol = int(truth_mask.sum())
    if true_vol == 0:
        raise ValueError("the true mask is empty")
    return float((mask & ~truth_mask).sum() / true_vol)


def centerline_distance_mm(tree: AirwayTree, reference: AirwayTree, *,
                           max_generation: int | None = 6) -> float:
    """Mean distance (mm) from ``tree``'s points (up to ``max_generation``) to ``reference``."""
    pts = np.concatenate([b.points for b in _branches(tree, max_generation)])
    return float(reference.nearest(pts).distance_mm.mean())


def name_accuracy(tree: AirwayTree, reference: AirwayTree,
                  names: tuple[str, ...] = ANATOMICAL_NAMES) -> dict[str, bool]:
    """Per reference name: True if ``tree``'s branch of that name follows the reference's."""
    out: dict[str, bool] = {}
    ref_names = reference.names
    got = tree.names
    for name in names:
        if name not in ref_names:
            continue
        if name not in got:
            out[name] = False
            continue
        pts = tree[got[name]].points
        n = len(pts)
        central = pts[n // 4: max(3 * n // 4, n // 4 + 1)]
        votes = np.bincount(reference.nearest(central).branch_id, minlength=len(reference))
        out[name] = int(votes.argmax()) == ref_names[name]
    return out


@dataclass(frozen=True)
class PlanningScores:
    """Planning quality against truth; fractions in 0-1, distances in mm."""

    tree_length_detected: float
    branches_detected: float
    leakage: float
    centerline_distance_mm: float
    names_correct: dict[str, bool]

    @property
    def name_accuracy(self) -> float:
        return float(np.mean(list(self.names_correct.values()))) if self.names_correct else 0.0


def score_planning(mask: NDArray[np.bool_], tree: AirwayTree, truth_mask: NDArray[np.bool_],
                   reference: AirwayTree, ct_T_ijk: NDArray, *,
                   max_generation: int = 6) -> PlanningScores:
    """All planning measures at once (generations 0..``max_generation``)."""
    return PlanningScores(
        tree_length_detected(reference, mask, ct_T_ijk, max_generation=max_generation),
        branches_detected(reference, mask, ct_T_ijk, max_generation=max_generation),
        leakage(mask, truth_mask),
        centerline_distance_mm(tree, reference, max_generation=max_generation),
        name_accuracy(tree, reference),
    )
