"""Automatic airway lumen segmentation from a CT (no deep learning, no user seed needed).

Two stages, every limit in mm, mm² or mm³ so that the result does not depend on voxel size:

1. **Trachea finder** (:func:`find_trachea_seed`). The slice axis of the volume whose direction
   is closest to LPS z is the axial axis; the sign of its z component says which way is
   superior (the array order is never trusted). On each axial slice of the superior part of the
   volume, the smoothed image is thresholded for air; air components touching the slice border
   (outside air) or lying outside the body are dropped; the rest must have a trachea-like area,
   lie near the body's left-right centre and continue as a tube over the next few centimetres.
   The superior-most such component, a little below its top, gives the seed (LPS mm).
2. **Central airways: region growing with global explosion control** (:func:`segment_airways`).
   On the CT lightly smoothed (``growth_sigma_mm``, enough to tame noise without washing out
   2-3 mm bronchi) the connected component of ``smoothed < t`` holding the seed is computed for
   increasing thresholds ``t``; the sweep stops before the volume jumps by more than
   ``max_growth_ratio`` in one step or exceeds ``max_volume_mm3``.
3. **Distal airways: local leak control.** The sweep goes on from there; at each threshold the
   newly reached voxels are split into connected pieces, and a piece larger than
   ``max_piece_mm3`` is a local leak (lung parenchyma percolating, not a bronchus growing by one
   threshold step): it is rejected and its neighbourhood frozen, while the other pieces are kept.
   The sweep ends when the rejected volume in one step exceeds ``stop_leak_ratio`` times the
   kept volume (the parenchyma as a whole starts to percolate) or at ``stop_hu``.
4. **Boundary**: the partial-volume rim (voxels within ``refine_mm`` below ``refine_hu``) is added
   next to thick bright walls only (a local maximum above ``refine_wall_hu`` nearby), so thin
   distal bronchi do not get a shell of parenchyma; the wall of a tube inside the airway (an
   endotracheal tube or a stent: a ring in cross-section, see :func:`_tube_walls`) is counted
   as lumen, enclosed holes are filled and only the component holding the seed is kept.

All work after the trachea search is done inside the box of the air connected to the seed, so
the field of view outside the chest costs nothing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage as ndi

from app.pipeline.volume import CTVolume

__all__ = [
    "AirwaySegmentation",
    "SegmentationConfig",
    "SegmentationError",
    "estimate_noise_hu",
    "find_trachea_seed",
    "segment_airways",
]

log = logging.getLogger(__name__)

#: ``progress(fraction in [0, 1], message)``.
ProgressCallback = Callable[[float, str], None]

_FULL = np.ones((3, 3, 3), dtype=bool)  # 26-connectivity


class SegmentationError(ValueError):
    """The airways cannot be segmented (no trachea found, bad seed, unsupported geometry)."""


class _FirstThresholdLeak(SegmentationError):
    """The seed's air is already a large space at the first threshold (see ``first_max_mm3``)."""


@dataclass(frozen=True)
class SegmentationConfig:
    """Parameters of :func:`segment_airways`; all lengths in mm, areas in mm², volumes in mm³.

    Attributes
    ----------
    sigma_mm : float
        Standard deviation of the Gaussian smoothing used to find the trachea (0 disables it).
    growth_sigma_mm : float
        Standard deviation of the Gaussian smoothing used for growing (0 disables it).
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
    first_max_mm3 : float
        An explosion at the first threshold (where no growth ratio can be judged): more than
        this, at -980 HU only the central airways' core (well under 100 cm³); a larger piece
        is air outside the body or emphysematous lung joined to the airways.
    central_max_hu : float
        The central stage hands over to the distal stage above this threshold, where the lung
        parenchyma of a noisy scan may start to leak in.
    tube_radius_mm, tube_contrast_hu, tube_max_hu : float
        Distal stage, last step: voxels below ``tube_max_hu`` that are ``tube_contrast_hu``
        darker than a grey closing of half-width ``tube_radius_mm`` (small bronchi within their
        walls) and connected to the tree are added, in pieces of at most
        ``max_tube_piece_mm3`` (``tube_contrast_hu`` 0 disables this).
    max_tube_piece_mm3 : float
    tube_roundness : float
        Ratio of the two large Hessian eigenvalues a dark-tube voxel needs (1 = round lumen).
    max_piece_mm3 : float
        Distal stage: a newly reached connected piece larger than this in one threshold step is
        a local leak.
    freeze_mm : float
        Distal stage: the neighbourhood of a rejected piece that may not be grown into later.
    stop_leak_ratio : float
        Distal stage: stop when one step's rejected volume exceeds this times the kept volume.
    seed_max_hu : float
        A seed whose smoothed HU is above this is not in air and is refused.
    body_closing_mm : float
        When the airways join a large air space at the first threshold, they are grown again
        inside the body's outline, closed over this radius (a stoma or a tube through the skin
        up to twice as wide is bridged).
    max_noise_hu : float
        Noise (:func:`estimate_noise_hu`) above which the image is refused as too noisy to
        segment automatically.
    refine_mm, refine_hu, refine_wall_hu : float
        Boundary refinement: voxels within ``refine_mm`` of the grown lumen whose smoothed HU
        is below ``refine_hu`` are added once (the partial-volume rim; 0 mm disables it) where
        the brightest voxel within 2 mm is above ``refine_wall_hu`` (a thick wall). The rim is
        never thinner than one voxel (the 6 face neighbours), since partial volume is a
        one-voxel effect.
    """

    sigma_mm: float = 0.8
    growth_sigma_mm: float = 0.4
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
    first_max_mm3: float = 150_000.0
    central_max_hu: float = -950.0
    tube_radius_mm: float = 1.5
    tube_contrast_hu: float = 200.0
    tube_max_hu: float = -800.0
    max_tube_piece_mm3: float = 1500.0
    tube_roundness: float = 0.5
    max_piece_mm3: float = 300.0
    freeze_mm: float = 1.5
    stop_leak_ratio: float = 0.5
    seed_max_hu: float = -500.0
    body_closing_mm: float = 12.0
    max_noise_hu: float = 150.0
    refine_mm: float = 0.8
    refine_hu: float = -600.0
    refine_wall_hu: float = -400.0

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
        if self.max_piece_mm3 <= 0 or self.stop_leak_ratio <= 0 or self.freeze_mm < 0:
            raise ValueError("need max_piece_mm3 > 0, stop_leak_ratio > 0 and freeze_mm >= 0")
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
    openings_ct : (M, 3) ndarray of float64
        Where the lumen meets the air outside the body (LPS mm; a stoma), when it was grown
        inside the body's outline; empty otherwise. The centerline does not end a branch there.
    """

    mask: NDArray[np.bool_]
    seed_ct: NDArray[np.float64]
    threshold_hu: float
    volume_mm3: float
    notes: tuple[str, ...]
    openings_ct: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))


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


def _largest_component(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The largest connected component of ``mask`` (all False when it has none)."""
    lab, n = ndi.label(mask)
    if n == 0:
        return np.zeros(mask.shape, dtype=bool)
    sizes = ndi.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    return lab == 1 + int(np.argmax(sizes))


def _body_2d(sm2: NDArray, body_hu: float) -> NDArray[np.bool_]:
    """The body on one slice: the largest non-air component, holes filled."""
    return ndi.binary_fill_holes(_largest_component(sm2 > body_hu))


def _inside_body(sm: NDArray, axis: int, spacing_mm: NDArray, cfg: SegmentationConfig
                 ) -> NDArray[np.bool_]:
    """The inside of the body's outline, axial slice by axial slice: the largest non-air
    component, closed over ``body_closing_mm`` (so that a stoma or a tube through the skin
    does not open the outline to the air outside), holes filled (lungs, airways). Worked out
    at about 2 mm per pixel: an outline needs no more."""
    plane = [a for a in range(3) if a != axis]
    step = np.maximum(1, np.floor(2.0 / spacing_mm[plane]).astype(int))
    px = spacing_mm[plane] * step
    r = np.maximum(1, np.ceil(cfg.body_closing_mm / px).astype(int))
    yy, xx = np.mgrid[-r[0]:r[0] + 1, -r[1]:r[1] + 1]
    disk = (yy * px[0]) ** 2 + (xx * px[1]) ** 2 <= cfg.body_closing_mm ** 2
    inside = np.zeros(sm.shape, dtype=bool)
    for k in range(sm.shape[axis]):
        sec = np.take(sm, k, axis=axis)
        body = _largest_component(sec[::step[0], ::step[1]] > cfg.body_hu)
        if not body.any():
            continue
        body = np.pad(body, ((r[0], r[0]), (r[1], r[1])))
        body = ndi.binary_fill_holes(ndi.binary_closing(body, structure=disk))
        body = body[r[0]:-r[0], r[1]:-r[1]]
        full = np.repeat(np.repeat(body, step[0], axis=0), step[1], axis=1)
        idx: list[slice | int] = [slice(None)] * 3
        idx[axis] = k
        inside[tuple(idx)] = full[:sec.shape[0], :sec.shape[1]]
    return inside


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
        f"{cfg.search_superior_fraction:.0%} of the volume. Check that the scan covers the "
        "chest up to the trachea, or give a seed point in the trachea (LPS mm) by hand"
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


def estimate_noise_hu(ct: CTVolume, max_samples: int = 2_000_000) -> float:
    """Image noise (HU): robust spread of second differences along the first index axis.

    For white noise of standard deviation s, ``x[i-1] / 2 - x[i] + x[i+1] / 2`` has standard
    deviation s * sqrt(1.5); its median absolute deviation ignores edges and texture. Voxels
    clipped at the scanner's floor (-1024 HU) are left out.
    """
    hu = np.asarray(ct.hu)
    stride = max(1, int(round((hu.size / max_samples) ** (1 / 3))))
    sub = hu[:, ::stride, ::stride].astype(np.float32)
    d = sub[1:-1] - 0.5 * (sub[:-2] + sub[2:])
    valid = (sub[1:-1] > -1020) & (sub[:-2] > -1020) & (sub[2:] > -1020)
    d = d[valid]
    if d.size < 100:
        return 0.0
    mad = float(np.median(np.abs(d - np.median(d))))
    return 1.4826 * mad / math.sqrt(1.5)


def _component(binary: NDArray[np.bool_], keep: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The 26-connected components of ``binary | keep`` that meet ``keep``."""
    lab, n = ndi.label(binary | keep, structure=_FULL)
    lut = np.zeros(n + 1, dtype=bool)
    lut[np.unique(lab[keep])] = True
    lut[0] = False
    return lut[lab]


def _crop_box(sm: NDArray, v: tuple[int, int, int], stop_hu: float) -> tuple[slice, ...]:
    """Index box of the air connected to the seed below ``stop_hu`` (lungs and airways)."""
    lab, _ = ndi.label(sm < stop_hu, structure=_FULL)
    box = ndi.find_objects((lab == lab[v]).astype(np.int8))[0]
    return tuple(slice(max(b.start - 2, 0), min(b.stop + 2, n)) for b, n in
                 zip(box, sm.shape, strict=True))


def _thresholds(seed_value: float, cfg: SegmentationConfig) -> NDArray[np.float64]:
    first = math.ceil((seed_value + 1.0) / cfg.step_hu) * cfg.step_hu
    return np.arange(max(cfg.start_hu, first), cfg.stop_hu + 1e-6, cfg.step_hu)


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
    lowest = float(np.min(ct.hu))
    if lowest > cfg.body_hu:
        raise SegmentationError(
            f"the CT has no air (lowest value {lowest:g} HU): a chest CT always shows air in the "
            "lungs and airways; check that this is a chest CT in Hounsfield units")
    noise = estimate_noise_hu(ct)
    if noise > cfg.max_noise_hu:
        raise SegmentationError(
            f"the image is too noisy for automatic segmentation: about {noise:.0f} HU of noise "
            f"(the limit is {cfg.max_noise_hu:g} HU); reconstruct with a smoother kernel or "
            "thicker slices, or denoise the series, and plan again")
    notes.append(f"image noise about {noise:.0f} HU")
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

    report(0.2, "locating the lungs")
    grow_img = _smooth(ct, cfg.growth_sigma_mm)
    if not grow_img[v] < cfg.stop_hu:
        raise SegmentationError(f"nothing grows from the seed {seed.round(1).tolist()} mm")
    box = _crop_box(grow_img, v, cfg.stop_hu)
    g = grow_img[box]
    vb = tuple(int(x - b.start) for x, b in zip(v, box, strict=True))
    seed_mask = np.zeros(g.shape, dtype=bool)
    seed_mask[vb] = True
    outside: NDArray[np.bool_] | None = None  # the outside of the body, when grown inside it
    if threshold_hu is not None:
        report(0.3, f"growing at {threshold_hu:g} HU")
        best_t = float(threshold_hu)
        if not g[vb] < best_t:
            raise SegmentationError(f"the seed's smoothed HU {g[vb]:.0f} is above the threshold "
                                    f"{best_t:g} HU: nothing grows")
        mask_b = _component(g < best_t, seed_mask)
        notes.append(f"threshold {best_t:g} HU given by the user (no leak control)")
    else:
        first: list[str] = []
        try:
            best_t, mask_b = _grow_with_leak_control(g, seed_mask, ct.spacing_mm, cfg, first,
                                                     report)
            notes.extend(first)
        except _FirstThresholdLeak as leak:  # air outside the body? then grow inside it only
            report(0.3, "the airways join a large air space: growing inside the body only")
            inside = _inside_body(grow_img, _axial_axis(ct, cfg.max_tilt_deg)[0],
                                  ct.spacing_mm, cfg)[box]
            if not inside[vb]:
                raise
            walled = np.where(inside, g, np.float32(3000.0))  # as dense as bone: no air
            tried: list[str] = []
            try:
                best_t, mask_b = _grow_with_leak_control(walled, seed_mask, ct.spacing_mm, cfg,
                                                         tried, report)
            except _FirstThresholdLeak:
                raise leak from None  # the large space is inside the body (emphysema)
            notes.append("the airway air joins air outside the body (a tracheostomy, or a tube "
                         "through the skin?): the airways were grown inside the body's outline "
                         "only; check the trachea in the 3D view")
            notes.extend(tried)
            g = walled  # and the boundary refinement below stays inside it too
            outside = ~inside
    report(0.9, "refining the boundary and filling holes")
    if cfg.refine_mm > 0:
        rim = ndi.binary_dilation(mask_b, structure=_ball(ct.spacing_mm, cfg.refine_mm))
        reach = 2 * np.ceil(2.0 / ct.spacing_mm).astype(int) + 1  # 2 mm either side
        wall = ndi.maximum_filter(g, size=tuple(int(n) for n in reach))
        mask_b |= rim & (g < cfg.refine_hu) & (wall > cfg.refine_wall_hu)
    walls = _tube_walls(mask_b)
    if walls.any():
        mask_b |= walls
        notes.append(f"{walls.sum() * voxel_mm3 / 1e3:.2f} cm³ of a tube wall inside the airway "
                     "counted as lumen (an endotracheal tube or a stent?): the centerline "
                     "follows the airway, not the tube's wall")
    mask_b = ndi.binary_fill_holes(mask_b)
    lab, _ = ndi.label(mask_b, structure=_FULL)
    mask_b = lab == lab[vb]
    mask = np.zeros(sm.shape, dtype=bool)
    mask[box] = mask_b
    openings = np.zeros((0, 3))
    if outside is not None:  # lumen voxels next to the outside: the stoma's mouth
        at = np.argwhere(mask_b & ndi.binary_dilation(outside, structure=_FULL))
        openings = ct.ijk_to_ct(at + np.array([b.start for b in box]))
    volume = float(mask.sum()) * voxel_mm3
    if volume > cfg.max_volume_mm3:
        notes.append(f"volume {volume / 1e3:.0f} cm³ over the {cfg.max_volume_mm3 / 1e3:.0f} cm³ "
                     "cap: probably leaked")
    notes.append(f"final threshold {best_t:.0f} HU, lumen {volume / 1e3:.1f} cm³")
    for note in notes:
        log.info("airway segmentation: %s", note)
    report(1.0, "done")
    return AirwaySegmentation(mask, seed, best_t, volume, tuple(notes), openings)


def _tube_walls(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Voxels of a tube's wall standing inside the airway lumen (endotracheal tube, stent).

    A tube in the trachea leaves air inside it and air around it, and between them a ring of
    wall that the region growing leaves out. The ring reaches the edge of the field of view (or
    the mouth), so a 3-D hole filling does not close it, and the mask's skeleton then runs
    round the tube in loops. In a cross-section the air around the tube is a piece of mask that
    encloses another piece, the air inside it. A tree of airways never makes one (a bronchus
    would have to wind round another), while two branches touching in a section make a hole
    with nothing inside, which is left open. Pieces are 4-connected, so the two airs still
    count as two where a thin wall lets them touch at a corner. Sections along each of the
    three grid axes are searched, so that the part of a tube bending toward the mouth is found
    too.
    """
    walls = np.zeros(mask.shape, dtype=bool)
    for axis in range(3):
        for s in range(mask.shape[axis]):
            sec = np.take(mask, s, axis=axis)
            if not sec.any():
                continue
            holes = ndi.binary_fill_holes(sec) & ~sec
            if not holes.any():
                continue
            lab, _ = ndi.label(sec)  # 4-connected pieces
            found = np.zeros(sec.shape, dtype=bool)
            for c, box in enumerate(ndi.find_objects(lab), start=1):
                if box is None or not holes[box].any():
                    continue
                inside = ndi.binary_fill_holes(lab[box] == c) & (lab[box] != c)
                if (inside & sec[box]).any():
                    found[box] |= inside & ~sec[box]
            if found.any():
                idx: list[slice | int] = [slice(None)] * 3
                idx[axis] = s
                walls[tuple(idx)] |= found
    return walls


def _grow_with_leak_control(g: NDArray, seed_mask: NDArray[np.bool_], spacing_mm: NDArray,
                            cfg: SegmentationConfig, notes: list[str],
                            report: ProgressCallback) -> tuple[float, NDArray[np.bool_]]:
    """Stages 2 and 3 of the module docstring on the cropped, smoothed image ``g``."""
    vb = tuple(int(i) for i in np.argwhere(seed_mask)[0])
    voxel_mm3 = float(np.prod(spacing_mm))
    ts = _thresholds(float(g[vb]), cfg)
    accepted = seed_mask.copy()
    best_t, prev_vol = float("nan"), 0.0
    n_steps = max(1, len(ts))
    k = 0
    for k, t in enumerate(ts):  # stage 2: global explosion control
        if t > cfg.central_max_hu and prev_vol > 0:
            notes.append(f"central airways: grown to {best_t:.0f} HU ({prev_vol / 1e3:.1f} cm³)")
            break
        report(0.3 + 0.3 * k / n_steps, f"central airways at {t:.0f} HU")
        m = _component(g < t, seed_mask)
        vol = float(m.sum()) * voxel_mm3
        if vol > cfg.max_volume_mm3 or (prev_vol > 0 and vol > cfg.max_growth_ratio * prev_vol) \
                or (prev_vol == 0 and vol > cfg.first_max_mm3):
            notes.append(f"central airways: explosion at {t:.0f} HU ({prev_vol / 1e3:.1f} -> "
                         f"{vol / 1e3:.1f} cm³); kept {best_t:.0f} HU")
            break
        best_t, accepted, prev_vol = float(t), m, vol
    else:
        notes.append(f"central airways: no explosion up to {cfg.stop_hu:g} HU")
        return best_t, accepted
    if prev_vol == 0:  # the very first threshold already leaked: nothing to keep
        raise _FirstThresholdLeak(
            f"the airway air joins a large air space already at {ts[0]:.0f} HU "
            f"({vol / 1e3:.0f} cm³), also inside the body's outline: lung of very low density "
            "(emphysema) or a bulla touching the airways, or air outside the body through an "
            "opening too wide to bridge (the mouth or nose in the field of view); give a lower "
            "threshold if the airways are darker than that air")
    frozen = np.zeros(g.shape, dtype=bool)
    freeze = _ball(spacing_mm, cfg.freeze_mm)

    rejected_total = 0.0
    for j, t in enumerate(ts[k:]):  # stage 3: local leak control
        report(0.6 + 0.3 * j / n_steps, f"distal airways at {t:.0f} HU")
        added = _component((g < t) & ~frozen, accepted) & ~accepted
        lab, n = ndi.label(added, structure=_FULL)
        if n == 0:
            continue
        sizes = ndi.sum_labels(added, lab, index=np.arange(1, n + 1)) * voxel_mm3
        bad = np.zeros(n + 1, dtype=bool)
        bad[1:] = sizes > cfg.max_piece_mm3
        kept_vol = float(accepted.sum()) * voxel_mm3
        rejected = float(sizes[bad[1:]].sum())
        if rejected > cfg.stop_leak_ratio * kept_vol:
            notes.append(f"distal airways: the lung percolates at {t:.0f} HU "
                         f"({rejected / 1e3:.1f} cm³ of leaks); kept {best_t:.0f} HU")
            break
        if bad.any():
            leak = bad[lab]
            frozen |= ndi.binary_dilation(leak, structure=freeze) & ~accepted
            rejected_total += rejected
        accepted |= added & ~bad[lab]
        best_t = float(t)
    if rejected_total:
        notes.append(f"distal airways: {rejected_total / 1e3:.1f} cm³ of local leaks rejected")
    # stage 3b: small bronchi ringed by their walls (dark tubes) connected to the tree
    dark_tube = _dark_tubes(g, spacing_mm, cfg) & ~frozen
    added = _component(dark_tube, accepted) & ~accepted
    lab, n = ndi.label(added, structure=_FULL)
    if n:
        sizes = ndi.sum_labels(added, lab, index=np.arange(1, n + 1)) * voxel_mm3
        ok = np.zeros(n + 1, dtype=bool)
        ok[1:] = sizes <= cfg.max_tube_piece_mm3
        accepted |= ok[lab]
        notes.append(f"distal airways: {sizes[ok[1:]].sum() / 1e3:.1f} cm³ of small bronchi "
                     f"added by wall contrast, {sizes[~ok[1:]].sum() / 1e3:.1f} cm³ refused")
    return best_t, accepted


def _dark_tubes(g: NDArray, spacing_mm: NDArray, cfg: SegmentationConfig) -> NDArray[np.bool_]:
    """Voxels darker than their surroundings by ``tube_contrast_hu`` (black top-hat).

    A grey closing with a box of half-width ``tube_radius_mm`` fills lumens narrower than the box
    with the level of their walls; in the lung parenchyma it only fills noise dips. Small
    bronchi, whose lumen is hardly darker than the parenchyma once smoothed but is ringed by a
    bright wall, stand out.
    """
    if cfg.tube_contrast_hu <= 0:
        return np.zeros(g.shape, dtype=bool)
    half = np.maximum(np.round(cfg.tube_radius_mm / spacing_mm).astype(int), 1)
    size = tuple(int(n) for n in 2 * half + 1)
    closed = ndi.minimum_filter(ndi.maximum_filter(g, size=size), size=size)
    cand = ((closed - g) > cfg.tube_contrast_hu) & (g < cfg.tube_max_hu)
    return _round_cross_section(g, cand, spacing_mm, cfg.tube_roundness)


def _round_cross_section(g: NDArray, cand: NDArray[np.bool_], spacing_mm: NDArray,
                         min_ratio: float) -> NDArray[np.bool_]:
    """Keep candidates whose intensity is a minimum across two directions (a tube), not one.

    With the Hessian eigenvalues sorted by size, |l1| <= |l2| <= |l3|, the lumen of a dark tube
    has l2 and l3 both positive and similar; the dark gap between two bright structures (a
    groove or sheet) has l2 near zero. Second derivatives by central differences (in HU/mm²).
    """
    idx = np.argwhere(cand)
    inner = np.all((idx > 0) & (idx < np.array(g.shape) - 1), axis=1)
    idx = idx[inner]
    if not len(idx):
        return np.zeros(g.shape, dtype=bool)
    i, j, k = idx.T
    h = spacing_mm

    def at(a: int, b: int, c: int) -> NDArray:
        return g[i + a, j + b, k + c].astype(np.float64)

    c0 = at(0, 0, 0)
    hess = np.empty((len(idx), 3, 3))
    hess[:, 0, 0] = (at(1, 0, 0) - 2 * c0 + at(-1, 0, 0)) / h[0] ** 2
    hess[:, 1, 1] = (at(0, 1, 0) - 2 * c0 + at(0, -1, 0)) / h[1] ** 2
    hess[:, 2, 2] = (at(0, 0, 1) - 2 * c0 + at(0, 0, -1)) / h[2] ** 2
    hess[:, 0, 1] = hess[:, 1, 0] = (at(1, 1, 0) - at(1, -1, 0) - at(-1, 1, 0)
                                     + at(-1, -1, 0)) / (4 * h[0] * h[1])
    hess[:, 0, 2] = hess[:, 2, 0] = (at(1, 0, 1) - at(1, 0, -1) - at(-1, 0, 1)
                                     + at(-1, 0, -1)) / (4 * h[0] * h[2])
    hess[:, 1, 2] = hess[:, 2, 1] = (at(0, 1, 1) - at(0, 1, -1) - at(0, -1, 1)
                                     + at(0, -1, -1)) / (4 * h[1] * h[2])
    ev = np.linalg.eigvalsh(hess)
    ev = np.take_along_axis(ev, np.argsort(np.abs(ev), axis=1), axis=1)
    l2, l3 = ev[:, 1], ev[:, 2]
    keep = (l2 > 0) & (l3 > 0) & (l2 >= min_ratio * l3)
    out = np.zeros(g.shape, dtype=bool)
    out[tuple(idx[keep].T)] = True
    return out
