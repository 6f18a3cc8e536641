"""DA-ICP: direction-aware ICP of an EM trajectory to the CT airway centerline (paper eqs. 11-13).

Preprocessing: samples with a NaN/inf position (or direction), a coordinate beyond
``MAX_COORDINATE_MM`` (a tracker glitch: 100 m) or flagged invalid are dropped;
the rest are thinned in time order to points at least ``thin_mm`` apart (the paper's 1 mm); fewer
than ``min_points`` left is refused with :class:`RegistrationError`.

Source: the thinned trajectory ``B`` (``em`` mm); target: the centerline ``C`` (``ct`` mm). Each
point carries an orientation, the principal direction of its neighbourhood within
``neighbourhood_mm`` (PCA). Its sign is made distal where that is known: the centerline's
tangents (the plan's ``dx,dy,dz``) point distally, and the EM sensor's +z axis (the tool's
direction, from the trajectory's quaternions) points distally even while the scope retracts.
With both, the orientation term is eq. 12 exactly; without, it takes the nearer of ``v_c`` and
``-v_c``. Correspondences minimise

    d_comb = ||T b_i - c_j||^2 + alpha ||R v_i - v_j||^2                       (eqs. 11-12)

``alpha`` is re-estimated every iteration as the mean ratio of the position and orientation
terms over the current matches (eq. 13). The E-step searches the ``k_candidates`` nearest
centerline points by position and keeps the one with the least combined cost; the M-step is a
rigid Kabsch fit on the matches, trimmed of the worst ``trim_fraction`` by combined cost.

Convergence: the alternation stops when a step moves every trajectory point by less than
``tolerance_mm`` (0.01 mm), or at ``max_iterations``. A final run by position alone (alpha = 0)
then removes the small bias the orientation term leaves at the optimum (near it, neighbours with
a better-agreeing direction pull the fit sideways).

Global initialisation: the principal axes of trajectory and centerline matched in the four
proper ways, each turned about the main axis in ``roll_steps`` steps; with the trachea's
centerline, also starts that assume the survey begins in the trachea (as the traversal does):
the trajectory's first 30 mm laid along the upper trachea and turned about it in
``2 * roll_steps`` steps (the axis starts stay: a recording begun before the trachea, in the
mouth or the tube, misleads these). All starts run ``coarse_iterations`` at once (batched) on
a subsample of about ``coarse_points``; the ``refine_best`` best by a robust score (capped
RMS plus orientation disagreement), each rotated by over ``distinct_deg`` from the better ones
(near copies of one pose would leave no alternative to compare with), run to convergence on
about ``refine_points``, and the best of those runs to convergence on every point. The
quality report (:mod:`app.pipeline.registration_quality`) includes the score gap to the best
distinct hypothesis (rotated by over ``distinct_deg``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.pipeline._icp_core import Target, icp_batch, principal_directions, rotation_angle
from app.pipeline._icp_starts import axis_starts, trachea_starts
from app.pipeline.registration_quality import QualityConfig, RegistrationQuality, assess_quality

__all__ = [
    "MAX_COORDINATE_MM",
    "DaIcpConfig",
    "PreparedTrajectory",
    "RegistrationError",
    "RegistrationResult",
    "da_icp",
    "distinct_poses",
    "prepare_trajectory",
    "principal_directions",
    "thin_trajectory",
]


#: A sample with a coordinate beyond this (100 m) is a tracker glitch: dropped as invalid
#: (its square would overflow the nearest-neighbour search).
MAX_COORDINATE_MM = 1e5


def outlier_fraction(residual_mm: NDArray, least: float, most: float, *,
                     power: float = 3.0) -> float:
    """The fraction of points to leave out of the fit: the ``f`` in ``[least, most]`` whose
    kept points' RMS over their share to the ``power`` (``RMS(1 - f) / (1 - f) ** power``,
    Phillips et al.'s fractional RMSD, 2007) is least. Points off the tree (a stretch in the
    mouth, wall contacts) raise the RMS much faster than leaving them out shrinks the share."""
    r = np.sort(np.asarray(residual_mm, dtype=np.float64))
    r = r[np.isfinite(r)]
    if len(r) < 3:
        return least
    keep = np.arange(1, len(r) + 1)
    share = keep / len(r)
    frmsd = np.sqrt(np.cumsum(r ** 2) / keep) / share ** power
    ok = (share >= 1.0 - most - 1e-12) & (share <= 1.0 - least + 1e-12)
    if not ok.any():
        return least
    best = int(np.flatnonzero(ok)[np.argmin(frmsd[ok])])
    return float(1.0 - share[best])


class RegistrationError(ValueError):
    """The trajectory cannot be registered (too few valid points, bad values)."""


@dataclass(frozen=True)
class DaIcpConfig:
    """DA-ICP parameters (mm unless stated)."""

    thin_mm: float = 1.0
    min_points: int = 30
    neighbourhood_mm: float = 3.0
    k_candidates: int = 8
    trim_fraction: float = 0.1
    max_trim_fraction: float = 0.4
    max_iterations: int = 100
    tolerance_mm: float = 0.01
    alpha_bounds: tuple[float, float] = (0.1, 1000.0)
    roll_steps: int = 12
    coarse_iterations: int = 12
    coarse_points: int = 60
    refine_best: int = 3
    refine_points: int = 200
    coarse_target_mm: float = 1.0
    coarse_k_fraction: float = 0.5
    distinct_deg: float = 10.0


@dataclass(frozen=True, eq=False)
class PreparedTrajectory:
    """The trajectory after preprocessing: thinned points (M, 3) in ``em`` mm, their distal
    unit directions where known (M, 3) or None, and what was dropped."""

    points_em: NDArray[np.float64]
    tool_z_em: NDArray[np.float64] | None
    n_samples: int
    n_dropped: int


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """``ct_T_em`` (maps ``em`` points into ``ct``, LPS mm) and how it was reached."""

    ct_T_em: NDArray[np.float64]
    quality: RegistrationQuality
    points_em: NDArray[np.float64]
    alpha: float
    hypotheses: list[tuple[float, NDArray[np.float64]]] = field(default_factory=list)

    @property
    def rms_mm(self) -> float:
        return self.quality.rms_mm

    @property
    def inlier_fraction(self) -> float:
        return self.quality.inlier_fraction

    @property
    def residuals_mm(self) -> NDArray[np.float64]:
        return self.quality.residuals_mm

    @property
    def converged(self) -> bool:
        return self.quality.converged

    @property
    def iterations(self) -> int:
        return self.quality.iterations

    @property
    def n_points(self) -> int:
        return self.quality.n_points

    @property
    def confidence(self) -> str:
        return self.quality.confidence


def thin_trajectory(points: ArrayLike, min_spacing_mm: float = 1.0) -> NDArray[np.float64]:
    """Keep samples in order, each at least ``min_spacing_mm`` from the last kept one.

    Rows with NaN or inf are dropped first.
    """
    return prepare_trajectory(points, min_spacing_mm=min_spacing_mm).points_em


def _thin_indices(p: NDArray, min_spacing_mm: float) -> list[int]:
    keep = [0]
    last = p[0]
    for i in range(1, len(p)):
        if (p[i, 0] - last[0]) ** 2 + (p[i, 1] - last[1]) ** 2 + (p[i, 2] - last[2]) ** 2 \
                >= min_spacing_mm**2:
            keep.append(i)
            last = p[i]
    return keep


def prepare_trajectory(points: ArrayLike, tool_z: ArrayLike | None = None, *,
                       valid: ArrayLike | None = None,
                       min_spacing_mm: float = 1.0) -> PreparedTrajectory:
    """Drop invalid samples and thin the rest to ``min_spacing_mm`` (the paper's 1 mm).

    Parameters
    ----------
    points : (N, 3) float
        Tip positions in ``em`` mm, in time order.
    tool_z : (N, 3) float, optional
        The sensor's +z axis (distal) per sample, e.g. the third column of ``em_T_tip``.
    valid : (N,) bool, optional
        The tracker's own validity flag per sample.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise RegistrationError(f"trajectory must have shape (N, 3), got {p.shape}")
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.abs(p) < MAX_COORDINATE_MM, axis=1)
    z = None
    if tool_z is not None:
        z = np.asarray(tool_z, dtype=np.float64)
        if z.shape != p.shape:
            raise RegistrationError(f"tool_z must have the trajectory's shape {p.shape}, "
                                    f"got {z.shape}")
        norm = np.linalg.norm(z, axis=1)
        ok &= np.all(np.isfinite(z), axis=1) & (norm > 1e-6)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != (len(p),):
            raise RegistrationError(f"valid must have shape ({len(p)},), got {v.shape}")
        ok &= v
    idx = np.flatnonzero(ok)
    keep = idx[_thin_indices(p[idx], min_spacing_mm)] if len(idx) else idx
    if z is not None:
        z = z[keep] / np.linalg.norm(z[keep], axis=1, keepdims=True)
    return PreparedTrajectory(p[keep], z, len(p), int((~ok).sum()))


def _score(residual: NDArray, d_or: NDArray, cap_mm: float = 10.0,
           orientation_mm: float = 10.0) -> NDArray:
    """Robust fit score (mm) per hypothesis (rows): RMS of residuals capped at ``cap_mm`` (a
    wrong pose that trims its misfits away still pays for them here) plus the mean orientation
    disagreement (0-4) times ``orientation_mm`` (a pose that lays the survey across the
    branches pays too)."""
    return np.sqrt(np.mean(np.minimum(residual, cap_mm) ** 2, axis=-1)) \
        + orientation_mm * np.mean(d_or, axis=-1)


def distinct_poses(poses: NDArray, rank: NDArray, n: int, min_angle_rad: float) -> list[int]:
    """Up to ``n`` indices of ``poses`` (4x4), in the order of ``rank`` (best first), each
    rotated by more than ``min_angle_rad`` from every one taken before it; the best is always
    the first."""
    picked: list[int] = []
    for i in rank:
        r = poses[i][:3, :3]
        if all(rotation_angle(r @ poses[j][:3, :3].T) > min_angle_rad for j in picked):
            picked.append(int(i))
            if len(picked) == n:
                break
    return picked


def da_icp(trajectory_em: ArrayLike, centerline_ct: ArrayLike,
           centerline_directions: ArrayLike | None = None, *,
           trajectory_directions: ArrayLike | None = None,
           trajectory_valid: ArrayLike | None = None,
           centerline_branch_ids: ArrayLike | None = None,
           trachea_ct: ArrayLike | None = None,
           config: DaIcpConfig | None = None,
           quality_config: QualityConfig | None = None,
           init_ct_T_em: ArrayLike | None = None) -> RegistrationResult:
    """Register an EM trajectory to the CT centerline; returns ``ct_T_em`` with its quality.

    Parameters
    ----------
    trajectory_em : (N, 3) float
        Tip positions in ``em`` (mm), in time order; NaN rows are dropped.
    centerline_ct : (K, 3) float
        Centerline points in ``ct`` (mm), e.g. the plan's ``centerline.csv``.
    centerline_directions : (K, 3) float, optional
        Their unit tangents, pointing distally; estimated by PCA (unsigned) when absent.
    trajectory_directions : (N, 3) float, optional
        The sensor's distal axis per sample (``em_T_tip[:3, 2]``); signs the trajectory's
        directions (with ``centerline_directions``, eq. 12 is then used with signs).
    trajectory_valid : (N,) bool, optional
        The tracker's validity flag per sample; invalid samples are dropped.
    centerline_branch_ids : (K,) int, optional
        Branch id per centerline point (trachea 0), for the coverage in the quality report.
    trachea_ct : (L, 3) float, optional
        The trachea's centerline, proximal to distal: the starts then assume the survey begins
        in the trachea and only the roll about it is searched.
    init_ct_T_em : (4, 4), optional
        Skip the global search and start here.

    Raises
    ------
    RegistrationError
        Fewer than ``min_points`` valid points after thinning, or a bad centerline.
    """
    cfg = config or DaIcpConfig()
    prep = prepare_trajectory(trajectory_em, trajectory_directions, valid=trajectory_valid,
                              min_spacing_mm=cfg.thin_mm)
    b = prep.points_em
    if len(b) < cfg.min_points:
        raise RegistrationError(
            f"only {len(b)} valid trajectory points at least {cfg.thin_mm:g} mm apart "
            f"({prep.n_dropped} of {prep.n_samples} samples invalid); at least "
            f"{cfg.min_points} are needed (drive further along the airways)")
    c = np.asarray(centerline_ct, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) < 10 or not np.all(np.isfinite(c)):
        raise RegistrationError(f"centerline must be (K >= 10, 3) finite points, got {c.shape}")
    signed = centerline_directions is not None and prep.tool_z_em is not None
    if centerline_directions is None:
        vc = principal_directions(c, cfg.neighbourhood_mm)
    else:
        vc = np.asarray(centerline_directions, dtype=np.float64)
        if vc.shape != c.shape or not np.all(np.isfinite(vc)):
            raise RegistrationError(f"centerline directions must be finite, shape {c.shape}")
        vc = vc / np.maximum(np.linalg.norm(vc, axis=1, keepdims=True), 1e-12)
    vb = principal_directions(b, cfg.neighbourhood_mm)
    if prep.tool_z_em is not None:
        vb *= np.where(np.einsum("ij,ij->i", vb, prep.tool_z_em) < 0, -1.0, 1.0)[:, None]
    ids = None
    if centerline_branch_ids is not None:
        ids = np.asarray(centerline_branch_ids, dtype=np.int64)
        if ids.shape != (len(c),):
            raise RegistrationError(f"centerline branch ids must have shape ({len(c)},)")
    target = Target(c, vc, signed)
    if init_ct_T_em is not None:
        from app.pipeline.export import ExportError, check_ct_T_em

        try:  # a scaled or sheared start would come back as a non-rigid result
            starts = [check_ct_T_em(init_ct_T_em, "init_ct_T_em", atol=1e-6)]
        except ExportError as e:
            raise RegistrationError(str(e)) from e
    elif trachea_ct is not None:  # the axis starts too: the recording may begin before it
        starts = trachea_starts(b, np.asarray(trachea_ct, dtype=np.float64),
                                2 * cfg.roll_steps) + axis_starts(b, c, cfg.roll_steps)
    else:
        starts = axis_starts(b, c, cfg.roll_steps)
    opts = dict(trim_fraction=cfg.trim_fraction, k=cfg.k_candidates,
                tolerance_mm=cfg.tolerance_mm, alpha_bounds=cfg.alpha_bounds)
    coarse_b = slice(None, None, max(1, len(b) // cfg.coarse_points))
    # far from the optimum, k-d queries cost in proportion to the points at similar distance:
    # the coarse stage matches against the centerline thinned to ``coarse_target_mm``
    cell = np.floor(c / cfg.coarse_target_mm).astype(np.int64)
    sparse = np.unique(cell, axis=0, return_index=True)[1]
    coarse_target = Target(c[sparse], vc[sparse], signed)
    coarse_opts = dict(opts, k=max(2, round(cfg.k_candidates * cfg.coarse_k_fraction)))
    coarse = icp_batch(coarse_target, b[coarse_b], vb[coarse_b], np.array(starts),
                       iterations=cfg.coarse_iterations, **coarse_opts)
    order = distinct_poses(coarse["ct_T_em"],
                           np.argsort(_score(coarse["residual_mm"], coarse["d_or"])),
                           cfg.refine_best, np.radians(cfg.distinct_deg))
    # the best few run to convergence on a finer subsample; their scores rank the hypotheses
    mid_b = slice(None, None, max(1, len(b) // cfg.refine_points))
    mid = icp_batch(target, b[mid_b], vb[mid_b], coarse["ct_T_em"][order],
                    iterations=cfg.max_iterations, **opts)
    scores = _score(mid["residual_mm"], mid["d_or"])
    rank = np.argsort(scores)
    best = int(rank[0])
    distinct = [scores[i] for i in rank[1:] if rotation_angle(
        mid["ct_T_em"][i][:3, :3] @ mid["ct_T_em"][best][:3, :3].T)
        > np.radians(cfg.distinct_deg)]
    gap = float(distinct[0] - scores[best]) if distinct else float("inf")
    # the winner on every point, then polished by position alone: the orientation term finds
    # the basin, but near the optimum it prefers neighbours whose direction agrees better,
    # which biases the fit slightly
    fine = icp_batch(target, b, vb, mid["ct_T_em"][best:best + 1],
                     iterations=cfg.max_iterations, **opts)
    final = icp_batch(target, b, vb, fine["ct_T_em"], iterations=cfg.max_iterations,
                      fixed_alpha=0.0, **opts)
    trim = cfg.trim_fraction
    for _ in range(3):  # more off the tree than the fixed trim (a recording begun in the mouth)
        wider = outlier_fraction(final["residual_mm"][0], cfg.trim_fraction, cfg.max_trim_fraction)
        if wider <= trim + 0.01:
            break
        trim = wider
        final = icp_batch(target, b, vb, final["ct_T_em"], iterations=cfg.max_iterations,
                          fixed_alpha=0.0, **dict(opts, trim_fraction=trim))
    t = final["ct_T_em"][0]
    matched = None if ids is None else ids[final["match"][0]]
    quality = assess_quality(
        b, final["residual_mm"][0], hypothesis_gap_mm=gap,
        converged=bool(fine["converged"][0] and final["converged"][0]),
        iterations=int(mid["iterations"][best] + fine["iterations"][0]
                       + final["iterations"][0]),
        n_samples=prep.n_samples, n_dropped=prep.n_dropped, matched_branch_ids=matched,
        points_ct=b @ t[:3, :3].T + t[:3, 3], matched_directions=vc[final["match"][0]],
        config=quality_config)
    return RegistrationResult(t, quality, b, float(fine["alpha"][0]),
                              [(float(scores[i]), mid["ct_T_em"][i]) for i in rank])
