"""Load one CT series from a folder of DICOM files, refusing anything doubtful.

Rules (each refusal is a :class:`~app.pipeline.volume.CTLoadError` naming the file):

* The folder is searched recursively; headers are read with ``stop_before_pixels``. Files that
  are not DICOM (no ``DICM`` magic and not a preamble-less DICOM data set) and DICOMDIR files
  are ignored. Files with the magic that fail to parse, lack their file meta or series UID, or
  whose pixel data is missing, truncated or shorter than Rows x Columns x BitsAllocated demand
  are corrupt: every such file is listed in one refusal.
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
  rescale is integral and the values fit, float32 otherwise.

The HU array is indexed ``[i, j, k]`` = (column, row, slice) and is a Fortran-ordered view of
the decoded ``(slice, row, column)`` stack (no copy).
"""

from __future__ import annotations

import logging
import os
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pydicom
from numpy.typing import NDArray
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.multival import MultiValue
from pydicom.uid import UID, ExplicitVRBigEndian, ExplicitVRLittleEndian, ImplicitVRLittleEndian

from app.pipeline.volume import CTLoadError, CTVolume, SeriesInfo

__all__ = ["load_dicom_series"]

log = logging.getLogger(__name__)

IOP_TOL = 1e-4  # direction cosines
SPACING_TOL_MM = 1e-4  # PixelSpacing
DUPLICATE_TOL_MM = 1e-3  # slice positions closer than this are the same slice
MAX_TILT_DEG = 0.5
GAP_FACTOR = 1.5
CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
_DICOMDIR = "1.2.840.10008.1.3.10"
_PIXEL_TAGS = {(0x7FE0, 0x0010), (0x7FE0, 0x0008), (0x7FE0, 0x0009)}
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
_LONG_VRS = {b"OB", b"OW", b"OF", b"OD", b"OL", b"OV", b"UN"}


@dataclass(frozen=True)
class _Header:
    path: Path
    ds: Dataset  # header only (stop_before_pixels)
    has_magic: bool


class _Corrupt(Exception):
    """A file with the DICOM magic that cannot be used; the message says why."""


def _has_magic(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(128)
        return f.read(4) == b"DICM"


def _transfer_syntax(ds: Dataset, fill: bool = False) -> UID | None:
    """The file meta TransferSyntaxUID; with ``fill``, set it from how a preamble-less
    data set (no file meta) was actually read."""
    meta = getattr(ds, "file_meta", None)
    ts = meta.get("TransferSyntaxUID") if meta else None
    if ts or not fill:
        return UID(str(ts)) if ts else None
    implicit, little = ds.original_encoding
    ds.file_meta = meta or FileMetaDataset()
    explicit_uid = ExplicitVRLittleEndian if little else ExplicitVRBigEndian
    ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian if implicit else explicit_uid
    return ds.file_meta.TransferSyntaxUID


def _pixel_problem(fp, size: int, ds: Dataset, ts: UID) -> str | None:
    """Check the pixel data element that ``fp`` is positioned at (after stop_before_pixels):
    present, not cut off, and as long as Rows x Columns x ... x BitsAllocated demand."""
    if "Rows" not in ds or ts.is_deflated:
        return None
    start, head = fp.tell(), fp.read(12)
    end = "<" if ts.is_little_endian else ">"
    if len(head) < 8 or struct.unpack(end + "HH", head[:4]) not in _PIXEL_TAGS:
        return "no pixel data (the file ends after the header)"
    if ts.is_implicit_VR or head[4:6] not in _LONG_VRS:
        fmt, at, value_start = ("I", 4, start + 8) if ts.is_implicit_VR else ("H", 6, start + 8)
    elif len(head) < 12:
        return "pixel data element truncated"
    else:
        fmt, at, value_start = "I", 8, start + 12
    (length,) = struct.unpack_from(end + fmt, head, at)
    if length == 0xFFFFFFFF:  # encapsulated (compressed): checked when decoding
        return None
    if size - value_start < length:
        return f"pixel data truncated ({size - value_start} of {length} bytes present)"
    try:
        n = int(ds.Rows) * int(ds.Columns) * int(ds.get("SamplesPerPixel", 1) or 1)
        n *= int(ds.get("NumberOfFrames", 1) or 1)
        bits = int(ds.BitsAllocated)
    except (AttributeError, TypeError, ValueError):
        return None
    expected = (n + 7) // 8 if bits == 1 else n * (bits // 8)
    if not ts.is_compressed and length < expected:
        return f"pixel data too short ({length} bytes, Rows x Columns need {expected})"
    return None


def _probe(path: Path) -> _Header | None:
    """Read one header; None for files to ignore, :class:`_Corrupt` for broken DICOM."""
    magic = _has_magic(path)
    if not magic:
        with open(path, "rb") as f:  # preamble-less DICOM starts with a group 0002/0008 tag
            if f.read(2) not in (b"\x02\x00", b"\x08\x00"):
                return None
    size = path.stat().st_size
    with open(path, "rb") as fp:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = pydicom.dcmread(fp, stop_before_pixels=True, force=not magic)
        except Exception as exc:  # pydicom raises many types on malformed input
            if magic:
                raise _Corrupt(f"cannot be parsed ({_exc_text(exc)})") from exc
            return None
        if not magic:
            if "SeriesInstanceUID" not in ds or "SOPClassUID" not in ds:
                return None
        ts = _transfer_syntax(ds, fill=not magic)
        meta_class = ds.file_meta.get("MediaStorageSOPClassUID") if ds.file_meta else None
        if meta_class == _DICOMDIR or path.name.upper() == "DICOMDIR":
            return None
        if ts is None:
            raise _Corrupt("file meta has no TransferSyntaxUID (truncated header?)")
        if "SeriesInstanceUID" not in ds:
            raise _Corrupt("no SeriesInstanceUID (truncated data set?)")
        problem = _pixel_problem(fp, size, ds, ts)
    if problem:
        raise _Corrupt(problem)
    return _Header(path, ds, magic)


def _scan(folder: Path) -> tuple[list[_Header], int]:
    """All usable headers under ``folder`` and the number of ignored files."""
    files = []
    for root, dirs, names in os.walk(folder):
        dirs.sort()
        files.extend(Path(root) / n for n in sorted(names))
    headers, corrupt, ignored = [], [], 0
    for path in files:
        if not path.is_file():
            ignored += 1
            continue
        try:
            h = _probe(path)
        except (_Corrupt, OSError) as exc:
            corrupt.append((path, str(exc)))
            continue
        ignored += h is None
        headers += [h] if h is not None else []
    _refuse_corrupt(folder, corrupt)
    return headers, ignored


def _refuse_corrupt(folder: Path, corrupt: list[tuple[Path, str]]) -> None:
    """Refuse listing every corrupt file, if any (the reason of the first is shown)."""
    if corrupt:
        first, why = corrupt[0]
        raise CTLoadError(
            folder,
            f"{len(corrupt)} corrupt or truncated DICOM files (e.g. {first.name}: {why})",
            files=tuple(str(p) for p, _ in corrupt),
        )


def _text(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, list | tuple | MultiValue):
        return "\\".join(str(v) for v in value)
    return str(value)


def _describe(uid: str, members: list[_Header]) -> str:
    ds = members[0].ds
    return (
        f"{uid} ({_text(ds.get('Modality'))}, '{_text(ds.get('SeriesDescription'))}', "
        f"{len(members)} slices)"
    )


def _choose_series(
    folder: Path, headers: list[_Header], series_uid: str | None
) -> tuple[str, list[_Header], list[str]]:
    """Pick the series to load; returns (uid, its image headers, notes)."""
    groups: dict[str, list[_Header]] = {}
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
        frames = int(h.ds.get("NumberOfFrames", 1) or 1)
        if cls != CT_IMAGE_STORAGE or frames != 1:
            name = UID(cls).name
            raise CTLoadError(
                h.path,
                f"unsupported SOP class {name} ({cls}, {frames} frames); only "
                "single-frame CT Image Storage is supported",
            )
    return uid, members, notes


def _vector(h: _Header, keyword: str, n: int) -> NDArray[np.float64]:
    try:
        v = np.array([float(x) for x in h.ds[keyword].value], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise CTLoadError(h.path, f"missing or malformed {keyword}") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise CTLoadError(h.path, f"malformed {keyword} {h.ds[keyword].value!r}")
    return v


def _shared(h: _Header) -> dict[str, tuple[NDArray[np.float64], float]]:
    """What every slice must share: {name in refusals: (value, tolerance)}."""
    if int(h.ds.get("SamplesPerPixel", 1) or 1) != 1:
        raise CTLoadError(h.path, "not a greyscale image (SamplesPerPixel != 1)")
    size = np.array([h.ds.get("Rows", 0), h.ds.get("Columns", 0)], dtype=np.float64)
    return {
        "orientation (ImageOrientationPatient)": (
            _vector(h, "ImageOrientationPatient", 6),
            IOP_TOL,
        ),
        "image size (Rows, Columns)": (size, 0.0),
        "PixelSpacing": (_vector(h, "PixelSpacing", 2), SPACING_TOL_MM),
    }


def _geometry(members: list[_Header]) -> tuple[list[_Header], NDArray[np.float64]]:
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


def _check_tilt(order: list[_Header], pos: NDArray[np.float64], normal: NDArray) -> None:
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


def _check_spacing(order: list[_Header], steps: NDArray[np.float64]) -> None:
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


def _read_hu(folder: Path, order: list[_Header]) -> NDArray:
    """Decode and rescale the sorted slices; returns (I, J, K) HU, int16 or float32."""
    rows, cols = int(order[0].ds.Rows), int(order[0].ds.Columns)
    stack_i16 = np.empty((len(order), rows, cols), dtype=np.int16)
    stack_f32: NDArray[np.float32] | None = None
    corrupt: list[tuple[Path, str]] = []
    for k, h in enumerate(order):
        try:
            ds = pydicom.dcmread(h.path, force=not h.has_magic)
            _transfer_syntax(ds, fill=True)
            px = ds.pixel_array
        except Exception as exc:  # decoders raise many types
            ts = _transfer_syntax(h.ds)
            if ts is not None and ts.is_transfer_syntax and ts.is_compressed:
                raise CTLoadError(
                    h.path,
                    f"cannot decode pixel data in transfer syntax {ts.name} ({ts}): "
                    f"{_exc_text(exc)}; install a decoder, e.g. `{_decoder_hint(ts)}`",
                ) from exc
            corrupt.append((h.path, _exc_text(exc)))
            continue
        if px.shape != (rows, cols):
            corrupt.append((h.path, f"pixel array shape {px.shape} != ({rows}, {cols})"))
            continue
        slope = float(ds.get("RescaleSlope", 1) or 1)
        intercept = float(ds.get("RescaleIntercept", 0) or 0)
        if stack_f32 is None and slope.is_integer() and intercept.is_integer():
            v = px.astype(np.int64) * int(slope) + int(intercept)
            if v.size == 0 or (v.min() >= -32768 and v.max() <= 32767):
                stack_i16[k] = v
                continue
        if stack_f32 is None:
            log.debug("%s: rescale not integral or out of int16; using float32", h.path)
            stack_f32 = stack_i16.astype(np.float32)
        stack_f32[k] = px.astype(np.float64) * slope + intercept
    _refuse_corrupt(folder, corrupt)
    stack = stack_i16 if stack_f32 is None else stack_f32
    return stack.transpose(2, 1, 0)


def _exc_text(exc: BaseException) -> str:
    """``Type: message`` on one line."""
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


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
    headers, ignored = _scan(root)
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
