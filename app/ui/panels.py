"""The procedure panels of one browser client, bound to the workflow.

Each connected client gets its own widgets (its own streaming switch, de-identification and
notifications) over the one shared :class:`~app.workflow.Workflow`. Callbacks only call the
workflow; a refusal (:class:`~app.workflow.WorkflowError`) or failure is shown to that
client as a notification with its hint. :meth:`ProcedurePanel.refresh` redraws every status
from a :class:`~app.workflow.WorkflowSnapshot`; buttons that change the procedure are disabled
for observers, except the emergency stop, and for the client in control while their step
cannot act (Plan before a CT is loaded, Accept with no registration pending, a step's Cancel
while another runs...). The workflow refuses such calls anyway, with a hint.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import viser

from app.devices.base import RobotCommand
from app.pipeline.volume import CTLoadError
from app.workflow import (
    DriveView,
    Step,
    StepStatus,
    Workflow,
    WorkflowError,
    WorkflowSnapshot,
)
from app.workflow_backend import TRAIN_KIND
from app.workflow_export import FORMATS, PUSH_FRAMES

__all__ = ["ProcedurePanel", "drive_markdown", "step_markdown"]

log = logging.getLogger(__name__)

#: The receiver-frame dropdown's first entry: nothing chosen yet.
CHOOSE_FRAME = "choose the receiver's frame"

_ICON = {StepStatus.IDLE: "○", StepStatus.RUNNING: "◐", StepStatus.DONE: "●",
         StepStatus.FAILED: "✖"}


def step_markdown(view) -> str:
    """One step's status line, message, and error with hint."""
    text = f"**{_ICON[view.status]} {view.status.value}**"
    if view.message:
        text += f" — {view.message}"
    if view.error:
        text += f"\n\n**Error:** {view.error}"
        if view.hint:
            text += f"\n\n**What to do:** {view.hint}"
    return text


@dataclass
class _StepWidgets:
    status: viser.GuiMarkdownHandle
    progress: viser.GuiProgressBarHandle


@dataclass
class ProcedurePanel:
    """Widgets of one client (see the module docstring)."""

    client: viser.ClientHandle
    workflow: Workflow
    on_action: Callable[[str], None]
    demo_ct: Path | None = None
    steps: dict[Step, _StepWidgets] = field(default_factory=dict)
    controls: list[Any] = field(default_factory=list)
    _when: dict[int, Callable[[WorkflowSnapshot], bool]] = field(default_factory=dict)
    revision: int = -1
    folder: str | None = None

    def __post_init__(self) -> None:
        gui = self.client.gui
        self.control_md = gui.add_markdown("")
        self.take = self._button(gui, "Take control", lambda c: self.workflow.request_control(c),
                                 always=True)
        self.release = self._button(gui, "Release control",
                                    lambda c: self.workflow.release_control(c))
        self.pass_to = gui.add_dropdown("Pass control to", ("-",))
        self._button(gui, "Pass control", self._pass)
        self.estop = self._button(gui, "EMERGENCY STOP", lambda c: self.workflow.emergency_stop(
            c, "emergency stop"), always=True, color="red")
        self._load_ct(gui)
        self._plan(gui)
        self._model(gui)
        self._drive(gui)
        self._register(gui)
        self._export(gui)

    # ------------------------------------------------------------------ helpers
    def _guard(self, name: str, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        def callback(event) -> None:
            self.on_action(name)
            try:
                fn(event.client_id)
            except WorkflowError as e:
                self.notify("Refused", f"{e.message}. {e.hint}".strip(), "red")
            except Exception as e:  # shown to the operator, logged for the engineer
                log.exception("%s failed", name)
                self.notify(f"{name} failed", str(e) or type(e).__name__, "red")
        return callback

    def _button(self, gui, label: str, fn, *, always: bool = False, color=None,
                when: Callable[[WorkflowSnapshot], bool] | None = None):
        """A button calling ``fn(client)``; unless ``always``, enabled only for the client in
        control, and only while ``when(snapshot)`` holds (the step it acts on can act)."""
        b = gui.add_button(label, color=color)
        b.on_click(self._guard(label, fn))
        if not always:
            self.controls.append(b)
            if when is not None:
                self._when[id(b)] = when
        return b

    def notify(self, title: str, body: str, color: str = "blue") -> None:
        self.client.add_notification(title, body, auto_close_seconds=8.0, color=color)

    def _step_folder(self, gui, step: Step):
        folder = gui.add_folder(f"{step.index + 1}. {step.value}")
        with folder:
            self.steps[step] = _StepWidgets(gui.add_markdown(""), gui.add_progress_bar(0.0))
        return folder

    def _pass(self, client: Any) -> None:
        value = self.pass_to.value
        if value == "-":
            raise WorkflowError("no client chosen", "choose a connected client to pass to")
        self.workflow.pass_control(client, int(value.split()[-1]))

    # ------------------------------------------------------------------ the steps
    def _load_ct(self, gui) -> None:
        wf = self.workflow
        with self._step_folder(gui, Step.LOAD_CT):
            if self.demo_ct is not None:
                self._button(gui, "Load the demo phantom",
                             lambda c: wf.load_ct_path(c, str(self.demo_ct)))
            self.upload = gui.add_upload_button("Upload DICOM zip", mime_type=".zip")
            self.upload.on_upload(self._guard("upload", lambda c: wf.load_ct_upload(
                c, self.upload.value.name, self.upload.value.content)))
            self.controls.append(self.upload)
            self.browse_md = gui.add_markdown("")
            self.entries = gui.add_dropdown("Entry", ("-",))
            self._button(gui, "Open folder", lambda c: self._open(self._entry_path()), always=True)
            self._button(gui, "Up", lambda c: self._open(
                wf.roots.parent_of(self.folder) if self.folder else None), always=True)
            self.series = gui.add_dropdown("Series", ("-",))
            self._button(gui, "Load this folder's series", self._load_folder)
            self._button(gui, "Load selected file", lambda c: wf.load_ct_path(
                c, self._entry_path()))
            self.deidentify = gui.add_checkbox("De-identified display", initial_value=True)
            self.deidentify.on_update(lambda _: self._force())
            self.ct_md = gui.add_markdown("")
        self._open(None)

    def _entry_path(self) -> str:
        name = self.entries.value
        if name == "-":
            raise WorkflowError("nothing selected", "choose an entry first")
        listing = {e.name: e.path for e in self.workflow.browse(self.folder)}
        return listing[name.rstrip("/")]

    def _open(self, path: str | None) -> None:
        entries = self.workflow.browse(path)
        self.folder = path
        self.entries.options = tuple(e.name + ("/" if e.is_dir else "") for e in entries) or ("-",)
        where = path or "the allowed folders"
        self._series = {}
        self.series.options = ("-",)
        self.browse_md.content = f"Browsing **{where}**"  # before the headers are read
        try:
            series = self.workflow.series_in(path) if path else []
        except (CTLoadError, OSError) as e:  # a damaged file below: the folder still browses
            self.browse_md.content = f"Browsing **{where}**; its series cannot be listed: {e}"
            return
        self._series = {s.label: s.series_uid for s in series}
        self.series.options = tuple(self._series) or ("-",)
        found = f"; {len(series)} DICOM series here" if series else ""
        self.browse_md.content = f"Browsing **{where}**{found}"

    def _load_folder(self, client: Any) -> None:
        if not self.folder or not self._series:
            raise WorkflowError("this folder holds no DICOM series", "open a DICOM folder first")
        self.workflow.load_ct_path(client, self.folder,
                                   series_uid=self._series.get(self.series.value))

    def _plan(self, gui) -> None:
        with self._step_folder(gui, Step.PLAN):
            self.seed = gui.add_text("Seed point x y z (mm, optional)", initial_value="")
            self.threshold = gui.add_text("Threshold HU (optional)", initial_value="")
            self._button(gui, "Plan", self._start_plan, when=_can_plan)
            self._button(gui, "Cancel planning", lambda c: self.workflow.cancel(c, Step.PLAN),
                         when=lambda s: s.busy is Step.PLAN)
            self.plan_md = gui.add_markdown("")

    def _start_plan(self, client: Any) -> None:
        try:
            seed = [float(v) for v in self.seed.value.replace(",", " ").split()] or None
            thr = float(self.threshold.value) if self.threshold.value.strip() else None
        except ValueError as e:
            raise WorkflowError(f"not a number: {e}", "type numbers, e.g. 0 -20 150") from e
        self.workflow.start_plan(client, seed_ct=seed, threshold_hu=thr)

    def _model(self, gui) -> None:
        choices = self.workflow.backend.model_choices()
        with self._step_folder(gui, Step.MODEL):
            self.model = gui.add_dropdown("Perception", choices, initial_value=choices[0])
            self.model.on_update(lambda _: self._force())  # its note follows the choice
            self.train_minutes = gui.add_number("Training minutes", initial_value=20.0,
                                                min=1.0, max=600.0, step=1.0,
                                                hint="only for " + TRAIN_KIND)
            self._button(gui, "Prepare model", self._start_model, when=_can_prepare)
            self._button(gui, "Cancel training",
                         lambda c: self.workflow.cancel(c, Step.MODEL),
                         when=lambda s: s.busy is Step.MODEL)
            self.model_md = gui.add_markdown("")

    def _start_model(self, client) -> None:
        kind = self.model.value
        minutes = float(self.train_minutes.value) if kind == TRAIN_KIND else None
        self.workflow.start_model(client, kind, train_minutes=minutes)

    def _drive(self, gui) -> None:
        wf = self.workflow
        with self._step_folder(gui, Step.DRIVE):
            self.speed = gui.add_slider("Speed (x real time)", min=0.25, max=4.0, step=0.25,
                                        initial_value=1.0)
            self._button(gui, "Start traversal", lambda c: wf.start_drive(
                c, speed=float(self.speed.value)), when=_can_start)
            self._button(gui, "Pause", lambda c: wf.pause_drive(c), when=_driving)
            self._button(gui, "Resume", lambda c: wf.resume_drive(c), when=_driving)
            self._button(gui, "Stop", lambda c: wf.stop_drive(c), when=_driving)
            self.drive_md = gui.add_markdown("")
            with gui.add_folder("Manual teleoperation", expand_by_default=False):
                self._button(gui, "Take over", lambda c: wf.take_over(c), when=_driving)
                self.pitch = gui.add_slider("Pitch (deg)", min=-60, max=60, step=5,
                                            initial_value=0)
                self.yaw = gui.add_slider("Yaw (deg)", min=-60, max=60, step=5, initial_value=0)
                for label, v in (("Insert", 3.0), ("Hold", 0.0), ("Retract", -3.0)):
                    self._button(gui, label, lambda c, v=v: wf.teleop(c, self._command(v)),
                                 when=_driving)
                self._button(gui, "Hand back", lambda c: wf.hand_back(c), when=_driving)

    def _command(self, velocity_mm_s: float) -> RobotCommand:
        return RobotCommand(insertion_velocity_mm_s=velocity_mm_s,
                            pitch_rad=math.radians(float(self.pitch.value)),
                            yaw_rad=math.radians(float(self.yaw.value)))

    def _register(self, gui) -> None:
        wf = self.workflow
        with self._step_folder(gui, Step.REGISTER):
            self._button(gui, "Register (DA-ICP)", lambda c: wf.start_register(c),
                         when=_can_register)
            self.reg_md = gui.add_markdown("")
            self._button(gui, "Accept", lambda c: wf.accept_registration(c), when=_pending)
            self._button(gui, "Reject", lambda c: wf.reject_registration(c), when=_pending)

    def _export(self, gui) -> None:
        with self._step_folder(gui, Step.EXPORT):
            for fmt, (suffix, _, _) in FORMATS.items():
                self._button(gui, f"Download {suffix}", lambda c, f=fmt: self._download(c, f),
                             when=_accepted)
            gui.add_markdown("\n".join(f"- `{s}`: {w}" for s, _, w in FORMATS.values()))
            self.igtl_host = gui.add_text("OpenIGTLink host", initial_value="127.0.0.1")
            self.igtl_port = gui.add_number("Port", initial_value=18944, min=1, max=65535, step=1)
            # no default: a matrix read in the wrong frame misplaces the CT by centimetres
            self.igtl_frame = gui.add_dropdown("Receiver frame", (CHOOSE_FRAME, *PUSH_FRAMES),
                                               initial_value=CHOOSE_FRAME)
            self._button(gui, "Push over OpenIGTLink", self._push, when=_accepted)
            self.export_md = gui.add_markdown("")

    def _push(self, client: Any) -> None:
        frame = self.igtl_frame.value
        if frame not in PUSH_FRAMES:
            raise WorkflowError("no receiver frame chosen", "choose how the receiver reads the "
                                "matrix: " + "; ".join(PUSH_FRAMES))
        self.workflow.push_igtl(client, self.igtl_host.value, int(self.igtl_port.value),
                                em_input=PUSH_FRAMES[frame])

    def _download(self, client: Any, fmt: str) -> None:
        f = self.workflow.export_download(client, fmt)
        self.client.send_file_download(f.filename, f.content, save_immediately=True)

    # ------------------------------------------------------------------ redraw
    def _force(self) -> None:
        self.revision = -1

    def refresh(self, snap: WorkflowSnapshot) -> None:
        """Redraw every status from ``snap`` (only when it changed)."""
        if snap.revision == self.revision:
            return
        self.revision = snap.revision
        me = self.client.client_id
        holder = snap.controller
        who = ("**you have control**" if holder == me else "nobody has control"
               if holder is None else f"client {holder} has control; **you are observing**")
        self.control_md.content = f"You are client {me}: {who}."
        others = tuple(f"client {c}" for c in snap.clients if c != me) or ("-",)
        self.pass_to.options = others
        mine = holder == me
        for w in self.controls:
            when = self._when.get(id(w))
            w.disabled = not mine or (when is not None and not when(snap))
        self.take.disabled = holder is not None
        for step, w in self.steps.items():
            v = snap.step(step)
            w.status.content = step_markdown(v)
            w.progress.value = 100.0 * (1.0 if v.status is StepStatus.DONE else v.progress)
        ct = self.workflow.ct_description(deidentify=bool(self.deidentify.value))
        self.ct_md.content = "" if ct is None else "\n".join(
            f"- {k}: {v}" for k, v in ct.items())
        self.plan_md.content = snap.plan_summary
        chosen = self.model.value  # the note of the perception chosen in the dropdown
        shown = snap.model_kind or snap.model_choices[0]  # the one the snapshot's note is of
        self.model_md.content = (snap.model_note if chosen == shown
                                 else self.workflow.backend.model_note(chosen))
        self.drive_md.content = drive_markdown(snap.drive)
        self.reg_md.content = _registration_markdown(snap)
        self.export_md.content = "\n".join(f"- {e}" for e in snap.exports)


def _idle(s: WorkflowSnapshot) -> bool:
    return s.busy is None and s.step(Step.DRIVE).status is not StepStatus.RUNNING


def _can_plan(s: WorkflowSnapshot) -> bool:
    return _idle(s) and s.step(Step.LOAD_CT).status is StepStatus.DONE


def _can_prepare(s: WorkflowSnapshot) -> bool:
    return _idle(s) and s.step(Step.PLAN).status is StepStatus.DONE


def _can_start(s: WorkflowSnapshot) -> bool:
    return _idle(s) and s.step(Step.MODEL).status is StepStatus.DONE


def _driving(s: WorkflowSnapshot) -> bool:
    return s.step(Step.DRIVE).status is StepStatus.RUNNING


def _can_register(s: WorkflowSnapshot) -> bool:
    return _idle(s) and s.step(Step.DRIVE).status in (StepStatus.DONE, StepStatus.FAILED)


def _pending(s: WorkflowSnapshot) -> bool:
    return s.registration is not None and s.registration.state == "pending"


def _accepted(s: WorkflowSnapshot) -> bool:
    return s.registration is not None and s.registration.state == "accepted"


def drive_markdown(d: DriveView | None) -> str:
    """The Drive step's state line: state, mode, target, time, EM samples, landmarks; the pace
    of a simulated world that waits for perception; the reason of a stop."""
    if d is None:
        return ""
    text = (f"State **{d.state}** ({d.mode}), toward {d.target_name}; {d.elapsed_s:.0f} s, "
            f"{d.n_em_samples} EM samples, landmarks reached: "
            f"{', '.join(d.landmarks_reached) or 'none'}")
    ended = d.state in ("done", "aborted")
    if d.real_time_factor is not None and d.real_time_factor < 0.9:
        text += (f"\n\nThe simulated world {'ran' if ended else 'has run'} at "
                 f"{d.real_time_factor * d.speed:.2f} x real time on average (asked: "
                 f"{d.speed:g} x): it waits for the autopilot, which this machine cannot run "
                 "as often per simulated second as the drive needs at that speed, or the "
                 "machine cannot simulate it faster (times are simulated seconds)")
    if d.reason:
        text += f"\n\n{'Outcome' if d.state == 'done' else 'Reason'}: {d.reason}"
    return text


def _registration_markdown(snap: WorkflowSnapshot) -> str:
    r = snap.registration
    if r is None:
        return ""
    te = "" if r.target_error_mm is None else (
        f"\n- Target error (simulation truth, at the landmarks): {r.target_error_mm:.2f} mm")
    reasons = "".join(f"\n- Warning: {x}" for x in r.reasons)
    rms = f"{r.rms_mm:.2f}" if np.isfinite(r.rms_mm) else "-"
    return (f"**{r.state}**\n- RMS {rms} mm, confidence **{r.confidence}**\n"
            f"- {100 * r.inlier_fraction:.0f} % inliers of {r.n_points} points, "
            f"{r.n_hypotheses} hypotheses{te}{reasons}")
