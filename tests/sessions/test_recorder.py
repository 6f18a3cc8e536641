"""SessionRecorder: a synthetic session read back equal, the flush policy, crashes, results."""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.devices.base import CameraFrame
from app.pipeline.atomic import pid_namespace, process_start_ticks
from app.sessions import (
    SessionError,
    SessionMeta,
    SessionRecorder,
    Status,
    load_session,
    new_session_folder,
    write_result,
)
from app.sessions.recorder import VIDEO_AT_RISK_S
from tests.sessions.synthetic import assert_same_image, em_sample, frame_image, record_synthetic

REPO = Path(__file__).resolve().parents[2]


def test_round_trip_reads_back_equal(tmp_path: Path) -> None:
    _, want = record_synthetic(tmp_path / "s1", seconds=2.0)
    with load_session(tmp_path / "s1") as s:
        assert s.notes == []
        assert s.status == Status.COMPLETE and s.session_id == "s1"
        assert s.meta["case_id"] == "case-7" and s.meta["plan_id"] == "plan-3"
        assert s.meta["extra"] == {"seed": 5}
        assert s.summary == {"outcome": "reached", "rms_mm": 1.25, "landmarks_reached": 3}
        assert s.meta["counts"]["em"] == len(want.em) == 40
        # EM: times, validity, status and quality exactly; poses through the quaternion
        got = s.em.samples()
        assert [g.t_s for g in got] == [w.t_s for w in want.em]
        assert [(g.valid, g.status) for g in got] == [(w.valid, w.status) for w in want.em]
        np.testing.assert_array_equal(s.em.quality, [w.quality for w in want.em])
        assert (~s.em.valid).sum() == 3
        for g, w in zip(got, want.em, strict=True):
            if w.valid:
                np.testing.assert_allclose(g.em_T_tip, w.em_T_tip, rtol=0, atol=1e-12)
                np.testing.assert_array_equal(g.em_T_tip[:3, 3], w.em_T_tip[:3, 3])
            else:
                assert g.em_T_tip is None
        assert np.isnan(s.em.position_mm[~s.em.valid]).all()
        # robot, predictions and events: equal dataclasses
        assert s.robot.states() == want.states
        assert s.robot.commands() == want.commands
        assert s.predictions == want.predictions
        assert s.events == want.events
        # frames: index and times exact, images through MJPG
        assert s.frames.index.tolist() == [f.index for f in want.frames]
        assert s.frames.t_s.tolist() == [f.t_s for f in want.frames]
        for k in (0, 31, 59, 7):  # forward, then backwards (a seek)
            f = s.frame(k)
            assert f is not None and f.index == k and f.t_s == want.frames[k].t_s
            assert_same_image(f.image, want.frames[k].image)


def test_frame_at_gives_last_frame_at_or_before(tmp_path: Path) -> None:
    _, want = record_synthetic(tmp_path / "s", seconds=0.5)
    with load_session(tmp_path / "s") as s:
        t = [f.t_s for f in want.frames]
        assert s.frame_at(t[0] - 1e-6) is None
        assert s.frame_at(t[0]).index == 0
        assert s.frame_at(t[3] + 0.5 * (t[4] - t[3])).index == 3
        assert s.frame_at(t[-1] + 100.0).index == len(t) - 1
        with pytest.raises(IndexError, match="out of range"):
            s.frame(len(t))


def test_video_segments_by_count_and_size_read_back(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path / "s", SessionMeta("c"), video_segment_frames=10)
    sizes = [64] * 25 + [32] * 5
    for k, n in enumerate(sizes):
        rec.record_frame(CameraFrame(float(k), frame_image(k, n), k))
    rec.close()
    assert sorted(p.name for p in (tmp_path / "s").glob("video_*.avi")) == [
        "video_000.avi", "video_001.avi", "video_002.avi", "video_003.avi"]
    with load_session(tmp_path / "s") as s:
        assert s.frames.segment.tolist() == [0] * 10 + [1] * 10 + [2] * 5 + [3] * 5
        for k in (29, 3, 17, 16, 25, 0):
            assert_same_image(s.frame(k).image, frame_image(k, sizes[k]))


def test_never_overwrites_an_existing_folder(tmp_path: Path) -> None:
    record_synthetic(tmp_path / "s", seconds=0.3)
    before = {p.name: p.read_bytes() for p in (tmp_path / "s").iterdir()}
    with pytest.raises(FileExistsError, match="never overwrites"):
        SessionRecorder(tmp_path / "s", SessionMeta("other"))
    assert {p.name: p.read_bytes() for p in (tmp_path / "s").iterdir()} == before
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileExistsError):
        SessionRecorder(tmp_path / "empty", SessionMeta("other"))
    assert list((tmp_path / "empty").iterdir()) == []


def test_new_session_folder_is_fresh(tmp_path: Path) -> None:
    from datetime import UTC, datetime

    when = datetime(2026, 3, 4, 5, 6, 7, tzinfo=UTC)
    a = new_session_folder(tmp_path, "Case 12/b", when=when)
    assert a.name == "20260304-050607_Case-12-b"
    SessionRecorder(a, SessionMeta("Case 12/b")).close()
    b = new_session_folder(tmp_path, "Case 12/b", when=when)
    assert b.name == "20260304-050607_Case-12-b-2" and not b.exists()


def test_exception_marks_aborted(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"):
        with SessionRecorder(tmp_path / "s", SessionMeta("c")) as rec:
            rec.record_event("state", "driving")
            raise RuntimeError("boom")
    assert rec.status == Status.ABORTED
    s = load_session(tmp_path / "s")
    assert s.status == Status.ABORTED and "boom" in s.meta["abort_reason"]
    assert [e.kind for e in s.events] == ["state", "aborted"]
    assert any("aborted" in n for n in s.notes)


def test_status_on_start_and_close_and_closed_recorder_refuses(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path / "s", SessionMeta("c"), clock=lambda: 42.0)
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    assert meta["status"] == Status.RECORDING and meta["format_version"] == 1
    assert meta["ended"] is None
    rec.record_event("hello")
    rec.set_summary(outcome="reached", target_error_mm=np.float64(2.5))
    rec.close()
    rec.close()  # a second close does nothing
    rec.abort("late")  # nor does an abort after close
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    assert meta["status"] == Status.COMPLETE and meta["ended"] is not None
    assert meta["summary"] == {"outcome": "reached", "target_error_mm": 2.5}
    assert load_session(tmp_path / "s").events[0].t_s == 42.0
    with pytest.raises(SessionError, match="closed"):
        rec.record_event("late")
    with pytest.raises(SessionError, match="closed"):
        rec.record_frame(CameraFrame(0.0, frame_image(0), 0))


def test_non_finite_numbers_read_back_as_nan(tmp_path: Path) -> None:
    from app.sessions import PredictionRecord

    with SessionRecorder(tmp_path / "s", SessionMeta("c"), clock=lambda: 1.0) as rec:
        rec.record_prediction(PredictionRecord(
            t_s=0.5, frame_index=3, visible={4: math.nan, 5: 0.9},
            reference_points_cam_mm={5: (1.0, math.nan, 2.0)}, steering={"pitch": math.inf}))
        rec.record_event("state", "driving", t_s=math.nan)
    s = load_session(tmp_path / "s")  # stored as null (JSON has no NaN), read back as NaN
    (p,) = s.predictions
    assert math.isnan(p.visible[4]) and p.visible[5] == 0.9
    assert p.reference_points_cam_mm[5][0] == 1.0 and math.isnan(p.reference_points_cam_mm[5][1])
    assert math.isnan(p.steering["pitch"])
    assert math.isnan(s.events[0].t_s) and s.events[0].kind == "state"


def test_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match="case_id"):
        SessionMeta("  ")
    with pytest.raises(ValueError, match="flush_interval_s"):
        SessionRecorder(tmp_path / "a", SessionMeta("c"), flush_interval_s=0)
    assert not (tmp_path / "a").exists()
    rec = SessionRecorder(tmp_path / "b", {"case_id": "c"})
    with pytest.raises(ValueError, match="uint8"):
        rec.record_frame(CameraFrame(0.0, np.zeros((8, 8), np.uint8), 0))
    with pytest.raises(ValueError, match="kind"):
        rec.record_event("")
    rec.close()


def test_write_result_atomic_and_validated(tmp_path: Path) -> None:
    rec, _ = record_synthetic(tmp_path / "s", seconds=0.2, close=False)
    path = rec.write_result("registration", {"ct_T_em": np.eye(4), "rms_mm": np.float32(1.5),
                                             "bad": math.nan})
    assert path.name == "registration.json"
    for name in ("em", "session", "../x", "Registration", ""):
        with pytest.raises(SessionError, match="result name"):
            rec.write_result(name, {})
    with pytest.raises(TypeError, match="mapping"):
        rec.write_result("x", [1, 2])  # type: ignore[arg-type]
    rec.close()
    write_result(tmp_path / "s", "registration", {"rms_mm": 0.5})  # after close: replaced
    s = load_session(tmp_path / "s")
    assert s.results == {"registration": {"rms_mm": 0.5}}
    assert [e.kind for e in s.events][-1] == "result"
    assert not [p for p in (tmp_path / "s").iterdir() if p.name.startswith(".")]
    with pytest.raises(SessionError, match="not a session"):
        write_result(tmp_path, "x", {})


def test_flush_timer_makes_records_readable_without_close(tmp_path: Path) -> None:
    """Records older than a flush interval are on disk while the recorder is still open."""
    rec, want = record_synthetic(tmp_path / "s", seconds=1.0, close=False,
                                 flush_interval_s=0.2)
    # the timer has run: text flushed, and the video segment closed once its frames have
    # waited VIDEO_AT_RISK_S in OpenCV's buffer (these tiny frames never overflow it)
    time.sleep(VIDEO_AT_RISK_S + 0.2 * 2.5)
    try:
        s = load_session(tmp_path / "s")
        assert s.status == Status.RECORDING and "interrupted" in s.notes[0]
        assert len(s.em) == len(want.em) and len(s.robot) == 2 * len(want.states)
        assert s.predictions == want.predictions and s.events == want.events
        assert len(s.frames) == len(want.frames)
        assert_same_image(s.frame(len(want.frames) - 1).image, want.frames[-1].image)
        s.close()
    finally:
        rec.close()


_CHILD = """
import sys, time
from pathlib import Path
from app.devices.base import CameraFrame
from app.sessions import SessionMeta, SessionRecorder
from tests.sessions.synthetic import em_sample, frame_image

rec = SessionRecorder(Path(sys.argv[1]), SessionMeta("crash"))
print("ready", flush=True)
t0 = time.monotonic()
i = k = 0
while True:
    now = time.monotonic()
    while t0 + i / 20 <= now:
        rec.record_em(em_sample(t0 + i / 20, i)); i += 1
    while t0 + k / 30 <= now:
        rec.record_frame(CameraFrame(t0 + k / 30, frame_image(k), k)); k += 1
    time.sleep(0.002)
"""


def kill_recorder(folder: Path, after_s: float) -> float:
    """Run a real-time recorder (20 Hz EM, 30 Hz frames) in a child, SIGKILL it; kill time."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(folder)], cwd=REPO, env=env,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        time.sleep(after_s)
        t_kill = time.monotonic()  # CLOCK_MONOTONIC is the same in both processes
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    return t_kill


def test_killed_recorder_loses_at_most_one_second(tmp_path: Path) -> None:
    t_kill = kill_recorder(tmp_path / "s", after_s=2.4)
    with load_session(tmp_path / "s") as s:
        # the folder says "recording"; its writer (this host) is dead, so it reads interrupted
        assert s.meta["status"] == Status.RECORDING and s.status == Status.INTERRUPTED
        assert any("has ended: the recording was interrupted" in n for n in s.notes)
        em_lost = t_kill - s.em.t_s[-1]
        video_lost = t_kill - s.frames.t_s[-1]
        print(f"kill -9: EM lost {em_lost:.3f} s, video lost {video_lost:.3f} s")
        assert em_lost < 1.0 and video_lost < 1.0
        assert np.allclose(np.diff(s.em.t_s), 1 / 20) and np.allclose(np.diff(s.frames.t_s),
                                                                        1 / 30)
        assert s.frames.index.tolist() == list(range(len(s.frames)))
        last = s.frame(len(s.frames) - 1)
        assert_same_image(last.image, frame_image(len(s.frames) - 1))


def test_set_summary_saves_the_outcome_before_the_session_ends(tmp_path: Path) -> None:
    from app.sessions.reader import read_session_json

    rec = SessionRecorder(tmp_path / "s", SessionMeta("case"))
    rec.set_summary(outcome="done", completion_time_s=42.0)
    meta = read_session_json(tmp_path / "s")  # a crash from here on keeps the outcome
    assert meta["status"] == "recording"
    assert meta["summary"] == {"outcome": "done", "completion_time_s": 42.0}
    rec.close()


def test_flush_flushes_every_stream_and_the_video_although_one_fails(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.devices.base import RobotState

    rec = SessionRecorder(tmp_path / "s", SessionMeta("c"), flush_interval_s=3600.0)
    rec._video.max_at_risk_s = 0.0  # any frame in OpenCV's buffer is due: tick closes the segment
    real_fsync = os.fsync
    em_fd = rec._em.file.fileno()

    def fsync(fd: int) -> None:  # the disk fails for em.csv alone
        if fd == em_fd:
            raise OSError(errno.EIO, "Input/output error")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    for i in range(5):
        rec.record_em(em_sample(float(i), i))
        rec.record_robot_state(RobotState(float(i), 1.0 * i, 0.0, 0.0, 0.0))
        rec.record_event("tick", t_s=float(i))
        rec.record_frame(CameraFrame(float(i), frame_image(i), i))
    with pytest.raises(OSError, match="Input/output"):  # the first failure, after the rest
        rec.flush()
    assert isinstance(rec.error, OSError) and rec.error.errno == errno.EIO
    with load_session(tmp_path / "s") as s:  # what a kill now would leave
        assert len(s.robot) == 5 and len(s.events) == 5
        assert len(s.frames) == 5  # the segment was closed, so its frames are on disk
    monkeypatch.setattr(os, "fsync", real_fsync)
    rec.close()


def test_close_can_be_retried_when_session_json_cannot_be_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import app.sessions.recorder as recorder_module
    from app.sessions import SessionIndex

    index = SessionIndex(tmp_path)
    rec = SessionRecorder(tmp_path / "s", SessionMeta("c"), index=index)
    rec.record_event("hello", t_s=1.0)
    real = recorder_module.write_json_atomic

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recorder_module, "write_json_atomic", disk_full)
    with pytest.raises(OSError, match="No space left"):
        rec.close({"outcome": "reached"})
    assert rec.status == Status.RECORDING and not rec.closed  # as session.json still says
    assert json.loads((tmp_path / "s" / "session.json").read_text())["status"] == "recording"
    assert isinstance(rec.error, OSError) and rec.error.errno == errno.ENOSPC
    with pytest.raises(SessionError, match="closed"):  # the streams are closed all the same
        rec.record_event("late")
    monkeypatch.setattr(recorder_module, "write_json_atomic", real)
    rec.close()  # space freed: the retry saves the ending
    assert rec.status == Status.COMPLETE and rec.closed
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    assert meta["status"] == Status.COMPLETE and meta["summary"] == {"outcome": "reached"}
    assert "No space left" in meta["write_error"]
    assert index.get("s").status == Status.COMPLETE
    s = load_session(tmp_path / "s")
    assert [e.kind for e in s.events] == ["hello"]
    assert any("writing the session failed" in n and "No space left" in n for n in s.notes)


def test_a_write_error_in_the_flush_timer_is_kept_in_error(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = SessionRecorder(tmp_path / "s", SessionMeta("c"), flush_interval_s=0.02)
    assert rec.error is None
    real_fsync = os.fsync

    def disk_full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    rec.record_event("hello", t_s=1.0)  # buffered: only the timer's flush can fail
    deadline = time.monotonic() + 5.0
    while rec.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert isinstance(rec.error, OSError) and rec.error.errno == errno.ENOSPC
    first = rec.error
    rec.record_event("later", t_s=2.0)
    rec.flush()  # writing works again, but records may have been lost: the error stays
    assert rec.error is first
    rec.close()
    assert "No space left" in json.loads((tmp_path / "s" / "session.json").read_text())[
        "write_error"]


def test_session_json_names_its_writer(tmp_path: Path) -> None:
    import socket

    rec = SessionRecorder(tmp_path / "s", SessionMeta("c"))
    writer = json.loads((tmp_path / "s" / "session.json").read_text())["writer"]
    assert writer["host"] == socket.gethostname() and writer["pid"] == os.getpid()
    assert writer["boot_id"] is None or isinstance(writer["boot_id"], str)
    assert writer["started"] is None or writer["started"] == process_start_ticks(os.getpid())
    assert writer["pid_ns"] is None or writer["pid_ns"] == pid_namespace()
    assert load_session(tmp_path / "s").status == Status.RECORDING  # its writer runs
    rec.close()
    assert json.loads((tmp_path / "s" / "session.json").read_text())["write_error"] is None
