"""The session index: ``<root>/sessions.db``, an SQLite table of every session under a root.

The index is a cache of what each folder's ``session.json`` (and ``registration.json``) says:
:meth:`SessionIndex.rebuild` recreates it from the folders at any time, so losing it loses
nothing. Each call opens its own connection (safe from any thread; SQLite's file locking and a
busy timeout serialise writers, also across processes).
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import threading
from collections.abc import Iterator, Mapping
from contextlib import closing, contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from app.sessions._format import SESSION_JSON, SessionError
from app.sessions.reader import read_session_json, session_status, summary_figures

__all__ = ["SCHEMA_VERSION", "SessionEntry", "SessionIndex"]

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DB_NAME = "sessions.db"

_COLUMNS = ("session_id", "folder", "created", "ended", "case_id", "plan_id", "status",
            "outcome", "target_error_mm", "rms_mm", "completion_time_s", "landmarks_reached",
            "software_version", "indexed")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    session_id TEXT PRIMARY KEY,
    folder TEXT NOT NULL,
    created TEXT NOT NULL,
    ended TEXT,
    case_id TEXT NOT NULL,
    plan_id TEXT,
    status TEXT NOT NULL,
    outcome TEXT,
    target_error_mm REAL,
    rms_mm REAL,
    completion_time_s REAL,
    landmarks_reached INTEGER,
    software_version TEXT,
    indexed TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS sessions_created ON sessions (created);
CREATE INDEX IF NOT EXISTS sessions_case ON sessions (case_id);
"""


@dataclass(frozen=True)
class SessionEntry:
    """One row of the index. Times are ISO 8601 UTC; figures are None when not known.

    ``outcome`` is the summary's outcome if the workflow gave one, else the status
    (``complete``/``aborted``/``recording``/``interrupted``: see
    :func:`~app.sessions.reader.session_status`). ``rms_mm`` falls back to
    ``registration.json``. ``folder`` is relative to the index root when the session lies
    under it. A ``session.json`` value of the wrong type is indexed as None.
    """

    session_id: str
    folder: str
    created: str
    ended: str | None
    case_id: str
    plan_id: str | None
    status: str
    outcome: str | None
    target_error_mm: float | None
    rms_mm: float | None
    completion_time_s: float | None
    landmarks_reached: int | None
    software_version: str | None
    indexed: str


class SessionIndex:
    """``root/sessions.db``; see the module docstring.

    Raises
    ------
    SessionError
        If the database was written by a newer schema than this software knows.
    """

    def __init__(self, root: str | os.PathLike, *, timeout_s: float = 10.0) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.path = self.root / DB_NAME
        self.timeout_s = timeout_s
        self._lock = threading.Lock()  # one writer at a time within this process
        with self._write() as con:
            con.executescript(_SCHEMA)
            row = con.execute("SELECT version FROM schema_version").fetchone()
            if row is None:
                con.execute("INSERT INTO schema_version (version) VALUES (?)",
                            (SCHEMA_VERSION,))
            elif row[0] > SCHEMA_VERSION:
                raise SessionError(f"{self.path}: schema version {row[0]} is newer than this "
                                   f"software knows ({SCHEMA_VERSION}); update SpReg")

    # ------------------------------------------------------------------ writing
    def update(self, folder: str | os.PathLike) -> SessionEntry:
        """Add or refresh the entry of one session folder (reads only its JSON files)."""
        entry = self._entry(Path(folder))
        with self._write() as con:
            self._upsert(con, entry)
        return entry

    def remove(self, session_id: str) -> bool:
        """Forget a session (its folder is untouched); False if it was not indexed."""
        with self._write() as con:
            return con.execute("DELETE FROM sessions WHERE session_id = ?",
                               (session_id,)).rowcount > 0

    def rebuild(self) -> int:
        """Recreate the index from every session folder directly under the root.

        Folders that are not sessions are skipped (logged), and so are copies: of folders
        holding one session id, only the one named as the id (else the first by name) is
        indexed. Returns the number indexed.
        """
        entries = self._entries_under_root()
        with self._write() as con:
            con.execute("DELETE FROM sessions")
            for e in entries:
                self._upsert(con, e)
        return len(entries)

    def sync(self) -> tuple[int, int]:
        """Bring the index up to date with the folders under the root, reading only what is
        new: index every session folder directly under the root that it lacks (a ``spreg
        traverse --out ROOT/NAME`` session, or one whose indexing was cut short), read again
        those indexed as still recording (ended, or cut short, since), and forget entries whose
        folder is gone (by folder: a renamed folder is the same session, indexed under its new
        name). A copied folder (a session id indexed from another folder that is still there)
        is left out as :meth:`rebuild` leaves it out. Returns (added or refreshed, forgotten).
        """
        with self._read() as con:
            known = dict(con.execute("SELECT folder, session_id FROM sessions").fetchall())
            recording = {f for (f,) in con.execute(
                "SELECT folder FROM sessions WHERE status = 'recording'").fetchall()}
        gone = [f for f in known if not (self.root / f / SESSION_JSON).is_file()]
        skip = set(known) - recording
        kept = {sid: f for f, sid in known.items() if f in skip and f not in gone}
        new = self._entries_under_root(skip=skip, indexed=kept)
        with self._write() as con:
            for folder in gone:
                con.execute("DELETE FROM sessions WHERE folder = ?", (folder,))
            for e in new:
                self._upsert(con, e)
        return len(new), len(gone)

    def _entries_under_root(self, skip: set[str] = frozenset(),
                            indexed: Mapping[str, str] | None = None) -> list[SessionEntry]:
        """Entries of the session folders directly under the root, except those named in
        ``skip``; a folder that cannot be read is logged and left out (one, not all).

        Of folders holding one session id, among them and the folder ``indexed`` maps that id
        to (session id -> folder, kept as it is), only :func:`_preferred` is returned; the
        others are logged."""
        by_id: dict[str, list[SessionEntry]] = {}
        for sub in sorted(p for p in self.root.iterdir() if p.is_dir()):
            if sub.name in skip or not (sub / SESSION_JSON).is_file():
                continue
            try:
                e = self._entry(sub)
            except (SessionError, ValueError, TypeError) as err:
                logger.warning("not indexed: %s: %s", sub, err)
                continue
            by_id.setdefault(e.session_id, []).append(e)
        entries = []
        for sid, group in by_id.items():
            folders = [e.folder for e in group]
            if indexed and sid in indexed:
                folders.append(indexed[sid])
            keep = _preferred(sid, folders)
            if len(folders) > 1:
                _log_copies(sid, keep, [f for f in folders if f != keep])
            entries.extend(e for e in group if e.folder == keep)
        return entries

    # ------------------------------------------------------------------ reading
    def list(self, *, case_id: str | None = None, status: str | None = None,
             limit: int | None = None) -> list[SessionEntry]:
        """Entries, newest first, optionally of one case and/or status."""
        sql, args = f"SELECT {', '.join(_COLUMNS)} FROM sessions", []
        where = []
        if case_id is not None:
            where.append("case_id = ?")
            args.append(case_id)
        if status is not None:
            where.append("status = ?")
            args.append(status)
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY created DESC, session_id DESC"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        with self._read() as con:
            return [SessionEntry(*r) for r in con.execute(sql, args).fetchall()]

    def get(self, session_id: str) -> SessionEntry:
        """The entry of ``session_id``.

        Raises
        ------
        KeyError
            If no such session is indexed.
        """
        with self._read() as con:
            r = con.execute(f"SELECT {', '.join(_COLUMNS)} FROM sessions WHERE session_id = ?",
                            (session_id,)).fetchone()
        if r is None:
            raise KeyError(f"no session {session_id!r} in {self.path}")
        return SessionEntry(*r)

    def folder_of(self, session_id: str) -> Path:
        """The session's folder (absolute, or relative to the working directory)."""
        return self.root / self.get(session_id).folder

    def schema_version(self) -> int:
        with self._read() as con:
            return int(con.execute("SELECT version FROM schema_version").fetchone()[0])

    # ------------------------------------------------------------------ internals
    def _connect(self) -> sqlite3.Connection:
        return sqlite3.connect(self.path, timeout=self.timeout_s)

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        with self._lock, closing(self._connect()) as con, con:
            yield con

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        with closing(self._connect()) as con:
            yield con

    def _entry(self, folder: Path) -> SessionEntry:
        """The entry of one folder; values of the wrong type are left empty (None).

        Raises
        ------
        SessionError
            If it is not a session folder, or ``created``, ``case_id`` or ``status`` is not a
            string (nothing to list it by).
        """
        meta = read_session_json(folder)
        for key in ("created", "case_id", "status"):
            if key in meta and not isinstance(meta[key], str):
                raise SessionError(f"{folder / SESSION_JSON}: {key} must be a string, got "
                                   f"{type(meta[key]).__name__}")
        figures = summary_figures(meta, _registration(folder))  # odd fields are left empty
        try:
            rel = os.path.relpath(folder.resolve(), self.root.resolve())
            shown = folder.resolve() if rel.startswith("..") else Path(rel)
        except ValueError:  # another drive (Windows)
            shown = folder.resolve()
        status = session_status(meta) if "status" in meta else ""
        return SessionEntry(
            session_id=_text(meta.get("session_id")) or folder.name,
            folder=shown.as_posix(),
            created=meta.get("created", ""),
            ended=_text(meta.get("ended")),
            case_id=meta.get("case_id", ""),
            plan_id=_text(meta.get("plan_id")),
            status=status,
            outcome=figures.outcome or status or None,
            target_error_mm=figures.target_error_mm,
            rms_mm=figures.rms_mm,
            completion_time_s=figures.completion_time_s,
            landmarks_reached=figures.landmarks_reached,
            software_version=_text(meta.get("software_version")),
            indexed=datetime.now(UTC).isoformat(),
        )

    @staticmethod
    def _upsert(con: sqlite3.Connection, e: SessionEntry) -> None:
        con.execute(f"INSERT OR REPLACE INTO sessions ({', '.join(_COLUMNS)}) "
                    f"VALUES ({', '.join('?' * len(_COLUMNS))})",
                    tuple(getattr(e, c) for c in _COLUMNS))


def _text(x: object) -> str | None:
    """``x`` if it is a non-empty string, else None."""
    return x if isinstance(x, str) and x else None


def _preferred(session_id: str, folders: list[str]) -> str:
    """Of folders holding the same session id, the one to index: the one named as the id,
    else the first by name (so a rebuild and a sync agree, whatever the order they are
    found in)."""
    return min(folders, key=lambda f: (Path(f).name != session_id, f))


def _log_copies(session_id: str, kept: str, others: list[str]) -> None:
    logger.warning("session id %s is in %d folders: indexed %s, not %s (a copy?)",
                   session_id, 1 + len(others), kept, ", ".join(others))


def _registration(folder: Path) -> dict | None:
    """The session's ``registration.json`` document, or None (absent or not readable)."""
    path = folder / "registration.json"
    if not path.is_file():
        return None
    try:
        reg = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        logger.warning("%s is not readable JSON; rms left empty", path)
        return None
    return reg if isinstance(reg, dict) else None
