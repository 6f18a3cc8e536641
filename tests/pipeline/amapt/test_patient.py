"""Training for one patient: render from the plan, train under a budget, one progress bar."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch
import trimesh

from app.pipeline.amapt.model import load_model
from app.pipeline.amapt.patient import PatientTrainingConfig, train_for_patient
from tests.pipeline.amapt.test_dataset import _scene

TINY = PatientTrainingConfig(n_frames=20, time_budget_s=600.0, image_px=64, batch_size=8,
                             d_model=16, head_hidden=32, max_steps=3)


@pytest.fixture(scope="module")
def plan():
    """What train_for_patient reads of a plan: the tree, the lumen mesh and the series."""
    s, c = math.sin(math.radians(30)), math.cos(math.radians(30))
    end = (0, 0, 30)
    scene, _ = _scene([((0, 0, 0), end), (end, (20 * s, 0, 30 + 20 * c)),
                       (end, (-20 * s, 0, 30 + 20 * c))], [None, 0, 0], [5.0, 3.0, 3.0])
    return SimpleNamespace(tree=scene.tree,
                           lumen_mesh=trimesh.Trimesh(scene.vertices_ct, scene.faces),
                           ct_info=SimpleNamespace(series_instance_uid="1.2.3"))


def test_renders_trains_and_reports_one_rising_progress(plan, tmp_path):
    calls: list[tuple[float, str]] = []
    res = train_for_patient(plan, tmp_path / "run", TINY,
                            progress=lambda f, m: calls.append((f, m)))
    model = load_model(res.model_path)
    assert model.config.image_size == (64, 64) and model.config.max_airways == 300
    assert res.steps == 3 and res.frames == 20
    assert not (tmp_path / "run" / "dataset").exists()  # the frames are not kept by default
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    rendering = [f for f, m in calls if m.startswith("rendering")]
    training = [f for f, m in calls if m.startswith("training")]
    assert rendering and max(rendering) <= TINY.render_share + 1e-9
    assert len(training) == 3 and min(training) > TINY.render_share
    assert "trained on 20 frames" in res.summary() and "3 steps" in res.summary()


def test_it_can_start_from_other_weights_and_anneals_its_rate(plan, tmp_path):
    first = train_for_patient(plan, tmp_path / "a", TINY)
    # a rate too small to move anything: the learnt parameters are the starting ones
    res = train_for_patient(plan, tmp_path / "b",
                            replace(TINY, init_weights=str(first.model_path), lr=1e-12))
    a, b = (dict(load_model(r.model_path).named_parameters()) for r in (first, res))
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=1e-5, atol=1e-6)
    config = json.loads((tmp_path / "b" / "model" / "history.json").read_text())["config"]
    assert config["lr_schedule"] == "cosine"
    assert config["init_weights"] == str(first.model_path)


def test_a_raising_progress_stops_it_and_the_folder_is_not_reused(plan, tmp_path):
    class Stop(Exception):
        pass

    def stop_in_training(fraction: float, message: str) -> None:
        if message.startswith("training"):
            raise Stop

    with pytest.raises(Stop):
        train_for_patient(plan, tmp_path / "run", TINY, progress=stop_in_training)
    assert not (tmp_path / "run" / "model" / "model.pt").exists()
    train_for_patient(plan, tmp_path / "run2", TINY)
    with pytest.raises(FileExistsError):
        train_for_patient(plan, tmp_path / "run2", TINY)


@pytest.mark.parametrize("bad", [{"n_frames": 1}, {"time_budget_s": 0.0},
                                 {"time_budget_s": math.inf}, {"image_px": 16},
                                 {"render_share": 1.0}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError):
        PatientTrainingConfig(**bad)
