"""Dispatch a CT path to the right loader: DICOM folder or zip, NIfTI, NRRD, MetaImage.

* a folder: :func:`app.pipeline._dicom.load_dicom_series`;
* ``.zip``: extracted with :func:`app.pipeline._safe_zip.extract_zip_safely` into a temporary
  folder (removed afterwards), then loaded as a DICOM folder (source_format ``"dicom-zip"``);
* ``.nii``/``.nii.gz``, ``.nrrd``/``.nhdr``, ``.mha``/``.mhd``: read with SimpleITK, which
  works in LPS for every format (NIfTI's RAS is converted by ITK). ``ct_T_ijk`` is
  ``direction @ diag(spacing)`` with the origin as translation;
* a single DICOM file is refused: one slice is not a volume, load its folder instead.

Image files keep integer pixel types as int16 when every value fits int16 and become float32
otherwise; floating-point files are float32. Having no modality tag, an image file with no
voxel below -500 HU is refused as not a CT in Hounsfield units (a label map, a mask, an MR).
The HU array is a Fortran-ordered ``[i, j, k]`` view of ITK's ``[k, j, i]`` buffer (no copy).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from numpy.typing import NDArray

from app.pipeline._dicom import load_dicom_series
from app.pipeline._safe_zip import extract_zip_safely
from app.pipeline.sitk_io import from_sitk
from app.pipeline.volume import CTLoadError, CTVolume, SeriesInfo

__all__ = ["load_ct_any"]

_IMAGE_FORMATS = {
    ".nii": "nifti",
    ".nii.gz": "nifti",
    ".nrrd": "nrrd",
    ".nhdr": "nrrd",
    ".mha": "mha",
    ".mhd": "mha",
}
_INT16 = np.iinfo(np.int16)
#: Image files carry no modality: a chest CT in HU always has air (about -1000 HU) somewhere.
AIR_CHECK_HU = -500.0


def _suffix(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".nii.gz"):
        return ".nii.gz"
    return path.suffix.lower()


def _looks_like_dicom(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(128)
            return f.read(4) == b"DICM"
    except OSError:
        return False


def load_ct_any(path: str | os.PathLike[str], *, series_uid: str | None = None) -> CTVolume:
    """Load a CT from a DICOM folder, a DICOM ``.zip``, or a NIfTI/NRRD/MetaImage file.

    Parameters
    ----------
    path : path-like
        Folder, ``.zip``, ``.nii``, ``.nii.gz``, ``.nrrd``, ``.nhdr``, ``.mha`` or ``.mhd``.
    series_uid : str, optional
        SeriesInstanceUID to pick in a DICOM folder or zip; ignored for image files.

    Returns
    -------
    CTVolume
        HU indexed ``[i, j, k]`` and ``ct_T_ijk`` to LPS mm.

    Raises
    ------
    CTLoadError
        Missing path, a single DICOM file, unknown extension, unreadable file, an image that
        is not 3-D scalar, and every DICOM/zip refusal.
    """
    p = Path(os.fspath(path))
    if not p.exists():
        raise CTLoadError(p, "no such file or folder")
    if p.is_dir():
        return load_dicom_series(p, series_uid=series_uid)
    suffix = _suffix(p)
    if suffix == ".zip":
        with tempfile.TemporaryDirectory(prefix="spreg-ct-zip-") as tmp:
            extract_zip_safely(p, tmp)
            return load_dicom_series(
                tmp, series_uid=series_uid, source_path=p, source_format="dicom-zip"
            )
    if suffix == ".dcm" or _looks_like_dicom(p):
        raise CTLoadError(
            p,
            "a single DICOM file is a single slice, not a CT volume; load its folder "
            f"instead ({p.parent})",
        )
    if suffix in _IMAGE_FORMATS:
        return _load_image(p, _IMAGE_FORMATS[suffix])
    raise CTLoadError(
        p,
        f"unsupported file type {suffix or '(no extension)'!r}; expected a DICOM folder, "
        ".zip, .nii, .nii.gz, .nrrd, .nhdr, .mha or .mhd",
    )


def _hu_dtype(arr: NDArray) -> NDArray:
    """int16 for integer arrays whose values fit, float32 otherwise (a copy only if needed)."""
    if np.issubdtype(arr.dtype, np.integer):
        if arr.dtype == np.int16:
            return arr
        if arr.size == 0 or (arr.min() >= _INT16.min and arr.max() <= _INT16.max):
            return arr.astype(np.int16)
    if arr.dtype == np.float32:
        return arr
    return arr.astype(np.float32)


def _load_image(path: Path, fmt: str) -> CTVolume:
    """Read a 3-D scalar image with SimpleITK; see the module docstring."""
    try:
        image = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
        raise CTLoadError(path, f"cannot read {fmt} image ({first})") from exc
    dim = image.GetDimension()
    if dim != 3:
        raise CTLoadError(path, f"image is {dim}-D ({image.GetSize()}); a CT must be 3-D")
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise CTLoadError(
            path,
            f"image has {image.GetNumberOfComponentsPerPixel()} components per voxel; "
            "a CT must be scalar",
        )
    size = image.GetSize()
    if min(size) < 2:
        raise CTLoadError(path, f"image size {size} is a single slice, not a CT volume")
    raw, t = from_sitk(image)
    hu = _hu_dtype(raw)
    lowest = float(hu.min())
    if lowest > AIR_CHECK_HU:
        raise CTLoadError(
            path,
            f"no voxel below {AIR_CHECK_HU:.0f} HU (lowest {lowest:g}): a chest CT in Hounsfield "
            "units always contains air; this looks like a label map, a mask or another modality",
        )
    info = SeriesInfo(
        source_path=str(path),
        source_format=fmt,
        modality="CT",
        n_files=1,
        notes=(f"loaded from a {fmt} file: no DICOM metadata; modality assumed CT",),
    )
    return CTVolume(hu=hu, ct_T_ijk=t, info=info)
