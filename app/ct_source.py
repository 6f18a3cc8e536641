"""Where a CT may come from: folders under allowed roots, their DICOM series, and what to show.

The browser never names a server path freely: :class:`AllowedRoots` lists folders under a few
configured roots and resolves a path only when it lies inside one of them (symbolic links
and ``..`` resolved first), so a client cannot read anything else on the server.
:func:`list_series` lists the DICOM series in a folder for a series picker, and
:func:`describe_series` is the patient/series information shown, de-identified on request.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from app._workflow_state import WorkflowError
from app.pipeline.volume import SeriesInfo

__all__ = [
    "CT_SUFFIXES",
    "AllowedRoots",
    "BrowseEntry",
    "SeriesChoice",
    "case_id_of",
    "describe_series",
    "list_series",
]

#: Files that load as a CT (DICOM folders are listed as folders).
CT_SUFFIXES = (".zip", ".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")
_MAX_ENTRIES = 500


@dataclass(frozen=True)
class BrowseEntry:
    """One listed item: ``path`` is what to pass back (an absolute server path)."""

    name: str
    path: str
    is_dir: bool


class AllowedRoots:
    """The folders a client may browse and load a CT from.

    Parameters
    ----------
    roots : sequence of path
        Existing folders; each is resolved once (links followed).

    Raises
    ------
    WorkflowError
        If no root is given or one is not a folder.
    """

    def __init__(self, roots: Sequence[str | os.PathLike]) -> None:
        resolved = []
        for r in roots:
            p = Path(r).expanduser().resolve()
            if not p.is_dir():
                raise WorkflowError(f"allowed CT folder {r} is not a folder",
                                    "pass existing folders with --ct-root")
            resolved.append(p)
        if not resolved:
            raise WorkflowError("no allowed CT folder", "pass at least one --ct-root")
        self.roots: tuple[Path, ...] = tuple(resolved)

    def resolve(self, path: str | os.PathLike) -> Path:
        """``path`` resolved, refused unless it exists inside an allowed root."""
        text = str(path)
        if "\x00" in text:
            raise WorkflowError("the path contains a NUL character", "pick a listed entry")
        p = Path(text).expanduser()
        if not p.is_absolute():
            p = self.roots[0] / p
        p = p.resolve()
        if not any(p == r or r in p.parents for r in self.roots):
            raise WorkflowError(f"{text} is outside the allowed CT folders",
                                "pick a folder listed in the browser")
        if not p.exists():
            raise WorkflowError(f"{text} does not exist", "pick a listed entry")
        return p

    def browse(self, path: str | os.PathLike | None = None) -> list[BrowseEntry]:
        """The folders and CT files in ``path`` (the roots themselves when None)."""
        if path is None:  # each root by its name, or its full path where names repeat
            names = [r.name or str(r) for r in self.roots]
            return [BrowseEntry(n if names.count(n) == 1 else str(r), str(r), True)
                    for n, r in zip(names, self.roots, strict=True)]
        folder = self.resolve(path)
        if not folder.is_dir():
            raise WorkflowError(f"{path} is not a folder", "pick a folder to list")
        out: list[BrowseEntry] = []
        try:
            children = sorted(folder.iterdir(), key=lambda c: c.name.lower())
        except OSError as e:
            raise WorkflowError(f"{path} cannot be listed: {e.strerror}", "pick another") from e
        for child in children:
            if child.name.startswith("."):
                continue
            is_dir = child.is_dir()
            if is_dir or child.name.lower().endswith(CT_SUFFIXES):
                out.append(BrowseEntry(child.name, str(child), is_dir))
            if len(out) >= _MAX_ENTRIES:
                break
        return out

    def parent_of(self, path: str | os.PathLike) -> str | None:
        """The listing above ``path``: its parent inside a root, or None at a root."""
        p = self.resolve(path)
        if p in self.roots:
            return None
        return str(p.parent)


@dataclass(frozen=True)
class SeriesChoice:
    """One DICOM series in a folder."""

    series_uid: str
    modality: str
    description: str
    n_slices: int

    @property
    def label(self) -> str:
        return f"{self.modality} '{self.description or '-'}' ({self.n_slices} slices)"


def list_series(folder: str | os.PathLike) -> list[SeriesChoice]:
    """The image series under a DICOM folder (headers only), most slices first.

    A file (zip, NIfTI...) or a folder without DICOM images gives an empty list.
    """
    p = Path(folder)
    if not p.is_dir():
        return []
    from app.pipeline._dicom_enhanced import slice_count
    from app.pipeline._dicom_scan import scan_headers

    headers, _ = scan_headers(p)
    groups: dict[str, list] = {}
    for h in headers:
        if "Rows" in h.ds and "SeriesInstanceUID" in h.ds:
            groups.setdefault(str(h.ds.SeriesInstanceUID), []).append(h)
    out = [SeriesChoice(uid, str(hs[0].ds.get("Modality", "")),
                        str(hs[0].ds.get("SeriesDescription", "")), slice_count(hs))
           for uid, hs in groups.items()]
    return sorted(out, key=lambda s: (s.modality != "CT", -s.n_slices, s.series_uid))


def case_id_of(info: SeriesInfo, label: str = "") -> str:
    """A case id for session folders and the Review tab that names no one: ``ct-`` and 8 hex
    digits of the SHA-256 of the series' SeriesInstanceUID (the same for every load of that
    series), else of its source path, else of ``label``. File names and patient ids often hold
    the patient's name; this never does."""
    key = info.series_instance_uid or info.source_path or label or "ct"
    return "ct-" + hashlib.sha256(key.encode("utf-8")).hexdigest()[:8]


def describe_series(info: SeriesInfo, shape: tuple[int, int, int], spacing_mm: Sequence[float],
                    *, deidentify: bool) -> dict[str, str]:
    """Patient and series fields to display; names, ids and dates hidden when ``deidentify``."""
    hidden = "(hidden)"
    sp = " x ".join(f"{s:.2f}" for s in spacing_mm)
    return {
        "Patient": hidden if deidentify else (info.patient_name or "-"),
        "Patient ID": hidden if deidentify else (info.patient_id or "-"),
        "Study date": hidden if deidentify else (info.study_date or "-"),
        "Series": info.series_description or "-",
        "Modality": info.modality or "-",
        "Source": f"{info.source_format}, {info.n_files} files",
        "Size": f"{shape[0]} x {shape[1]} x {shape[2]} voxels of {sp} mm",
        "Kernel": info.convolution_kernel or "-",
        "Manufacturer": info.manufacturer or "-",
    }
