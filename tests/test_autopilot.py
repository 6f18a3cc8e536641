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
        self.clock, self.live = clock, True

    def start(self) -> None: ...

    def read(self) -> list[TrackerSample]:
        if not self.live:  # a sensor out of the field: only invalid samples
            return [TrackerSample(self.clock(), None, False, "missing")]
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


def make(clock=None, config=None, recorder=None, robot_cls=None, perceiver=None):
    clock = clock or Clock()
    tree = small_tree()
    cam, trk, rob = FakeCamera(clock), FakeTracker(clock), (robot_cls or FakeRobot)(clock)
    perc = perceiver or StraightAhead()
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


class HangingRobot(FakeRobot):
    """A robot whose command() blocks while ``hang`` is set (a hung link) and whose stop() does
    not latch (the worst case: a command arriving after a stop would drive again)."""

    def __init__(self, clock) -> None:
        super().__init__(clock)
        self.hang, self.release, self.entered = (threading.Event(), threading.Event(),
                                                 threading.Event())
        self.ops: list[str] = []

    def command(self, cmd: RobotCommand) -> None:
        if self.hang.is_set():
            self.entered.set()
            self.release.wait(10.0)
        self.ops.append("command")
        self.commands.append(cmd)

    def stop(self) -> None:
        self.ops.append("stop")
        super().stop()


def hang_a_tick(ap, clock, rob) -> threading.Thread:
    """Drive a little, then run one tick on a 'control' thread that hangs in command()."""
    ap.begin()
    run_ticks(ap, clock, 3)
    rob.hang.set()
    ticker = threading.Thread(target=run_ticks, args=(ap, clock, 1), name="control")
    ticker.start()
    assert rob.entered.wait(10.0), "the tick never commanded the robot"
    return ticker


def in_thread(fn, *args) -> list:
    """Run ``fn`` on another thread; its result in a list, empty if it is still blocked after a
    bound (5 s) far above the microseconds it needs."""
    result: list = []
    th = threading.Thread(target=lambda: result.append(fn(*args)))
    th.start()
    th.join(5.0)
    return result


def test_a_hung_robot_command_does_not_hold_up_the_watchdog():
    ap, clock, _, rob, _ = make(config=AutopilotConfig(watchdog_s=0.2), robot_cls=HangingRobot)
    ticker = hang_a_tick(ap, clock, rob)
    try:
        clock.t += 0.3  # the control thread is stuck in command(): no frame for 300 ms
        assert in_thread(ap.check_watchdog) == [True], "the watchdog waited for command()"
        assert ticker.is_alive() and rob.ops[-1] == "stop"  # stopped while still hung
        assert ap.state == AutopilotState.STOPPED and "camera frame" in ap.status().reason
    finally:
        rob.release.set()
        ticker.join(10.0)
    # the hung command reached the (non-latching) robot after the stop: it is stopped again
    assert rob.ops[-2:] == ["command", "stop"] and ap.state == AutopilotState.STOPPED


def test_a_hung_robot_command_does_not_hold_up_an_emergency_stop_nor_restart_motion():
    rec = EventKinds()
    ap, clock, _, rob, _ = make(robot_cls=HangingRobot, recorder=rec)
    ticker = hang_a_tick(ap, clock, rob)
    try:
        assert in_thread(ap.emergency_stop, "pressed") == [None], "the e-stop waited"
        assert ticker.is_alive() and rob.ops[-1] == "stop"
        assert ap.state == AutopilotState.STOPPED and ap.status().reason == "pressed"
    finally:
        rob.release.set()
        ticker.join(10.0)
    assert rob.ops[-2:] == ["command", "stop"] and "stop_reissued" in rec.kinds
    assert ap.state == AutopilotState.STOPPED  # stopped, not failed
    n = len(rob.ops)
    run_ticks(ap, clock, 3)
    assert len(rob.ops) == n  # nothing sent until the operator resumes
    ap.resume()
    run_ticks(ap, clock, 2)
    assert ap.state == AutopilotState.RUNNING and rob.ops[-1] == "command"


class EventKinds:
    """A recorder that keeps the kinds of the events and ignores everything else."""

    def __init__(self) -> None:
        self.kinds: list[str] = []

    def record_event(self, kind, message="", data=None, *, t_s=None) -> None:
        self.kinds.append(kind)

    def __getattr__(self, name):
        return lambda *args, **kwargs: None


class SlowPerceiver(StraightAhead):
    """Takes ``delay_s`` of the fake clock per frame (perception slower than the watchdog)."""

    def __init__(self, clock, delay_s: float) -> None:
        super().__init__()
        self.clock, self.delay_s = clock, delay_s

    def predict(self, image, t_s, frame_index):
        self.clock.t += self.delay_s
        return super().predict(image, t_s, frame_index)


def test_perception_slower_than_the_watchdog_stops_for_good_after_a_few_recoveries():
    clock, rec = Clock(), EventKinds()
    perc = SlowPerceiver(clock, 0.3)
    ap, clock, _, rob, _ = make(clock=clock, recorder=rec, perceiver=perc,
                                config=AutopilotConfig(watchdog_s=0.2, watchdog_max_recoveries=3))
    ap.begin()
    run_ticks(ap, clock, 8)  # every frame 300 ms late: stall, resume, stall, ...
    assert rec.kinds.count("watchdog_recovered") == 3 and "watchdog_gave_up" in rec.kinds
    reason = ap.status().reason
    assert reason.startswith("perception slower than the watchdog: 4 stalls in ")
    assert ap.state == AutopilotState.STOPPED and rob.stopped.is_set()
    perc.delay_s = 0.0
    run_ticks(ap, clock, 5)  # fresh frames again: still the operator's decision
    assert ap.state == AutopilotState.STOPPED and rob.stopped.is_set()
    assert rec.kinds.count("watchdog_recovered") == 3
    ap.resume()
    run_ticks(ap, clock, 3)
    assert ap.state == AutopilotState.RUNNING and rob.commands


def test_commands_never_drive_beyond_the_insertion_range():
    ap, clock, _, rob, _ = make()
    lo, hi = rob.limits.insertion_range_mm
    rob.insertion = hi
    ap.begin()
    run_ticks(ap, clock, 3)  # the controller wants to advance: fully inserted already
    assert len(rob.commands) == 3 and all(c.insertion_velocity_mm_s == 0.0 for c in rob.commands)
    rob.insertion = hi - 0.1  # 0.1 mm left: no more than that within one control period
    run_ticks(ap, clock, 1)
    v = rob.commands[-1].insertion_velocity_mm_s
    assert 0.0 < v <= 0.1 / ap.config.control_period_s + 1e-9
    ap.take_over()
    rob.insertion = lo
    run_ticks(ap, clock, 1)
    ap.teleop(RobotCommand(-5.0))  # retracting below the minimum: refused
    assert rob.commands[-1].insertion_velocity_mm_s == 0.0
    ap.teleop(RobotCommand(5.0))  # advancing from it: allowed
    assert rob.commands[-1].insertion_velocity_mm_s == 5.0


def test_a_silent_em_tracker_stops_the_drive_and_says_why():
    rec = EventKinds()
    ap, clock, _, rob, _ = make(config=AutopilotConfig(em_timeout_s=1.0), recorder=rec)
    ap.begin()
    run_ticks(ap, clock, 5)
    ap.tracker.live = False  # invalid samples only from now on
    run_ticks(ap, clock, 14)  # 0.93 s without a valid sample: still driving
    assert ap.state == AutopilotState.RUNNING and not rob.stopped.is_set()
    run_ticks(ap, clock, 2)  # 1.07 s
    assert ap.state == AutopilotState.STOPPED and rob.stopped.is_set() and "em_lost" in rec.kinds
    reason = ap.status().reason
    assert reason.startswith("EM tracker: no valid sample for 1.") and "missing" in reason
    ap.tracker.live = True
    run_ticks(ap, clock, 5)  # samples again: it does not resume by itself
    assert ap.state == AutopilotState.STOPPED
    ap.resume()
    run_ticks(ap, clock, 3)
    assert ap.state == AutopilotState.RUNNING and not rob.stopped.is_set()


def test_the_em_check_waits_for_the_first_valid_sample_but_not_forever():
    ap, clock, _, rob, _ = make(config=AutopilotConfig(em_timeout_s=1.0, startup_grace_s=3.0))
    ap.tracker.live = False
    ap.begin()
    run_ticks(ap, clock, 29, dt=0.1)  # a tracker that takes 2.9 s to deliver: not a fault
    assert ap.state == AutopilotState.RUNNING
    run_ticks(ap, clock, 2, dt=0.1)
    assert ap.state == AutopilotState.STOPPED and "EM tracker" in ap.status().reason
