"""AMAPT predictor: the Perceiver protocol, shapes and units, steering, the attention overlay."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from app.pipeline.amapt import predictor as predictor_module
from app.pipeline.amapt.model import AmaptModel, save_model
from app.pipeline.amapt.predictor import (
    AmaptPrediction,
    AmaptPredictor,
    attention_overlay,
    default_model_path,
    pitch_yaw_to,
    quarter_turns,
    token_attention_map,
    unturn_camera_vectors,
)
from app.pipeline.perception import AirwayPrediction, Perceiver
from app.pipeline.render import CameraModel


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    torch.manual_seed(0)
    model = AmaptModel("resnet18", max_airways=20, d_model=16, image_size=(64, 64),
                       head_hidden=32)
    return save_model(model, tmp_path_factory.mktemp("m") / "model.pt", half=True)


@pytest.fixture(scope="module")
def predictor(model_file):
    threads = torch.get_num_threads()  # the predictor sets the process-wide count
    yield AmaptPredictor(model_file, threshold=0.5, num_threads=1)
    torch.set_num_threads(threads)


def _frame(h=48, w=80, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_it_is_a_perceiver_with_airway_predictions_in_mm_and_unit_directions(predictor):
    assert isinstance(predictor, Perceiver)
    pred = predictor.predict(_frame(), t_s=1.25, frame_index=7)  # any frame size is resized
    assert isinstance(pred, AirwayPrediction) and isinstance(pred, AmaptPrediction)
    assert (pred.t_s, pred.frame_index) == (1.25, 7)
    assert pred.p_visible.shape == pred.p_sub_visible.shape == (20,)
    assert pred.reference_cam_mm.shape == pred.direction_cam.shape == (20, 3)
    assert pred.p_visible.dtype == np.float64
    assert np.all((pred.p_visible > 0) & (pred.p_visible < 1))
    np.testing.assert_allclose(np.linalg.norm(pred.direction_cam, axis=1), 1.0, atol=1e-5)
    raw = predictor.last_output
    # the geometry head works in cm; the prediction is the model's output in mm
    np.testing.assert_allclose(pred.reference_cam_mm, raw.position_mm[0].double().numpy())
    assert pred.attention_hw.shape == (2, 2)  # 64 x 64 px: a 2 x 2 token grid
    assert pred.attention_hw.sum() == pytest.approx(1.0, abs=1e-5)
    assert predictor.visible_ids(pred) == pred.visible_ids(0.5)


def test_the_same_frame_gives_the_same_prediction(predictor):
    a = predictor.predict(_frame(seed=3), 0.0, 0)
    b = predictor.predict(_frame(seed=3), 0.1, 1)
    np.testing.assert_array_equal(a.p_visible, b.p_visible)
    c = predictor.predict(_frame(seed=4), 0.2, 2)
    assert not np.array_equal(a.reference_cam_mm, c.reference_cam_mm)


def test_airways_the_plan_has_not_are_reported_invisible(model_file):
    """Outputs for ids past the plan's tree were never trained: they read as not visible."""
    full = AmaptPredictor(model_file, num_threads=1)
    plan12 = AmaptPredictor(model_file, num_threads=1, airways=12)
    a = full.predict(_frame(), 0.0, 0)
    b = plan12.predict(_frame(), 0.0, 0)
    np.testing.assert_array_equal(b.p_visible[:12], a.p_visible[:12])
    assert np.all(a.p_visible[12:] > 0)
    assert np.all(b.p_visible[12:] == 0) and np.all(b.p_sub_visible[12:] == 0)
    assert all(i < 12 for i in b.visible_ids(0.01))
    with pytest.raises(ValueError, match="airways"):
        AmaptPredictor(model_file, airways=0)


def test_pitch_yaw_toward_an_airway(predictor):
    pred = predictor.predict(_frame(), 0.0, 0)
    x, y, z = pred.reference_cam_mm[3]  # the network's own point for airway 3, by hand
    z = max(z, 1e-6)  # a point at or behind the camera plane aims along its side
    assert pitch_yaw_to(pred, 3) == pytest.approx((-math.atan2(y, z), math.atan2(x, z)))
    known = AirwayPrediction(0.0, 0, np.ones(2), np.zeros(2),
                             np.array([[10.0, 0.0, 10.0], [0.0, 10.0, 10.0]]), np.zeros((2, 3)))
    pitch, yaw = pitch_yaw_to(known, 0)  # right of centre: yaw +45 deg
    assert pitch == pytest.approx(0.0) and yaw == pytest.approx(math.radians(45))
    pitch, yaw = pitch_yaw_to(known, 1)  # below centre: pitch -45 deg
    assert pitch == pytest.approx(-math.radians(45)) and yaw == pytest.approx(0.0)
    with pytest.raises(ValueError, match="airway_id"):
        pitch_yaw_to(known, 2)


def test_attention_overlay_is_an_rgb_frame_of_the_same_size(predictor):
    frame = _frame(48, 80)
    pred = predictor.predict(frame, 0.0, 0)
    for source in (pred, predictor.last_output, token_attention_map(predictor.last_output)):
        img = attention_overlay(frame, source)
        assert img.shape == (48, 80, 3) and img.dtype == np.uint8
    hot = np.zeros((2, 2), np.float32)
    hot[0, 0] = 1.0  # all the attention in the top-left cell: red there, blue bottom-right
    img = attention_overlay(np.zeros((40, 40, 3), np.uint8), hot, alpha=1.0)
    assert img[2, 2, 0] > 100 and img[2, 2, 2] < 50 and img[37, 37, 2] > 100
    np.testing.assert_array_equal(attention_overlay(frame, hot, alpha=0.0), frame)
    with pytest.raises(ValueError, match="uint8"):
        attention_overlay(frame.astype(np.float32), hot)


def test_bad_inputs_are_refused(predictor, model_file):
    with pytest.raises(ValueError, match="uint8"):
        predictor.predict(np.zeros((32, 32), np.uint8), 0.0, 0)
    with pytest.raises(ValueError, match="threshold"):
        AmaptPredictor(model_file, threshold=1.0)
    with pytest.raises(FileNotFoundError):
        AmaptPredictor(model_file.parent / "missing.pt")


def test_default_model_path(monkeypatch):
    path = default_model_path()
    assert path is None or (path.name == "amapt_default.pt" and path.parent.name == "data")
    monkeypatch.setattr(predictor_module, "default_model_path", lambda: None)
    with pytest.raises(FileNotFoundError, match="spreg train"):
        AmaptPredictor.default()


def test_a_point_seen_in_each_quarter_turned_view_turns_back_to_the_same_point():
    """Mark the pixel where a camera point projects, turn the frame, find the mark in each
    view and back-project it at the same depth: unturned, it is the point again."""
    cam = CameraModel(33, 33, math.radians(60))
    k = cam.K
    point = np.array([4.0, -2.5, 20.0])  # right of and above the axis
    u, v = (k[:2, :2] @ (point[:2] / point[2]) + k[:2, 2]).round().astype(int)
    frame = np.zeros((33, 33, 3), np.uint8)
    frame[v, u] = 255
    views = quarter_turns(frame, 4)
    assert views.shape == (4, 33, 33, 3)
    seen = []
    for view in views:
        rows, cols = np.nonzero(view[..., 0])
        ray = np.linalg.solve(k, [cols[0], rows[0], 1.0])
        seen.append(ray * point[2])
    snapped = np.linalg.solve(k, [u, v, 1.0]) * point[2]  # the mark's own pixel centre
    back = unturn_camera_vectors(np.array(seen), 4)
    np.testing.assert_allclose(back, np.repeat(snapped[None], 4, axis=0), atol=1e-9)
    assert not np.allclose(seen[1], snapped)  # the turned views do see it elsewhere
    two = unturn_camera_vectors(np.array([seen[0], seen[2]]), 2)
    np.testing.assert_allclose(two, np.repeat(snapped[None], 2, axis=0), atol=1e-9)


def test_roll_views_average_the_turned_views_and_turn_with_the_frame(model_file):
    single = AmaptPredictor(model_file, num_threads=1)
    four = AmaptPredictor(model_file, num_threads=1, roll_views=4)
    frame = _frame(64, 64, seed=5)
    views = [single.predict(np.ascontiguousarray(np.rot90(frame, k)), 0.0, 0) for k in range(4)]
    got = four.predict(frame, 0.0, 0)
    np.testing.assert_allclose(got.p_visible, np.mean([p.p_visible for p in views], axis=0),
                               atol=1e-5)
    turned_back = unturn_camera_vectors(np.array([p.reference_cam_mm for p in views]), 4)
    np.testing.assert_allclose(got.reference_cam_mm, turned_back.mean(axis=0), atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(got.direction_cam, axis=1), 1.0, atol=1e-6)
    # the same scene rolled a quarter turn: the same four views, so the same probabilities,
    # and the points as that roll shows them
    rolled = four.predict(np.ascontiguousarray(np.rot90(frame)), 0.0, 0)
    np.testing.assert_allclose(rolled.p_visible, got.p_visible, atol=1e-5)
    x, y, z = got.reference_cam_mm.T
    np.testing.assert_allclose(rolled.reference_cam_mm, np.stack([y, -x, z], axis=1), atol=1e-3)
    assert got.attention_hw.shape == views[0].attention_hw.shape


def test_roll_views_must_be_one_two_or_four(model_file, tmp_path):
    with pytest.raises(ValueError, match="roll_views"):
        AmaptPredictor(model_file, roll_views=3)
    with pytest.raises(ValueError, match="square"):
        quarter_turns(np.zeros((4, 6, 3), np.uint8), 4)
    torch.manual_seed(0)
    wide = AmaptModel("resnet18", max_airways=4, d_model=16, image_size=(64, 96), head_hidden=8)
    path = save_model(wide, tmp_path / "wide.pt")
    with pytest.raises(ValueError, match="square"):
        AmaptPredictor(path, roll_views=2)
