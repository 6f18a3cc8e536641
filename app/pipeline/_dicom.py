"""Load one CT series from a folder of DICOM files, refusing anything doubtful.

Rules (each refusal is a :class:`~app.pipeline.volume.CTLoadError` naming the file):

* The folder is scanned by :func:`app.pipeline._dicom_scan.scan_headers` (recursive; non-DICOM
  and DICOMDIR files are ignored, corrupt or truncated files are all listed in one refusal).
* Files are grouped by SeriesInstanceUID. By default a CT series (Modality ``CT``) is taken:
  CT Image Storage or Enhanced CT first, then ORIGINAL/PRIMARY before DERIVED/SECONDARY
  (ImageType), then the most slices (an Enhanced CT instance counts its frames); a series of
  only LOCALIZER, MIP or MINIP images is never taken by default (only when ``series_uid``
  names it). A note in :attr:`SeriesInfo.notes` says which one
  among how many. CT Image Storage (single-frame) and Enhanced CT Image Storage are
  supported: an Enhanced CT instance's frames are read as its slices, each with the position,
  orientation, pixel spacing and rescale of its functional groups
  (:mod:`app.pipeline._dicom_enhanced`), and every rule below applies to them.
* Within the chosen series, LOCALIZER images and images of other SOP classes (a dose report
  saved as Secondary Capture) are dropped with a note. The remaining slices must share
  FrameOfReferenceUID and PatientID, else the series is refused as mixed content.
* All slices must share ImageOrientationPatient (1e-4), Rows/Columns and PixelSpacing; the
  value most slices carry is the reference and the refusal names the slices that differ.
  Slices are sorted by ``dot(ImagePositionPatient, normal)`` with ``normal = row x col``;
  InstanceNumber and file names are never used. Duplicate positions are refused.
* Slice positions must lie on one line: no coordinate further from the least-squares line
  than the grid tolerance below. Gantry tilt: when that line's step is more than 0.5 degrees
  off the normal (a sheared grid) and at most 30 degrees, the stack is resampled onto the
  orthogonal grid of its slice planes (:mod:`app.pipeline._dicom_tilt`) with a note; beyond
  30 degrees it is refused. A GantryDetectorTilt that differs from the positions' tilt is
  noted only: the positions and orientation are the geometry (the images were reconstructed
  on tilted planes, or reformatted).
* A step over 1.5x the median is refused as missing slices; otherwise a slice position lying
  more than max(0.075 mm, 2 % of the step) off the least-squares uniform grid is refused as
  non-uniform spacing (positions written with 0.1 mm precision pass).
* Pixel data is decoded by pydicom (which handles signed/unsigned PixelRepresentation). A
  slice that fails to decode while a decoder is available, or whose decoding warns of a
  pixel data length, padding or RLE segment problem, is corrupt (all are listed in one
  refusal); a compressed transfer syntax with no decoder installed is refused with its name,
  UID and what to install.
* RescaleSlope and RescaleIntercept (Type 1 in CT Image Storage) must be present and not
  empty on every slice (a series where only some slices carry them is refused as such), and
  the slope must not be 0. They give HU, stored as int16 when every rescale is integral and
  the values fit, float32 otherwise. A numeric attribute that is not one finite number
  (RescaleSlope/Intercept, NumberOfFrames, Rows...) is refused as malformed. A volume with no
  voxel below ``AIR_CHECK_HU`` (-500) is refused as not in Hounsfield units.

The HU array is indexed ``[i, j, k]`` = (column, row, slice) and is a Fortran-ordered view of
the decoded ``(slice, row, column)`` stack (no copy).
"""

from __future__ import annotations

import logging
import math
import os
import re
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pydicom
from numpy.typing import NDArray
from pydicom.multival import MultiValue
from pydicom.pixels import get_decoder
from pydicom.uid import UID

from app.pipeline._dicom_enhanced import FrameHeader, frame_headers, is_enhanced, slice_count
from app.pipeline._dicom_scan import (
    CT_IMAGE_STORAGE,
    DicomHeader,
    exc_text,
    refuse_corrupt,
    scan_headers,
    transfer_syntax,
)
from app.pipeline._dicom_tilt import untilt
from app.pipeline.volume import CTLoadError, CTVolume, SeriesInfo, check_air

__all__ = ["load_dicom_series"]

log = logging.getLogger(__name__)

IOP_TOL = 1e-4  # direction cosines
SPACING_TOL_MM = 1e-4  # PixelSpacing
DUPLICATE_TOL_MM = 1e-3  # slice positions closer than this are the same slice
MAX_TILT_DEG = 0.5  # a step further off the slice normal than this is a gantry tilt
MAX_RESAMPLED_TILT_DEG = 30.0  # beyond what gantries tilt: refused as a broken series
GAP_FACTOR = 1.5
GRID_TOL_MM = 0.075  # a slice position may lie this far off the fitted uniform grid...
GRID_TOL_FRACTION = 0.02  # ...or this fraction of the step, whichever is larger
#: ImageType values of series never taken by default (only when named by ``series_uid``).
EXCLUDED_IMAGE_TYPES = frozenset({"LOCALIZER", "MIP", "MINIP"})
_RESCALE = ("RescaleSlope", "RescaleIntercept")
#: pydicom warnings while decoding that mean the slice's pixel data cannot be trusted.
_PIXEL_WARNING = re.compile(
    r"excess padding|RLE segment|frames have been found|sufficient to contain|"
    r"compressed pixel data matches|pixel data.*(short|truncat|missing)",
    re.IGNORECASE,
)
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


def _is_empty(value: object) -> bool:
    """Whether an attribute value is absent or empty (None, blank text, no values)."""
    if value is None:
        return True
    if isinstance(value, str | bytes):
        return not value.strip()
    if isinstance(value, list | tuple | MultiValue):
        return len(value) == 0
    return False


def _number(path: Path, value: object, keyword: str, default: float, kind: type = float) -> float:
    """``kind(value)``, or ``default`` when the value is absent or empty; a CTLoadError naming
    the file when the attribute is not one finite number (multi-valued, text, NaN...), not the
    bare TypeError/ValueError."""
    try:
        number = kind(default) if _is_empty(value) else kind(value)
        if math.isfinite(number):
            return number
    except (TypeError, ValueError, OverflowError):
        pass
    raise CTLoadError(path, f"malformed {keyword} {value!r}")


def _image_type(h: DicomHeader) -> tuple[str, ...]:
    """ImageType values, upper case (empty when absent)."""
    value = h.ds.get("ImageType")
    if _is_empty(value):
        return ()
    values = value if isinstance(value, list | tuple | MultiValue) else [value]
    return tuple(str(v).strip().upper() for v in values)


def _is_localizer(h: DicomHeader) -> bool:
    return "LOCALIZER" in _image_type(h)


def _sop_class(h: DicomHeader) -> str:
    return str(h.ds.get("SOPClassUID", CT_IMAGE_STORAGE))


def _rel(folder: Path, path: Path) -> str:
    """``path`` relative to ``folder`` where it lies inside (for notes)."""
    try:
        return str(path.relative_to(folder))
    except ValueError:
        return str(path)


def _describe(uid: str, members: list[DicomHeader]) -> str:
    ds = members[0].ds
    kind = "\\".join(_image_type(members[0]))
    return (
        f"{uid} ({_text(ds.get('Modality'))}, '{_text(ds.get('SeriesDescription'))}', "
        f"{kind + ', ' if kind else ''}{slice_count(members)} slices)"
    )


def _split_series(
    members: list[DicomHeader],
) -> tuple[list[DicomHeader], list[tuple[DicomHeader, str]]]:
    """(images to load, [(dropped image, why)]): LOCALIZER images and other SOP classes are
    dropped where CT Image Storage slices remain (else nothing is dropped: refused later)."""
    keep = [h for h in members if _sop_class(h) == CT_IMAGE_STORAGE and not _is_localizer(h)]
    if not keep:
        return members, []
    dropped = []
    for h in members:
        if _sop_class(h) != CT_IMAGE_STORAGE:
            dropped.append((h, UID(_sop_class(h)).name))
        elif _is_localizer(h):
            dropped.append((h, "LOCALIZER"))
    return keep, dropped


def _type_score(members: list[DicomHeader]) -> float:
    """ORIGINAL and PRIMARY score 1 each, an absent value 0.5, DERIVED/SECONDARY 0."""
    values = _image_type(members[0])
    score = 0.0
    for i, wanted in enumerate(("ORIGINAL", "PRIMARY")):
        value = values[i] if len(values) > i else ""
        score += 1.0 if value == wanted else 0.5 if not value else 0.0
    return score


def _excluded(members: list[DicomHeader]) -> bool:
    """A series of only LOCALIZER / MIP / MINIP images (never taken by default)."""
    return all(EXCLUDED_IMAGE_TYPES & set(_image_type(h)) for h in members)


def _default_series(folder: Path, groups: dict[str, list[DicomHeader]]) -> tuple[str, list[str]]:
    """The series to take when none is named, and the note saying so."""
    ct = {u: m for u, m in groups.items() if _text(m[0].ds.get("Modality")) == "CT"}
    if not ct:
        mods = sorted({_text(m[0].ds.get("Modality")) or "(none)" for m in groups.values()})
        example = next(iter(groups.values()))[0].path
        raise CTLoadError(
            folder,
            f"no CT series: non-CT modality {', '.join(mods)} (e.g. {example})",
            files=(str(example),),
        )
    usable = {u: _split_series(m)[0] for u, m in ct.items() if not _excluded(m)}
    if not usable:
        avail = "; ".join(_describe(u, m) for u, m in sorted(ct.items()))
        raise CTLoadError(
            folder,
            f"only localizer, MIP or MinIP CT series ({avail}); none is loaded by default, "
            "name one by its SeriesInstanceUID to load it anyway",
        )

    def rank(u: str) -> tuple[bool, float, int, str]:
        m = usable[u]
        ct_class = _sop_class(m[0]) == CT_IMAGE_STORAGE or is_enhanced(m[0])
        return (ct_class, _type_score(m), slice_count(m), u)

    uid = max(usable, key=rank)
    notes = []
    if len(groups) > 1:
        others = "; ".join(_describe(u, m) for u, m in sorted(groups.items()) if u != uid)
        notes.append(
            f"chose CT series {_describe(uid, usable[uid])} among {len(groups)} series "
            "(ORIGINAL/PRIMARY before DERIVED/SECONDARY, then the most slices; localizer, "
            f"MIP and MinIP series only when named); others: {others}"
        )
    return uid, notes


def _choose_series(
    folder: Path, headers: list[DicomHeader], series_uid: str | None
) -> tuple[str, list[DicomHeader], list[str]]:
    """Pick the series to load; returns (uid, its image headers to load, notes)."""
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
        uid, notes = _default_series(folder, groups)
    members, enhanced, n_frames = [], 0, 0
    for h in groups[uid]:  # an Enhanced CT instance holds its slices as frames
        if is_enhanced(h):
            frames = frame_headers(h)
            members.extend(frames)
            enhanced, n_frames = enhanced + 1, n_frames + len(frames)
        else:
            members.append(h)
    if enhanced:
        notes.append(f"Enhanced CT: the {n_frames} frames of {enhanced} multi-frame "
                     "instance(s) read as slices")
    members, dropped = _split_series(members)
    ds = members[0].ds
    modality = _text(ds.get("Modality"))
    if modality != "CT":
        raise CTLoadError(
            folder,
            f"series {uid} has non-CT modality {modality or '(none)'}",
            files=(str(members[0].path),),
        )
    if dropped:
        kinds = sorted({why for _, why in dropped})
        named = ", ".join(_rel(folder, h.path) for h, _ in dropped[:5])
        more = f" and {len(dropped) - 5} more" if len(dropped) > 5 else ""
        notes.append(
            f"dropped {len(dropped)} image(s) of series {uid} that are not CT slices "
            f"({', '.join(kinds)}): {named}{more}"
        )
    for h in members:
        cls = _sop_class(h)
        frames = _number(h.path, h.ds.get("NumberOfFrames"), "NumberOfFrames", 1, int)
        if cls != CT_IMAGE_STORAGE or frames != 1:
            name = UID(cls).name
            raise CTLoadError(
                h.path,
                f"unsupported SOP class {name} ({cls}, {frames} frames); only CT Image "
                "Storage (single-frame) and Enhanced CT Image Storage are supported",
            )
    for keyword in ("FrameOfReferenceUID", "PatientID"):
        _check_same(folder, uid, members, keyword)
    return uid, members, notes


def _check_same(folder: Path, uid: str, members: list[DicomHeader], keyword: str) -> None:
    """Refuse a series whose slices disagree on ``keyword`` (mixed patients or frames)."""
    by_value: dict[str, list[DicomHeader]] = {}
    for h in members:
        by_value.setdefault(_text(h.ds.get(keyword)).strip(), []).append(h)
    if len(by_value) < 2:
        return
    groups = sorted(by_value.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    listed = "; ".join(
        f"{value or '(none)'} in {len(hs)} slice(s), e.g. {hs[0].path.name}" for value, hs in groups
    )
    raise CTLoadError(
        folder,
        f"series {uid} mixes {len(groups)} different {keyword} values ({listed}); one CT "
        "volume must come from one patient and one frame of reference",
        files=tuple(str(hs[0].path) for _, hs in groups),
    )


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


def _majority(values: NDArray[np.float64], tol: float) -> int:
    """Index of a row of ``values`` (N, d) equal, within about ``tol``, to most other rows."""
    keys = np.round(values / tol) if tol > 0 else values
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return int(np.flatnonzero(inverse.ravel() == int(np.argmax(counts)))[0])


def _check_shared(members: list[DicomHeader]) -> DicomHeader:
    """Refuse slices that differ from the majority in what all must share (naming those that
    differ); returns a slice carrying the majority values."""
    shared = [_shared(h) for h in members]
    ref = members[0]
    for what, (_, tol) in shared[0].items():
        values = np.array([sh[what][0] for sh in shared])
        at = _majority(values, tol)
        off = np.flatnonzero(np.max(np.abs(values - values[at]), axis=1) > tol)
        if off.size:
            bad = [members[i] for i in off]
            named = ", ".join(h.path.name for h in bad[:5])
            more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
            raise CTLoadError(
                bad[0].path,
                f"inconsistent {what}: {len(bad)} of {len(members)} slices ({named}{more}) "
                f"differ from the {len(members) - len(bad)} others, e.g. "
                f"{values[off[0]].tolist()} in {bad[0].path.name}, but {values[at].tolist()} "
                f"in {members[at].path.name}",
                files=tuple(str(h.path) for h in bad),
            )
        if what.startswith("orientation"):
            ref = members[at]
    return ref


def _geometry(members: list[DicomHeader], notes: list[str]
              ) -> tuple[list[DicomHeader], NDArray[np.float64], float]:
    """Validate the slices' geometry; return them sorted along the normal, ct_T_ijk (sheared
    when the gantry was tilted) and the tilt in degrees (0 when not tilted); notes go into
    ``notes``."""
    ref = _check_shared(members)
    shared = _shared(ref)
    iop0, ps0 = shared["orientation (ImageOrientationPatient)"][0], shared["PixelSpacing"][0]
    row, col = iop0[:3], iop0[3:]
    norms = np.abs([np.linalg.norm(row) - 1, np.linalg.norm(col) - 1, row @ col])
    if np.max(norms) > 1e-3:
        raise CTLoadError(ref.path, f"ImageOrientationPatient {iop0.tolist()} is not orthonormal")
    if np.any(ps0 <= 0):
        raise CTLoadError(ref.path, f"PixelSpacing {ps0.tolist()} is not positive")
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    ipp = {h.path: _vector(h, "ImagePositionPatient", 3) for h in members}
    order = sorted(members, key=lambda h: (float(ipp[h.path] @ normal), str(h.path)))
    pos = np.array([ipp[h.path] for h in order])
    along = pos @ normal
    steps = np.diff(along)
    for k in np.flatnonzero(steps < DUPLICATE_TOL_MM):
        a, b = order[k].path, order[k + 1].path
        both = [h.source for h in (order[k], order[k + 1]) if isinstance(h, FrameHeader)]
        hint = ("; one Enhanced CT file with two frames at one position holds several time "
                "points or stacks, which are not supported: export one phase"
                if len(both) == 2 and both[0] == both[1] else "")
        raise CTLoadError(
            a.parent,
            f"duplicate slice position {along[k]:.3f} mm along the normal in {a.name} and "
            f"{b.name}{hint}",
            files=(str(a), str(b)),
        )
    a0, da = _check_spacing(order, along)
    tilt, origin, step = _check_tilt(order, pos, along, normal, (a0, da), notes)
    t = np.eye(4)
    t[:3, 0] = row * ps0[1]
    t[:3, 1] = col * ps0[0]
    if tilt:  # resampled anyway: the least-squares line, free of the end slices' rounding
        t[:3, 2], t[:3, 3] = step, origin
    else:
        # the first and last slice's positions, exact for exact positions (a least-squares
        # step would add rounding noise of 1e-16 that planning is not indifferent to);
        # positions rounded to 0.1 mm still lie within the grid tolerance of this grid
        t[:3, 2] = (pos[-1] - pos[0]) / (len(pos) - 1)
        t[:3, 3] = pos[0]
    return order, t, tilt


def _tilt_tag(order: list[DicomHeader], notes: list[str]) -> float:
    """The largest GantryDetectorTilt of the slices in degrees (0 when absent); a malformed
    value is noted and ignored."""
    tags, bad = set(), set()
    for h in order:
        raw = h.ds.get("GantryDetectorTilt", 0)
        try:
            value = float(raw or 0)
        except (TypeError, ValueError):
            value = math.nan
        if math.isfinite(value):
            tags.add(value)
        else:
            bad.add(str(raw))
    if bad:
        notes.append(f"GantryDetectorTilt is not one number ({', '.join(sorted(bad))}): ignored")
    return max(tags - {0.0}, key=abs, default=0.0)


def _grid_tol(step_mm: float) -> float:
    """How far a slice position may lie off its fitted line, mm."""
    return max(GRID_TOL_MM, GRID_TOL_FRACTION * step_mm)


def _check_tilt(order: list[DicomHeader], pos: NDArray[np.float64],
                along: NDArray[np.float64], normal: NDArray, grid: tuple[float, float],
                notes: list[str]) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """The gantry tilt of the sorted positions ``pos`` (K, 3), ``along`` the normal on the
    uniform ``grid`` (first position, step; :func:`_check_spacing`'s): (degrees, 0 when within
    MAX_TILT_DEG of the normal; the least-squares line's first position and step).

    The positions' part within the slice plane must follow their distance along the normal on
    one line (no coordinate further from the least-squares line than the grid tolerance:
    positions written with 0.1 mm precision pass); how evenly they step along the normal is
    :func:`_check_spacing`'s. Refuses a tilt beyond MAX_RESAMPLED_TILT_DEG; notes a
    GantryDetectorTilt that differs from the positions' tilt.
    """
    inplane = pos - along[:, None] * normal
    design = np.stack([np.ones_like(along), along], axis=1)
    (start, shear), *_ = np.linalg.lstsq(design, inplane, rcond=None)  # in-plane mm per mm
    tilt = math.degrees(math.atan(float(np.linalg.norm(shear))))
    off = np.max(np.abs(inplane - design @ np.stack([start, shear])), axis=1)
    a0, da = grid
    tol = _grid_tol(da)
    if np.max(off) > tol:
        bad = int(np.argmax(off))
        raise CTLoadError(
            order[bad].path,
            f"slice positions off one line: {order[bad].path.name} lies {off[bad]:.3f} mm "
            f"within its plane off the line through the others (tolerance {tol:.3f} mm)",
        )
    if tilt > MAX_RESAMPLED_TILT_DEG:
        raise CTLoadError(
            order[-1].path,
            f"slice positions step {tilt:.2f} degrees off the slice normal, more than a gantry "
            f"tilts ({MAX_RESAMPLED_TILT_DEG:g}): the series' geometry is broken",
        )
    tag = _tilt_tag(order, notes)
    direction = shear + normal  # a position moves this much per mm along the normal
    origin, step = start + a0 * direction, da * direction
    if tilt <= MAX_TILT_DEG:
        if tag:
            notes.append(f"GantryDetectorTilt says {tag:g} degrees, but the slice positions "
                         "step along the slice normal: the images are taken as positioned")
        return 0.0, origin, step
    if tag and abs(abs(tag) - tilt) > 1.0:
        notes.append(f"GantryDetectorTilt says {tag:g} degrees, the slice positions "
                     f"{tilt:.2f}: the positions are the geometry")
    return tilt, origin, step


def _check_spacing(order: list[DicomHeader], along: NDArray[np.float64]) -> tuple[float, float]:
    """Refuse gaps (missing slices) and positions off a uniform grid; returns the fitted grid
    (first position, step) along the normal.

    Parameters
    ----------
    order : list of DicomHeader
        The slices sorted along the normal.
    along : (K,) ndarray of float64
        Their positions along the slice normal, mm, increasing.
    """
    steps = np.diff(along)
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
    k = np.arange(len(along), dtype=np.float64)
    step, start = np.polyfit(k, along, 1)
    residual = along - (start + step * k)
    worst = int(np.argmax(np.abs(residual)))
    tol = _grid_tol(step)
    if abs(residual[worst]) > tol:
        raise CTLoadError(
            order[0].path.parent,
            f"non-uniform slice spacing: steps range from "
            f"{steps.min():.4f} to {steps.max():.4f} mm (median {median:.4f} mm); "
            f"{order[worst].path.name} lies {residual[worst]:+.3f} mm off the best uniform "
            f"grid of {step:.4f} mm steps (tolerance {tol:.3f} mm)",
            files=(str(order[worst].path),),
        )
    return float(start), float(step)


def _decoder_hint(ts: UID) -> str:
    try:
        get_decoder(ts)
    except NotImplementedError:
        return "convert the series to an uncompressed transfer syntax (pydicom cannot decode it)"
    if ts in pydicom.uid.JPEG2000TransferSyntaxes or "HTJ2K" in ts.keyword:
        return "pip install pylibjpeg pylibjpeg-openjpeg"
    if ts in pydicom.uid.JPEGTransferSyntaxes or ts in pydicom.uid.JPEGLSTransferSyntaxes:
        return "pip install pylibjpeg pylibjpeg-libjpeg"
    if ts in pydicom.uid.RLETransferSyntaxes:
        return "pip install pylibjpeg pylibjpeg-rle"
    return "pip install python-gdcm"


def _decoder_available(ts: UID) -> bool:
    """Whether pydicom can decode ``ts`` here (a plugin installed)."""
    try:
        return bool(get_decoder(ts).is_available)
    except NotImplementedError:  # no decoder exists for this syntax at all
        return False


def _check_rescale_tags(order: list[DicomHeader]) -> None:
    """RescaleSlope/RescaleIntercept are Type 1 in CT Image Storage: refuse a series where
    some slices or all lack them (absent or empty), naming the slices."""
    for keyword in _RESCALE:
        lacking = [h for h in order if _is_empty(h.ds.get(keyword))]
        if not lacking:
            continue
        named = ", ".join(h.path.name for h in lacking[:5])
        more = f" and {len(lacking) - 5} more" if len(lacking) > 5 else ""
        if len(lacking) < len(order):
            problem = (
                f"{keyword} is missing or empty in {len(lacking)} of {len(order)} slices "
                f"({named}{more}) while the others carry it: HU would differ between slices"
            )
        else:
            problem = (
                f"{keyword} is missing or empty in every slice (e.g. {named}); it is required "
                "(Type 1 in CT Image Storage; in Enhanced CT's Pixel Value Transformation "
                "functional group), and without it HU are unknown"
            )
        raise CTLoadError(lacking[0].path, problem, files=tuple(str(h.path) for h in lacking))


def _rescale(path: Path, ds: pydicom.Dataset) -> tuple[float, float]:
    """(slope, intercept) of one slice; refuses a zero slope (every voxel one value)."""
    slope = _number(path, ds.get("RescaleSlope"), "RescaleSlope", math.nan)
    intercept = _number(path, ds.get("RescaleIntercept"), "RescaleIntercept", math.nan)
    if slope == 0:
        raise CTLoadError(path, "RescaleSlope is 0: every voxel would have the same HU")
    return slope, intercept


def _decode(h: DicomHeader, frames: dict[Path, NDArray | Exception] | None = None
            ) -> tuple[pydicom.Dataset, NDArray]:
    """Read and decode one slice; a pydicom warning about the pixel data length, padding or an
    RLE segment raises :class:`ValueError` (the slice is corrupt). A frame of an Enhanced CT
    instance comes with its own header; its file is decoded once, into ``frames``."""
    if isinstance(h, FrameHeader):
        frames = {} if frames is None else frames
        if h.source not in frames:
            try:
                _, stack = _decode(DicomHeader(h.source, h.ds, h.has_magic))
            except Exception as exc:  # every frame of the file fails alike: decoded once
                frames[h.source] = exc
                raise
            frames[h.source] = stack if stack.ndim == 3 else stack[None]
        got = frames[h.source]
        if isinstance(got, Exception):
            raise ValueError(exc_text(got))
        if h.frame >= len(got):
            raise ValueError(f"{len(got)} frames decoded, frame {h.frame + 1} missing")
        return h.ds, got[h.frame]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = pydicom.dcmread(h.path, force=not h.has_magic)
        transfer_syntax(ds, fill=True)
        px = ds.pixel_array
    for w in caught:
        if _PIXEL_WARNING.search(str(w.message)):
            raise ValueError(" ".join(str(w.message).split()))
    return ds, px


def _read_hu(folder: Path, order: list[DicomHeader]) -> NDArray:
    """Decode and rescale the sorted slices; returns (I, J, K) HU, int16 or float32."""
    _check_rescale_tags(order)
    rows, cols = int(order[0].ds.Rows), int(order[0].ds.Columns)
    stack_i16 = np.empty((len(order), rows, cols), dtype=np.int16)
    stack_f32: NDArray[np.float32] | None = None
    corrupt: list[tuple[Path, str]] = []
    frames: dict[Path, NDArray | Exception] = {}  # Enhanced CT files, decoded once
    left = Counter(h.source for h in order if isinstance(h, FrameHeader))
    failed: set[Path] = set()
    for k, h in enumerate(order):
        source = h.source if isinstance(h, FrameHeader) else None
        if source is not None:
            left[source] -= 1
        if source in failed:
            continue  # the file's failure is listed once
        try:
            ds, px = _decode(h, frames)
        except Exception as exc:  # decoders raise many types
            if source is not None:
                failed.add(source)
                h = DicomHeader(source, h.ds, h.has_magic)  # name the file, not a frame
            ts = transfer_syntax(h.ds)
            compressed = ts is not None and ts.is_transfer_syntax and ts.is_compressed
            if compressed and not _decoder_available(ts):
                raise CTLoadError(
                    h.path,
                    f"cannot decode pixel data in transfer syntax {ts.name} ({ts}): "
                    f"{exc_text(exc)}; no decoder is installed, e.g. `{_decoder_hint(ts)}`",
                ) from exc
            corrupt.append((h.path, exc_text(exc)))
            continue
        if source is not None and not left[source]:
            frames.pop(source, None)  # its last frame: free the decoded stack
        if px.shape != (rows, cols):
            corrupt.append((h.path, f"pixel array shape {px.shape} != ({rows}, {cols})"))
            continue
        slope, intercept = _rescale(h.path, ds)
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
    check_air(folder, stack, "check RescaleSlope/RescaleIntercept")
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
    order, ct_T_ijk, tilt = _geometry(members, notes)
    hu = _read_hu(root, order)
    if tilt:
        hu, ct_T_ijk = untilt(hu, ct_T_ijk)
        notes.append(f"gantry tilt of {tilt:.2f} degrees: each slice shifted within its plane "
                     "onto an orthogonal grid (cubic interpolation)")
    if ignored:
        notes.append(f"ignored {ignored} non-DICOM or DICOMDIR file(s)")
    ds = order[0].ds
    info = SeriesInfo(
        source_path=str(source_path if source_path is not None else root),
        source_format=source_format,
        series_instance_uid=uid,
        slice_thickness_mm=_float_or_nan(ds.get("SliceThickness")),
        n_files=len({h.source if isinstance(h, FrameHeader) else h.path for h in order}),
        notes=tuple(notes),
        **{field: _text(ds.get(keyword)) for field, keyword in _INFO_TEXT.items()},
    )
    return CTVolume(hu=hu, ct_T_ijk=ct_T_ijk, info=info)
