"""Int8 backbone: calibration, its place in the model file, the predictor's precision."""

from __future__ import annotations

import hashlib
import types
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from app.pipeline.amapt.model import (
    AmaptModel,
    ModelFileError,
    load_model,
    load_model_and_calibration,
    preprocess,
    read_int8_calibration,
    read_model_tree,
    save_model,
    write_int8_calibration,
)
from app.pipeline.amapt.predictor import AmaptPredictor
from app.pipeline.amapt.quantize import (
    CalibrationError,
    calibrate,
    calibrate_model_file,
    calibration_frames,
    dataset_calibration_frames,
    int8_backbone,
    int8_engine,
)
from app.pipeline.amapt.tree_match import tree_signature
from tests.pipeline.amapt.test_dataset import _scene

pytestmark = pytest.mark.skipif(int8_engine() is None,
                                reason="this torch build has no quantised CPU engine")


def _frames(n: int, size: int = 64, seed: int = 0) -> np.ndarray:
    """Smooth, lumen-like frames: a dark blob on a lit wall, with a little noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    out = []
    for _ in range(n):
        cx, cy, r = rng.uniform(0.3, 0.7, 2).tolist() + [rng.uniform(0.1, 0.3)]
        d = np.hypot(xx - cx, yy - cy) / r
        base = np.clip(d, 0, 1)[..., None] * rng.uniform(120, 230, 3)
        img = base + rng.normal(0, 6, (size, size, 3))
        out.append(cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (5, 5), 0))
    return np.stack(out)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    torch.manual_seed(1)
    model = AmaptModel("resnet18", max_airways=20, d_model=16, image_size=(64, 64),
                       head_hidden=32)
    tree = _scene([((0, 0, 0), (0, 0, 30))], [None], [5.0])[0].tree
    return save_model(model, tmp_path_factory.mktemp("m") / "model.pt", half=True,
                      trained_on=tree_signature(tree))


@pytest.fixture(scope="module")
def calibrated(model_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("q") / "model_int8.pt"
    return calibrate_model_file(model_file, _frames(40), out=out, n=32, batch_size=16)


@pytest.fixture
def threads():
    n = torch.get_num_threads()  # the predictor sets the process-wide count
    yield 1
    torch.set_num_threads(n)


def test_the_int8_backbone_follows_the_float_one(model_file):
    model = load_model(model_file)
    state = calibrate(model.backbone, [preprocess(_frames(32, seed=1))])
    q = int8_backbone(model.backbone, state, (64, 64))
    x = preprocess(_frames(8, seed=2))  # other frames than the calibration's
    with torch.inference_mode():
        ref, got = model.backbone(x), q(x)
    assert got.shape == ref.shape and got.dtype == torch.float32
    rel = float((got - ref).norm() / ref.norm())
    assert rel < 0.1, rel
    assert any(".quantized." in type(m).__module__ for m in q.modules())  # integer convolutions


def test_the_calibration_travels_in_a_copy_of_the_file(model_file, calibrated):
    assert read_int8_calibration(model_file) is None  # the original is untouched
    state = read_int8_calibration(calibrated)
    assert state and all(torch.isfinite(t).all() for t in state.values())
    a, b = load_model(model_file).state_dict(), load_model(calibrated).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert read_model_tree(calibrated) == read_model_tree(model_file)
    # new weights carry no calibration: it belongs to the weights it was measured with
    again = save_model(load_model(calibrated), calibrated.parent / "resaved.pt")
    assert read_int8_calibration(again) is None


def test_the_predictor_runs_int8_when_the_file_is_calibrated(model_file, calibrated, threads):
    frame = _frames(1, size=80, seed=3)[0]
    plain = AmaptPredictor(model_file, num_threads=threads)
    auto = AmaptPredictor(calibrated, num_threads=threads, roll_views=4)
    forced = AmaptPredictor(calibrated, num_threads=threads, roll_views=4, precision="float32")
    assert (plain.precision, auto.precision, forced.precision) == ("float32", "int8", "float32")
    described = auto.describe()  # what a session's metadata records
    assert described["precision"] == "int8" and forced.describe()["precision"] == "float32"
    assert described["model_sha256"] == hashlib.sha256(calibrated.read_bytes()).hexdigest()
    assert described["roll_views"] == 4 and described["image_size"] == [64, 64]
    p_int8, p_float = auto.predict(frame, 0.0, 0), forced.predict(frame, 0.0, 0)
    np.testing.assert_allclose(p_int8.p_visible, p_float.p_visible, atol=0.05)
    np.testing.assert_allclose(p_int8.reference_cam_mm, p_float.reference_cam_mm, atol=1.0)
    # what the file holds is exactly what an in-memory conversion gives
    model = load_model(calibrated)
    model.backbone = int8_backbone(model.backbone, read_int8_calibration(calibrated), (64, 64))
    x = preprocess(cv2.resize(frame, (64, 64), interpolation=cv2.INTER_AREA))
    with torch.inference_mode():
        direct = torch.sigmoid(model(x).vis_logits[0, :, 0]).double().numpy()
    one = AmaptPredictor(calibrated, num_threads=threads).predict(frame, 0.0, 0)
    np.testing.assert_allclose(one.p_visible, direct, atol=1e-6)


def test_precision_is_refused_when_it_cannot_be_had(model_file, calibrated, threads):
    with pytest.raises(ValueError, match="spreg calibrate"):
        AmaptPredictor(model_file, num_threads=threads, precision="int8")
    with pytest.raises(ValueError, match="precision"):
        AmaptPredictor(calibrated, num_threads=threads, precision="int4")


def _tampered(calibrated: Path, tmp_path: Path, change) -> Path:
    state = dict(read_int8_calibration(calibrated))
    change(state)
    return write_int8_calibration(calibrated, state, out=tmp_path / "bad.pt")


def test_a_calibration_that_does_not_fit_stops_int8_not_the_predictor(calibrated, tmp_path,
                                                                       threads):
    first = sorted(read_int8_calibration(calibrated))[0]
    cases = {"missing": lambda s: s.pop(first),
             "never reached": lambda s: s.update({first.replace(first.split(".")[-1], "min_val"):
                                                  torch.tensor(float("inf"))}),
             "wrong shape": lambda s: s.update({first: torch.zeros(3, 3)})}
    for why, change in cases.items():
        bad = _tampered(calibrated, tmp_path, change)
        with pytest.raises(CalibrationError):
            AmaptPredictor(bad, num_threads=threads, precision="int8")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            pred = AmaptPredictor(bad, num_threads=threads)
        assert pred.precision == "float32", why
        assert any("int8 inference unavailable" in str(w.message) for w in caught), why


def test_one_read_gives_the_weights_and_the_calibration(calibrated, tmp_path, threads):
    model, state = load_model_and_calibration(calibrated)
    want = load_model(calibrated).state_dict()
    assert all(torch.equal(model.state_dict()[k], want[k]) for k in want)
    assert state.keys() == read_int8_calibration(calibrated).keys()
    assert load_model_and_calibration(calibrated, calibration=False)[1] is None
    # a malformed calibration field is an error where it is used, not for float32 inference
    payload = torch.load(calibrated, weights_only=True)
    payload["int8_calibration"] = {"x": "not a tensor"}
    torch.save(payload, tmp_path / "odd.pt")
    with pytest.raises(ModelFileError, match="int8_calibration"):
        AmaptPredictor(tmp_path / "odd.pt", num_threads=threads)
    assert AmaptPredictor(tmp_path / "odd.pt", num_threads=threads,
                          precision="float32").precision == "float32"


def test_calibration_frames_are_spread_over_the_pool():
    pool = np.arange(10)[:, None, None, None] * np.ones((1, 2, 2, 3), np.uint8)
    picked = calibration_frames(pool, 4)
    assert picked[:, 0, 0, 0].tolist() == [0, 3, 6, 9]
    assert len(calibration_frames(pool, 50)) == 10
    with pytest.raises(ValueError):
        calibration_frames(pool[:0], 4)
    with pytest.raises(ValueError):
        calibration_frames(pool, 0)
    with pytest.raises(ValueError, match="at least one batch"):
        calibrate(_conv_net(), [])


def _conv_net() -> torch.nn.Module:
    return torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.ReLU())


def test_data_set_frames_come_from_shards_across_the_set():
    loads = []

    def load_shard(i):
        loads.append(i)
        return {"images": np.full((8, 2, 2, 3), i, np.uint8)}

    ds = types.SimpleNamespace(shards=[{}] * 20, path=Path("ds"), load_shard=load_shard)
    frames = dataset_calibration_frames(ds, 12, max_shards=4)
    assert len(frames) == 12 and sorted(set(loads)) == loads == [0, 6, 13, 19]
    assert set(frames[:, 0, 0, 0].tolist()) == {0, 6, 13, 19}
    with pytest.raises(ValueError, match="no frames"):
        dataset_calibration_frames(types.SimpleNamespace(shards=[], path=Path("e")), 4)
