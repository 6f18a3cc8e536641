"""Sessions: every procedure recorded to a folder, read back, indexed and replayed.

Session folder format (version 1)
---------------------------------
One folder per session, never overwritten (``<root>/<YYYYmmdd-HHMMSS>_<case>/`` by
:func:`new_session_folder`). Units: mm, radians, seconds; every ``t`` is the source's monotonic
timestamp. Empty CSV fields mean "none" (NaN).

``session.json``
    ``format`` ("spreg-session"), ``format_version``, ``session_id``, ``created``/``ended``
    (ISO 8601 UTC), ``status`` (``recording`` | ``complete`` | ``aborted``), ``abort_reason``,
    ``case_id``, ``plan_id``, ``software_version``, ``extra``, ``summary`` (``outcome``,
    ``target_error_mm``, ``rms_mm``, ``completion_time_s``, ``landmarks_reached``...),
    ``flush_interval_s``, ``units``, ``clock``, ``counts``, ``writer`` (``host``, ``pid``,
    ``boot_id``, ``pid_ns``, ``started`` of the recording process) and ``write_error``
    (null, or the first error writing the session: records may be missing). Written
    atomically at start and end. A reader reports ``recording`` as ``interrupted`` when
    ``writer`` is a process of its own host and pid namespace that has ended, or whose pid a
    later process has (the folder is not changed); folders without ``writer`` (older ones,
    or another host's or namespace's) read as written.
``em.csv``
    ``t,x,y,z,qw,qx,qy,qz,quality,valid,status``: the trajectory CSV of DESIGN.md (``em_T_tip``,
    position in ``em``, quaternion w-first) plus ``valid`` (0/1) and the tracker status; pose
    fields are empty for samples that are not valid.
``robot.csv``
    ``t,kind,insertion_mm,roll_rad,pitch_rad,yaw_rad,insertion_velocity_mm_s,roll_rate_rad_s,
    contact,contact_force_n,stuck,stopped,fault``; ``kind`` is ``state`` (a RobotState) or
    ``command`` (a RobotCommand: velocities and the pitch/yaw set-points).
``predictions.jsonl``
    One JSON object a line: ``t``, ``frame``, ``visible`` {id: probability},
    ``reference_points_cam_mm`` {id: [x, y, z]}, ``target_id``, ``steering`` {name: value},
    ``extra``.
``events.jsonl``
    One JSON object a line: ``t``, ``kind``, ``message``, ``data``.
``video_000.avi``, ``video_001.avi``...
    Camera frames, MJPG (quality 95) in AVI, written by OpenCV's built-in encoder.
``frames.csv``
    ``index,t,segment,segment_frame``: each frame's camera index and time, and where it lies
    in the video (segment number, frame number within it).
``<name>.json``
    Results (``registration.json``...), written atomically by ``write_result``.

A process killed while recording loses at most about one second (flush policy:
:mod:`app.sessions.recorder`); the reader drops a cut last line with a note.
"""

from app.sessions._format import Event, PredictionRecord, SessionError, Status
from app.sessions.index import SessionEntry, SessionIndex
from app.sessions.reader import EmTrack, FrameIndex, RobotLog, Session, load_session
from app.sessions.recorder import SessionMeta, SessionRecorder, new_session_folder, write_result

__all__ = [
    "EmTrack",
    "Event",
    "FrameIndex",
    "PredictionRecord",
    "RobotLog",
    "Session",
    "SessionEntry",
    "SessionError",
    "SessionIndex",
    "SessionMeta",
    "SessionRecorder",
    "Status",
    "load_session",
    "new_session_folder",
    "write_result",
]
