"""The registration as a download: file name and bytes for each export format.

The formats and their conventions are :mod:`app.pipeline.export`'s; this module only turns
them into bytes for a browser download (nothing is written on the server).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from datetime import datetime

import numpy as np
import pydicom
from numpy.typing import NDArray

from app.pipeline import export
from app.pipeline.volume import SeriesInfo

__all__ = ["FORMATS", "PUSH_FRAMES", "ExportFile", "export_file"]

#: Download formats: name -> (file suffix, media type, what it holds).
FORMATS: dict[str, tuple[str, str, str]] = {
    "json": (".json", "application/json", "ct_T_em with frames and metadata (LPS mm)"),
    "tfm": (".tfm", "text/plain", "ITK transform holding em_T_ct (CT fixed, EM moving); in "
            "Slicer for EM data loaded from LPS files, not for a tool over OpenIGTLink"),
    "dicom-reg": (".dcm", "application/dicom", "DICOM Spatial Registration (CT FoR)"),
}

#: OpenIGTLink push: what the receiver expects (page label) -> ``em_input`` of
#: :meth:`app.workflow.Workflow.push_igtl` (None: ``ct_T_em`` as is, LPS).
PUSH_FRAMES: dict[str, str | None] = {
    "ct_T_em as is (LPS)": None,
    "3D Slicer, EM tool over OpenIGTLink": "igtl",
    "3D Slicer, EM data from files": "file",
}


@dataclass(frozen=True)
class ExportFile:
    """One download: ``filename``, ``content`` and its media type."""

    filename: str
    content: bytes
    media_type: str


def export_file(fmt: str, ct_T_em: NDArray[np.float64], ct_info: SeriesInfo,
                metadata: export.ExportMetadata, *, stem: str, created: datetime) -> ExportFile:
    """``ct_T_em`` in format ``fmt`` (a key of :data:`FORMATS`) as ``<stem><suffix>``.

    Raises
    ------
    ValueError
        An unknown format.
    app.pipeline.export.ExportError
        A matrix that is not rigid, or a DICOM REG for a CT without a Frame of Reference UID.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (choices: {', '.join(FORMATS)})")
    suffix, media, _ = FORMATS[fmt]
    if fmt == "json":
        doc = export.transform_json_dict(ct_T_em, metadata)
        content = (json.dumps(doc, indent=2) + "\n").encode()
    elif fmt == "tfm":
        content = export.itk_tfm_text(ct_T_em).encode()
    else:
        ds = export.build_dicom_registration(ct_T_em, ct_info, created=created,
                                             metadata=metadata)
        buf = io.BytesIO()
        pydicom.dcmwrite(buf, ds, enforce_file_format=True)
        content = buf.getvalue()
    return ExportFile(f"{stem}{suffix}", content, media)
