"""The browser workstation: one viser server over one :class:`~app.workflow.Workflow`.

Each client gets the tabs *Procedure* (the six steps, :mod:`app.ui.panels`), *Views* (live
endoscope and virtual bronchoscopy side by side, with the predicted airways and, on a switch,
the network's attention or a synthetic gaze heatmap; plots of the traversal error, simulation
truth, and of the registration residuals) and *Review* (:mod:`app.ui.review`); the 3D scene
(:mod:`app.ui.scene3d`) is shared, with CT slice planes at the tip. One refresh thread redraws
statuses when the workflow's revision moves, streams the 2D views to every client that has
streaming on (``Stream live views``; tests switch it off), and updates the 3D trajectory,
tip, slices and plots.

Measured numbers are kept in :attr:`WorkstationApp.stats`: live-view frames pushed per second
(server side) and the last callback times, for the acceptance checks.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser
import viser.uplot as uplot

from app.ui._frames import caption, placeholder, side_by_side, with_predictions
from app.ui.panels import ProcedurePanel
from app.ui.review import ReviewPanel
from app.ui.scene3d import SceneView
from app.workflow import Step, StepStatus, Workflow

__all__ = ["LiveStats", "WorkstationApp"]

log = logging.getLogger(__name__)

NO_VIDEO = placeholder(("no live video", "start the traversal"))
NOT_REGISTERED = placeholder(("not registered yet:", "the virtual view appears",
                              "after registration"))


@dataclass
class LiveStats:
    """Server-side measurements (times from ``time.monotonic``)."""

    pushes: deque = field(default_factory=lambda: deque(maxlen=120))
    compose_s: deque = field(default_factory=lambda: deque(maxlen=120))
    actions: dict[str, float] = field(default_factory=dict)
    actions_wall: dict[str, float] = field(default_factory=dict)  # time.time(), vs a browser's
    action_events: dict[str, threading.Event] = field(default_factory=dict)

    def fps(self) -> float:
        """Live-view frames pushed per second over the last ~2 s."""
        now = time.monotonic()
        recent = [t for t in self.pushes if now - t < 2.0]
        return 0.0 if len(recent) < 2 else (len(recent) - 1) / max(recent[-1] - recent[0], 1e-6)

    def action(self, name: str) -> None:
        self.actions[name] = time.monotonic()
        self.actions_wall[name] = time.time()
        self.action_events.setdefault(name, threading.Event()).set()

    def event(self, name: str) -> threading.Event:
        return self.action_events.setdefault(name, threading.Event())


@dataclass
class _Client:
    procedure: ProcedurePanel
    review: ReviewPanel
    stream: viser.GuiCheckboxHandle
    overlay: viser.GuiCheckboxHandle
    live: viser.GuiImageHandle
    fps_md: viser.GuiMarkdownHandle
    attention: viser.GuiCheckboxHandle
    slices: viser.GuiCheckboxHandle
    slices_md: viser.GuiMarkdownHandle
    error_plot: viser.GuiUplotHandle
    residual_plot: viser.GuiUplotHandle
    shown: int = -1  # the composite id this client was last sent
    plotted: tuple = (None, None)  # what the two plots show (keys)


def _plot(gui, title: str, x_label: str, y_label: str, colour: str) -> viser.GuiUplotHandle:
    empty = (np.zeros(1), np.zeros(1))
    return gui.add_uplot(empty, (uplot.Series(label=x_label),
                                 uplot.Series(label=y_label, stroke=colour, width=1.5)),
                         title=title, aspect=2.0)


#: What the 3D view's colours mean, in particular which trajectories are not in the CT frame.
LEGEND_3D = (
    "**3D view**: the planned airway (centerline by generation), the route (green line), the "
    "targets (blue). EM trajectory: *orange* as recorded, in the tracker's own frame: where it "
    "lies against the airway means nothing before registration; *green* once registered, "
    "mapped into the CT; "
    "DA-ICP points green (0 mm) to red (5 mm or more). *Purple*: a session this browser "
    "replays in the Review tab, mapped into the CT by the registration accepted in it when it "
    "was recorded on the CT loaded now, else as recorded (tracker frame; the Review tab says "
    "which); other browsers do not see it."
)

class WorkstationApp:
    """See the module docstring.

    Parameters
    ----------
    workflow : Workflow
    title, note : str
        Page heading, and a note shown under it (e.g. which perceiver drives and why).
    demo_ct : path, optional
        A CT offered by a one-click "Load the demo phantom" button.
    host, port : str, int
        Bind address (this machine only by default) and port (0 picks a free one).
    rate_hz : float
        Refresh rate of the live views.
    """

    def __init__(self, workflow: Workflow, *, title: str = "SpReg workstation",
                 note: str = "", demo_ct: Path | None = None, host: str = "127.0.0.1",
                 port: int = 8080, rate_hz: float = 30.0) -> None:
        self.workflow = workflow
        self.title, self.note, self.demo_ct = title, note, demo_ct
        self.rate_hz = rate_hz
        self.stats = LiveStats()
        self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        self.scene = SceneView(self.server)
        self._clients: dict[int, _Client] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._last_frame_key: object = None
        self._composite = side_by_side(NO_VIDEO, NOT_REGISTERED)
        self._composite_id = 0
        # this frame's pictures per (overlay, attention) choice: each client gets its own
        self._composites: dict[tuple[bool, bool], tuple[np.ndarray, int]] = {}
        self._virtual: np.ndarray | None = None
        self._shown_registration: object = None
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._thread = threading.Thread(target=self._loop, name="spreg-ui", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    # ------------------------------------------------------------------ clients
    def _connect(self, client: viser.ClientHandle) -> None:
        self.workflow.client_joined(client.client_id)
        gui = client.gui
        gui.add_markdown(f"## {self.title}\n{self.note}")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Procedure"):
            proc = ProcedurePanel(client, self.workflow, self.stats.action, demo_ct=self.demo_ct)
        with tabs.add_tab("Views"):
            stream = gui.add_checkbox("Stream live views", initial_value=True)
            overlay = gui.add_checkbox("Show predicted airways", initial_value=True)
            attention = gui.add_checkbox("Show attention / gaze", initial_value=False)
            live = gui.add_image(self._composite, label="Live | virtual", format="jpeg",
                                 jpeg_quality=80)
            fps_md = gui.add_markdown("")
            slices = gui.add_checkbox("CT slices at the tip (3D view)", initial_value=True)
            slices_md = gui.add_markdown("")
            gui.add_markdown(LEGEND_3D)
            error_plot = _plot(gui, "Traversal error over time (simulation truth)",
                               "time (s)", "true tip to centerline (mm)", "#D55E00")
            residual_plot = _plot(gui, "Registration residuals per point", "point",
                                  "residual (mm)", "#0072B2")
        with tabs.add_tab("Review"):
            review = ReviewPanel(client, self.workflow.review,  # its 3D: this browser's only
                                 lambda pts, upto: self.scene.show_review(pts, upto,
                                                                          client.scene),
                                 self._route_names)
        with self._lock:
            self._clients[client.client_id] = _Client(proc, review, stream, overlay, live,
                                                      fps_md, attention, slices, slices_md,
                                                      error_plot, residual_plot)

    def _route_names(self) -> dict[int, str]:
        route = self.workflow.route
        return {} if route is None else dict(route.names)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)
        self.workflow.client_left(client.client_id)

    # ------------------------------------------------------------------ the refresh loop
    def _loop(self) -> None:
        """Refresh at ``rate_hz`` on a fixed schedule (the work's own time is not added to
        the period); after a stall longer than a period it starts afresh rather than
        catching up. Every 10 s of streaming the pushed frame rate goes to the log."""
        period = 1.0 / self.rate_hz
        tick = 0
        due = time.monotonic() + period
        logged = time.monotonic()
        while not self._stop.wait(max(due - time.monotonic(), 0.0)):
            try:
                self._refresh(tick)
            except Exception:  # keep the page alive; the log says what broke
                log.exception("UI refresh failed")
            tick += 1
            now = time.monotonic()
            due = due + period if now - due < period else now + period
            if now - logged >= 10.0:
                logged = now
                fps = self.stats.fps()
                if fps > 0:
                    compose = sorted(self.stats.compose_s)
                    log.info("live views: %.1f frames/s pushed (server side), compose %.0f ms "
                             "median", fps, 1e3 * compose[len(compose) // 2] if compose else 0)

    def _refresh(self, tick: int) -> None:
        wf = self.workflow
        snap = wf.snapshot()
        with self._lock:
            clients = list(self._clients.values())
        for c in clients:
            c.procedure.refresh(snap)
        plan = wf.plan if snap.step(Step.PLAN).status is StepStatus.DONE else None
        self.scene.show_plan(plan, wf.route if plan is not None else None)  # None clears it
        ct_T_em = wf.ct_T_em
        if tick % int(self.rate_hz) == 0:  # the 3D trajectory once a second (browser load)
            self.scene.show_trajectory(wf.trajectory_em(), ct_T_em)
            reg = wf.registration
            if reg is not self._shown_registration:
                self._shown_registration = reg
                self.scene.show_residuals(None if reg is None else reg.points_em,
                                          None if reg is None else reg.residuals_mm, ct_T_em)
            self._slow_views(clients, plot=tick % (5 * int(self.rate_hz)) == 0)
        if tick % 4 == 0:
            self.scene.show_tip(wf.tip_pose_em(), ct_T_em)
        streaming = [c for c in clients if c.stream.value]
        if not streaming:
            return
        pushed = False
        for c in streaming:
            image, image_id = self._compose(snap, ct_T_em, bool(c.overlay.value),
                                            bool(c.attention.value))
            if c.shown != image_id:
                c.live.image, c.shown, pushed = image, image_id, True
            if tick % 10 == 0:
                c.fps_md.content = (f"Live views: {self.stats.fps():.1f} new frames/s "
                                    "(server side)")
        if pushed:
            self.stats.pushes.append(time.monotonic())

    def _slow_views(self, clients: list[_Client], *, plot: bool) -> None:
        """Once a second: the CT slices at the tip (3D, shared); when ``plot``, each client's
        plots (every 5 s: the truth path grows with every simulator step)."""
        wf = self.workflow
        slices = wf.tip_slices() if any(c.slices.value for c in clients) else None
        self.scene.show_slices(None if slices is None else slices[1])
        where = "" if slices is None else f"CT slices {slices[0]}."
        for c in clients:
            c.slices_md.content = where
        if not plot:
            return
        error = wf.truth_path_error()
        reg = wf.registration
        keys = (None if error is None else len(error[0]), id(reg))
        for c in clients:
            if c.plotted == keys:
                continue
            c.plotted = keys
            if error is not None:
                c.error_plot.data = error
            if reg is not None:
                r = np.asarray(reg.residuals_mm, dtype=np.float64)
                c.residual_plot.data = (np.arange(len(r), dtype=np.float64), r)

    def _compose(self, snap, ct_T_em, overlay: bool, attention: bool = False
                 ) -> tuple[np.ndarray, int]:
        """The side-by-side image for the newest frame with a client's overlay and attention
        choice, and its id (each picture made once per frame and choice; the virtual view once
        per frame)."""
        st = self.workflow.live_status()
        frame = None if st is None else st.last_frame
        key = (None if frame is None else frame.index,
               None if ct_T_em is None else float(ct_T_em.sum()))
        t0 = time.perf_counter()
        if key != self._last_frame_key:
            self._last_frame_key = key
            self._composites = {}
            self._virtual = self.workflow.render_virtual() if ct_T_em is not None else None
        choice = (overlay, attention)
        if choice in self._composites:
            return self._composites[choice]
        if frame is None:
            live = NO_VIDEO
        else:
            live = frame.image
            pred = st.last_prediction
            if attention:
                live, label = self.workflow.attention_frame(live, pred)
                live = caption(live, label)
            route = self.workflow.route
            if overlay and pred is not None and route is not None:
                live = with_predictions(live, pred, route.names, getattr(st, "target_id", None))
        virtual = self._virtual
        self._composite = side_by_side(live, NOT_REGISTERED if virtual is None else virtual)
        self._composite_id += 1
        self._composites[choice] = (self._composite, self._composite_id)
        self.stats.compose_s.append(time.perf_counter() - t0)
        return self._composites[choice]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.workflow.close()
        self.server.stop()
