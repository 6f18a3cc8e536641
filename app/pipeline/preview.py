"""Preview pictures of a CT with its airway tree (for the README, the CLI and the UI).

Pictures are RGB uint8 arrays in radiological display convention: the patient's right on the
image's left, superior at the top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.volume import CTVolume

__all__ = [
    "GENERATION_COLOURS", "PLANES", "SliceImage", "coronal_preview", "orthogonal_slice",
    "plane_range_mm", "window",
]

#: One colour per generation (0 = trachea), cycled beyond the last.
GENERATION_COLOURS: tuple[tuple[int, int, int], ...] = (
    (230, 25, 75), (245, 130, 48), (255, 225, 25), (60, 180, 75), (70, 240, 240),
    (0, 130, 200), (145, 30, 180), (240, 50, 230), (170, 110, 40), (128, 128, 128),
)


def window(hu: NDArray, level: float = -500.0, width: float = 1400.0) -> NDArray[np.uint8]:
    """Map HU to grey levels 0..255 through a display window (defaults: lung window)."""
    g = (np.asarray(hu, dtype=np.float32) - (level - width / 2)) / width
    return (np.clip(g, 0.0, 1.0) * 255).astype(np.uint8)


@dataclass(frozen=True)
class SliceImage:
    """A resampled plane of a CT in display orientation.

    Attributes
    ----------
    hu : (rows, cols) float32
        HU, displayed with row 0 at the top.
    origin_ct : (3,) float64
        LPS mm of pixel (row 0, col 0).
    row_dir, col_dir : (3,) float64
        Unit LPS directions of increasing row (down the image) and column (to the right).
    step_mm : float
        Pixel size.
    """

    hu: NDArray[np.float32]
    origin_ct: NDArray[np.float64]
    row_dir: NDArray[np.float64]
    col_dir: NDArray[np.float64]
    step_mm: float

    @property
    def centre_ct(self) -> NDArray[np.float64]:
        rows, cols = self.hu.shape
        return (self.origin_ct + self.row_dir * (rows - 1) * self.step_mm / 2
                + self.col_dir * (cols - 1) * self.step_mm / 2)

    def pixel_of(self, points_ct: NDArray) -> NDArray[np.float64]:
        """(N, 2) (row, col) pixel coordinates of (N, 3) LPS points projected on the plane."""
        d = np.asarray(points_ct, dtype=np.float64) - self.origin_ct
        return np.stack([d @ self.row_dir, d @ self.col_dir], axis=1) / self.step_mm


#: Display orientation per plane: (fixed LPS axis, row direction, column direction), with the
#: patient's right on the image's left and superior (or anterior, for axial) at the top.
_PLANES = {
    "axial": (2, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])),
    "coronal": (1, np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])),
    "sagittal": (0, np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0])),
}
PLANES = tuple(_PLANES)


def plane_range_mm(ct: CTVolume, plane: str) -> tuple[float, float]:
    """The LPS coordinate range covered by ``ct`` along the plane's fixed axis."""
    axis = _PLANES[plane][0]
    lo, hi = ct.bounds_ct()
    return float(lo[axis]), float(hi[axis])


def orthogonal_slice(ct: CTVolume, plane: str, position_mm: float,
                     step_mm: float | None = None) -> SliceImage:
    """Resample the axial, coronal or sagittal plane at LPS coordinate ``position_mm``.

    Works for any ``ct_T_ijk`` (oblique too), by trilinear interpolation; outside the volume
    the image is -1024 HU.
    """
    if plane not in _PLANES:
        raise ValueError(f"plane must be one of {PLANES}, got {plane!r}")
    axis, row_dir, col_dir = _PLANES[plane]
    step = float(step_mm or ct.spacing_mm.min())
    lo, hi = ct.bounds_ct()
    r_axis, c_axis = int(np.argmax(np.abs(row_dir))), int(np.argmax(np.abs(col_dir)))
    start = np.empty(3)
    start[axis] = position_mm
    start[r_axis] = hi[r_axis] if row_dir[r_axis] < 0 else lo[r_axis]
    start[c_axis] = lo[c_axis]
    rows = int(np.floor((hi[r_axis] - lo[r_axis]) / step)) + 1
    cols = int(np.floor((hi[c_axis] - lo[c_axis]) / step)) + 1
    rr, cc = np.meshgrid(np.arange(rows) * step, np.arange(cols) * step, indexing="ij")
    pts = start + rr[..., None] * row_dir + cc[..., None] * col_dir
    ijk = ct.ct_to_ijk(pts.reshape(-1, 3)).T
    img = ndimage.map_coordinates(ct.hu, ijk, order=1, mode="constant", cval=-1024.0)
    return SliceImage(img.reshape(rows, cols).astype(np.float32), start, row_dir, col_dir, step)


def coronal_preview(ct: CTVolume, tree: AirwayTree | None = None, *, y_mm: float | None = None,
                    max_width_px: int = 900) -> NDArray[np.uint8]:
    """A coronal slice (through the carina when ``tree`` is given) with the tree drawn over it.

    The centerlines are projected onto the plane and coloured by generation.
    """
    from PIL import Image, ImageDraw

    if y_mm is None:
        y_mm = (float(tree[0].points[-1, 1]) if tree is not None
                else float(np.mean(ct.bounds_ct(), axis=0)[1]))
    sl = orthogonal_slice(ct, "coronal", y_mm)
    rgb = Image.fromarray(window(sl.hu)).convert("RGB")
    scale = 1.0
    if rgb.width > max_width_px:
        scale = max_width_px / rgb.width
        rgb = rgb.resize((max_width_px, round(rgb.height * scale)), Image.Resampling.BILINEAR)
    if tree is not None:
        draw = ImageDraw.Draw(rgb)
        for br in tree.branches:
            rc = sl.pixel_of(br.points) * scale
            colour = GENERATION_COLOURS[br.generation % len(GENERATION_COLOURS)]
            draw.line(list(zip(rc[:, 1].tolist(), rc[:, 0].tolist(), strict=True)), fill=colour,
                      width=2 if br.generation < 3 else 1)
    return np.asarray(rgb)
