"""Write small synthetic DICOM CT series for tests.

A series is described by a :class:`SeriesGeometry` (shape, origin, orientation, spacings) and a
stored-value array indexed ``[i, j, k]`` = (column, row, slice). :func:`write_series` writes one
file per slice in a shuffled order, with file names and InstanceNumbers that disagree with the
geometric order, so that loaders which trust either are caught.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
from pydicom.encaps import encapsulate
from pydicom.uid import (
    CTImageStorage,
    EnhancedCTImageStorage,
    ExplicitVRLittleEndian,
    JPEG2000Lossless,
    generate_uid,
)

__all__ = [
    "SeriesGeometry",
    "make_bogus_jpeg2000",
    "SeriesUids",
    "oblique_iop",
    "random_stored",
    "write_enhanced",
    "write_series",
]


@dataclass(frozen=True)
class SeriesGeometry:
    """Geometry of a synthetic series.

    Attributes
    ----------
    shape : (I, J, K)
        Columns, rows, slices.
    origin : (3,)
        ImagePositionPatient of slice k = 0, LPS mm.
    iop : (6,)
        ImageOrientationPatient: row direction (along i) then column direction (along j).
    pixel_spacing : (2,)
        DICOM PixelSpacing = (row spacing = step along j, column spacing = step along i), mm.
    slice_step : float
        Distance between slices along ``row x col``, mm.
    """

    shape: tuple[int, int, int] = (16, 12, 8)
    origin: tuple[float, float, float] = (-100.0, -80.0, 20.0)
    iop: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    pixel_spacing: tuple[float, float] = (0.75, 0.5)
    slice_step: float = 2.5

    @property
    def normal(self) -> NDArray[np.float64]:
        """(3,) unit slice normal, row x col."""
        n = np.cross(self.iop[:3], self.iop[3:])
        return n / np.linalg.norm(n)

    def positions(self) -> NDArray[np.float64]:
        """(K, 3) ImagePositionPatient of every slice in geometric order, LPS mm."""
        k = np.arange(self.shape[2], dtype=np.float64)
        return np.asarray(self.origin) + k[:, None] * self.slice_step * self.normal

    def ct_T_ijk(self) -> NDArray[np.float64]:
        """(4, 4) expected index-to-LPS transform."""
        t = np.eye(4)
        t[:3, 0] = np.asarray(self.iop[:3]) * self.pixel_spacing[1]
        t[:3, 1] = np.asarray(self.iop[3:]) * self.pixel_spacing[0]
        t[:3, 2] = self.normal * self.slice_step
        t[:3, 3] = self.origin
        return t


def oblique_iop(angle_deg: float = 20.0, tilt_deg: float = 10.0) -> tuple[float, ...]:
    """An orthonormal oblique ImageOrientationPatient (rotations about z then x)."""
    a, b = np.radians(angle_deg), np.radians(tilt_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    r = rx @ rz
    return tuple(float(v) for v in np.concatenate([r[:, 0], r[:, 1]]))


@dataclass
class SeriesUids:
    """UIDs shared by the slices of one series (fresh ones by default)."""

    series: str = field(default_factory=generate_uid)
    study: str = field(default_factory=generate_uid)
    frame: str = field(default_factory=generate_uid)


def _slice_dataset(
    pixels: NDArray,
    ipp: ArrayLike,
    geom: SeriesGeometry,
    uids: SeriesUids,
    instance: int,
    modality: str,
    description: str,
    rescale: tuple[float, float],
) -> FileDataset:
    """One CT Image Storage data set; ``pixels`` is (Rows, Columns) stored values."""
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset("", Dataset(), file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = modality
    ds.SeriesInstanceUID, ds.StudyInstanceUID = uids.series, uids.study
    ds.FrameOfReferenceUID = uids.frame
    ds.SeriesDescription = description
    ds.PatientName, ds.PatientID = "Test^Phantom", "SYN001"
    ds.StudyDate, ds.Manufacturer = "20240102", "SynthCo"
    ds.ConvolutionKernel = ["B30f", "LUNG"]
    ds.SliceThickness = geom.slice_step
    ds.InstanceNumber = instance
    ds.ImagePositionPatient = [float(v) for v in ipp]
    ds.ImageOrientationPatient = [float(v) for v in geom.iop]
    ds.PixelSpacing = [float(v) for v in geom.pixel_spacing]
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1 if pixels.dtype == np.int16 else 0
    ds.RescaleSlope, ds.RescaleIntercept = rescale
    ds.PixelData = np.ascontiguousarray(pixels).tobytes()
    return ds


def write_series(
    folder: Path,
    stored: NDArray,
    geom: SeriesGeometry,
    *,
    positions: Sequence[Sequence[float]] | NDArray | None = None,
    modality: str = "CT",
    description: str = "synthetic",
    rescale: tuple[float, float] = (1.0, -1024.0),
    seed: int = 0,
    prefix: str = "IM",
    tweak: Callable[[int, FileDataset], None] | None = None,
    uids: SeriesUids | None = None,
) -> list[Path]:
    """Write one slice per file into ``folder``; return the paths in geometric (k) order.

    Parameters
    ----------
    folder : Path
        Created if needed.
    stored : (I, J, K) ndarray of uint16 or int16
        Stored pixel values (int16 -> PixelRepresentation 1); HU = stored * slope + intercept.
    geom : SeriesGeometry
        Geometry; ``stored.shape`` must equal ``geom.shape``.
    positions : (K, 3) array-like, optional
        ImagePositionPatient per slice, overriding ``geom.positions()``.
    rescale : (slope, intercept)
        Written to every slice.
    seed : int
        Shuffles the file names and InstanceNumbers (both disagree with k).
    tweak : callable(k, dataset), optional
        Edits slice k's data set before it is written.
    """
    if stored.shape != geom.shape:
        raise ValueError(f"stored shape {stored.shape} != geometry shape {geom.shape}")
    folder.mkdir(parents=True, exist_ok=True)
    uids = uids or SeriesUids()
    ipp = geom.positions() if positions is None else np.asarray(positions, dtype=np.float64)
    n = geom.shape[2]
    rng = np.random.default_rng(seed)
    names = rng.permutation(n)
    instances = rng.permutation(n)
    if n > 1 and np.array_equal(names, np.arange(n)):  # make sure names disagree with k
        names = names[::-1].copy()
    paths = []
    for k in range(n):
        ds = _slice_dataset(
            stored[:, :, k].T,
            ipp[k],
            geom,
            uids,
            int(instances[k]) + 1,
            modality,
            description,
            rescale,
        )
        if tweak is not None:
            tweak(k, ds)
        path = folder / f"{prefix}{int(names[k]):04d}.dcm"
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths


def make_bogus_jpeg2000(ds: FileDataset) -> None:
    """Declare JPEG 2000 Lossless and replace the pixels with an undecodable fragment."""
    ds.file_meta.TransferSyntaxUID = JPEG2000Lossless
    ds.PixelData = encapsulate([b"\xff\x4f\xff\x51 not a real codestream " * 4])
    ds["PixelData"].VR = "OB"


def random_stored(shape: tuple[int, int, int], seed: int = 0, signed: bool = False) -> NDArray:
    """Random stored values; unsigned 0..3000 (HU -1024..1976 with intercept -1024)."""
    rng = np.random.default_rng(seed)
    if signed:
        return rng.integers(-1024, 2000, size=shape).astype(np.int16)
    return rng.integers(0, 3000, size=shape).astype(np.uint16)


def random_series(folder: Path, geom: SeriesGeometry | None = None, seed: int = 0,
                  **kw) -> tuple[NDArray, list[Path]]:
    """Write a series of random stored values (see :func:`random_stored`) with
    :func:`write_series`; returns (stored values, the files written)."""
    geom = geom or SeriesGeometry()
    stored = random_stored(geom.shape, seed=seed)
    return stored, write_series(folder, stored, geom, seed=seed, **kw)


def write_enhanced(path: Path, stored: NDArray, geom: SeriesGeometry, *,
                   order: Sequence[int] | None = None,
                   rescale: tuple[float, float] = (1.0, -1024.0), uids: SeriesUids | None = None,
                   tweak: Callable[[FileDataset], None] | None = None) -> Path:
    """One Enhanced CT Image Storage file holding ``stored`` (I, J, K) as K frames (in
    ``order``, a permutation of the slices; default as they lie): orientation, pixel measures
    and rescale in the shared functional groups, each frame's position in its own."""
    uids = uids or SeriesUids()
    order = list(range(stored.shape[2])) if order is None else list(order)
    ref = _slice_dataset(stored[:, :, 0].T, geom.origin, geom, uids, 1, "CT", "enhanced",
                         rescale)
    ds = ref
    ds.file_meta.MediaStorageSOPClassUID = EnhancedCTImageStorage
    ds.SOPClassUID = EnhancedCTImageStorage
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL", "NONE"]
    for kw in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing",
               "SliceThickness", "RescaleSlope", "RescaleIntercept", "ConvolutionKernel"):
        delattr(ds, kw)  # in Enhanced CT these live in the functional groups
    ds.NumberOfFrames = len(order)
    shared = Dataset()
    shared.PlaneOrientationSequence = [Dataset()]
    shared.PlaneOrientationSequence[0].ImageOrientationPatient = [float(v) for v in geom.iop]
    shared.PixelMeasuresSequence = [Dataset()]
    shared.PixelMeasuresSequence[0].PixelSpacing = [float(v) for v in geom.pixel_spacing]
    shared.PixelMeasuresSequence[0].SliceThickness = geom.slice_step
    shared.PixelValueTransformationSequence = [Dataset()]
    shared.PixelValueTransformationSequence[0].RescaleSlope = rescale[0]
    shared.PixelValueTransformationSequence[0].RescaleIntercept = rescale[1]
    shared.PixelValueTransformationSequence[0].RescaleType = "HU"
    shared.CTReconstructionSequence = [Dataset()]
    shared.CTReconstructionSequence[0].ConvolutionKernel = ["B30f", "LUNG"]
    ds.SharedFunctionalGroupsSequence = [shared]
    positions = geom.positions()
    per = []
    for k in order:
        item = Dataset()
        item.PlanePositionSequence = [Dataset()]
        item.PlanePositionSequence[0].ImagePositionPatient = [float(v) for v in positions[k]]
        per.append(item)
    ds.PerFrameFunctionalGroupsSequence = per
    frames = np.stack([stored[:, :, k].T for k in order])  # (frames, rows, columns)
    ds.PixelData = np.ascontiguousarray(frames).tobytes()
    if tweak is not None:
        tweak(ds)
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(path, enforce_file_format=True)
    return path
