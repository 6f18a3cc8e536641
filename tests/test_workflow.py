"""The workflow state machine without a browser: order, control, one drive, sessions, export.

A real small phantom is loaded and planned; the drive is :mod:`tests.workflow_fakes`' scripted
survey along the plan's route (placed by a known ``em_T_ct``); registration is the real DA-ICP.
"""

from __future__ import annotations

import io
import json
import signal
import socket
import threading
import time
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.pipeline.phantom import SIZES, PhantomConfig, cached_phantom
from app.sessions import SessionIndex, load_session
from app.workflow import Step, StepStatus, Workflow, WorkflowError
from tests.workflow_fakes import EM_T_CT, ScriptedBackend

OP, OBS = "operator", "observer"


@pytest.fixture(scope="module")
def phantom_dir(tmp_path_factory) -> Path:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SPREG_CACHE", str(tmp_path_factory.mktemp("cache")))
        return cached_phantom(PhantomConfig(seed=0, spacing_mm=SIZES["small"]))


@pytest.fixture(scope="module")
def real_plan(phantom_dir):
    from app.pipeline.plan import make_plan
    from app.pipeline.volume import load_ct

    return make_plan(load_ct(phantom_dir / "dicom"))


@pytest.fixture
def fast_plan(monkeypatch, real_plan):
    """make_plan returns the module's (real) plan of the same CT: planning once per module."""
    import app.pipeline.plan as plan_module

    calls = []

    def cached(ct, **kw):
        calls.append(kw)
        kw["progress"](0.5, "segmentation: cached")
        return real_plan

    monkeypatch.setattr(plan_module, "make_plan", cached)
    return calls


def _wf(tmp_path, phantom_dir, backend=None) -> Workflow:
    wf = Workflow(ct_roots=[phantom_dir], sessions_root=tmp_path / "sessions",
                  backend=backend or ScriptedBackend(), case_id="phantom0")
    wf.client_joined(OP)
    wf.client_joined(OBS)
    wf.request_control(OP)
    return wf


def _wait_for(condition, timeout_s: float = 90.0, why=lambda: "condition"):
    """``condition()``'s first truthy value, polled until ``timeout_s`` of wall time."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    pytest.fail(f"{why()}: not reached in {timeout_s} s")


def _wait(wf: Workflow, step: Step, *statuses: StepStatus, timeout_s: float = 60.0):
    def reached():
        v = wf.snapshot().step(step)
        return v if v.status in statuses else None

    return _wait_for(reached, timeout_s,
                     lambda: f"{step.value} did not reach {statuses}: {wf.snapshot().step(step)}")


def _to_model(wf: Workflow, phantom_dir: Path) -> None:
    wf.load_ct_path(OP, str(phantom_dir / "dicom"))
    assert _wait(wf, Step.LOAD_CT, StepStatus.DONE, StepStatus.FAILED).status is StepStatus.DONE
    wf.start_plan(OP)
    assert _wait(wf, Step.PLAN, StepStatus.DONE, StepStatus.FAILED).status is StepStatus.DONE
    wf.start_model(OP)
    assert _wait(wf, Step.MODEL, StepStatus.DONE, StepStatus.FAILED).status is StepStatus.DONE


def _drive_and_register(wf: Workflow) -> None:
    assert wf.start_drive(OP)
    assert _wait(wf, Step.DRIVE, StepStatus.DONE, StepStatus.FAILED).status is StepStatus.DONE
    wf.start_register(OP)
    v = _wait(wf, Step.REGISTER, StepStatus.DONE, StepStatus.FAILED)
    assert v.status is StepStatus.DONE, v


def test_whole_procedure_records_registers_and_exports(tmp_path, phantom_dir, fast_plan):
    from app.pipeline.export import read_itk_tfm, read_transform_json

    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)
    snap = wf.snapshot()
    assert "branches" in snap.step(Step.PLAN).message and "RMB" in snap.plan_summary
    assert snap.ct["Size"].startswith("204 x 152 x 148")
    _drive_and_register(wf)
    reg = wf.snapshot().registration
    assert reg.state == "pending" and reg.confidence == "high" and reg.rms_mm < 1.0
    assert reg.target_error_mm < 1.0  # against the scripted truth em_T_ct
    wf.accept_registration(OP)
    err = wf.ct_T_em @ EM_T_CT  # identity when exact: 0.01 rad, 1 mm
    np.testing.assert_allclose(err[:3, :3], np.eye(3), atol=0.01)
    assert np.linalg.norm(err[:3, 3]) < 1.0

    files = {fmt: wf.export_download(OP, fmt) for fmt in ("json", "tfm", "dicom-reg")}
    for fmt, f in files.items():
        (tmp_path / f.filename).write_bytes(f.content)
        assert f.filename.startswith(wf.snapshot().session_id), fmt
    np.testing.assert_allclose(read_itk_tfm(tmp_path / files["tfm"].filename), wf.ct_T_em,
                               atol=1e-9)
    back = read_transform_json(tmp_path / files["json"].filename)
    np.testing.assert_allclose(back.ct_T_em, wf.ct_T_em, atol=1e-12)
    assert files["dicom-reg"].content[128:132] == b"DICM"
    assert wf.snapshot().step(Step.EXPORT).status is StepStatus.DONE

    # the session: recorded, closed, indexed, with the accepted registration and the exports
    index = SessionIndex(tmp_path / "sessions")
    (entry,) = index.list()
    assert entry.case_id == "phantom0" and entry.status == "complete"
    assert entry.outcome == "done" and entry.rms_mm == pytest.approx(reg.rms_mm)
    assert entry.target_error_mm == pytest.approx(reg.target_error_mm)
    session = load_session(index.folder_of(entry.session_id))
    assert session.results["registration"]["accepted"] is True
    assert len(session.results["exports"]["exports"]) == 3


def test_real_planning_reports_progress_and_can_be_cancelled(tmp_path, phantom_dir):
    wf = _wf(tmp_path, phantom_dir)
    wf.load_ct_path(OP, str(phantom_dir / "dicom"))
    _wait(wf, Step.LOAD_CT, StepStatus.DONE)
    wf.start_plan(OP)
    seen = set()
    while wf.snapshot().step(Step.PLAN).status is StepStatus.RUNNING:
        seen.add(round(wf.snapshot().step(Step.PLAN).progress, 1))
        time.sleep(0.05)
    v = wf.snapshot().step(Step.PLAN)
    assert v.status is StepStatus.DONE and v.progress == 1.0
    assert len(seen) >= 3 and wf.route.ids[0] == 0
    wf.start_plan(OP)
    with pytest.raises(WorkflowError, match="is not running"):  # another step's Cancel
        wf.cancel(OP, Step.MODEL)
    wf.cancel(OP, Step.PLAN)
    v = _wait(wf, Step.PLAN, StepStatus.IDLE, StepStatus.DONE)
    assert v.status is StepStatus.IDLE and "cancelled" in v.message
    with pytest.raises(WorkflowError, match="Plan is not done"):
        wf.start_model(OP)
    wf.start_plan(OP)
    wf.close()  # shutting down cancels the planning and waits for it
    assert wf.snapshot().busy is None and wf.snapshot().step(Step.PLAN).status is StepStatus.IDLE


def test_each_ct_loaded_names_its_case_without_the_file_name(tmp_path, phantom_dir):
    from app.ct_source import case_id_of
    from app.pipeline.volume import SeriesInfo, load_ct

    wf = Workflow(ct_roots=[phantom_dir], sessions_root=tmp_path / "sessions",
                  backend=ScriptedBackend())  # no case id given: each CT names its own
    wf.client_joined(OP)
    wf.request_control(OP)
    wf.load_ct_path(OP, str(phantom_dir / "dicom"))
    v = _wait(wf, Step.LOAD_CT, StepStatus.DONE, StepStatus.FAILED)
    info = load_ct(phantom_dir / "dicom").info
    assert wf.case_id == case_id_of(info) and wf.case_id.startswith("ct-")
    assert "dicom" not in v.message and wf.case_id in v.message
    other = SeriesInfo(source_path="b", source_format="nrrd", series_instance_uid="1.2.4")
    assert case_id_of(other) != wf.case_id  # another CT, another case


def _slow_oracle(backend, monkeypatch, seen: list, delay_s: float) -> None:
    """The backend's oracle, taking ``delay_s`` of wall time per frame (a busy machine's
    network); ``seen`` gets the time stamp of each frame it perceives."""
    make = backend.make_perceiver

    class Slow:
        def __init__(self, inner):
            self.inner = inner

        def predict(self, image, t_s, frame_index):
            seen.append(t_s)
            time.sleep(delay_s)
            return self.inner.predict(image, t_s, frame_index)

    monkeypatch.setattr(backend, "make_perceiver", lambda *a: Slow(make(*a)))


@pytest.mark.parametrize("paced", [True, False])
def test_the_simulated_world_waits_for_a_slow_perceiver(tmp_path, phantom_dir, fast_plan,
                                                        monkeypatch, paced):
    from app.workflow_backend import PACE_HZ, SimBackend

    backend = SimBackend(tmp_path / "absent.pt", pace_hz=PACE_HZ if paced else None)
    seen: list[float] = []
    _slow_oracle(backend, monkeypatch, seen, delay_s=0.3)  # 3 frames/s: too slow for 15 Hz
    wf = _wf(tmp_path, phantom_dir, backend)
    _to_model(wf, phantom_dir)
    assert wf.start_drive(OP)
    (events,) = _wait_for(lambda: list((tmp_path / "sessions").glob("*/events.jsonl")))

    def read_kinds() -> list[str]:
        return [json.loads(line)["kind"] for line in events.read_text().splitlines()]

    # count perceived frames, not wall-clock seconds: a busy host perceives fewer per second
    _wait_for(lambda: len(seen) >= 7 and (paced or "watchdog" in read_kinds()))
    drive = wf.snapshot().drive
    wf.stop_drive(OP)
    _wait(wf, Step.DRIVE, StepStatus.DONE, StepStatus.FAILED)
    gaps = np.diff(seen[1:7])  # simulated seconds between the first frames it perceived
    assert len(gaps) == 5
    kinds = read_kinds()
    if paced:  # the world never ran more than 1/15 s past what the autopilot saw: no stop
        assert "watchdog" not in kinds and drive.state == "running", (kinds, drive)
        # it perceived at least 15 times per simulated second: the moments it took a frame
        # are at most 1/15 s apart, and each frame it took is the newest, up to one camera
        # period older than that moment
        period = 1.0 / backend.camera_rate_hz
        assert gaps.mean() <= 1.0 / PACE_HZ + period / len(gaps) + 1e-6
        assert gaps.max() <= 1.0 / PACE_HZ + period + 1e-6
        assert drive.real_time_factor < 0.5 and drive.elapsed_s < 2.0
    else:  # the world ran on while the network was busy: the watchdog stopped the robot
        assert "watchdog" in kinds, kinds
        assert gaps.max() > 0.25


def test_the_pace_gives_way_to_the_control_loop_only_as_far_as_the_watchdog_allows(tmp_path):
    from app.survey import SurveyConfig
    from app.workflow_backend import PACE_HZ, SimBackend

    assert PACE_HZ == SurveyConfig.camera_rate_hz  # the rate the benchmarked surveys perceive at
    backend = SimBackend(tmp_path / "absent.pt")
    assert backend.pace_for(1.0) == backend.pace_for(0.25) == PACE_HZ
    # at 4 x the 30 Hz control loop takes 7.5 frames per simulated second at most, but the
    # pace stays where a prediction (two windows and a camera period old at worst) is still
    # inside the watchdog's limit
    from app.autopilot import AutopilotConfig

    watchdog = AutopilotConfig().watchdog_s
    for speed in (2.0, 3.0, 4.0, 8.0):
        pace = backend.pace_for(speed)
        assert 2.0 / pace + 1.0 / backend.camera_rate_hz <= 0.9 * watchdog + 1e-9
        assert pace <= PACE_HZ
    assert backend.pace_for(4.0) == pytest.approx(backend.safe_pace_hz())
    assert backend.safe_pace_hz() < PACE_HZ
    fast_camera = SimBackend(tmp_path / "absent.pt", camera_rate_hz=60.0)
    assert fast_camera.pace_for(8.0) == pytest.approx(2.0 / (0.9 * watchdog - 1.0 / 60.0))
    assert SimBackend(tmp_path / "absent.pt", pace_hz=None).pace_for(4.0) is None
    with pytest.raises(ValueError, match="pace_hz"):
        SimBackend(tmp_path / "absent.pt", pace_hz=0.0)
    with pytest.raises(ValueError, match="camera_rate_hz 10 is below pace_hz 15"):
        SimBackend(tmp_path / "absent.pt", camera_rate_hz=10.0)


def test_model_trained_for_this_patient_in_the_background(tmp_path, phantom_dir, fast_plan):
    from app.pipeline.amapt.patient import PatientTrainingConfig
    from app.pipeline.amapt.predictor import AmaptPredictor
    from app.pipeline.amapt.quantize import int8_engine
    from app.workflow_backend import TRAIN_KIND, SimBackend

    tiny = PatientTrainingConfig(n_frames=40, image_px=64, batch_size=8, d_model=16,
                                 head_hidden=32, max_steps=4)
    backend = SimBackend(tmp_path / "no-weights.pt", models_root=tmp_path / "models",
                         training=tiny)
    assert backend.model_choices() == ("oracle", TRAIN_KIND)
    wf = _wf(tmp_path, phantom_dir, backend)
    wf.load_ct_path(OP, str(phantom_dir / "dicom"))
    _wait(wf, Step.LOAD_CT, StepStatus.DONE)
    wf.start_plan(OP)
    _wait(wf, Step.PLAN, StepStatus.DONE)
    with pytest.raises(WorkflowError, match="outside 1..600"):
        wf.start_model(OP, TRAIN_KIND, train_minutes=0.0)
    assert "trains AMAPT" in backend.model_note(TRAIN_KIND)

    wf.start_model(OP, TRAIN_KIND, train_minutes=5)  # cancelled while it renders or trains
    wf.cancel(OP)
    v = _wait(wf, Step.MODEL, StepStatus.IDLE, StepStatus.DONE, StepStatus.FAILED)
    assert v.status is StepStatus.IDLE and "cancelled" in v.message

    wf.start_model(OP, TRAIN_KIND, train_minutes=5)
    messages = set()
    while wf.snapshot().step(Step.MODEL).status is StepStatus.RUNNING:
        messages.add(wf.snapshot().step(Step.MODEL).message.split(" ")[0])
        time.sleep(0.01)
    v = wf.snapshot().step(Step.MODEL)
    assert v.status is StepStatus.DONE, v
    assert {"rendering", "training:"} <= messages
    snap = wf.snapshot()
    assert snap.model_kind == TRAIN_KIND and "trained on 40 frames" in snap.model_note
    # spreg train's calibration makes the patient's model run its backbone in int8
    assert ("8-bit integers" in snap.model_note) == (int8_engine() is not None)
    (run,) = (tmp_path / "models").iterdir()  # the cancelled run left nothing behind
    assert (run / "model" / "model.pt").is_file() and (run / "model" / "history.json").is_file()
    perceiver = backend.make_perceiver(TRAIN_KIND, wf._prepared, wf._plan, None)
    assert isinstance(perceiver, AmaptPredictor)


def test_patient_training_starts_from_shipped_weights_of_the_same_network(tmp_path):
    from app.pipeline.amapt.model import AmaptModel, save_model
    from app.pipeline.amapt.patient import PatientTrainingConfig
    from app.workflow_backend import TRAIN_KIND, SimBackend

    shipped = save_model(AmaptModel("resnet18", 300, 16, (64, 64), 32), tmp_path / "w.pt")
    same = PatientTrainingConfig(image_px=64, d_model=16, head_hidden=32)
    backend = SimBackend(shipped, training=same)
    assert backend.start_weights(same) == str(shipped)
    assert "starting from the shipped weights" in backend.model_note(TRAIN_KIND)
    assert backend.start_weights(replace(same, image_px=96)) is None  # another network
    assert backend.start_weights(replace(same, init_weights="mine.pt")) == "mine.pt"
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    assert SimBackend(tmp_path / "bad.pt").start_weights(same) is None
    assert SimBackend(tmp_path / "absent.pt").start_weights(same) is None
    no_weights = SimBackend(tmp_path / "absent.pt")
    assert "from random weights" in no_weights.model_note(TRAIN_KIND)
    assert "from random weights" in SimBackend(shipped, training=replace(
        same, d_model=32)).model_note(TRAIN_KIND)  # shipped weights of another network


def test_actions_out_of_order_are_refused_with_a_hint(tmp_path, phantom_dir, fast_plan):
    wf = _wf(tmp_path, phantom_dir)
    for action, match in ((lambda: wf.start_plan(OP), "Load CT is not done"),
                          (lambda: wf.start_model(OP), "Plan is not done"),
                          (lambda: wf.start_drive(OP), "Model is not done"),
                          (lambda: wf.start_register(OP), "no finished drive"),
                          (lambda: wf.accept_registration(OP), "no registration awaits"),
                          (lambda: wf.export_download(OP, "tfm"), "not accepted"),
                          (lambda: wf.push_igtl(OP, "127.0.0.1", 18944), "not accepted"),
                          (lambda: wf.pause_drive(OP), "not running")):
        with pytest.raises(WorkflowError, match=match) as e:
            action()
        assert e.value.hint, match
    _to_model(wf, phantom_dir)
    wf.start_plan(OP)  # redoing a step resets the later ones
    _wait(wf, Step.PLAN, StepStatus.DONE)
    assert wf.snapshot().step(Step.MODEL).status is StepStatus.IDLE


def test_only_the_controller_may_act_and_control_passes_explicitly(tmp_path, phantom_dir):
    wf = _wf(tmp_path, phantom_dir)
    with pytest.raises(WorkflowError, match="you are observing"):
        wf.load_ct_path(OBS, str(phantom_dir / "dicom"))
    for action in (lambda: wf.start_plan(OBS), lambda: wf.start_drive(OBS),
                   lambda: wf.stop_drive(OBS), lambda: wf.export_download(OBS, "json"),
                   lambda: wf.release_control(OBS), lambda: wf.pass_control(OBS, OBS)):
        with pytest.raises(WorkflowError, match="has control"):
            action()
    with pytest.raises(WorkflowError, match="has control"):
        wf.request_control(OBS)  # never taken away from a connected controller
    with pytest.raises(WorkflowError, match="not connected"):
        wf.pass_control(OP, "nobody")
    wf.pass_control(OP, OBS)
    assert wf.snapshot().controller == OBS
    with pytest.raises(WorkflowError, match="observing"):
        wf.start_plan(OP)
    wf.release_control(OBS)
    assert wf.snapshot().controller is None
    with pytest.raises(WorkflowError, match="nobody has control"):
        wf.start_plan(OP)
    wf.request_control(OP)
    wf.client_left(OP)  # a controller that disconnects frees control
    assert wf.snapshot().controller is None and wf.snapshot().clients == (OBS,)


def test_concurrent_start_presses_start_exactly_one_drive(tmp_path, phantom_dir, fast_plan):
    backend = ScriptedBackend(hold_at=200, open_delay_s=0.2)
    wf = _wf(tmp_path, phantom_dir, backend)
    _to_model(wf, phantom_dir)
    barrier = threading.Barrier(8)
    results: list[bool] = []

    def press() -> None:
        barrier.wait()
        results.append(wf.start_drive(OP))

    threads = [threading.Thread(target=press) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with pytest.raises(WorkflowError, match="observing"):
        wf.start_drive(OBS)  # a second client cannot start one either
    assert sorted(results) == [False] * 7 + [True]
    end = time.monotonic() + 10
    while not backend.autopilots and time.monotonic() < end:
        time.sleep(0.02)
    assert wf.start_drive(OP) is False
    assert len(backend.autopilots) == 1 and backend.autopilots[0].starts == 1
    assert len(list((tmp_path / "sessions").glob("*_phantom0"))) == 1
    wf.stop_drive(OP)
    assert _wait(wf, Step.DRIVE, StepStatus.DONE).message.startswith("stopped")


def _wait_samples(wf: Workflow, n: int) -> None:
    end = time.monotonic() + 10
    while (wf.live_status() is None or wf.live_status().n_em_samples < n) \
            and time.monotonic() < end:
        time.sleep(0.02)


def test_emergency_stop_from_any_client_stops_the_robot_and_keeps_the_samples(
        tmp_path, phantom_dir, fast_plan):
    backend = ScriptedBackend(hold_at=400)
    wf = _wf(tmp_path, phantom_dir, backend)
    _to_model(wf, phantom_dir)
    wf.start_drive(OP)
    _wait_samples(wf, 400)
    wf.emergency_stop(OBS, "operator pressed E-STOP")  # an observer may: never refused
    assert backend.robots[0].stops == 1
    end = time.monotonic() + 10
    while wf.snapshot().step(Step.DRIVE).error is None and time.monotonic() < end:
        time.sleep(0.02)
    v = wf.snapshot().step(Step.DRIVE)
    assert v.status is StepStatus.RUNNING and wf.snapshot().drive.state == "stopped"
    assert "E-STOP" in v.error and "observer" in v.error and "Resume" in v.hint
    wf.resume_drive(OP)
    with pytest.raises(WorkflowError, match="cannot resume"):
        wf.resume_drive(OP)
    wf.emergency_stop(OP)
    wf.stop_drive(OP)  # ends the survey; what was recorded stays usable
    v = _wait(wf, Step.DRIVE, StepStatus.DONE)
    assert v.message.startswith("stopped") and v.error is None
    (entry,) = SessionIndex(tmp_path / "sessions").list()
    assert entry.status == "recording"  # kept open for its registration...
    assert entry.outcome == "stopped"  # ...with the drive's outcome already saved
    wf.close()
    (entry,) = SessionIndex(tmp_path / "sessions").list()
    assert entry.status == "complete" and entry.outcome == "stopped"
    session = load_session(index_folder(tmp_path, entry))
    assert [e.kind for e in session.events].count("emergency_stop") == 2
    assert len(wf.trajectory_em()) == 400
    wf.start_register(OP)
    assert _wait(wf, Step.REGISTER, StepStatus.DONE, StepStatus.FAILED).status in (
        StepStatus.DONE, StepStatus.FAILED)


def index_folder(tmp_path: Path, entry) -> Path:
    return SessionIndex(tmp_path / "sessions").folder_of(entry.session_id)


@pytest.mark.parametrize("stop_too", [False, True])
def test_emergency_stop_while_the_devices_open_is_applied_at_start(tmp_path, phantom_dir,
                                                                     fast_plan, stop_too):
    backend = ScriptedBackend(hold_at=50, open_delay_s=0.3)
    wf = _wf(tmp_path, phantom_dir, backend)
    _to_model(wf, phantom_dir)
    wf.start_drive(OP)
    wf.emergency_stop(OP)
    if stop_too:  # Stop pressed too before the autopilot exists: not lost
        wf.stop_drive(OP)
    else:
        end = time.monotonic() + 10
        while wf.snapshot().step(Step.DRIVE).error is None and time.monotonic() < end:
            time.sleep(0.02)
        assert "emergency stop" in wf.snapshot().step(Step.DRIVE).error
        wf.stop_drive(OP)
    v = _wait(wf, Step.DRIVE, StepStatus.DONE, StepStatus.FAILED, timeout_s=20)
    assert v.status is StepStatus.DONE and v.message.startswith("stopped")
    assert backend.robots[0].stops == 1


def _driving_held_at(tmp_path, phantom_dir, n: int) -> tuple[Workflow, ScriptedBackend]:
    """A workflow driving, held running after ``n`` EM samples."""
    backend = ScriptedBackend(hold_at=n)
    wf = _wf(tmp_path, phantom_dir, backend)
    _to_model(wf, phantom_dir)
    wf.start_drive(OP)
    _wait_samples(wf, n)
    return wf, backend


def test_emergency_stop_does_not_wait_for_the_workflow_lock(tmp_path, phantom_dir, fast_plan):
    wf, backend = _driving_held_at(tmp_path, phantom_dir, 100)
    held, release = threading.Event(), threading.Event()

    def hold_lock() -> None:  # e.g. a page refresh taking a while under the lock
        with wf._lock:
            held.set()
            release.wait(10.0)

    th = threading.Thread(target=hold_lock)
    th.start()
    try:
        assert held.wait(5.0)
        pressed = threading.Thread(target=wf.emergency_stop, args=(OBS,))
        pressed.start()
        end = time.monotonic() + 5.0
        while backend.robots[0].stops == 0 and time.monotonic() < end:
            time.sleep(0.01)
        assert backend.robots[0].stops == 1  # stopped while the lock was still held
    finally:
        release.set()
        th.join()
    pressed.join(5.0)
    wf.stop_drive(OP)
    _wait(wf, Step.DRIVE, StepStatus.DONE)


def test_a_drive_that_cannot_start_aborts_its_session(tmp_path, phantom_dir, fast_plan):
    class NoAutopilot(ScriptedBackend):
        def make_autopilot(self, devices, plan, route, perceiver, recorder):
            raise RuntimeError("perceiver failed to load")

    wf = _wf(tmp_path, phantom_dir, NoAutopilot())
    _to_model(wf, phantom_dir)
    wf.start_drive(OP)
    v = _wait(wf, Step.DRIVE, StepStatus.FAILED, StepStatus.DONE)
    assert v.status is StepStatus.FAILED and "perceiver failed to load" in v.error
    (entry,) = SessionIndex(tmp_path / "sessions").list()
    assert entry.status == "aborted"  # not left "recording"


def test_pause_manual_and_stop(tmp_path, phantom_dir, fast_plan):
    from app.devices.base import RobotCommand

    backend = ScriptedBackend(hold_at=100)
    wf = _wf(tmp_path, phantom_dir, backend)
    _to_model(wf, phantom_dir)
    wf.start_drive(OP, speed=2.0)
    end = time.monotonic() + 10
    while not backend.autopilots and time.monotonic() < end:
        time.sleep(0.02)
    time.sleep(0.1)
    wf.pause_drive(OP)
    assert wf.snapshot().drive.state == "paused" and wf.snapshot().drive.speed == 2.0
    wf.resume_drive(OP)
    wf.take_over(OP)
    wf.teleop(OP, RobotCommand(insertion_velocity_mm_s=2.0))
    assert wf.snapshot().drive.state == "manual"
    assert backend.autopilots[0].manual_commands == [RobotCommand(insertion_velocity_mm_s=2.0)]
    wf.hand_back(OP)
    with pytest.raises(WorkflowError, match="drive is running"):
        wf.start_plan(OP)
    wf.stop_drive(OP)
    _wait(wf, Step.DRIVE, StepStatus.DONE)
    with pytest.raises(WorkflowError, match="outside 0.25..4"):
        wf.start_drive(OP, speed=10)


def test_a_drive_that_cannot_start_fails_with_a_hint(tmp_path, phantom_dir, fast_plan):
    wf = _wf(tmp_path, phantom_dir, ScriptedBackend(fail_open=True))
    _to_model(wf, phantom_dir)
    wf.start_drive(OP)
    v = _wait(wf, Step.DRIVE, StepStatus.FAILED)
    assert "simulated device failure" in v.error and v.hint


def test_too_short_a_survey_fails_registration_with_a_hint(tmp_path, phantom_dir, fast_plan):
    wf, _ = _driving_held_at(tmp_path, phantom_dir, 10)
    wf.stop_drive(OP)
    _wait(wf, Step.DRIVE, StepStatus.DONE)
    wf.start_register(OP)
    v = _wait(wf, Step.REGISTER, StepStatus.FAILED)
    assert "30" in v.error and "drive further" in v.hint


def test_reject_then_register_again(tmp_path, phantom_dir, fast_plan):
    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)
    _drive_and_register(wf)
    wf.reject_registration(OP)
    snap = wf.snapshot()
    assert snap.step(Step.REGISTER).status is StepStatus.IDLE and snap.registration is None
    with pytest.raises(WorkflowError, match="not accepted"):
        wf.export_download(OP, "json")
    wf.start_register(OP)
    assert _wait(wf, Step.REGISTER, StepStatus.DONE).message.endswith("accept or reject")


def _zip_bytes(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def test_uploads_good_and_bad(tmp_path, phantom_dir):
    wf = _wf(tmp_path, phantom_dir)
    with pytest.raises(WorkflowError, match="not a .zip"):
        wf.load_ct_upload(OP, "ct.nii", b"x")
    with pytest.raises(WorkflowError, match="empty"):
        wf.load_ct_upload(OP, "ct.zip", b"")
    for data, problem in ((b"this is not a zip", "not a zip"),
                          (_zip_bytes({"../../evil.dcm": b"x"}), "escapes"),
                          (_zip_bytes({"notes.txt": b"hello"}), "no DICOM")):
        wf.load_ct_upload(OP, "bad.zip", data)
        v = _wait(wf, Step.LOAD_CT, StepStatus.FAILED, StepStatus.DONE)
        assert v.status is StepStatus.FAILED and v.error.startswith("bad.zip"), v
        assert problem in v.error and ".zip of one DICOM" in v.hint
    dicom = sorted((phantom_dir / "dicom").rglob("*"))
    good = _zip_bytes({f"series/{p.name}": p.read_bytes() for p in dicom if p.is_file()})
    wf.load_ct_upload(OP, "phantom.zip", good)
    assert _wait(wf, Step.LOAD_CT, StepStatus.DONE).message.startswith("loaded the CT (case ")
    shown = wf.snapshot(deidentify=True).ct
    assert shown["Patient"] == shown["Patient ID"] == "(hidden)"
    assert wf.snapshot().ct["Patient ID"] != "(hidden)"


def test_browsing_stays_inside_the_allowed_roots(tmp_path, phantom_dir):
    wf = _wf(tmp_path, phantom_dir)
    (root,) = wf.browse()
    assert Path(root.path) == phantom_dir.resolve() and root.is_dir
    names = {e.name for e in wf.browse(root.path)}
    assert "dicom" in names
    (phantom_dir / "outside").unlink(missing_ok=True)
    (phantom_dir / "outside").symlink_to(tmp_path)
    try:
        for bad in ("/etc", str(phantom_dir / ".." / ".."), str(phantom_dir / "outside"),
                    "../../etc/passwd"):
            with pytest.raises(WorkflowError, match="outside the allowed"):
                wf.browse(bad)
            with pytest.raises(WorkflowError, match="outside the allowed"):
                wf.load_ct_path(OP, bad)
    finally:
        (phantom_dir / "outside").unlink()
    (series,) = wf.series_in(str(phantom_dir / "dicom"))
    assert series.modality == "CT" and series.n_slices == 148


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_push_over_openigtlink_fails_then_succeeds(tmp_path, phantom_dir, fast_plan):
    import pyigtl

    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)
    _drive_and_register(wf)
    wf.accept_registration(OP)
    port = _free_port()
    wf.push_igtl(OP, "127.0.0.1", port, timeout_s=1.0)
    v = _wait(wf, Step.EXPORT, StepStatus.FAILED, StepStatus.DONE)
    assert v.status is StepStatus.FAILED and "127.0.0.1" in v.error and "OpenIGTLink" in v.hint
    with pytest.raises(WorkflowError, match="not a TCP port"):
        wf.push_igtl(OP, "127.0.0.1", 70000)

    flip = np.diag([-1.0, -1, 1, 1])  # LPS <-> RAS
    for em_input, frame, expected in ((None, "LPS", wf.ct_T_em),
                                      ("igtl", "Slicer RAS", flip @ wf.ct_T_em),
                                      ("file", "Slicer RAS", flip @ wf.ct_T_em @ flip)):
        handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)  # one client each
        for s, h in handlers.items():
            signal.signal(s, h)
        try:
            wf.push_igtl(OP, "127.0.0.1", server.server_address[1], em_input=em_input,
                         timeout_s=2.0)
            v = _wait(wf, Step.EXPORT, StepStatus.DONE, StepStatus.FAILED)
            assert v.status is StepStatus.DONE and "sent TRANSFORM 'EMToCT'" in v.message
            assert frame in v.message
            got = server.wait_for_message("EMToCT", timeout=3.0)
            np.testing.assert_allclose(got.matrix, expected, atol=1e-3)
        finally:
            server.stop()
    with pytest.raises(WorkflowError, match="unknown receiver frame"):
        wf.push_igtl(OP, "127.0.0.1", 18944, em_input="ras")


def test_snapshot_gives_a_reconnecting_client_the_whole_state(tmp_path, phantom_dir, fast_plan):
    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)
    _drive_and_register(wf)
    before = wf.snapshot().revision
    wf.client_joined("late")
    snap = wf.snapshot()
    assert snap.revision > before and "late" in snap.clients and snap.controller == OP
    assert [v.status for v in snap.steps] == [StepStatus.DONE] * 5 + [StepStatus.IDLE]
    assert snap.drive.state == "done" and snap.drive.landmarks_reached == ("RMB", "LMB")
    assert snap.registration.state == "pending" and snap.session_id.endswith("_phantom0")
    assert snap.model_kind == "oracle" and snap.backend == "scripted"
    assert wf.trajectory_em().shape[1] == 3 and wf.tip_pose_em().shape == (4, 4)
    img = wf.render_virtual()
    assert img.shape == (224, 224, 3) and img.max() > 0


def test_review_compares_and_reports_recorded_sessions(tmp_path, phantom_dir, fast_plan):
    from app.workflow_review import prediction_at

    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)
    ids = []
    for _ in range(2):
        _drive_and_register(wf)
        wf.accept_registration(OP)
        ids.append(wf.snapshot().session_id)
        time.sleep(1.0)  # session folders are named by the second
    folder = wf.index.folder_of(ids[0])
    assert (folder / "ground_truth.json").is_file()  # the simulator's truth, for evaluation
    rows = {r[0]: r[1:] for r in wf.review.compare(*ids)}
    assert rows["outcome"] == ("done", "done")
    # the scripted tip walks the plan's own centerline: path error ~ 0 against the plan's tree
    assert all(float(v) < 1.5 for v in rows["path traversal error, mean (mm)"])
    assert all(float(v) < 1.0 for v in rows["target error (mm)"])
    f = wf.review.report(ids, compare_two=True)
    html = f.content.decode()
    assert f.filename.endswith(".html") and "Table III" in html and ids[1] in html
    assert (wf.index.root / "reports" / f.filename).read_bytes() == f.content
    with pytest.raises(ValueError, match="two different"):
        wf.review.report([ids[0]], compare_two=True)
    with wf.review.open(ids[0]) as s:
        assert prediction_at(s, 1e9) is None  # the scripted survey records no predictions
        # recorded on the CT loaded now, registration accepted: replayed over the airway
        frame = wf.review.replay_frame(s)
        np.testing.assert_allclose(frame.ct_T_em, s.results["registration"]["ct_T_em"])
        assert "mapped into the loaded CT" in frame.note
        s.results["registration"]["ct_T_em"][0][0] = 2.0  # damaged on disk: not a rotation
        assert wf.review.replay_frame(s).ct_T_em is None
        assert "damaged" in wf.review.replay_frame(s).note
    wf.review.plan_id = lambda: "1.2.826.0.another-ct"
    with wf.review.open(ids[0]) as s:  # another CT loaded: as recorded, never over its airway
        frame = wf.review.replay_frame(s)
        assert frame.ct_T_em is None and "another" in frame.note


def test_a_failing_recording_never_stops_an_emergency_stop_or_an_accept(tmp_path, phantom_dir,
                                                                       fast_plan, monkeypatch):
    from app.sessions import SessionError

    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)
    _drive_and_register(wf)
    rec, folder = wf._recorder, wf._session_folder

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(rec, "record_event", lambda *a, **k: (_ for _ in ()).throw(
        SessionError("the recorder cannot write")))
    monkeypatch.setattr(rec, "close", full)
    wf.emergency_stop(OP)  # recorded or not, it stops (here: nothing to stop any more)
    wf.accept_registration(OP)
    v = wf.snapshot().steps[Step.REGISTER.index]
    assert "accepted: RMS" in v.message and "could not be closed" in v.message
    assert (folder / "registration.json").is_file()  # the accepted registration is saved
    monkeypatch.undo()  # space again: closing it is tried again, and now works
    assert wf._end_session() is None
    assert json.loads((folder / "session.json").read_text())["status"] == "complete"


def test_the_workstation_indexes_sessions_recorded_without_it(tmp_path, phantom_dir):
    from tests.sessions.synthetic import record_synthetic

    record_synthetic(tmp_path / "sessions" / "by-traverse")  # e.g. spreg traverse --out
    wf = _wf(tmp_path, phantom_dir)
    assert [e.session_id for e in wf.index.list()] == ["by-traverse"]


def test_prediction_at_matches_the_frame_else_the_time(tmp_path):
    from app.workflow_review import Review, prediction_at
    from tests.sessions.synthetic import record_synthetic

    record_synthetic(tmp_path / "s")
    with load_session(tmp_path / "s") as s:
        review = Review(SessionIndex(tmp_path), plan_id=lambda: s.meta.get("plan_id") or "x")
        frame = review.replay_frame(s)  # no registration accepted in it: the tracker's frame
        assert frame.ct_T_em is None and "no registration was accepted" in frame.note
        assert prediction_at(s, 0.0) is None  # before the first (t0 = 100 s)
        assert prediction_at(s, 100.5).frame_index == 15  # 30 Hz: the last at or before
        assert prediction_at(s, 0.0, frame_index=7).frame_index == 7


def test_slice_planes_pass_through_the_point(phantom_dir, real_plan):
    from app.pipeline.volume import load_ct
    from app.workflow_views import slice_planes

    ct = load_ct(phantom_dir / "dicom")
    carina = real_plan.tree[0].points[-1]
    planes = slice_planes(ct, carina, half_size_mm=30.0)
    assert [p.name for p in planes] == ["axial", "coronal", "sagittal"]
    for p in planes:
        normal = np.cross(p.col_dir, p.row_dir)
        assert abs(float((carina - p.centre_ct) @ normal)) < 1e-6  # the plane holds the point
        assert p.image.dtype == np.uint8 and p.image.shape[2] == 3
        assert p.width_mm < 64.0 and p.height_mm < 64.0  # 60 mm, to the nearest voxel
        rows, cols = p.image.shape[:2]
        r, c = rows // 2, cols // 2  # the carina region is air (dark in the lung window)
        assert p.image[r - 1:r + 2, c - 1:c + 2].mean() < 60, p.name
    with pytest.raises(ValueError, match="finite"):
        slice_planes(ct, [np.nan, 0, 0])


def test_attention_view_amapt_else_labelled_synthetic_gaze():
    from dataclasses import dataclass

    from app.workflow_views import attention_view

    @dataclass
    class Pred:
        reference_cam_mm: dict
        attention_hw: object = None

        def visible_ids(self, threshold):
            return list(self.reference_cam_mm)

    img = np.full((64, 64, 3), 100, np.uint8)
    out, label = attention_view(img, Pred({3: (5.0, 0.0, 20.0)}), 3)
    assert label.startswith("synthetic gaze") and out.shape == img.shape
    assert not np.array_equal(out, img)
    grid = np.zeros((4, 4), np.float32)
    grid[0, 0] = 1.0
    out, label = attention_view(img, Pred({}, attention_hw=grid), None)
    assert label == "AMAPT attention" and out.shape == img.shape


def test_views_follow_the_procedure(tmp_path, phantom_dir, fast_plan):
    wf = _wf(tmp_path, phantom_dir)
    assert wf.tip_slices() is None and wf.truth_path_error() is None
    _to_model(wf, phantom_dir)
    where, planes = wf.tip_slices()
    assert "carina" in where and len(planes) == 3
    _drive_and_register(wf)
    t, err = wf.truth_path_error()  # the scripted tip walks the route's centerline
    assert len(t) > 10 and t[0] == 0 and float(err.max()) < 2.0
    where, planes = wf.tip_slices()
    assert "registered tip" in where


def test_real_devices_record_a_manual_survey_and_register(tmp_path, phantom_dir, fast_plan):
    """spreg serve --devices igtl, without hardware: a loopback pyigtl server streams the tip
    along the route (placed by EM_T_CT) and a video file plays as the endoscope."""
    import cv2
    import pyigtl

    from app.workflow_devices import DeviceBackend
    from tests.workflow_fakes import pose_on_route, route_walk

    video = tmp_path / "scope.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 64))
    for k in range(60):
        out.write(np.full((64, 64, 3), 4 * k, np.uint8))
    out.release()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
    for s, h in handlers.items():
        signal.signal(s, h)
    try:
        backend = DeviceBackend(igtl_port=server.server_address[1], video_source=str(video),
                                video_fps=30.0)
        wf = _wf(tmp_path, phantom_dir, backend)
        _to_model(wf, phantom_dir)
        assert "No robot is connected" in wf.snapshot().model_note
        assert wf.start_drive(OP)
        end = time.monotonic() + 20
        while wf.live_status() is None or wf.live_status().state != "running":
            assert time.monotonic() < end, wf.snapshot().step(Step.DRIVE)
            time.sleep(0.05)
        with pytest.raises(WorkflowError, match="no robot is connected"):
            wf.take_over(OP)
        pts, tans, _ = route_walk(wf.plan.tree, wf.route)
        for k, (p, t) in enumerate(zip(pts, tans, strict=True)):
            server.send_message(pyigtl.TransformMessage(
                EM_T_CT @ pose_on_route(p, t), device_name="ToolToReference"), wait=True)
            if k == len(pts) // 2:
                wf.emergency_stop(OBS)  # any client; nothing to stop but the recording
                assert wf.live_status().state == "stopped"
                wf.resume_drive(OP)
        end = time.monotonic() + 10
        while wf.live_status().n_em_samples < len(pts) - 2 and time.monotonic() < end:
            time.sleep(0.05)
        wf.stop_drive(OP)
        v = _wait(wf, Step.DRIVE, StepStatus.DONE, StepStatus.FAILED)
        assert v.status is StepStatus.DONE, v
        wf.start_register(OP)
        v = _wait(wf, Step.REGISTER, StepStatus.DONE, StepStatus.FAILED)
        assert v.status is StepStatus.DONE, v
        wf.accept_registration(OP)
        err = wf.ct_T_em @ EM_T_CT
        assert np.linalg.norm(err[:3, 3]) < 2.0
        with load_session(wf.index.folder_of(wf.snapshot().session_id)) as s:
            assert len(s.frames) > 0 and len(s.em) >= len(pts) // 2
            assert {"estop", "resume"} <= {e.kind for e in s.events}
    finally:
        server.stop()


def test_a_lost_device_ends_a_manual_recording_instead_of_hanging_it():
    from app.devices.base import DeviceError
    from app.workflow_devices import ManualRecording

    class LostTracker:
        def read(self):
            raise DeviceError("OpenIGTLink connection lost")

    rec = ManualRecording(None, LostTracker(), poll_s=0.01)
    rec.start()
    assert rec.wait(5.0)  # the workflow waits on this: it comes
    st = rec.status()
    assert st.state == "aborted" and "connection lost" in st.reason
    rec.close()


def test_a_manual_recording_says_when_no_valid_em_sample_comes(monkeypatch):
    import time

    import app.workflow_devices as wd
    from app.devices.base import TrackerSample, TrackerStatus

    class DroppedOutTracker:  # connected, but the sensor is out of the field
        def read(self):
            return [TrackerSample(time.monotonic(), None, False, TrackerStatus.MISSING)]

    monkeypatch.setattr(wd, "EM_SILENCE_NOTE_S", 0.2)
    rec = wd.ManualRecording(None, DroppedOutTracker(), poll_s=0.01)
    rec.start()
    try:
        assert rec.status().reason is None  # not at once
        time.sleep(0.3)
        st = rec.status()
        assert st.state == "running" and "no valid EM sample" in st.reason
    finally:
        rec.stop()
        rec.close()


def test_a_drive_that_fails_winding_up_fails_its_step_and_keeps_its_samples(
        tmp_path, phantom_dir, fast_plan, monkeypatch):
    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)

    def broken_finish():
        raise OSError("no space left on device")

    monkeypatch.setattr(wf, "_finish_drive", broken_finish)
    assert wf.start_drive(OP)
    v = _wait(wf, Step.DRIVE, StepStatus.DONE, StepStatus.FAILED)
    assert v.status is StepStatus.FAILED and "no space left" in v.error
    assert wf.backend.robots[-1].stops >= 1  # the robot was stopped
    wf.start_register(OP)  # not stuck: what was recorded still registers
    v = _wait(wf, Step.REGISTER, StepStatus.DONE, StepStatus.FAILED)
    assert v.status is StepStatus.DONE, v
    assert wf.start_drive(OP)  # and a new drive may start
    _wait(wf, Step.DRIVE, StepStatus.DONE, StepStatus.FAILED)


def test_accept_saves_the_registration_first_and_register_keeps_it_while_busy(
        tmp_path, phantom_dir, fast_plan, monkeypatch):
    import threading

    import app.workflow as workflow_module

    wf = _wf(tmp_path, phantom_dir)
    _to_model(wf, phantom_dir)
    _drive_and_register(wf)
    real_write = workflow_module.write_session_result

    def full_disk(*args, **kwargs):
        raise OSError("no space left on device")

    monkeypatch.setattr(workflow_module, "write_session_result", full_disk)
    with pytest.raises(WorkflowError, match="could not be saved"):
        wf.accept_registration(OP)
    assert wf.snapshot().registration.state == "pending"  # not accepted, not lost
    with pytest.raises(WorkflowError):
        wf.export_download(OP, "json")  # nothing to export that is not on disk
    monkeypatch.setattr(workflow_module, "write_session_result", real_write)
    wf.accept_registration(OP)
    assert wf.snapshot().registration.state == "accepted"
    # Register pressed while another step runs is refused before the accepted one is cleared
    release = threading.Event()
    wf._background(Step.EXPORT, lambda progress: "done" if release.wait(10) else "late",
                   reset=False)
    with pytest.raises(WorkflowError, match="still running"):
        wf.start_register(OP)
    release.set()
    assert wf.wait_idle(10)
    assert wf.snapshot().registration.state == "accepted" and wf.ct_T_em is not None
