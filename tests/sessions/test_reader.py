"""load_session: cut last lines and lost frames are repaired with a note; the rest is an error."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest

from app.sessions import SessionError, Status, load_session
from app.sessions.reader import read_session_json
from tests.processes import ended_pid
from tests.sessions.synthetic import record_synthetic


@pytest.fixture
def session(tmp_path: Path) -> Path:
    record_synthetic(tmp_path / "s", seconds=0.5)
    return tmp_path / "s"


def _cut(path: Path, n_bytes: int) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:-n_bytes])


@pytest.mark.parametrize("name, count", [("em.csv", "em"), ("robot.csv", "robot"),
                                         ("predictions.jsonl", "predictions"),
                                         ("events.jsonl", "events"),
                                         ("frames.csv", "frames")])
def test_cut_last_line_is_dropped_with_a_note(session: Path, name: str, count: str) -> None:
    full = load_session(session)
    n_full = len(getattr(full, count))
    _cut(session / name, 5)  # the newline and four characters of the last record
    s = load_session(session)
    assert len(getattr(s, count)) == n_full - 1
    assert len(s.notes) == 1 and s.notes[0].startswith(f"{name}: dropped a cut last line")
    # everything else is untouched
    assert len(s.em) + len(s.robot) + len(s.predictions) + len(s.events) + len(s.frames) == (
        len(full.em) + len(full.robot) + len(full.predictions) + len(full.events)
        + len(full.frames) - 1)


def test_trailing_nul_bytes_are_ignored(session: Path) -> None:
    with open(session / "em.csv", "ab") as f:
        f.write(b"\0" * 4096)
    s = load_session(session)
    assert len(s.em) == 10 and "NUL" in s.notes[0]


def test_interrupted_session_keeps_only_frames_the_video_holds(session: Path) -> None:
    meta = json.loads((session / "session.json").read_text())
    meta["status"] = Status.RECORDING
    (session / "session.json").write_text(json.dumps(meta))
    video = session / "video_000.avi"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 2])  # as a crash leaves it: no index, half the data
    s = load_session(session)
    assert 0 < len(s.frames) < 15
    assert any("never reached the video" in n for n in s.notes)
    assert s.frame(len(s.frames) - 1) is not None  # the last one kept decodes
    assert s.frame(0) is not None  # and going back re-reads from the start (no index)
    s.close()


def test_not_a_session_folder(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match="does not exist"):
        load_session(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(SessionError, match="not a folder"):
        load_session(tmp_path / "file")
    with pytest.raises(SessionError, match="no session.json"):
        load_session(tmp_path)


def test_session_json_errors(session: Path) -> None:
    meta_path = session / "session.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text("{not json")
    with pytest.raises(SessionError, match="not readable JSON"):
        read_session_json(session)
    meta_path.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(SessionError, match="not a session description"):
        read_session_json(session)
    meta_path.write_text(json.dumps(dict(meta, format_version=99)))
    with pytest.raises(SessionError, match="newer"):
        read_session_json(session)
    meta_path.write_text(json.dumps(dict(meta, format_version="1")))
    with pytest.raises(SessionError, match="format_version"):
        read_session_json(session)


def test_missing_stream_is_named(session: Path) -> None:
    (session / "robot.csv").unlink()
    with pytest.raises(SessionError, match=r"robot\.csv is missing"):
        load_session(session)


def test_wrong_header_is_named(session: Path) -> None:
    text = (session / "em.csv").read_text().replace("qw,qx", "qa,qb", 1)
    (session / "em.csv").write_text(text)
    with pytest.raises(SessionError, match=r"em\.csv:1: header must be t,x,y,z,qw"):
        load_session(session)


def test_malformed_middle_line_names_file_and_line(session: Path) -> None:
    lines = (session / "em.csv").read_text().splitlines(keepends=True)
    lines[3] = lines[3].replace(",", ",oops", 1)
    (session / "em.csv").write_text("".join(lines))
    with pytest.raises(SessionError, match=r"em\.csv:4: bad em\.csv field 2"):
        load_session(session)


def test_malformed_jsonl_line(session: Path) -> None:
    lines = (session / "events.jsonl").read_text().splitlines(keepends=True)
    (session / "events.jsonl").write_text(lines[0] + "{\n" + "".join(lines[1:]))
    with pytest.raises(SessionError, match=r"events\.jsonl:2: not a valid record"):
        load_session(session)


def test_wrong_field_count(session: Path) -> None:
    with open(session / "frames.csv", "a") as f:
        f.write("1,2\n")
    with pytest.raises(SessionError, match=r"frames\.csv:17: expected 4 fields, got 2"):
        load_session(session)


def test_unreadable_result_is_a_note(session: Path) -> None:
    (session / "registration.json").write_text("{")
    s = load_session(session)
    assert s.results == {} and "registration.json is not readable JSON" in s.notes[0]


@pytest.mark.parametrize("summary", ["bad", ["not", "a", "mapping"], 3])
def test_summary_that_is_not_a_mapping_reads_as_empty_with_a_note(session: Path,
                                                                  summary: object) -> None:
    meta_path = session / "session.json"
    meta_path.write_text(json.dumps(dict(json.loads(meta_path.read_text()), summary=summary)))
    s = load_session(session)
    assert s.summary == {} and s.status == Status.COMPLETE
    assert any("summary is not a mapping" in n for n in s.notes)


@pytest.mark.parametrize("writer, want", [
    ("dead", Status.INTERRUPTED),  # same host, process gone
    ("alive", Status.RECORDING),  # this very process: still recording
    ("elsewhere", Status.RECORDING),  # another host: cannot tell
    (None, Status.RECORDING),  # an old folder without "writer" reads as before
    ("rebooted", Status.INTERRUPTED),  # same host, another boot: whatever runs with that pid
    ("pid reused", Status.INTERRUPTED),  # its pid runs, but started at another time
    ("no start time", Status.RECORDING),  # a writer of before the start times: pid alone
    ("other namespace", Status.RECORDING),  # a container's pids mean nothing here
    ("old writer, dead", Status.INTERRUPTED),  # no namespace or start time recorded: pid alone
])
def test_recording_status_of_a_dead_writer_on_this_host_is_interrupted(
        session: Path, writer: str | None, want: str) -> None:
    meta_path = session / "session.json"
    meta = dict(json.loads(meta_path.read_text()), status=Status.RECORDING, ended=None)
    from app.sessions._format import writer_identity

    me = writer_identity()
    assert me["host"] == socket.gethostname() and me["pid"] == os.getpid()
    if writer == "rebooted" and me["boot_id"] is None:
        pytest.skip("this system has no boot id")
    if writer == "pid reused" and me["started"] is None:
        pytest.skip("this system does not tell when a process started")
    if writer == "other namespace" and me["pid_ns"] is None:
        pytest.skip("this system does not tell its pid namespace")
    no_start = {k: v for k, v in me.items() if k != "started"}
    old = {k: me[k] for k in ("host", "pid", "boot_id")}
    meta["writer"] = {"dead": dict(me, pid=ended_pid()), "alive": me,
                      "elsewhere": dict(me, host=me["host"] + "-other", pid=ended_pid()),
                      "rebooted": dict(me, boot_id="another-boot"),
                      "pid reused": dict(me, started=(me["started"] or 0) - 1),
                      "no start time": no_start,
                      "other namespace": dict(me, pid=ended_pid(), pid_ns=(me["pid_ns"] or 0) + 1),
                      "old writer, dead": dict(old, pid=ended_pid()), None: None}[writer]
    if writer is None:
        del meta["writer"]
    meta_path.write_text(json.dumps(meta))
    before = meta_path.read_bytes()
    s = load_session(session)
    assert s.status == want and s.meta["status"] == Status.RECORDING
    gone = "its writer (process"  # the note of a writer known to have ended
    assert any(gone in n for n in s.notes) == (want == Status.INTERRUPTED), s.notes
    assert meta_path.read_bytes() == before  # reported, never rewritten
