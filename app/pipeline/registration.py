"""DA-ICP: direction-aware ICP of an EM trajectory to the CT airway centerline (paper eqs. 11-13).

Source: the trajectory ``B`` (``em`` mm), thinned to points at least ``thin_mm`` apart; target:
the centerline ``C`` (``ct`` mm). Each point carries an orientation, the principal direction of
its neighbourhood within ``neighbourhood_mm`` (PCA). Correspondences minimise

    d_comb = ||T b_i - c_j||^2 + alpha ||R v_i -/+ v_j||^2                     (eqs. 11-12)

Principal directions have no sign of their own, so the orientation term takes the nearer of
``v_j`` and ``-v_j`` (it equals eq. 12 whenever the signs agree). ``alpha`` is re-estimated every
iteration as the mean ratio of the position and orientation terms over the current matches
(eq. 13). The E-step searches the ``k`` nearest centerline points by position; the M-step is a
rigid Kabsch fit on the matches, trimmed of the worst ``trim_fraction``. Iterations stop when the
update moves every trajectory point by less than ``tolerance_mm`` (or at ``max_iterations``).
A final run by position alone (alpha = 0) removes the small bias the orientation term leaves at
the optimum (near it, neighbours with a better-agreeing direction pull the fit sideways).

Global initialisation (no assumption on how the patient lies in the tracker's frame): the
principal axes of the trajectory and of the centerline are matched in the four proper ways, each
turned about the main axis in ``roll_steps`` steps; every start runs a few iterations and the
best few by trimmed residual are run to convergence.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from app.pipeline.transforms import rotation_about_axis

__all__ = [
    "DaIcpConfig",
    "RegistrationError",
    "RegistrationResult",
    "da_icp",
    "icp_point_to_point",
    "principal_directions",
    "thin_trajectory",
]


class RegistrationError(ValueError):
    """The trajectory cannot be registered (too few valid points, bad values)."""


@dataclass(frozen=True)
class DaIcpConfig:
    thin_mm: float = 1.0
    min_points: int = 30
    neighbourhood_mm: float = 3.0
    k_candidates: int = 8
    trim_fraction: float = 0.1
    max_iterations: int = 100
    tolerance_mm: float = 0.01
    alpha_bounds: tuple[float, float] = (0.1, 1000.0)
    roll_steps: int = 12
    coarse_iterations: int = 12
    refine_best: int = 3


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """``ct_T_em`` and how it was reached (distances in mm)."""

    ct_T_em: NDArray[np.float64]
    rms_mm: float
    inlier_fraction: float
    residuals_mm: NDArray[np.float64]
    iterations: int
    converged: bool
    alpha: float
    second_best_rms_mm: float
    n_points: int
    hypotheses: list[tuple[float, NDArray[np.float64]]] = field(default_factory=list)


def thin_trajectory(points: ArrayLike, min_spacing_mm: float = 1.0) -> NDArray[np.float64]:
    """Keep samples in order, each at least ``min_spacing_mm`` from the last kept one.

    Rows with NaN or inf are dropped first.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise RegistrationError(f"trajectory must have shape (N, 3), got {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if not len(p):
        return p
    keep = [0]
    last = p[0]
    for i in range(1, len(p)):
        if np.linalg.norm(p[i] - last) >= min_spacing_mm:
            keep.append(i)
            last = p[i]
    return p[keep]


def principal_directions(points: NDArray, radius_mm: float) -> NDArray[np.float64]:
    """(N, 3) unit principal direction of each point's neighbourhood (sign arbitrary)."""
    tree = cKDTree(points)
    out = np.zeros_like(points)
    for i, nb in enumerate(tree.query_ball_point(points, radius_mm)):
        q = points[nb]
        if len(q) < 3:
            nb = tree.query(points[i], k=min(5, len(points)))[1]
            q = points[np.atleast_1d(nb)]
        q = q - q.mean(axis=0)
        _, _, vt = np.linalg.svd(q, full_matrices=False)
        out[i] = vt[0]
    return out


def _kabsch(src: NDArray, dst: NDArray) -> NDArray[np.float64]:
    """Rigid ``dst_T_src`` minimising the squared distances (proper rotation)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = cd - r @ cs
    return t


class _Target:
    def __init__(self, points: NDArray, directions: NDArray) -> None:
        self.points = points
        self.directions = directions
        self.tree = cKDTree(points)


def _match(target: _Target, src: NDArray, src_dir: NDArray, alpha: float, k: int
           ) -> tuple[NDArray, NDArray, NDArray]:
    """Per source point: matched target index, position and orientation terms."""
    k = min(k, len(target.points))
    _, idx = target.tree.query(src, k=k)
    idx = idx.reshape(len(src), k)
    d_pos = np.sum((target.points[idx] - src[:, None]) ** 2, axis=2)
    dots = np.abs(np.einsum("nkj,nj->nk", target.directions[idx], src_dir))
    d_or = 2.0 - 2.0 * np.minimum(dots, 1.0)  # ||v_b -/+ v_c||^2 for unit vectors
    best = np.argmin(d_pos + alpha * d_or, axis=1)
    rows = np.arange(len(src))
    return idx[rows, best], d_pos[rows, best], d_or[rows, best]


def _icp(target: _Target, b: NDArray, vb: NDArray, init: NDArray, cfg: DaIcpConfig,
         iterations: int, fixed_alpha: float | None = None
         ) -> tuple[NDArray, float, int, bool, float, NDArray, float]:
    t = init.copy()
    alpha = 10.0 if fixed_alpha is None else fixed_alpha
    converged = False
    n_keep = max(3, int(round(len(b) * (1.0 - cfg.trim_fraction))))
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007 - the count is returned
        src = b @ t[:3, :3].T + t[:3, 3]
        vsrc = vb @ t[:3, :3].T
        j, d_pos, d_or = _match(target, src, vsrc, alpha, cfg.k_candidates)
        if fixed_alpha is None:
            ratio = d_pos / np.maximum(d_or, 1e-3)
            alpha = float(np.clip(ratio.mean(), *cfg.alpha_bounds))  # eq. 13
        cost = d_pos + alpha * d_or
        keep = np.argsort(cost)[:n_keep]
        step = _kabsch(src[keep], target.points[j[keep]])
        moved = np.linalg.norm(src @ step[:3, :3].T + step[:3, 3] - src, axis=1).max()
        t = step @ t
        if moved < cfg.tolerance_mm:
            converged = True
            break
    src = b @ t[:3, :3].T + t[:3, 3]
    j, d_pos, d_or = _match(target, src, vb @ t[:3, :3].T, alpha, cfg.k_candidates)
    residual = np.sqrt(d_pos)
    trimmed = np.sort(residual)[:n_keep]
    return t, float(np.sqrt(np.mean(trimmed**2))), it, converged, alpha, residual, float(
        np.mean(d_or))


def _score(out: tuple, cap_mm: float = 10.0, orientation_mm: float = 10.0) -> float:
    """Robust fit score (mm) of an :func:`_icp` result: RMS of residuals capped at ``cap_mm``
    (a wrong pose that trims its misfits away still pays for them here) plus the mean
    orientation disagreement (0-4) times ``orientation_mm`` (a pose that lays the survey across
    the branches pays too)."""
    residual, mean_or = out[5], out[6]
    return float(np.sqrt(np.mean(np.minimum(residual, cap_mm) ** 2)) + orientation_mm * mean_or)


def _starts(b: NDArray, c: NDArray, roll_steps: int) -> list[NDArray]:
    """Initial ``ct_T_em`` guesses: principal axes matched four ways, rolled about the first."""
    def axes(p: NDArray) -> NDArray:
        _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)
        a = vt.T
        if np.linalg.det(a) < 0:
            a[:, 2] *= -1
        return a

    ab, ac = axes(b), axes(c)
    out = []
    for s1, s2 in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        flip = np.diag([s1, s2, s1 * s2])
        base = ac @ flip @ ab.T
        for k in range(roll_steps):
            r = rotation_about_axis(ac[:, 0], 2 * np.pi * k / roll_steps) @ base
            t = np.eye(4)
            t[:3, :3] = r
            t[:3, 3] = c.mean(axis=0) - r @ b.mean(axis=0)
            out.append(t)
    return out


def _trachea_starts(b: NDArray, trachea_ct: NDArray, roll_steps: int,
                    first_mm: float = 30.0) -> list[NDArray]:
    """Starts that put the trajectory's first ``first_mm`` (the scope enters through the
    trachea) along the upper trachea, pointing distally, turned about it in ``roll_steps``
    steps."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(b, axis=0), axis=1))])
    head = b[arc <= first_mm]
    if len(head) < 5:
        return []
    axis_b = head[-1] - head[0]
    axis_b /= np.linalg.norm(axis_b)
    axis_c = trachea_ct[-1] - trachea_ct[0]
    axis_c /= np.linalg.norm(axis_c)
    v = np.cross(axis_b, axis_c)
    cos = float(np.clip(axis_b @ axis_c, -1.0, 1.0))
    if np.linalg.norm(v) < 1e-9:
        other = [1.0, 0, 0] if abs(axis_b[0]) < 0.9 else [0, 1.0, 0]
        align = np.eye(3) if cos > 0 else rotation_about_axis(np.cross(axis_b, other), np.pi)
    else:
        align = rotation_about_axis(v, float(np.arccos(cos)))
    # the scope enters from above: put the head's centre just below the trachea's top
    arc_c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trachea_ct, axis=0), axis=1))])
    i = int(np.searchsorted(arc_c, min(first_mm / 2 + 10.0, arc_c[-1])))
    centre_c = trachea_ct[min(i, len(trachea_ct) - 1)]
    out = []
    for k in range(roll_steps):
        r = rotation_about_axis(axis_c, 2 * np.pi * k / roll_steps) @ align
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = centre_c - r @ head.mean(axis=0)
        out.append(t)
    return out


def da_icp(trajectory_em: ArrayLike, centerline_ct: ArrayLike,
           centerline_directions: ArrayLike | None = None, *, trachea_ct: ArrayLike | None = None,
           config: DaIcpConfig | None = None,
           init_ct_T_em: ArrayLike | None = None) -> RegistrationResult:
    """Register an EM trajectory to the CT centerline; returns ``ct_T_em``.

    Parameters
    ----------
    trajectory_em : (M, 3) float
        Tip positions in ``em`` (mm), in time order; NaN rows are dropped.
    centerline_ct : (N, 3) float
        Centerline points in ``ct`` (mm), e.g. the plan's ``centerline.csv``.
    centerline_directions : (N, 3) float, optional
        Their unit tangents; estimated by PCA when absent.
    trachea_ct : (K, 3) float, optional
        The trachea's centerline, proximal to distal: the starts then assume the survey begins
        in the trachea (as the traversal does) and only the roll about it is searched; without
        it, principal axes are matched.
    init_ct_T_em : (4, 4), optional
        Skip the global search and start here.

    Raises
    ------
    RegistrationError
        Fewer than ``min_points`` valid points after thinning, or a degenerate centerline.
    """
    cfg = config or DaIcpConfig()
    b = thin_trajectory(trajectory_em, cfg.thin_mm)
    if len(b) < cfg.min_points:
        raise RegistrationError(
            f"only {len(b)} valid trajectory points at least {cfg.thin_mm:g} mm apart; "
            f"at least {cfg.min_points} are needed (drive further along the airways)")
    c = np.asarray(centerline_ct, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) < 10 or not np.all(np.isfinite(c)):
        raise RegistrationError(f"centerline must be (N >= 10, 3) finite points, got {c.shape}")
    if centerline_directions is None:
        vc = principal_directions(c, cfg.neighbourhood_mm)
    else:
        vc = np.asarray(centerline_directions, dtype=np.float64)
        vc = vc / np.maximum(np.linalg.norm(vc, axis=1, keepdims=True), 1e-12)
    vb = principal_directions(b, cfg.neighbourhood_mm)
    target = _Target(c, vc)
    if init_ct_T_em is not None:
        starts = [np.asarray(init_ct_T_em, dtype=np.float64)]
    elif trachea_ct is not None:
        starts = _trachea_starts(b, np.asarray(trachea_ct, dtype=np.float64),
                                 2 * cfg.roll_steps) or _starts(b, c, cfg.roll_steps)
    else:
        starts = _starts(b, c, cfg.roll_steps)
    step = max(1, len(b) // 60)  # the coarse stage works on a subsample
    coarse = []
    for s in starts:
        out = _icp(target, b[::step], vb[::step], s, cfg, cfg.coarse_iterations)
        coarse.append((_score(out), out[0]))
    coarse.sort(key=lambda x: x[0])
    finals = []
    for _, s in coarse[: cfg.refine_best]:
        t, *_ = _icp(target, b, vb, s, cfg, cfg.max_iterations)
        # polish by position alone: the orientation term finds the basin, but near the optimum
        # it prefers neighbours whose direction agrees better, which biases the fit slightly
        finals.append(_icp(target, b, vb, t, cfg, cfg.max_iterations, fixed_alpha=0.0))
    finals.sort(key=_score)
    t, rms, it, conv, alpha, residual, _ = finals[0]
    inliers = float(np.mean(residual < 3.0))
    distinct = [f[1] for f in finals[1:]
                if _rotation_angle(f[0][:3, :3] @ t[:3, :3].T) > np.radians(10)]
    second = distinct[0] if distinct else float("inf")
    return RegistrationResult(t, rms, inliers, residual, it, conv, alpha, second, len(b),
                              [(f[1], f[0]) for f in finals])


def _rotation_angle(r: NDArray) -> float:
    return float(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)))


def icp_point_to_point(trajectory_em: ArrayLike, centerline_ct: ArrayLike, *,
                       init_ct_T_em: ArrayLike | None = None, max_distance_mm: float = 20.0,
                       max_iterations: int = 100, thin_mm: float = 1.0) -> NDArray[np.float64]:
    """Baseline: Open3D's plain point-to-point ICP (no orientation term, no global search).

    Without ``init_ct_T_em`` it starts from the centroids aligned and no rotation, as a plain
    ICP does; returns ``ct_T_em``.
    """
    import open3d as o3d

    b = thin_trajectory(trajectory_em, thin_mm)
    c = np.asarray(centerline_ct, dtype=np.float64)
    if len(b) < 3:
        raise RegistrationError("fewer than 3 valid trajectory points")
    if init_ct_T_em is None:
        init = np.eye(4)
        init[:3, 3] = c.mean(axis=0) - b.mean(axis=0)
    else:
        init = np.asarray(init_ct_T_em, dtype=np.float64)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c))
    result = o3d.pipelines.registration.registration_icp(
        src, dst, max_distance_mm, init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=max_iterations))
    return np.asarray(result.transformation, dtype=np.float64)
