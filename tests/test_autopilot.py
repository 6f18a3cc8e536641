"""The autopilot's safety behaviour with fake devices: emergency stop, watchdog, manual
takeover, time limit, device errors, and what it records."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from app.autopilot import Autopilot, AutopilotConfig, AutopilotState
from app.devices.base import (
    CameraFrame,
    DeviceError,
    RobotCommand,
    RobotLimits,
    RobotState,
    TrackerSample,
)
from app.pipeline.traversal import ControllerConfig, plan_route
from app.sessions import SessionRecorder, load_session
from tests.pipeline.test_traversal import prediction, small_tree


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FakeCamera:
    def __init__(self, clock) -> None:
        self.clock, self.live, self.n = clock, True, 0

    def start(self) -> None: ...

    def read(self, timeout_s: float = 1.0) -> CameraFrame | None:
        if not self.live:
            if timeout_s:
                time.sleep(min(timeout_s, 0.01))
            return None
        self.n += 1
        return CameraFrame(self.clock(), np.zeros((8, 8, 3), np.uint8), self.n)

    def stop(self) -> None: ...

    def close(self) -> None: ...


class FakeTracker:
    def __init__(self, clock) -> None:
        self.clock = clock

    def start(self) -> None: ...

    def read(self) -> list[TrackerSample]:
        m = np.eye(4)
        m[2, 3] = -self.clock()
        return [TrackerSample(self.clock(), m, True), TrackerSample(self.clock(), None, False,
                                                                     "missing")]

    def stop(self) -> None: ...

    def close(self) -> None: ...


class FakeRobot:
    limits = RobotLimits(max_insertion_velocity_mm_s=10.0)

    def __init__(self, clock) -> None:
        self.clock = clock
        self.commands: list[RobotCommand] = []
        self.stopped = threading.Event()
        self.stop_threads: list[str] = []
        self.fault: str | None = None
        self.insertion = 10.0

    def start(self) -> None: ...

    def command(self, cmd: RobotCommand) -> None:
        if self.fault:
            raise DeviceError(f"robot fault: {self.fault}")
        if self.stopped.is_set():
            raise DeviceError("robot is stopped")
        self.commands.append(cmd)

    def state(self) -> RobotState:
        return RobotState(self.clock(), self.insertion, 0.0, 0.0, 0.0,
                          stopped=self.stopped.is_set())

    def stop(self) -> None:
        self.stop_threads.append(threading.current_thread().name)
        self.stopped.set()

    def resume(self) -> None:
        self.stopped.clear()

    def close(self) -> None: ...


class StraightAhead:
    """Always sees the trachea straight ahead; ``hang`` makes it block (a stuck network)."""

    def __init__(self) -> None:
        self.hang = threading.Event()
        self.release = threading.Event()

    def predict(self, image, t_s, frame_index):
        if self.hang.is_set():
            self.release.wait(10.0)
        return prediction(t_s, {0: (0.0, 0.0, 40.0)})


def make(clock=None, config=None, recorder=None):
    clock = clock or Clock()
    tree = small_tree()
    cam, trk, rob = FakeCamera(clock), FakeTracker(clock), FakeRobot(clock)
    perc = StraightAhead()
    ap = Autopilot(cam, trk, rob, tree, plan_route(tree), perc, recorder=recorder,
                   config=config or AutopilotConfig(), clock=clock)
    return ap, clock, cam, rob, perc


def run_ticks(ap, clock, n, dt=1 / 15):
    for _ in range(n):
        clock.t += dt
        ap.tick()


def test_stepped_run_drives_and_keeps_every_em_sample():
    ap, clock, _, rob, _ = make()
    ap.begin()
    run_ticks(ap, clock, 10)
    assert ap.state == AutopilotState.RUNNING
    assert rob.commands and all(c.insertion_velocity_mm_s > 0 for c in rob.commands)
    traj = ap.trajectory()
    assert len(traj) == 20 and sum(s.valid for s in traj) == 10  # invalid ones kept too
    st = ap.status()
    assert st.n_frames == 10 and st.target_name == "Trachea" and st.last_command is not None


def test_emergency_stop_from_another_thread_stops_at_once_and_nothing_is_sent_after():
    ap, _, _, rob, _ = make(clock=time.monotonic)
    ap.start()
    try:
        deadline = time.monotonic() + 10
        while not rob.commands and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rob.commands, "the control thread never commanded the robot"
        caller = threading.Thread(target=ap.emergency_stop, args=("test e-stop",),
                                  name="ui-button")
        caller.start()
        caller.join()
        # stopped in the calling thread, before emergency_stop returned
        assert rob.stopped.is_set() and rob.stop_threads[0] == "ui-button"
        assert ap.state == AutopilotState.STOPPED and ap.status().reason == "test e-stop"
        n = len(rob.commands)
        time.sleep(0.3)  # the control loop keeps ticking: it must not command
        assert len(rob.commands) == n
        ap.resume()
        deadline = time.monotonic() + 10
        while len(rob.commands) == n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(rob.commands) > n and ap.state == AutopilotState.RUNNING
    finally:
        ap.close()


def test_an_emergency_stop_racing_a_tick_stops_the_survey_and_does_not_end_it():
    ap, clock, _, rob, _ = make()
    ap.begin()
    run_ticks(ap, clock, 3)
    n = len(rob.commands)
    latch = rob.stop

    def stop_then_a_tick():  # the control thread ticks between the latch and the state change
        latch()
        clock.t += 1 / 15
        ap.tick()

    rob.stop = stop_then_a_tick
    ap.emergency_stop("pressed")
    assert ap.state == AutopilotState.STOPPED and ap.status().reason == "pressed"
    assert len(rob.commands) == n  # nothing sent to the latched robot, nothing failed
    ap.resume()
    run_ticks(ap, clock, 2)
    assert ap.state == AutopilotState.RUNNING and len(rob.commands) > n


def test_an_emergency_stop_before_the_start_starts_it_stopped():
    ap, clock, _, rob, _ = make()
    ap.emergency_stop("pressed while the devices opened")
    assert rob.stopped.is_set()
    ap.begin()
    assert ap.state == AutopilotState.STOPPED
    assert ap.status().reason == "pressed while the devices opened"
    run_ticks(ap, clock, 3)
    assert ap.state == AutopilotState.STOPPED and not rob.commands
    ap.resume()
    run_ticks(ap, clock, 2)
    assert ap.state == AutopilotState.RUNNING and rob.commands


def test_watchdog_stops_the_robot_when_frames_go_stale():
    ap, clock, cam, rob, _ = make(config=AutopilotConfig(watchdog_s=0.2))
    ap.begin()
    run_ticks(ap, clock, 15)  # frames at 15 Hz: no alarm
    assert not rob.stopped.is_set()
    cam.live = False
    run_ticks(ap, clock, 2, dt=0.09)  # 180 ms without a frame: still fine
    assert not rob.stopped.is_set()
    run_ticks(ap, clock, 1, dt=0.05)  # 230 ms
    assert rob.stopped.is_set() and ap.state == AutopilotState.STOPPED
    assert "camera frame" in ap.status().reason


def test_watchdog_thread_stops_the_robot_when_the_perceiver_hangs():
    ap, _, _, rob, perc = make(clock=time.monotonic, config=AutopilotConfig(watchdog_s=0.2))
    ap.start()
    try:
        deadline = time.monotonic() + 10
        while not rob.commands and time.monotonic() < deadline:
            time.sleep(0.01)
        perc.hang.set()
        assert rob.stopped.wait(10.0), "the watchdog did not stop the robot"
        assert rob.stop_threads[0] == "spreg-watchdog"
        assert ap.state == AutopilotState.STOPPED and "prediction" in ap.status().reason
    finally:
        perc.release.set()
        ap.close()


def test_manual_takeover_clips_teleop_and_drops_speed_without_new_commands():
    ap, clock, _, rob, _ = make(config=AutopilotConfig(teleop_timeout_s=0.5,
                                                       max_velocity_mm_s=5.0))
    ap.begin()
    with pytest.raises(RuntimeError, match="manual control"):
        ap.teleop(RobotCommand(1.0))
    run_ticks(ap, clock, 3)
    ap.take_over()
    assert ap.state == AutopilotState.MANUAL
    n = len(rob.commands)
    run_ticks(ap, clock, 3)
    assert all(c.insertion_velocity_mm_s == 0.0 for c in rob.commands[n:])  # controller idle
    ap.teleop(RobotCommand(50.0, 0.0, 3.0, -3.0))
    sent = rob.commands[-1]
    assert sent.insertion_velocity_mm_s == 5.0  # the autopilot's speed limit
    assert abs(sent.pitch_rad) <= rob.limits.max_bend_rad and sent.yaw_rad < 0
    run_ticks(ap, clock, 10)  # 0.67 s without a new teleop command: dead man
    assert rob.commands[-1].insertion_velocity_mm_s == 0.0
    ap.hand_back()
    run_ticks(ap, clock, 2)
    assert ap.state == AutopilotState.RUNNING and rob.commands[-1].insertion_velocity_mm_s > 0


def test_time_limit_and_device_fault_end_the_survey_with_the_robot_stopped():
    ap, clock, _, rob, _ = make(config=AutopilotConfig(time_limit_s=1.0))
    ap.begin()
    run_ticks(ap, clock, 20)
    assert ap.state == AutopilotState.ABORTED and "time limit" in ap.status().reason
    assert rob.stopped.is_set() and ap.wait(0)
    ap, clock, _, rob, _ = make()
    ap.begin()
    run_ticks(ap, clock, 2)
    rob.fault = "motor overcurrent"
    run_ticks(ap, clock, 1)
    assert ap.state == AutopilotState.ABORTED and "motor overcurrent" in ap.status().reason
    assert rob.stopped.is_set()


def test_pause_holds_and_the_recording_has_the_events(tmp_path):
    clock = Clock()
    rec = SessionRecorder(tmp_path / "s", {"case_id": "fake"}, clock=clock)
    ap, clock, _, rob, _ = make(clock=clock, recorder=rec)
    ap.begin()
    run_ticks(ap, clock, 5)
    ap.pause()
    assert rob.commands[-1].insertion_velocity_mm_s == 0.0
    n = len(rob.commands)
    run_ticks(ap, clock, 3)
    assert len(rob.commands) == n
    ap.resume()
    run_ticks(ap, clock, 2)
    ap.emergency_stop("operator")
    ap.stop("ended by the test")
    rec.close()
    s = load_session(tmp_path / "s")
    kinds = [e.kind for e in s.events]
    assert kinds[:3] == ["start", "pause", "resume"] and "estop" in kinds and kinds[-1] == "end"
    assert len(s.em) == 2 * 10 and len(s.frames) == 10 and len(s.predictions) == 10
    assert any(p.target_id == 0 for p in s.predictions)


def test_watchdog_waits_for_the_first_frame_but_not_forever():
    ap, clock, cam, rob, _ = make(config=AutopilotConfig(watchdog_s=0.2, startup_grace_s=1.0))
    cam.live = False
    ap.begin()
    run_ticks(ap, clock, 6, dt=0.1)  # a camera that takes 0.6 s to start: not a fault
    assert not rob.stopped.is_set() and not rob.commands  # and nothing moved meanwhile
    cam.live = True
    run_ticks(ap, clock, 5)
    assert not rob.stopped.is_set() and rob.commands
    ap2, clock2, cam2, rob2, _ = make(config=AutopilotConfig(startup_grace_s=1.0))
    cam2.live = False
    ap2.begin()
    run_ticks(ap2, clock2, 11, dt=0.1)  # no frame at all for 1.1 s
    assert rob2.stopped.is_set() and "since driving began" in ap2.status().reason


def test_watchdog_recovers_a_short_stall_but_never_an_emergency_stop():
    ap, clock, cam, rob, _ = make(config=AutopilotConfig(watchdog_s=0.2, watchdog_recover_s=2.0))
    ap.begin()
    run_ticks(ap, clock, 5)
    cam.live = False
    run_ticks(ap, clock, 4, dt=0.1)  # 400 ms stall
    assert ap.state == AutopilotState.STOPPED and rob.stopped.is_set()
    n = len(rob.commands)
    cam.live = True
    run_ticks(ap, clock, 3)  # fresh frames 0.5 s after the stop: resumes by itself
    assert ap.state == AutopilotState.RUNNING and not rob.stopped.is_set()
    assert len(rob.commands) > n
    cam.live = False
    run_ticks(ap, clock, 4, dt=0.1)
    assert ap.state == AutopilotState.STOPPED
    cam.live = True
    run_ticks(ap, clock, 1, dt=2.5)  # too late: the operator must resume
    assert ap.state == AutopilotState.STOPPED and rob.stopped.is_set()
    ap.resume()
    run_ticks(ap, clock, 2)
    ap.emergency_stop("operator")
    run_ticks(ap, clock, 5)
    assert ap.state == AutopilotState.STOPPED and rob.stopped.is_set()


class IntoRmbOnly:
    """Sees the carina with the RMB beyond it, and never the RMB's own far end."""

    def predict(self, image, t_s, frame_index):
        return prediction(t_s, {0: (0.0, 0.0, 30.0), 1: (-5.0, 0.0, 40.0)}, {0})


def test_an_airway_given_up_ends_the_route_as_done_with_what_was_not_reached():
    clock = Clock()
    tree = small_tree()
    cfg = AutopilotConfig(controller=ControllerConfig(max_airway_s=2.0))
    ap = Autopilot(FakeCamera(clock), FakeTracker(clock), FakeRobot(clock), tree,
                   plan_route(tree, ("RUL",)), IntoRmbOnly(), config=cfg, clock=clock)
    ap.begin()
    run_ticks(ap, clock, 60)  # 4 s: into the RMB at once, then 2 s there without its end
    st = ap.status()
    assert ap.state == AutopilotState.DONE and st.landmarks_skipped == ("RUL",)
    assert st.reason == "route ended; not reached: RUL" and st.target_name == "RMB"


class StopFailsRobot(FakeRobot):
    """A robot whose first ``failures`` stop() calls raise (a lost link, a driver bug)."""

    def __init__(self, clock, failures: int) -> None:
        super().__init__(clock)
        self.failures = failures

    def stop(self) -> None:
        if self.failures > 0:
            self.failures -= 1
            raise OSError("link to the robot lost")
        super().stop()


def test_a_stop_the_robot_refuses_ends_the_survey_and_is_retried_until_it_takes():
    clock = time.monotonic
    tree = small_tree()
    rob = StopFailsRobot(clock, failures=3)
    perc = StraightAhead()
    ap = Autopilot(FakeCamera(clock), FakeTracker(clock), rob, tree, plan_route(tree), perc,
                   config=AutopilotConfig(watchdog_s=0.2, watchdog_poll_s=0.02), clock=clock)
    ap.start()
    try:
        deadline = time.monotonic() + 10
        while not rob.commands and time.monotonic() < deadline:
            time.sleep(0.01)
        perc.hang.set()  # the watchdog fires; its stop() raises
        assert rob.stopped.wait(10.0), "the failed stop was never retried"
        assert ap.wait(5.0) and ap.state == AutopilotState.ABORTED
        reason = ap.status().reason
        assert "watchdog" in reason and "did not acknowledge the stop" in reason
        assert "link to the robot lost" in reason
    finally:
        perc.release.set()
        ap.close()


def test_dead_man_also_stops_a_roll_only_teleop_command():
    ap, clock, _, rob, _ = make(config=AutopilotConfig(teleop_timeout_s=0.5))
    ap.begin()
    run_ticks(ap, clock, 2)
    ap.take_over()
    ap.teleop(RobotCommand(0.0, 0.8, 0.0, 0.0))
    assert rob.commands[-1].roll_rate_rad_s == pytest.approx(0.8)
    run_ticks(ap, clock, 10)  # 0.67 s without a new command
    assert rob.commands[-1].roll_rate_rad_s == 0.0


def test_watchdog_recovery_never_releases_an_emergency_stop_pressed_meanwhile():
    ap, clock, cam, rob, _ = make(config=AutopilotConfig(watchdog_s=0.2, watchdog_recover_s=2.0))
    ap.begin()
    run_ticks(ap, clock, 5)
    cam.live = False
    run_ticks(ap, clock, 4, dt=0.1)  # a watchdog stop, which would recover by itself...
    assert ap.state == AutopilotState.STOPPED
    ap._estop_pending.set()  # ...but an emergency stop has begun (its robot.stop() next)
    cam.live = True
    run_ticks(ap, clock, 3)
    assert ap.state == AutopilotState.STOPPED and rob.stopped.is_set()  # still latched
