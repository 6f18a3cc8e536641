"""What the workflow drives: devices, perception, the autopilot and the registration.

:class:`app.workflow.Workflow` talks only to a :class:`Backend`. :class:`SimBackend` is the
embedded default: the simulated patient of :mod:`app.survey` (camera, EM tracker, robot,
paced in real time), the AMAPT network from the shipped weights or the simulator's oracle,
and :class:`app.autopilot.Autopilot`. Another backend (real devices) implements the same
protocol.
"""

from __future__ import annotations

import functools
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from app.devices.base import TrackerSample
from app.pipeline.amapt.patient import PatientTrainingConfig
from app.pipeline.perception import Perceiver
from app.pipeline.phantom import cache_root
from app.pipeline.plan import Plan
from app.pipeline.registration import RegistrationResult

if TYPE_CHECKING:
    from app.pipeline.traversal import Route

__all__ = [
    "DEFAULT_WEIGHTS",
    "AutopilotLike",
    "Backend",
    "DeviceSet",
    "PACE_HZ",
    "TRAIN_KIND",
    "SimBackend",
]

#: The shipped AMAPT weights (trained on the default phantom; see the README).
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "data" / "amapt_default.pt"

Progress = Callable[[float, str], None]

#: The model choice that trains AMAPT for the loaded patient in the background.
TRAIN_KIND = "amapt-train-for-patient"


class AutopilotLike(Protocol):
    """The part of :class:`app.autopilot.Autopilot` the workflow uses."""

    def start(self) -> None: ...
    def pause(self) -> None: ...
    def resume(self) -> None: ...
    def stop(self, reason: str) -> None: ...
    def emergency_stop(self, reason: str) -> None: ...
    def take_over(self) -> None: ...
    def teleop(self, cmd: Any) -> None: ...
    def hand_back(self) -> None: ...
    def status(self) -> Any: ...
    def wait(self, timeout_s: float) -> bool: ...
    def trajectory(self) -> list[TrackerSample]: ...


#: How often the simulated world lets the autopilot see it, at least (per simulated second):
#: the rate the benchmarks' stepped surveys perceive at (``SurveyConfig.camera_rate_hz``).
PACE_HZ = 15.0

@dataclass
class DeviceSet:
    """The devices of one drive, and how to close them.

    ``truth_em_T_ct`` is the simulator's hidden placement (metrics only; None on a patient);
    ``ground_truth`` the simulator's truth as ``ground_truth.json`` (see
    :func:`app.survey.run_survey`) or None; ``truth_tip_path`` the true tip so far as
    (times s, (N, 3) positions in ``ct`` mm), or None on a patient. ``tip_T_cam`` is the
    camera calibration used for the virtual view. ``real_time_factor`` is the simulated
    world's seconds per wall second over the wall-clock speed (below 1 when it waited for
    perception; None for real devices). ``clock`` is the drive's clock, for the autopilot and
    the session's events: the simulated world's for the simulator, else the monotonic one.
    """

    camera: Any
    tracker: Any
    robot: Any
    tip_T_cam: NDArray[np.float64]
    world: Any = None
    close: Callable[[], None] = lambda: None
    truth_em_T_ct: Callable[[], NDArray[np.float64] | None] = lambda: None
    ground_truth: Callable[[], dict | None] = lambda: None
    truth_tip_path: Callable[[], tuple[NDArray, NDArray] | None] = lambda: None
    real_time_factor: Callable[[], float | None] = lambda: None
    clock: Callable[[], float] = time.monotonic


class Backend(Protocol):
    """See the module docstring."""

    name: str

    def model_choices(self) -> tuple[str, ...]:
        """Perceiver kinds this backend can make, the preferred first."""
    def model_note(self, kind: str) -> str:
        """A sentence for the page about ``kind`` (e.g. that the oracle reads the truth)."""
    def prepare_model(self, kind: str, plan: Plan, progress: Progress, *,
                      train_minutes: float | None = None) -> Any:
        """Load (or train, for up to ``train_minutes``) the model of ``kind``; returned to
        :meth:`make_perceiver`. Raising from ``progress`` cancels it."""
    def open_devices(self, plan: Plan, *, seed: int, speed: float) -> DeviceSet: ...
    def make_perceiver(self, kind: str, prepared: Any, plan: Plan, devices: DeviceSet
                       ) -> Perceiver: ...
    def make_autopilot(self, devices: DeviceSet, plan: Plan, route: Route,
                       perceiver: Perceiver, recorder: Any) -> AutopilotLike: ...
    def register(self, samples: Sequence[TrackerSample], plan: Plan) -> RegistrationResult: ...


class SimBackend:
    """The simulated patient, robot, tracker and camera (see the module docstring).

    ``speed`` > 1 runs the simulated world faster than the wall clock (a quicker demo).
    ``pace_hz`` (default 15, the rate the benchmarks' surveys perceive at) keeps the world from
    running more than ``1 / pace_hz`` past the moment the autopilot last took a frame: on a
    machine too busy to perceive that often (the 2-core machine with the browser on it) the
    simulated world slows down rather than the robot driving on stale views. The autopilot
    and the session run on the world's clock (``DeviceSet.clock``), so the watchdog, the time
    limit, completion times and event times are simulated seconds; a perceiver that returns
    nothing for 5 s of wall time no longer holds the world, and the watchdog stops the robot.
    Faster than 2 x real time the pace gives way to the autopilot's 30 Hz control loop
    (:meth:`pace_for`). None: the world follows the wall clock whatever the perceiver does.
    The model choice :data:`TRAIN_KIND` trains AMAPT for the loaded patient
    (:func:`app.pipeline.amapt.patient.train_for_patient`, settings ``training``) into a new
    folder under ``models_root``, starting from the shipped weights when they are of the same
    network, else from random weights (:meth:`start_weights`).
    """

    name = "simulator"

    def __init__(self, weights: Path = DEFAULT_WEIGHTS, *, camera_rate_hz: float = 25.0,
                 camera_px: int = 160, models_root: Path | None = None,
                 training: PatientTrainingConfig | None = None,
                 pace_hz: float | None = PACE_HZ) -> None:
        # 160 px: the predictor's input; 25 Hz keeps the live views above 15 frames/s on a
        # 2-core machine that also runs the browser (224 px at 20 Hz fell behind real time)
        self.weights = Path(weights)
        self.camera_rate_hz = float(camera_rate_hz)
        self.camera_px = int(camera_px)
        if pace_hz is not None and not pace_hz > 0:
            raise ValueError(f"pace_hz must be positive or None, got {pace_hz}")
        if pace_hz is not None and camera_rate_hz < pace_hz:
            raise ValueError(f"camera_rate_hz {camera_rate_hz:g} is below pace_hz {pace_hz:g}: "
                             "the world would wait for frames its camera never renders")
        self.pace_hz = pace_hz
        self.models_root = Path(models_root) if models_root is not None else (
            cache_root() / "models")
        self.training = training or PatientTrainingConfig()
        self._trained: str | None = None  # the summary of the last patient training
        self._precision: dict[str, str] = {}  # model kind -> its prepared backbone precision

    def pace_for(self, speed: float) -> float | None:
        """The world's pace at ``speed``: ``pace_hz``, or, when faster than real time, at most
        what the autopilot's control loop (30 frames per wall second) can take, so that a
        quicker demo is not held to the wall clock by its polling; None: not paced.

        Never below :meth:`safe_pace_hz`: the world may run one window of ``1 / pace`` past
        the frame the autopilot last took, so the prediction it steers by can be two windows
        and one camera period old, and that must stay inside the watchdog's limit (else a 4 x
        demo with a perceiver of uneven speed stops the robot again and again)."""
        if self.pace_hz is None:
            return None
        from app.autopilot import AutopilotConfig

        polls_per_sim_s = 1.0 / (AutopilotConfig().control_period_s * speed)
        return min(self.pace_hz, max(polls_per_sim_s, self.safe_pace_hz()))

    def safe_pace_hz(self) -> float:
        """The slowest pace at which a prediction (at most two pacing windows and one camera
        period old) stays a tenth inside the autopilot's watchdog limit; ``pace_hz`` itself
        when the camera is too slow for any."""
        from app.autopilot import AutopilotConfig

        room = 0.9 * AutopilotConfig().watchdog_s - 1.0 / self.camera_rate_hz
        return 2.0 / room if room > 0 else float(self.pace_hz or 0.0)

    def start_weights(self, cfg: PatientTrainingConfig) -> str | None:
        """The weights a patient training starts from: ``cfg.init_weights`` when set, else the
        shipped weights when they are of the network ``cfg`` trains (None: random weights)."""
        if cfg.init_weights is not None:
            return cfg.init_weights
        from app.pipeline.amapt.dataset import MAX_AIRWAYS
        from app.pipeline.amapt.model import AmaptConfig, ModelFileError

        wanted = AmaptConfig(backbone="resnet18", max_airways=MAX_AIRWAYS,
                             d_model=cfg.d_model, image_size=(cfg.image_px, cfg.image_px),
                             head_hidden=cfg.head_hidden)
        try:
            st = self.weights.stat()
            config = _model_config(str(self.weights), st.st_mtime_ns, st.st_size)
        except (OSError, ModelFileError):  # absent or unreadable: random weights
            return None
        return str(self.weights) if config == wanted else None

    def model_choices(self) -> tuple[str, ...]:
        shipped = ("amapt",) if self.weights.is_file() else ()
        return (*shipped, "oracle", TRAIN_KIND)

    def model_note(self, kind: str) -> str:
        if kind == TRAIN_KIND:
            if self._trained is not None:
                return f"AMAPT {self._trained}{self._precision_note(kind)}"
            t = self.training
            init = self.start_weights(t)
            if init is None:
                start = "from random weights"
            elif init == str(self.weights):
                start = "starting from the shipped weights"
            else:
                start = f"starting from {init}"
            return (f"Renders {t.n_frames} frames from this patient's plan and trains AMAPT on "
                    f"them ({start}) in the background for at most the minutes set below "
                    f"(default {t.time_budget_s / 60:.0f}); Cancel stops it. A few CPU minutes "
                    "give a weak model: read the validation figures when it ends.")
        if kind == "oracle":
            missing = "" if self.weights.is_file() else (
                f"No trained AMAPT weights are shipped ({self.weights.name} absent), so ")
            return (f"{missing}the simulator's oracle perceiver drives: it reads the simulated "
                    "anatomy's true geometry instead of the image (an upper bound, simulation "
                    "only).")
        return (f"AMAPT network with the shipped weights ({self.weights.name}), trained on the "
                "demo phantom's plan: for any other plan they are refused, because their airway "
                f"ids name that plan's airways; choose {TRAIN_KIND} there."
                f"{self._precision_note(kind)}")

    def prepare_model(self, kind: str, plan: Plan, progress: Progress, *,
                      train_minutes: float | None = None) -> Any:
        if kind not in self.model_choices():
            raise ValueError(f"model {kind!r} is not available here (choices: "
                             f"{', '.join(self.model_choices())})")
        if kind == TRAIN_KIND:
            return self._train(plan, progress, train_minutes)
        progress(0.5, f"preparing {kind}")
        if kind == "amapt":
            from app.survey import make_perceiver

            return self._prepared_amapt(kind, make_perceiver("amapt", plan,
                                                             model_path=self.weights))
        return None

    def _prepared_amapt(self, kind: str, perceiver: Any) -> Any:
        """Note the backbone precision ``perceiver`` runs in, for :meth:`model_note`."""
        precision = getattr(perceiver, "precision", None)
        if precision is not None:
            self._precision[kind] = str(precision)
        return perceiver

    def _precision_note(self, kind: str) -> str:
        precision = self._precision.get(kind)
        if precision == "int8":
            return " Its backbone runs in 8-bit integers on the CPU (int8 calibration)."
        if precision == "float32":
            return (" Its backbone runs in float32 (the weights have no int8 calibration; "
                    "'spreg calibrate' adds one, which makes it faster on the CPU).")
        return ""

    def _train(self, plan: Plan, progress: Progress, minutes: float | None) -> Any:
        from app.pipeline.amapt.patient import train_for_patient
        from app.survey import make_perceiver

        cfg = self.training if minutes is None else replace(self.training,
                                                            time_budget_s=60.0 * minutes)
        cfg = replace(cfg, init_weights=self.start_weights(cfg))
        uid = (plan.ct_info.series_instance_uid or "plan").replace(".", "")[-12:]
        stem = self.models_root / f"{uid}-{time.strftime('%Y%m%d-%H%M%S')}"
        folder, n = stem, 1
        while folder.exists():
            folder, n = stem.with_name(f"{stem.name}-{n}"), n + 1
        self._trained = None
        try:
            result = train_for_patient(plan, folder, cfg, progress=progress)
        except BaseException:  # cancelled or failed: no half-trained model is left to pick up
            shutil.rmtree(folder, ignore_errors=True)
            raise
        self._trained = result.summary()
        return self._prepared_amapt(TRAIN_KIND, make_perceiver("amapt", plan,
                                                                model_path=result.model_path))

    def open_devices(self, plan: Plan, *, seed: int, speed: float) -> DeviceSet:
        from app.devices.sim.world import RealTimeDriver, SimConfig
        from app.pipeline.render import CameraModel
        from app.survey import _ground_truth_doc, make_sim  # one writer of ground_truth.json

        camera = CameraModel(self.camera_px, self.camera_px, CameraModel().fov_rad)
        sim = make_sim(plan, seed=seed, real_time=False,
                       config=SimConfig(camera_rate_hz=self.camera_rate_hz, camera=camera))
        sim.driver = driver = RealTimeDriver(sim.world, speed=float(speed),
                                             pace_hz=self.pace_for(float(speed)))
        driver.start()
        world = sim.world
        dev = sim.devices

        def tip_path() -> tuple[NDArray, NDArray]:
            gt = world.ground_truth()
            return gt.tip_times_s, gt.tip_path_ct

        return DeviceSet(dev.camera, dev.tracker, dev.robot, world.ground_truth().tip_T_cam,
                         world=world, close=sim.close,
                         truth_em_T_ct=lambda: world.ground_truth().em_T_ct,
                         ground_truth=lambda: _ground_truth_doc(sim, plan),
                         truth_tip_path=tip_path,
                         real_time_factor=lambda: driver.real_time_factor,
                         clock=lambda: world.t_s)

    def make_perceiver(self, kind: str, prepared: Any, plan: Plan, devices: DeviceSet
                       ) -> Perceiver:
        if kind in ("amapt", TRAIN_KIND) and prepared is not None:
            return prepared
        from app.survey import make_perceiver

        return make_perceiver(kind, plan, world=devices.world)

    def make_autopilot(self, devices: DeviceSet, plan: Plan, route: Route,
                       perceiver: Perceiver, recorder: Any) -> AutopilotLike:
        from app.autopilot import Autopilot

        return Autopilot(devices.camera, devices.tracker, devices.robot, plan.tree, route,
                         perceiver, recorder=recorder, clock=devices.clock)  # see pace_hz

    def register(self, samples: Sequence[TrackerSample], plan: Plan) -> RegistrationResult:
        from app.survey import register_samples

        return register_samples(list(samples), plan)


@functools.lru_cache(maxsize=8)
def _model_config(path: str, mtime_ns: int, size: int) -> Any:
    """The config stored in a weights file, read once per version of the file (the page asks
    on every refresh; reading 24 MB each time would stall it)."""
    from app.pipeline.amapt.model import read_model_config

    return read_model_config(path)
