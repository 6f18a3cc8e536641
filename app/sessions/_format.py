"""The session folder format shared by the recorder and the reader: names, headers, records.

One place defines every file name, CSV header and JSON record, so that the writer and the
reader cannot drift apart. See :mod:`app.sessions` for the documented layout.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.pipeline.atomic import pid_namespace, process_start_ticks

__all__ = [
    "EM_HEADER",
    "Event",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FRAMES_HEADER",
    "PredictionRecord",
    "ROBOT_HEADER",
    "SessionError",
    "Status",
    "jsonable",
    "result_path",
    "segment_name",
    "writer_identity",
]

FORMAT_NAME = "spreg-session"
FORMAT_VERSION = 1

SESSION_JSON = "session.json"
EM_CSV = "em.csv"
ROBOT_CSV = "robot.csv"
PREDICTIONS_JSONL = "predictions.jsonl"
EVENTS_JSONL = "events.jsonl"
FRAMES_CSV = "frames.csv"
STREAM_FILES = (EM_CSV, ROBOT_CSV, PREDICTIONS_JSONL, EVENTS_JSONL, FRAMES_CSV)

# The trajectory CSV of DESIGN.md (t,x,y,z,qw,qx,qy,qz,quality) plus validity and status.
EM_HEADER = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "quality", "valid", "status")
# One row per robot state report (kind "state") or command sent (kind "command"); fields that
# a kind does not have are empty. Commands carry their target pitch/yaw in pitch_rad/yaw_rad.
ROBOT_HEADER = ("t", "kind", "insertion_mm", "roll_rad", "pitch_rad", "yaw_rad",
                "insertion_velocity_mm_s", "roll_rate_rad_s", "contact", "contact_force_n",
                "stuck", "stopped", "fault")
FRAMES_HEADER = ("index", "t", "segment", "segment_frame")

_RESERVED = {Path(n).stem for n in (SESSION_JSON, *STREAM_FILES)}
_RESULT_NAME = re.compile(r"^[a-z0-9][a-z0-9_\-]{0,63}$")


class SessionError(ValueError):
    """A folder that is not a (readable) session, or a recorder used out of its life cycle."""


class Status:
    """``session.json`` status values."""

    RECORDING = "recording"  # open, or interrupted (crash) if no recorder runs any more
    COMPLETE = "complete"
    ABORTED = "aborted"
    # never written: what a reader reports for "recording" whose writer process has ended
    INTERRUPTED = "interrupted"


def _boot_id() -> str | None:
    """This boot of the machine (Linux), or None: a process id is only unique within one."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text(encoding="ascii").strip() or None
    except OSError:
        return None


def writer_identity() -> dict:
    """Who writes a session: ``{"host", "pid", "boot_id", "pid_ns", "started"}`` of this
    process (``session.json``; ``pid_ns``: its pid namespace, ``started``: its start in clock
    ticks since boot; None where they cannot be told)."""
    ns = pid_namespace()
    return {"host": socket.gethostname(), "pid": os.getpid(), "boot_id": _boot_id(),
            "pid_ns": ns, "started": process_start_ticks(os.getpid()) if ns else None}


def segment_name(segment: int) -> str:
    """File name of video segment ``segment`` (0, 1, ...)."""
    return f"video_{segment:03d}.avi"


def result_path(folder: str | os.PathLike, name: str) -> Path:
    """``folder/<name>.json`` for a result name (lower-case letters, digits, ``_``, ``-``)."""
    if not isinstance(name, str) or not _RESULT_NAME.match(name):
        raise SessionError(f"result name must match {_RESULT_NAME.pattern}, got {name!r}")
    if name in _RESERVED:
        raise SessionError(f"result name {name!r} is reserved for a session stream")
    return Path(folder) / f"{name}.json"


def jsonable(obj: object) -> object:
    """``obj`` with numpy arrays/scalars, tuples and paths turned into JSON values.

    Non-finite floats become None (JSON has no NaN); mapping keys become strings.
    """
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in a session JSON file: {obj!r}")


def dumps_line(obj: object) -> str:
    return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False) + "\n"


def fmt_float(x: float | None) -> str:
    """Shortest round-trip text of a float; empty for None/NaN."""
    if x is None:
        return ""
    f = float(x)
    return repr(f) if math.isfinite(f) else ""


def parse_float(s: str) -> float:
    return float(s) if s else math.nan


def fmt_bool(b: bool | None) -> str:
    return "" if b is None else ("1" if b else "0")


def parse_bool(s: str) -> bool:
    if s not in ("0", "1"):
        raise ValueError(f"expected 0 or 1, got {s!r}")
    return s == "1"


@dataclass(frozen=True)
class PredictionRecord:
    """What the perception network said about one camera frame, and what the controller did.

    Attributes
    ----------
    t_s : float
        Timestamp of the frame the prediction is for (seconds, the camera's clock).
    frame_index : int
        :attr:`~app.devices.base.CameraFrame.index` of that frame.
    visible : dict[int, float]
        Airway (branch) id -> predicted visibility probability in [0, 1].
    reference_points_cam_mm : dict[int, tuple[float, float, float]]
        Airway id -> predicted reference point in the ``cam`` frame (mm), for visible airways.
    target_id : int or None
        The airway id the controller is steering to.
    steering : dict[str, float]
        The controller's output, e.g. ``pitch_rad``, ``yaw_rad``, ``insertion_velocity_mm_s``.
    extra : dict
        Anything else worth keeping (JSON values).
    """

    t_s: float
    frame_index: int
    visible: dict[int, float] = field(default_factory=dict)
    reference_points_cam_mm: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    target_id: int | None = None
    steering: dict[str, float] = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"t": self.t_s, "frame": int(self.frame_index),
                "visible": {str(int(k)): float(v) for k, v in self.visible.items()},
                "reference_points_cam_mm": {str(int(k)): [float(c) for c in v]
                                            for k, v in self.reference_points_cam_mm.items()},
                "target_id": None if self.target_id is None else int(self.target_id),
                "steering": {str(k): float(v) for k, v in self.steering.items()},
                "extra": self.extra}

    @classmethod
    def from_json(cls, d: Mapping) -> PredictionRecord:
        # the writer stores non-finite numbers as null (JSON has no NaN): read them as NaN
        return cls(t_s=_nan_if_none(d["t"]), frame_index=int(d["frame"]),
                   visible={int(k): _nan_if_none(v) for k, v in d.get("visible", {}).items()},
                   reference_points_cam_mm={
                       int(k): tuple(_nan_if_none(c) for c in v)
                       for k, v in d.get("reference_points_cam_mm", {}).items()},
                   target_id=None if d.get("target_id") is None else int(d["target_id"]),
                   steering={str(k): _nan_if_none(v) for k, v in d.get("steering", {}).items()},
                   extra=dict(d.get("extra") or {}))


@dataclass(frozen=True)
class Event:
    """Something that happened: a state change, an operator action, a warning.

    ``kind`` is a short machine-readable word (``"state"``, ``"estop"``, ``"landmark"``...),
    ``message`` a human sentence, ``data`` JSON values.
    """

    t_s: float
    kind: str
    message: str = ""
    data: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"t": self.t_s, "kind": self.kind, "message": self.message, "data": self.data}

    @classmethod
    def from_json(cls, d: Mapping) -> Event:
        return cls(t_s=_nan_if_none(d["t"]), kind=str(d["kind"]),
                   message=str(d.get("message", "")),
                   data=dict(d.get("data") or {}))


def _nan_if_none(v: object) -> float:
    return math.nan if v is None else float(v)
