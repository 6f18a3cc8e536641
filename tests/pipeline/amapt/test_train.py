"""AMAPT training: the loss falls on a tiny data set, checkpoints resume exactly, metrics."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from app.pipeline.amapt.dataset import AppearanceConfig, DatasetConfig, generate_dataset
from app.pipeline.amapt.model import (
    load_model,
    read_int8_calibration,
    read_model_tree,
    save_model,
)
from app.pipeline.amapt.quantize import int8_engine
from app.pipeline.amapt.train import (
    CheckpointError,
    TrainConfig,
    eval_airway_mask,
    learning_rate,
    load_frames,
    perception_metrics,
    synthetic_attention,
    train,
)
from app.pipeline.amapt.tree_match import tree_signature
from app.pipeline.render import CameraModel
from tests.pipeline.amapt.test_dataset import _scene

TINY = {"backbone": "resnet18", "image_size": (64, 64), "d_model": 16, "head_hidden": 32,
        "batch_size": 9, "lr": 1e-3, "val_fraction": 0.25,  # 18 training frames: 2 steps/epoch
        "checkpoint_every_epochs": 50}  # a checkpoint (135 MB) only when the run ends


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """24 frames of 64 x 64 px in a bifurcating tube (trachea and two children)."""
    s, c = math.sin(math.radians(30)), math.cos(math.radians(30))
    end = (0, 0, 30)
    scene, _ = _scene([((0, 0, 0), end), (end, (20 * s, 0, 30 + 20 * c)),
                       (end, (-20 * s, 0, 30 + 20 * c))], [None, 0, 0], [5.0, 3.0, 3.0])
    cfg = DatasetConfig(camera=CameraModel(64, 64, math.radians(60)), frames_per_shard=12,
                        appearance=AppearanceConfig(enabled=False))
    ds = generate_dataset(scene, tmp_path_factory.mktemp("ds") / "ds", 24, seed=3, config=cfg)
    return scene, ds


def test_the_loss_falls_and_the_files_are_written(tiny, tmp_path):
    scene, ds = tiny
    calls = []
    res = train(TrainConfig(epochs=6, **TINY), ds, tmp_path / "m", tree=scene.tree,
                progress=lambda f, m: calls.append(f))
    first, last = res.history[0]["train"]["total"], res.history[-1]["train"]["total"]
    assert last < 0.7 * first, (first, last)
    assert res.steps == 6 * 2 and res.epochs_done == 6 and not res.stopped_early
    assert calls[-1] == pytest.approx(1.0)
    assert res.history[0]["train"]["kl"] > 0  # the synthetic gaze prior is on by default
    val = res.history[-1]["val"]
    assert 0 <= val["is_vis_f1"] <= 1 and val["n_frames"] == 6
    assert val["position_error_median_mm"] > 0
    hist = json.loads((tmp_path / "m" / "history.json").read_text())
    assert len(hist["epochs"]) == 6 and hist["config"]["lr"] == 1e-3
    model = load_model(res.model_path)
    assert model.config.image_size == (64, 64) and model.config.max_airways == 300
    assert read_model_tree(res.model_path) == tree_signature(scene.tree)  # whose ids these are
    assert read_model_tree(res.model_path)["tree_sha256"] == ds.manifest["plan"]["tree_sha256"]
    if int8_engine() is not None:  # calibrated for int8 inference on the validation frames
        assert read_int8_calibration(res.model_path)
    with pytest.raises(FileExistsError, match="resume"):
        train(TrainConfig(epochs=6, **TINY), ds, tmp_path / "m")


def test_resume_equals_an_uninterrupted_run(tiny, tmp_path):
    _, ds = tiny
    full = train(TrainConfig(epochs=2, kl=False, **TINY), ds, tmp_path / "full")
    # stop after 3 of the 4 steps (in the middle of epoch 2), then resume to the end
    part = train(TrainConfig(epochs=2, kl=False, max_steps=3, **TINY), ds, tmp_path / "part")
    assert part.stopped_early and part.steps == 3 and part.epochs_done == 1
    done = train(TrainConfig(epochs=2, kl=False, **TINY), ds, tmp_path / "part", resume=True)
    assert done.steps == 4 and done.epochs_done == 2 and not done.stopped_early
    a, b = load_model(full.model_path).state_dict(), load_model(done.model_path).state_dict()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=1e-5, atol=1e-6)
    assert done.history[1]["train"]["total"] == pytest.approx(full.history[1]["train"]["total"],
                                                              rel=1e-5)
    assert full.history[0]["train"]["kl"] == 0.0  # the ablation: no KL term
    with pytest.raises(CheckpointError, match="lr"):
        train(TrainConfig(epochs=3, kl=False, **{**TINY, "lr": 5e-4}), ds, tmp_path / "part",
              resume=True)
    # resumed at its step limit: it writes the model again, and takes no step more
    again = train(TrainConfig(epochs=2, kl=False, max_steps=3, **TINY), ds, tmp_path / "full",
                  resume=True)
    assert again.steps == 4  # "full" ended at 4 steps, over the limit of 3: none added
    again = train(TrainConfig(epochs=2, kl=False, max_steps=3, **TINY), ds, tmp_path / "p3")
    again = train(TrainConfig(epochs=2, kl=False, max_steps=3, **TINY), ds, tmp_path / "p3",
                  resume=True)
    assert again.steps == 3
    # a finished model without its checkpoint is never overwritten; nothing to resume either
    (tmp_path / "full" / "checkpoint.pt").unlink()
    with pytest.raises(FileExistsError, match="holds a trained model"):
        train(TrainConfig(epochs=2, kl=False, **TINY), ds, tmp_path / "full")
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(TrainConfig(epochs=2, kl=False, **TINY), ds, tmp_path / "new", resume=True)


def test_the_cosine_schedule_falls_to_a_fiftieth(tiny, tmp_path):
    cfg = TrainConfig(lr=1e-3, lr_schedule="cosine")
    assert learning_rate(cfg, 0.0) == pytest.approx(1e-3)
    assert learning_rate(cfg, 0.5) == pytest.approx((1e-3 + 2e-5) / 2)
    assert learning_rate(cfg, 1.0) == pytest.approx(2e-5) == learning_rate(cfg, 1.5)
    assert learning_rate(TrainConfig(lr=1e-3), 0.9) == 1e-3  # the paper's constant rate
    _, ds = tiny
    train(TrainConfig(epochs=2, kl=False, lr_schedule="cosine", **TINY), ds, tmp_path / "m")
    ck = torch.load(tmp_path / "m" / "checkpoint.pt", weights_only=True)
    # the last of the 4 steps ran with the rate of 3/4 of the run
    assert ck["optimizer"]["param_groups"][0]["lr"] == pytest.approx(learning_rate(cfg, 0.75))


def test_a_run_can_start_from_saved_weights(tiny, tmp_path):
    _, ds = tiny
    first = train(TrainConfig(epochs=1, kl=False, **TINY), ds, tmp_path / "a")
    tiny_lr = {**TINY, "lr": 1e-12}  # Adam moves each weight by about lr: nothing visible
    again = train(TrainConfig(epochs=1, kl=False, init_weights=str(first.model_path), **tiny_lr),
                  ds, tmp_path / "b")
    fresh = train(TrainConfig(epochs=1, kl=False, **tiny_lr), ds, tmp_path / "c")
    # the learnt parameters (BatchNorm's running statistics follow the data whatever the rate)
    a, b, c = (dict(load_model(r.model_path).named_parameters()) for r in (first, again, fresh))
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=1e-5, atol=1e-6)
    assert any(not torch.allclose(a[n].float(), c[n].float()) for n in a)
    with pytest.raises(ValueError, match="not this run's"):
        train(TrainConfig(epochs=1, init_weights=str(first.model_path),
                          **{**TINY, "d_model": 8}), ds, tmp_path / "d")


def test_torchrun_trains_with_two_processes_without_code_changes(tiny, tmp_path):
    """The README's multi-GPU command, on CPU (gloo): each process takes every second frame."""
    _, ds = tiny
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "app.cli", "train", str(ds.path), "--out", str(tmp_path / "m"), "--epochs", "2",
           "--batch", "9", "--size", "64", "--no-kl", "--device", "cpu", "--quiet"]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    hist = json.loads((tmp_path / "m" / "history.json").read_text())
    # 22 training frames (10 % validate): 11 per process, 2 batches of 9 an epoch (one: 3)
    assert [e["step"] for e in hist["epochs"]] == [2, 4]
    assert all(e["train_frames"] == 11 for e in hist["epochs"])  # rank 0's share
    assert "val" in hist["epochs"][-1]  # rank 0 validates
    assert load_model(tmp_path / "m" / "model.pt").config.image_size == (64, 64)


def test_synthetic_attention_is_a_distribution_near_the_farthest_airway(tiny):
    _, ds = tiny
    frames = load_frames(ds, (32, 32))  # resized from 64 x 64 px
    assert frames["images"].shape == (24, 32, 32, 3)
    g, ok = synthetic_attention(frames, (64, 64), (4, 4), seed=0)
    assert g.shape == (24, 16) and g.dtype == np.float32 and ok.sum() >= 20
    np.testing.assert_allclose(g[ok].sum(axis=1), 1.0, atol=1e-5)
    again, _ = synthetic_attention(frames, (64, 64), (4, 4), seed=0)
    np.testing.assert_array_equal(g, again)  # the same gaze every epoch


def test_metrics_on_a_hand_made_example():
    labels = {"is_vis": np.array([[1, 1, 0, 0]]), "sub_vis": np.array([[1, 0, 0, 0]]),
              "position_mm": np.array([[[0, 0, 10.0], [0, 0, 20.0], [0, 0, 0], [0, 0, 0]]]),
              "direction": np.array([[[0, 0, 1.0], [0, 0, 1.0], [0, 0, 0], [0, 0, 0]]])}
    p_vis = np.array([[0.9, 0.2, 0.7, 0.9]])  # tp 1, fn 1, fp 1 among ids 0-2: F1 = 0.5
    p_sub = np.array([[0.8, 0.1, 0.1, 0.9]])
    pos = np.array([[[0, 0, 11.0], [0, 3, 20.0], [0, 0, 0], [0, 0, 0]]])  # errors 1 and 3 mm
    s = math.sin(math.radians(10))
    d = np.array([[[0, s, math.cos(math.radians(10))], [0, 0, 2.0], [1, 0, 0], [1, 0, 0]]])
    m = perception_metrics(p_vis, p_sub, pos, d, labels, np.array([True, True, True, False]))
    assert m.is_vis_f1 == pytest.approx(0.5) and m.sub_vis_f1 == pytest.approx(1.0)
    assert m.position_error_median_mm == pytest.approx(2.0)  # median of 1 and 3
    assert m.report()["orientation_error_median_deg"] == pytest.approx(5.0)  # of 10 and 0
    assert m.n_visible == 2


def test_eval_mask_keeps_generations_up_to_three(tiny):
    scene, ds = tiny
    mask = eval_airway_mask(ds.branch_exists, scene.tree, max_generation=0)
    assert mask[0] and not mask[1:].any()
    assert eval_airway_mask(ds.branch_exists).sum() == 3


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="gaze"):
        TrainConfig(gaze="tobii")
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(lr=0)
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ValueError, match="max_steps"):
        TrainConfig(max_steps=0)
    with pytest.raises(ValueError, match="time_budget_s"):
        TrainConfig(time_budget_s=-60.0)
    assert TrainConfig(kl=False).loss_weights.kl_weight == 0.0
    assert TrainConfig().loss_weights.kl_weight == 1.0


def test_the_cli_stops_at_max_steps(tiny, tmp_path, capsys):
    """``spreg train --max-steps N``: an ablation gets the same number of steps as its pair."""
    from app.cli import main

    _, ds = tiny
    out = tmp_path / "m"
    assert main(["train", str(ds.path), "--out", str(out), "--epochs", "3", "--batch", "9",
                 "--size", "64", "--no-kl", "--max-steps", "4", "--device", "cpu",
                 "--quiet"]) == 0
    # 22 training frames in batches of 9: 3 steps an epoch; the 4th step is the 2nd epoch's 1st
    printed = capsys.readouterr().out
    assert "4 steps, 1 epochs" in printed and "(max steps reached)" in printed
    assert [e["step"] for e in json.loads((out / "history.json").read_text())["epochs"]] == [3]
    assert (out / "model.pt").is_file()


def test_another_plans_tree_is_refused_and_another_plans_start_is_noted(tiny, tmp_path,
                                                                        capsys):
    from app.cli import main

    _, ds = tiny
    other, _ = _scene([((0, 0, 0), (0, 0, 40))], [None], [4.0])  # not the data set's tree
    with pytest.raises(ValueError, match="not the one this data set was made from"):
        train(TrainConfig(epochs=1, **TINY), ds, tmp_path / "a", tree=other.tree)
    assert not (tmp_path / "a").exists()
    cli_net = {**TINY, "d_model": TrainConfig().d_model, "head_hidden": TrainConfig().head_hidden}
    first = train(TrainConfig(epochs=1, kl=False, max_steps=1, **cli_net), ds, tmp_path / "b")
    elsewhere = save_model(load_model(first.model_path), tmp_path / "elsewhere.pt",
                           trained_on=tree_signature(other.tree))  # e.g. the shipped weights
    for start, noted in ((first.model_path, False), (elsewhere, True)):
        out = tmp_path / f"from_{start.stem}"
        assert main(["train", str(ds.path), "--out", str(out), "--batch", "9", "--size", "64",
                     "--no-kl", "--max-steps", "1", "--device", "cpu", "--quiet", "--init",
                     str(start)]) == 0
        assert ("was trained on another airway tree" in capsys.readouterr().err) is noted


def test_the_cli_calibrates_a_model_for_int8(tiny, tmp_path, capsys):
    """``spreg calibrate MODEL DATASET --out COPY``: the copy runs int8, MODEL is unchanged."""
    from app.cli import main
    from app.pipeline.amapt.model import AmaptModel, save_model
    from app.pipeline.amapt.predictor import AmaptPredictor

    if int8_engine() is None:
        pytest.skip("this torch build has no quantised CPU engine")
    _, ds = tiny
    model = save_model(AmaptModel("resnet18", max_airways=300, d_model=16, image_size=(64, 64),
                                  head_hidden=32), tmp_path / "m.pt")
    threads = torch.get_num_threads()
    try:
        assert main(["calibrate", str(model), str(ds.path), "--frames", "10",
                     "--out", str(tmp_path / "q.pt")]) == 0
        assert "on 10 frames" in capsys.readouterr().out
        assert read_int8_calibration(model) is None
        assert AmaptPredictor(tmp_path / "q.pt", num_threads=1).precision == "int8"
        assert main(["calibrate", str(model), str(ds.path), "--frames", "0"]) == 2
        assert main(["calibrate", str(tmp_path / "none.pt"), str(ds.path)]) == 2
    finally:
        torch.set_num_threads(threads)
