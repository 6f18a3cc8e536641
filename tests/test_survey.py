"""A whole headless survey on the simulator: ``spreg traverse`` with the oracle perceiver on a
small phantom, recorded, registered, and checked against the simulator's truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from app.pipeline.metrics import path_traversal_error, target_errors_mm
from app.pipeline.phantom import SIZES, PhantomConfig, build_phantom, write_phantom
from app.pipeline.plan import load_plan
from app.sessions import SessionIndex, load_session
from app.survey import simulated_patient


@pytest.fixture(scope="module")
def small_plan(tmp_path_factory):
    root = tmp_path_factory.mktemp("survey")
    write_phantom(build_phantom(PhantomConfig(spacing_mm=SIZES["small"])), root / "phantom")
    assert main(["plan", str(root / "phantom" / "dicom"), "--out", str(root / "plan")]) == 0
    return root / "plan"


def test_traverse_reaches_the_landmarks_records_and_registers(small_plan, tmp_path, capsys):
    out = tmp_path / "session"
    index = SessionIndex(tmp_path)  # --out under a workstation's sessions root: indexed
    # BronInt too: on this coarse plan the RUL is short, and the registration's confidence
    # asks for 10 mm of trajectory in each of three airways beyond the trachea
    rc = main(["traverse", "--plan", str(small_plan), "--sim", "--seed", "3", "--out", str(out),
               "--perceiver", "oracle", "--landmarks", "RUL", "BronInt", "LMB", "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "survey done" in text and "confidence high" in text
    (entry,) = index.list()
    assert entry.folder == "session" and entry.status == "complete" and "indexed in" in text
    session = load_session(out)
    assert session.status == "complete" and len(session.frames) > 100
    assert session.meta["extra"]["perception"]["kind"] == "oracle"
    em_t = session.em.t_s
    assert 19.5 <= (len(em_t) - 1) / (em_t[-1] - em_t[0]) <= 20.5  # the tracker's 20 Hz
    kinds = [e.kind for e in session.events]
    assert kinds.count("landmark") >= 4 and "done" in kinds  # carina, RUL, BronInt, LMB
    result = json.loads((out / "registration.json").read_text())
    truth = json.loads((out / "ground_truth.json").read_text())
    assert result["format"] == "spreg-registration" and result["confidence"] == "high"
    plan = load_plan(small_plan)
    anatomy, phantom = simulated_patient(plan)
    assert phantom is not None  # a phantom's plan drives its exact anatomy
    path = np.array(truth["tip_path"]["position_ct"])
    assert anatomy.sdf(path).max() < 0.0  # never through the wall
    assert path_traversal_error(path, phantom.tree).mean_mm < 2.0
    targets = np.array([truth["targets_ct"][n] for n in ("Trachea", "RUL")])
    err = target_errors_mm(np.array(result["ct_T_em"]), np.array(truth["ct_T_em"]), targets)
    assert err.max() < 3.0


def test_traverse_refuses_without_sim_and_never_overwrites(small_plan, tmp_path, capsys):
    assert main(["traverse", "--plan", str(small_plan), "--out", str(tmp_path / "s")]) == 2
    assert "--sim" in capsys.readouterr().err
    (tmp_path / "taken").mkdir()
    assert main(["traverse", "--plan", str(small_plan), "--sim", "--perceiver", "oracle",
                 "--out", str(tmp_path / "taken")]) == 2
    assert "already exists" in capsys.readouterr().err


def test_a_wrapped_perceiver_sees_the_world_and_drives(small_plan, tmp_path):
    """``wrap_perceiver`` (diagnostics) gets the perceiver and the simulated world; what the
    wrapper returns is what the controller sees."""
    from dataclasses import replace

    from app.devices.sim.world import SimWorld
    from app.survey import SurveyConfig, run_survey

    plan = load_plan(small_plan)
    calls: list[float] = []

    class Counting:
        def __init__(self, inner, world):
            assert isinstance(world, SimWorld)
            self.inner, self.world = inner, world

        def predict(self, image, t_s, frame_index):
            calls.append(self.world.t_s)
            return self.inner.predict(image, t_s, frame_index)

    class Blind(Counting):
        def predict(self, image, t_s, frame_index):
            p = super().predict(image, t_s, frame_index)
            return replace(p, p_visible=np.zeros_like(p.p_visible))

    cfg = SurveyConfig(seed=1, perceiver="oracle", landmarks=("RMB",), record_video=False)
    seen = run_survey(plan, tmp_path / "seen", cfg, wrap_perceiver=Counting)
    assert seen.completed and len(calls) >= seen.status.n_frames > 20
    calls.clear()
    blind = run_survey(plan, tmp_path / "blind", cfg, wrap_perceiver=Blind)
    assert not blind.completed and "lost" in (blind.status.reason or "") and calls


def test_the_amapt_perceiver_averages_four_roll_views_unless_told(small_plan, tmp_path):
    import torch

    from app.pipeline.amapt.model import AmaptModel, save_model
    from app.survey import AMAPT_ROLL_VIEWS, make_perceiver

    torch.manual_seed(0)
    weights = save_model(AmaptModel("resnet18", max_airways=8, d_model=16, image_size=(64, 64),
                                    head_hidden=8), tmp_path / "tiny.pt")
    plan = load_plan(small_plan)
    threads = torch.get_num_threads()  # the predictor sets the process-wide count
    try:
        default = make_perceiver("amapt", plan, model_path=weights)
        alone = make_perceiver("amapt", plan, model_path=weights, roll_views=1)
    finally:
        torch.set_num_threads(threads)
    assert AMAPT_ROLL_VIEWS == 4 and default.roll_views == 4 and alone.roll_views == 1
    assert default.precision == "float32"  # these weights carry no int8 calibration
    with pytest.raises(ValueError, match="spreg calibrate"):
        make_perceiver("amapt", plan, model_path=weights, precision="int8")
    frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    assert default.forward(frame).position_mm.shape[0] == 4  # one batch of the four views
    assert alone.forward(frame).position_mm.shape[0] == 1
    with pytest.raises(FileNotFoundError, match="--model"):
        make_perceiver("amapt", plan, model_path=tmp_path / "missing.pt")


def test_amapt_weights_of_another_airway_tree_are_refused(small_plan, tmp_path):
    from app.pipeline.amapt.model import AmaptModel, save_model
    from app.pipeline.amapt.tree_match import tree_signature
    from app.survey import WeightsPlanMismatch, make_perceiver

    plan = load_plan(small_plan)
    net = AmaptModel("resnet18", max_airways=8, d_model=16, image_size=(64, 64), head_hidden=8)
    own = save_model(net, tmp_path / "own.pt", trained_on=tree_signature(plan.tree))
    other = save_model(net, tmp_path / "other.pt", trained_on={"tree_sha256": "0" * 64})
    assert make_perceiver("amapt", plan, model_path=own, roll_views=1).airways == 8  # the heads
    with pytest.raises(WeightsPlanMismatch, match="another airway tree"):
        make_perceiver("amapt", plan, model_path=other)
