"""Load one CT series from a folder of DICOM files, refusing anything doubtful.

Rules (each refusal is a :class:`~app.pipeline.volume.CTLoadError` naming the file):

* The folder is scanned by :func:`app.pipeline._dicom_scan.scan_headers` (recursive; non-DICOM
  and DICOMDIR files are ignored, corrupt or truncated files are all listed in one refusal).
* Files are grouped by SeriesInstanceUID. By default the CT series (Modality ``CT``) with the
  most slices is taken and a note in :attr:`SeriesInfo.notes` says which one among how many.
  ``series_uid`` picks one explicitly. Only CT Image Storage (single-frame) is supported.
* All slices must share ImageOrientationPatient (1e-4), Rows/Columns and PixelSpacing.
  Slices are sorted by ``dot(ImagePositionPatient, normal)`` with ``normal = row x col``;
  InstanceNumber and file names are never used. Duplicate positions are refused.
* Gantry tilt: when the step between slice positions is more than 0.5 degrees off the normal,
  or GantryDetectorTilt is not 0, the series is refused ("gantry tilt of X degrees; resampling
  tilted series is not supported"), since the voxel grid would be sheared.
* A step over 1.5x the median is refused as missing slices; otherwise steps deviating from the
  median by more than max(0.01 mm, 1 %) are refused as non-uniform spacing.
* Pixel data is decoded by pydicom (which handles signed/unsigned PixelRepresentation); an
  undecodable compressed transfer syntax is refused with its name, UID and what to install.
  Per-slice RescaleSlope/RescaleIntercept (default 1/0) give HU, stored as int16 when every
  rescale is integral and the values fit, float32 otherwise. A numeric attribute that is not
  one finite number (RescaleSlope/Intercept, NumberOfFrames, Rows...) is refused as malformed.

The HU array is indexed ``[i, j, k]`` = (column, row, slice) and is a Fortran-ordered view of
the decoded ``(slice, row, column)`` stack (no copy).
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np
import pydicom
from numpy.typing import NDArray
from pydicom.multival import MultiValue
from pydicom.uid import UID

from app.pipeline._dicom_scan import (
    CT_IMAGE_STORAGE,
    DicomHeader,
    exc_text,
    refuse_corrupt,
    scan_headers,
    transfer_syntax,
)
from app.pipeline.volume import CTLoadError, CTVolume, SeriesInfo

__all__ = ["load_dicom_series"]

log = logging.getLogger(__name__)

IOP_TOL = 1e-4  # direction cosines
SPACING_TOL_MM = 1e-4  # PixelSpacing
DUPLICATE_TOL_MM = 1e-3  # slice positions closer than this are the same slice
MAX_TILT_DEG = 0.5
GAP_FACTOR = 1.5
_INFO_TEXT = {  # SeriesInfo field -> DICOM keyword (multi-values joined with a backslash)
    "modality": "Modality",
    "study_instance_uid": "StudyInstanceUID",
    "frame_of_reference_uid": "FrameOfReferenceUID",
    "series_description": "SeriesDescription",
    "patient_name": "PatientName",
    "patient_id": "PatientID",
    "study_date": "StudyDate",
    "manufacturer": "Manufacturer",
    "convolution_kernel": "ConvolutionKernel",
}


def _text(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, list | tuple | MultiValue):
        return "\\".join(str(v) for v in value)
    return str(value)


def _number(path: Path, value: object, keyword: str, default: float, kind: type = float) -> float:
    """``kind(value or default)``; a CTLoadError naming the file when the attribute is not one
    finite number (multi-valued, text, NaN...), not the bare TypeError/ValueError."""
    try:
        number = kind(value or default)
        if math.isfinite(number):
            return number
    except (TypeError, ValueError, OverflowError):
        pass
    raise CTLoadError(path, f"malformed {keyword} {value!r}")


def _describe(uid: str, members: list[DicomHeader]) -> str:
    ds = members[0].ds
    return (
        f"{uid} ({_text(ds.get('Modality'))}, '{_text(ds.get('SeriesDescription'))}', "
        f"{len(members)} slices)"
    )


def _choose_series(
    folder: Path, headers: list[DicomHeader], series_uid: str | None
) -> tuple[str, list[DicomHeader], list[str]]:
    """Pick the series to load; returns (uid, its image headers, notes)."""
    groups: dict[str, list[DicomHeader]] = {}
    for h in headers:
        if "Rows" in h.ds:  # image instances only
            groups.setdefault(str(h.ds.SeriesInstanceUID), []).append(h)
    if not groups:
        raise CTLoadError(folder, "no DICOM image files found")
    notes: list[str] = []
    if series_uid is not None:
        if series_uid not in groups:
            avail = "; ".join(_describe(u, m) for u, m in sorted(groups.items()))
            raise CTLoadError(folder, f"series {series_uid} not found; available: {avail}")
        uid = series_uid
    else:
        ct = {u: m for u, m in groups.items() if _text(m[0].ds.get("Modality")) == "CT"}
        if not ct:
            mods = sorted({_text(m[0].ds.get("Modality")) or "(none)" for m in groups.values()})
            example = next(iter(groups.values()))[0].path
            raise CTLoadError(
                folder,
                f"no CT series: non-CT modality {', '.join(mods)} (e.g. {example})",
                files=(str(example),),
            )

        def rank(u: str) -> tuple[bool, int, str]:
            cls = str(ct[u][0].ds.get("SOPClassUID", CT_IMAGE_STORAGE))
            return (cls == CT_IMAGE_STORAGE, len(ct[u]), u)

        uid = max(ct, key=rank)
        if len(groups) > 1:
            others = "; ".join(_describe(u, m) for u, m in sorted(groups.items()) if u != uid)
            notes.append(
                f"chose CT series {_describe(uid, groups[uid])} among {len(groups)} series "
                f"(the CT series with the most slices); others: {others}"
            )
    members = groups[uid]
    ds = members[0].ds
    modality = _text(ds.get("Modality"))
    if modality != "CT":
        raise CTLoadError(
            folder,
            f"series {uid} has non-CT modality {modality or '(none)'}",
            files=(str(members[0].path),),
        )
    for h in members:
        cls = str(h.ds.get("SOPClassUID", CT_IMAGE_STORAGE))
        frames = _number(h.path, h.ds.get("NumberOfFrames"), "NumberOfFrames", 1, int)
        if cls != CT_IMAGE_STORAGE or frames != 1:
            name = UID(cls).name
            raise CTLoadError(
                h.path,
                f"unsupported SOP class {name} ({cls}, {frames} frames); only "
                "single-frame CT Image Storage is supported",
            )
    return uid, members, notes


def _vector(h: DicomHeader, keyword: str, n: int) -> NDArray[np.float64]:
    try:
        v = np.array([float(x) for x in h.ds[keyword].value], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise CTLoadError(h.path, f"missing or malformed {keyword}") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise CTLoadError(h.path, f"malformed {keyword} {h.ds[keyword].value!r}")
    return v


def _shared(h: DicomHeader) -> dict[str, tuple[NDArray[np.float64], float]]:
    """What every slice must share: {name in refusals: (value, tolerance)}."""
    if _number(h.path, h.ds.get("SamplesPerPixel"), "SamplesPerPixel", 1, int) != 1:
        raise CTLoadError(h.path, "not a greyscale image (SamplesPerPixel != 1)")
    dims = [_number(h.path, h.ds.get(kw), kw, 0, int) for kw in ("Rows", "Columns")]
    size = np.array(dims, dtype=np.float64)
    return {
        "orientation (ImageOrientationPatient)": (
            _vector(h, "ImageOrientationPatient", 6),
            IOP_TOL,
        ),
        "image size (Rows, Columns)": (size, 0.0),
        "PixelSpacing": (_vector(h, "PixelSpacing", 2), SPACING_TOL_MM),
    }


def _geometry(members: list[DicomHeader]) -> tuple[list[DicomHeader], NDArray[np.float64]]:
    """Validate the slices' geometry; return them sorted along the normal, and ct_T_ijk."""
    ref = members[0]
    shared = _shared(ref)
    iop0, ps0 = shared["orientation (ImageOrientationPatient)"][0], shared["PixelSpacing"][0]
    row, col = iop0[:3], iop0[3:]
    norms = np.abs([np.linalg.norm(row) - 1, np.linalg.norm(col) - 1, row @ col])
    if np.max(norms) > 1e-3:
        raise CTLoadError(ref.path, f"ImageOrientationPatient {iop0.tolist()} is not orthonormal")
    if np.any(ps0 <= 0):
        raise CTLoadError(ref.path, f"PixelSpacing {ps0.tolist()} is not positive")
    for h in members[1:]:
        for what, (v, tol) in _shared(h).items():
            if np.max(np.abs(v - shared[what][0])) > tol:
                raise CTLoadError(
                    h.path,
                    f"inconsistent {what}: {v.tolist()}, but {shared[what][0].tolist()} in "
                    f"{ref.path.name}",
                )
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    ipp = {h.path: _vector(h, "ImagePositionPatient", 3) for h in members}
    order = sorted(members, key=lambda h: (float(ipp[h.path] @ normal), str(h.path)))
    pos = np.array([ipp[h.path] for h in order])
    along = pos @ normal
    steps = np.diff(along)
    for k in np.flatnonzero(steps < DUPLICATE_TOL_MM):
        a, b = order[k].path, order[k + 1].path
        raise CTLoadError(
            a.parent,
            f"duplicate slice position {along[k]:.3f} mm along the normal in {a.name} and {b.name}",
            files=(str(a), str(b)),
        )
    _check_tilt(order, pos, normal)
    _check_spacing(order, steps)
    t = np.eye(4)
    t[:3, 0] = row * ps0[1]
    t[:3, 1] = col * ps0[0]
    t[:3, 2] = (pos[-1] - pos[0]) / (len(pos) - 1)
    t[:3, 3] = pos[0]
    return order, t


def _check_tilt(order: list[DicomHeader], pos: NDArray[np.float64], normal: NDArray) -> None:
    d = np.diff(pos, axis=0)
    cosines = np.clip(np.abs(d @ normal) / np.linalg.norm(d, axis=1), 0.0, 1.0)
    angles = np.degrees(np.arccos(cosines))
    worst = int(np.argmax(angles))
    msg = "; resampling tilted series is not supported"
    if angles[worst] > MAX_TILT_DEG:
        raise CTLoadError(
            order[worst + 1].path,
            f"gantry tilt of {angles[worst]:.2f} degrees (slice positions step off the "
            f"slice normal){msg}",
        )
    for h in order:
        try:
            tilt = float(h.ds.get("GantryDetectorTilt", 0) or 0)
        except (TypeError, ValueError):
            tilt = 0.0
        if tilt != 0.0:
            raise CTLoadError(h.path, f"gantry tilt of {tilt:g} degrees (GantryDetectorTilt){msg}")


def _check_spacing(order: list[DicomHeader], steps: NDArray[np.float64]) -> None:
    median = float(np.median(steps))
    gaps = np.flatnonzero(steps > GAP_FACTOR * median)
    if gaps.size:
        k = int(gaps[0])
        a, b = order[k].path, order[k + 1].path
        raise CTLoadError(
            a.parent,
            f"missing slices: a gap of {steps[k]:.3f} mm between {a.name} and "
            f"{b.name} (median spacing {median:.3f} mm, {gaps.size} gap(s) in all)",
            files=(str(a), str(b)),
        )
    dev = float(np.max(np.abs(steps - median)))
    if dev > max(0.01, 0.01 * median):
        raise CTLoadError(
            order[0].path.parent,
            f"non-uniform slice spacing: steps range from "
            f"{steps.min():.4f} to {steps.max():.4f} mm (median {median:.4f} mm)",
        )


def _decoder_hint(ts: UID) -> str:
    if ts in pydicom.uid.JPEG2000TransferSyntaxes or "HTJ2K" in ts.keyword:
        return "pip install pylibjpeg pylibjpeg-openjpeg"
    if ts in pydicom.uid.JPEGTransferSyntaxes or ts in pydicom.uid.JPEGLSTransferSyntaxes:
        return "pip install pylibjpeg pylibjpeg-libjpeg"
    if ts in pydicom.uid.RLETransferSyntaxes:
        return "pip install pylibjpeg pylibjpeg-rle"
    return "pip install python-gdcm"


def _read_hu(folder: Path, order: list[DicomHeader]) -> NDArray:
    """Decode and rescale the sorted slices; returns (I, J, K) HU, int16 or float32."""
    rows, cols = int(order[0].ds.Rows), int(order[0].ds.Columns)
    stack_i16 = np.empty((len(order), rows, cols), dtype=np.int16)
    stack_f32: NDArray[np.float32] | None = None
    corrupt: list[tuple[Path, str]] = []
    for k, h in enumerate(order):
        try:
            ds = pydicom.dcmread(h.path, force=not h.has_magic)
            transfer_syntax(ds, fill=True)
            px = ds.pixel_array
        except Exception as exc:  # decoders raise many types
            ts = transfer_syntax(h.ds)
            if ts is not None and ts.is_transfer_syntax and ts.is_compressed:
                raise CTLoadError(
                    h.path,
                    f"cannot decode pixel data in transfer syntax {ts.name} ({ts}): "
                    f"{exc_text(exc)}; install a decoder, e.g. `{_decoder_hint(ts)}`",
                ) from exc
            corrupt.append((h.path, exc_text(exc)))
            continue
        if px.shape != (rows, cols):
            corrupt.append((h.path, f"pixel array shape {px.shape} != ({rows}, {cols})"))
            continue
        slope = _number(h.path, ds.get("RescaleSlope"), "RescaleSlope", 1)
        intercept = _number(h.path, ds.get("RescaleIntercept"), "RescaleIntercept", 0)
        integral = slope.is_integer() and intercept.is_integer()
        if stack_f32 is None and integral and max(abs(slope), abs(intercept)) < 2**31:
            v = px.astype(np.int64) * int(slope) + int(intercept)
            if v.size == 0 or (v.min() >= -32768 and v.max() <= 32767):
                stack_i16[k] = v
                continue
        if stack_f32 is None:
            log.debug("%s: rescale not integral or out of int16; using float32", h.path)
            stack_f32 = stack_i16.astype(np.float32)
        stack_f32[k] = px.astype(np.float64) * slope + intercept
    refuse_corrupt(folder, corrupt)
    stack = stack_i16 if stack_f32 is None else stack_f32
    return stack.transpose(2, 1, 0)


def _float_or_nan(value: object) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def load_dicom_series(
    folder: str | os.PathLike[str],
    *,
    series_uid: str | None = None,
    source_path: str | os.PathLike[str] | None = None,
    source_format: str = "dicom",
) -> CTVolume:
    """Load one CT series from ``folder`` (searched recursively); see the module rules.

    Parameters
    ----------
    folder : path-like
        Folder holding the DICOM files (any depth).
    series_uid : str, optional
        SeriesInstanceUID to load; by default the CT series with the most slices.
    source_path : path-like, optional
        Recorded as :attr:`SeriesInfo.source_path` (e.g. the zip the folder came from);
        defaults to ``folder``.
    source_format : str, optional
        Recorded as :attr:`SeriesInfo.source_format` (``"dicom"`` or ``"dicom-zip"``).

    Returns
    -------
    CTVolume
        ``hu`` (I, J, K) = (columns, rows, slices) in HU; ``ct_T_ijk`` (4, 4) maps indices to
        LPS mm with k increasing along ``row x col`` of ImageOrientationPatient.

    Raises
    ------
    CTLoadError
        For every refusal listed in the module docstring.
    """
    root = Path(folder)
    if not root.is_dir():
        raise CTLoadError(root, "no such folder")
    headers, ignored = scan_headers(root)
    if not headers:
        raise CTLoadError(root, "no DICOM files found (empty folder or only non-DICOM files)")
    uid, members, notes = _choose_series(root, headers, series_uid)
    if len(members) < 2:
        raise CTLoadError(
            root,
            f"series {uid} has only a single slice; a CT volume needs at least two",
            files=(str(members[0].path),),
        )
    order, ct_T_ijk = _geometry(members)
    hu = _read_hu(root, order)
    if ignored:
        notes.append(f"ignored {ignored} non-DICOM or DICOMDIR file(s)")
    ds = order[0].ds
    info = SeriesInfo(
        source_path=str(source_path if source_path is not None else root),
        source_format=source_format,
        series_instance_uid=uid,
        slice_thickness_mm=_float_or_nan(ds.get("SliceThickness")),
        n_files=len(order),
        notes=tuple(notes),
        **{field: _text(ds.get(keyword)) for field, keyword in _INFO_TEXT.items()},
    )
    return CTVolume(hu=hu, ct_T_ijk=ct_T_ijk, info=info)
