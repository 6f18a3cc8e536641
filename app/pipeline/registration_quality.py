"""How far a registration can be trusted: residuals, coverage, ambiguity, and a confidence flag.

A navigation system will guide a needle with ``ct_T_em``, so a result that might be wrong must
say so. The report is computed from what the registration itself sees (no ground truth):

- residuals: per thinned trajectory point, the distance (mm) to its matched centerline point;
  the RMS over the inliers (residual under ``inlier_mm``) and the inlier fraction;
- coverage: which centerline branches the trajectory explains (millimetres of inlier trajectory
  matched to each branch) and how many branches beyond the trachea are covered;
- shape: the inliers' spread about their main axis (second to first singular value); a survey
  that stays in one straight airway (the trachea) cannot fix the rotation about that airway;
- lever arm: how firmly the matched geometry holds the weakest rotation. A point matched to a
  tube only resists motion across the tube, so a small rotation by ``theta`` (about the axis
  worst held, with the best compensating shift) moves the inliers across their airways by
  ``lever_mm * theta`` RMS (the smallest eigenvalue of the point-to-line normal matrix, after
  the translation is eliminated; cf. Gelfand et al., geometrically stable sampling for ICP).
  A survey of one side only, or of airways that all run nearly parallel to the trachea, leaves
  the roll about the body axis to millimetres of evidence: a bias of 1 mm in the trajectory
  (breathing, a scope on the wall) then turns the result by degrees;
- ambiguity: the score gap (mm) from the best pose to the best distinct pose (rotated by more
  than ``distinct_deg``) among the refined hypotheses;
- convergence: whether the alternation stopped by its tolerance, and after how many iterations.

``confidence`` is ``"high"`` only when no rule fires; every rule that fires adds a reason in
words an operator can act on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["QualityConfig", "RegistrationQuality", "assess_quality", "rotation_lever"]


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the confidence rules (mm unless stated)."""

    inlier_mm: float = 3.0
    max_rms_mm: float = 2.0
    min_inlier_fraction: float = 0.85
    min_spread: float = 0.12
    min_branch_length_mm: float = 10.0
    min_branches_beyond_trachea: int = 3
    min_hypothesis_gap_mm: float = 0.5
    min_rotation_lever_mm: float = 6.0
    max_dropped_fraction: float = 0.2


@dataclass(frozen=True, eq=False)
class RegistrationQuality:
    """The registration's own evidence about how much to trust it."""

    rms_mm: float
    inlier_fraction: float
    residuals_mm: NDArray[np.float64]
    matched_branch_ids: NDArray[np.int64] | None
    coverage_mm: dict[int, float]
    branches_beyond_trachea: int | None
    spread: float
    rotation_lever_mm: float | None
    weakest_rotation_axis: NDArray[np.float64] | None
    hypothesis_gap_mm: float
    converged: bool
    iterations: int
    n_points: int
    n_samples: int
    n_dropped: int
    confidence: str
    reasons: tuple[str, ...] = field(default_factory=tuple)

    def as_dict(self) -> dict:
        """JSON-ready summary (per-point residuals as a list)."""
        return {
            "rms_mm": self.rms_mm,
            "inlier_fraction": self.inlier_fraction,
            "residuals_mm": [round(float(r), 3) for r in self.residuals_mm],
            "coverage_mm": {str(k): round(v, 1) for k, v in sorted(self.coverage_mm.items())},
            "branches_beyond_trachea": self.branches_beyond_trachea,
            "spread": self.spread,
            "rotation_lever_mm": self.rotation_lever_mm,
            "weakest_rotation_axis": (None if self.weakest_rotation_axis is None
                                      else [round(float(v), 4)
                                            for v in self.weakest_rotation_axis]),
            "hypothesis_gap_mm": (None if not np.isfinite(self.hypothesis_gap_mm)
                                  else self.hypothesis_gap_mm),
            "converged": self.converged,
            "iterations": self.iterations,
            "n_points": self.n_points,
            "n_samples": self.n_samples,
            "n_dropped": self.n_dropped,
            "confidence": self.confidence,
            "reasons": list(self.reasons),
        }


def _axis_words(axis: NDArray) -> str:
    """An axis in CT (LPS) words, by its dominant component: "the body (head-foot) axis"..."""
    k = int(np.argmax(np.abs(axis)))
    return ("the left-right axis", "the front-back axis", "the body (head-foot) axis")[k]


def _spread(points: NDArray) -> float:
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def rotation_lever(points: NDArray, directions: NDArray) -> tuple[float, NDArray[np.float64]]:
    """The weakest rotation's lever arm (mm per radian, RMS) and its axis (unit, the points'
    frame), for ``points`` (M, 3) each matched to a line through it along ``directions``
    (M, 3, unit): see the module docstring. 0 for fewer than 3 points."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(directions, dtype=np.float64)
    if len(p) < 3:
        return 0.0, np.array([0.0, 0.0, 1.0])
    p = p - p.mean(axis=0)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    perp = np.eye(3)[None] - t[:, :, None] * t[:, None, :]  # (M, 3, 3): across the tube
    # column j: e_j x p, the motion of p under a unit rotation about axis j
    moves = np.cross(np.eye(3)[None], p[:, None, :]).transpose(0, 2, 1)
    jr = perp @ moves  # that motion across the tube
    h_rr = np.einsum("mki,mkj->ij", jr, jr)
    h_rt = np.einsum("mki,mkj->ij", jr, perp)
    h_tt = perp.sum(axis=0)
    schur = h_rr - h_rt @ np.linalg.pinv(h_tt) @ h_rt.T
    w, v = np.linalg.eigh((schur + schur.T) / 2)
    return float(np.sqrt(max(w[0], 0.0) / len(p))), v[:, 0]


def assess_quality(points_em: NDArray, residuals_mm: NDArray, *, hypothesis_gap_mm: float,
                   converged: bool, iterations: int, n_samples: int = 0, n_dropped: int = 0,
                   matched_branch_ids: NDArray | None = None,
                   trachea_branch_id: int = 0,
                   points_ct: NDArray | None = None, matched_directions: NDArray | None = None,
                   config: QualityConfig | None = None) -> RegistrationQuality:
    """Build the report for a registration of the thinned trajectory ``points_em`` (M, 3).

    ``residuals_mm`` (M,) are the distances to the matched centerline points;
    ``matched_branch_ids`` (M,), when the centerline carries branch ids, name the branch each
    point was matched to. ``points_ct`` (M, 3), the points registered, with
    ``matched_directions`` (M, 3), the centerline tangents they were matched to, give the
    rotation lever arm. ``n_dropped`` counts the raw samples (of ``n_samples``) removed as
    invalid (NaN, inf, flagged by the tracker).
    """
    cfg = config or QualityConfig()
    res = np.asarray(residuals_mm, dtype=np.float64)
    inl = res < cfg.inlier_mm
    inlier_fraction = float(inl.mean()) if len(res) else 0.0
    rms = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else float("inf")
    # over the inliers: one far spike (a distortion) would make the rest look like a line
    pts = np.asarray(points_em, dtype=np.float64)
    spread = _spread(pts[inl] if inl.sum() >= 3 else pts)
    reasons: list[str] = []

    # length of trajectory each point stands for: half its two neighbour gaps
    gaps = np.linalg.norm(np.diff(points_em, axis=0), axis=1)
    seg = np.zeros(len(points_em))
    seg[:-1] += gaps / 2
    seg[1:] += gaps / 2
    seg = np.minimum(seg, 5.0)  # a jump (e.g. a dropout) explains no airway
    coverage: dict[int, float] = {}
    beyond = None
    if matched_branch_ids is not None:
        ids = np.asarray(matched_branch_ids, dtype=np.int64)
        for bid in np.unique(ids[inl]):
            coverage[int(bid)] = float(seg[inl & (ids == bid)].sum())
        beyond = sum(1 for bid, mm in coverage.items()
                     if bid != trachea_branch_id and mm >= cfg.min_branch_length_mm)

    if rms > cfg.max_rms_mm:
        reasons.append(f"high residual: RMS {rms:.1f} mm over the inliers (limit "
                       f"{cfg.max_rms_mm:g} mm); the CT and the patient may differ, or the "
                       "fit is wrong")
    if inlier_fraction < cfg.min_inlier_fraction:
        reasons.append(f"only {100 * inlier_fraction:.0f} % of the trajectory lies within "
                       f"{cfg.inlier_mm:g} mm of the centerline (need "
                       f"{100 * cfg.min_inlier_fraction:.0f} %)")
    if spread < cfg.min_spread:
        reasons.append("the trajectory is nearly a straight line (e.g. only the trachea): the "
                       "rotation about it cannot be determined; drive into both main bronchi "
                       "and the lobar bronchi")
    if beyond is not None and beyond < cfg.min_branches_beyond_trachea:
        reasons.append(f"too few airways visited: {beyond} beyond the trachea with at least "
                       f"{cfg.min_branch_length_mm:g} mm of trajectory (need "
                       f"{cfg.min_branches_beyond_trachea})")
    lever, axis = None, None
    if points_ct is not None and matched_directions is not None:
        lever, axis = rotation_lever(np.asarray(points_ct)[inl],
                                     np.asarray(matched_directions)[inl])
        if lever < cfg.min_rotation_lever_mm:
            reasons.append(f"the rotation about {_axis_words(axis)} is held by only "
                           f"{lever:.1f} mm of lever arm (need {cfg.min_rotation_lever_mm:g} "
                           "mm): too little of the trajectory runs across it; drive into the "
                           "main and lobar bronchi on both sides")
    if hypothesis_gap_mm < cfg.min_hypothesis_gap_mm:
        reasons.append(f"ambiguous: a different rotation fits almost as well (score gap "
                       f"{hypothesis_gap_mm:.2f} mm, need {cfg.min_hypothesis_gap_mm:g} mm)")
    if not converged:
        reasons.append(f"the iteration did not converge in {iterations} iterations")
    if n_samples and n_dropped / n_samples > cfg.max_dropped_fraction:
        reasons.append(f"{n_dropped} of {n_samples} samples were invalid and dropped (tracker "
                       "dropouts or distortion)")
    return RegistrationQuality(
        rms_mm=rms, inlier_fraction=inlier_fraction, residuals_mm=res,
        matched_branch_ids=None if matched_branch_ids is None else np.asarray(matched_branch_ids),
        coverage_mm=coverage, branches_beyond_trachea=beyond, spread=spread,
        rotation_lever_mm=lever, weakest_rotation_axis=axis,
        hypothesis_gap_mm=float(hypothesis_gap_mm), converged=bool(converged),
        iterations=int(iterations), n_points=len(points_em), n_samples=int(n_samples),
        n_dropped=int(n_dropped),
        confidence="low" if reasons else "high", reasons=tuple(reasons))
