"""SessionIndex: updated by the recorder, listed and queried, rebuilt, safe from two threads."""

from __future__ import annotations

import json
import shutil
import sqlite3
import threading
from pathlib import Path

import pytest

from app.sessions import SessionError, SessionIndex, SessionMeta, SessionRecorder, Status
from app.sessions.index import SCHEMA_VERSION
from tests.sessions.synthetic import record_synthetic


def test_recorder_updates_the_index_on_start_and_close(tmp_path: Path) -> None:
    index = SessionIndex(tmp_path)
    rec = SessionRecorder(tmp_path / "a", SessionMeta("case-1", plan_id="p"), index=index)
    e = index.get("a")
    assert e.status == e.outcome == Status.RECORDING and e.ended is None
    assert e.folder == "a" and e.case_id == "case-1" and e.plan_id == "p"
    rec.set_summary(outcome="done", target_error_mm=3.5, completion_time_s=181.0,
                    landmarks_reached=["RMB", "LMB"])
    rec.close()
    e = index.get("a")
    assert (e.status, e.outcome, e.target_error_mm, e.completion_time_s,
            e.landmarks_reached) == (Status.COMPLETE, "done", 3.5, 181.0, 2)
    assert e.rms_mm is None and e.ended is not None
    rec.write_result("registration", {"rms_mm": 1.75})
    assert index.update(tmp_path / "a").rms_mm == 1.75  # rms falls back to registration.json


def test_list_newest_first_and_filters(tmp_path: Path) -> None:
    index = SessionIndex(tmp_path)
    for name, case in (("s1", "A"), ("s2", "B"), ("s3", "A")):
        SessionRecorder(tmp_path / name, SessionMeta(case), index=index).close()
    with pytest.raises(RuntimeError):
        with SessionRecorder(tmp_path / "s4", SessionMeta("A"), index=index):
            raise RuntimeError("robot fault")
    assert [e.session_id for e in index.list()] == ["s4", "s3", "s2", "s1"]
    assert [e.session_id for e in index.list(case_id="A")] == ["s4", "s3", "s1"]
    assert [e.session_id for e in index.list(status=Status.ABORTED)] == ["s4"]
    assert [e.session_id for e in index.list(limit=2)] == ["s4", "s3"]
    assert index.folder_of("s2") == tmp_path / "s2"
    with pytest.raises(KeyError, match="no session 'nope'"):
        index.get("nope")
    assert index.remove("s2") and not index.remove("s2")


def test_rebuild_from_folders(tmp_path: Path) -> None:
    record_synthetic(tmp_path / "x", seconds=0.2)
    record_synthetic(tmp_path / "y", seconds=0.2, close=False)[0].abort("e-stop")
    (tmp_path / "not-a-session").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "session.json").write_text("{")
    index = SessionIndex(tmp_path)
    assert index.list() == []
    assert index.rebuild() == 2
    by_id = {e.session_id: e for e in index.list()}
    assert by_id["x"].outcome == "reached" and by_id["x"].rms_mm == 1.25
    assert by_id["x"].landmarks_reached == 3
    assert by_id["y"].status == Status.ABORTED
    (tmp_path / "sessions.db").unlink()
    assert SessionIndex(tmp_path).rebuild() == 2  # losing the database loses nothing
    # a session whose summary holds odd values is indexed without them, not refused
    record_synthetic(tmp_path / "odd", seconds=0.2)
    meta = json.loads((tmp_path / "odd" / "session.json").read_text())
    meta["summary"]["landmarks_reached"] = "RB1"
    (tmp_path / "odd" / "session.json").write_text(json.dumps(meta))
    record_synthetic(tmp_path / "odder", seconds=0.2)
    meta = json.loads((tmp_path / "odder" / "session.json").read_text())
    meta["summary"] = ["not", "a", "mapping"]
    (tmp_path / "odder" / "session.json").write_text(json.dumps(meta))
    assert index.rebuild() == 4
    by_id = {e.session_id: e for e in index.list()}
    assert by_id["odd"].landmarks_reached is None and by_id["odd"].rms_mm == 1.25
    assert by_id["odder"].outcome == Status.COMPLETE and by_id["odder"].rms_mm is None


def test_sync_adds_unindexed_folders_and_forgets_gone_ones(tmp_path: Path) -> None:
    index = SessionIndex(tmp_path)
    SessionRecorder(tmp_path / "kept", SessionMeta("A"), index=index).close()
    SessionRecorder(tmp_path / "deleted", SessionMeta("A"), index=index).close()
    record_synthetic(tmp_path / "unindexed", seconds=0.2)  # e.g. written by `spreg traverse`
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "session.json").write_text("{")
    (tmp_path / "kept" / "session.json").write_text("{")  # indexed ones are not read again
    for f in sorted((tmp_path / "deleted").iterdir()):
        f.unlink()
    (tmp_path / "deleted").rmdir()
    assert index.sync() == (1, 1)
    assert sorted(e.session_id for e in index.list()) == ["kept", "unindexed"]
    assert index.get("unindexed").outcome == "reached"
    assert index.sync() == (0, 0)
    # indexed while recording, ended without the index (a crash, another process): read again
    rec = SessionRecorder(tmp_path / "ended", SessionMeta("A"))
    index.update(tmp_path / "ended")
    rec.close({"outcome": "done"})
    assert index.get("ended").status == Status.RECORDING
    assert index.sync() == (1, 0)
    assert (index.get("ended").status, index.get("ended").outcome) == (Status.COMPLETE, "done")


def test_two_threads_at_once(tmp_path: Path) -> None:
    for i in range(12):
        SessionRecorder(tmp_path / f"s{i:02d}", SessionMeta(f"c{i % 3}")).close()
    index = SessionIndex(tmp_path)
    errors: list[BaseException] = []

    def work(names: list[str]) -> None:
        try:
            for n in names:
                index.update(tmp_path / n)
                index.list()
                index.get(n)
        except BaseException as e:  # reported below
            errors.append(e)

    names = [f"s{i:02d}" for i in range(12)]
    threads = [threading.Thread(target=work, args=(names[j::2],)) for j in range(2)]
    for t in threads:
        t.start()
    index.rebuild()  # a third writer meanwhile
    for t in threads:
        t.join()
    assert errors == []
    assert len(index.list()) == 12 and len(index.list(case_id="c1")) == 4


def test_schema_version(tmp_path: Path) -> None:
    index = SessionIndex(tmp_path)
    assert index.schema_version() == SCHEMA_VERSION
    SessionIndex(tmp_path)  # opening again keeps one version row
    with sqlite3.connect(tmp_path / "sessions.db") as con:
        assert con.execute("SELECT COUNT(*) FROM schema_version").fetchone()[0] == 1
        con.execute("UPDATE schema_version SET version = 99")
    with pytest.raises(SessionError, match="schema version 99 is newer"):
        SessionIndex(tmp_path)


def test_session_outside_root_keeps_its_path(tmp_path: Path) -> None:
    index = SessionIndex(tmp_path / "root")
    SessionRecorder(tmp_path / "elsewhere", SessionMeta("c"), index=index).close()
    e = index.get("elsewhere")
    assert Path(e.folder).is_absolute() and Path(e.folder) == (tmp_path / "elsewhere").resolve()
    assert index.folder_of("elsewhere") == (tmp_path / "elsewhere").resolve()


def _patch_session_json(folder: Path, **values: object) -> None:
    path = folder / "session.json"
    path.write_text(json.dumps(dict(json.loads(path.read_text()), **values)))


def test_sync_keeps_a_renamed_folder(tmp_path: Path) -> None:
    index = SessionIndex(tmp_path)
    record_synthetic(tmp_path / "s1", seconds=0.2, index=index)
    (tmp_path / "s1").rename(tmp_path / "s1-renamed")  # still session id "s1" inside
    assert index.sync() == (1, 1)
    assert [(e.session_id, e.folder) for e in index.list()] == [("s1", "s1-renamed")]
    assert index.sync() == (0, 0)
    assert index.folder_of("s1") == tmp_path / "s1-renamed"


def test_copied_folder_is_indexed_once_whichever_way_it_is_found(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    index = SessionIndex(tmp_path)
    record_synthetic(tmp_path / "b-copy", seconds=0.2)
    _patch_session_json(tmp_path / "b-copy", session_id="s1")
    assert index.sync() == (1, 0)  # only the copy exists yet
    shutil.copytree(tmp_path / "b-copy", tmp_path / "s1")  # the folder named as its id
    shutil.copytree(tmp_path / "b-copy", tmp_path / "a-copy")
    with caplog.at_level("WARNING", logger="app.sessions.index"):
        assert index.sync() == (1, 0)  # the folder named as the id replaces the copy
    assert [e.folder for e in index.list()] == ["s1"]
    assert "session id s1 is in 3 folders: indexed s1" in caplog.text
    assert index.sync() == (0, 0) and [e.folder for e in index.list()] == ["s1"]
    assert index.rebuild() == 1 and [e.folder for e in index.list()] == ["s1"]
    shutil.rmtree(tmp_path / "s1")  # no folder named as the id: the first by name
    assert index.sync() == (1, 1) and [e.folder for e in index.list()] == ["a-copy"]
    assert index.rebuild() == 1 and [e.folder for e in index.list()] == ["a-copy"]


def test_values_of_the_wrong_type_are_indexed_empty_or_the_folder_skipped(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    odd = {"plan_dict": {"plan_id": {"a": 1}}, "ended_num": {"ended": 5},
           "version_list": {"software_version": ["x"]},
           "outcome_dict": {"summary": {"outcome": {"x": 1}, "landmarks_reached": 1e300}},
           "huge_int": {"summary": {"target_error_mm": 10 ** 400, "landmarks_reached": 2.5}},
           "negative": {"summary": {"landmarks_reached": -1, "rms_mm": True}}}
    for name, values in odd.items():
        record_synthetic(tmp_path / name, seconds=0.2)
        _patch_session_json(tmp_path / name, **values)
    record_synthetic(tmp_path / "status_num", seconds=0.2)
    _patch_session_json(tmp_path / "status_num", status=3)
    index = SessionIndex(tmp_path)
    with caplog.at_level("WARNING", logger="app.sessions.index"):
        assert index.rebuild() == len(odd)
    assert "not indexed" in caplog.text and "status must be a string" in caplog.text
    by_id = {e.session_id: e for e in index.list()}
    assert sorted(by_id) == sorted(odd)  # status_num skipped, the others indexed
    assert by_id["plan_dict"].plan_id is None and by_id["ended_num"].ended is None
    assert by_id["version_list"].software_version is None
    assert by_id["outcome_dict"].outcome == Status.COMPLETE
    assert by_id["outcome_dict"].landmarks_reached is None
    assert by_id["huge_int"].target_error_mm is None
    assert by_id["huge_int"].landmarks_reached is None
    assert by_id["negative"].landmarks_reached is None and by_id["negative"].rms_mm is None
    (tmp_path / "sessions.db").unlink()
    index = SessionIndex(tmp_path)
    assert index.sync() == (len(odd), 0) and len(index.list()) == len(odd)


def test_index_reports_a_recording_whose_writer_died_as_interrupted(tmp_path: Path) -> None:
    import os
    import socket
    import subprocess
    import sys

    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                           capture_output=True, text=True, check=True)
    index = SessionIndex(tmp_path)
    rec = SessionRecorder(tmp_path / "s", SessionMeta("c"))
    assert index.update(tmp_path / "s").status == Status.RECORDING  # this process writes it
    writer = json.loads((tmp_path / "s" / "session.json").read_text())["writer"]
    assert writer["host"] == socket.gethostname() and writer["pid"] == os.getpid()
    rec.close()
    _patch_session_json(tmp_path / "s", status=Status.RECORDING, ended=None,
                        writer=dict(writer, pid=int(child.stdout)))  # as a killed one leaves
    assert index.sync() == (1, 0)  # indexed as recording: read again
    e = index.get("s")
    assert e.status == e.outcome == Status.INTERRUPTED
    assert index.list(status=Status.INTERRUPTED) == [e]


def test_the_index_and_the_report_read_a_summary_alike(tmp_path: Path) -> None:
    """An aborted survey has no completion time, and fields no number can be read from are
    left empty, in the Review table and in the report alike (the report used to raise)."""
    from app.sessions.report import session_figures

    index = SessionIndex(tmp_path)
    rec = SessionRecorder(tmp_path / "a", SessionMeta("case-1"), index=index)
    rec.set_summary(outcome="aborted", completion_time_s=300.0, target_error_mm=10 ** 400,
                    landmarks_reached="x", rms_mm=1.5)
    rec.close()
    e, f = index.get("a"), session_figures(tmp_path / "a")
    assert (e.outcome, e.completion_time_s, e.target_error_mm, e.landmarks_reached,
            e.rms_mm) == ("aborted", None, None, None, 1.5)
    assert (f.outcome, f.completion_time_s, f.target_error_mm, f.landmarks_reached,
            f.rms_mm) == ("aborted", None, None, None, 1.5)
