"""Dispatch a CT path to the right loader: DICOM folder or zip, NIfTI, NRRD, MetaImage.

* a folder: :func:`app.pipeline._dicom.load_dicom_series`;
* ``.zip``: extracted with :func:`app.pipeline._safe_zip.extract_zip_safely` into a temporary
  folder (removed afterwards), then loaded as a DICOM folder (source_format ``"dicom-zip"``);
  a refusal names the files inside the zip as ``name.zip!inner/path``, never the temporary
  folder;
* ``.nii``/``.nii.gz``, ``.nrrd``/``.nhdr``, ``.mha``/``.mhd``: read with SimpleITK, which
  works in LPS for every format (NIfTI's RAS is converted by ITK). ``ct_T_ijk`` is
  ``direction @ diag(spacing)`` with the origin as translation;
* a single DICOM file is refused: one slice is not a volume, load its folder instead.

Image files must say how they lie in the patient: a NRRD needs an anatomical ``space``
(left-posterior-superior, or one ITK converts to it), a NIfTI a qform or sform code other
than 0; otherwise (no ``space``, ``scanner-xyz``, ``3D-right-handed``, ANALYZE-style NIfTI)
left and right are unknown and the file is refused. Non-finite voxels (NaN, Inf) are refused.
Image files keep integer pixel types as int16 when every value fits int16 and become float32
otherwise; floating-point files are float32. Having no modality tag, an image file with no
voxel below -500 HU is refused as not a CT in Hounsfield units (a label map, a mask, an MR).
The HU array is a Fortran-ordered ``[i, j, k]`` view of ITK's ``[k, j, i]`` buffer (no copy).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from numpy.typing import NDArray

from app.pipeline._dicom import load_dicom_series
from app.pipeline._safe_zip import extract_zip_safely
from app.pipeline.sitk_io import from_sitk
from app.pipeline.volume import CTLoadError, CTVolume, SeriesInfo, check_air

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
#: NRRD spaces ITK maps to LPS (it reports the converted image as left-posterior-superior).
_ANATOMICAL_NRRD_SPACES = frozenset(
    {"left-posterior-superior", "right-anterior-superior", "left-anterior-superior"}
)
_ORIENTATION_HINT = (
    "left and right cannot be told apart; re-export the CT with its orientation (e.g. from "
    "3D Slicer or the scanner's DICOM) or load the DICOM series instead"
)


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
            try:
                ct = load_dicom_series(
                    tmp, series_uid=series_uid, source_path=p, source_format="dicom-zip"
                )
            except CTLoadError as exc:
                raise _in_zip_error(exc, tmp, p) from exc
            notes = tuple(_in_zip(n, tmp, p) for n in ct.info.notes)
            return replace(ct, info=replace(ct.info, notes=notes))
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


def _in_zip(text: str, tmp: str | os.PathLike[str], zip_path: Path) -> str:
    """``text`` with paths under the temporary folder ``tmp`` written ``name.zip!inner/path``
    (and ``tmp`` itself as the zip)."""
    folder = os.fspath(tmp).rstrip(os.sep)
    text = text.replace(folder + os.sep, f"{zip_path}!")
    return text.replace(folder, str(zip_path))


def _in_zip_error(exc: CTLoadError, tmp: str, zip_path: Path) -> CTLoadError:
    """The same refusal naming the zip's members instead of the deleted temporary folder."""
    return CTLoadError(
        _in_zip(exc.path, tmp, zip_path),
        _in_zip(exc.problem, tmp, zip_path),
        files=tuple(_in_zip(f, tmp, zip_path) for f in exc.files),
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


def _orientation_problem(reader: sitk.ImageFileReader, fmt: str) -> str | None:
    """Why the file's patient orientation is unknown, or None when it is known.

    Parameters
    ----------
    reader : sitk.ImageFileReader
        After ``ReadImageInformation``: its metadata carries ``NRRD_space`` (NRRD) and
        ``qform_code``/``sform_code`` with their ``*_name`` (NIfTI).
    fmt : str
        ``"nrrd"``, ``"nifti"`` or ``"mha"`` (MetaImage is LPS by convention: not checked).
    """
    keys = set(reader.GetMetaDataKeys())

    def meta(key: str) -> str:
        return reader.GetMetaData(key).strip() if key in keys else ""

    if fmt == "nrrd":
        space = meta("NRRD_space")
        if not space:
            return "the NRRD header has no 'space' field (orientation unknown)"
        if space not in _ANATOMICAL_NRRD_SPACES:
            return f"the NRRD 'space' is {space!r}, not an anatomical (patient) space"
    if fmt == "nifti":
        codes = []
        for form in ("qform", "sform"):
            name = meta(f"{form}_code_name")
            code = meta(f"{form}_code")
            codes.append(code not in ("", "0") or name not in ("", "NIFTI_XFORM_UNKNOWN"))
        if not any(codes):
            return "the NIfTI qform_code and sform_code are both 0 (unknown, ANALYZE style)"
    return None


def _check_finite(path: Path, raw: NDArray) -> None:
    """Refuse NaN/Inf voxels, giving their count and the first one's ``[i, j, k]``."""
    if not np.issubdtype(raw.dtype, np.floating):
        return
    bad = ~np.isfinite(raw)
    n = int(np.count_nonzero(bad))
    if n:
        first = int(np.flatnonzero(bad.ravel(order="F"))[0])  # file order: i fastest
        ijk = tuple(int(v) for v in np.unravel_index(first, raw.shape, order="F"))
        raise CTLoadError(
            path,
            f"{n} non-finite voxel(s) (NaN or Inf) of {raw.size}, the first at [i, j, k] = "
            f"{list(ijk)}: a CT in HU must be finite everywhere (a failed reconstruction or a "
            "masked export?)",
        )


def _load_image(path: Path, fmt: str) -> CTVolume:
    """Read a 3-D scalar image with SimpleITK; see the module docstring."""
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
        dim = reader.GetDimension()
        size = reader.GetSize()
        components = reader.GetNumberOfComponents()
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
        raise CTLoadError(path, f"cannot read {fmt} image ({first})") from exc
    if dim != 3:
        raise CTLoadError(path, f"image is {dim}-D ({size}); a CT must be 3-D")
    if components != 1:
        raise CTLoadError(path, f"image has {components} components per voxel; a CT must be scalar")
    if min(size) < 2:
        raise CTLoadError(path, f"image size {size} is a single slice, not a CT volume")
    problem = _orientation_problem(reader, fmt)
    if problem:
        raise CTLoadError(path, f"{problem}: {_ORIENTATION_HINT}")
    try:
        image = reader.Execute()
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
        raise CTLoadError(path, f"cannot read {fmt} image ({first})") from exc
    raw, t = from_sitk(image)
    _check_finite(path, raw)
    hu = _hu_dtype(raw)
    check_air(path, hu, "this looks like a label map, a mask or another modality")
    info = SeriesInfo(
        source_path=str(path),
        source_format=fmt,
        modality="CT",
        n_files=1,
        notes=(f"loaded from a {fmt} file: no DICOM metadata; modality assumed CT",),
    )
    return CTVolume(hu=hu, ct_T_ijk=t, info=info)
