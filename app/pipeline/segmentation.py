"""Automatic airway lumen segmentation from a CT (no deep learning, no user seed needed).

Two stages, every limit in mm, mm² or mm³ so that the result does not depend on voxel size:

1. **Trachea finder** (:func:`find_trachea_seed`). The slice axis of the volume whose direction
   is closest to LPS z is the axial axis; the sign of its z component says which way is
   superior (the array order is never trusted). On each axial slice of the superior part of the
   volume, the smoothed image is thresholded for air; air components touching the slice border
   (outside air) or lying outside the body are dropped; the rest must have a trachea-like area,
   lie near the body's left-right centre and continue as a tube over the next few centimetres.
   The superior-most such component, a little below its top, gives the seed (LPS mm).
2. **Region growing with explosion control** (:func:`segment_airways`). The CT is smoothed with
   a Gaussian of ``sigma_mm``; the connected component of ``smoothed < t`` holding the seed is
   computed for increasing thresholds ``t``; the sweep stops before the volume jumps by more
   than ``max_growth_ratio`` in one step or exceeds ``max_volume_mm3`` and keeps the last good
   threshold. Enclosed holes are filled and only the component holding the seed is kept.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage as ndi

from app.pipeline.volume import CTVolume

__all__ = [
    "AirwaySegmentation",
    "SegmentationConfig",
    "SegmentationError",
    "find_trachea_seed",
    "segment_airways",
]

log = logging.getLogger(__name__)

#: ``progress(fraction in [0, 1], message)``.
ProgressCallback = Callable[[float, str], None]

_FULL = np.ones((3, 3, 3), dtype=bool)  # 26-connectivity


class SegmentationError(ValueError):
    """The airways cannot be segmented (no trachea found, bad seed, unsupported geometry)."""


@dataclass(frozen=True)
class SegmentationConfig:
    """Parameters of :func:`segment_airways`; all lengths in mm, areas in mm², volumes in mm³.

    Attributes
    ----------
    sigma_mm : float
        Standard deviation of the Gaussian smoothing (0 disables it).
    trachea_air_hu : float
        Smoothed HU below which a voxel counts as air when looking for the trachea.
    body_hu : float
        Smoothed HU above which a voxel counts as body (for the body outline per slice).
    trachea_area_mm2 : (float, float)
        Plausible cross-section area of the trachea lumen on an axial slice.
    max_offcentre_mm : float
        Largest left-right distance between the trachea candidate and the body's centre.
    tube_length_mm : float
        The candidate must continue, slice after slice, this far inferiorly.
    tube_step_mm : float
        Largest in-plane shift of the tube's centre between consecutive slices.
    search_superior_fraction : float
        Only the superior fraction of the volume's z extent is searched for the trachea.
    seed_depth_mm : float
        Depth of the seed below the top of the detected tube.
    max_tilt_deg : float
        Largest angle between the slice normal and LPS z that the trachea finder accepts.
    start_hu, stop_hu, step_hu : float
        Threshold sweep of the region growing (smoothed HU).
    max_growth_ratio : float
        An explosion: the volume grows by more than this factor in one step.
    max_volume_mm3 : float
        An explosion: the volume exceeds this (a real airway lumen is well under 300 cm³).
    seed_max_hu : float
        A seed whose smoothed HU is above this is not in air and is refused.
    refine_mm, refine_hu : float
        Boundary refinement: voxels within ``refine_mm`` of the grown lumen whose smoothed HU
        is below ``refine_hu`` are added once (the partial-volume rim; 0 mm disables it). The
        rim is never thinner than one voxel (the 6 face neighbours), since partial volume is a
        one-voxel effect; a wider rim leaks into the lung around small bronchi.
    """

    sigma_mm: float = 0.8
    trachea_air_hu: float = -900.0
    body_hu: float = -500.0
    trachea_area_mm2: tuple[float, float] = (math.pi * 4.0**2, math.pi * 13.0**2)
    max_offcentre_mm: float = 30.0
    tube_length_mm: float = 20.0
    tube_step_mm: float = 6.0
    search_superior_fraction: float = 0.6
    seed_depth_mm: float = 10.0
    max_tilt_deg: float = 30.0
    start_hu: float = -980.0
    stop_hu: float = -700.0
    step_hu: float = 10.0
    max_growth_ratio: float = 1.5
    max_volume_mm3: float = 500_000.0
    seed_max_hu: float = -500.0
    refine_mm: float = 0.8
    refine_hu: float = -600.0

    def __post_init__(self) -> None:
        if self.sigma_mm < 0 or self.tube_length_mm <= 0 or self.seed_depth_mm < 0:
            raise ValueError("sigma_mm and seed_depth_mm must be >= 0, tube_length_mm > 0")
        if not 0 < self.trachea_area_mm2[0] < self.trachea_area_mm2[1]:
            raise ValueError(f"trachea_area_mm2 must be (lo, hi), 0 < lo < hi, "
                             f"got {self.trachea_area_mm2}")
        if self.step_hu <= 0 or self.start_hu >= self.stop_hu:
            raise ValueError("need step_hu > 0 and start_hu < stop_hu")
        if self.max_growth_ratio <= 1 or self.max_volume_mm3 <= 0:
            raise ValueError("need max_growth_ratio > 1 and max_volume_mm3 > 0")
        if not 0 < self.search_superior_fraction <= 1:
            raise ValueError("search_superior_fraction must be in (0, 1]")


@dataclass(frozen=True, eq=False)
class AirwaySegmentation:
    """The airway lumen found in a CT.

    Attributes
    ----------
    mask : (I, J, K) ndarray of bool
        Lumen voxels on the CT grid, indexed like ``CTVolume.hu``; one 26-connected component.
    seed_ct : (3,) ndarray of float64
        The seed in the trachea, LPS mm (found automatically or given by the user).
    threshold_hu : float
        The smoothed-HU threshold of the final growth.
    volume_mm3 : float
        Lumen volume in mm³.
    notes : tuple of str
        What was decided on the way (for the log and the UI).
    """

    mask: NDArray[np.bool_]
    seed_ct: NDArray[np.float64]
    threshold_hu: float
    volume_mm3: float
    notes: tuple[str, ...]


def _smooth(ct: CTVolume, sigma_mm: float) -> NDArray[np.float32]:
    hu = np.asarray(ct.hu, dtype=np.float32)
    if sigma_mm <= 0:
        return hu
    return ndi.gaussian_filter(hu, sigma=sigma_mm / ct.spacing_mm, mode="nearest")


def _axial_axis(ct: CTVolume, max_tilt_deg: float) -> tuple[int, int]:
    """(index axis closest to LPS z, +1 if increasing that index goes superior else -1)."""
    zc = ct.direction[2]  # z component of each index axis' direction
    axis = int(np.argmax(np.abs(zc)))
    tilt = math.degrees(math.acos(min(1.0, abs(float(zc[axis])))))
    if tilt > max_tilt_deg:
        raise SegmentationError(
            f"no index axis is within {max_tilt_deg:g} deg of the patient's z axis (best is "
            f"{tilt:.1f} deg off): oblique volumes are not supported yet; pass seed_ct"
        )
    return axis, (1 if zc[axis] > 0 else -1)


def _slice(arr: NDArray, axis: int, s: int) -> NDArray:
    return np.take(arr, s, axis=axis)


def _body_2d(sm2: NDArray, body_hu: float) -> NDArray[np.bool_]:
    """The body on one slice: the largest non-air component, holes filled."""
    lab, n = ndi.label(sm2 > body_hu)
    if n == 0:
        return np.zeros(sm2.shape, dtype=bool)
    sizes = ndi.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    return ndi.binary_fill_holes(lab == 1 + int(np.argmax(sizes)))


def _touches_border(comp: NDArray[np.bool_]) -> bool:
    return bool(comp[0].any() or comp[-1].any() or comp[:, 0].any() or comp[:, -1].any())


def _candidates(ct: CTVolume, sm: NDArray, axis: int, s: int,
                cfg: SegmentationConfig) -> list[tuple[NDArray[np.float64], NDArray[np.bool_]]]:
    """Trachea-like air components on slice ``s``: (centroid LPS mm, 2-D mask) each."""
    sm2 = _slice(sm, axis, s)
    body = _body_2d(sm2, cfg.body_hu)
    if not body.any():
        return []
    plane = [a for a in range(3) if a != axis]
    cols = ct.ct_T_ijk[:3, plane]
    pixel_mm2 = float(np.linalg.norm(np.cross(cols[:, 0], cols[:, 1])))
    lab, n = ndi.label(sm2 < cfg.trachea_air_hu)
    if n == 0:
        return []
    body_xy = np.argwhere(body).mean(axis=0)
    body_ct = _plane_to_ct(ct, axis, s, body_xy)
    out = []
    for idx, sl in enumerate(ndi.find_objects(lab), start=1):
        comp = np.zeros_like(body)
        comp[sl] = lab[sl] == idx
        area = comp.sum() * pixel_mm2
        if not cfg.trachea_area_mm2[0] <= area <= cfg.trachea_area_mm2[1]:
            continue
        if _touches_border(comp) or not body[comp].all():
            continue
        c_ct = _plane_to_ct(ct, axis, s, np.argwhere(comp).mean(axis=0))
        if abs(c_ct[0] - body_ct[0]) > cfg.max_offcentre_mm:
            continue
        out.append((c_ct, comp))
    return out


def _plane_to_ct(ct: CTVolume, axis: int, s: int, uv: NDArray) -> NDArray[np.float64]:
    ijk = np.insert(np.asarray(uv, dtype=np.float64), axis, float(s))
    return ct.ijk_to_ct(ijk)[0]


def find_trachea_seed(ct: CTVolume, config: SegmentationConfig | None = None, *,
                      smoothed: NDArray | None = None) -> tuple[NDArray[np.float64], str]:
    """Find a seed point inside the trachea lumen from the CT alone.

    Parameters
    ----------
    ct : CTVolume
    config : SegmentationConfig, optional
    smoothed : (I, J, K) ndarray, optional
        ``ct.hu`` already smoothed with ``config.sigma_mm`` (saves recomputing it).

    Returns
    -------
    seed_ct : (3,) ndarray of float64
        LPS mm, on the tube's centre ``seed_depth_mm`` below its superior-most slice.
    note : str
        How the seed was found.

    Raises
    ------
    SegmentationError
        No trachea-like tube was found, or the volume is too oblique.
    """
    cfg = config or SegmentationConfig()
    sm = _smooth(ct, cfg.sigma_mm) if smoothed is None else smoothed
    axis, up = _axial_axis(ct, cfg.max_tilt_deg)
    n = ct.shape[axis]
    dz = float(ct.spacing_mm[axis])
    order = list(range(n - 1, -1, -1)) if up > 0 else list(range(n))  # superior first
    searched = order[: max(1, int(math.ceil(n * cfg.search_superior_fraction)))]
    need = max(2, int(math.ceil(cfg.tube_length_mm / dz)))
    cache: dict[int, list] = {}

    def cands(s: int) -> list:
        if s not in cache:
            cache[s] = _candidates(ct, sm, axis, s, cfg)
        return cache[s]

    for pos, s in enumerate(searched):
        for c_ct, _ in cands(s):
            path = [c_ct]
            for s2 in order[pos + 1: pos + 1 + need]:
                nxt = [c for c, _ in cands(s2)
                       if np.linalg.norm((c - path[-1])[:2]) <= cfg.tube_step_mm]
                if not nxt:
                    break
                path.append(min(nxt, key=lambda c: np.linalg.norm((c - path[-1])[:2])))
            if len(path) < need + 1 and pos + len(path) < len(order):
                continue
            depth = min(len(path) - 1, int(round(cfg.seed_depth_mm / dz)))
            seed = path[depth]
            note = (f"trachea found automatically: tube of {len(path)} axial slices from "
                    f"z={path[0][2]:.1f} mm; seed at LPS ({seed[0]:.1f}, {seed[1]:.1f}, "
                    f"{seed[2]:.1f}) mm")
            return seed, note
    raise SegmentationError(
        f"no trachea found: no air tube of area {cfg.trachea_area_mm2[0]:.0f}-"
        f"{cfg.trachea_area_mm2[1]:.0f} mm² within {cfg.max_offcentre_mm:g} mm of the body's "
        f"left-right centre and {cfg.tube_length_mm:g} mm long in the superior "
        f"{cfg.search_superior_fraction:.0%} of the volume; give seed_ct (LPS mm) by hand"
    )


def _check_seed(ct: CTVolume, sm: NDArray, seed_ct: ArrayLike,
                cfg: SegmentationConfig) -> tuple[NDArray[np.float64], tuple[int, int, int]]:
    seed = np.asarray(seed_ct, dtype=np.float64).reshape(-1)
    if seed.shape != (3,) or not np.all(np.isfinite(seed)):
        raise SegmentationError(f"seed_ct must be a finite LPS point (3,), got {seed_ct!r}")
    ijk = np.round(ct.ct_to_ijk(seed)[0]).astype(int)
    if np.any(ijk < 0) or np.any(ijk >= np.asarray(ct.shape)):
        raise SegmentationError(f"seed {seed.round(1).tolist()} mm is outside the CT volume")
    v = tuple(int(x) for x in ijk)
    if sm[v] > cfg.seed_max_hu:
        raise SegmentationError(
            f"seed {seed.round(1).tolist()} mm is not in air: smoothed HU {sm[v]:.0f} > "
            f"{cfg.seed_max_hu:g}")
    axis, _ = _axial_axis(ct, 89.0)
    uv = tuple(x for a, x in enumerate(v) if a != axis)
    if not _body_2d(_slice(sm, axis, v[axis]), cfg.body_hu)[uv]:
        raise SegmentationError(
            f"seed {seed.round(1).tolist()} mm is in the air outside the body, not in an airway")
    return seed, v


def _ball(spacing_mm: NDArray, radius_mm: float) -> NDArray[np.bool_]:
    """A structuring element of the offsets within ``radius_mm`` (at least the 6 faces)."""
    r = max(radius_mm, float(np.min(spacing_mm)))
    half = np.floor(r / spacing_mm + 1e-9).astype(int)
    grids = np.meshgrid(*[np.arange(-h, h + 1) * sp for h, sp in zip(half, spacing_mm,
                                                                     strict=True)],
                        indexing="ij")
    dist = np.sqrt(sum(g**2 for g in grids))
    faces = sum((np.abs(g) > 0).astype(int) for g in grids) <= 1
    return (dist <= r + 1e-9) | (faces & (dist <= float(np.max(spacing_mm)) + 1e-9))


def _grow(sm: NDArray, seed: tuple[int, int, int], t: float) -> NDArray[np.bool_]:
    """The 26-connected component of ``sm < t`` holding ``seed`` (empty if the seed is not)."""
    if not sm[seed] < t:
        return np.zeros(sm.shape, dtype=bool)
    lab, _ = ndi.label(sm < t, structure=_FULL)
    return lab == lab[seed]


def segment_airways(ct: CTVolume, *, config: SegmentationConfig | None = None,
                    seed_ct: ArrayLike | None = None, threshold_hu: float | None = None,
                    progress: ProgressCallback | None = None) -> AirwaySegmentation:
    """Segment the airway lumen of ``ct``.

    Parameters
    ----------
    ct : CTVolume
    config : SegmentationConfig, optional
    seed_ct : (3,) array-like, optional
        A point in the trachea (LPS mm) to use instead of the automatic trachea finder.
    threshold_hu : float, optional
        Grow once at this smoothed-HU threshold instead of sweeping (no explosion control).
    progress : callable, optional
        ``progress(fraction, message)`` called as the work advances.

    Returns
    -------
    AirwaySegmentation

    Raises
    ------
    SegmentationError
        No trachea found, a bad seed (outside the volume, outside the body, not in air), or
        nothing grows from the seed.
    """
    cfg = config or SegmentationConfig()
    report = progress or (lambda f, m: None)
    notes: list[str] = []
    report(0.0, "smoothing")
    sm = _smooth(ct, cfg.sigma_mm)
    voxel_mm3 = float(abs(np.linalg.det(ct.ct_T_ijk[:3, :3])))
    if seed_ct is None:
        report(0.1, "looking for the trachea")
        seed_ct, note = find_trachea_seed(ct, cfg, smoothed=sm)
        notes.append(note)
    else:
        notes.append("seed given by the user")
    seed, v = _check_seed(ct, sm, seed_ct, cfg)

    if threshold_hu is not None:
        report(0.3, f"growing at {threshold_hu:g} HU")
        best_t, mask = float(threshold_hu), _grow(sm, v, float(threshold_hu))
        notes.append(f"threshold {best_t:g} HU given by the user (no explosion control)")
    else:
        first = math.ceil((float(sm[v]) + 1.0) / cfg.step_hu) * cfg.step_hu
        ts = np.arange(max(cfg.start_hu, first), cfg.stop_hu + 1e-6, cfg.step_hu)
        best_t, mask, prev_vol = float("nan"), np.zeros(sm.shape, dtype=bool), 0.0
        for n, t in enumerate(ts):
            report(0.3 + 0.6 * n / max(1, len(ts)), f"growing at {t:.0f} HU")
            m = _grow(sm, v, float(t))
            vol = float(m.sum()) * voxel_mm3
            if vol > cfg.max_volume_mm3 or (prev_vol > 0 and vol > cfg.max_growth_ratio * prev_vol):
                notes.append(f"explosion at {t:.0f} HU ({prev_vol / 1e3:.1f} -> {vol / 1e3:.1f} "
                             f"cm³); kept {best_t:.0f} HU")
                break
            if vol > 0:
                best_t, mask, prev_vol = float(t), m, vol
        else:
            notes.append(f"no explosion up to {cfg.stop_hu:g} HU")
    if not mask.any():
        raise SegmentationError(f"nothing grows from the seed {seed.round(1).tolist()} mm")
    report(0.9, "refining the boundary and filling holes")
    if cfg.refine_mm > 0:
        rim = ndi.binary_dilation(mask, structure=_ball(ct.spacing_mm, cfg.refine_mm))
        mask |= rim & (sm < cfg.refine_hu)
    mask = ndi.binary_fill_holes(mask)
    lab, _ = ndi.label(mask, structure=_FULL)
    mask = lab == lab[v]
    volume = float(mask.sum()) * voxel_mm3
    if volume > cfg.max_volume_mm3:
        notes.append(f"volume {volume / 1e3:.0f} cm³ over the {cfg.max_volume_mm3 / 1e3:.0f} cm³ "
                     "cap: probably leaked")
    notes.append(f"threshold {best_t:.0f} HU, lumen {volume / 1e3:.1f} cm³")
    for note in notes:
        log.info("airway segmentation: %s", note)
    report(1.0, "done")
    return AirwaySegmentation(mask, seed, best_t, volume, tuple(notes))
