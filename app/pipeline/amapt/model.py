"""The AMAPT network (paper section II-A, Fig. 1(a) and Fig. 2).

Image ``(B, 3, H, W)`` -> ResNet backbone (torchvision, ``weights=None``: nothing is ever
downloaded) -> feature map ``F`` ``(B, C, h, w)`` with ``h = ceil(H / 32)``,
``w = ceil(W / 32)`` -> 1x1 projection to ``d_model`` -> flattened row-major into ``n = h * w``
tokens ``N`` with a fixed 2-D sinusoidal positional encoding added -> ``Q, K, V = f_Q(N), f_K(N),
f_V(N)`` (eq. 1) -> machine attention ``M = softmax(Q K^T / sqrt(d))`` (eq. 2) -> ``M V``
(eq. 5) -> mean over the ``n`` tokens -> LayerNorm (not in the paper: it keeps the heads' input
at unit scale whatever the backbone) -> two MLP heads, one row per airway id:

- visibility: 2 logits per airway, ``[..., 0]`` isVis and ``[..., 1]`` subVis (sigmoid gives the
  probability);
- geometry: position of the airway's reference point (the furthest visible centerline point) in
  the camera frame ``cam`` (OpenCV: +z forward, +x right, +y down) and the centerline's unit
  tangent there.

Position scale: the geometry head's raw output is in centimetres (``POSITION_UNIT_MM = 10``) and
is returned in millimetres. Reference points lie within the 4 cm visible range, so unit-scale
activations cover them without a large output weight, and the losses measure position in cm
(:mod:`app.pipeline.amapt.losses`). The direction is the raw 3-vector normalised to unit length.

The positional encoding is computed for whatever grid the image gives, so the network runs at
any image size; ``image_size`` in the config records the size it was trained for.
"""

from __future__ import annotations

import io
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
import torchvision
from numpy.typing import ArrayLike
from torch import nn
from torch.nn import functional as F  # noqa: N812 - the usual alias

from app.pipeline.amapt.tree_match import match_tree, validate_signature
from app.pipeline.atomic import write_bytes_atomic

if TYPE_CHECKING:
    from app.pipeline.airway_tree import AirwayTree

__all__ = [
    "POSITION_UNIT_MM",
    "AmaptConfig",
    "AmaptModel",
    "AmaptOutput",
    "ModelFileError",
    "average_models",
    "load_model",
    "load_model_and_calibration",
    "preprocess",
    "read_int8_calibration",
    "read_model_config",
    "read_model_tree",
    "save_model",
    "weights_tree_mismatch",
    "write_int8_calibration",
    "token_grid",
]

POSITION_UNIT_MM = 10.0  # the geometry head predicts centimetres
BACKBONES = {"resnet18": 512, "resnet50": 2048}  # name -> channels of layer4
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_FORMAT = "spreg-amapt-weights"
_VERSION = 1


class ModelFileError(ValueError):
    """A weights file that is not an AMAPT model file or does not fit its config."""


@dataclass(frozen=True)
class AmaptConfig:
    """Architecture of an :class:`AmaptModel` (saved with its weights).

    Attributes
    ----------
    backbone : "resnet18" or "resnet50" (the paper's).
    max_airways : int, rows of the heads: the airway ids the network can address (paper: 300).
    d_model : int, token dimension ``d`` of eqs. 1-2 (a multiple of 4 for the 2-D encoding).
    image_size : (H, W), the input size it is trained for, pixels.
    head_hidden : int, hidden width of each MLP head.
    """

    backbone: str = "resnet50"
    max_airways: int = 300
    d_model: int = 256
    image_size: tuple[int, int] = (256, 256)
    head_hidden: int = 512

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {sorted(BACKBONES)}, got {self.backbone!r}")
        if self.max_airways < 1:
            raise ValueError(f"max_airways must be positive, got {self.max_airways}")
        if self.d_model < 4 or self.d_model % 4:
            raise ValueError(f"d_model must be a positive multiple of 4, got {self.d_model}")
        if self.head_hidden < 1:
            raise ValueError(f"head_hidden must be positive, got {self.head_hidden}")
        size = tuple(int(v) for v in self.image_size)
        if len(size) != 2 or min(size) < 1:
            raise ValueError(f"image_size must be (height, width), got {self.image_size!r}")
        object.__setattr__(self, "image_size", size)

    @property
    def grid_hw(self) -> tuple[int, int]:
        """Token grid ``(h, w)`` at ``image_size``."""
        return token_grid(self.image_size)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> AmaptConfig:
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError("model config must be a JSON object")
        unknown = set(data) - {f for f in cls.__dataclass_fields__}
        if unknown:
            raise ValueError(f"unknown model config field(s): {sorted(unknown)}")
        if "image_size" in data:
            data["image_size"] = tuple(data["image_size"])
        return cls(**data)


def token_grid(image_size: tuple[int, int]) -> tuple[int, int]:
    """``(h, w)`` of the backbone's output for an ``(H, W)`` image: five stride-2 stages,
    each ``ceil(x / 2)``, so ``ceil(H / 32), ceil(W / 32)``."""
    h, w = (int(v) for v in image_size)
    return -(-h // 32), -(-w // 32)


class AmaptOutput(NamedTuple):
    """What :meth:`AmaptModel.forward` returns.

    vis_logits : (B, A, 2) logits of isVis (``[..., 0]``) and subVis (``[..., 1]``).
    position_mm : (B, A, 3) reference point in ``cam``, mm.
    direction : (B, A, 3) unit centerline tangent in ``cam``.
    attention : (B, n, n) machine attention ``M`` (eq. 2); each row sums to 1.
    """

    vis_logits: torch.Tensor
    position_mm: torch.Tensor
    direction: torch.Tensor
    attention: torch.Tensor

    @property
    def is_vis_prob(self) -> torch.Tensor:
        return torch.sigmoid(self.vis_logits[..., 0])

    @property
    def sub_vis_prob(self) -> torch.Tensor:
        return torch.sigmoid(self.vis_logits[..., 1])


def positional_encoding_2d(h: int, w: int, d: int, *, device=None,
                           dtype=torch.float32) -> torch.Tensor:
    """(h * w, d) fixed sinusoidal encoding: the first half of the channels encode the row,
    the second half the column, each as sin/cos pairs over ``d / 4`` frequencies."""
    quarter = d // 4
    freq = torch.exp(-math.log(10000.0) * torch.arange(quarter, device=device, dtype=dtype)
                     / max(quarter, 1))
    rows = torch.arange(h, device=device, dtype=dtype)[:, None] * freq  # (h, d/4)
    cols = torch.arange(w, device=device, dtype=dtype)[:, None] * freq  # (w, d/4)
    enc_r = torch.cat([rows.sin(), rows.cos()], dim=1)[:, None, :].expand(h, w, 2 * quarter)
    enc_c = torch.cat([cols.sin(), cols.cos()], dim=1)[None, :, :].expand(h, w, 2 * quarter)
    return torch.cat([enc_r, enc_c], dim=2).reshape(h * w, 4 * quarter)


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, d_out))


class AmaptModel(nn.Module):
    """The AMAPT network; see the module notes. Inputs from :func:`preprocess`.

    Shape
    -----
    input: (B, 3, H, W) float, ImageNet-normalised.
    output: :class:`AmaptOutput` with ``A = max_airways`` and ``n = ceil(H/32) * ceil(W/32)``.
    """

    def __init__(self, backbone: str = "resnet50", max_airways: int = 300, d_model: int = 256,
                 image_size: tuple[int, int] = (256, 256), head_hidden: int = 512) -> None:
        super().__init__()
        self.config = AmaptConfig(backbone=backbone, max_airways=max_airways, d_model=d_model,
                                  image_size=image_size, head_hidden=head_hidden)
        net = getattr(torchvision.models, backbone)(weights=None)
        self.backbone = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool,
                                      net.layer1, net.layer2, net.layer3, net.layer4)
        self.proj = nn.Conv2d(BACKBONES[backbone], d_model, kernel_size=1)
        self.f_q = nn.Linear(d_model, d_model)
        self.f_k = nn.Linear(d_model, d_model)
        self.f_v = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)
        self.vis_head = _mlp(d_model, head_hidden, max_airways * 2)
        self.geo_head = _mlp(d_model, head_hidden, max_airways * 6)

    @classmethod
    def from_config(cls, config: AmaptConfig) -> AmaptModel:
        return cls(**asdict(config))

    @property
    def max_airways(self) -> int:
        return self.config.max_airways

    def forward(self, images: torch.Tensor) -> AmaptOutput:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got shape {tuple(images.shape)}")
        feat = self.proj(self.backbone(images))  # (B, d, h, w)
        b, d, h, w = feat.shape
        tokens = feat.flatten(2).transpose(1, 2)  # (B, n, d), row-major over (h, w)
        tokens = tokens + positional_encoding_2d(h, w, d, device=feat.device, dtype=feat.dtype)
        q, k, v = self.f_q(tokens), self.f_k(tokens), self.f_v(tokens)  # eq. 1
        attention = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(d), dim=-1)  # eq. 2
        pooled = self.norm((attention @ v).mean(dim=1))  # eq. 5, then mean over the tokens
        a = self.config.max_airways
        vis_logits = self.vis_head(pooled).view(b, a, 2)
        geo = self.geo_head(pooled).view(b, a, 6)
        position_mm = geo[..., :3] * POSITION_UNIT_MM
        direction = F.normalize(geo[..., 3:], dim=-1, eps=1e-6)
        return AmaptOutput(vis_logits, position_mm, direction, attention)


def preprocess(images: ArrayLike, *, device: torch.device | str | None = None) -> torch.Tensor:
    """uint8 RGB images ``(H, W, 3)`` or ``(B, H, W, 3)`` to the network's input.

    Returns float32 ``(B, 3, H, W)``: ``(x / 255 - mean) / std`` with the ImageNet statistics,
    the usual input of a ResNet.
    """
    arr = np.asarray(images)
    if arr.dtype != np.uint8:
        raise TypeError(f"images must be uint8, got {arr.dtype}")
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"images must be (H, W, 3) or (B, H, W, 3), got shape {arr.shape}")
    x = torch.from_numpy(np.ascontiguousarray(arr)).to(device=device)
    x = x.permute(0, 3, 1, 2).to(torch.float32) / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


# --------------------------------------------------------------------------- files

def save_model(model: AmaptModel, path: str | os.PathLike, *, half: bool = False,
               trained_on: dict | None = None) -> Path:
    """Write the model's config (JSON) and weights (``state_dict``) to one file, atomically.

    ``half`` stores floating-point tensors as float16 (about half the size; :func:`load_model`
    restores float32). ``trained_on`` records the airway tree the network was trained on (a
    :func:`~app.pipeline.amapt.tree_match.tree_signature`): its airway ids name that tree's
    airways only (:func:`read_model_tree`). The file is a ``torch.save`` dictionary that
    :func:`torch.load` reads with ``weights_only=True``: ``format``, ``version``, ``config``
    (the JSON text), ``dtype``, ``state_dict`` and, when known, ``trained_on`` (JSON text).
    New weights have no int8 calibration: :func:`write_int8_calibration` adds one
    (``int8_calibration``, the observers' state of :mod:`app.pipeline.amapt.quantize`).
    """
    state = {}
    for name, t in model.state_dict().items():
        t = t.detach().to("cpu")
        state[name] = t.half() if half and t.is_floating_point() else t.clone()
    payload = {"format": _FORMAT, "version": _VERSION, "config": model.config.to_json(),
               "dtype": "float16" if half else "float32", "state_dict": state}
    if trained_on is not None:
        payload["trained_on"] = json.dumps(validate_signature(trained_on))
    buf = io.BytesIO()
    torch.save(payload, buf)
    return write_bytes_atomic(path, buf.getvalue())


def _read_payload(path: str | os.PathLike) -> tuple[Path, dict]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"model file not found: {p}")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise ModelFileError(f"{p}: not a readable model file ({type(exc).__name__}: {exc})"
                             ) from None
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise ModelFileError(f"{p}: not an AMAPT weights file (no format {_FORMAT!r})")
    if payload.get("version") != _VERSION:
        raise ModelFileError(f"{p}: unsupported version {payload.get('version')!r} "
                             f"(this build reads {_VERSION})")
    return p, payload


def read_model_config(path: str | os.PathLike) -> AmaptConfig:
    """The :class:`AmaptConfig` stored in a model file."""
    return _config_in(*_read_payload(path))


def _config_in(p: Path, payload: dict) -> AmaptConfig:
    try:
        return AmaptConfig.from_json(payload["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{p}: bad field 'config': {exc}") from None


def average_models(paths: list[str | os.PathLike], weights: list[float] | None = None
                   ) -> tuple[AmaptModel, dict | None]:
    """The weight average of saved models (a "model soup"): fine-tunes of one start, on other
    data or with other options, average into one network that is usually better than each
    (Wortsman et al., 2022); networks trained apart from different starts do not.

    All files must have the same config and training tree. ``weights`` (default equal) are
    normalised. Integer buffers (BatchNorm's batch counts) come from the first file. Returns
    the model (float32, eval mode) and the common ``trained_on`` signature (or None).
    """
    if len(paths) < 2:
        raise ValueError("averaging needs at least two model files")
    w = np.full(len(paths), 1.0) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(paths),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"weights must be {len(paths)} non-negative numbers, not all zero")
    w = w / w.sum()
    configs = [read_model_config(p) for p in paths]
    trees = [read_model_tree(p) for p in paths]
    for p, c, t in zip(paths[1:], configs[1:], trees[1:], strict=True):
        if c != configs[0]:
            raise ModelFileError(f"{p}: another network ({c}) than {paths[0]} ({configs[0]})")
        if t != trees[0]:
            raise ModelFileError(f"{p}: trained on another airway tree than {paths[0]}")
    models = [load_model(p) for p in paths]
    states = [m.state_dict() for m in models]
    avg = {}
    for name, t in states[0].items():
        avg[name] = (sum(float(wi) * st[name] for wi, st in zip(w, states, strict=True))
                     if t.is_floating_point() else t)
    models[0].load_state_dict(avg)
    return models[0].eval(), trees[0]


def read_int8_calibration(path: str | os.PathLike) -> dict[str, torch.Tensor] | None:
    """The backbone's int8 calibration stored in a model file
    (:func:`~app.pipeline.amapt.quantize.calibrate`), or None when it has none."""
    return _calibration_in(*_read_payload(path))


def _calibration_in(p: Path, payload: dict) -> dict[str, torch.Tensor] | None:
    state = payload.get("int8_calibration")
    if state is None:
        return None
    if not isinstance(state, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise ModelFileError(f"{p}: bad field 'int8_calibration'")
    return state


def write_int8_calibration(path: str | os.PathLike, state: dict[str, torch.Tensor],
                           out: str | os.PathLike | None = None) -> Path:
    """Store ``state`` as the int8 calibration of the model file ``path``, in place or into a
    copy ``out`` (atomically; the weights and the other fields are kept as they are)."""
    p, payload = _read_payload(path)
    payload["int8_calibration"] = {str(k): v.detach().to("cpu").clone()
                                   for k, v in state.items()}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return write_bytes_atomic(p if out is None else out, buf.getvalue())


def read_model_tree(path: str | os.PathLike) -> dict | None:
    """The signature (:func:`~app.pipeline.amapt.tree_match.tree_signature`) of the airway tree
    a model file was trained on, or None when the file does not say (older files)."""
    p, payload = _read_payload(path)
    text = payload.get("trained_on")
    if text is None:
        return None
    try:
        return validate_signature(json.loads(text))
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{p}: bad field 'trained_on': {exc}") from None


def weights_tree_mismatch(path: str | os.PathLike, tree: AirwayTree) -> str | None:
    """Why the weights in ``path`` do not name ``tree``'s airways
    (:func:`~app.pipeline.amapt.tree_match.match_tree`), or None when they do or record no
    tree."""
    trained = read_model_tree(path)
    return None if trained is None else match_tree(trained, tree)


def load_model(path: str | os.PathLike, *, device: torch.device | str = "cpu") -> AmaptModel:
    """Rebuild the model saved by :func:`save_model` (float32, eval mode, on ``device``)."""
    return load_model_and_calibration(path, device=device)[0]


def load_model_and_calibration(path: str | os.PathLike, *, device: torch.device | str = "cpu",
                               calibration: bool = True
                               ) -> tuple[AmaptModel, dict[str, torch.Tensor] | None]:
    """:func:`load_model` and, when ``calibration``, :func:`read_int8_calibration` (else None)
    from one read of the file."""
    p, payload = _read_payload(path)
    return _model_in(p, payload, device), _calibration_in(p, payload) if calibration else None


def _model_in(p: Path, payload: dict, device: torch.device | str) -> AmaptModel:
    config = _config_in(p, payload)
    model = AmaptModel.from_config(config)
    state = payload.get("state_dict")
    if not isinstance(state, dict):
        raise ModelFileError(f"{p}: missing field 'state_dict'")
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ModelFileError(f"{p}: weights do not fit the config {config}: "
                             f"missing {missing[:5]}, unexpected {unexpected[:5]}")
    for name, t in state.items():
        if tuple(t.shape) != tuple(own[name].shape):
            raise ModelFileError(f"{p}: weight {name!r} has shape {tuple(t.shape)}, the config "
                                 f"needs {tuple(own[name].shape)}")
    model.load_state_dict({n: t.to(own[n].dtype) for n, t in state.items()})
    return model.to(device).eval()
