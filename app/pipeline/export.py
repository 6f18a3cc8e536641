"""Export of the registration result ``ct_T_em`` to navigation systems (files only).

``ct_T_em`` is a rigid (4, 4) float64 matrix that maps points from the EM tracker's
field-generator frame ``em`` into the CT's DICOM patient frame ``ct`` (LPS, mm):
``p_ct = ct_T_em @ p_em`` (column vectors, homogeneous coordinates). Every format below says
which matrix it stores and why; each has a writer and a reader that returns ``ct_T_em`` again.

Formats
-------
``json`` (:func:`write_transform_json`)
    ``ct_T_em`` itself, row-major, with ``from_frame`` ``em``, ``to_frame`` ``ct``, units
    ``mm``, coordinate system ``LPS``, the convention string and optional metadata.

``tfm`` (:func:`write_itk_tfm`): ITK text transform, ``AffineTransform_double_3_3``.
    Rule 1 (ITK; Slicer developer guide, "Transforms > Transform files",
    https://slicer.readthedocs.io/en/latest/developer_guide/modules/transforms.html): an ITK
    file holds the *resampling* transform, which maps points of the fixed space to the moving
    space, in LPS.
    Rule 2 (same page): Slicer reads a linear ``.tfm`` as LPS and takes it as the inverse of
    the node's "to parent" (modeling) transform. With ``F = diag(-1, -1, 1, 1)`` (``p_RAS =
    F @ p_LPS``, ``F = F^-1``), a file matrix ``M`` becomes ``ToParent_RAS = F @ inv(M) @ F``.

    What we need in Slicer: EM data loaded from an LPS file are held as ``F @ p_em``; under the
    transform they must land on ``F @ p_ct = (F @ ct_T_em @ F) @ (F @ p_em)``, so
    ``ToParent_RAS = F @ ct_T_em @ F``, hence ``inv(M) = ct_T_em`` and **the file holds
    em_T_ct** = ``inv(ct_T_em)``. This is the ITK registration convention with the CT as the
    fixed image and the tracker as the moving one: ``sitk.ReadTransform(path).TransformPoint(
    p_ct)`` returns ``p_em``, and resampling an EM-space image with it yields it on the CT grid.

``slicer-ras`` (:func:`write_slicer_matrix`): the RAS "to parent" matrix, as text to paste.
    Sixteen numbers, four rows, nothing else: Slicer's Transforms module "Paste" button
    (``qSlicerTransformsModuleWidget::pasteTransform``) parses the clipboard with
    ``vtkAddonMathUtilities::FromString`` into the node's "to parent" matrix and refuses any
    non-numeric token, so the file carries no header (its frames are stated here and by the
    CLI). Which matrix depends on how the EM data reach Slicer (``em_input``, required):

    * ``"file"``: EM points loaded from LPS files (markups ``.mrk.json`` / ``.fcsv`` with
      coordinate system LPS, models), which Slicer flips into RAS: ``F @ ct_T_em @ F``, the
      same node Slicer makes of the ``.tfm``;
    * ``"igtl"``: EM poses streamed over OpenIGTLink (PLUS ``ToolToReference``), whose numbers
      Slicer uses unchanged as RAS (SlicerIGT's ``ReferenceToRas`` pattern): ``F @ ct_T_em``.

    Putting a live tool under the ``"file"`` matrix (or the ``.tfm``) misplaces it by a 180 deg
    turn about the tracker's z axis; the two variants are not interchangeable.

``dicom-reg`` (:func:`write_dicom_registration`): DICOM Spatial Registration (SOP class
    1.2.840.10008.5.1.4.1.1.66.1, modality REG). PS3.3 C.20.2 (Spatial Registration Module,
    https://dicom.nema.org/medical/dicom/current/output/chtml/part03/sect_C.20.2.html): each
    Registration Sequence item registers the Frame of Reference it names (the source RCS) to
    the Registered RCS that the instance's own Frame of Reference UID establishes, with
    ``p_registered = M @ p_source`` (Eq. C.20.2-1, ``A_M_B`` maps B into A). So the instance's
    Frame of Reference is the CT's, item 1 is the CT's own frame with the identity, item 2 is
    a Frame of Reference UID for the tracker space with ``M = ct_T_em`` (16 values row-major,
    type RIGID). Without the CT's
    Frame of Reference UID (NRRD, NIfTI, MHA inputs) the writer refuses: a REG whose "CT" UID
    was invented here matches no image in any archive, and a consumer would trust it silently.
    The Registration Type Code Sequence (type 2) is left empty rather than guessed.

All writes are atomic (:mod:`app.pipeline.atomic`): a failed write leaves any earlier file as
it was and no partial file. Nothing here reads a clock: creation times come from the caller.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from dataclasses import asdict, dataclass, fields
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pydicom
from numpy.typing import ArrayLike, NDArray
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid
from pydicom.valuerep import DSfloat

from app import __version__
from app.pipeline.atomic import write_bytes_atomic, write_text_atomic
from app.pipeline.volume import SeriesInfo

__all__ = [
    "CONVENTION",
    "LPS_TO_RAS",
    "SPATIAL_REGISTRATION_STORAGE",
    "DicomRegistration",
    "ExportError",
    "ExportMetadata",
    "ExportedTransform",
    "build_dicom_registration",
    "check_ct_T_em",
    "ct_T_em_from_slicer_to_parent_ras",
    "itk_tfm_text",
    "read_dicom_registration",
    "read_itk_tfm",
    "read_registration_result",
    "read_slicer_matrix",
    "read_transform_json",
    "slicer_to_parent_ras",
    "transform_json_dict",
    "write_dicom_registration",
    "write_itk_tfm",
    "write_slicer_matrix",
    "write_transform_json",
]

CONVENTION = "p_ct = ct_T_em @ p_em"
#: ``p_RAS = LPS_TO_RAS @ p_LPS``; its own inverse.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
SPATIAL_REGISTRATION_STORAGE = "1.2.840.10008.5.1.4.1.1.66.1"
EmInput = Literal["file", "igtl"]

_FORMAT = "spreg-transform"
_FORMAT_VERSION = 1
_TFM_HEADER = "#Insight Transform File V1.0"
_TFM_TYPES = ("AffineTransform_double_3_3", "AffineTransform_float_3_3",
              "MatrixOffsetTransformBase_double_3_3", "MatrixOffsetTransformBase_float_3_3")
_FRAME_FIELDS = {"from_frame": "em", "to_frame": "ct", "units": "mm", "coordinate_system": "LPS"}
_RIGID_ATOL = 1e-5  # |R^T R - I| and the last row; Slicer copies matrices with 6 digits
_NUMBER_SPLIT = re.compile(r"[\s,;:\[\]]+")  # the separators Slicer's matrix paste accepts


class ExportError(ValueError):
    """A transform, file or field that cannot be exported or read back."""


@dataclass(frozen=True)
class ExportMetadata:
    """What travels with ``ct_T_em`` (JSON ``metadata``; the DICOM writer uses the UIDs).

    Attributes
    ----------
    rms_mm : float, optional
        Registration RMS residual (mm).
    confidence : float or str, optional
        The registration's confidence as it reported it.
    ct_series_instance_uid, ct_study_instance_uid, ct_frame_of_reference_uid : str
        The CT the ``ct`` frame belongs to ("" where unknown).
    em_frame_of_reference_uid : str
        DICOM Frame of Reference UID given to the tracker space ("" where none).
    created : str
        ISO 8601 time of the registration or export, supplied by the caller.
    software_version : str
        The workstation's version.
    """

    rms_mm: float | None = None
    confidence: float | str | None = None
    ct_series_instance_uid: str = ""
    ct_study_instance_uid: str = ""
    ct_frame_of_reference_uid: str = ""
    em_frame_of_reference_uid: str = ""
    created: str = ""
    software_version: str = __version__

    def __post_init__(self) -> None:
        if self.rms_mm is not None and not (math.isfinite(self.rms_mm) and self.rms_mm >= 0):
            raise ExportError(f"metadata rms_mm must be finite and >= 0, got {self.rms_mm!r}")
        c = self.confidence
        if isinstance(c, bool) or not (c is None or isinstance(c, str | int | float)):
            raise ExportError(f"metadata confidence must be a number or text, got {c!r}")
        if isinstance(c, int | float) and not math.isfinite(c):
            raise ExportError(f"metadata confidence must be finite, got {c!r}")

    def to_dict(self) -> dict[str, Any]:
        """The fields that are set (not None, not empty)."""
        return {k: v for k, v in asdict(self).items() if v is not None and v != ""}

    @classmethod
    def from_dict(cls, data: object, where: str = "metadata") -> ExportMetadata:
        """Build from a mapping, refusing unknown keys and wrong types (named in the error)."""
        if not isinstance(data, dict):
            raise ExportError(f"{where} must be an object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ExportError(f"{where} has unknown keys {unknown} (known: {sorted(known)})")
        for key in known - {"rms_mm", "confidence"}:
            if key in data and not isinstance(data[key], str):
                raise ExportError(f"{where}.{key} must be text, got {data[key]!r}")
        rms = data.get("rms_mm")
        if rms is not None and (isinstance(rms, bool) or not isinstance(rms, int | float)):
            raise ExportError(f"{where}.rms_mm must be a number, got {rms!r}")
        return cls(**{k: (float(v) if k == "rms_mm" and v is not None else v)
                      for k, v in data.items()})


@dataclass(frozen=True, eq=False)
class ExportedTransform:
    """A transform read back: ``ct_T_em`` (4, 4) float64, LPS mm, and its metadata."""

    ct_T_em: NDArray[np.float64]
    metadata: ExportMetadata


# ------------------------------------------------------------------------------ validation
def check_ct_T_em(matrix: ArrayLike, where: str = "ct_T_em", *,
                  atol: float = _RIGID_ATOL) -> NDArray[np.float64]:
    """Return ``matrix`` as a rigid (4, 4) float64 copy with the last row exactly [0, 0, 0, 1].

    Parameters
    ----------
    matrix : (4, 4) array_like
        A homogeneous transform (mm).
    where : str
        Names the matrix (a file, a field) in error messages.
    atol : float
        Tolerance on ``|R^T R - I|`` and on the last row.

    Raises
    ------
    ExportError
        If the shape is not (4, 4), a value is not a finite number, the last row is not
        [0, 0, 0, 1], or the 3x3 block is not orthonormal with determinant +1 (a reflection,
        a scale or a shear is not a rigid registration).
    """
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ExportError(f"{where} must be a 4x4 matrix of numbers: {exc}") from exc
    if m.shape != (4, 4):
        raise ExportError(f"{where} must have shape (4, 4), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ExportError(f"{where} has non-finite values (NaN or inf)")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=atol):
        raise ExportError(f"{where} last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    ortho = float(np.abs(r.T @ r - np.eye(3)).max())
    if ortho > atol:
        raise ExportError(f"{where} rotation block is not orthonormal (max |R^T R - I| = "
                          f"{ortho:.3g} > {atol:g}): not a rigid transform")
    det = float(np.linalg.det(r))
    if det < 0:
        raise ExportError(f"{where} rotation block has determinant {det:.6g}: a reflection, "
                          "not a rotation")
    m[3] = [0.0, 0.0, 0.0, 1.0]
    return m


def _invert(a_T_b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exact rigid inverse ``b_T_a`` (transposed rotation)."""
    inv = np.eye(4)
    inv[:3, :3] = a_T_b[:3, :3].T
    inv[:3, 3] = -a_T_b[:3, :3].T @ a_T_b[:3, 3]
    return inv


def _refuse_existing(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists (use --overwrite to replace it)")


def _num(v: float) -> str:
    """Shortest text that reads back as the same float64."""
    return repr(float(v))


# ------------------------------------------------------------------------------ JSON
def transform_json_dict(ct_T_em: ArrayLike, metadata: ExportMetadata | None = None
                        ) -> dict[str, Any]:
    """The JSON document for ``ct_T_em`` (see the module docstring)."""
    m = check_ct_T_em(ct_T_em)
    doc: dict[str, Any] = {
        "format": _FORMAT, "format_version": _FORMAT_VERSION, "name": "ct_T_em",
        "from_frame": "em", "to_frame": "ct", "units": "mm", "coordinate_system": "LPS",
        "convention": CONVENTION, "matrix_layout": "row-major",
        "matrix": m.tolist(),
    }
    if metadata is not None:
        doc["metadata"] = metadata.to_dict()
    return doc


def write_transform_json(path: str | os.PathLike, ct_T_em: ArrayLike,
                         metadata: ExportMetadata | None = None, *,
                         overwrite: bool = False) -> Path:
    """Write ``ct_T_em`` as JSON (atomically); return the path."""
    p = Path(path)
    doc = transform_json_dict(ct_T_em, metadata)
    _refuse_existing(p, overwrite)
    return write_text_atomic(p, json.dumps(doc, indent=2) + "\n")


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ExportError(f"cannot read {path}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise ExportError(f"{path} is not JSON: {exc}") from exc


def _from_json_doc(doc: object, where: str) -> ExportedTransform:
    if not isinstance(doc, dict):
        raise ExportError(f"{where} must hold a JSON object")
    for key, want in _FRAME_FIELDS.items():
        if doc.get(key) != want:
            raise ExportError(f"{where}: {key} must be {want!r}, got {doc.get(key)!r}")
    if doc.get("format_version", _FORMAT_VERSION) != _FORMAT_VERSION:
        raise ExportError(f"{where}: format_version {doc.get('format_version')!r} is not "
                          f"{_FORMAT_VERSION}")
    for key, want in (("format", _FORMAT), ("name", "ct_T_em"), ("matrix_layout", "row-major")):
        if key in doc and doc[key] != want:  # e.g. a column-major copy would read transposed
            raise ExportError(f"{where}: {key} must be {want!r}, got {doc[key]!r}")
    if "matrix" not in doc:
        raise ExportError(f"{where} has no 'matrix'")
    m = check_ct_T_em(doc["matrix"], f"{where} matrix")
    meta = ExportMetadata.from_dict(doc.get("metadata", {}), f"{where} metadata")
    return ExportedTransform(m, meta)


def read_transform_json(path: str | os.PathLike) -> ExportedTransform:
    """Read and validate a file written by :func:`write_transform_json`.

    Raises
    ------
    ExportError
        If the file is not JSON, a frame, unit or coordinate-system field differs from
        em / ct / mm / LPS, the matrix is not rigid, or the metadata has unknown keys.
    """
    p = Path(path)
    return _from_json_doc(_load_json(p), str(p))


def read_registration_result(path: str | os.PathLike) -> ExportedTransform:
    """Read a registration result: ``{"ct_T_em": 4x4 row-major, "rms_mm": .., ...}``.

    Keys other than ``ct_T_em`` that :class:`ExportMetadata` knows are kept as metadata; other
    keys are ignored, except frame, unit and coordinate-system fields, which must say em / ct /
    mm / LPS where present. A file written by :func:`write_transform_json` is accepted too.
    """
    p = Path(path)
    doc = _load_json(p)
    if isinstance(doc, dict) and "matrix" in doc and "ct_T_em" not in doc:
        return _from_json_doc(doc, str(p))
    if not isinstance(doc, dict) or "ct_T_em" not in doc:
        raise ExportError(f"{p} has no 'ct_T_em' (a 4x4 row-major matrix)")
    for key, want in _FRAME_FIELDS.items():  # checked where the result states them
        if key in doc and doc[key] != want:
            raise ExportError(f"{p}: {key} must be {want!r}, got {doc[key]!r}")
    m = check_ct_T_em(doc["ct_T_em"], f"{p} ct_T_em")
    known = {f.name for f in fields(ExportMetadata)}
    meta = ExportMetadata.from_dict({k: v for k, v in doc.items() if k in known}, str(p))
    return ExportedTransform(m, meta)


# ------------------------------------------------------------------------------ ITK .tfm
def itk_tfm_text(ct_T_em: ArrayLike) -> str:
    """ITK text transform holding ``em_T_ct`` (fixed = CT, moving = EM; LPS mm).

    ``Parameters`` are the 3x3 matrix row by row then the translation; ``FixedParameters`` is
    the centre of rotation, 0 0 0 (folded into the translation).
    """
    em_T_ct = _invert(check_ct_T_em(ct_T_em))
    params = [*em_T_ct[:3, :3].ravel(), *em_T_ct[:3, 3]]
    return (f"{_TFM_HEADER}\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
            f"Parameters: {' '.join(_num(v) for v in params)}\nFixedParameters: 0 0 0\n")


def write_itk_tfm(path: str | os.PathLike, ct_T_em: ArrayLike, *,
                  overwrite: bool = False) -> Path:
    """Write the ``.tfm`` of :func:`itk_tfm_text` atomically; return the path."""
    p = Path(path)
    text = itk_tfm_text(ct_T_em)
    _refuse_existing(p, overwrite)
    return write_text_atomic(p, text)


def _floats(text: str, where: str, n: int) -> NDArray[np.float64]:
    try:
        values = np.array([float(t) for t in text.split()], dtype=np.float64)
    except ValueError as exc:
        raise ExportError(f"{where}: not a list of numbers ({exc})") from exc
    if values.shape != (n,):
        raise ExportError(f"{where}: expected {n} numbers, got {values.size}")
    return values


def read_itk_tfm(path: str | os.PathLike) -> NDArray[np.float64]:
    """Read a one-transform ITK text file (ours, Slicer's, SimpleITK's) and return ``ct_T_em``.

    The file's matrix is taken as ``em_T_ct`` (module docstring). An ITK affine maps
    ``x -> A (x - c) + c + t`` with centre ``c`` (``FixedParameters``), so its 4x4 has offset
    ``t + c - A c``.

    Raises
    ------
    ExportError
        If the header is missing, the file holds no or several transforms, the type is neither
        an affine/matrix-offset 3-D transform nor another 3-D transform ITK can read, or the
        matrix is not rigid.
    """
    p = Path(path)
    try:
        lines = [ln.strip() for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ExportError(f"cannot read {p}: {exc}") from exc
    if not lines or not lines[0].startswith("#Insight Transform File"):
        raise ExportError(f"{p} is not an ITK text transform (no '{_TFM_HEADER}' header)")
    entries: list[dict[str, str]] = []
    for ln in lines[1:]:
        if ln.startswith("#"):
            continue
        key, sep, value = ln.partition(":")
        if not sep:
            raise ExportError(f"{p}: unexpected line {ln!r}")
        if key == "Transform":
            entries.append({})
        if not entries:
            raise ExportError(f"{p}: {key!r} before any 'Transform:' line")
        entries[-1][key.strip()] = value.strip()
    if len(entries) != 1:
        raise ExportError(f"{p} holds {len(entries)} transforms; expected exactly one")
    entry = entries[0]
    kind = entry.get("Transform", "")
    if kind not in _TFM_TYPES:  # e.g. SimpleITK's Euler3D or VersorRigid3D: ITK reads it
        return _invert(check_ct_T_em(_itk_matrix(p, kind), f"{p} matrix (em_T_ct)"))
    params = _floats(entry.get("Parameters", ""), f"{p} Parameters", 12)
    centre = _floats(entry.get("FixedParameters", "0 0 0"), f"{p} FixedParameters", 3)
    em_T_ct = np.eye(4)
    em_T_ct[:3, :3] = params[:9].reshape(3, 3)
    em_T_ct[:3, 3] = params[9:] + centre - em_T_ct[:3, :3] @ centre
    return _invert(check_ct_T_em(em_T_ct, f"{p} matrix (em_T_ct)"))


def _itk_matrix(p: Path, kind: str) -> NDArray[np.float64]:
    """The 4x4 of a 3-D transform of another ITK type (``Euler3DTransform``,
    ``VersorRigid3DTransform``, ``Similarity3DTransform``...), read by SimpleITK and sampled
    at the origin and the unit points (exact for any affine transform)."""
    import SimpleITK as sitk

    try:
        t = sitk.ReadTransform(str(p))
        o = np.array(t.TransformPoint((0.0, 0.0, 0.0)))
        axes = [np.array(t.TransformPoint(tuple(e))) - o for e in np.eye(3)]
    except (RuntimeError, TypeError) as exc:
        raise ExportError(f"{p}: transform type {kind!r} cannot be read ({exc}); supported: "
                          f"{', '.join(_TFM_TYPES)} and ITK's 3-D rigid types") from exc
    m = np.eye(4)
    m[:3, :3] = np.stack(axes, axis=1)
    m[:3, 3] = o
    return m


# ------------------------------------------------------------------------------ Slicer RAS
def _check_em_input(em_input: str) -> None:
    if em_input not in ("file", "igtl"):
        raise ExportError(f"em_input must be 'file' (EM data loaded from LPS files) or 'igtl' "
                          f"(EM poses streamed over OpenIGTLink), got {em_input!r}")


def slicer_to_parent_ras(ct_T_em: ArrayLike, *, em_input: EmInput) -> NDArray[np.float64]:
    """Slicer's "to parent" matrix (RAS) for a transform node whose children are EM data.

    ``em_input="file"``: ``F @ ct_T_em @ F``; ``em_input="igtl"``: ``F @ ct_T_em``, with
    ``F = diag(-1, -1, 1, 1)`` (derivation in the module docstring).

    Examples
    --------
    >>> import numpy as np
    >>> ct_T_em = np.eye(4); ct_T_em[:3, 3] = [10.0, 20.0, 30.0]
    >>> slicer_to_parent_ras(ct_T_em, em_input="file")[:3, 3].tolist()
    [-10.0, -20.0, 30.0]
    """
    _check_em_input(em_input)
    m = LPS_TO_RAS @ check_ct_T_em(ct_T_em)
    return m @ LPS_TO_RAS if em_input == "file" else m


def ct_T_em_from_slicer_to_parent_ras(to_parent_ras: ArrayLike, *, em_input: EmInput
                                      ) -> NDArray[np.float64]:
    """Inverse of :func:`slicer_to_parent_ras` (``F`` is its own inverse)."""
    _check_em_input(em_input)
    m = LPS_TO_RAS @ check_ct_T_em(to_parent_ras, "to_parent_ras")
    return m @ LPS_TO_RAS if em_input == "file" else m


def write_slicer_matrix(path: str | os.PathLike, ct_T_em: ArrayLike, *, em_input: EmInput,
                        overwrite: bool = False) -> Path:
    """Write the RAS "to parent" matrix as four lines of four numbers (pasteable in Slicer)."""
    p = Path(path)
    m = slicer_to_parent_ras(ct_T_em, em_input=em_input)
    _refuse_existing(p, overwrite)
    return write_text_atomic(p, "".join(" ".join(_num(v) for v in row) + "\n" for row in m))


def read_slicer_matrix(path: str | os.PathLike, *, em_input: EmInput) -> NDArray[np.float64]:
    """Read 16 numbers (ours, or copied from Slicer's Transforms module) back to ``ct_T_em``.

    Numbers may be separated by white space, commas, semicolons, colons or brackets, as
    Slicer's own paste accepts.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ExportError(f"cannot read {p}: {exc}") from exc
    tokens = [t for t in _NUMBER_SPLIT.split(text) if t]
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise ExportError(f"{p} must hold only 16 numbers: {exc}") from exc
    if len(values) != 16:
        raise ExportError(f"{p} must hold 16 numbers (a 4x4 matrix), got {len(values)}")
    return ct_T_em_from_slicer_to_parent_ras(np.reshape(values, (4, 4)), em_input=em_input)


# ------------------------------------------------------------------------------ DICOM REG
@dataclass(frozen=True, eq=False)
class DicomRegistration:
    """What a Spatial Registration file says of ``ct_T_em`` (read back).

    ``ct_T_em`` maps the tracker frame (``em_frame_of_reference_uid``) into the Registered RCS,
    the CT's frame (``ct_frame_of_reference_uid``), LPS mm.
    """

    ct_T_em: NDArray[np.float64]
    ct_frame_of_reference_uid: str
    em_frame_of_reference_uid: str
    sop_instance_uid: str
    study_instance_uid: str
    series_instance_uid: str


def _matrix_item(matrix: NDArray[np.float64], comment: str) -> Dataset:
    m_item = Dataset()
    m_item.FrameOfReferenceTransformationMatrixType = "RIGID"
    # DS holds at most 16 characters: about 1e-14 relative on rotations, 1e-11 mm on offsets
    m_item.FrameOfReferenceTransformationMatrix = [DSfloat(float(v), auto_format=True)
                                                   for v in matrix.ravel()]
    reg = Dataset()
    reg.FrameOfReferenceTransformationComment = comment
    reg.RegistrationTypeCodeSequence = Sequence([])
    reg.MatrixSequence = Sequence([m_item])
    return reg


def build_dicom_registration(ct_T_em: ArrayLike, ct: SeriesInfo, *, created: datetime,
                             metadata: ExportMetadata | None = None,
                             em_frame_of_reference_uid: str | None = None) -> Dataset:
    """A Spatial Registration data set (with file meta) registering ``em`` to the CT.

    Parameters
    ----------
    ct_T_em : (4, 4) array_like
        Rigid, LPS mm; written as the tracker item's matrix.
    ct : SeriesInfo
        The CT: its Frame of Reference UID is required; study, series and patient are used
        where known (a new study UID otherwise).
    created : datetime
        Content and instance creation date/time.
    metadata : ExportMetadata, optional
        RMS and confidence go into the tracker item's comment.
    em_frame_of_reference_uid : str, optional
        The tracker space's Frame of Reference UID (e.g. kept for a session); new if None.

    Raises
    ------
    ExportError
        If ``ct`` has no Frame of Reference UID, or the matrix is not rigid.
    """
    m = check_ct_T_em(ct_T_em)
    ct_for = ct.frame_of_reference_uid
    if not ct_for:
        raise ExportError(f"the CT {ct.source_path!r} ({ct.source_format}) has no DICOM Frame "
                          "of Reference UID, so a DICOM registration could not be matched to "
                          "it; load the CT from its DICOM series, or export json / tfm")
    em_for = em_frame_of_reference_uid or generate_uid()
    if em_for == ct_for:
        raise ExportError("the tracker Frame of Reference UID must differ from the CT's")
    sop_uid = generate_uid()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = SPATIAL_REGISTRATION_STORAGE
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SpecificCharacterSet = "ISO_IR 192"
    ds.SOPClassUID = SPATIAL_REGISTRATION_STORAGE
    ds.SOPInstanceUID = sop_uid
    day, time = created.strftime("%Y%m%d"), created.strftime("%H%M%S.%f")
    ds.InstanceCreationDate, ds.InstanceCreationTime = day, time
    ds.PatientName, ds.PatientID = ct.patient_name, ct.patient_id
    ds.PatientBirthDate, ds.PatientSex = "", ""
    ds.StudyInstanceUID = ct.study_instance_uid or generate_uid()
    ds.StudyDate = ct.study_date or day
    ds.StudyTime, ds.ReferringPhysicianName, ds.StudyID, ds.AccessionNumber = "", "", "", ""
    ds.Modality = "REG"
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 900
    ds.SeriesDate, ds.SeriesTime = day, time
    ds.SeriesDescription = "SpReg CT-to-EM registration"
    ds.FrameOfReferenceUID = ct_for  # the Registered RCS: points map into the CT's frame
    ds.PositionReferenceIndicator = ""
    ds.Manufacturer = "SpReg"
    ds.SoftwareVersions = (metadata.software_version if metadata else __version__)
    ds.ContentDate, ds.ContentTime = day, time
    ds.InstanceNumber = 1
    ds.ContentLabel = "CT_T_EM"
    ds.ContentDescription = "EM tracker space registered to the CT (p_ct = M p_em, LPS mm)"
    ds.ContentCreatorName = ""
    note = ["SpReg ct_T_em, LPS mm"]  # an LO: at most 64 characters
    if metadata is not None and metadata.rms_mm is not None:
        note.append(f"RMS {metadata.rms_mm:.3f} mm")
    if metadata is not None and metadata.confidence is not None:
        note.append(f"confidence {metadata.confidence}")
    ct_item = Dataset()
    ct_item.FrameOfReferenceUID = ct_for
    ct_item.MatrixRegistrationSequence = Sequence([_matrix_item(np.eye(4), "CT: identity")])
    em_item = Dataset()
    em_item.FrameOfReferenceUID = em_for
    em_item.MatrixRegistrationSequence = Sequence([_matrix_item(m, "; ".join(note)[:64])])
    ds.RegistrationSequence = Sequence([ct_item, em_item])
    return ds


def write_dicom_registration(path: str | os.PathLike, ct_T_em: ArrayLike, ct: SeriesInfo, *,
                             created: datetime, metadata: ExportMetadata | None = None,
                             em_frame_of_reference_uid: str | None = None,
                             overwrite: bool = False) -> Path:
    """Write :func:`build_dicom_registration`'s data set (explicit VR little endian)."""
    p = Path(path)
    ds = build_dicom_registration(ct_T_em, ct, created=created, metadata=metadata,
                                  em_frame_of_reference_uid=em_frame_of_reference_uid)
    _refuse_existing(p, overwrite)
    buf = io.BytesIO()
    pydicom.dcmwrite(buf, ds, enforce_file_format=True)
    return write_bytes_atomic(p, buf.getvalue())


def read_dicom_registration(path: str | os.PathLike) -> DicomRegistration:
    """Read a Spatial Registration with one rigid item besides the Registered RCS's own.

    Raises
    ------
    ExportError
        If the file is not a Spatial Registration, has no Registration Sequence, or not
        exactly one item for another Frame of Reference, or its matrix is not rigid.
    """
    p = Path(path)
    try:
        ds = pydicom.dcmread(p)
    except Exception as exc:  # pydicom raises several types for bad files
        raise ExportError(f"cannot read {p} as DICOM: {exc}") from exc
    if ds.get("SOPClassUID") != SPATIAL_REGISTRATION_STORAGE:
        raise ExportError(f"{p} is not a Spatial Registration (SOP class "
                          f"{ds.get('SOPClassUID')!r})")
    registered = str(ds.get("FrameOfReferenceUID", ""))
    others = [it for it in ds.get("RegistrationSequence", [])
              if str(it.get("FrameOfReferenceUID", "")) != registered]
    if len(others) != 1:
        raise ExportError(f"{p}: expected one registration item besides the Registered RCS "
                          f"{registered!r}, got {len(others)}")
    item = others[0]
    where = f"{p} RegistrationSequence item for {item.FrameOfReferenceUID}"
    try:
        matrices = item.MatrixRegistrationSequence[0].MatrixSequence
    except (AttributeError, IndexError) as exc:
        raise ExportError(f"{where}: no Matrix Sequence ({exc})") from exc
    if len(matrices) != 1:  # a product of several (Eq. C.20.2-2) is not ours to guess
        raise ExportError(f"{where}: {len(matrices)} matrices; only one is read")
    try:
        total = np.reshape([float(v) for v in matrices[0].FrameOfReferenceTransformationMatrix],
                           (4, 4))
    except (AttributeError, ValueError) as exc:
        raise ExportError(f"{where}: no readable 4x4 matrix ({exc})") from exc
    return DicomRegistration(
        ct_T_em=check_ct_T_em(total, where), ct_frame_of_reference_uid=registered,
        em_frame_of_reference_uid=str(item.FrameOfReferenceUID),
        sop_instance_uid=str(ds.SOPInstanceUID), study_instance_uid=str(ds.StudyInstanceUID),
        series_instance_uid=str(ds.SeriesInstanceUID))
