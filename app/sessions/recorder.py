"""Record a procedure, as it happens, into a session folder (layout: :mod:`app.sessions`).

Flush policy
------------
Every stream is written through an ordinary buffered file, one line per record. A timer thread
(``flush_interval_s``, default 0.5 s) flushes and fsyncs every stream that changed, and closes
a video segment whose oldest frame has waited ``flush_interval_s`` in OpenCV's writer buffer
for half an interval (see :mod:`app.sessions._video`). A process killed at any moment therefore
keeps every text record older than one flush interval (at most 0.5 s lost, plus the timer's
jitter) and every video frame older than one and a half (at most 0.75 s). The last line of a
text file may be cut; :func:`app.sessions.reader.load_session` drops it with a note.

Threads: every ``record_*`` method may be called from any thread; each stream has its own lock,
so a frame being encoded does not hold up an EM sample.

Write errors
------------
A failed write (a full disk, say) raises from the call that made it, and the flush timer logs
its own; the first one is also kept in :attr:`SessionRecorder.error`, so that a caller that
swallows recording errors (the autopilot does: recording must never stop the robot) can still
tell the operator the session is incomplete. The flush goes on with the other streams, and a
session ended after an error says so in ``session.json`` (``write_error``).

``session.json`` also names its writer (``writer``: host, process id, boot id), so that a
reader on the same host can tell a recording whose process has died (``interrupted``) from
one still running; see :func:`app.sessions.reader.session_status`.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING

from app import __version__
from app.devices.base import CameraFrame, RobotCommand, RobotState, TrackerSample
from app.pipeline.atomic import write_json_atomic
from app.pipeline.transforms import matrix_to_quaternion
from app.sessions import _format as F
from app.sessions._format import Event, PredictionRecord, SessionError, Status
from app.sessions._video import SegmentedVideoWriter

if TYPE_CHECKING:
    from app.sessions.index import SessionIndex

__all__ = ["SessionMeta", "SessionRecorder", "new_session_folder", "write_result"]

#: The longest a frame may wait in OpenCV's writer buffer before its segment is closed: a
#: crash loses at most this much video (and the flush interval). 0.25 s made a segment
#: of nearly every frame when perception ran at a few frames a second (126 files for 536).
VIDEO_AT_RISK_S = 1.0

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SessionMeta:
    """Who and what a session is about (stored in ``session.json``).

    ``extra`` takes any further JSON values (operator, simulator seed, device serials...).
    """

    case_id: str
    plan_id: str | None = None
    software_version: str = __version__
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.case_id, str) or not self.case_id.strip():
            raise SessionError(f"meta.case_id must be a non-empty string, got {self.case_id!r}")


def new_session_folder(root: str | os.PathLike, case_id: str, *,
                       when: datetime | None = None) -> Path:
    """A fresh folder name under ``root``: ``<YYYYmmdd-HHMMSS>_<case>`` (``-2``... if taken).

    Only the name is chosen here; :class:`SessionRecorder` creates the folder (exclusively).
    """
    stamp = (when or datetime.now(UTC)).strftime("%Y%m%d-%H%M%S")
    case = re.sub(r"[^A-Za-z0-9_\-]+", "-", case_id).strip("-") or "case"
    base = Path(root) / f"{stamp}_{case}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def write_result(folder: str | os.PathLike, name: str, obj: Mapping) -> Path:
    """Write ``folder/<name>.json`` atomically (a result of a recorded or closed session).

    An existing result of that name is replaced as a whole (a re-registration, say); the
    stream files and ``session.json`` cannot be written this way.
    """
    if not isinstance(obj, Mapping):
        raise TypeError(f"result {name!r} must be a mapping, got {type(obj).__name__}")
    folder = Path(folder)
    if not (folder / F.SESSION_JSON).is_file():
        raise SessionError(f"{folder} is not a session folder (no {F.SESSION_JSON})")
    return write_json_atomic(F.result_path(folder, name), F.jsonable(obj), indent=2)


def _one_line(text: str | None) -> str:
    """A CSV field that cannot break the one-record-per-line layout."""
    return "" if not text else " ".join(str(text).splitlines())


class _Stream:
    """One append-only text file with its own lock.

    ``on_error`` is told of every ``OSError`` a write, flush or close raises (then re-raised).
    """

    def __init__(self, path: Path, header: tuple[str, ...] | None,
                 on_error: Callable[[BaseException], None]) -> None:
        self.path = path
        self.on_error = on_error
        self.lock = threading.Lock()
        self.file: IO[str] | None = open(path, "x", encoding="utf-8", newline="")
        self.csv = csv.writer(self.file, lineterminator="\n")
        self.count = 0
        self.dirty = False
        if header is not None:
            self.csv.writerow(header)
        self.file.flush()

    def row(self, values: Iterable[str]) -> None:
        with self.lock:
            self._open_file()
            try:
                self.csv.writerow(values)
            except OSError as e:
                self.on_error(e)
                raise
            self.count += 1
            self.dirty = True

    def line(self, text: str) -> None:
        with self.lock:
            file = self._open_file()
            try:
                file.write(text)
            except OSError as e:
                self.on_error(e)
                raise
            self.count += 1
            self.dirty = True

    def flush(self, *, sync: bool = True) -> None:
        with self.lock:
            if self.file is not None and self.dirty:
                try:
                    self.file.flush()
                    if sync:
                        os.fsync(self.file.fileno())
                except OSError as e:
                    self.on_error(e)
                    raise
                self.dirty = False

    def close(self) -> None:
        """Flush, fsync and close; the file is closed (no more records) even if that fails."""
        with self.lock:
            file, self.file = self.file, None
            if file is None:
                return
            try:
                try:
                    file.flush()
                    os.fsync(file.fileno())
                finally:
                    file.close()
            except OSError as e:
                self.on_error(e)
                raise

    def _open_file(self) -> IO[str]:
        """The file (caller holds the lock); SessionError once the stream is closed."""
        if self.file is None:
            raise SessionError(f"the recorder is closed: cannot write {self.path.name}")
        return self.file


class SessionRecorder:
    """Writes one session folder; see the module docstring for the flush policy.

    Parameters
    ----------
    folder : path
        The session folder; it must not exist (a recording never overwrites anything).
    meta : SessionMeta or mapping
        Case/plan ids and anything else for ``session.json``.
    flush_interval_s : float
        Period of the flush timer (s).
    camera_rate_hz : float
        Nominal frame rate written into the video container (true times are in frames.csv).
    index : SessionIndex, optional
        Updated when the recording starts and when it ends.
    clock : callable
        Time source for events recorded without a timestamp (default ``time.monotonic``; pass
        the workflow's session clock).
    video_segment_frames : int
        Frames per video segment at most.

    Raises
    ------
    FileExistsError
        If ``folder`` exists.
    """

    def __init__(self, folder: str | os.PathLike, meta: SessionMeta | Mapping, *,
                 flush_interval_s: float = 0.5, camera_rate_hz: float = 30.0,
                 index: SessionIndex | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 video_segment_frames: int = 1800) -> None:
        if not (math.isfinite(flush_interval_s) and flush_interval_s > 0):
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        if not (math.isfinite(camera_rate_hz) and camera_rate_hz > 0):
            raise ValueError(f"camera_rate_hz must be > 0, got {camera_rate_hz}")
        self.meta = meta if isinstance(meta, SessionMeta) else SessionMeta(**meta)
        self.folder = Path(folder)
        self.flush_interval_s = float(flush_interval_s)
        self._clock = clock
        self._index = index
        self.folder.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.mkdir(self.folder)
        except FileExistsError:
            raise FileExistsError(f"session folder {self.folder} already exists; a recording "
                                  "never overwrites one") from None
        self._created = datetime.now(UTC)
        self._status = Status.RECORDING
        self._reason: str | None = None
        self._ended: datetime | None = None
        self._summary: dict = {}
        self._writer = F.writer_identity()
        self._state_lock = threading.Lock()
        self._error: BaseException | None = None
        self._error_lock = threading.Lock()
        self._stopped = False  # streams and video closed: no more records (status may lag)
        err = self._note_error
        self._em = _Stream(self.folder / F.EM_CSV, F.EM_HEADER, err)
        self._robot = _Stream(self.folder / F.ROBOT_CSV, F.ROBOT_HEADER, err)
        self._pred = _Stream(self.folder / F.PREDICTIONS_JSONL, None, err)
        self._events = _Stream(self.folder / F.EVENTS_JSONL, None, err)
        self._frames = _Stream(self.folder / F.FRAMES_CSV, F.FRAMES_HEADER, err)
        self._streams = (self._em, self._robot, self._pred, self._events, self._frames)
        self._video = SegmentedVideoWriter(self.folder, fps=camera_rate_hz,
                                           max_at_risk_s=max(VIDEO_AT_RISK_S,
                                                             self.flush_interval_s),
                                           segment_frames=video_segment_frames)
        self._video_lock = threading.Lock()
        self._write_session_json()
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, daemon=True,
                                         name=f"spreg-session-flush-{self.folder.name}")
        self._flusher.start()
        self._update_index()

    # ------------------------------------------------------------------ properties
    @property
    def session_id(self) -> str:
        return self.folder.name

    @property
    def status(self) -> str:
        """The status ``session.json`` holds: ``recording`` until an ending was saved."""
        return self._status

    @property
    def closed(self) -> bool:
        """True once :meth:`close` or :meth:`abort` has saved the ending in ``session.json``."""
        return self._status != Status.RECORDING

    @property
    def error(self) -> BaseException | None:
        """The first error writing this session's files (e.g. ``OSError`` ENOSPC), or None.

        It stays set once set: records were lost even if later writes succeed again.
        """
        return self._error

    # ------------------------------------------------------------------ recording
    def record_em(self, sample: TrackerSample) -> None:
        """One EM sample (a row of em.csv; position/quaternion empty when not valid)."""
        if sample.valid and sample.em_T_tip is not None:
            m = sample.em_T_tip
            q = matrix_to_quaternion(m[:3, :3])
            pose = [F.fmt_float(v) for v in (*m[:3, 3], *q)]
        else:
            pose = [""] * 7
        self._em.row([F.fmt_float(sample.t_s), *pose, F.fmt_float(sample.quality),
                      F.fmt_bool(sample.valid), _one_line(sample.status)])

    def record_em_samples(self, samples: Iterable[TrackerSample]) -> None:
        """Every sample of a ``Tracker.read()``, in order."""
        for s in samples:
            self.record_em(s)

    def record_robot_state(self, state: RobotState) -> None:
        self._robot.row([F.fmt_float(state.t_s), "state", F.fmt_float(state.insertion_mm),
                         F.fmt_float(state.roll_rad), F.fmt_float(state.pitch_rad),
                         F.fmt_float(state.yaw_rad), "", "", F.fmt_bool(state.contact),
                         F.fmt_float(state.contact_force_n), F.fmt_bool(state.stuck),
                         F.fmt_bool(state.stopped), _one_line(state.fault)])

    def record_robot_command(self, t_s: float, cmd: RobotCommand) -> None:
        """A command sent at ``t_s`` (its pitch/yaw set-points go in pitch_rad/yaw_rad)."""
        self._robot.row([F.fmt_float(t_s), "command", "", "", F.fmt_float(cmd.pitch_rad),
                         F.fmt_float(cmd.yaw_rad), F.fmt_float(cmd.insertion_velocity_mm_s),
                         F.fmt_float(cmd.roll_rate_rad_s), "", "", "", "", ""])

    def record_frame(self, frame: CameraFrame) -> None:
        """Encode a camera frame into the video (MJPG, quality 95) and index it in frames.csv."""
        with self._video_lock:
            if self._stopped:
                raise SessionError("the recorder is closed: cannot write the video")
            try:
                segment, position = self._video.write(frame.image)
            except OSError as e:
                self._note_error(e)
                raise
        self._frames.row([str(int(frame.index)), F.fmt_float(frame.t_s), str(segment),
                          str(position)])

    def record_prediction(self, prediction: PredictionRecord) -> None:
        self._pred.line(F.dumps_line(prediction.to_json()))

    def record_event(self, kind: str, message: str = "", data: Mapping | None = None, *,
                     t_s: float | None = None) -> None:
        """An event at ``t_s`` (default: the recorder's clock now)."""
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"event kind must be a non-empty string, got {kind!r}")
        t = self._clock() if t_s is None else float(t_s)
        self._events.line(F.dumps_line(Event(t, kind, str(message), dict(data or {})).to_json()))

    def write_result(self, name: str, obj: Mapping) -> Path:
        """Write ``<name>.json`` atomically (e.g. ``registration``); see :func:`write_result`."""
        path = write_result(self.folder, name, obj)
        if not self._stopped:
            self.record_event("result", f"wrote {path.name}", {"name": name})
        return path

    def set_summary(self, **values: object) -> None:
        """Merge outcome figures into the summary, and save ``session.json`` with it now (and
        the index), so that a crash before :meth:`close` does not lose the outcome.

        Known keys: ``outcome`` (str), ``target_error_mm``, ``rms_mm``, ``completion_time_s``
        (float), ``landmarks_reached`` (int); others are kept as they are.
        """
        with self._state_lock:
            self._summary.update(F.jsonable(values))
            if self._stopped:  # ended (or ending): the ending writes it
                return
            self._write_session_json()
        self._update_index()

    def flush(self) -> None:
        """Flush and fsync every stream, and the video, now (the timer does this every
        ``flush_interval_s``).

        Each stream and the video are flushed even if another fails.

        Raises
        ------
        Exception
            The first failure (after everything else was flushed); see also :attr:`error`.
        """
        first: Exception | None = None
        for step in (*(s.flush for s in self._streams), self._flush_video):
            try:
                step()
            except Exception as e:
                first = first or e
        if first is not None:
            raise first

    def _flush_video(self) -> None:
        """Close a segment whose frames waited too long in OpenCV's buffer; fsync the rest."""
        with self._video_lock:
            if self._stopped:
                return
            try:
                self._video.tick()
                self._video.sync()
            except OSError as e:
                self._note_error(e)
                raise

    # ------------------------------------------------------------------ ending
    def close(self, summary: Mapping | None = None) -> None:
        """End the recording normally: status ``complete``. A second call does nothing.

        Raises
        ------
        OSError
            If ``session.json`` could not be written: the status stays ``recording`` (on
            disk and here) and ``close``/``abort`` may be called again. No records are
            taken any more either way.
        """
        self._finish(Status.COMPLETE, None, summary)

    def abort(self, reason: str, summary: Mapping | None = None) -> None:
        """End the recording after a failure: status ``aborted`` with ``reason``; raises as
        :meth:`close` does."""
        self._finish(Status.ABORTED, str(reason), summary)

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort(f"{exc_type.__name__}: {exc}")

    def _finish(self, status: str, reason: str | None, summary: Mapping | None) -> None:
        with self._state_lock:
            if self.closed:
                return
            if summary:
                self._summary.update(F.jsonable(summary))
            if not self._stopped:
                self._stop_recording(reason)
            self._write_session_json(status, reason)  # raises: still recording, retry later
            self._status, self._reason = status, reason
        self._update_index()

    def _stop_recording(self, reason: str | None) -> None:
        """Stop the timer and close every stream and the video (once; caller holds the state
        lock); a step that fails is logged and the others still run."""
        if reason is not None:
            self._safe(lambda: self.record_event("aborted", reason))
        self._stop.set()
        self._flusher.join(timeout=10.0)
        with self._video_lock:
            self._stopped = True
            self._safe(self._video.close)
        for s in self._streams:
            self._safe(s.close)
        self._ended = datetime.now(UTC)

    def _safe(self, fn: Callable[[], object]) -> None:
        """Run an ending step; log its failure so that the rest of the session still closes."""
        try:
            fn()
        except Exception as e:
            if isinstance(e, OSError):
                self._note_error(e)
            logger.exception("while ending session %s", self.folder)

    def _note_error(self, error: BaseException) -> None:
        """Keep the first write error (see :attr:`error`); log it the first time only."""
        with self._error_lock:
            if self._error is not None:
                return
            self._error = error
        logger.error("session %s: writing failed, the session will be incomplete: %s",
                     self.folder, error)

    # ------------------------------------------------------------------ internals
    def _session_json(self, status: str, reason: str | None) -> dict:
        ended, error = self._ended, self._error
        return {
            "format": F.FORMAT_NAME,
            "format_version": F.FORMAT_VERSION,
            "session_id": self.session_id,
            "created": self._created.isoformat(),
            "ended": None if ended is None else ended.isoformat(),
            "status": status,
            "abort_reason": reason,
            "case_id": self.meta.case_id,
            "plan_id": self.meta.plan_id,
            "software_version": self.meta.software_version,
            "extra": F.jsonable(self.meta.extra),
            "summary": dict(self._summary),
            "writer": dict(self._writer),
            "write_error": None if error is None else f"{type(error).__name__}: {error}",
            "flush_interval_s": self.flush_interval_s,
            "units": {"length": "mm", "angle": "rad", "time": "s",
                      "em_pose": "em_T_tip (position of the tip sensor in em, quaternion wxyz)"},
            "clock": "every t is the timestamp of its source (monotonic seconds; in "
                     "simulation the simulated world's seconds)",
            "counts": {"em": self._em.count, "robot": self._robot.count,
                       "predictions": self._pred.count, "events": self._events.count,
                       "frames": self._frames.count,
                       "video_segments": self._video.segments_written},
        }

    def _write_session_json(self, status: str | None = None, reason: str | None = None) -> None:
        """Save ``session.json`` atomically, with ``status`` (default: the current one)."""
        if status is None:
            status, reason = self._status, self._reason
        try:
            write_json_atomic(self.folder / F.SESSION_JSON, self._session_json(status, reason),
                              indent=2)
        except OSError as e:
            self._note_error(e)
            raise

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self.flush()  # flushes every stream it can, then raises the first failure
            except OSError as e:  # kept in self.error (logged once); try again next tick
                logger.debug("flushing session %s: %s", self.folder, e)
            except Exception:
                logger.exception("flushing session %s", self.folder)

    def _update_index(self) -> None:
        if self._index is None:
            return
        try:
            self._index.update(self.folder)
        except Exception:  # the session is saved; SessionIndex.rebuild() recovers the entry
            logger.exception("could not update the session index for %s", self.folder)
