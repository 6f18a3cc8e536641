"""Read a session folder back: :func:`load_session` gives a :class:`Session` of arrays.

A session that was still being written, or whose recorder was killed, reads fine: a cut last
line of a stream (or trailing NUL bytes, as a power loss may leave) is dropped, and frames
listed in ``frames.csv`` that never reached the video are left out; each such repair is a
sentence in :attr:`Session.notes`. Anything else that is malformed is an error naming the file
and line.

A session whose ``session.json`` still says ``recording`` although its writer, a process on
this host, has ended is reported as ``interrupted`` (:func:`session_status`); the folder is not
changed.
"""

from __future__ import annotations

import csv
import json
import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.devices.base import CameraFrame, RobotCommand, RobotState, TrackerSample
from app.pipeline.atomic import pid_namespace, process_runs, process_start_ticks
from app.pipeline.transforms import quaternion_to_matrix
from app.sessions import _format as F
from app.sessions._format import Event, PredictionRecord, SessionError, Status
from app.sessions._video import SegmentedVideoReader

__all__ = ["EmTrack", "FrameIndex", "RobotLog", "Session", "SummaryFigures", "finite_number",
           "load_session", "read_session_json", "session_status", "summary_figures"]


@dataclass(frozen=True, eq=False)
class EmTrack:
    """The EM samples of a session, oldest first (N samples).

    Attributes
    ----------
    t_s : (N,) float64
        Source timestamps (s).
    position_mm : (N, 3) float64
        Tip sensor position in ``em`` (mm); NaN where not valid.
    quaternion_wxyz : (N, 4) float64
        Rotation of ``em_T_tip``; NaN where not valid.
    quality : (N,) float64
        Source quality in [0, 1]; NaN where the source has none.
    valid : (N,) bool
    status : (N,) str
        :class:`~app.devices.base.TrackerStatus` values.
    """

    t_s: NDArray[np.float64]
    position_mm: NDArray[np.float64]
    quaternion_wxyz: NDArray[np.float64]
    quality: NDArray[np.float64]
    valid: NDArray[np.bool_]
    status: NDArray[np.str_]

    def __len__(self) -> int:
        return len(self.t_s)

    def em_T_tip(self) -> NDArray[np.float64]:
        """(N, 4, 4) poses ``em_T_tip`` (mm); all NaN for samples that are not valid."""
        out = np.full((len(self), 4, 4), np.nan)
        v = self.valid
        if v.any():
            out[v] = np.eye(4)
            out[v, :3, :3] = quaternion_to_matrix(self.quaternion_wxyz[v]).reshape(-1, 3, 3)
            out[v, :3, 3] = self.position_mm[v]
        return out

    def samples(self) -> list[TrackerSample]:
        """The samples as :class:`~app.devices.base.TrackerSample` objects."""
        poses = self.em_T_tip()
        return [TrackerSample(float(t), poses[i] if ok else None, bool(ok), str(st), float(q))
                for i, (t, ok, st, q) in enumerate(zip(self.t_s, self.valid, self.status,
                                                       self.quality, strict=True))]


@dataclass(frozen=True, eq=False)
class RobotLog:
    """robot.csv as columns (N rows, ``kind`` ``"state"`` or ``"command"``; NaN/False where a
    kind has no such field). Angles in radians, lengths in mm, forces in newtons."""

    kind: NDArray[np.str_]
    t_s: NDArray[np.float64]
    insertion_mm: NDArray[np.float64]
    roll_rad: NDArray[np.float64]
    pitch_rad: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]
    insertion_velocity_mm_s: NDArray[np.float64]
    roll_rate_rad_s: NDArray[np.float64]
    contact: NDArray[np.bool_]
    contact_force_n: NDArray[np.float64]
    stuck: NDArray[np.bool_]
    stopped: NDArray[np.bool_]
    fault: tuple[str | None, ...]

    def __len__(self) -> int:
        return len(self.t_s)

    def states(self) -> list[RobotState]:
        return [RobotState(float(self.t_s[i]), float(self.insertion_mm[i]),
                           float(self.roll_rad[i]), float(self.pitch_rad[i]),
                           float(self.yaw_rad[i]), bool(self.contact[i]),
                           float(self.contact_force_n[i]), bool(self.stuck[i]),
                           bool(self.stopped[i]), self.fault[i])
                for i in np.flatnonzero(self.kind == "state")]

    def commands(self) -> list[tuple[float, RobotCommand]]:
        """(t_s, command) pairs in the order they were sent."""
        return [(float(self.t_s[i]),
                 RobotCommand(float(self.insertion_velocity_mm_s[i]),
                              float(self.roll_rate_rad_s[i]), float(self.pitch_rad[i]),
                              float(self.yaw_rad[i])))
                for i in np.flatnonzero(self.kind == "command")]


@dataclass(frozen=True, eq=False)
class FrameIndex:
    """frames.csv: the camera frame ``index`` and time ``t_s`` of each recorded frame, and where
    it lies in the video (``segment`` file number, ``position`` in that file)."""

    index: NDArray[np.int64]
    t_s: NDArray[np.float64]
    segment: NDArray[np.int64]
    position: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.t_s)

    def _take(self, keep: NDArray[np.bool_]) -> FrameIndex:
        return FrameIndex(self.index[keep], self.t_s[keep], self.segment[keep],
                          self.position[keep])


@dataclass(eq=False)
class Session:
    """A recorded session read back (see :func:`load_session`).

    ``frame(k)`` and ``frame_at(t_s)`` decode video frames on demand; call :meth:`close` (or use
    ``with``) to release the video file. Frame access is thread-safe.
    """

    folder: Path
    meta: dict
    em: EmTrack
    robot: RobotLog
    predictions: list[PredictionRecord]
    events: list[Event]
    frames: FrameIndex
    results: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    _video: SegmentedVideoReader | None = field(default=None, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def session_id(self) -> str:
        return str(self.meta.get("session_id", self.folder.name))

    @property
    def status(self) -> str:
        """The status of :func:`session_status` (``interrupted`` for a dead writer), now."""
        return session_status(self.meta)

    @property
    def summary(self) -> dict:
        """``session.json``'s summary; {} when it has none or it is not a mapping (a note)."""
        summary = self.meta.get("summary")
        return dict(summary) if isinstance(summary, dict) else {}

    def frame(self, k: int) -> CameraFrame | None:
        """The ``k``-th recorded frame (RGB, MJPG-decoded), or None if it cannot be decoded."""
        if not 0 <= k < len(self.frames):
            raise IndexError(f"frame {k} out of range: the session has {len(self.frames)}")
        with self._lock:
            if self._video is None:
                self._video = SegmentedVideoReader(self.folder)
            img = self._video.read(int(self.frames.segment[k]), int(self.frames.position[k]))
        if img is None:
            return None
        return CameraFrame(float(self.frames.t_s[k]), img, int(self.frames.index[k]))

    def frame_at(self, t_s: float) -> CameraFrame | None:
        """The last frame recorded at or before ``t_s`` (None before the first frame)."""
        k = int(np.searchsorted(self.frames.t_s, t_s, side="right")) - 1
        return None if k < 0 else self.frame(k)

    def close(self) -> None:
        with self._lock:
            if self._video is not None:
                self._video.close()
                self._video = None

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_session_json(folder: str | os.PathLike) -> dict:
    """``folder/session.json`` checked for format and version.

    Raises
    ------
    SessionError
        If ``folder`` is missing, not a folder, has no readable ``session.json``, or that file
        is not a session description this version can read.
    """
    p = Path(folder)
    if not p.exists():
        raise SessionError(f"session folder {p} does not exist")
    if not p.is_dir():
        raise SessionError(f"{p} is not a folder, so not a session")
    meta_path = p / F.SESSION_JSON
    if not meta_path.is_file():
        raise SessionError(f"{p} is not a session folder: it has no {F.SESSION_JSON}")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SessionError(f"{meta_path} is not readable JSON: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != F.FORMAT_NAME:
        raise SessionError(f"{meta_path} is not a session description "
                           f"(expected \"format\": \"{F.FORMAT_NAME}\")")
    version = meta.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise SessionError(f"{meta_path}: format_version must be a positive integer, "
                           f"got {version!r}")
    if version > F.FORMAT_VERSION:
        raise SessionError(f"{meta_path}: format_version {version} is newer than this "
                           f"software reads ({F.FORMAT_VERSION}); update SpReg")
    return meta


def session_status(meta: dict) -> str:
    """The status of a session described by ``meta`` (its ``session.json``), as it is now.

    ``session.json``'s own status, except that ``recording`` becomes ``interrupted`` when its
    ``writer`` is a process of this host (same host name and, where known, boot) that is no
    longer running. A writer on another host, or a folder without ``writer`` (written before
    it was recorded), keeps ``recording``: whether that process runs cannot be told here.
    """
    status = str(meta.get("status"))
    if status == Status.RECORDING and _writer_is_gone(meta.get("writer")):
        return Status.INTERRUPTED
    return status


def finite_number(x: object) -> float | None:
    """``x`` as a finite float, or None (not a number, a bool, NaN/inf, an int beyond any
    float): how a figure hand-edited or written by an older version is read."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    try:
        f = float(x)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


@dataclass(frozen=True)
class SummaryFigures:
    """The figures of a session's ``summary``, read the one way the index and the reports
    share: each None where absent or not usable. ``landmarks_reached`` is a count (the summary
    holds a count or the names); ``completion_time_s`` only for a survey that completed
    (outcome ``done``); ``rms_mm`` falls back to ``registration.json``'s."""

    outcome: str | None
    landmarks_reached: int | None
    rms_mm: float | None
    target_error_mm: float | None
    completion_time_s: float | None


#: The largest count kept (SQLite's INTEGER).
_COUNT_MAX = 2 ** 63 - 1


def summary_figures(meta: dict, registration: dict | None = None) -> SummaryFigures:
    """The :class:`SummaryFigures` of a ``session.json`` document ``meta`` (and of its
    ``registration.json`` document, when there is one)."""
    summary = meta.get("summary")
    if not isinstance(summary, dict):  # none, or not a mapping: no figures from it
        summary = {}
    landmarks = summary.get("landmarks_reached")
    if isinstance(landmarks, list):
        count: int | None = len(landmarks)
    else:
        f = finite_number(landmarks)
        count = int(f) if f is not None and 0 <= f <= _COUNT_MAX and f == int(f) else None
    rms = finite_number(summary.get("rms_mm"))
    if rms is None and isinstance(registration, dict):
        rms = finite_number(registration.get("rms_mm"))
    outcome = summary.get("outcome")
    outcome = outcome if isinstance(outcome, str) and outcome else None
    return SummaryFigures(
        outcome=outcome, landmarks_reached=count, rms_mm=rms,
        target_error_mm=finite_number(summary.get("target_error_mm")),
        completion_time_s=(finite_number(summary.get("completion_time_s"))
                           if outcome == "done" else None))


def _writer_is_gone(writer: object) -> bool:
    """True if ``writer`` (``{"host", "pid", "boot_id", "pid_ns", "started"}``) names a process
    of this host that has ended (or whose process id another process now has); False when it
    runs, is elsewhere (another host, or another pid namespace), or cannot be told."""
    me = F.writer_identity()
    if not isinstance(writer, dict) or writer.get("host") != me["host"]:
        return False
    pid = writer.get("pid")
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    boot = writer.get("boot_id")
    if isinstance(boot, str) and boot and me["boot_id"] not in (None, boot):
        return True  # the machine restarted since: that process is gone, whatever its pid
    if "pid_ns" in writer:  # written in another pid namespace (a container): cannot tell
        ns, mine = writer["pid_ns"], pid_namespace()
        if isinstance(ns, bool) or not isinstance(ns, int) or mine is None or ns != mine:
            return False
    if not process_runs(pid):
        return True
    started, now = writer.get("started"), process_start_ticks(pid)
    # the same pid started at another time is another process (pids are reused)
    return (isinstance(started, int) and not isinstance(started, bool) and now is not None
            and started != now)


def load_session(folder: str | os.PathLike, *, check_video: bool = True) -> Session:
    """Read every stream of a session folder.

    Parameters
    ----------
    folder : path
    check_video : bool
        For a session that did not end normally, count the frames its last video segment
        really holds (a crash loses the writer's buffer) and drop the rows of frames.csv beyond.

    Raises
    ------
    SessionError
        If the folder is not a session (see :func:`read_session_json`), a stream file is
        missing, or a line other than a cut last one is malformed (file and line named).
    """
    p = Path(folder)
    meta = read_session_json(p)
    notes: list[str] = []
    status = session_status(meta)
    if status == Status.RECORDING:
        notes.append("status is 'recording': the recording is still running or was "
                     "interrupted (the process ended without closing it)")
    elif status == Status.INTERRUPTED:
        notes.append("status is 'recording' but its writer (process "
                     f"{meta['writer'].get('pid')} on this host) has ended: the recording "
                     "was interrupted")
    elif status == Status.ABORTED:
        notes.append(f"the recording was aborted: {meta.get('abort_reason')}")
    if meta.get("write_error"):
        notes.append(f"writing the session failed, so records may be missing: "
                     f"{meta['write_error']}")
    if meta.get("summary") is not None and not isinstance(meta.get("summary"), dict):
        notes.append(f"{F.SESSION_JSON}: summary is not a mapping "
                     f"({type(meta['summary']).__name__}); ignored")
    em = _parse_em(_csv_rows(p / F.EM_CSV, F.EM_HEADER, notes))
    robot = _parse_robot(_csv_rows(p / F.ROBOT_CSV, F.ROBOT_HEADER, notes))
    preds = _jsonl(p / F.PREDICTIONS_JSONL, PredictionRecord.from_json, notes)
    events = _jsonl(p / F.EVENTS_JSONL, Event.from_json, notes)
    frames = _parse_frames(_csv_rows(p / F.FRAMES_CSV, F.FRAMES_HEADER, notes))
    if check_video:
        frames = _check_video(p, frames, meta.get("status") == Status.COMPLETE, notes)
    return Session(p, meta, em, robot, preds, events, frames, _results(p, notes), notes)


# ---------------------------------------------------------------------- text streams
def _lines(path: Path, notes: list[str]) -> list[tuple[int, str]]:
    """(line number, text) of every complete line; a cut last line is dropped with a note."""
    if not path.is_file():
        raise SessionError(f"session stream {path} is missing")
    data = path.read_bytes()
    stripped = data.rstrip(b"\0")
    if len(stripped) != len(data):
        notes.append(f"{path.name}: ignored {len(data) - len(stripped)} trailing NUL bytes")
    parts = stripped.split(b"\n")
    if parts[-1]:
        notes.append(f"{path.name}: dropped a cut last line ({len(parts[-1])} bytes): the "
                     "recording was interrupted while writing it")
    out = []
    for i, raw in enumerate(parts[:-1], start=1):
        try:
            out.append((i, raw.decode("utf-8")))
        except UnicodeDecodeError as e:
            raise SessionError(f"{path}:{i}: not UTF-8 text ({e})") from e
    return out


_Row = tuple[Path, int, list[str]]  # file, line number, fields


def _csv_rows(path: Path, header: tuple[str, ...], notes: list[str]) -> list[_Row]:
    lines = _lines(path, notes)
    if not lines:
        notes.append(f"{path.name} is empty (no header)")
        return []
    rows = [(n, row) for (n, _), row in zip(lines, csv.reader(t for _, t in lines), strict=True)]
    if tuple(rows[0][1]) != header:
        raise SessionError(f"{path}:1: header must be {','.join(header)}, "
                           f"got {','.join(rows[0][1])}")
    for n, row in rows[1:]:
        if len(row) != len(header):
            raise SessionError(f"{path}:{n}: expected {len(header)} fields, got {len(row)}")
    return [(path, n, row) for n, row in rows[1:]]


def _columns(rows: list[_Row], path_name: str,
             parsers: list[Callable[[str], object]]) -> list[list]:
    cols: list[list] = [[] for _ in parsers]
    for path, n, row in rows:
        for j, (parse, value) in enumerate(zip(parsers, row, strict=True)):
            try:
                cols[j].append(parse(value))
            except ValueError as e:
                raise SessionError(f"{path}:{n}: bad {path_name} field {j + 1} "
                                   f"({value!r}): {e}") from e
    return cols


def _float_array(values: list) -> NDArray[np.float64]:
    return np.asarray(values, dtype=np.float64)


def _parse_em(rows: list[_Row]) -> EmTrack:
    pf, pb = F.parse_float, F.parse_bool
    c = _columns(rows, "em.csv", [pf] * 9 + [pb, str])
    n = len(c[0])
    pos = np.column_stack(c[1:4]) if n else np.empty((0, 3))
    quat = np.column_stack(c[4:8]) if n else np.empty((0, 4))
    valid = np.asarray(c[9], dtype=bool)
    bad = valid & ~(np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1))
    if bad.any():
        path, line, _ = rows[int(np.flatnonzero(bad)[0])]
        raise SessionError(f"{path}:{line}: a valid EM sample needs x, y, z, qw, qx, qy, qz")
    return EmTrack(_float_array(c[0]), pos, quat, _float_array(c[8]), valid,
                   np.asarray(c[10], dtype=str))


def _opt_bool(s: str) -> bool:
    return False if s == "" else F.parse_bool(s)


def _kind(s: str) -> str:
    if s not in ("state", "command"):
        raise ValueError("kind must be 'state' or 'command'")
    return s


def _parse_robot(rows: list[_Row]) -> RobotLog:
    pf = F.parse_float
    c = _columns(rows, "robot.csv", [pf, _kind, pf, pf, pf, pf, pf, pf, _opt_bool, pf,
                                     _opt_bool, _opt_bool, str])
    return RobotLog(np.asarray(c[1], dtype=str), _float_array(c[0]),
                    *(_float_array(x) for x in c[2:8]), np.asarray(c[8], dtype=bool),
                    _float_array(c[9]), np.asarray(c[10], dtype=bool),
                    np.asarray(c[11], dtype=bool), tuple(f or None for f in c[12]))


def _parse_frames(rows: list[_Row]) -> FrameIndex:
    c = _columns(rows, "frames.csv", [int, F.parse_float, int, int])
    return FrameIndex(np.asarray(c[0], dtype=np.int64), _float_array(c[1]),
                      np.asarray(c[2], dtype=np.int64), np.asarray(c[3], dtype=np.int64))


def _jsonl(path: Path, parse, notes: list[str]) -> list:
    out = []
    for n, text in _lines(path, notes):
        if not text.strip():
            continue
        try:
            out.append(parse(json.loads(text)))
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise SessionError(f"{path}:{n}: not a valid record: {e}") from e
    return out


# ---------------------------------------------------------------------- video and results
def _check_video(folder: Path, frames: FrameIndex, complete: bool,
                 notes: list[str]) -> FrameIndex:
    if not len(frames):
        return frames
    if np.any(np.diff(frames.t_s) < 0):
        raise SessionError(f"{folder / F.FRAMES_CSV}: frame times go backwards")
    keep = np.ones(len(frames), dtype=bool)
    reader = SegmentedVideoReader(folder)
    last = int(frames.segment.max())
    for seg in np.unique(frames.segment):
        rows = frames.segment == seg
        name = F.segment_name(int(seg))
        if not (folder / name).is_file():
            notes.append(f"{name} is missing: {int(rows.sum())} frames left out")
            keep &= ~rows
        elif not complete and seg == last:
            n = reader.count(int(seg))
            lost = rows & (frames.position >= n)
            if lost.any():
                notes.append(f"{name}: {int(lost.sum())} frames listed in {F.FRAMES_CSV} never "
                             "reached the video (the recording was interrupted)")
                keep &= ~lost
    return frames if keep.all() else frames._take(keep)


def _results(folder: Path, notes: list[str]) -> dict[str, dict]:
    out = {}
    for path in sorted(folder.glob("*.json")):
        if path.name == F.SESSION_JSON or path.name.startswith("."):
            continue
        try:
            out[path.stem] = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            notes.append(f"{path.name} is not readable JSON ({e}); left out of results")
    return out
