"""Gantry tilt: a stack of slices whose positions step off the slice normal, put on a grid.

A CT acquired with a tilted gantry is a stack of parallel slice planes whose
ImagePositionPatient values step along the table, not along the planes' normal: the voxel grid
``ct_T_ijk`` is sheared. Planning needs an orthogonal grid, so the stack is resampled onto the
orthogonal grid of its own slice planes: slice ``k`` stays slice ``k`` (same plane, same
thickness, no interpolation between slices) and is shifted within its plane by ``k`` times the
step's in-plane part, by cubic B-spline interpolation (see :data:`ORDER`). The grid
grows by the total shift so no voxel is lost; what no slice covers is filled with the series'
lowest value (what the scanner wrote outside its field of view).

The output's slice normal is the planes' own normal, so a series whose planes are tilted
(ImageOrientationPatient not axial) gives an oblique grid, as the acquisition was.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi

__all__ = ["ORDER", "untilt"]

#: Cubic B-spline interpolation within each slice: on the default phantom tilted by 12 degrees
#: it kept the small bronchi that linear interpolation's blur loses (branches detected 0.99
#: against 0.95 of the untilted plan's, generations 0-6).
ORDER = 3


def untilt(hu: NDArray, ct_T_ijk: NDArray[np.float64]) -> tuple[NDArray, NDArray[np.float64]]:
    """``hu`` (I, J, K) on the sheared grid ``ct_T_ijk``, resampled onto the orthogonal grid of
    its slice planes; returns (the new array, its ``ct_T_ijk``).

    The array keeps its dtype (integer HU are rounded, and no value leaves the input's range)
    and comes back Fortran-ordered, like the loaders' arrays. The new grid has the same pixel
    spacing and orientation in-plane, and the slice spacing is the step's part along the
    normal.
    """
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    row, col, step = m[:3, 0], m[:3, 1], m[:3, 2]
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    along = float(step @ normal)
    # the step's in-plane part, in pixels of i and j (row and col are orthogonal)
    du = float(step @ row) / float(row @ row)
    dv = float(step @ col) / float(col @ col)
    ni, nj, nk = hu.shape
    total_u, total_v = (nk - 1) * du, (nk - 1) * dv
    eps = 1e-6  # a shift of 1e-15 pixels (a fitted step's rounding) grows no row
    i0, j0 = math.floor(min(0.0, total_u) + eps), math.floor(min(0.0, total_v) + eps)
    shape = (ni - i0 + math.ceil(max(0.0, total_u) - eps),
             nj - j0 + math.ceil(max(0.0, total_v) - eps), nk)
    # output voxel (i, j, k) lies at input (i + i0 - k du, j + j0 - k dv, k) of the sheared
    # grid: a shift within slice k, so each slice is interpolated on its own (and memory stays
    # that of one slice beside the two volumes)
    low, high = float(np.min(hu)), float(np.max(hu))
    out = np.empty(shape, dtype=hu.dtype, order="F")
    for k in range(nk):
        offset = (i0 - k * du, j0 - k * dv)
        # half-sample symmetric edges bend the spline least at the field of view's border;
        # what lies outside the slice is then set to the fill value
        plane = ndi.affine_transform(np.asarray(hu[:, :, k], dtype=np.float64), np.eye(2),
                                     offset=offset, output_shape=shape[:2], order=ORDER,
                                     mode="reflect")
        np.clip(plane, low, high, out=plane)  # no over- or undershoot of the spline
        src_i, src_j = np.arange(shape[0]) + offset[0], np.arange(shape[1]) + offset[1]
        plane[(src_i < -1e-6) | (src_i > ni - 1 + 1e-6), :] = low
        plane[:, (src_j < -1e-6) | (src_j > nj - 1 + 1e-6)] = low
        out[:, :, k] = np.rint(plane) if np.issubdtype(hu.dtype, np.integer) else plane
    grid = m.copy()
    grid[:3, 2] = normal * along
    grid[:3, 3] = m[:3, 3] + i0 * row + j0 * col
    return out, grid
