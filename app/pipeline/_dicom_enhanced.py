"""Enhanced CT (multi-frame) instances, read as the slices the series loader checks.

An Enhanced CT Image Storage instance holds a whole stack in one file: its frames' positions,
orientation, pixel spacing and rescale sit in functional group macros, per frame
(``PerFrameFunctionalGroupsSequence``) or shared by all (``SharedFunctionalGroupsSequence``),
rather than at the top level. :func:`frame_headers` turns each frame into a header that looks
like a single-frame CT slice (its own ImagePositionPatient, ImageOrientationPatient,
PixelSpacing, SliceThickness and rescale), so that every rule of :mod:`app.pipeline._dicom`
(sorting along the normal, gaps, spacing, tilt, rescale, corrupt pixels) applies to the frames
unchanged; their names in messages are ``FILE[frame N]`` (N from 1). A frame's FrameType is
its ImageType (a LOCALIZER frame is dropped like a localizer slice); the reconstruction
kernel and the gantry tilt are read from their groups too. Legacy Converted Enhanced CT has
the same model and is read alike.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

from pydicom import Dataset

from app.pipeline._dicom_scan import CT_IMAGE_STORAGE, ENHANCED_CT_CLASSES, DicomHeader
from app.pipeline.volume import CTLoadError

__all__ = ["FrameHeader", "frame_headers", "is_enhanced", "slice_count"]

#: Functional group macro -> the attributes it carries that a CT slice has at its top level.
_MACROS = {
    "PlanePositionSequence": ("ImagePositionPatient",),
    "PlaneOrientationSequence": ("ImageOrientationPatient",),
    "PixelMeasuresSequence": ("PixelSpacing", "SliceThickness", "SpacingBetweenSlices"),
    "PixelValueTransformationSequence": ("RescaleSlope", "RescaleIntercept", "RescaleType"),
    "CTImageFrameTypeSequence": ("FrameType",),  # read as the slice's ImageType (LOCALIZER)
    "CTReconstructionSequence": ("ConvolutionKernel",),
    "CTAcquisitionDetailsSequence": ("GantryDetectorTilt",),
}
#: Frame attributes whose top-level name differs.
_AS = {"FrameType": "ImageType"}
_GROUPS = ("PerFrameFunctionalGroupsSequence", "SharedFunctionalGroupsSequence")


def is_enhanced(h: DicomHeader) -> bool:
    """Whether ``h`` is a multi-frame CT instance of the Enhanced CT model."""
    return str(h.ds.get("SOPClassUID", "")) in ENHANCED_CT_CLASSES


def slice_count(members: list[DicomHeader]) -> int:
    """How many slices ``members`` hold: an Enhanced CT instance counts its frames."""
    n = 0
    for h in members:
        try:
            n += int(h.ds.get("NumberOfFrames", 1) or 1) if is_enhanced(h) else 1
        except (TypeError, ValueError):
            n += 1
    return n


@dataclass(frozen=True)
class FrameHeader(DicomHeader):
    """One frame of an Enhanced CT instance as a slice: ``path`` names it (``FILE[frame N]``),
    ``source`` is the file, ``frame`` its 0-based index there, ``ds`` the frame's header."""

    source: Path = Path()
    frame: int = 0


def _macro_value(groups: list[Dataset], macro: str, keyword: str):
    """``keyword`` of ``macro`` from the first of ``groups`` (per-frame, then shared) that has
    it, or None."""
    for group in groups:
        seq = group.get(macro)
        if seq:
            item = seq[0]
            if keyword in item:
                return item[keyword].value
    return None


def frame_headers(h: DicomHeader) -> list[FrameHeader]:
    """The frames of the Enhanced CT instance ``h`` (header only) as single-frame CT slices.

    Raises
    ------
    CTLoadError
        The per-frame functional groups do not match NumberOfFrames.
    """
    ds = h.ds
    try:
        n = int(ds.get("NumberOfFrames", 1) or 1)
    except (TypeError, ValueError) as exc:
        raise CTLoadError(h.path, f"malformed NumberOfFrames {ds.get('NumberOfFrames')!r}"
                          ) from exc
    per = ds.get("PerFrameFunctionalGroupsSequence") or []
    if len(per) != n:
        raise CTLoadError(h.path, f"Enhanced CT with {n} frames but {len(per)} per-frame "
                                  "functional groups: the frames' positions are unknown")
    shared = list(ds.get("SharedFunctionalGroupsSequence") or [])[:1]
    own = {_AS.get(kw, kw) for kws in _MACROS.values() for kw in kws}
    top = [copy.deepcopy(elem) for elem in ds
           if elem.keyword not in (*_GROUPS, *own, "PixelData", "NumberOfFrames", "SOPClassUID")]
    frames = []
    for f in range(n):
        fd = Dataset()
        for elem in top:  # shared, never changed: each frame sets only its own attributes
            fd.add(elem)
        if hasattr(ds, "file_meta"):
            fd.file_meta = ds.file_meta
        fd.SOPClassUID = CT_IMAGE_STORAGE  # what each frame now is: one CT slice
        groups = [per[f], *shared]
        for macro, keywords in _MACROS.items():
            for keyword in keywords:
                name = _AS.get(keyword, keyword)
                value = _macro_value(groups, macro, keyword)
                if value is None and name in ds:  # not in a group: the file's own, if any
                    value = ds[name].value
                if value is not None:
                    setattr(fd, name, value)
        frames.append(FrameHeader(h.path.with_name(f"{h.path.name}[frame {f + 1}]"), fd,
                                  h.has_magic, source=h.path, frame=f))
    return frames
