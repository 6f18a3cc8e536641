"""Analytic chest anatomy of the synthetic phantom: body, lungs, heart, mediastinum, spine, ribs.

Every organ is a signed distance (mm, negative inside) in LPS so the image can be painted with
partial volume at any resolution and the airway growth can test "inside the lungs".
Frame: +x patient left, +y posterior, +z superior; positions are relative to the carina.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["BodyModel", "ellipsoid_sdf", "sample_body"]


def ellipsoid_sdf(p: NDArray, centre: NDArray, axes: NDArray) -> NDArray:
    """Approximate signed distance (mm) to an axis-aligned ellipsoid (exact on the surface).

    Uses d = k0 (k0 - 1) / k1 with k0 = |q / axes|, k1 = |q / axes^2|, whose gradient is close to
    unit near the surface (good for partial-volume painting and margins). ``p`` is (..., 3).
    """
    return _ellipsoid_xyz(p[..., 0], p[..., 1], p[..., 2], centre, axes)


def _ellipsoid_xyz(x, y, z, centre, axes):
    qx, qy, qz = (x - centre[0]) / axes[0], (y - centre[1]) / axes[1], (z - centre[2]) / axes[2]
    k0 = np.sqrt(qx * qx + qy * qy + qz * qz)
    k1 = np.sqrt((qx / axes[0]) ** 2 + (qy / axes[1]) ** 2 + (qz / axes[2]) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _ellipse_xy(x, y, centre_xy, axes_xy):
    qx, qy = (x - centre_xy[0]) / axes_xy[0], (y - centre_xy[1]) / axes_xy[1]
    k0 = np.sqrt(qx * qx + qy * qy)
    k1 = np.sqrt((qx / axes_xy[0]) ** 2 + (qy / axes_xy[1]) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


@dataclass(frozen=True)
class BodyModel:
    """Organ geometry (LPS mm). All shapes are drawn from the seed by :func:`sample_body`."""

    carina: NDArray[np.float64]
    body_centre_xy: NDArray[np.float64]
    body_axes_xy: NDArray[np.float64]
    fat_mm: float
    lung_centres: tuple[NDArray[np.float64], NDArray[np.float64]]  # right, left
    lung_axes: tuple[NDArray[np.float64], NDArray[np.float64]]
    mediastinum_half_width_mm: float
    heart_centre: NDArray[np.float64]
    heart_axes: NDArray[np.float64]
    spine_centre_xy: NDArray[np.float64]
    spine_radius_mm: float
    aorta_centre_xy: NDArray[np.float64]
    aorta_radius_mm: float
    rib_z: tuple[float, ...]
    fov_min: NDArray[np.float64]
    fov_max: NDArray[np.float64]

    # --- organs: each takes broadcastable x, y, z arrays (LPS mm) ---------------------------
    def body_sdf(self, x, y):
        return _ellipse_xy(x, y, self.body_centre_xy, self.body_axes_xy)

    def spine_sdf(self, x, y):
        r = np.hypot(x - self.spine_centre_xy[0], y - self.spine_centre_xy[1])
        return r - self.spine_radius_mm

    def heart_sdf(self, x, y, z):
        return _ellipsoid_xyz(x, y, z, self.heart_centre, self.heart_axes)

    def aorta_sdf(self, x, y, z):
        r = np.hypot(x - self.aorta_centre_xy[0], y - self.aorta_centre_xy[1])
        d = r - self.aorta_radius_mm
        # descending aorta from 30 mm above the carina downwards
        return np.maximum(d, z - (self.carina[2] + 30.0))

    def lung_z_range(self) -> tuple[float, float]:
        lo = min(c[2] - a[2] for c, a in zip(self.lung_centres, self.lung_axes, strict=True))
        hi = max(c[2] + a[2] for c, a in zip(self.lung_centres, self.lung_axes, strict=True))
        return lo, hi

    def lung_sdf_xyz(self, x, y, z):
        """Signed distance to the lungs, mediastinum, heart, spine and aorta excluded."""
        out = np.minimum(_ellipsoid_xyz(x, y, z, self.lung_centres[0], self.lung_axes[0]),
                         _ellipsoid_xyz(x, y, z, self.lung_centres[1], self.lung_axes[1]))
        out = np.maximum(out, self.mediastinum_half_width_mm - np.abs(x - self.carina[0]))
        out = np.maximum(out, 6.0 - self.heart_sdf(x, y, z))
        out = np.maximum(out, 12.0 - self.spine_sdf(x, y))
        out = np.maximum(out, 4.0 - self.aorta_sdf(x, y, z))
        # chest wall: keep the lungs 12 mm inside the body outline
        return np.maximum(out, self.body_sdf(x, y) + 12.0)

    def lung_sdf(self, p: NDArray) -> NDArray:
        """:meth:`lung_sdf_xyz` for (..., 3) points."""
        return self.lung_sdf_xyz(p[..., 0], p[..., 1], p[..., 2])


def sample_body(rng: np.random.Generator, carina: NDArray[np.float64], trachea_top_z: float,
                scale: float) -> BodyModel:
    """Draw organ sizes around ``carina`` (LPS mm) with seed-controlled variety."""
    u = rng.uniform
    cx, cy, cz = carina
    body_axes = np.array([u(150, 165), u(105, 118)]) * scale
    body_centre = np.array([cx, cy + 10.0])
    lung_axes_r = np.array([u(58, 64), u(88, 96), u(118, 128)]) * scale
    lung_axes_l = lung_axes_r * np.array([u(0.92, 0.98), u(0.95, 1.0), u(0.95, 1.0)])
    lung_r = np.array([cx - 68 * scale, cy + 8.0, cz - 38 * scale])
    lung_l = np.array([cx + 68 * scale, cy + 8.0, cz - 41 * scale])
    heart_c = np.array([cx + u(18, 30), cy - u(45, 55), cz - u(75, 90) * scale])
    heart_axes = np.array([u(52, 60), u(42, 48), u(55, 62)]) * scale
    spine_c = np.array([cx, cy + body_axes[1] - u(42, 48)])
    aorta_c = np.array([cx + u(18, 24), spine_c[1] - 28.0])
    bottom = lung_r[2] - lung_axes_r[2]
    rib_top = cz + 60.0
    rib_z = tuple(float(z) for z in np.arange(rib_top, bottom + 10.0, -u(23.0, 27.0)))
    margin = np.array([12.0, 12.0, 8.0])
    fov_min = np.array([cx - body_axes[0], body_centre[1] - body_axes[1], bottom - 10.0]) - margin
    top = trachea_top_z + 6.0
    fov_max = np.array([cx + body_axes[0], body_centre[1] + body_axes[1], top]) + margin
    return BodyModel(
        carina=np.asarray(carina, dtype=np.float64),
        body_centre_xy=body_centre,
        body_axes_xy=body_axes,
        fat_mm=u(8.0, 16.0),
        lung_centres=(lung_r, lung_l),
        lung_axes=(lung_axes_r, lung_axes_l),
        mediastinum_half_width_mm=u(13.0, 17.0),
        heart_centre=heart_c,
        heart_axes=heart_axes,
        spine_centre_xy=spine_c,
        spine_radius_mm=u(16.0, 19.0),
        aorta_centre_xy=aorta_c,
        aorta_radius_mm=u(11.0, 13.0),
        rib_z=rib_z,
        fov_min=fov_min,
        fov_max=fov_max,
    )
