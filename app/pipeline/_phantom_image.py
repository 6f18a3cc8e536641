"""Paint the phantom's CT image (HU) from its analytic anatomy, with partial volume and noise.

Each tissue is blended in by the fraction of the voxel it covers, estimated from its signed
distance: f = clip(0.5 - sdf / h, 0, 1) with h the mean voxel size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from app.pipeline._phantom_airways import WALL_FRACTION, AirwayModel
from app.pipeline._phantom_body import BodyModel
from app.pipeline.sdf import RoundCone, round_cone_sdf

__all__ = ["HU", "VoxelGrid", "paint_ct", "paint_cones"]


@dataclass(frozen=True)
class _Hu:
    air: float = -1000.0
    lung: float = -850.0
    fat: float = -95.0
    soft: float = 40.0
    blood: float = 42.0
    wall: float = 45.0
    bone_trabecular: float = 260.0
    bone_cortical: float = 850.0


HU = _Hu()


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned grid: voxel (i, j, k) centre = origin + (i, j, k) * spacing (LPS mm)."""

    origin: NDArray[np.float64]
    spacing: NDArray[np.float64]
    shape: tuple[int, int, int]

    @property
    def ct_T_ijk(self) -> NDArray[np.float64]:
        m = np.eye(4)
        m[:3, :3] = np.diag(self.spacing)
        m[:3, 3] = self.origin
        return m

    def axis(self, a: int) -> NDArray[np.float64]:
        return self.origin[a] + self.spacing[a] * np.arange(self.shape[a])

    def index_box(self, lo: NDArray, hi: NDArray) -> tuple[slice, slice, slice] | None:
        """Index slices covering the LPS box [lo, hi], or None when it misses the grid."""
        a = np.floor((lo - self.origin) / self.spacing).astype(int)
        b = np.ceil((hi - self.origin) / self.spacing).astype(int) + 1
        a = np.maximum(a, 0)
        b = np.minimum(b, self.shape)
        if np.any(b <= a):
            return None
        return tuple(slice(int(x), int(y)) for x, y in zip(a, b, strict=True))  # type: ignore

    def points(self, box: tuple[slice, slice, slice]) -> NDArray[np.float64]:
        """(ni, nj, nk, 3) voxel centres of an index box."""
        axes = [self.axis(a)[box[a]] for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def _fraction(sdf: NDArray, h: float) -> NDArray[np.float32]:
    return np.clip(np.float32(0.5) - sdf.astype(np.float32) / np.float32(h), 0.0, 1.0)


def paint_cones(sdf_out: NDArray[np.float32], grid: VoxelGrid, cones: tuple[RoundCone, ...],
                scale: float = 1.0, margin_mm: float = 3.0) -> None:
    """Lower ``sdf_out`` (initialised to a large value) to the union distance of ``cones``.

    Only voxels within each cone's box plus ``margin_mm`` are touched; elsewhere the value stays
    as it was (so far voxels keep "far").
    """
    for cone in cones:
        c = cone.scaled(scale)
        box = grid.index_box(*c.bounds(margin_mm))
        if box is None:
            continue
        d = round_cone_sdf(grid.points(box), c).astype(np.float32)
        np.minimum(sdf_out[box], d, out=sdf_out[box])


def _blend(img: NDArray[np.float32], frac: NDArray[np.float32], value: float | NDArray) -> None:
    """img <- img (1 - f) + value f, in place."""
    img += frac * (np.float32(value) - img)


def _blend_cones(img: NDArray[np.float32], grid: VoxelGrid, cones: tuple[RoundCone, ...],
                 value: float, h: float, scale: float = 1.0) -> None:
    """Blend ``value`` into ``img`` over the union of ``cones`` with partial volume."""
    layer = np.full(img.shape, np.float32(1e3), dtype=np.float32)
    paint_cones(layer, grid, cones, scale=scale, margin_mm=h)
    touched = layer < 0.5 * h
    img[touched] += _fraction(layer[touched], h) * (np.float32(value) - img[touched])


def paint_ct(grid: VoxelGrid, body: BodyModel, airways: AirwayModel, rng: np.random.Generator,
             *, noise_hu: float) -> NDArray[np.int16]:
    """The phantom CT in HU, int16, indexed [i, j, k] on ``grid``."""
    h = float(np.mean(grid.spacing))
    img = np.empty(grid.shape, dtype=np.float32)
    lung_frac = np.zeros(grid.shape, dtype=np.float32)
    x = grid.axis(0).astype(np.float32)[:, None]
    y = grid.axis(1).astype(np.float32)[None, :]
    body_sdf = body.body_sdf(x, y)
    base = np.full(body_sdf.shape, HU.air, dtype=np.float32)
    _blend(base, _fraction(body_sdf, h), HU.fat)
    _blend(base, _fraction(body_sdf + body.fat_mm, h), HU.soft)
    lung_lo, lung_hi = body.lung_z_range()
    heart_lo = body.heart_centre[2] - body.heart_axes[2] - h
    heart_hi = body.heart_centre[2] + body.heart_axes[2] + h
    for k, zk in enumerate(grid.axis(2)):
        z = np.float32(zk)
        sl = base.copy()
        if lung_lo - h <= zk <= lung_hi + h:
            f = _fraction(body.lung_sdf_xyz(x, y, z), h)
            lung_frac[:, :, k] = f
            _blend(sl, f, HU.lung)
        if heart_lo <= zk <= heart_hi:
            _blend(sl, _fraction(body.heart_sdf(x, y, z), h), HU.blood)
        if zk <= body.carina[2] + 30.0 + h:
            _blend(sl, _fraction(body.aorta_sdf(x, y, z), h), HU.blood)
        _paint_spine_and_ribs(sl, x, y, body, float(zk), h)
        img[:, :, k] = sl
    _add_parenchyma_texture(img, lung_frac, grid, rng)
    del lung_frac
    _blend_cones(img, grid, airways.vessels, HU.blood, h)
    _blend_cones(img, grid, airways.lumen, HU.wall, h, scale=1 + 2 * WALL_FRACTION)
    _blend_cones(img, grid, airways.lumen, HU.air, h)
    for k in range(grid.shape[2]):  # slice by slice: float32 noise without a float64 copy
        img[:, :, k] += rng.standard_normal(grid.shape[:2], dtype=np.float32) * np.float32(noise_hu)
    return np.clip(np.rint(img), -1024, 3071).astype(np.int16)


def _add_parenchyma_texture(img: NDArray[np.float32], lung_frac: NDArray[np.float32],
                            grid: VoxelGrid, rng: np.random.Generator) -> None:
    """Correlated texture (about 25 HU, 3-4 mm grain) inside the lungs."""
    coarse_mm = 3.0
    coarse_shape = tuple(max(int(np.ceil(s * sp / coarse_mm)) + 1, 2)
                         for s, sp in zip(grid.shape, grid.spacing, strict=True))
    field = ndimage.gaussian_filter(rng.normal(size=coarse_shape).astype(np.float32), 0.7)
    field *= 25.0 / max(float(field.std()), 1e-6)
    zoom = [s / c for s, c in zip(grid.shape, coarse_shape, strict=True)]
    fine = ndimage.zoom(field, zoom, order=1, grid_mode=True, mode="nearest")
    fine = fine[: grid.shape[0], : grid.shape[1], : grid.shape[2]]
    img += lung_frac * fine


def _paint_spine_and_ribs(sl: NDArray[np.float32], x: NDArray, y: NDArray, body: BodyModel,
                          z: float, h: float) -> None:
    spine = body.spine_sdf(x, y)
    disc = (z - body.carina[2]) % 26.0 < 4.0  # intervertebral discs every 26 mm
    if disc:
        _blend(sl, _fraction(spine, h), HU.soft)
    else:
        _blend(sl, _fraction(spine, h), HU.bone_cortical)
        _blend(sl, _fraction(spine + 2.0, h), HU.bone_trabecular)
    cx, cy = body.spine_centre_xy + [0.0, body.spine_radius_mm + 9.0]
    _blend(sl, _fraction(np.hypot(x - cx, y - cy) - 7.0, h), HU.soft)  # spinal canal
    # ribs: elliptic tubes following the chest wall, descending anteriorly (-y)
    near = [z0 for z0 in body.rib_z if abs(z - z0) <= 30.0]
    if not near:
        return
    axes = body.body_axes_xy - (body.fat_mm + 10.0)
    qx = (x - body.body_centre_xy[0]) / axes[0]
    qy = (y - body.body_centre_xy[1]) / axes[1]
    radial = (np.sqrt(qx * qx + qy * qy) - 1.0) * axes.mean()
    front = np.clip(-qy, 0.0, 1.0)
    for z0 in near:
        zc = z0 - 18.0 * front  # lower in front
        d = np.sqrt((radial / 6.0) ** 2 + ((z - zc) / 5.0) ** 2) * 5.0 - 5.0
        d = np.where(qy < -0.85, np.float32(1e3), d)  # no bone at the sternal cartilage
        _blend(sl, _fraction(d, h), HU.bone_cortical)
        _blend(sl, _fraction(d + 1.5, h), HU.bone_trabecular)
