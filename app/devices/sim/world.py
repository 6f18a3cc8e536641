"""The simulated world: one fixed-step clock driving the patient, robot, tracker and camera.

``SimWorld.step()`` advances by ``dt_s`` (default 10 ms); the tracker samples at its rate and the
camera renders at its rate on that clock, so the same code runs as fast as possible (benchmarks,
``spreg traverse``) or paced in real time by :class:`RealTimeDriver` (the UI). A real-time
driver with ``pace_hz`` also waits for the traversal: the world runs at most ``1 / pace_hz``
past the moment the traversal last took a camera frame, so a perceiver slower than that rate
(a busy or small machine) slows the simulated world instead of driving the robot blind, and a
drive on the page perceives at least as often per simulated second as the benchmarks'
stepped surveys. Two doors lead out:

- :meth:`SimWorld.devices` gives what the traversal may use: a camera, a tracker and a robot,
  behind the protocols of :mod:`app.devices.base`, which expose no hidden truth;
- :meth:`SimWorld.ground_truth` gives metrics the truth (``em_T_ct``, the true tip path).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from app.devices.base import (
    CameraFrame,
    DeviceError,
    RobotCommand,
    RobotLimits,
    RobotState,
    TrackerSample,
)
from app.devices.sim.anatomy import Anatomy
from app.devices.sim.camera import CameraAppearance, SimCameraCore
from app.devices.sim.patient import BreathingConfig, SimPatient
from app.devices.sim.robot import RobotModel, SimRobotCore
from app.devices.sim.tracker import EmNoiseConfig, SimEmTrackerCore
from app.pipeline.phantom import PhantomTruth
from app.pipeline.plan import Plan
from app.pipeline.render import CameraModel

logger = logging.getLogger(__name__)

__all__ = [
    "GroundTruth",
    "SimConfig",
    "SimDevices",
    "SimWorld",
    "anatomy_from_phantom",
    "anatomy_from_plan",
    "RealTimeDriver",
]


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    dt_s: float = 0.01
    max_translation_mm: float = 100.0
    divergence_mm: float = 0.0
    em: EmNoiseConfig = field(default_factory=EmNoiseConfig)
    breathing: BreathingConfig = field(default_factory=BreathingConfig)
    # 224 x 224: the size the perception network takes; rendering more pixels buys nothing
    camera: CameraModel = field(default_factory=lambda: CameraModel(224, 224))
    camera_rate_hz: float = 30.0
    appearance: CameraAppearance = field(default_factory=CameraAppearance)
    with_camera: bool = True
    limits: RobotLimits = field(default_factory=RobotLimits)
    robot: RobotModel = field(default_factory=RobotModel)
    scope_roll_rad: float | None = None  # the scope's roll at insertion; None: drawn per seed


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """The simulator's hidden truth, for metrics only."""

    em_T_ct: NDArray[np.float64]
    tip_T_cam: NDArray[np.float64]
    tip_times_s: NDArray[np.float64]
    tip_path_ct: NDArray[np.float64]  # (N, 3) true tip positions in the anatomy's frame


def anatomy_from_phantom(truth: PhantomTruth, mesh_step_mm: float = 0.6) -> Anatomy:
    """The exact anatomy of a phantom: its round cones and a fine lumen mesh."""
    return Anatomy(truth.lumen_mesh(step_mm=mesh_step_mm), truth.tree, truth.lumen)


def anatomy_from_plan(plan: Plan) -> Anatomy:
    """The anatomy of a real CT: its planned lumen surface and tree (distance from the mesh)."""
    if not plan.lumen_mesh.is_watertight:
        raise ValueError("the plan's lumen mesh is not closed: it cannot bound a simulated lumen")
    return Anatomy(plan.lumen_mesh, plan.tree)


class SimWorld:
    """See the module docstring."""

    def __init__(self, anatomy: Anatomy, config: SimConfig | None = None) -> None:
        self.config = cfg = config or SimConfig()
        self._anatomy = anatomy
        # One random stream per device, so the noise one device sees does not depend on how
        # often another was sampled (e.g. which camera frames a caller's batches render).
        self._patient = SimPatient(anatomy, np.random.default_rng(cfg.seed),
                                   max_translation_mm=cfg.max_translation_mm,
                                   breathing=cfg.breathing, divergence_mm=cfg.divergence_mm)
        roll0 = (float(np.random.default_rng([cfg.seed, 7]).uniform(-np.pi, np.pi))
                 if cfg.scope_roll_rad is None else cfg.scope_roll_rad)
        self._robot = SimRobotCore(anatomy, limits=cfg.limits, model=cfg.robot,
                                   initial_roll_rad=roll0)
        self._tracker = SimEmTrackerCore(np.random.default_rng([cfg.seed, 1]), cfg.em)
        self._camera = (SimCameraCore(anatomy.mesh.vertices, anatomy.mesh.faces,
                                      np.random.default_rng([cfg.seed, 2]),
                                      camera=cfg.camera, appearance=cfg.appearance)
                        if cfg.with_camera else None)
        self._tip_T_cam = np.eye(4)
        self._lock = threading.Lock()
        self._t = 0.0
        self._step_count = 0
        self._next_em = 0.0
        self._next_cam = 0.0
        self._em_buffer: deque[TrackerSample] = deque(maxlen=100_000)
        self._frames: deque[CameraFrame] = deque(maxlen=4)
        self._frame_index = 0
        self._read_t = 0.0  # the world's time when the traversal last took a frame
        self._times = [0.0]
        self._path = [self._robot.tip_position_ct]
        self._last_tip = self._robot.tip_position_ct
        self._last_tip_t = 0.0
        self.failure: str | None = None  # why the world stopped stepping (a driver error)

    def fail(self, reason: str) -> None:
        """Mark the world dead: its devices' reads raise :class:`DeviceError` from now on, so
        a traversal on it stops instead of waiting for time that never comes."""
        self.failure = reason

    def _check_alive(self) -> None:
        if self.failure is not None:
            raise DeviceError(f"the simulator stopped: {self.failure}")

    @property
    def t_s(self) -> float:
        return self._t

    @property
    def frame_read_t_s(self) -> float:
        """The world's time when the traversal last took a camera frame (0 before the first):
        what a paced :class:`RealTimeDriver` waits on."""
        return self._read_t

    def step(self, n: int = 1) -> None:
        """Advance ``n`` fixed steps.

        A camera frame due within the batch is rendered only if no later frame falls due in
        the same batch: a caller catching up (the real-time driver behind the wall clock) gets
        the newest frame at once instead of paying for frames nobody will read (they are
        dropped, as a frame grabber drops them; their indices are skipped).
        """
        cfg = self.config
        period = 1.0 / cfg.camera_rate_hz
        t_end = (self._step_count + n) * cfg.dt_s
        for _ in range(n):
            with self._lock:
                self._robot.step(cfg.dt_s)
                self._step_count += 1
                self._t = self._step_count * cfg.dt_s
                tip = self._robot.tip_position_ct
                self._times.append(self._t)
                self._path.append(tip)
                if self._t + 1e-9 >= self._next_em:
                    self._em_buffer.append(self._tracker.sample(self._t, self._em_T_tip_true()))
                    self._next_em += 1.0 / cfg.em.rate_hz
                if self._camera is not None and self._t + 1e-9 >= self._next_cam:
                    self._next_cam += period
                    if self._next_cam > t_end + 1e-9:  # the last frame due in this batch
                        gap = max(self._t - self._last_tip_t, period)
                        speed = float(np.linalg.norm(tip - self._last_tip)) / gap
                        self._last_tip, self._last_tip_t = tip, self._t
                        ct_T_cam = self._robot.tip_pose_ct() @ self._tip_T_cam
                        img = self._camera.render(ct_T_cam, self._t, speed)
                        self._frames.append(CameraFrame(self._t, img, self._frame_index))
                    self._frame_index += 1

    def run_for(self, seconds: float) -> None:
        """Advance ``seconds`` in one batch (see :meth:`step`: one camera frame rendered)."""
        self.step(int(round(seconds / self.config.dt_s)))

    def _em_T_tip_true(self) -> NDArray[np.float64]:
        ct_T_tip = self._robot.tip_pose_ct()
        ct_T_tip[:3, 3] += self._patient.displacement_ct(ct_T_tip[:3, 3][None], self._t)[0]
        return self._patient._em_T_ct @ ct_T_tip

    # --- the two doors ---------------------------------------------------------------------------
    def devices(self) -> SimDevices:
        return SimDevices(_SimCamera(self), _SimTracker(self), _SimRobot(self))

    def true_ct_T_cam(self) -> NDArray[np.float64]:
        """The camera's true pose in the anatomy's frame now (truth door: the oracle and metrics
        only)."""
        with self._lock:
            return self._robot.tip_pose_ct() @ self._tip_T_cam

    def ground_truth(self) -> GroundTruth:
        with self._lock:
            return GroundTruth(self._patient._em_T_ct.copy(), self._tip_T_cam.copy(),
                               np.array(self._times), np.array(self._path))


@dataclass(frozen=True)
class SimDevices:
    camera: _SimCamera
    tracker: _SimTracker
    robot: _SimRobot


class _SimCamera:
    """The simulated camera as the traversal sees it: frames only."""

    def __init__(self, world: SimWorld) -> None:
        self.__world = world
        self.__last = -1

    def start(self) -> None:
        if self.__world._camera is None:
            raise DeviceError("this simulation runs without a camera")

    def read(self, timeout_s: float = 1.0) -> CameraFrame | None:
        """The newest frame not read yet (older unread ones are dropped, as a grabber does)."""
        world = self.__world
        world._check_alive()
        with world._lock:  # the frame and the moment it was taken, with no step between
            frames = world._frames
            if not frames or frames[-1].index == self.__last:
                return None
            frame = frames[-1]
            self.__last = frame.index
            world._read_t = world._t
        return frame

    def stop(self) -> None: ...

    def close(self) -> None: ...


class _SimTracker:
    """The simulated EM tracker as the traversal sees it: samples in ``em`` only."""

    def __init__(self, world: SimWorld) -> None:
        self.__world = world

    def start(self) -> None: ...

    def read(self) -> list[TrackerSample]:
        self.__world._check_alive()
        buf = self.__world._em_buffer
        with self.__world._lock:
            out = list(buf)
            buf.clear()
        return out

    def stop(self) -> None: ...

    def close(self) -> None: ...


class _SimRobot:
    """The simulated robot as the traversal sees it: commands and its own state."""

    def __init__(self, world: SimWorld) -> None:
        self.__world = world
        self.limits = world._robot.limits

    def start(self) -> None: ...

    def command(self, cmd: RobotCommand) -> None:
        self.__world._robot.set_command(cmd)

    def state(self) -> RobotState:
        self.__world._check_alive()
        return self.__world._robot.state(self.__world.t_s)

    def stop(self) -> None:
        self.__world._robot.emergency_stop()

    def resume(self) -> None:
        self.__world._robot.resume()

    def close(self) -> None:
        self.__world._robot.emergency_stop()


class RealTimeDriver:
    """Steps a :class:`SimWorld` on a background thread so that its clock follows wall time.

    ``speed`` 1 is real time (the UI); a driver that falls behind catches up by at most
    ``max_catch_up_s`` at once and counts the time it dropped in :attr:`dropped_s`. With
    ``pace_hz`` it also never runs the world more than ``1 / pace_hz`` past the moment the
    traversal last took a camera frame (:attr:`SimWorld.frame_read_t_s`; the camera must render
    at least that often), so the traversal perceives at least ``pace_hz`` times per simulated
    second; the simulated time it held back for that is :attr:`waited_s`. A traversal that has
    taken no frame for ``max_wait_s`` of wall time is stalled, not slow: the world then runs
    on (and the autopilot's watchdog stops the robot) until it takes one again.
    :attr:`real_time_factor` is the share of wall time x ``speed`` the world kept since the
    first frame was taken. ``clock`` and ``sleep`` are injectable (tests).
    """

    def __init__(self, world: SimWorld, *, speed: float = 1.0, max_catch_up_s: float = 0.25,
                 pace_hz: float | None = None, max_wait_s: float = 5.0, clock=None,
                 sleep=None) -> None:
        import time

        if speed <= 0:
            raise ValueError(f"speed must be positive, got {speed}")
        if pace_hz is not None:
            if not pace_hz > 0:
                raise ValueError(f"pace_hz must be positive, got {pace_hz}")
            cfg = world.config
            frame_every = math.ceil(1.0 / (cfg.camera_rate_hz * cfg.dt_s) - 1e-9) * cfg.dt_s
            if world._camera is None or frame_every > 1.0 / pace_hz + 1e-9:
                raise ValueError(f"pace_hz {pace_hz:g} needs a camera rendering at least that "
                                 f"often (this world: "
                                 f"{'none' if world._camera is None else cfg.camera_rate_hz})")
        self.world = world
        self.speed = speed
        self.max_catch_up_s = max_catch_up_s
        self.pace_hz = pace_hz
        self.max_wait_s = float(max_wait_s)
        self.dropped_s = 0.0
        self.waited_s = 0.0
        self._run_from: tuple[float, float] | None = None  # (wall, sim) at the first frame taken
        self._read_seen: tuple[float, float] | None = None  # (frame_read_t_s, wall) last seen
        self._clock = clock or time.monotonic
        self._sleep = sleep or time.sleep
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def tick(self, wall_start: float, sim_start: float) -> None:
        """Step the world up to where the wall clock says it should be (one pacing round)."""
        dt = self.world.config.dt_s
        target = sim_start + (self._clock() - wall_start) * self.speed
        behind = target - self.world.t_s
        if behind > self.max_catch_up_s:
            self.dropped_s += behind - self.max_catch_up_s
            behind = self.max_catch_up_s
        if self.pace_hz is not None and not self._stalled():  # not past what it has seen
            room = max(0.0, self.world.frame_read_t_s + 1.0 / self.pace_hz - self.world.t_s)
            if behind > room:
                self.waited_s += behind - room
                behind = room
        n = int(behind / dt + 1e-9)
        if n > 0:
            self.world.step(n)
        else:
            self._sleep(dt / self.speed / 2)

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("the driver is already running")
        self._stop.clear()
        wall0, sim0 = self._clock(), self.world.t_s
        held0 = self.dropped_s + self.waited_s  # a restart does not hold the world for these

        def run() -> None:
            try:
                while not self._stop.is_set():
                    self.tick(wall0 + (self.dropped_s + self.waited_s - held0) / self.speed,
                              sim0)
            except Exception as e:  # the world is frozen: its devices say so from now on
                logger.exception("the simulator's real-time driver failed")
                self.world.fail(f"{type(e).__name__}: {e}")

        self._thread = threading.Thread(target=run, name="spreg-sim", daemon=True)
        self._thread.start()

    def _stalled(self) -> bool:
        """Note when the traversal takes a frame; True once it has taken none for
        ``max_wait_s`` of wall time."""
        read, now = self.world.frame_read_t_s, self._clock()
        if self._read_seen is None or read != self._read_seen[0]:
            if self._run_from is None and self._read_seen is not None:
                self._run_from = (now, self.world.t_s)  # the traversal took its first frame
            self._read_seen = (read, now)
            return False
        return now - self._read_seen[1] > self.max_wait_s

    @property
    def real_time_factor(self) -> float | None:
        """Simulated seconds per wall second x ``speed`` since the traversal took its first
        frame (1: the world kept up; less: it dropped time or waited for the traversal); None
        before that, or without ``pace_hz``."""
        if self._run_from is None:
            return None
        wall = (self._clock() - self._run_from[0]) * self.speed
        return None if wall <= 0 else (self.world.t_s - self._run_from[1]) / wall

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
