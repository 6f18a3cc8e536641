"""The procedure as a state machine: Load CT -> Plan -> Model -> Drive -> Register -> Export.

The workflow is the single source of truth that every browser client reads and drives; it
imports no UI. Each step has a :class:`~app._workflow_state.StepView` (status idle / running /
done / failed, progress 0..1, a message, and an error with a hint). Rules:

- **Order.** An action needs the steps before it done; otherwise it is refused with a
  :class:`WorkflowError` saying which step comes first. Redoing a step resets the later ones.
- **Background work.** Loading a CT, planning, preparing the model, registering and pushing
  over OpenIGTLink run on one worker thread (one at a time) and report progress; the drive
  runs on its own thread around the :class:`app.autopilot.Autopilot`. Planning can be
  cancelled.
- **Control.** Every mutating action takes the caller's client id and is refused unless that
  client holds control (:class:`~app._workflow_state.ControlOwnership`). The one exception is
  the emergency stop, which any connected client may press: a safety stop is never refused.
- **One drive.** :meth:`Workflow.start_drive` is idempotent under concurrency: of several
  presses (threads or clients) exactly one starts a traversal; the others get False.
- **Sessions.** Every drive is recorded into a new session folder under ``sessions_root`` and
  indexed there (:mod:`app.sessions`); the accepted registration and the exports are written
  into it as results.
- :meth:`Workflow.snapshot` returns the whole state at once (a reconnecting client draws it).
"""

from __future__ import annotations

import logging
import math
import os
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import __version__
from app._workflow_state import ControlOwnership, Step, StepStatus, StepView, WorkflowError
from app.ct_source import (
    AllowedRoots,
    BrowseEntry,
    SeriesChoice,
    case_id_of,
    describe_series,
    list_series,
)
from app.pipeline.metrics import target_errors_mm
from app.pipeline.perception import describe_perceiver
from app.sessions import (
    SessionError,
    SessionIndex,
    SessionMeta,
    SessionRecorder,
    new_session_folder,
)
from app.sessions import write_result as write_session_result
from app.workflow_backend import Backend, DeviceSet, SimBackend
from app.workflow_export import FORMATS, ExportFile, export_file
from app.workflow_review import Review
from app.workflow_views import SlicePlane, attention_view, path_error_series, slice_planes

logger = logging.getLogger(__name__)

__all__ = [
    "DriveView",
    "RegistrationView",
    "Step",
    "StepStatus",
    "StepView",
    "Workflow",
    "WorkflowError",
    "WorkflowSnapshot",
]

Client = Hashable
_FINISHED = ("done", "aborted", "stopped")


class _Cancelled(Exception):
    """Raised inside a background step when the operator cancels it."""


@dataclass(frozen=True)
class DriveView:
    """The traversal as the page shows it (see ``AutopilotStatus``)."""

    state: str
    mode: str
    target_name: str
    landmarks_reached: tuple[str, ...]
    progress: float
    elapsed_s: float
    n_em_samples: int
    reason: str | None
    speed: float
    real_time_factor: float | None = None  # the simulated world's pace (see SimBackend)


@dataclass(frozen=True)
class RegistrationView:
    """The DA-ICP result: quality, and whether the operator accepted it.

    ``state`` is ``pending`` (awaiting a decision), ``accepted`` or ``rejected``;
    ``target_error_mm`` is known only in simulation (the hidden truth, for metrics).
    """

    state: str
    rms_mm: float
    confidence: str
    inlier_fraction: float
    n_points: int
    n_hypotheses: int
    reasons: tuple[str, ...]
    target_error_mm: float | None


@dataclass(frozen=True)
class WorkflowSnapshot:
    """Everything a (re)connecting client needs to draw the page.

    ``revision`` grows with every change, so a client redraws only when it moved.
    """

    revision: int
    steps: tuple[StepView, ...]
    controller: Client | None
    clients: tuple[Client, ...]
    busy: Step | None
    ct: dict[str, str] | None
    plan_summary: str
    model_kind: str | None
    model_choices: tuple[str, ...]
    model_note: str
    drive: DriveView | None
    registration: RegistrationView | None
    session_id: str | None
    exports: tuple[str, ...]
    backend: str

    def step(self, step: Step) -> StepView:
        return self.steps[step.index]


def _hint_for(exc: BaseException, step: Step) -> str:
    """What the operator can do about a failure of ``step``."""
    name = type(exc).__name__
    if step is Step.LOAD_CT:
        return ("upload a .zip of one DICOM CT series, or pick a DICOM folder, .nii(.gz), "
                ".nrrd or .mha file from the browser")
    if step is Step.PLAN:
        return ("give a seed point inside the trachea (x y z, LPS mm) or an HU threshold, "
                "then plan again")
    if step is Step.MODEL:
        return "choose another model, or check the weights file"
    if step is Step.REGISTER:
        return ("drive further so that the EM trajectory covers more airways, then register "
                "again")
    if step is Step.EXPORT and name == "DeviceError":
        return ("check that the OpenIGTLink receiver (e.g. Slicer, OpenIGTLinkIF module) "
                "listens at that host and port, then push again")
    if step is Step.EXPORT:
        return "choose another format"
    return "see the server log for details"


class Workflow:
    """See the module docstring.

    Parameters
    ----------
    ct_roots : sequence of path
        Folders a client may browse and load CTs from (nothing outside them is readable).
    sessions_root : path
        Where session folders and the index ``sessions.db`` live.
    backend : Backend, optional
        Devices, perception, autopilot, registration (default: :class:`SimBackend`).
    case_id : str
        Case name recorded in each session (default: from the CT's file name).
    sim_seed : int
        Seed of the simulated session (hidden placement, breathing, noise).
    """

    def __init__(self, *, ct_roots: Sequence[str | os.PathLike], sessions_root: str | os.PathLike,
                 backend: Backend | None = None, case_id: str | None = None,
                 sim_seed: int = 0) -> None:
        self.roots = AllowedRoots(ct_roots)
        self.index = SessionIndex(sessions_root)
        added, forgotten = self.index.sync()  # sessions recorded by `spreg traverse`, say
        if added or forgotten:
            logger.info("session index: %d folder(s) added, %d gone folder(s) forgotten", added,
                     forgotten)
        self.sessions_root = Path(sessions_root)
        self.backend: Backend = backend or SimBackend()
        self.case_id = case_id
        self._case_id_given = case_id is not None  # else each CT loaded names its own case
        self.sim_seed = int(sim_seed)
        self.control = ControlOwnership()
        self._lock = threading.RLock()
        self._start_lock = threading.Lock()
        self._steps = {s: StepView(s) for s in Step}
        self._revision = 0
        self._busy: Step | None = None
        self._cancel = threading.Event()
        self._ct: Any = None
        self._plan: Any = None
        self._route: Any = None
        self._model_kind: str | None = None
        self._prepared: Any = None
        self._devices: DeviceSet | None = None
        self._autopilot: Any = None
        self._recorder: SessionRecorder | None = None
        self._session_folder: Path | None = None
        self._speed = 1.0
        self._estop: str | None = None
        self._stop_request: str | None = None
        self._final_drive: DriveView | None = None
        self._trajectory: list = []
        self._truth_em_T_ct: NDArray[np.float64] | None = None
        self._registration: Any = None
        self._reg_state = "none"
        self._exports: list[str] = []
        self._renderer: Any = None
        self._tip_T_cam = np.eye(4)
        self._outcome: tuple[str, str | None, dict] | None = None
        self._reference: tuple[Any, Any] | None = None
        self.review = Review(self.index, self._report_reference, self._plan_id)
        self._slices: tuple[Any, str, tuple[SlicePlane, ...]] | None = None

    # ------------------------------------------------------------------ state plumbing
    def _set(self, step: Step, **values: Any) -> None:
        with self._lock:
            self._steps[step] = replace(self._steps[step], **values)
            self._revision += 1

    def _reset_from(self, step: Step) -> None:
        """Set ``step`` and every later step back to idle."""
        with self._lock:
            for s in Step:
                if s.index >= step.index:
                    self._steps[s] = StepView(s)
            if step.index <= Step.MODEL.index:
                self._model_kind = self._prepared = None
            if step.index <= Step.DRIVE.index:
                self._end_session()
                self._autopilot = self._devices = self._recorder = None
                self._session_folder = self._final_drive = self._truth_em_T_ct = None
                self._trajectory = []
            if step.index <= Step.REGISTER.index:
                self._registration, self._reg_state = None, "none"
            if step.index <= Step.EXPORT.index:
                self._exports = []
            self._revision += 1

    def _status(self, step: Step) -> StepStatus:
        return self._steps[step].status

    def _require(self, step: Step, action: str) -> None:
        if self._status(step) is not StepStatus.DONE:
            raise WorkflowError(f"cannot {action}: {step.value} is not done yet",
                                f"do the {step.value} step first")

    def _require_idle(self, action: str) -> None:
        if self._busy is not None:
            raise WorkflowError(f"cannot {action}: {self._busy.value} is still running",
                                "wait for it to finish (or cancel it)")
        if self._status(Step.DRIVE) is StepStatus.RUNNING:
            raise WorkflowError(f"cannot {action} while the drive is running",
                                "stop the drive first")

    def _background(self, step: Step, work: Callable[[Callable[[float, str], None]], str],
                    *, reset: bool = True) -> None:
        """Run ``work(progress) -> message`` on the worker thread as ``step``."""
        with self._lock:
            self._require_idle(f"start {step.value}")
            self._busy = step
            self._cancel.clear()
            if reset:
                self._reset_from(step)
            self._set(step, status=StepStatus.RUNNING, progress=0.0, message="starting",
                      error=None, hint="")

        def progress(fraction: float, message: str) -> None:
            if self._cancel.is_set():
                raise _Cancelled()
            self._set(step, progress=float(min(max(fraction, 0.0), 1.0)), message=message)

        def run() -> None:
            final: dict[str, Any] = {"status": StepStatus.FAILED, "error": "interrupted"}
            try:
                message = work(progress)
            except _Cancelled:
                final = {"status": StepStatus.IDLE, "progress": 0.0,
                         "message": "cancelled by the operator"}
            except Exception as e:  # every failure is shown on the page with a hint
                final = {"status": StepStatus.FAILED, "error": str(e) or type(e).__name__,
                         "hint": _hint_for(e, step)}
            else:
                final = {"status": StepStatus.DONE, "progress": 1.0, "message": message}
            finally:
                with self._lock:  # the step's end and the worker's release are one change
                    self._busy = None
                    self._set(step, **final)

        threading.Thread(target=run, name=f"spreg-{step.name.lower()}", daemon=True).start()

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Wait until no background step runs (tests, scripts); True if idle in time."""
        end = time.monotonic() + timeout_s
        while self._busy is not None:
            if time.monotonic() > end:
                return False
            time.sleep(0.02)
        return True

    def cancel(self, client: Client, step: Step | None = None) -> None:
        """Cancel the running background step, or only ``step`` when given (planning stops at
        its next progress report): a Cancel button of one step never cancels another's."""
        self.control.check(client)
        busy = self._busy
        if busy is None:
            raise WorkflowError("nothing is running", "")
        if step is not None and busy is not step:
            raise WorkflowError(f"{step.value} is not running ({busy.value} is)",
                                f"wait for {busy.value}, or cancel it in its own step")
        self._cancel.set()

    # ------------------------------------------------------------------ control
    def client_joined(self, client: Client) -> None:
        self.control.joined(client)
        self._touch()

    def client_left(self, client: Client) -> None:
        self.control.left(client)
        self._touch()

    def request_control(self, client: Client) -> None:
        self.control.request(client)
        self._touch()

    def release_control(self, client: Client) -> None:
        self.control.release(client)
        self._touch()

    def pass_control(self, client: Client, to: Client) -> None:
        self.control.pass_to(client, to)
        self._touch()

    def _touch(self) -> None:
        with self._lock:
            self._revision += 1

    # ------------------------------------------------------------------ Load CT
    def browse(self, path: str | None = None) -> list[BrowseEntry]:
        """Folders and CT files under the allowed roots (read-only; any client)."""
        return self.roots.browse(path)

    def series_in(self, path: str) -> list[SeriesChoice]:
        """The DICOM series in an allowed folder (for the series picker; any client)."""
        return list_series(self.roots.resolve(path))

    def load_ct_path(self, client: Client, path: str, *, series_uid: str | None = None) -> None:
        """Load the CT at ``path`` (inside an allowed root) in the background."""
        self.control.check(client)
        target = self.roots.resolve(path)
        self._background(Step.LOAD_CT, lambda p: self._load(target, series_uid, p, None))

    def load_ct_upload(self, client: Client, filename: str, data: bytes, *,
                       series_uid: str | None = None) -> None:
        """Load an uploaded DICOM zip (bytes) in the background; it is checked member by
        member by the safe zip loader and removed afterwards."""
        self.control.check(client)
        if not filename.lower().endswith(".zip"):
            raise WorkflowError(f"{filename} is not a .zip",
                                "upload a .zip of one DICOM CT series")
        if not data:
            raise WorkflowError(f"{filename} is empty", "upload a .zip of one DICOM CT series")
        self._background(Step.LOAD_CT, lambda p: self._load(None, series_uid, p,
                                                            (filename, bytes(data))))

    def _load(self, path: Path | None, series_uid: str | None, progress,
              upload: tuple[str, bytes] | None) -> str:
        from app.pipeline.volume import CTLoadError, load_ct

        progress(0.1, "reading the series")
        if upload is not None:
            name, data = upload
            with tempfile.TemporaryDirectory(prefix="spreg-upload-") as tmp:
                zpath = Path(tmp) / "upload.zip"
                zpath.write_bytes(data)
                try:
                    ct = load_ct(zpath, series_uid=series_uid)
                except CTLoadError as e:
                    raise CTLoadError(name, e.problem) from e
            label = name
        else:
            ct = load_ct(path, series_uid=series_uid)
            label = path.name
        with self._lock:
            self._ct = ct
            self._plan = None
            if not self._case_id_given:
                self.case_id = case_id_of(ct.info, label)
        # no file name: it often holds the patient's name, and the page may be de-identified
        return (f"loaded the CT (case {self.case_id}): {ct.shape[0]} x {ct.shape[1]} x "
                f"{ct.shape[2]} voxels")

    def ct_description(self, *, deidentify: bool) -> dict[str, str] | None:
        ct = self._ct
        if ct is None:
            return None
        return describe_series(ct.info, ct.shape, ct.spacing_mm, deidentify=deidentify)

    # ------------------------------------------------------------------ Plan
    def start_plan(self, client: Client, *, seed_ct: Sequence[float] | None = None,
                   threshold_hu: float | None = None) -> None:
        """Plan the loaded CT in the background (segmentation, tree, surfaces)."""
        self.control.check(client)
        self._require(Step.LOAD_CT, "plan")
        seed = None
        if seed_ct is not None:
            seed = np.asarray(seed_ct, dtype=np.float64)
            if seed.shape != (3,) or not np.all(np.isfinite(seed)):
                raise WorkflowError("the seed point must be three finite numbers (x y z mm)",
                                    "type e.g. 0 -20 150, or leave it empty")
        if threshold_hu is not None and not -1100 <= threshold_hu <= 0:
            raise WorkflowError(f"threshold {threshold_hu} HU is outside -1100..0",
                                "leave it empty to choose automatically")
        self._background(Step.PLAN, lambda p: self._make_plan(seed, threshold_hu, p))

    def _make_plan(self, seed, threshold_hu, progress) -> str:
        from app.pipeline.plan import make_plan
        from app.pipeline.traversal import plan_route

        plan = make_plan(self._ct, seed_ct=seed, threshold_hu=threshold_hu, progress=progress)
        route = plan_route(plan.tree)
        with self._lock:
            self._plan, self._route, self._renderer = plan, route, None
        return (f"{len(plan.tree)} branches (generations 0-{plan.tree.max_generation}), "
                f"{len(plan.landmarks)} landmarks; route {route.describe()}")

    @property
    def plan(self) -> Any:
        """The current plan (None before planning)."""
        return self._plan

    def _plan_id(self) -> str | None:
        """The id sessions record for the CT planned now (its SeriesInstanceUID), or None."""
        plan = self._plan
        return None if plan is None else plan.ct_info.series_instance_uid or None

    def _report_reference(self) -> tuple[Any, str | None]:
        """The centerline that path errors are measured against (the phantom's truth when the
        CT is a phantom, else the plan's tree) and the plan id of its CT; (None, None) before
        planning."""
        from app.pipeline.phantom import load_phantom_truth
        from app.survey import find_phantom_truth

        plan = self._plan
        if plan is None:
            return None, None
        if self._reference is None or self._reference[0] is not plan:
            folder = find_phantom_truth(plan)
            tree = load_phantom_truth(folder).tree if folder is not None else plan.tree
            self._reference = (plan, tree)
        return self._reference[1], self._plan_id()

    @property
    def route(self) -> Any:
        return self._route

    # ------------------------------------------------------------------ Model
    def start_model(self, client: Client, kind: str | None = None, *,
                    train_minutes: float | None = None) -> None:
        """Prepare the perception model (``kind`` from ``model_choices``; default the first).

        ``train_minutes`` bounds a model that trains for this patient (1 to 600 minutes);
        the step then runs for that long in the background, with progress, until it ends or
        is cancelled.
        """
        self.control.check(client)
        self._require(Step.PLAN, "prepare the model")
        choices = self.backend.model_choices()
        kind = kind or choices[0]
        if kind not in choices:
            raise WorkflowError(f"model {kind!r} is not available",
                                f"choose one of {', '.join(choices)}")
        if train_minutes is not None and not (math.isfinite(train_minutes)
                                              and 1.0 <= train_minutes <= 600.0):
            raise WorkflowError(f"training time {train_minutes} min is outside 1..600",
                                "set the training minutes between 1 and 600")
        options = {} if train_minutes is None else {"train_minutes": float(train_minutes)}

        def work(progress) -> str:
            prepared = self.backend.prepare_model(kind, self._plan, progress, **options)
            with self._lock:
                self._model_kind, self._prepared = kind, prepared
            return self.backend.model_note(kind)

        self._background(Step.MODEL, work)

    # ------------------------------------------------------------------ Drive
    def start_drive(self, client: Client, *, speed: float = 1.0) -> bool:
        """Start the autonomous traversal; True if this call started it, False if a drive
        is already running (idempotent: concurrent presses start exactly one)."""
        self.control.check(client)
        if not (math.isfinite(speed) and 0.25 <= speed <= 4.0):
            raise WorkflowError(f"speed {speed} is outside 0.25..4", "choose 1 for real time")
        with self._start_lock:
            if self._status(Step.DRIVE) is StepStatus.RUNNING:
                return False
            self._require(Step.MODEL, "start the drive")
            with self._lock:
                self._require_idle("start the drive")
                self._reset_from(Step.DRIVE)
                self._speed = float(speed)
                self._outcome = None
                self._estop = self._stop_request = None
                self._set(Step.DRIVE, status=StepStatus.RUNNING, message="opening the devices")
            threading.Thread(target=self._drive, name="spreg-drive", daemon=True).start()
            return True

    def _drive(self) -> None:
        try:
            self._open_drive()
        except Exception as e:
            self._end_drive_recording(f"could not start: {e}")
            self._set(Step.DRIVE, status=StepStatus.FAILED, error=f"could not start: {e}",
                      hint="check the devices, then start again")
            return
        ap = self._autopilot
        self._set(Step.DRIVE, message="driving")
        try:
            while not ap.wait(0.2):
                st = ap.status()
                if st.state == "stopped":  # emergency stop or watchdog: the operator decides
                    self._set(Step.DRIVE, progress=float(st.progress),
                              message="robot stopped", error=st.reason or "robot stopped",
                              hint="Resume to continue the survey, or Stop to end it and "
                                   "register what was recorded")
                else:
                    self._set(Step.DRIVE, progress=float(st.progress), error=None, hint="",
                              message=f"{st.state}: {st.mode} toward {st.target_name}")
            self._finish_drive()
        except Exception as e:  # never leave the step running: the workflow would be stuck
            logger.exception("the drive failed")
            self._drive_failed(e)

    def _drive_failed(self, error: Exception) -> None:
        """After an unexpected error in a running or ending drive: the robot stopped and
        the devices closed (each as far as it goes), the samples kept for registration, the
        step failed."""
        ap, dev = self._autopilot, self._devices
        reason = f"the drive failed: {error}"
        for action in (lambda: ap.emergency_stop(reason), lambda: ap.close(),
                       lambda: dev.robot.stop() if dev is not None and dev.robot else None):
            try:
                action()
            except Exception:  # best effort, one after the other
                logger.exception("while stopping a failed drive")
        try:
            traj = list(ap.trajectory())
        except Exception:
            traj = list(self._trajectory or [])
        with self._lock:
            self._trajectory = traj
        if self._outcome is None:
            self._outcome = ("aborted", reason, {"outcome": "aborted", "n_em_samples": len(traj)})
        try:
            if dev is not None:
                dev.close()
        except Exception:
            logger.exception("while closing the devices of a failed drive")
        self._set(Step.DRIVE, status=StepStatus.FAILED, message=f"failed: {error}",
                  error=reason, hint="the robot is stopped; register with the samples recorded "
                                     "so far, or start the drive again")

    def _open_drive(self) -> None:
        plan = self._plan
        dev = self.backend.open_devices(plan, seed=self.sim_seed, speed=self._speed)
        with self._lock:
            self._devices, self._tip_T_cam = dev, np.asarray(dev.tip_T_cam, dtype=np.float64)
        perceiver = self.backend.make_perceiver(self._model_kind, self._prepared, plan, dev)
        folder = new_session_folder(self.sessions_root, self.case_id or "case")
        meta = SessionMeta(case_id=self.case_id or "case", plan_id=plan.ct_info.series_instance_uid
                           or None, extra={"backend": self.backend.name, "seed": self.sim_seed,
                                           "model": self._model_kind, "speed": self._speed,
                                           "route": self._route.describe(),
                                           "perception": describe_perceiver(perceiver)})
        rec = SessionRecorder(folder, meta, index=self.index, clock=dev.clock)
        with self._lock:  # at once: a failure from here on aborts this session, never orphans it
            self._recorder, self._session_folder = rec, folder
        ap = self.backend.make_autopilot(dev, plan, self._route, perceiver, rec)
        with self._lock:
            self._autopilot = ap
            estop, stop = self._estop, self._stop_request
        rec.record_event("workflow", "drive started", {"speed": self._speed})
        if estop is not None:  # pressed while the devices were opening: it starts stopped
            ap.emergency_stop(estop)
        ap.start()
        if stop is not None:  # Stop pressed meanwhile (with or without an emergency stop)
            ap.stop(stop)

    def _finish_drive(self) -> None:
        ap, dev = self._autopilot, self._devices
        st = ap.status()
        traj = list(ap.trajectory())
        close = getattr(ap, "close", None)
        if close is not None:
            close()
        operator_stop = st.state == "aborted" and self._stop_request is not None \
            and st.reason == self._stop_request
        state = "stopped" if operator_stop else st.state
        truth = dev.truth_em_T_ct() if dev is not None else None
        view = self._drive_view(st)
        with self._lock:
            self._trajectory, self._final_drive = traj, view
            self._truth_em_T_ct = None if truth is None else np.asarray(truth, dtype=np.float64)
        self._outcome = (state, st.reason, {
            "outcome": state, "elapsed_s": float(st.elapsed_s),
            **({"completion_time_s": float(st.elapsed_s)} if state == "done" else {}),
            "landmarks_reached": len(st.landmarks_reached),
            "landmarks": list(st.landmarks_reached),
            "landmarks_skipped": list(st.landmarks_skipped), "n_em_samples": len(traj),
            **({} if view.real_time_factor is None
               else {"real_time_factor": round(view.real_time_factor, 3)})})
        rec = self._recorder
        problem = None
        try:
            if rec is not None:
                rec.set_summary(**self._outcome[2])
            truth_doc = dev.ground_truth() if dev is not None else None
            if truth_doc is not None and self._session_folder is not None:
                write_session_result(self._session_folder, "ground_truth", truth_doc)
        except (SessionError, OSError) as e:  # the drive's outcome stands; the record may not
            problem = e
        if dev is not None:
            dev.close()
        reached = ", ".join(st.landmarks_reached) or "none"
        msg = f"{state} after {st.elapsed_s:.0f} s: {len(traj)} EM samples; reached {reached}"
        if st.landmarks_skipped:
            msg += f"; not reached: {', '.join(st.landmarks_skipped)}"
        problem = (rec.error if rec is not None else None) or problem
        if problem is not None:
            logger.error("the session's recording failed: %s", problem)
            msg += (f". THE RECORDING FAILED ({problem}): the session folder is incomplete; "
                    "free disk space or check the sessions folder")
        if state == "aborted":
            self._set(Step.DRIVE, status=StepStatus.FAILED, message=msg,
                      error=st.reason or "aborted",
                      hint="the robot is stopped; register with the samples recorded so far, "
                           "or start the drive again")
        else:
            self._set(Step.DRIVE, status=StepStatus.DONE, progress=1.0, message=msg,
                      error=None, hint="")

    def _end_session(self, summary: dict | None = None) -> str | None:
        """Close the session of the last drive (kept open for its registration), with the
        drive's outcome: complete, or aborted if the drive was. Returns why it could not be
        closed (session.json not written: it stays ``recording``, and a later call tries
        again), else None."""
        rec = self._recorder
        if rec is None or rec.closed:
            return None
        state, reason, outcome = self._outcome or ("aborted", "ended before the drive "
                                                   "finished", {})
        try:
            if state == "aborted":
                rec.abort(reason or "aborted", {**outcome, **(summary or {})})
            else:
                rec.close({**outcome, **(summary or {})})
        except (SessionError, OSError) as e:
            logger.error("cannot close the session in %s: %s", self._session_folder, e)
            return str(e)
        return None

    def _end_drive_recording(self, reason: str) -> None:
        rec = self._recorder
        if rec is not None and not rec.closed:
            try:
                rec.abort(reason)
            except (SessionError, OSError) as e:
                logger.error("cannot close the session in %s: %s", self._session_folder, e)
        if self._devices is not None:
            self._devices.close()

    def _record_event(self, kind: str, message: str, data: dict | None = None) -> None:
        """An event into the open session, if any; a recording that fails never stops the
        action it records (an emergency stop, an accept): the error is logged."""
        rec = self._recorder
        if rec is None or rec.closed:
            return
        try:
            rec.record_event(kind, message, data)
        except (SessionError, OSError) as e:
            logger.error("cannot record %s in the session: %s", kind, e)

    def _running_autopilot(self, client: Client, action: str) -> Any:
        self.control.check(client)
        if self._status(Step.DRIVE) is not StepStatus.RUNNING:
            raise WorkflowError(f"cannot {action}: the drive is not running", "start the drive")
        ap = self._autopilot
        if ap is None:
            raise WorkflowError(f"cannot {action} yet: the devices are still opening",
                                "wait a moment")
        return ap

    def _ap_call(self, client: Client, action: str, name: str, *args: Any) -> None:
        ap = self._running_autopilot(client, action)
        try:
            getattr(ap, name)(*args)
        except RuntimeError as e:  # the autopilot refuses a transition from its state
            raise WorkflowError(f"cannot {action}: {e}", "see the drive's state") from e
        self._touch()

    def pause_drive(self, client: Client) -> None:
        self._ap_call(client, "pause", "pause")

    def resume_drive(self, client: Client) -> None:
        """Continue after a pause, an emergency stop or a watchdog stop."""
        self._ap_call(client, "resume", "resume")

    def stop_drive(self, client: Client, reason: str = "stopped by the operator") -> None:
        """End the traversal normally (the samples so far are kept for registration)."""
        self.control.check(client)
        if self._status(Step.DRIVE) is not StepStatus.RUNNING:
            raise WorkflowError("the drive is not running", "")
        with self._lock:
            self._stop_request = reason
            ap = self._autopilot
        if ap is not None:
            ap.stop(reason)

    def emergency_stop(self, client: Client, reason: str = "emergency stop") -> None:
        """Stop the robot now. Any connected client may press it (never refused)."""
        why = f"{reason} (pressed by client {client})"
        ap, dev = self._autopilot, self._devices  # no lock first: never wait on a page refresh
        if ap is None:
            with self._lock:
                ap, dev = self._autopilot, self._devices
                if ap is None:
                    self._estop = why
        if ap is not None:
            ap.emergency_stop(why)  # stops the robot in this thread first
        elif dev is not None and dev.robot is not None:  # real devices may have no robot
            dev.robot.stop()
        self._record_event("emergency_stop", why)
        self._touch()

    def take_over(self, client: Client) -> None:
        """Manual teleoperation: the autopilot stops steering until :meth:`hand_back`."""
        self._ap_call(client, "take over", "take_over")

    def teleop(self, client: Client, cmd: Any) -> None:
        """One manual command (``RobotCommand``), clipped by the autopilot to the limits."""
        self._ap_call(client, "teleoperate", "teleop", cmd)

    def hand_back(self, client: Client) -> None:
        self._ap_call(client, "hand back", "hand_back")

    # ------------------------------------------------------------------ Register
    def start_register(self, client: Client) -> None:
        """Run DA-ICP on the recorded EM samples against the plan's centerline."""
        self.control.check(client)
        if self._status(Step.DRIVE) not in (StepStatus.DONE, StepStatus.FAILED) \
                or self._autopilot is None:
            raise WorkflowError("cannot register: no finished drive",
                                "drive first (or stop the running drive)")
        samples, plan = list(self._trajectory), self._plan

        def work(progress) -> str:
            progress(0.2, f"DA-ICP on {len(samples)} EM samples")
            result = self.backend.register(samples, plan)
            with self._lock:
                self._registration, self._reg_state = result, "pending"
            q = result.quality
            return (f"RMS {q.rms_mm:.2f} mm, confidence {q.confidence}, "
                    f"{100 * q.inlier_fraction:.0f} % inliers: accept or reject")

        with self._lock:  # refused while busy before the accepted one is cleared
            self._require_idle("register")
            self._registration, self._reg_state = None, "none"
            self._background(Step.REGISTER, work)

    def accept_registration(self, client: Client) -> None:
        self.control.check(client)
        self._pending_registration("accept")
        view = self._registration_view()
        folder = self._session_folder
        if folder is not None:  # saved first: an accepted registration is always on disk
            from app.pipeline.registration_io import result_to_dict

            doc = result_to_dict(self._registration, software=f"spreg {__version__}",
                                 inputs={"session": folder.name})
            doc["accepted"] = True
            doc["target_error_mm"] = view.target_error_mm
            try:
                write_session_result(folder, "registration", doc)
            except (OSError, ValueError) as e:
                raise WorkflowError(f"cannot accept: the registration could not be saved "
                                    f"in {folder} ({e})", "free disk space or check the "
                                    "sessions folder, then accept again") from e
        with self._lock:
            self._reg_state = "accepted"
        note = ""
        if folder is not None:
            self._record_event("registration", "accepted", {"rms_mm": view.rms_mm})
            why = self._end_session({"rms_mm": view.rms_mm,
                                     "target_error_mm": view.target_error_mm,
                                     "registration": "accepted"})
            if why is not None:  # the registration itself is saved (above)
                note = (f"; the session could not be closed ({why}): it is tried again when "
                        "the next drive starts or the workstation stops")
            try:
                self.index.update(folder)
            except (SessionError, OSError, sqlite3.Error) as e:
                logger.error("cannot index %s: %s", folder, e)
        self._set(Step.REGISTER, message=f"accepted: RMS {view.rms_mm:.2f} mm{note}")
        self._reset_from(Step.EXPORT)
        self._set(Step.EXPORT, message="choose a format to download, or push over OpenIGTLink")

    def reject_registration(self, client: Client) -> None:
        self.control.check(client)
        self._pending_registration("reject")
        with self._lock:
            self._registration, self._reg_state = None, "rejected"
        self._set(Step.REGISTER, status=StepStatus.IDLE, progress=0.0,
                  message="rejected: register again, or drive again for a longer survey")

    def _pending_registration(self, action: str) -> None:
        if self._registration is None or self._reg_state != "pending":
            raise WorkflowError(f"cannot {action}: no registration awaits a decision",
                                "run the registration first")

    @property
    def ct_T_em(self) -> NDArray[np.float64] | None:
        """The current registration (pending or accepted), or None."""
        r = self._registration
        return None if r is None else np.asarray(r.ct_T_em, dtype=np.float64)

    @property
    def registration(self) -> Any:
        return self._registration

    def _target_error_mm(self) -> float | None:
        """Mean error of ct_T_em against the hidden truth (sim) at the targets the session
        reports use (:func:`app.survey.target_points` of the reference tree: the paper's six
        bifurcations), so that the page and a report give one number for one session."""
        from app.survey import target_points

        truth, reg, plan = self._truth_em_T_ct, self._registration, self._plan
        if truth is None or reg is None or plan is None:
            return None
        reference = self._report_reference()[0] or plan.tree
        points = list(target_points(reference).values())
        if not points:
            return None
        return float(target_errors_mm(reg.ct_T_em, np.linalg.inv(truth), np.array(points)).mean())

    # ------------------------------------------------------------------ Export
    def _require_accepted(self, action: str) -> None:
        if self._reg_state != "accepted":
            raise WorkflowError(f"cannot {action}: the registration is not accepted",
                                "register and accept the result first")

    def export_download(self, client: Client, fmt: str) -> ExportFile:
        """The accepted ``ct_T_em`` as a file to download (``fmt`` in json, tfm, dicom-reg)."""
        from app.pipeline.export import ExportError, ExportMetadata

        self.control.check(client)
        self._require_accepted("export")
        if fmt not in FORMATS:
            raise WorkflowError(f"unknown format {fmt!r}", f"choose {', '.join(FORMATS)}")
        info = self._plan.ct_info
        q = self._registration.quality
        now = datetime.now(UTC)
        meta = ExportMetadata(rms_mm=float(q.rms_mm) if math.isfinite(q.rms_mm) else None,
                              confidence=q.confidence,
                              ct_series_instance_uid=info.series_instance_uid,
                              ct_study_instance_uid=info.study_instance_uid,
                              ct_frame_of_reference_uid=info.frame_of_reference_uid,
                              created=now.isoformat(timespec="seconds"),
                              software_version=__version__)
        stem = f"{self._session_folder.name if self._session_folder else 'spreg'}_ct_T_em"
        try:
            out = export_file(fmt, self.ct_T_em, info, meta, stem=stem, created=now)
        except ExportError as e:
            self._set(Step.EXPORT, status=StepStatus.FAILED, error=str(e),
                      hint=_hint_for(e, Step.EXPORT))
            raise WorkflowError(str(e), _hint_for(e, Step.EXPORT)) from e
        self._record_export(f"download {out.filename}")
        return out

    def push_igtl(self, client: Client, host: str, port: int, *, device_name: str = "EMToCT",
                  em_input: str | None = None, timeout_s: float = 3.0) -> None:
        """Send the accepted registration as one OpenIGTLink TRANSFORM to ``host:port``
        (background).

        ``em_input`` None sends ``ct_T_em`` as is (LPS mm, for a receiver that works in the
        CT's DICOM frame); ``"igtl"`` or ``"file"`` sends 3D Slicer's RAS "to parent" matrix
        for EM data streamed to Slicer over OpenIGTLink or loaded from LPS files
        (:func:`app.pipeline.export.slicer_to_parent_ras`), since Slicer takes the numbers it
        receives as RAS. TRANSFORM has no acknowledgement: "sent" means the bytes left.
        """
        from app.devices.igtl import push_transform
        from app.pipeline.export import slicer_to_parent_ras

        self.control.check(client)
        self._require_accepted("push")
        if not (isinstance(port, int) and 0 < port < 65536):
            raise WorkflowError(f"port {port} is not a TCP port", "use 1..65535 (Slicer: 18944)")
        if not host.strip():
            raise WorkflowError("no host given", "type the receiver's address")
        if em_input not in (None, "igtl", "file"):
            raise WorkflowError(f"unknown receiver frame {em_input!r}",
                                "choose LPS as is, or Slicer with EM over OpenIGTLink or files")
        from app.pipeline.export import check_ct_T_em

        matrix = check_ct_T_em(self.ct_T_em, "the accepted ct_T_em")
        frame = "ct_T_em, LPS"
        if em_input is not None:
            matrix = slicer_to_parent_ras(matrix, em_input=em_input)  # type: ignore[arg-type]
            frame = f"Slicer RAS matrix, EM from {'OpenIGTLink' if em_input == 'igtl' else 'files'}"

        def work(progress) -> str:
            progress(0.3, f"connecting to {host}:{port}")
            push_transform(matrix, host, port, device_name, timeout_s=timeout_s)
            what = f"sent TRANSFORM {device_name!r} ({frame}) to {host}:{port}"
            self._record_export(what)
            return what

        self._background(Step.EXPORT, work, reset=False)

    def _record_export(self, what: str) -> None:
        with self._lock:
            self._exports.append(what)
            exports = list(self._exports)
        folder = self._session_folder
        if folder is not None:
            write_session_result(folder, "exports", {"exports": exports})
            self.index.update(folder)
        self._set(Step.EXPORT, status=StepStatus.DONE, progress=1.0, message=what, error=None,
                  hint="")

    # ------------------------------------------------------------------ live data
    def live_status(self) -> Any:
        """The autopilot's status now (None before a drive)."""
        ap = self._autopilot
        return None if ap is None else ap.status()

    def trajectory_em(self) -> NDArray[np.float64]:
        """(N, 3) valid EM tip positions of the current or last drive, ``em`` mm."""
        ap = self._autopilot
        if ap is None:
            return np.zeros((0, 3))
        samples = ap.trajectory() if self._status(Step.DRIVE) is StepStatus.RUNNING \
            else self._trajectory
        pts = [s.em_T_tip[:3, 3] for s in samples if s.valid]
        return np.array(pts, dtype=np.float64).reshape(-1, 3)

    def tip_pose_em(self) -> NDArray[np.float64] | None:
        """The newest valid ``em_T_tip`` (4, 4), or None."""
        ap = self._autopilot
        if ap is None:
            return None
        samples = ap.trajectory() if self._status(Step.DRIVE) is StepStatus.RUNNING \
            else self._trajectory
        for s in reversed(samples):
            if s.valid:
                return s.em_T_tip
        return None

    def render_virtual(self) -> NDArray[np.uint8] | None:
        """Virtual bronchoscopy at the tip through the current registration; None before it
        (or without a tip pose)."""
        reg, em_T_tip, plan = self.ct_T_em, self.tip_pose_em(), self._plan
        if reg is None or em_T_tip is None or plan is None:
            return None
        if self._renderer is None:
            from app.pipeline.render import CameraModel, EndoscopeRenderer

            mesh = plan.lumen_mesh
            self._renderer = EndoscopeRenderer(mesh.vertices, mesh.faces,
                                               camera=CameraModel(224, 224))
        return self._renderer.render(reg @ em_T_tip @ self._tip_T_cam).rgb

    def _slice_point(self) -> tuple[NDArray[np.float64], str]:
        """Where the slices go: the registered tip, else the route point the drive heads for
        (the target airway's start), else the carina."""
        reg, em_T_tip, tree = self.ct_T_em, self.tip_pose_em(), self._plan.tree
        if reg is not None and em_T_tip is not None:
            return (reg @ em_T_tip)[:3, 3], "at the registered tip"
        st = self.live_status()
        tid = getattr(st, "target_id", None)
        if tid is not None and 0 <= int(tid) < len(tree):
            return tree[int(tid)].points[0], "at the planned route point (not registered yet)"
        return tree[0].points[-1], "at the carina (planned route start)"

    def tip_slices(self) -> tuple[str, tuple[SlicePlane, ...]] | None:
        """The CT's axial, coronal and sagittal planes at :meth:`_slice_point` and a caption
        (recomputed when the point moves by 1 mm); None before planning."""
        if self._ct is None or self._plan is None:
            return None
        point, where = self._slice_point()
        key = (id(self._ct), *np.round(point).tolist())
        cached = self._slices
        if cached is None or cached[0] != key:
            cached = self._slices = (key, where, slice_planes(self._ct, point))
        return cached[1], cached[2]

    def attention_frame(self, image: NDArray[np.uint8], prediction: Any
                        ) -> tuple[NDArray[np.uint8], str]:
        """The live frame with the network's attention (AMAPT) or a synthetic gaze heatmap
        over it, and which of the two it is (:func:`app.workflow_views.attention_view`)."""
        st = self.live_status()
        return attention_view(image, prediction, getattr(st, "target_id", None),
                              seed=int(getattr(st, "n_em_samples", 0)))

    def truth_path_error(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """Simulation only: (s since start, mm) distance of the *true* tip to the reference
        centerline so far (the world's hidden truth; None on a patient or before a drive)."""
        dev = self._devices
        path = None if dev is None else dev.truth_tip_path()
        reference = self._report_reference()[0]
        if path is None or reference is None or not len(path[0]):
            return None
        return path_error_series(path[0], path[1], reference)

    # ------------------------------------------------------------------ snapshot
    def _drive_view(self, st: Any) -> DriveView:
        dev = self._devices
        return DriveView(str(st.state), str(st.mode), str(st.target_name),
                         tuple(st.landmarks_reached), float(st.progress), float(st.elapsed_s),
                         int(st.n_em_samples), st.reason, self._speed,
                         None if dev is None else dev.real_time_factor())

    def _registration_view(self) -> RegistrationView | None:
        r = self._registration
        if r is None:
            return None
        q = r.quality
        return RegistrationView(self._reg_state, float(q.rms_mm), str(q.confidence),
                                float(q.inlier_fraction), int(q.n_points),
                                len(r.hypotheses), tuple(q.reasons), self._target_error_mm())

    def snapshot(self, *, deidentify: bool = False) -> WorkflowSnapshot:
        """The whole state now (see :class:`WorkflowSnapshot`)."""
        ap = self._autopilot  # its status outside our lock: an emergency stop takes ours
        live = ap.status() if ap is not None and self._final_drive is None else None
        with self._lock:
            plan = self._plan
            summary = "" if plan is None else self._steps[Step.PLAN].message
            drive = self._final_drive
            if drive is None and live is not None and ap is self._autopilot:
                drive = self._drive_view(live)
            kind = self._model_kind
            return WorkflowSnapshot(
                revision=self._revision,
                steps=tuple(self._steps[s] for s in Step),
                controller=self.control.holder,
                clients=self.control.clients,
                busy=self._busy,
                ct=self.ct_description(deidentify=deidentify),
                plan_summary=summary,
                model_kind=kind,
                model_choices=self.backend.model_choices(),
                model_note=self.backend.model_note(kind or self.backend.model_choices()[0]),
                drive=drive,
                registration=self._registration_view(),
                session_id=None if self._session_folder is None else self._session_folder.name,
                exports=tuple(self._exports),
                backend=self.backend.name,
            )

    @property
    def revision(self) -> int:
        return self._revision

    def close(self, *, wait_s: float = 30.0) -> None:
        """Shut down: cancel a running background step (waiting up to ``wait_s`` for it to
        clean up, e.g. a training run's partial output), stop a running drive (recording
        aborted) and close the devices."""
        if self._busy is not None:
            self._cancel.set()
            if not self.wait_idle(wait_s):
                logger.warning("%s still running at shutdown", self._busy)
        ap = self._autopilot
        if ap is not None and self._status(Step.DRIVE) is StepStatus.RUNNING:
            ap.emergency_stop("workstation shut down")  # the robot first
            ap.stop("workstation shut down")
            ap.wait(5.0)
            close = getattr(ap, "close", None)
            if close is not None:
                close()
        self._end_session()
        self._end_drive_recording("workstation shut down")
