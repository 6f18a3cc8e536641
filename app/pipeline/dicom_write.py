"""Write a CT volume as a DICOM CT Image Storage series (explicit VR little endian).

Used for the synthetic phantom; every UID is derived from ``uid_entropy`` so that the same
volume always gets the same, fresh (never a real patient's) UIDs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

__all__ = ["SeriesHeader", "write_ct_series"]

_INTERCEPT = -1024


@dataclass(frozen=True)
class SeriesHeader:
    """Descriptive tags of a written series (no real patient data)."""

    patient_name: str = "SpReg^Phantom"
    patient_id: str = "PHANTOM"
    series_description: str = "SpReg synthetic chest phantom"
    study_description: str = "Synthetic chest CT"
    study_date: str = "20260101"
    manufacturer: str = "SpReg phantom"
    convolution_kernel: str = "STANDARD"
    kvp: float = 120.0


def write_ct_series(hu: NDArray, ct_T_ijk: NDArray, folder: str | os.PathLike, *,
                    header: SeriesHeader, uid_entropy: list[str]) -> list[Path]:
    """Write ``hu`` (I, J, K) as one file per k slice into ``folder``; return the paths.

    ``ct_T_ijk`` must have orthogonal columns (no shear); values are stored as uint16 with
    RescaleIntercept -1024, so HU must lie in [-1024, 64511] and be integral.
    """
    hu = np.asarray(hu)
    if hu.ndim != 3:
        raise ValueError(f"hu must be 3-D, got shape {hu.shape}")
    if not np.issubdtype(hu.dtype, np.integer):
        raise ValueError(f"hu must be integral to be stored losslessly, got {hu.dtype}")
    if hu.min() < _INTERCEPT:
        raise ValueError(f"hu below {_INTERCEPT} cannot be stored (min {hu.min()})")
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    spacing = np.linalg.norm(m[:3, :3], axis=0)
    direction = m[:3, :3] / spacing
    if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-6):
        raise ValueError("ct_T_ijk must have orthogonal axes")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    study_uid = generate_uid(entropy_srcs=[*uid_entropy, "study"])
    series_uid = generate_uid(entropy_srcs=[*uid_entropy, "series"])
    frame_uid = generate_uid(entropy_srcs=[*uid_entropy, "frame"])
    stored = (hu.astype(np.int32) - _INTERCEPT).astype(np.uint16)
    iop = [*direction[:, 0], *direction[:, 1]]
    paths = []
    for k in range(hu.shape[2]):
        ipp = m[:3, :3] @ np.array([0.0, 0.0, k]) + m[:3, 3]
        sop_uid = generate_uid(entropy_srcs=[*uid_entropy, "sop", str(k)])
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = sop_uid
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = CTImageStorage
        ds.SOPInstanceUID = sop_uid
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.FrameOfReferenceUID = frame_uid
        ds.Modality = "CT"
        ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
        ds.PatientName = header.patient_name
        ds.PatientID = header.patient_id
        ds.PatientBirthDate = ""
        ds.PatientSex = "O"
        ds.StudyDate = header.study_date
        ds.SeriesDate = header.study_date
        ds.StudyTime = "120000"
        ds.StudyID = "1"
        ds.AccessionNumber = ""
        ds.ReferringPhysicianName = ""
        ds.StudyDescription = header.study_description
        ds.SeriesDescription = header.series_description
        ds.SeriesNumber = 1
        ds.InstanceNumber = k + 1
        ds.Manufacturer = header.manufacturer
        ds.ConvolutionKernel = header.convolution_kernel
        ds.KVP = header.kvp
        ds.PatientPosition = "HFS"
        ds.ImagePositionPatient = [float(v) for v in np.round(ipp, 6)]
        ds.ImageOrientationPatient = [float(v) for v in np.round(iop, 9)]
        ds.SliceLocation = float(np.round(ipp @ np.cross(direction[:, 0], direction[:, 1]), 6))
        ds.SliceThickness = float(spacing[2])
        ds.SpacingBetweenSlices = float(spacing[2])
        ds.PixelSpacing = [float(spacing[1]), float(spacing[0])]  # row spacing, column spacing
        ds.Rows, ds.Columns = int(hu.shape[1]), int(hu.shape[0])
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 0
        ds.RescaleIntercept = _INTERCEPT
        ds.RescaleSlope = 1
        ds.RescaleType = "HU"
        ds.WindowCenter = -600
        ds.WindowWidth = 1500
        ds.PixelData = np.ascontiguousarray(stored[:, :, k].T).tobytes()
        path = folder / f"CT{k + 1:05d}.dcm"
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths
