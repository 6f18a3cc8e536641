"""A registration survey end to end: simulated patient, autopilot, recording, DA-ICP.

Used by ``spreg traverse`` (headless, as fast as possible), by the workstation
(:mod:`app.workflow`, real time) and by ``bench/traversal.py``. The pieces:

- :func:`simulated_patient`: the anatomy the simulator uses for a plan: a phantom's exact
  ground truth when the plan's CT is a phantom written by ``spreg phantom`` (its ``truth/``
  folder sits beside the CT), otherwise the plan's own lumen surface;
- :func:`make_sim`: a :class:`~app.devices.sim.world.SimWorld` on that anatomy, optionally paced
  in real time;
- :func:`make_perceiver`: the AMAPT predictor (trained weights) or the simulator's oracle;
- :func:`register_samples`: DA-ICP of recorded EM samples against the plan's centerline;
- :func:`run_survey`: all of it headless into a session folder, with ``registration.json`` and,
  in simulation, ``ground_truth.json`` (the simulator's hidden truth, for evaluation only).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.autopilot import Autopilot, AutopilotConfig, AutopilotStatus
from app.devices.base import TrackerSample
from app.devices.sim.anatomy import Anatomy
from app.devices.sim.world import (
    RealTimeDriver,
    SimConfig,
    SimDevices,
    SimWorld,
    anatomy_from_phantom,
    anatomy_from_plan,
)
from app.pipeline.airway_names import carina_branch
from app.pipeline.airway_tree import AirwayTree
from app.pipeline.perception import Perceiver, describe_perceiver
from app.pipeline.phantom import PhantomTruth, load_phantom_truth
from app.pipeline.plan import Plan
from app.pipeline.registration import RegistrationResult, da_icp
from app.pipeline.render import CameraModel
from app.pipeline.traversal import DEFAULT_LANDMARKS, plan_route

__all__ = [
    "SimSession",
    "SurveyConfig",
    "SurveyResult",
    "WeightsPlanMismatch",
    "check_weights_fit_plan",
    "find_phantom_truth",
    "make_perceiver",
    "make_sim",
    "register_samples",
    "run_survey",
    "simulated_patient",
]

logger = logging.getLogger(__name__)

#: Quarter-turned views of each frame the AMAPT predictor averages (see
#: :mod:`app.pipeline.amapt.predictor`).
AMAPT_ROLL_VIEWS = 4
#: Registration targets for evaluation: the distal ends (bifurcations) of these airways.
TARGET_AIRWAYS = ("RUL", "BronInt", "RML", "LUL", "LLL", "Trachea")


def find_phantom_truth(plan: Plan) -> Path | None:
    """The phantom folder of a plan made from a ``spreg phantom`` CT, or None."""
    src = Path(plan.ct_info.source_path) if plan.ct_info.source_path else None
    if src is None:
        return None
    for d in (src, src.parent, src.parent.parent):
        if (d / "truth" / "phantom.json").is_file():
            return d
    return None


def simulated_patient(plan: Plan, phantom_dir: str | os.PathLike | None = None
                      ) -> tuple[Anatomy, PhantomTruth | None]:
    """The simulator's anatomy for ``plan`` and the phantom truth when there is one."""
    d = Path(phantom_dir) if phantom_dir is not None else find_phantom_truth(plan)
    if d is not None:
        truth = load_phantom_truth(d)
        return anatomy_from_phantom(truth), truth
    return anatomy_from_plan(plan), None


@dataclass
class SimSession:
    """A simulated procedure: the world, its devices, and the real-time driver if paced."""

    world: SimWorld
    devices: SimDevices
    anatomy: Anatomy
    truth: PhantomTruth | None
    driver: RealTimeDriver | None = None

    def close(self) -> None:
        if self.driver is not None:
            self.driver.stop()


def make_sim(plan: Plan, *, seed: int = 0, real_time: bool = False,
             config: SimConfig | None = None, phantom_dir: str | os.PathLike | None = None,
             anatomy: tuple[Anatomy, PhantomTruth | None] | None = None) -> SimSession:
    """A simulated patient for ``plan`` (see :func:`simulated_patient`), seed ``seed``.

    ``real_time`` starts a :class:`RealTimeDriver` (the UI); otherwise the caller steps the
    world. ``anatomy`` reuses one already built (it takes a few seconds).
    """
    anat, truth = anatomy if anatomy is not None else simulated_patient(plan, phantom_dir)
    cfg = replace(config or SimConfig(), seed=seed)
    world = SimWorld(anat, cfg)
    sim = SimSession(world, world.devices(), anat, truth)
    if real_time:
        sim.driver = RealTimeDriver(world)
        sim.driver.start()
    return sim


def make_perceiver(kind: str, plan: Plan, world: SimWorld | None = None, *,
                   model_path: str | os.PathLike | None = None,
                   roll_views: int = AMAPT_ROLL_VIEWS, precision: str = "auto") -> Perceiver:
    """``"amapt"``: the predictor on ``model_path`` (default: the shipped weights), averaging
    ``roll_views`` quarter-turned views of each frame, its backbone in ``precision`` (``auto``:
    int8 when the weights carry a calibration); ``"oracle"``: perfect labels from the
    simulator's truth (needs ``world``)."""
    if kind == "oracle":
        if world is None:
            raise ValueError("the oracle perceiver needs the simulated world (it reads its truth)")
        from app.devices.sim.oracle import OraclePerceiver

        return OraclePerceiver(world, plan.tree)
    if kind == "amapt":
        from app.pipeline.amapt.predictor import AmaptPredictor, default_model_path

        path = model_path if model_path is not None else default_model_path()
        if path is None or not Path(path).is_file():
            raise FileNotFoundError(
                f"no AMAPT weights at {path}: train them (spreg dataset, spreg train) and pass "
                "--model, or use --perceiver oracle in simulation")
        check_weights_fit_plan(path, plan)
        return AmaptPredictor(path, airways=len(plan.tree), roll_views=roll_views,
                              precision=precision)
    raise ValueError(f"unknown perceiver {kind!r} (amapt or oracle)")


class WeightsPlanMismatch(ValueError):
    """AMAPT weights trained on another airway tree than the plan's."""


def check_weights_fit_plan(model_path: str | os.PathLike, plan: Plan) -> None:
    """Raise :class:`WeightsPlanMismatch` when the weights record the airway tree they were
    trained on and it is not ``plan``'s (:func:`~app.pipeline.amapt.tree_match.match_tree`):
    their airway ids would name other airways, and the robot would be steered toward the
    wrong ones. Weights that record no tree pass."""
    from app.pipeline.amapt.model import weights_tree_mismatch

    why = weights_tree_mismatch(model_path, plan.tree)
    if why is not None:
        raise WeightsPlanMismatch(
            f"the AMAPT weights {Path(model_path).name} were trained on another airway tree "
            f"({why}): their airway ids do not name this patient's airways. Train AMAPT for "
            "this plan (spreg dataset, spreg train, or the page's Model step), or use the "
            "oracle in simulation")


def _centerline_arrays(tree: AirwayTree) -> tuple[NDArray, NDArray, NDArray]:
    pts = np.concatenate([b.points for b in tree.branches])
    tan = np.concatenate([b.tangents for b in tree.branches])
    bid = np.concatenate([np.full(len(b.points), b.id) for b in tree.branches])
    return pts, tan, bid


def register_samples(samples: Sequence[TrackerSample], plan: Plan, **da_icp_options
                     ) -> RegistrationResult:
    """DA-ICP of EM samples (invalid ones included, flagged) against the plan's centerline."""
    if not samples:
        raise ValueError("no EM samples were recorded: nothing to register")
    n = len(samples)
    pos = np.full((n, 3), np.nan)
    tool_z = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    for i, s in enumerate(samples):
        if s.valid and s.em_T_tip is not None:
            pos[i], tool_z[i], valid[i] = s.em_T_tip[:3, 3], s.em_T_tip[:3, 2], True
    if not valid.any():
        raise ValueError(f"none of the {n} EM samples is valid: nothing to register")
    pts, tan, bid = _centerline_arrays(plan.tree)
    return da_icp(pos, pts, tan, trajectory_directions=tool_z, trajectory_valid=valid,
                  centerline_branch_ids=bid, trachea_ct=plan.tree[0].points, **da_icp_options)


@dataclass(frozen=True)
class SurveyConfig:
    """A headless survey's settings."""

    seed: int = 0
    perceiver: str = "oracle"
    model_path: str | None = None
    roll_views: int = AMAPT_ROLL_VIEWS
    precision: str = "auto"  # the AMAPT backbone's: auto, int8 or float32
    landmarks: tuple[str, ...] = DEFAULT_LANDMARKS
    camera_rate_hz: float = 15.0  # one frame per perception: the predictor's >= 15 frames/s
    record_video: bool = True
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    sim: SimConfig = field(default_factory=lambda: SimConfig(camera=CameraModel(224, 224)))


@dataclass(frozen=True, eq=False)
class SurveyResult:
    """What a headless survey produced (paths in the session folder)."""

    folder: Path
    status: AutopilotStatus
    registration: RegistrationResult | None
    registration_error: str | None
    ground_truth: dict | None

    @property
    def completed(self) -> bool:
        """Every landmark reached (the route ended with none given up)."""
        return self.status.state == "done" and not self.status.landmarks_skipped


class _NoVideo:
    """A recorder wrapper that drops frames (for benchmark runs without video)."""

    def __init__(self, recorder) -> None:
        self._rec = recorder

    def record_frame(self, frame) -> None:  # noqa: D401 - deliberately nothing
        pass

    def __getattr__(self, name):
        return getattr(self._rec, name)


def run_survey(plan: Plan, out_dir: str | os.PathLike, config: SurveyConfig | None = None, *,
               case_id: str = "sim", plan_id: str | None = None,
               phantom_dir: str | os.PathLike | None = None,
               anatomy: tuple[Anatomy, PhantomTruth | None] | None = None,
               perceiver: Perceiver | None = None,
               progress: Callable[[AutopilotStatus], None] | None = None,
               wrap_perceiver: Callable[[Perceiver, SimWorld], Perceiver] | None = None
               ) -> SurveyResult:
    """One whole survey headless (as fast as possible) recorded into the new folder ``out_dir``.

    The autopilot drives until done, aborted or its time limit; the EM samples are then
    registered with DA-ICP and ``registration.json`` written (the ``spreg register`` format).
    ``ground_truth.json`` holds the simulator's truth (``ct_T_em``, the true tip path, the six
    evaluation targets in ``ct``); nothing in the survey reads it. ``wrap_perceiver`` (for
    diagnostics, e.g. ``bench/drive_perception.py``) wraps the perceiver, given the simulated
    world, before the drive starts.
    """
    from app.pipeline.registration_io import result_to_dict
    from app.sessions import SessionMeta, SessionRecorder

    cfg = config or SurveyConfig()
    sim_cfg = replace(cfg.sim, camera_rate_hz=cfg.camera_rate_hz)
    sim = make_sim(plan, seed=cfg.seed, config=sim_cfg, phantom_dir=phantom_dir,
                   anatomy=anatomy)
    world, dev = sim.world, sim.devices
    perc = perceiver or make_perceiver(cfg.perceiver, plan, world, model_path=cfg.model_path,
                                       roll_views=cfg.roll_views, precision=cfg.precision)
    if wrap_perceiver is not None:
        perc = wrap_perceiver(perc, world)
    route = plan_route(plan.tree, cfg.landmarks)
    meta = SessionMeta(case_id=case_id, plan_id=plan_id, extra={
        "simulated": True, "sim_seed": cfg.seed, "perceiver": cfg.perceiver,
        "anatomy": "phantom truth" if sim.truth is not None else "plan surface",
        "route": route.describe(), "landmarks": list(cfg.landmarks),
        "perception": describe_perceiver(perc)})
    rec = SessionRecorder(out_dir, meta, camera_rate_hz=cfg.camera_rate_hz,
                          clock=lambda: world.t_s)
    pilot = Autopilot(dev.camera, dev.tracker, dev.robot, plan.tree, route, perc,
                      recorder=rec if cfg.record_video else _NoVideo(rec),
                      config=cfg.autopilot, clock=lambda: world.t_s)
    try:
        pilot.begin()
        last_report = -math.inf
        while not pilot.finished:
            world.step()
            pilot.tick()
            if progress is not None and world.t_s - last_report >= 1.0:
                last_report = world.t_s
                progress(pilot.status())
        status = pilot.status()
        reg, reg_error = None, None
        try:
            reg = register_samples(pilot.trajectory(), plan)
            rec.write_result("registration", result_to_dict(
                reg, inputs={"session": str(Path(out_dir).name)}))
        except ValueError as e:
            reg_error = str(e)
            rec.record_event("registration_failed", reg_error)
        truth_doc = _ground_truth_doc(sim, plan)
        rec.write_result("ground_truth", truth_doc)
        summary = {"outcome": status.state, "elapsed_s": status.elapsed_s,
                   **({"completion_time_s": status.elapsed_s} if status.state == "done"
                      else {}),  # a completion time only for a survey that completed
                   "landmarks_reached": len(status.landmarks_reached),
                   "landmarks_skipped": list(status.landmarks_skipped)}
        if reg is not None:
            summary["rms_mm"] = reg.rms_mm
        if status.state == "done":
            rec.close(summary)
        else:
            rec.abort(status.reason or status.state, summary)
    except BaseException as e:
        dev.robot.stop()
        if not rec.closed:
            rec.abort(f"survey failed: {e!r}")
        raise
    finally:
        pilot.close()
        sim.close()
    return SurveyResult(Path(out_dir), status, reg, reg_error, truth_doc)


def target_points(tree: AirwayTree) -> dict[str, list[float]]:
    """The target error's points (LPS mm): the distal ends (bifurcations) of the
    :data:`TARGET_AIRWAYS` that ``tree`` names, the paper's six."""
    targets = {}
    for name in TARGET_AIRWAYS:
        try:  # "Trachea": the main carina, below a tracheal bronchus where there is one
            branch = carina_branch(tree) if name == "Trachea" else tree.by_name(name)
            targets[name] = [float(v) for v in branch.points[-1]]
        except (KeyError, ValueError):
            continue
    return targets


def _ground_truth_doc(sim: SimSession, plan: Plan) -> dict:
    """The simulator's truth in JSON (matrices row-major, mm, seconds)."""
    gt = sim.world.ground_truth()
    ct_T_em = np.linalg.inv(gt.em_T_ct)
    ref = sim.truth.tree if sim.truth is not None else plan.tree
    targets = target_points(ref)
    return {"format": "spreg-sim-ground-truth", "format_version": 1,
            "note": "the simulator's hidden truth, for evaluation only",
            "ct_T_em": ct_T_em.tolist(), "tip_T_cam": gt.tip_T_cam.tolist(),
            "reference_centerline": "phantom truth" if sim.truth is not None else "plan",
            "targets_ct": targets,
            "tip_path": {"t_s": [round(float(t), 4) for t in gt.tip_times_s[::5]],
                         "position_ct": np.round(gt.tip_path_ct[::5], 3).tolist(),
                         "every_nth_step": 5}}
