"""Evaluation measures against ground truth: planning, traversal, registration.

Planning measures follow the EXACT'09 / ATM'22 airway challenges:

- tree length detected (TD): the fraction of the reference centerline length that lies inside
  the segmentation (reference points are 0.5 mm apart, so a point fraction is a length fraction);
- branches detected (BD): the fraction of reference branches with at least 80 % of their
  centerline inside the segmentation (ATM'22's criterion);
- leakage: false-positive volume over the true lumen volume;
- centerline distance: mean distance (mm) from each extracted centerline point to the
  reference centerline;
- name accuracy: for each reference name, whether the branch given that name runs along the
  reference branch of that name (majority of its central points nearest to it);
- surface offset: per generation, the signed distance from the planned lumen surface's vertices
  to the true lumen surface (negative: the plan's wall lies inside the true lumen, a narrower
  airway), each vertex counted in the generation of its nearest reference centerline point.

Traversal and registration measures follow the SpReg paper (section III):

- path traversal error: distance from the true tip position, over time, to the nearest point
  of the true centerline (mean, SD, max; the paper's Fig. 4a);
- target error: distance between where a registration maps a target and where it truly is,
  ``|ct_T_em_est em_T_ct_true p - p|`` for CT targets ``p`` (the paper uses six bifurcations);
- paired statistics: mean difference with a paired t-test and a Wilcoxon signed-rank test.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.pipeline.airway_tree import ANATOMICAL_NAMES, AirwayTree
from app.pipeline.segmental_names import SEGMENTAL_NAMES

__all__ = [
    "PairedComparison",
    "PathError",
    "PlanningScores",
    "SurfaceOffset",
    "compare_paired",
    "path_traversal_error",
    "target_errors_mm",
    "branches_detected",
    "centerline_distance_mm",
    "leakage",
    "name_accuracy",
    "segment_name_accuracy",
    "score_planning",
    "surface_offset_mm",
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


#: The share of a named airway's votes its segment must have (:func:`segment_name_accuracy`).
SEGMENT_MAJORITY = 0.8


def segment_name_accuracy(tree: AirwayTree, reference: AirwayTree) -> dict[str, bool]:
    """Per segmental name ``tree`` assigned: True if the airway it names lies in the
    reference's segment of that name. A segment is a subtree, so the vote is over the named
    branch's whole subtree: each of its centerline points counts for the segment of the
    reference branch nearest it (the first segmental name on that branch's way up), and at
    least :data:`SEGMENT_MAJORITY` of those in any segment must be in the named one (a trunk
    of two segments is not either). (A name on a 2 mm stem, whose middle lies nearest
    the neighbouring segment at the junction, is still judged by the airway it leads to.)"""
    segment_of = np.full(len(reference), -1, dtype=np.int64)
    ref_names = reference.names
    for b in reference.branches:
        up = next((a for a in reference.ancestors(b.id)
                   if reference[a].name in SEGMENTAL_NAMES), None)
        if up is not None:
            segment_of[b.id] = up
    out: dict[str, bool] = {}
    for name, bid in tree.names.items():
        if name not in SEGMENTAL_NAMES:
            continue
        votes = segment_of[reference.nearest(tree.subtree_points(bid)).branch_id]
        votes = votes[votes >= 0]
        out[name] = bool(name in ref_names and len(votes) > 0
                         and np.mean(votes == ref_names[name]) >= SEGMENT_MAJORITY)
    return out


@dataclass(frozen=True)
class SurfaceOffset:
    """Signed distance (mm) of one generation's planned surface from the true one: negative
    where the planned wall lies inside the true lumen."""

    generation: int
    median_mm: float
    p10_mm: float
    p90_mm: float
    n: int


def surface_offset_mm(vertices_ct: NDArray, true_signed_distance: Callable[[NDArray], NDArray],
                      reference: AirwayTree, *, max_generation: int = 4
                      ) -> tuple[SurfaceOffset, ...]:
    """How far a planned lumen surface lies from the true one, per generation 0..``max_generation``.

    ``true_signed_distance`` maps (N, 3) LPS points to the signed distance to the true lumen
    surface (mm, negative inside, e.g. :meth:`PhantomTruth.lumen_sdf`); each vertex of the
    planned surface is counted in the generation of its nearest ``reference`` centerline point.
    Generations without vertices are left out.
    """
    v = np.asarray(vertices_ct, dtype=np.float64).reshape(-1, 3)
    if not len(v):
        raise ValueError("the planned surface has no vertices")
    d = np.asarray(true_signed_distance(v), dtype=np.float64).reshape(-1)
    if d.shape != (len(v),):
        raise ValueError(f"true_signed_distance gave {d.shape} values for {len(v)} points")
    generation = np.full(max(b.id for b in reference.branches) + 1, -1, dtype=np.int64)
    for b in reference.branches:
        generation[b.id] = b.generation
    g = generation[reference.nearest(v).branch_id]
    out = []
    for k in range(max_generation + 1):
        dk = d[(g == k) & np.isfinite(d)]
        if len(dk):
            p10, med, p90 = np.percentile(dk, [10, 50, 90])
            out.append(SurfaceOffset(k, float(med), float(p10), float(p90), len(dk)))
    return tuple(out)


@dataclass(frozen=True)
class PlanningScores:
    """Planning quality against truth; fractions in 0-1, distances in mm."""

    tree_length_detected: float
    branches_detected: float
    leakage: float
    centerline_distance_mm: float
    names_correct: dict[str, bool]
    #: Per segmental name the plan assigned: whether it names an airway of the true segment of
    #: that name (:func:`segment_name_accuracy`).
    segment_names_correct: dict[str, bool] = field(default_factory=dict)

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
        segment_name_accuracy(tree, reference),
    )


# --- traversal and registration -----------------------------------------------------------------
@dataclass(frozen=True)
class PathError:
    """Path traversal error over a tip path (mm)."""

    mean_mm: float
    sd_mm: float
    max_mm: float
    n: int


def path_traversal_error(path_ct: NDArray, reference: AirwayTree, *,
                         min_step_mm: float = 0.0) -> PathError:
    """Distance of each tip position to the nearest reference centerline point.

    ``min_step_mm`` > 0 first thins the path so that resting in one place does not weigh more
    than moving (the default keeps every sample: an error over *time*, as in the paper).
    """
    p = np.asarray(path_ct, dtype=np.float64).reshape(-1, 3)
    if min_step_mm > 0 and len(p) > 1:
        keep, last = [0], p[0]
        for i in range(1, len(p)):
            if np.linalg.norm(p[i] - last) >= min_step_mm:
                keep.append(i)
                last = p[i]
        p = p[keep]
    if not len(p):
        raise ValueError("the tip path is empty")
    d = reference.nearest(p).distance_mm
    return PathError(float(d.mean()), float(d.std(ddof=1)) if len(d) > 1 else math.nan,
                     float(d.max()), len(d))


def target_errors_mm(ct_T_em: NDArray, true_ct_T_em: NDArray, targets_ct: NDArray
                     ) -> NDArray[np.float64]:
    """Per target (K, 3 in ``ct``): how far the estimated registration misplaces it (mm)."""
    t = np.asarray(targets_ct, dtype=np.float64).reshape(-1, 3)
    em = (t - true_ct_T_em[:3, 3]) @ true_ct_T_em[:3, :3]  # em_T_ct_true p
    mapped = em @ np.asarray(ct_T_em)[:3, :3].T + np.asarray(ct_T_em)[:3, 3]
    return np.linalg.norm(mapped - t, axis=1)


@dataclass(frozen=True)
class PairedComparison:
    """``a - b`` over paired cases: mean, SD, and the two tests' p-values; ``n`` pairs used,
    ``n_dropped`` left out for a non-finite value on either side (a failed case)."""

    n: int
    mean_a: float
    mean_b: float
    mean_difference: float
    sd_difference: float
    t_test_p: float
    wilcoxon_p: float
    n_dropped: int = 0


def _sample(values: ArrayLike | Sequence[float | None]) -> NDArray[np.float64]:
    """A 1-D float sample in which a missing value (None) is NaN."""
    if isinstance(values, np.ndarray):
        return values.astype(np.float64, copy=False)
    return np.array([math.nan if v is None else v for v in values], dtype=np.float64)


def compare_paired(a: ArrayLike | Sequence[float | None], b: ArrayLike | Sequence[float | None]
                   ) -> PairedComparison:
    """Paired t-test and Wilcoxon signed-rank test of ``a`` against ``b``, both two-sided.

    A p-value is NaN where its test is not defined: fewer than 2 pairs, every difference zero,
    or (t-test) every difference the same, where the SD of the differences is zero and t is
    infinite (scipy would give p = 0). Differences within rounding of the values (1e-12 of
    their size) count as zero. The SD of the differences is NaN for one pair. Pairs with a NaN
    or infinite value (a failed case: pass NaN or None for it) are left out and counted in
    ``n_dropped``; with none left the means are NaN.
    """
    from scipy import stats

    a, b = _sample(a), _sample(b)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"need two equal-length 1-D samples, got {a.shape} and {b.shape}")
    keep = np.isfinite(a) & np.isfinite(b)
    dropped = int((~keep).sum())
    a, b = a[keep], b[keep]
    n = len(a)
    if n == 0:
        return PairedComparison(0, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan,
                                dropped)
    d = a - b
    tol = 1e-12 * max(float(np.abs(a).max()), float(np.abs(b).max()), 1e-300)
    d[np.abs(d) <= tol] = 0.0
    sd = float(d.std(ddof=1)) if n > 1 else math.nan
    t_p = w_p = math.nan
    if n >= 2 and np.any(d != 0):
        w_p = float(stats.wilcoxon(d).pvalue)
        if sd > tol:
            t_p = float(stats.ttest_1samp(d, 0.0).pvalue)  # = ttest_rel(a, b)
    return PairedComparison(n, float(a.mean()), float(b.mean()), float(d.mean()), sd, t_p, w_p,
                            dropped)
