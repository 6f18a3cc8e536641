"""SimpleITK images <-> (array indexed [i, j, k], ``ct_T_ijk``), LPS mm.

ITK stores arrays as [k, j, i] and geometry as origin, spacing and direction cosines (LPS for
every file format it reads); these two functions are the only place that converts.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from numpy.typing import NDArray

__all__ = ["from_sitk", "to_sitk"]


def from_sitk(image: sitk.Image) -> tuple[NDArray, NDArray[np.float64]]:
    """(array [i, j, k] (a transposed view of ITK's buffer), ``ct_T_ijk``) of a 3-D image."""
    array = sitk.GetArrayFromImage(image)
    m = np.eye(4)
    m[:3, :3] = np.array(image.GetDirection(), dtype=np.float64).reshape(3, 3) @ np.diag(
        np.array(image.GetSpacing(), dtype=np.float64))
    m[:3, 3] = image.GetOrigin()
    return array.transpose(2, 1, 0), m


def to_sitk(array: NDArray, ct_T_ijk: NDArray) -> sitk.Image:
    """A SimpleITK image of ``array`` [i, j, k] with the geometry of ``ct_T_ijk``."""
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    spacing = np.linalg.norm(m[:3, :3], axis=0)
    image = sitk.GetImageFromArray(np.ascontiguousarray(np.asarray(array).transpose(2, 1, 0)))
    image.SetSpacing([float(s) for s in spacing])
    image.SetDirection([float(v) for v in (m[:3, :3] / spacing).ravel()])
    image.SetOrigin([float(v) for v in m[:3, 3]])
    return image
