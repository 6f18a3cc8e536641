"""AMAPT network: shapes, attention, preprocessing and weight files (small sizes, CPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app.pipeline.amapt.model import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    AmaptConfig,
    AmaptModel,
    ModelFileError,
    average_models,
    load_model,
    positional_encoding_2d,
    preprocess,
    read_model_config,
    read_model_tree,
    save_model,
    token_grid,
)


def _tiny(**kw) -> AmaptModel:
    torch.manual_seed(0)
    args = {"backbone": "resnet18", "max_airways": 7, "d_model": 32, "image_size": (64, 64),
            "head_hidden": 16}
    return AmaptModel(**(args | kw))


def _images(b: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (b, h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize(("size", "grid"), [((64, 64), (2, 2)), ((70, 100), (3, 4)),
                                            ((224, 224), (7, 7)), ((256, 256), (8, 8))])
def test_token_grid_matches_the_backbone(size, grid):
    assert token_grid(size) == grid
    if size[0] <= 100:  # run the real network on the small ones
        model = _tiny(image_size=size).eval()
        with torch.no_grad():
            out = model(preprocess(_images(1, *size)))
        assert out.attention.shape == (1, grid[0] * grid[1], grid[0] * grid[1])


def test_output_shapes_attention_rows_and_unit_directions():
    model = _tiny().eval()
    geo = []
    model.geo_head.register_forward_hook(lambda m, i, o: geo.append(o.detach()))
    with torch.no_grad():
        out = model(preprocess(_images(3, 64, 64)))
    assert out.vis_logits.shape == (3, 7, 2)
    assert out.position_mm.shape == (3, 7, 3)
    assert out.direction.shape == (3, 7, 3)
    assert out.attention.shape == (3, 4, 4)
    torch.testing.assert_close(out.attention.sum(-1), torch.ones(3, 4))
    torch.testing.assert_close(out.direction.norm(dim=-1), torch.ones(3, 7))
    assert out.is_vis_prob.shape == (3, 7)
    assert ((out.sub_vis_prob > 0) & (out.sub_vis_prob < 1)).all()
    # the geometry head predicts centimetres: the output's millimetres are ten times its
    torch.testing.assert_close(out.position_mm, geo[0].view(3, 7, 6)[..., :3] * 10.0)


def test_resnet50_backbone_runs():
    model = _tiny(backbone="resnet50").eval()
    with torch.no_grad():
        out = model(preprocess(_images(1, 64, 64)))
    assert out.vis_logits.shape == (1, 7, 2)
    assert model.proj.in_channels == 2048


def test_positional_encoding_tells_tokens_apart():
    enc = positional_encoding_2d(3, 4, 16)
    assert enc.shape == (12, 16)
    d = torch.cdist(enc, enc)
    assert (d + torch.eye(12) * 10).min() > 0.1


def test_preprocess_normalises_and_checks_input():
    img = np.zeros((5, 6, 3), dtype=np.uint8)
    img[..., 0] = 255
    x = preprocess(img)
    assert x.shape == (1, 3, 5, 6) and x.dtype == torch.float32
    assert x[0, 0, 0, 0].item() == pytest.approx((1 - IMAGENET_MEAN[0]) / IMAGENET_STD[0], rel=1e-6)
    assert x[0, 1, 0, 0].item() == pytest.approx(-IMAGENET_MEAN[1] / IMAGENET_STD[1], rel=1e-6)
    with pytest.raises(TypeError, match="uint8"):
        preprocess(img.astype(np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        preprocess(np.zeros((5, 6), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        _tiny()(torch.zeros(1, 1, 64, 64))


def test_config_is_checked():
    with pytest.raises(ValueError, match="backbone"):
        AmaptConfig(backbone="vgg16")
    with pytest.raises(ValueError, match="d_model"):
        AmaptConfig(d_model=30)
    cfg = AmaptConfig(backbone="resnet18", image_size=[64, 96])
    assert cfg.image_size == (64, 96) and cfg.grid_hw == (2, 3)
    assert AmaptConfig.from_json(cfg.to_json()) == cfg


def test_save_load_round_trip_full_and_half(tmp_path):
    model = _tiny().eval()
    x = preprocess(_images(2, 64, 64, seed=1))
    with torch.no_grad():
        ref = model(x)
    full = save_model(model, tmp_path / "w32.pt")
    half = save_model(model, tmp_path / "w16.pt", half=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    assert read_model_config(full) == model.config
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp left
    for path, tol in ((full, 0.0), (half, 5e-2)):
        back = load_model(path)
        assert not back.training
        assert all(p.dtype == torch.float32 for p in back.parameters())
        with torch.no_grad():
            out = back(x)
        torch.testing.assert_close(out.attention, ref.attention, atol=tol or 1e-7, rtol=tol)
        torch.testing.assert_close(out.position_mm, ref.position_mm, atol=tol * 20 or 1e-6,
                                   rtol=tol)


def test_model_file_records_the_airway_tree_it_was_trained_on(tmp_path):
    model = _tiny()
    sig = {"tree_sha256": "ab" * 32, "parents": [None, 0], "ends_mm": [[0.0] * 6, [1.0] * 6]}
    assert read_model_tree(save_model(model, tmp_path / "plain.pt")) is None  # older files
    assert read_model_tree(save_model(model, tmp_path / "tree.pt", trained_on=sig)) == sig
    assert read_model_config(tmp_path / "tree.pt") == model.config  # still an ordinary file
    bad = torch.load(tmp_path / "tree.pt", weights_only=True)
    bad["trained_on"] = '{"tree_sha256": "not a digest"}'
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(ModelFileError, match="trained_on"):
        read_model_tree(tmp_path / "bad.pt")


def test_average_of_fine_tunes_is_the_mean_of_their_weights(tmp_path):
    from app.cli import main

    sig = {"tree_sha256": "cd" * 32}
    a, b = _tiny(), _tiny()
    with torch.no_grad():  # b: another fine-tune of the same start
        for p in b.parameters():
            p.add_(0.1 * torch.randn_like(p))
    pa = save_model(a, tmp_path / "a.pt", trained_on=sig)
    pb = save_model(b, tmp_path / "b.pt", trained_on=sig)
    avg, tree = average_models([pa, pb], [3, 1])
    assert tree == sig
    for name, t in avg.state_dict().items():
        if t.is_floating_point():
            want = 0.75 * a.state_dict()[name] + 0.25 * b.state_dict()[name]
            torch.testing.assert_close(t, want)
    assert not torch.equal(next(avg.parameters()), next(a.parameters()))  # neither input
    assert main(["average", str(pa), str(pb), "--out", str(tmp_path / "ab.pt")]) == 0
    assert read_model_tree(tmp_path / "ab.pt") == sig
    other = save_model(b, tmp_path / "other.pt", trained_on={"tree_sha256": "ef" * 32})
    with pytest.raises(ModelFileError, match="another airway tree"):
        average_models([pa, other])
    wide = save_model(_tiny(max_airways=9), tmp_path / "wide.pt", trained_on=sig)
    with pytest.raises(ModelFileError, match="another network"):
        average_models([pa, wide])
    with pytest.raises(ValueError, match="at least two"):
        average_models([pa])


def test_load_refuses_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_model(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ModelFileError, match="junk.pt: not a readable model file"):
        load_model(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(ModelFileError, match="not an AMAPT weights file"):
        load_model(other)
    # Weights that do not fit their config: a file whose head is for 5 airways, config says 7.
    path = save_model(_tiny(), tmp_path / "w.pt")
    payload = torch.load(path, weights_only=True)
    payload["config"] = AmaptConfig(backbone="resnet18", max_airways=5, d_model=32,
                                    image_size=(64, 64), head_hidden=16).to_json()
    torch.save(payload, path)
    with pytest.raises(ModelFileError, match="vis_head.2.weight"):
        load_model(path)
