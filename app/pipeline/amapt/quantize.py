"""Int8 inference of the AMAPT backbone: post-training static quantisation on the CPU.

The ResNet backbone is nearly all of the network's arithmetic. Run in 8-bit integers (PyTorch's
FX graph-mode quantisation, the ``x86`` engine: oneDNN/FBGEMM kernels that use AVX-512 VNNI
where the CPU has it) it is about four times faster than in float32 on this project's 2-core
machine with AVX-512 VNNI and about twice as fast on one with AVX2 only, and the outputs barely
move (``bench/amapt.py --precision``). The projection, attention and heads stay in float32: they
are small, and the attention map M is displayed and compared with the gaze prior.

Static quantisation needs the range of every activation, measured once on representative
frames ("calibration"). :func:`calibrate` runs frames through an observed copy of the backbone
and returns the observers' state (a histogram and the minimum and maximum per activation,
plain tensors); :mod:`app.pipeline.amapt.model` stores it in the model file
(``int8_calibration``), and :func:`int8_backbone` rebuilds the integer backbone from the float
weights and that state. The weights themselves are quantised per output channel when the
backbone is converted, so the file keeps one set of (float) weights.

The calibration belongs to the weights it was measured with: :func:`~app.pipeline.amapt.model.
average_models` and training make new weights and so drop it; ``spreg calibrate`` (or the end
of ``spreg train``) measures it again.

The quantised engine is a process-wide torch setting (``torch.backends.quantized.engine``);
:func:`int8_engine` picks ``x86`` (else ``fbgemm``, else ``onednn``) the first time it is used.
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

if TYPE_CHECKING:
    from app.pipeline.amapt.dataset import AmaptDataset

__all__ = [
    "CALIBRATION_FRAMES",
    "CalibrationError",
    "calibrate",
    "calibrate_model_file",
    "calibration_frames",
    "dataset_calibration_frames",
    "int8_backbone",
    "int8_engine",
]

#: Frames :func:`calibration_frames` takes from a data set by default.
CALIBRATION_FRAMES = 256
_ENGINES = ("x86", "fbgemm", "onednn")
_OBSERVER = "activation_post_process"


class CalibrationError(ValueError):
    """An int8 calibration that does not fit this network (or this torch build)."""


def int8_engine() -> str | None:
    """The quantised CPU engine in use (set to the best this torch build has), or None when it
    has none of ``x86``, ``fbgemm`` and ``onednn``."""
    have = torch.backends.quantized.supported_engines
    if torch.backends.quantized.engine in _ENGINES:
        return torch.backends.quantized.engine
    for name in _ENGINES:
        if name in have:
            torch.backends.quantized.engine = name
            return name
    return None


def _observed(backbone: nn.Module, example: torch.Tensor) -> torch.fx.GraphModule:
    """An eval-mode copy of ``backbone`` with observers on its activations (BatchNorm folded
    into the convolutions, ReLUs fused), float32 and contiguous."""
    from torch.ao.quantization import get_default_qconfig_mapping
    from torch.ao.quantization.quantize_fx import prepare_fx

    engine = int8_engine()
    if engine is None:
        raise RuntimeError("this torch build has no quantised CPU engine (x86, fbgemm, onednn)")
    net = copy.deepcopy(backbone).to("cpu", torch.float32).eval()
    net = net.to(memory_format=torch.contiguous_format)
    with warnings.catch_warnings():  # FX quantisation announces its own future replacement
        warnings.simplefilter("ignore")
        return prepare_fx(net, get_default_qconfig_mapping(engine), example_inputs=(example,))


def _observer_state(observed: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in observed.state_dict().items() if _OBSERVER in k}


def calibrate(backbone: nn.Module, batches: Iterable[torch.Tensor]) -> dict[str, torch.Tensor]:
    """The activation observers' state of ``backbone`` after running ``batches`` through it.

    ``batches`` are preprocessed network inputs (:func:`~app.pipeline.amapt.model.preprocess`),
    each ``(B, 3, H, W)`` float32. Returns ``{name: tensor}``: what :func:`int8_backbone`
    needs besides the float weights. Raises ``ValueError`` when no batch is given.
    """
    it = iter(batches)
    first = next(it, None)
    if first is None:
        raise ValueError("calibration needs at least one batch of frames")
    observed = _observed(backbone, first[:1].float().cpu())
    with torch.inference_mode():
        observed(first.float().cpu().contiguous())
        for batch in it:
            observed(batch.float().cpu().contiguous())
    return _observer_state(observed)


def int8_backbone(backbone: nn.Module, state: dict[str, torch.Tensor],
                  image_size: tuple[int, int]) -> nn.Module:
    """The int8 version of ``backbone`` from its float weights and a :func:`calibrate` state.

    Raises :class:`CalibrationError` when ``state`` was measured on another network structure
    (or by a torch whose observers differ), and ``RuntimeError`` when there is no engine.
    """
    from torch.ao.quantization.quantize_fx import convert_fx

    h, w = image_size
    observed = _observed(backbone, torch.zeros(1, 3, h, w))
    own = _observer_state(observed)
    if set(own) != set(state):
        extra, missing = sorted(set(state) - set(own)), sorted(set(own) - set(state))
        raise CalibrationError(f"the int8 calibration does not fit this backbone: "
                               f"missing {missing[:3]}, unexpected {extra[:3]}")
    for k, t in state.items():
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != tuple(own[k].shape):
            raise CalibrationError(f"int8 calibration entry {k!r} has the wrong shape")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CalibrationError(f"int8 calibration entry {k!r} is not finite (an activation "
                                   "no frame reached)")
    observed.load_state_dict(state, strict=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return convert_fx(observed).eval()


def calibration_frames(images: NDArray[np.uint8], n: int = CALIBRATION_FRAMES
                       ) -> NDArray[np.uint8]:
    """``n`` frames spread evenly over ``images`` (all of them when there are fewer)."""
    arr = np.asarray(images)
    if arr.ndim != 4 or len(arr) == 0:
        raise ValueError(f"calibration needs (N, H, W, 3) frames, got shape {arr.shape}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    idx = np.unique(np.linspace(0, len(arr) - 1, min(n, len(arr))).round().astype(int))
    return arr[idx]


def calibrate_model_file(path: str | os.PathLike, images: NDArray[np.uint8], *,
                         out: str | os.PathLike | None = None, n: int = CALIBRATION_FRAMES,
                         batch_size: int = 32) -> Path:
    """Measure the int8 calibration of the model file ``path`` on ``n`` of ``images``
    ((N, H, W, 3) uint8 RGB frames, resized to the network's input when they differ) and
    store it in the file (or in the copy ``out``), atomically. Returns the written path."""
    import cv2

    from app.pipeline.amapt.model import load_model, preprocess, write_int8_calibration

    model = load_model(path)
    h, w = model.config.image_size
    frames = calibration_frames(images, n)
    if frames.shape[1:3] != (h, w):
        frames = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])
    batches = (preprocess(frames[i:i + batch_size]) for i in range(0, len(frames), batch_size))
    return write_int8_calibration(path, calibrate(model.backbone, batches), out=out)


def dataset_calibration_frames(dataset: AmaptDataset, n: int = CALIBRATION_FRAMES, *,
                               max_shards: int = 32) -> NDArray[np.uint8]:
    """About ``n`` frames of a data set, spread over up to ``max_shards`` of its shards (each
    shard read once), for :func:`calibrate_model_file`."""
    if n < 1 or max_shards < 1:
        raise ValueError(f"n and max_shards must be >= 1, got {n} and {max_shards}")
    count = len(dataset.shards)
    if count == 0:
        raise ValueError(f"{dataset.path}: the data set has no frames")
    chosen = np.unique(np.linspace(0, count - 1, min(count, max_shards, n)).round().astype(int))
    per = -(-n // len(chosen))
    parts = [calibration_frames(dataset.load_shard(int(i))["images"], per) for i in chosen]
    return np.concatenate(parts)[:n]
