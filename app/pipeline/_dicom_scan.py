"""Find the DICOM files under a folder and read their headers, refusing corrupt ones.

Rules (used by :func:`app.pipeline._dicom.load_dicom_series`; a refusal is a
:class:`~app.pipeline.volume.CTLoadError` listing every corrupt file):

* The folder is searched recursively in sorted order; headers are read with
  ``stop_before_pixels``. Files that are not DICOM (no ``DICM`` magic and not starting like a
  preamble-less DICOM data set, see :func:`starts_like_dicom`) and DICOMDIR files are ignored
  and counted.
* Files with the magic, or starting like a preamble-less data set, that fail to parse, lack
  their file meta, transfer syntax, SOP class or series UID, name something that is not a
  transfer syntax, are CT images without Rows (a data set cut off before its image
  attributes), or whose native (uncompressed) pixel data is missing, truncated or not exactly
  as long as Rows x Columns x BitsAllocated demand (one byte of odd-length padding allowed;
  excess data means wrong Rows/Columns and a sheared image) are corrupt: every such file is
  listed in one refusal.
"""

from __future__ import annotations

import os
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import UID, ExplicitVRBigEndian, ExplicitVRLittleEndian, ImplicitVRLittleEndian
from pydicom.valuerep import VR

from app.pipeline.volume import CTLoadError

__all__ = [
    "CT_IMAGE_STORAGE",
    "ENHANCED_CT_CLASSES",
    "DicomHeader",
    "exc_text",
    "refuse_corrupt",
    "scan_headers",
    "starts_like_dicom",
    "transfer_syntax",
]

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
#: Enhanced CT Image Storage and Legacy Converted Enhanced CT Image Storage: multi-frame CT
#: with the frames' geometry in functional groups (:mod:`app.pipeline._dicom_enhanced`).
ENHANCED_CT_CLASSES = frozenset({"1.2.840.10008.5.1.4.1.1.2.1", "1.2.840.10008.5.1.4.1.1.2.2"})
_DICOMDIR = "1.2.840.10008.1.3.10"
_PIXEL_TAGS = {(0x7FE0, 0x0010), (0x7FE0, 0x0008), (0x7FE0, 0x0009)}
_LONG_VRS = {b"OB", b"OW", b"OF", b"OD", b"OL", b"OV", b"UN"}
_VRS = {str(vr.value).encode("ascii") for vr in VR if len(str(vr.value)) == 2}
#: Groups a preamble-less data set starts with: file meta (0002) or identifying (0008).
_FIRST_GROUPS = (0x0002, 0x0008)


@dataclass(frozen=True)
class DicomHeader:
    """One usable DICOM file: its path, header and whether it has the ``DICM`` magic."""

    path: Path
    ds: Dataset  # header only (stop_before_pixels)
    has_magic: bool


class _Corrupt(Exception):
    """A file with the DICOM magic that cannot be used; the message says why."""


def exc_text(exc: BaseException) -> str:
    """``Type: message`` on one line."""
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def _has_magic(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(128)
        return f.read(4) == b"DICM"


def transfer_syntax(ds: Dataset, fill: bool = False) -> UID | None:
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
    if ts.is_compressed:
        return None
    if length < expected:
        return f"pixel data too short ({length} bytes, Rows x Columns need {expected})"
    if length > expected + 1:  # one byte pads odd-length data to an even length
        return (
            f"pixel data too long ({length} bytes, Rows x Columns need {expected}): "
            "Rows/Columns do not match the pixel data (the image would be sheared)"
        )
    return None


def starts_like_dicom(head: bytes, size: int) -> bool:
    """Whether a file without the ``DICM`` magic clearly starts like a DICOM data set.

    Parameters
    ----------
    head : bytes
        The file's first (at least 8) bytes.
    size : int
        The file size in bytes.

    Returns
    -------
    bool
        True when it opens with a group 0002 or 0008 tag (either byte order) followed by a
        known explicit VR, or by an implicit-VR 4-byte length that fits in the file.
    """
    if len(head) < 8:
        return False
    for end in "<>":
        group = struct.unpack(end + "H", head[:2])[0]
        if group not in _FIRST_GROUPS:
            continue
        if head[4:6] in _VRS:
            return True
        if struct.unpack(end + "I", head[4:8])[0] <= size - 8:
            return True
    return False


def _probe(path: Path) -> DicomHeader | None:
    """Read one header; None for files to ignore, :class:`_Corrupt` for broken DICOM (with the
    magic, or starting like a preamble-less data set)."""
    magic = _has_magic(path)
    size = path.stat().st_size
    if not magic:
        with open(path, "rb") as f:  # preamble-less DICOM starts with a group 0002/0008 tag
            if not starts_like_dicom(f.read(8), size):
                return None
    with open(path, "rb") as fp:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = pydicom.dcmread(fp, stop_before_pixels=True, force=not magic)
        except Exception as exc:  # pydicom raises many types on malformed input
            raise _Corrupt(f"cannot be parsed ({exc_text(exc)})") from exc
        if not magic and "SOPClassUID" not in ds:
            raise _Corrupt("no SOPClassUID (truncated data set?)")
        ts = transfer_syntax(ds, fill=not magic)
        meta_class = ds.file_meta.get("MediaStorageSOPClassUID") if ds.file_meta else None
        if meta_class == _DICOMDIR or path.name.upper() == "DICOMDIR":
            return None
        if ts is None:
            raise _Corrupt("file meta has no TransferSyntaxUID (truncated header?)")
        if not ts.is_transfer_syntax:  # its is_* properties would raise a bare ValueError
            raise _Corrupt(f"TransferSyntaxUID {ts} is not a known transfer syntax")
        if "SeriesInstanceUID" not in ds:
            raise _Corrupt("no SeriesInstanceUID (truncated data set?)")
        cls = str(ds.get("SOPClassUID", ""))
        if "Rows" not in ds and (cls == CT_IMAGE_STORAGE or cls in ENHANCED_CT_CLASSES):
            raise _Corrupt("CT image without Rows (truncated data set?)")
        problem = _pixel_problem(fp, size, ds, ts)
    if problem:
        raise _Corrupt(problem)
    return DicomHeader(path, ds, magic)


def refuse_corrupt(folder: Path, corrupt: list[tuple[Path, str]]) -> None:
    """Refuse listing every corrupt file, if any (the reason of the first is shown)."""
    if corrupt:
        first, why = corrupt[0]
        raise CTLoadError(
            folder,
            f"{len(corrupt)} corrupt or truncated DICOM files (e.g. {first.name}: {why})",
            files=tuple(str(p) for p, _ in corrupt),
        )


def scan_headers(folder: Path) -> tuple[list[DicomHeader], int]:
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
    refuse_corrupt(folder, corrupt)
    return headers, ignored
