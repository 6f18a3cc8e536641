"""The autonomous traversal as it runs: devices in, commands out, everything recorded, safely.

:class:`Autopilot` ties a camera, an EM tracker and a robot (the protocols of
:mod:`app.devices.base`) to a perceiver (AMAPT, or the simulator's oracle) and the pure
:class:`~app.pipeline.traversal.TraversalController`. Each :meth:`Autopilot.tick`:

1. drains the tracker (every EM sample kept, valid or not, and recorded); the EM pose is never
   used to steer;
2. takes the newest camera frame, if there is one, records it, runs the perceiver on it and
   records the prediction (the controller gets it smoothed over frames:
   :class:`~app.pipeline.perception.PredictionSmoother`);
3. reads the robot's state and, while running, steps the controller and sends its command
   (clipped to the speed, bending and insertion limits), recording both.

Two ways to run it, with the same code:

- real time: :meth:`start` runs ticks on a control thread and a separate watchdog thread;
  ``clock`` is the devices' clock: monotonic wall time with hardware, the world's clock in a
  simulation that runs in real time (:class:`~app.devices.sim.world.RealTimeDriver`, whose
  world waits for a slow perceiver, and so does the watchdog's time);
- stepped (headless simulation, tests): the caller advances the simulated world and calls
  :meth:`tick`; ``clock`` is then the simulation's clock and the watchdog check runs in each tick.

Safety behaviour
----------------
- *Watchdog*: while the robot is driven (running or manual), no new camera frame or no new
  prediction for ``watchdog_s`` (200 ms) stops the robot (``Robot.stop()``) and puts the
  autopilot in ``stopped`` (armed by the first frame after driving begins; no frame at all
  within ``startup_grace_s`` stops it too); it is checked every ``watchdog_poll_s`` on its
  own thread, so a perceiver that hangs cannot hold it up (in a simulated world that waits
  for perception the world and the watchdog's clock wait with it, for at most the driver's
  ``max_wait_s`` of wall time; the robot does not move meanwhile). If a fresh frame and prediction
  come within ``watchdog_recover_s`` (a transient stall) it resumes by itself, recorded;
  after longer, the operator resumes. An emergency stop never resumes by itself. Perception
  that is steadily slower than the watchdog does not stop and resume forever: a stall after
  ``watchdog_max_recoveries`` automatic resumes within ``watchdog_recovery_window_s`` stays
  stopped, with the reason "perception slower than the watchdog: N stalls in T s", until the
  operator resumes or stops.
- *EM tracker*: no valid EM sample for ``em_timeout_s`` while driving (armed by the first valid
  sample after driving began; none at all within ``startup_grace_s`` counts too) stops the robot
  and puts the autopilot in ``stopped`` with the reason (a survey without EM data cannot be
  registered); it never resumes by itself: the operator resumes or stops.
- *Emergency stop*: :meth:`emergency_stop` may be called from any thread; it calls
  ``Robot.stop()`` in the caller's thread before anything else, and no command is sent after it
  until :meth:`resume`.
- *No waiting on devices*: the state lock is never held while a device or the recorder is
  called, so a hung ``Robot.command()`` delays neither the watchdog's stop nor the return of
  :meth:`emergency_stop`. Commands (and resumes) are serialised by a lock of their own that
  stopping never takes; a command that was in flight while the robot was stopped is followed
  by another ``Robot.stop()``, so it cannot restart the motion.
- *Insertion range*: commands never advance beyond ``RobotLimits.insertion_range_mm``'s maximum
  nor retract below its minimum (given the robot's reported insertion, the velocity is limited
  to what reaches the bound within one control period, zero at or past it).
- *Time limit*: past ``time_limit_s`` the survey ends (``aborted``), robot stopped.
- *Wall contact and stuck*: the controller backs off, and aborts after repeated stuck events.
- *Manual takeover*: :meth:`take_over` suspends the controller; :meth:`teleop` sends the
  operator's commands through the same Robot protocol, clipped to the same limits; without a
  new teleop command for ``teleop_timeout_s`` the insertion velocity drops to zero (dead man).
  :meth:`hand_back` returns control to the controller, which re-acquires its airway.
- Every device error stops the robot and ends the survey with the error as its reason.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from app.devices.base import (
    Camera,
    CameraFrame,
    DeviceError,
    Robot,
    RobotCommand,
    RobotState,
    Tracker,
    TrackerSample,
)
from app.pipeline.airway_tree import AirwayTree
from app.pipeline.perception import AirwayPrediction, Perceiver, PredictionSmoother
from app.pipeline.traversal import (
    ControllerConfig,
    ControllerOutput,
    Mode,
    RobotReading,
    Route,
    TraversalController,
)

__all__ = ["Autopilot", "AutopilotConfig", "AutopilotState", "AutopilotStatus"]

logger = logging.getLogger(__name__)


class AutopilotState:
    """The autopilot's states (strings, as recorded and shown)."""

    IDLE = "idle"  # built, not started
    RUNNING = "running"  # the controller drives
    PAUSED = "paused"  # holding still; resume continues
    MANUAL = "manual"  # the operator drives (teleop)
    STOPPED = "stopped"  # emergency stop or watchdog: robot stopped; resume or stop
    DONE = "done"  # the route ended: every landmark reached, or some given up
    ABORTED = "aborted"  # ended early (operator stop, time limit, controller, device error)

    FINISHED = frozenset({DONE, ABORTED})
    DRIVING = frozenset({RUNNING, MANUAL})


@dataclass(frozen=True)
class AutopilotConfig:
    """Run-time limits (seconds, mm/s, radians).

    ``watchdog_max_recoveries`` automatic resumes within ``watchdog_recovery_window_s`` are
    allowed; the next watchdog stop waits for the operator (0: never resume by itself).
    ``em_timeout_s``: the longest time without a valid EM sample while driving.
    """

    time_limit_s: float = 300.0
    watchdog_s: float = 0.2
    startup_grace_s: float = 3.0
    watchdog_recover_s: float = 2.0
    watchdog_max_recoveries: int = 3
    watchdog_recovery_window_s: float = 30.0
    watchdog_poll_s: float = 0.02
    em_timeout_s: float = 1.0
    control_period_s: float = 1.0 / 30.0
    teleop_timeout_s: float = 0.5
    max_velocity_mm_s: float = 10.0
    max_bend_rad: float = math.radians(80.0)
    smoothing_alpha: float = 0.6
    controller: ControllerConfig = ControllerConfig()

    def __post_init__(self) -> None:
        for name in ("time_limit_s", "watchdog_s", "startup_grace_s", "watchdog_recover_s",
                     "watchdog_recovery_window_s", "watchdog_poll_s", "em_timeout_s",
                     "control_period_s",
                     "teleop_timeout_s", "max_velocity_mm_s", "max_bend_rad", "smoothing_alpha"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"AutopilotConfig.{name} must be positive, got {v}")
        n = self.watchdog_max_recoveries
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError("AutopilotConfig.watchdog_max_recoveries must be an integer >= 0, "
                             f"got {n!r}")


@dataclass(frozen=True, eq=False)
class AutopilotStatus:
    """A snapshot for the UI and the recorder (no live references to mutable state)."""

    state: str
    mode: str
    target_id: int
    target_name: str
    landmarks_reached: tuple[str, ...]
    progress: float
    elapsed_s: float
    reason: str | None
    n_em_samples: int
    n_frames: int
    last_frame: CameraFrame | None
    last_prediction: AirwayPrediction | None
    last_command: RobotCommand | None
    robot: RobotState | None
    landmarks_skipped: tuple[str, ...] = ()  # given up (the controller's "skip" events)


class Autopilot:
    """See the module docstring.

    Parameters
    ----------
    camera, tracker, robot
        The devices (started by :meth:`start`/:meth:`begin`, not closed: the caller owns them).
    tree, route
        The plan's airway tree and the route over its ids
        (:func:`~app.pipeline.traversal.plan_route`).
    perceiver
        Turns frames into :class:`~app.pipeline.perception.AirwayPrediction`.
    recorder
        A :class:`~app.sessions.SessionRecorder` (or anything with its ``record_*`` methods),
        or None to record nothing.
    clock
        Monotonic seconds: ``time.monotonic`` with hardware, the simulated world's clock in
        simulation (real-time or stepped).
    """

    def __init__(self, camera: Camera, tracker: Tracker, robot: Robot, tree: AirwayTree,
                 route: Route, perceiver: Perceiver, *, recorder=None,
                 config: AutopilotConfig | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.camera, self.tracker, self.robot = camera, tracker, robot
        self.route = route
        self.perceiver = perceiver
        self.recorder = recorder
        self.config = cfg = config or AutopilotConfig()
        self.controller = TraversalController(tree, route, cfg.controller)
        self._smoother = PredictionSmoother(cfg.smoothing_alpha,
                                            threshold=cfg.controller.visible_threshold)
        self._clock = clock
        # state only, held briefly: never while calling the perceiver, a device or the recorder
        self._lock = threading.RLock()
        self._tick_lock = threading.Lock()  # one tick at a time
        # serialises robot.command() and robot.resume(); stopping never takes it
        self._cmd_lock = threading.Lock()
        # bumped before every robot.stop() this autopilot issues: a command or resume that was in
        # flight meanwhile is followed by another stop (see _send)
        self._gen_lock = threading.Lock()  # held only to bump the counter
        self._stop_gen = 0
        self._begun = False
        self._state = AutopilotState.IDLE
        self._reason: str | None = None
        self._t0: float | None = None
        self._t_end: float | None = None
        self._samples: list[TrackerSample] = []
        self._n_frames = 0
        self._last_frame: CameraFrame | None = None
        self._last_pred: AirwayPrediction | None = None
        self._last_cmd: RobotCommand | None = None
        self._robot_state: RobotState | None = None
        self._last_frame_at = -math.inf
        self._first_frame_at = -math.inf
        self._watchdog_at: float | None = None  # a watchdog stop that may still recover
        self._watchdog_from = AutopilotState.RUNNING
        self._recovered_stalls: deque[float] = deque()  # when each auto-resumed stall began
        self._last_pred_at = -math.inf
        self._last_em_at = -math.inf  # when the last valid EM sample arrived (clock)
        self._last_em_status: str | None = None  # the newest invalid sample's status
        self._teleop: RobotCommand | None = None
        self._teleop_at = -math.inf
        self._driving_since = -math.inf
        self._finished = threading.Event()
        # set by an emergency stop before it stops the robot, cleared by resume: no command is
        # sent meanwhile, and a tick that meets the robot's latch does not end the survey
        self._estop_pending = threading.Event()
        self._estop_reason: str | None = None  # an emergency stop pressed before begin()
        self._quit = threading.Event()
        self._threads: list[threading.Thread] = []
        # why the robot's last stop() failed; the watchdog thread retries it until one succeeds
        self._stop_unacked: str | None = None

    # --- life cycle ----------------------------------------------------------------------------
    def begin(self) -> None:
        """Start the devices and the survey clock without threads (stepped mode).

        The devices start outside the state lock: an emergency stop pressed meanwhile returns at
        once, and the autopilot then starts stopped.
        """
        with self._lock:
            if self._state != AutopilotState.IDLE or self._begun:
                raise RuntimeError(f"the autopilot has already been started ({self._state})")
            self._begun = True
        try:
            for dev in (self.camera, self.tracker, self.robot):
                dev.start()
        except BaseException:
            with self._lock:
                self._begun = False  # still idle: may be started again
            raise
        with self._lock:
            now = self._clock()
            self._t0 = now
            self._driving_since = now
            self._state = AutopilotState.RUNNING
            if self._estop_pending.is_set():  # pressed before the start: start stopped
                self._state, self._reason = AutopilotState.STOPPED, self._estop_reason
        self._event("start", f"route {self.route.describe()}")

    def start(self) -> None:
        """Start in real time: a control thread and a watchdog thread."""
        self.begin()
        for name, target in (("spreg-autopilot", self._control_loop),
                             ("spreg-watchdog", self._watchdog_loop)):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def pause(self) -> None:
        """Hold still (zero insertion velocity, bend held); :meth:`resume` continues."""
        with self._lock:
            if self._state not in (AutopilotState.RUNNING, AutopilotState.MANUAL):
                raise RuntimeError(f"cannot pause while {self._state}")
            self._state = AutopilotState.PAUSED
        self._hold(AutopilotState.PAUSED)
        self._event("pause", "paused by the operator")

    def resume(self) -> None:
        """Continue after a pause, an emergency stop or a watchdog stop.

        A stop that comes while the robot resumes wins: the robot is stopped again and the
        autopilot stays ``stopped``.
        """
        with self._cmd_lock:  # after a command in flight, and before the next one
            with self._lock:
                if self._state not in (AutopilotState.PAUSED, AutopilotState.STOPPED):
                    raise RuntimeError(f"cannot resume while {self._state}")
                stopped, gen = self._state == AutopilotState.STOPPED, self._stop_gen
            if stopped:
                self.robot.resume()
            with self._lock:
                overtaken = self._stop_gen != gen or self._state not in (
                    AutopilotState.PAUSED, AutopilotState.STOPPED)
                if not overtaken:
                    self._estop_pending.clear()
                    self._watchdog_at = None
                    self._recovered_stalls.clear()  # the operator's resume: a fresh count
                    self._state = AutopilotState.RUNNING
                    self._reason = None
                    self._driving_since = self._clock()  # the watchdog grants a fresh window
            if overtaken:
                if stopped:
                    self._stop_robot()  # the robot may have resumed after that stop
                return
        self._event("resume", "resumed by the operator")

    def stop(self, reason: str = "stopped by the operator") -> None:
        """End the survey now (robot stopped); what was recorded stays usable."""
        self._finish(AutopilotState.ABORTED, reason, estop=True)

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Stop the robot at once (safe from any thread); :meth:`resume` or :meth:`stop` next."""
        self._estop_pending.set()  # before the robot: a tick sending now sends nothing
        self._bump_stop_gen()  # a command in flight now is followed by another stop
        try:
            self.robot.stop()
        except Exception as e:
            self._stop_unacked = f"{type(e).__name__}: {e}"  # the watchdog thread retries it
            raise
        finally:
            with self._lock:
                self._watchdog_at = None  # an emergency stop never resumes by itself
                if self._state == AutopilotState.IDLE:
                    self._estop_reason = reason  # begin() starts stopped
                elif self._state not in AutopilotState.FINISHED:
                    self._state = AutopilotState.STOPPED
                    self._reason = reason
        self._event("estop", reason)

    def take_over(self) -> None:
        """Manual control: the controller pauses and :meth:`teleop` commands drive."""
        with self._lock:
            if self._state not in (AutopilotState.RUNNING, AutopilotState.PAUSED):
                raise RuntimeError(f"cannot take over while {self._state}")
            self._state = AutopilotState.MANUAL
            self._teleop, self._teleop_at = None, -math.inf
            self._driving_since = self._clock()
        self._hold(AutopilotState.MANUAL)
        self._event("takeover", "manual control")

    def teleop(self, cmd: RobotCommand) -> None:
        """One manual command (clipped to the limits); only in manual control."""
        with self._lock:
            if self._state != AutopilotState.MANUAL:
                raise RuntimeError(f"teleoperation needs manual control (now {self._state})")
            state = self._robot_state
        if state is None:  # no tick has read it yet: the insertion range needs it
            state = self.robot.state()
        cmd = self._clip(cmd, state)
        with self._lock:
            self._teleop, self._teleop_at = cmd, self._clock()
        self._send(cmd, AutopilotState.MANUAL)

    def hand_back(self) -> None:
        """Return control to the autonomous controller."""
        with self._lock:
            if self._state != AutopilotState.MANUAL:
                raise RuntimeError(f"cannot hand back while {self._state}")
            self._state = AutopilotState.RUNNING
            self._driving_since = self._clock()
        self._hold(AutopilotState.RUNNING)
        self._event("handback", "autonomous control")

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the survey has finished (done or aborted); False on timeout."""
        return self._finished.wait(timeout_s)

    def close(self) -> None:
        """Stop the threads (ending the survey first if it still runs)."""
        if not self.finished:
            self.stop("closed")
        self._quit.set()
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=5.0)
        self._threads.clear()

    # --- queries -------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        return self._state

    @property
    def finished(self) -> bool:
        return self._state in AutopilotState.FINISHED

    def trajectory(self) -> list[TrackerSample]:
        """Every EM sample received so far, oldest first (valid or not)."""
        with self._lock:
            return list(self._samples)

    def status(self) -> AutopilotStatus:
        with self._lock:
            c = self.controller
            now = self._t_end if self._t_end is not None else self._clock()
            return AutopilotStatus(
                state=self._state, mode=c.mode.value, target_id=c.current_id,
                target_name=self.route.names.get(c.current_id, str(c.current_id)),
                landmarks_reached=tuple(c.landmarks_reached), progress=c.progress,
                elapsed_s=0.0 if self._t0 is None else now - self._t0, reason=self._reason,
                n_em_samples=len(self._samples), n_frames=self._n_frames,
                last_frame=self._last_frame, last_prediction=self._last_pred,
                last_command=self._last_cmd, robot=self._robot_state,
                landmarks_skipped=tuple(c.landmarks_skipped))

    # --- the tick ------------------------------------------------------------------------------
    def tick(self) -> None:
        """One control round (see the module docstring); a no-op once finished."""
        with self._tick_lock:
            if self.finished or self._state == AutopilotState.IDLE:
                return
            try:
                self._tick()
            except DeviceError as e:
                if self._estop_pending.is_set():  # the robot latched by an emergency stop:
                    return  # stopped, not failed; the operator resumes or stops
                self._finish(AutopilotState.ABORTED, f"device error: {e}", estop=True)
            except Exception as e:  # a perceiver or controller bug must not leave it driving
                logger.exception("autopilot tick failed")
                self._finish(AutopilotState.ABORTED, f"internal error: {e!r}", estop=True)

    def _tick(self) -> None:
        cfg = self.config
        samples = self.tracker.read()
        if samples:
            self._note_em(samples)
            self._record("record_em_samples", samples)
        frame = self.camera.read(timeout_s=0.0 if self._stepped else cfg.control_period_s)
        now = self._clock()
        pred = raw = None
        if frame is not None:
            with self._lock:
                if self._last_frame_at < self._driving_since:
                    self._first_frame_at = now  # the watchdog arms on this frame
                self._last_frame, self._last_frame_at = frame, now
                self._n_frames += 1
            self._record("record_frame", frame)
            raw = self.perceiver.predict(frame.image, frame.t_s, frame.index)
            pred = self._smoother(raw)
            with self._lock:
                self._last_pred, self._last_pred_at = raw, self._clock()
            self._recover_from_watchdog(now)
        state = self.robot.state()
        with self._lock:
            self._robot_state = state
        if frame is not None:
            self._record("record_robot_state", state)
        if self._t0 is not None and now - self._t0 > cfg.time_limit_s:
            self._finish(AutopilotState.ABORTED, f"time limit of {cfg.time_limit_s:g} s reached",
                         estop=True)
            return
        if self._stepped:
            self.check_watchdog()
        if state.fault:
            self._finish(AutopilotState.ABORTED, f"robot fault: {state.fault}", estop=True)
            return
        with self._lock:
            st = self._state
        if st == AutopilotState.MANUAL:
            self._dead_man(now)
        if st != AutopilotState.RUNNING or pred is None:
            if raw is not None:
                self._record_prediction(raw, None)
            return
        out = self.controller.step(pred, RobotReading(state.t_s, state.insertion_mm,
                                                      state.pitch_rad, state.yaw_rad,
                                                      state.contact, state.stuck,
                                                      state.contact_force_n))
        cmd = self._clip(RobotCommand(out.insertion_velocity_mm_s, 0.0, out.pitch_rad,
                                      out.yaw_rad), state)
        self._send(cmd, AutopilotState.RUNNING)  # not if a stop came meanwhile
        self._record_prediction(raw, out)
        for kind, message in out.events:
            self._event(kind, message)
        if out.mode == Mode.DONE:
            skipped = self.controller.landmarks_skipped
            self._finish(AutopilotState.DONE, "every landmark reached" if not skipped else
                         f"route ended; not reached: {', '.join(skipped)}", estop=False)
        elif out.mode == Mode.ABORTED:
            reason = next((m for k, m in out.events if k == "aborted"), "controller aborted")
            self._finish(AutopilotState.ABORTED, reason, estop=True)

    def _note_em(self, samples: list[TrackerSample]) -> None:
        """Keep a tracker read's samples and note when the newest valid one arrived."""
        with self._lock:
            self._samples.extend(samples)
            if any(s.valid for s in samples):
                self._last_em_at, self._last_em_status = self._clock(), None
            else:
                self._last_em_status = samples[-1].status

    # --- watchdog ------------------------------------------------------------------------------
    def check_watchdog(self) -> bool:
        """Stop the robot if frames, predictions or EM samples are stale while driving; True if
        it fired.

        Armed by the first camera frame after driving began (start, resume, takeover, hand
        back): the robot is not commanded before a prediction exists, so a camera that takes a
        moment to start is not a fault, unless no frame comes within ``startup_grace_s``; the EM
        check likewise arms on the first valid sample. The state lock is held only to decide:
        the robot is stopped outside it, and the stop is marked recoverable (a transient stall)
        only once the robot acknowledged it and no other stop came meanwhile.
        """
        with self._lock:
            if self._state not in AutopilotState.DRIVING:
                return False
            now = self._clock()
            fault = self._stale(now)
            if fault is None:
                return False
            kind, reason, recoverable = fault
            if recoverable:
                reason, recoverable = self._limit_recoveries(now, reason)
                kind = kind if recoverable else "watchdog_gave_up"
            self._watchdog_from, self._watchdog_at = self._state, None
            self._state = AutopilotState.STOPPED
            self._reason = reason
            gen = self._bump_stop_gen()
        acknowledged = self._call_stop()
        if acknowledged and recoverable:
            with self._lock:
                if self._stop_gen == gen and self._state == AutopilotState.STOPPED:
                    self._watchdog_at = now  # no e-stop or other stop since: may recover
        self._event(kind, reason)
        if not acknowledged:  # a robot that may still move: end the survey, keep stopping it
            self._finish(AutopilotState.ABORTED, reason, estop=True)
        return True

    def _stale(self, now: float) -> tuple[str, str, bool] | None:
        """What is stale while driving (the caller holds ``_lock``), or None.

        Returns the event kind, the reason and whether the stop may resume by itself: a camera
        or perception stall may; a silent EM tracker does not (the operator resumes).
        """
        cfg = self.config
        since = self._driving_since
        if self._last_frame_at < since:  # not armed yet
            if now - since > cfg.startup_grace_s:
                return ("watchdog", f"watchdog: no camera frame since driving began for "
                        f"{(now - since) * 1000:.0f} ms", True)
        else:
            frame_age = now - self._last_frame_at
            pred_age = now - max(self._last_pred_at, self._first_frame_at)
            if frame_age > cfg.watchdog_s or pred_age > cfg.watchdog_s:
                what = "camera frame" if frame_age > cfg.watchdog_s else "prediction"
                age = max(frame_age, pred_age)
                return "watchdog", f"watchdog: no {what} for {age * 1000:.0f} ms", True
        em_age = now - max(self._last_em_at, since)
        limit = cfg.em_timeout_s if self._last_em_at >= since else max(cfg.em_timeout_s,
                                                                       cfg.startup_grace_s)
        if em_age > limit:
            last = (f"last status: {self._last_em_status}" if self._last_em_status is not None
                    else "no samples")
            return ("em_lost", f"EM tracker: no valid sample for {em_age:.1f} s ({last}); the "
                    "survey cannot be registered without it", False)
        return None

    def _limit_recoveries(self, now: float, reason: str) -> tuple[str, bool]:
        """``reason`` and whether this stall may resume by itself (the caller holds ``_lock``).

        Not after ``watchdog_max_recoveries`` automatic resumes within
        ``watchdog_recovery_window_s``: perception steadily slower than the watchdog would
        otherwise stop and resume forever, driving each time on a stale prediction.
        """
        cfg = self.config
        recent = self._recovered_stalls
        while recent and now - recent[0] > cfg.watchdog_recovery_window_s:
            recent.popleft()
        if len(recent) < cfg.watchdog_max_recoveries:
            return reason, True
        n = len(recent) + 1
        span = now - recent[0] if recent else 0.0
        return (f"perception slower than the watchdog: {n} stalls in {span:.1f} s ({reason}); "
                "resume or stop", False)

    def _bump_stop_gen(self) -> int:
        """A new stop generation (before each ``robot.stop()``); returns it."""
        with self._gen_lock:
            self._stop_gen += 1
            return self._stop_gen

    def _stop_robot(self) -> bool:
        """``robot.stop()`` (a new stop generation first); False (and the error kept for the
        retries) when it raised. Never called with ``_lock`` held."""
        self._bump_stop_gen()
        return self._call_stop()

    def _call_stop(self) -> bool:
        """``robot.stop()`` itself; False (and the error kept for the retries) when it raised."""
        try:
            self.robot.stop()
        except Exception as e:  # any error: the robot may still be moving
            logger.error("the robot did not acknowledge stop(): %s", e)
            self._stop_unacked = f"{type(e).__name__}: {e}"
            return False
        self._stop_unacked = None
        return True

    def _retry_stop(self) -> None:
        """Retry an unacknowledged stop (watchdog thread); an event says when it took."""
        if self._stop_robot():
            self._event("stop_acknowledged", "the robot acknowledged the stop")

    def _recover_from_watchdog(self, frame_at: float) -> None:
        """Resume by itself after a watchdog stop when a fresh frame and its prediction came
        within ``watchdog_recover_s`` (a transient stall); later, the operator resumes. A stop
        that comes while the robot resumes wins (the robot is stopped again)."""
        if self._watchdog_at is None:  # nothing to recover from (read again under the lock)
            return
        with self._cmd_lock:  # after a command in flight (a teleop), before the next one
            with self._lock:
                at = self._watchdog_at
                if self._state != AutopilotState.STOPPED or at is None or frame_at <= at:
                    return
                if self._estop_pending.is_set() or self._stop_unacked is not None:
                    return  # an emergency stop came meanwhile, or the stop never took
                self._watchdog_at = None
                if self._clock() - at > self.config.watchdog_recover_s:
                    return
                gen = self._stop_gen
            try:
                self.robot.resume()
            except DeviceError:
                return
            with self._lock:
                overtaken = self._stop_gen != gen or self._state != AutopilotState.STOPPED
                if not overtaken:
                    self._state, self._reason = self._watchdog_from, None
                    self._driving_since = self._clock()
                    self._recovered_stalls.append(at)
            if overtaken:
                self._stop_robot()  # that stop may have reached the robot before the resume
                return
        self._event("watchdog_recovered", "frames and predictions fresh again: resumed")

    def _watchdog_loop(self) -> None:
        """Check the watchdog every poll while the survey runs, and retry a stop the robot did
        not acknowledge until it does (also after the end); an error never ends the loop."""
        while not self._quit.is_set():
            try:
                if self._stop_unacked is not None:
                    self._retry_stop()
                elif self._finished.is_set():  # set only after the final stop was tried
                    break
                else:
                    self.check_watchdog()
            except Exception:
                logger.exception("watchdog check failed; checking again")
            self._quit.wait(self.config.watchdog_poll_s)

    def _control_loop(self) -> None:
        period = self.config.control_period_s
        while not self._quit.is_set() and not self.finished:
            t = time.monotonic()
            self.tick()
            rest = period - (time.monotonic() - t)
            if rest > 0 and not self._quit.is_set():
                self._quit.wait(rest)

    @property
    def _stepped(self) -> bool:
        return not self._threads

    # --- helpers -------------------------------------------------------------------------------
    def _clip(self, cmd: RobotCommand, state: RobotState) -> RobotCommand:
        """``cmd`` within the speed, roll, bending and insertion limits.

        Parameters
        ----------
        cmd
            The wanted command.
        state
            The robot's latest state: its ``insertion_mm`` bounds the insertion velocity so that
            one control period at it stays inside ``RobotLimits.insertion_range_mm`` (no advance
            at or beyond the maximum, no retraction at or below the minimum).
        """
        cfg, lim = self.config, self.robot.limits
        v_max = min(cfg.max_velocity_mm_s, lim.max_insertion_velocity_mm_s)
        b_max = min(cfg.max_bend_rad, lim.max_bend_rad)
        lo_mm, hi_mm = lim.insertion_range_mm
        ins, dt = state.insertion_mm, cfg.control_period_s
        v_lo = -min(v_max, max(0.0, (ins - lo_mm) / dt))
        v_hi = min(v_max, max(0.0, (hi_mm - ins) / dt))
        return RobotCommand(float(np.clip(cmd.insertion_velocity_mm_s, v_lo, v_hi)),
                            float(np.clip(cmd.roll_rate_rad_s, -lim.max_roll_rate_rad_s,
                                          lim.max_roll_rate_rad_s)),
                            float(np.clip(cmd.pitch_rad, -b_max, b_max)),
                            float(np.clip(cmd.yaw_rad, -b_max, b_max)))

    def _send(self, cmd: RobotCommand, when: str) -> bool:
        """Send ``cmd`` if the autopilot is ``when`` and no emergency stop is in force; recorded
        with the robot's time. True if the robot took it.

        Called without ``_lock`` (which is held only to check): commands are serialised by
        ``_cmd_lock``, which no stop takes, so a hung ``robot.command()`` holds up neither the
        watchdog nor an emergency stop. A stop that came while the command was in flight may
        have reached the robot first: the robot is stopped again, so that command cannot restart
        the motion; a robot that refused the command because that stop latched it is no error.
        """
        with self._cmd_lock:
            with self._lock:
                if self._estop_pending.is_set() or self._state != when:
                    return False
                gen = self._stop_gen
            try:
                self.robot.command(cmd)
            except DeviceError:
                if self._stop_gen != gen:  # stopped meanwhile: refused by the latched robot
                    return False
                raise
            overtaken = self._stop_gen != gen
            if overtaken:
                self._stop_robot()
            with self._lock:
                self._last_cmd = cmd
                t = self._robot_state.t_s if self._robot_state is not None else self._clock()
        self._record("record_robot_command", t, cmd)
        if overtaken:
            self._event("stop_reissued", "a command was in flight during a stop: stopped again")
        return not overtaken

    def _hold(self, when: str) -> None:
        """Zero velocities, bend kept, if the autopilot is ``when``; ignores a stopped robot."""
        st = self._robot_state
        cmd = RobotCommand(0.0, 0.0, st.pitch_rad if st else 0.0, st.yaw_rad if st else 0.0)
        try:
            self._send(cmd, when)
        except DeviceError:
            pass  # stopped or faulted: already not moving

    def _dead_man(self, now: float) -> None:
        """Zero a manual command's velocities once no teleop came for ``teleop_timeout_s``."""
        with self._lock:
            cmd = self._teleop
            moving = cmd is not None and (cmd.insertion_velocity_mm_s != 0.0
                                          or cmd.roll_rate_rad_s != 0.0)
            if not (moving and now - self._teleop_at > self.config.teleop_timeout_s):
                return
            self._teleop = cmd = replace(cmd, insertion_velocity_mm_s=0.0, roll_rate_rad_s=0.0)
        self._send(cmd, AutopilotState.MANUAL)

    def _finish(self, state: str, reason: str, *, estop: bool) -> None:
        """End the survey (once): the state first, then the robot stopped (or held), outside
        ``_lock``; :meth:`wait` returns after that."""
        with self._lock:
            if self._state in AutopilotState.FINISHED:
                return
            self._state = state
            self._reason = reason
            self._t_end = self._clock()
        if estop:
            if not self._stop_robot():
                reason += (f"; the robot did not acknowledge the stop ({self._stop_unacked}):"
                           " check it")
                with self._lock:
                    self._reason = reason
        else:
            try:
                self._hold(state)
            except Exception as e:  # any error: stop it instead
                logger.warning("could not hold the robot (%s); stopping it", e)
                self._stop_robot()
        self._event("end", reason, {"state": state,
                                    "landmarks_reached": self.controller.landmarks_reached})
        self._finished.set()

    def _record(self, method: str, *args) -> None:
        rec = self.recorder
        if rec is None:
            return
        try:
            getattr(rec, method)(*args)
        except Exception:  # recording must never stop the robot from stopping
            logger.exception("recording %s failed", method)

    def _event(self, kind: str, message: str, data: dict | None = None) -> None:
        logger.info("autopilot %s: %s", kind, message)
        rec = self.recorder
        if rec is not None:
            try:
                rec.record_event(kind, message, data, t_s=self._clock())
            except Exception:
                logger.exception("recording the %s event failed", kind)

    def _record_prediction(self, pred: AirwayPrediction, out: ControllerOutput | None) -> None:
        if self.recorder is None:
            return
        from app.sessions import PredictionRecord

        ids = pred.visible_ids(self.config.controller.visible_threshold)
        steering = {} if out is None else {
            "insertion_velocity_mm_s": out.insertion_velocity_mm_s,
            "pitch_rad": out.pitch_rad, "yaw_rad": out.yaw_rad}
        self._record("record_prediction", PredictionRecord(
            t_s=pred.t_s, frame_index=pred.frame_index,
            visible={i: round(float(pred.p_visible[i]), 4) for i in ids},
            reference_points_cam_mm={i: tuple(round(float(v), 3)
                                              for v in pred.reference_cam_mm[i]) for i in ids},
            target_id=None if out is None else out.target_id, steering=steering,
            extra={} if out is None else {"mode": out.mode.value}))
