"""Atomic writes: all or nothing, and the permissions of a plain write, not of a temp file."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.pipeline.atomic import (
    atomic_dir,
    process_runs,
    process_start_ticks,
    remove_stale_temporaries,
    write_bytes_atomic,
    write_json_atomic,
)
from tests.processes import ended_pid


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


def test_a_written_file_gets_the_mode_of_a_plain_open(tmp_path):
    plain = tmp_path / "plain.bin"
    plain.write_bytes(b"x")
    out = write_bytes_atomic(tmp_path / "result.json", b"{}")
    assert _mode(out) == _mode(plain) == 0o666 & ~_umask()
    assert {p.name for p in tmp_path.iterdir()} == {"plain.bin", "result.json"}


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "result.json"
    write_json_atomic(target, {"a": 1})
    with pytest.raises(TypeError):
        write_json_atomic(target, {"a": object()})
    assert target.read_text() == '{"a":1}'
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


def test_a_built_folder_gets_the_mode_of_a_plain_mkdir(tmp_path):
    (tmp_path / "plain").mkdir()
    with atomic_dir(tmp_path / "session") as d:
        (d / "a.txt").write_text("a")
    assert _mode(tmp_path / "session") == _mode(tmp_path / "plain") == 0o777 & ~_umask()
    assert (tmp_path / "session" / "a.txt").read_text() == "a"


def test_a_failed_folder_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "session") as d:
        (d / "a.txt").write_text("a")
        raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []


def test_json_is_written_without_nan_or_infinity(tmp_path):
    import json
    import math

    path = write_json_atomic(tmp_path / "r.json", {"rms_mm": math.inf, "q": {"a": [math.nan, 1.5]},
                                                   "t": (-math.inf, 2)}, indent=1)

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    doc = json.loads(path.read_text(), parse_constant=refuse)  # a strict parser reads it
    assert doc == {"rms_mm": None, "q": {"a": [None, 1.5]}, "t": [None, 2]}


def test_an_overwrite_cut_between_its_renames_is_undone_by_the_next(tmp_path):
    target = tmp_path / "plan"
    with atomic_dir(target) as d:
        (d / "tree.json").write_text("old")
    # what a process killed after its first rename leaves: the old folder aside, none in place
    os.replace(target, tmp_path / f".plan.old-{ended_pid()}")
    with pytest.raises(FileExistsError):  # restored first, so it is there to refuse
        with atomic_dir(target) as d:
            pass
    assert (target / "tree.json").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["plan"]


def test_a_running_process_folder_aside_is_left_alone(tmp_path):
    from app.pipeline.atomic import restore_interrupted

    aside = tmp_path / f".plan.old-{os.getpid()}"  # this process: its overwrite is under way
    aside.mkdir()
    assert restore_interrupted(tmp_path / "plan") is False
    assert aside.is_dir() and not (tmp_path / "plan").exists()


def test_a_failed_second_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    target = tmp_path / "plan"
    with atomic_dir(target) as d:
        (d / "tree.json").write_text("old")
    real_replace = os.replace
    calls = []

    def replace(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # the new folder into place
            raise OSError("disk gone")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="disk gone"), atomic_dir(target, overwrite=True) as d:
        (d / "tree.json").write_text("new")
    monkeypatch.undo()
    assert (target / "tree.json").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["plan"]


def test_temporaries_of_killed_writers_are_removed_and_nothing_else(tmp_path):
    # a writer killed mid-write (before its rename) leaves its temporary file behind
    code = ("import os, sys; from app.pipeline.atomic import write_bytes_atomic; "
            "os.fsync = lambda fd: os._exit(9); write_bytes_atomic(sys.argv[1], b'x' * 1000)")
    assert subprocess.run([sys.executable, "-c", code, str(tmp_path / "checkpoint.pt")],
                          cwd=Path(__file__).resolve().parents[2]).returncode == 9
    (left,) = tmp_path.glob(".checkpoint.pt.*.tmp")
    dead_pid = left.name.split(".")[3].split("-")[0]
    folder = tmp_path / f".plan.{dead_pid}-abcd1234.partial"  # a folder being built
    folder.mkdir()
    (folder / "mask.nrrd").write_bytes(b"m" * 500)
    recent = tmp_path / f".session.json.{dead_pid}-recent00.tmp"  # perhaps another machine's
    recent.write_bytes(b"r")
    running = tmp_path / f".model.pt.{os.getpid()}-live0000.tmp"  # this process is writing it
    running.write_bytes(b"l")
    (tmp_path / "checkpoint.pt").write_bytes(b"good")
    (tmp_path / ".notes.tmp").write_bytes(b"someone else's")
    old = time.time() - 3600
    for p in (left, folder, running):
        os.utime(p, (old, old))
    assert remove_stale_temporaries(tmp_path) == 1500
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [recent.name, running.name, "checkpoint.pt", ".notes.tmp"])
    assert remove_stale_temporaries(tmp_path / "missing") == 0


@pytest.mark.skipif(not Path(f"/proc/{os.getpid()}/stat").exists(), reason="no /proc (not Linux)")
def test_a_process_start_time_names_one_process():
    """A child started after this process has a later start; an ended one has none."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        mine, theirs = process_start_ticks(os.getpid()), process_start_ticks(child.pid)
        assert isinstance(mine, int) and isinstance(theirs, int) and theirs >= mine
        assert process_start_ticks(child.pid) == theirs  # stable while it runs
    finally:
        child.kill()
        child.wait()
    assert process_start_ticks(child.pid) is None


def test_a_pid_out_of_any_range_may_be_running():
    """A hand-edited pid too large for the system is "cannot tell", not a crash."""
    assert process_runs(2 ** 70) is True
