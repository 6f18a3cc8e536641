"""Files of the registration step: the trajectory and centerline CSVs in, the result JSON out.

Trajectory CSV (EM samples, ``em`` frame)::

    t,x,y,z[,qw,qx,qy,qz][,quality][,valid]

seconds, mm, and the unit quaternion of ``em_T_tip`` (scalar first; all four columns or none:
a tracker that exports positions only gives a trajectory without directions). Empty or
``nan`` cells mark a sample without a pose (a dropout); ``valid`` (0/1), when present, is the
tracker's own flag.

Centerline CSV (``ct`` frame, LPS mm), as the plan writes it::

    x,y,z,dx,dy,dz,branch_id,generation

Result JSON (``RESULT.json``, format ``spreg-registration`` version 1)::

    {"format": "spreg-registration", "version": 1,
     "ct_T_em": [[r00, r01, r02, tx], [...], [...], [0, 0, 0, 1]],   # row-major
     "from_frame": "em", "to_frame": "ct", "units": "mm", "coordinate_system": "LPS",
     "convention": "p_ct = ct_T_em @ p_em",
     "method": "da-icp", "rms_mm": ..., "inlier_fraction": ..., "confidence": "high" | "low",
     "reasons": [...], "quality": {...}, "hypotheses": [{"score_mm": ..., "ct_T_em": ...}],
     "inputs": {...}, "created": "ISO 8601 UTC", "software": "spreg X.Y.Z"}
"""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.pipeline.atomic import write_json_atomic
from app.pipeline.registration import RegistrationError, RegistrationResult
from app.pipeline.transforms import quaternion_to_matrix

__all__ = [
    "Centerline",
    "Trajectory",
    "read_centerline_csv",
    "read_trajectory_csv",
    "result_to_dict",
    "write_result_json",
]

RESULT_FORMAT = "spreg-registration"
RESULT_VERSION = 1
_TRAJ_REQUIRED = ("t", "x", "y", "z")
_TRAJ_QUATERNION = ("qw", "qx", "qy", "qz")
_CL_REQUIRED = ("x", "y", "z", "dx", "dy", "dz", "branch_id", "generation")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """EM samples: time (N,) s, positions (N, 3) ``em`` mm, quaternions (N, 4) wxyz of
    ``em_T_tip``, quality (N,) (NaN where absent), valid (N,) bool."""

    t_s: NDArray[np.float64]
    positions_em: NDArray[np.float64]
    quaternions_wxyz: NDArray[np.float64]
    quality: NDArray[np.float64]
    valid: NDArray[np.bool_]
    notes: tuple[str, ...] = ()  # what the reader did (a cut-short last row dropped)
    has_orientation: bool = True  # False: the file had no quaternion columns

    def directions_em(self) -> NDArray[np.float64] | None:
        """:meth:`tool_z_em`, or None for a trajectory of positions only."""
        return self.tool_z_em() if self.has_orientation else None

    def tool_z_em(self) -> NDArray[np.float64]:
        """(N, 3) the sensor's +z axis (distal) in ``em``; NaN rows where there is no pose."""
        out = np.full((len(self.t_s), 3), np.nan)
        for i, q in enumerate(self.quaternions_wxyz):
            n = np.linalg.norm(q)
            if np.all(np.isfinite(q)) and n > 0.5:
                out[i] = quaternion_to_matrix(q / n)[:, 2]
        return out


@dataclass(frozen=True, eq=False)
class Centerline:
    """Centerline points (K, 3) ``ct`` mm, distal unit tangents (K, 3), branch ids and
    generations (K,)."""

    points_ct: NDArray[np.float64]
    directions: NDArray[np.float64]
    branch_ids: NDArray[np.int64]
    generations: NDArray[np.int64]

    def trachea(self) -> NDArray[np.float64] | None:
        """The trachea's points (branch 0, generation 0) from its top down, or None: in file
        order unless their tangents say the file lists them from the carina up."""
        sel = (self.branch_ids == 0) & (self.generations == 0)
        if sel.sum() < 5:
            return None
        pts = self.points_ct[sel]
        if float(self.directions[sel].mean(axis=0) @ (pts[-1] - pts[0])) < 0:
            pts = pts[::-1]  # listed distal to proximal: tangents point the other way
        return pts


def _read_rows(path: Path, required: tuple[str, ...], what: str
               ) -> tuple[list[str], list[list[str]]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:  # a BOM (Excel) is fine
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise RegistrationError(f"{what} file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise RegistrationError(f"cannot read {what} file {path}: {e}") from None
    if not rows:
        raise RegistrationError(f"{path}: empty file (expected a header {','.join(required)})")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise RegistrationError(f"{path}: missing column(s) {', '.join(missing)} in the header "
                                f"{rows[0]!r} (expected {','.join(required)})")
    return header, [r for r in rows[1:] if any(cell.strip() for cell in r)]


def _number(cell: str, path: Path, line: int, column: str) -> float:
    s = cell.strip()
    if s == "" or s.lower() in ("nan", "na", "null"):
        return math.nan
    try:
        return float(s)
    except ValueError:
        raise RegistrationError(f"{path}, line {line}, column {column}: {cell!r} is not a "
                                "number") from None


def read_trajectory_csv(path: str | os.PathLike) -> Trajectory:
    """Read a trajectory CSV (see the module docstring); raises :class:`RegistrationError`."""
    path = Path(path)
    header, rows = _read_rows(path, _TRAJ_REQUIRED, "trajectory")
    cols = {name: header.index(name) for name in header}
    quats = [c for c in _TRAJ_QUATERNION if c in cols]
    if quats and len(quats) < 4:
        raise RegistrationError(f"{path}: quaternion column(s) {', '.join(quats)} without "
                                f"{', '.join(c for c in _TRAJ_QUATERNION if c not in cols)}: "
                                "give all four (qw,qx,qy,qz) or none")
    notes: list[str] = []
    if not quats:
        notes.append("no quaternion columns: the trajectory has no directions (DA-ICP by "
                     "position alone)")
    if rows and len(rows[-1]) < len(header):  # a recording cut by a crash: its last line
        notes.append(f"dropped the last row ({len(rows[-1])} of {len(header)} cells: file cut "
                     "short)")
        rows = rows[:-1]
    data = np.full((len(rows), 10), np.nan)
    names = (*_TRAJ_REQUIRED, *_TRAJ_QUATERNION, "quality", "valid")
    for n, row in enumerate(rows):
        if len(row) < len(header):
            raise RegistrationError(f"{path}, line {n + 2}: {len(row)} cells, the header has "
                                    f"{len(header)} (file cut short?)")
        for k, name in enumerate(names):
            if name in cols:
                data[n, k] = _number(row[cols[name]], path, n + 2, name)
    t = data[:, 0]
    if np.any(np.isnan(t)):
        raise RegistrationError(f"{path}, line {int(np.flatnonzero(np.isnan(t))[0]) + 2}: "
                                "every sample needs a time t")
    if np.any(np.diff(t) < 0):
        raise RegistrationError(f"{path}, line {int(np.flatnonzero(np.diff(t) < 0)[0]) + 3}: "
                                "time goes backwards (samples must be in time order)")
    valid = np.all(np.isfinite(data[:, 1:8 if quats else 4]), axis=1)
    if "valid" in cols:
        valid &= data[:, 9] == 1
    return Trajectory(t, data[:, 1:4], data[:, 4:8], data[:, 8], valid, tuple(notes),
                      has_orientation=bool(quats))


def read_centerline_csv(path: str | os.PathLike) -> Centerline:
    """Read a centerline CSV (see the module docstring); raises :class:`RegistrationError`."""
    path = Path(path)
    header, rows = _read_rows(path, _CL_REQUIRED, "centerline")
    idx = [header.index(c) for c in _CL_REQUIRED]
    data = np.empty((len(rows), len(idx)))
    for n, row in enumerate(rows):
        if len(row) < len(header):
            raise RegistrationError(f"{path}, line {n + 2}: {len(row)} cells, the header has "
                                    f"{len(header)} (file cut short?)")
        for k, i in enumerate(idx):
            data[n, k] = _number(row[i], path, n + 2, _CL_REQUIRED[k])
    bad = ~np.all(np.isfinite(data), axis=1)
    if bad.any():
        raise RegistrationError(f"{path}, line {int(np.flatnonzero(bad)[0]) + 2}: empty or "
                                "non-finite value (a centerline must be complete)")
    if len(data) < 10:
        raise RegistrationError(f"{path}: only {len(data)} centerline points (need 10 or more)")
    d = data[:, 3:6]
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(norm < 1e-6):
        raise RegistrationError(f"{path}, line {int(np.flatnonzero(norm[:, 0] < 1e-6)[0]) + 2}:"
                                " zero direction dx,dy,dz")
    return Centerline(data[:, :3], d / norm, data[:, 6].astype(np.int64),
                      data[:, 7].astype(np.int64))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def result_to_dict(result: RegistrationResult, *, inputs: dict | None = None,
                   method: str = "da-icp", software: str = "") -> dict:
    """The result JSON object (see the module docstring)."""
    q = result.quality
    return {
        "format": RESULT_FORMAT,
        "version": RESULT_VERSION,
        "ct_T_em": np.asarray(result.ct_T_em).tolist(),
        "from_frame": "em",
        "to_frame": "ct",
        "units": "mm",
        "coordinate_system": "LPS",
        "convention": "p_ct = ct_T_em @ p_em (4x4 homogeneous, row-major)",
        "method": method,
        "rms_mm": q.rms_mm if math.isfinite(q.rms_mm) else None,
        "inlier_fraction": q.inlier_fraction,
        "confidence": q.confidence,
        "reasons": list(q.reasons),
        "quality": q.as_dict(),
        "alpha": result.alpha,
        "hypotheses": [{"score_mm": s, "ct_T_em": np.asarray(t).tolist()}
                       for s, t in result.hypotheses],
        "inputs": inputs or {},
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "software": software,
    }


def write_result_json(path: str | os.PathLike, result: RegistrationResult, *,
                      trajectory_path: str | os.PathLike | None = None,
                      target_path: str | os.PathLike | None = None,
                      software: str = "") -> Path:
    """Write ``RESULT.json`` atomically; inputs are recorded with their SHA-256."""
    inputs = {}
    for key, p in (("trajectory", trajectory_path), ("target", target_path)):
        if p is not None:
            p = Path(p)
            inputs[key] = {"path": str(p), "sha256": _sha256(p) if p.is_file() else None}
    return write_json_atomic(path, result_to_dict(result, inputs=inputs, software=software),
                             indent=1)
