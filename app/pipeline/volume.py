"""CT volumes and their loaders (DICOM series or zip, NIfTI, NRRD/MHA).

A :class:`CTVolume` holds Hounsfield units in an array indexed ``[i, j, k]`` = (column, row,
slice) and ``ct_T_ijk``, the 4x4 transform from voxel indices to DICOM patient coordinates
(LPS, mm). The loaders never trust instance numbers or file names for geometry: DICOM slices are
sorted by the projection of ImagePositionPatient on the slice normal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "AIR_CHECK_HU",
    "CTLoadError",
    "CTVolume",
    "SeriesInfo",
    "check_air",
    "load_ct",
    "voxel_spacing_mm",
]

#: A chest CT in HU always has air (about -1000 HU) somewhere: a volume whose lowest voxel is
#: above this is refused as not in Hounsfield units (a label map, a mask, wrong rescale).
AIR_CHECK_HU = -500.0


class CTLoadError(ValueError):
    """A CT that cannot be loaded; the message names the file and the problem.

    Attributes
    ----------
    path : str
        The file or folder at fault.
    files : tuple of str
        Further files involved (e.g. every corrupt file), possibly empty.
    """

    def __init__(self, path: object, problem: str, files: tuple[str, ...] = ()) -> None:
        self.path = str(path)
        self.problem = problem
        self.files = tuple(str(f) for f in files)
        listed = ""
        if self.files:
            shown = ", ".join(self.files[:10])
            more = f" and {len(self.files) - 10} more" if len(self.files) > 10 else ""
            listed = f" [{shown}{more}]"
        super().__init__(f"{self.path}: {problem}{listed}")


@dataclass(frozen=True)
class SeriesInfo:
    """What is known of the series a volume came from (empty strings where unknown)."""

    source_path: str
    source_format: str  # "dicom", "dicom-zip", "nifti", "nrrd", "mha"
    modality: str = "CT"
    series_instance_uid: str = ""
    study_instance_uid: str = ""
    frame_of_reference_uid: str = ""
    series_description: str = ""
    patient_name: str = ""
    patient_id: str = ""
    study_date: str = ""
    manufacturer: str = ""
    convolution_kernel: str = ""
    slice_thickness_mm: float = float("nan")
    n_files: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)


@dataclass(frozen=True, eq=False)
class CTVolume:
    """A CT image in LPS patient space.

    Attributes
    ----------
    hu : (I, J, K) ndarray of int16 or float32
        Hounsfield units, indexed ``[i, j, k]`` = (column, row, slice). int16 when every slice's
        rescale is integral, float32 otherwise.
    ct_T_ijk : (4, 4) ndarray of float64
        Maps voxel indices (i, j, k, 1) to LPS millimetres; column c of the 3x3 block is the
        step in mm of index axis c.
    info : SeriesInfo
        Series metadata and notes on how the series was chosen.
    """

    hu: NDArray
    ct_T_ijk: NDArray[np.float64]
    info: SeriesInfo

    def __post_init__(self) -> None:
        if self.hu.ndim != 3:
            raise ValueError(f"hu must be 3-D, got shape {self.hu.shape}")
        m = np.asarray(self.ct_T_ijk, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ValueError(f"ct_T_ijk must be a finite (4, 4) matrix, got shape {m.shape}")
        if abs(np.linalg.det(m[:3, :3])) < 1e-9:
            raise ValueError("ct_T_ijk is singular")
        object.__setattr__(self, "ct_T_ijk", m)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape (I, J, K)."""
        return tuple(self.hu.shape)  # type: ignore[return-value]

    @property
    def spacing_mm(self) -> NDArray[np.float64]:
        """(3,) voxel size in mm along i, j, k, rounded to 1e-9 mm: rounding noise in
        ``ct_T_ijk`` (1e-16 from a loader's arithmetic) must not change what planning does
        with it (a voxel count rounded at a half, say)."""
        return voxel_spacing_mm(self.ct_T_ijk)

    @property
    def direction(self) -> NDArray[np.float64]:
        """(3, 3) unit direction cosines of the i, j, k axes in LPS (as columns)."""
        return self.ct_T_ijk[:3, :3] / self.spacing_mm

    def ijk_to_ct(self, ijk: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) continuous voxel indices to (N, 3) LPS points in mm."""
        p = np.asarray(ijk, dtype=np.float64).reshape(-1, 3)
        return p @ self.ct_T_ijk[:3, :3].T + self.ct_T_ijk[:3, 3]

    def ct_to_ijk(self, points_ct: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) LPS points in mm to (N, 3) continuous voxel indices."""
        p = np.asarray(points_ct, dtype=np.float64).reshape(-1, 3)
        return np.linalg.solve(self.ct_T_ijk[:3, :3], (p - self.ct_T_ijk[:3, 3]).T).T

    def bounds_ct(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(min, max) LPS corners of the box spanned by the voxel centres."""
        i, j, k = (s - 1 for s in self.shape)
        corners = np.array(
            [[a, b, c] for a in (0, i) for b in (0, j) for c in (0, k)], dtype=np.float64
        )
        pts = self.ijk_to_ct(corners)
        return pts.min(axis=0), pts.max(axis=0)


def voxel_spacing_mm(ct_T_ijk: ArrayLike) -> NDArray[np.float64]:
    """(3,) lengths of the columns of ``ct_T_ijk``'s 3x3 part (voxel size, mm), rounded to
    1e-9 mm so that arithmetic noise in the matrix gives exactly the same spacing."""
    return np.round(np.linalg.norm(np.asarray(ct_T_ijk, dtype=np.float64)[:3, :3], axis=0), 9)


def check_air(path: object, hu: NDArray, hint: str) -> None:
    """Refuse ``hu`` (from ``path``) when no voxel is below :data:`AIR_CHECK_HU`: it is not a
    chest CT in Hounsfield units; ``hint`` says what it may be instead."""
    lowest = float(hu.min())
    if lowest > AIR_CHECK_HU:
        raise CTLoadError(
            path,
            f"no voxel below {AIR_CHECK_HU:.0f} HU (lowest {lowest:g}): a chest CT in "
            f"Hounsfield units always contains air; {hint}",
        )


def load_ct(path: object, *, series_uid: str | None = None) -> CTVolume:
    """Load a CT from a DICOM folder, a DICOM ``.zip``, NIfTI, NRRD or MHA file.

    Parameters
    ----------
    path : path-like
        A folder of DICOM files (searched recursively), a ``.zip`` of one, or a ``.nii``,
        ``.nii.gz``, ``.nrrd``, ``.nhdr``, ``.mha`` or ``.mhd`` file. A single DICOM file is
        refused (one slice); pass its folder.
    series_uid : str, optional
        SeriesInstanceUID to load from a DICOM folder or zip; by default the CT series with the
        most slices is taken and :attr:`SeriesInfo.notes` says so.

    Returns
    -------
    CTVolume
        ``hu`` (I, J, K) int16 or float32 HU indexed (column, row, slice); ``ct_T_ijk`` (4, 4)
        voxel indices to LPS mm.

    Raises
    ------
    CTLoadError
        Whenever the input cannot be trusted; the message names the file and the problem. See
        :mod:`app.pipeline._dicom` for the DICOM rules and refusals (a gantry tilt beyond 30
        degrees, missing or unevenly spaced slices, inconsistent orientation, corrupt files,
        ...; a smaller tilt is resampled),
        :mod:`app.pipeline._safe_zip` for zips and :mod:`app.pipeline._ct_loaders` for image
        files.
    """
    from app.pipeline._ct_loaders import load_ct_any

    return load_ct_any(path, series_uid=series_uid)
