"""Live AMAPT inference: one endoscope frame -> :class:`AirwayPrediction` (paper section II-A).

:class:`AmaptPredictor` satisfies :class:`app.pipeline.perception.Perceiver`: per frame, the
probability that each airway id is visible (isVis) and that its bifurcation is (subVis), its
reference point in the camera frame ``cam`` (OpenCV, mm) and the unit centerline direction
there. :func:`pitch_yaw_to` gives the steering angles toward one airway's reference point, and
:func:`attention_overlay` the picture of where the network looked (paper Fig. 4b).

Speed. The frame is resized to the model's ``image_size`` (the field of view is unchanged, so
the outputs in ``cam`` are too) and run under :func:`torch.inference_mode`. On the CPU the
network runs channels-last (NHWC), which gives the same outputs about 15 % faster, and, when the
model file carries an int8 calibration (``spreg calibrate``; ``spreg train`` adds one), its
ResNet backbone runs in 8-bit integers (:mod:`app.pipeline.amapt.quantize`): 1.5-4 times faster
than float32 on this project's 2-core machines (AVX2 and AVX-512 VNNI hosts), with F1 within
0.003 and errors within 0.03 mm (``bench/amapt.py --precision int8 float32``). ``precision``
chooses: ``"auto"`` (int8 when it can), ``"int8"`` or ``"float32"``. ``num_threads`` sets
torch's intra-op threads, which is a process-wide setting.

Roll views (test-time augmentation). The camera's roll is arbitrary (the training poses draw
it uniformly), so the same scene rolled by a quarter turn is another valid input whose answer,
turned back, estimates the same labels. With ``roll_views=4`` each frame is run as one batch
of its four quarter turns (``np.rot90``: exact on the square input, whose principal point is
its centre); the probabilities are averaged, and so are the points and directions after each
is turned back into the frame's ``cam``. The views' errors are partly independent, so their
mean is better than any one of them: on the 1,000 benchmark frames the nineteenth model scores
0.862 isVis F1, 0.817 subVis F1, 2.70 mm and 6.8 deg alone and 0.889, 0.835, 2.14 mm and
5.5 deg with four views (``bench/amapt.py --roll-views``), at about three times the time of
one (int8: 25 against 76 frames/s on 2 cores of an AVX2 host).
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from app.pipeline.amapt.model import AmaptOutput, load_model_and_calibration, preprocess
from app.pipeline.amapt.quantize import CalibrationError, int8_backbone
from app.pipeline.perception import AirwayPrediction, steering_angles

__all__ = [
    "AmaptPrediction",
    "AmaptPredictor",
    "attention_overlay",
    "default_model_path",
    "pitch_yaw_to",
    "quarter_turns",
    "token_attention_map",
    "unturn_camera_vectors",
]

#: The shipped weights, relative to the repository root.
DEFAULT_MODEL = Path("data") / "amapt_default.pt"


def default_model_path() -> Path | None:
    """``data/amapt_default.pt`` of this repository, or None when it is not there."""
    path = Path(__file__).resolve().parents[3] / DEFAULT_MODEL
    return path if path.is_file() else None


@dataclass(frozen=True, eq=False)
class AmaptPrediction(AirwayPrediction):
    """An :class:`AirwayPrediction` with the network's attention.

    attention_hw : (h, w) float32, the attention the image's token cells receive (the mean of
        the machine attention ``M``'s rows, eq. 2); sums to 1.
    """

    attention_hw: NDArray[np.float32] | None = None


#: Precisions :class:`AmaptPredictor` runs the backbone in.
PRECISIONS = ("auto", "int8", "float32")

#: Numbers of roll views :class:`AmaptPredictor` takes: the frame alone, it and its half
#: turn, or its four quarter turns.
ROLL_VIEWS = (1, 2, 4)


def _turns(views: int) -> tuple[int, ...]:
    if views not in ROLL_VIEWS:
        raise ValueError(f"roll_views must be one of {ROLL_VIEWS}, got {views}")
    return (0, 2) if views == 2 else tuple(range(views))


def quarter_turns(image: NDArray, views: int) -> NDArray:
    """(V, H, W, C) the square ``image`` (H, W, C) turned by each view's quarter turns
    (``np.rot90`` on the first two axes: 0, 2 for two views; 0, 1, 2, 3 for four)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[0] != img.shape[1]:
        raise ValueError(f"roll views need a square (H, W, C) image, got shape {img.shape}")
    return np.stack([np.rot90(img, k, axes=(0, 1)) for k in _turns(views)])


def unturn_camera_vectors(vectors: NDArray, views: int) -> NDArray:
    """(V, ..., 3) vectors in the ``cam`` frames of the views of :func:`quarter_turns`, back in
    the unturned frame's ``cam``.

    ``np.rot90`` once (counter-clockwise on the screen) shows the point ``(x, y, z)`` of
    ``cam`` (x right, y down, z forward) at ``(y, -x, z)``; each quarter turn is undone by
    ``(x', y') -> (-y', x')``.
    """
    vec = np.array(vectors, dtype=np.float64, copy=True)
    turns = _turns(views)
    if vec.shape[0] != len(turns) or vec.shape[-1] != 3:
        raise ValueError(f"expected ({len(turns)}, ..., 3) vectors, got shape {vec.shape}")
    for i, k in enumerate(turns):
        x, y = vec[i, ..., 0].copy(), vec[i, ..., 1].copy()
        c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k]  # cos, sin of k quarter turns
        vec[i, ..., 0] = c * x - s * y
        vec[i, ..., 1] = s * x + c * y
    return vec


def token_attention_map(output: AmaptOutput, index: int = 0) -> NDArray[np.float32]:
    """(h, w) attention received by each token of image ``index``: the column means of ``M``.

    The grid is the model's at the input size: ``h = ceil(H / 32)``, ``w = ceil(W / 32)``; the
    size of the input is read from the token count and the input's aspect (square inputs:
    ``h = w = sqrt(n)``), or from ``output.attention``'s shape when not square.
    """
    m = output.attention[index].float()
    received = m.mean(dim=0).cpu().numpy()
    n = received.size
    side = int(round(n ** 0.5))
    if side * side != n:
        raise ValueError(f"attention over {n} tokens is not a square grid; reshape it yourself")
    return received.reshape(side, side).astype(np.float32)


class AmaptPredictor:
    """Runs a saved AMAPT model on camera frames (see the module notes).

    Parameters
    ----------
    model_path : path of a file written by :func:`~app.pipeline.amapt.model.save_model`.
    device : "cpu" (default) or a CUDA device.
    threshold : isVis / subVis probability counted as visible (:meth:`visible_ids`).
    num_threads : torch intra-op threads (default: all CPU cores); None leaves it alone on GPU.
    airways : the plan's airway count (its ids are 0..airways-1): the network has outputs for
        every id up to its ``max_airways``, but those the plan has not are never trained (their
        labels do not exist) and say nothing, so they are reported invisible. None: all.
    roll_views : 1, 2 or 4 quarter-turned views of each frame averaged (see the module notes);
        needs a square network input.
    precision : "auto" (default): the backbone in int8 when the file has an int8 calibration
        and the device is the CPU, else float32; "int8": int8 or an error; "float32": never
        int8. The one in use is :attr:`precision` (see the module notes).
    """

    def __init__(self, model_path: str | os.PathLike, device: str | torch.device = "cpu",
                 threshold: float = 0.5, num_threads: int | None = None,
                 airways: int | None = None, roll_views: int = 1,
                 precision: str = "auto") -> None:
        _turns(roll_views)
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        if airways is not None and airways < 1:
            raise ValueError(f"airways must be >= 1, got {airways}")
        self.device = torch.device(device)
        if self.device.type == "cpu":
            torch.set_num_threads(int(num_threads or os.cpu_count() or 1))
        elif num_threads:
            torch.set_num_threads(int(num_threads))
        self.model, calibration = load_model_and_calibration(
            model_path, device=self.device, calibration=precision != "float32")
        self.model_path = Path(model_path)
        # NHWC on the CPU: the same outputs, about 15 % faster here (oneDNN's convolutions)
        self._memory_format = (torch.channels_last if self.device.type == "cpu"
                               else torch.contiguous_format)
        self.model = self.model.to(memory_format=self._memory_format)
        self.precision = self._backbone_precision(precision, calibration)
        self.threshold = float(threshold)
        self.airways = None if airways is None else min(int(airways), self.model.max_airways)
        h, w = self.model.config.image_size
        if roll_views > 1 and h != w:
            raise ValueError(f"roll views need a square network input, this one is {h} x {w}")
        self.roll_views = int(roll_views)
        self.last_output: AmaptOutput | None = None

    def _backbone_precision(self, wanted: str, state: dict | None) -> str:
        """Put the int8 backbone (calibration ``state``) in when ``wanted`` allows it; returns
        the precision in use."""
        if wanted == "float32":
            return "float32"
        if wanted == "auto" and (state is None or self.device.type != "cpu"):
            return "float32"
        if self.device.type != "cpu":
            raise ValueError(f"int8 inference runs on the CPU, not on {self.device}")
        if state is None:
            raise ValueError(f"{self.model_path} has no int8 calibration: add one with "
                             "'spreg calibrate MODEL DATASET'")
        try:
            self.model.backbone = int8_backbone(self.model.backbone, state, self.image_size)
        except (CalibrationError, RuntimeError) as exc:
            if wanted == "int8":
                raise
            warnings.warn(f"{self.model_path}: int8 inference unavailable ({exc}); running "
                          "float32", RuntimeWarning, stacklevel=3)
            return "float32"
        return "int8"

    def describe(self) -> dict:
        """What this predictor runs, for a session's metadata: the weights (file name and
        SHA-256), the network, its input size, the backbone's precision, the roll views and
        the decision threshold."""
        with open(self.model_path, "rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
        cfg = self.model.config
        return {"kind": "amapt", "model": self.model_path.name, "model_sha256": digest,
                "backbone": cfg.backbone, "image_size": list(cfg.image_size),
                "precision": self.precision, "roll_views": self.roll_views,
                "threshold": self.threshold}

    @classmethod
    def default(cls, **kwargs) -> AmaptPredictor:
        """The predictor of the shipped weights (``data/amapt_default.pt``)."""
        path = default_model_path()
        if path is None:
            raise FileNotFoundError(
                f"no shipped AMAPT weights at {DEFAULT_MODEL} in the repository: train a model "
                "('spreg dataset', then 'spreg train') and pass its model.pt")
        return cls(path, **kwargs)

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) the network runs at."""
        return self.model.config.image_size

    def _input(self, image: NDArray[np.uint8]) -> torch.Tensor:
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"image must be (H, W, 3) uint8, got {img.dtype} {img.shape}")
        h, w = self.image_size
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        if self.roll_views > 1:
            img = quarter_turns(img, self.roll_views)
        return preprocess(img, device=self.device).contiguous(memory_format=self._memory_format)

    def forward(self, image: NDArray[np.uint8]) -> AmaptOutput:
        """The raw network output for one (H, W, 3) uint8 RGB frame: a batch of one, or of
        its ``roll_views`` turned views (the unturned frame first), each in its own ``cam``."""
        with torch.inference_mode():
            out = self.model(self._input(image))
        self.last_output = out
        return out

    def predict(self, image: NDArray[np.uint8], t_s: float, frame_index: int) -> AmaptPrediction:
        """The :class:`~app.pipeline.perception.Perceiver` call: one frame's prediction (the
        mean over the roll views; the attention is the unturned frame's)."""
        out = self.forward(image)
        p_vis = out.is_vis_prob.double().cpu().numpy().mean(axis=0)
        p_sub = out.sub_vis_prob.double().cpu().numpy().mean(axis=0)
        pos = out.position_mm.double().cpu().numpy()
        direc = out.direction.double().cpu().numpy()
        if self.roll_views > 1:
            pos = unturn_camera_vectors(pos, self.roll_views)
            direc = unturn_camera_vectors(direc, self.roll_views)
        pos = pos.mean(axis=0)
        mean_dir = direc.mean(axis=0)
        norm = np.linalg.norm(mean_dir, axis=-1, keepdims=True)
        # views that cancel out leave no direction: keep the unturned frame's own
        direc = np.where(norm > 1e-6, mean_dir / np.maximum(norm, 1e-6), direc[0])
        if self.airways is not None:  # ids the plan has not: no label ever trained them
            p_vis[self.airways:] = 0.0
            p_sub[self.airways:] = 0.0
        return AmaptPrediction(
            t_s=float(t_s), frame_index=int(frame_index),
            p_visible=p_vis, p_sub_visible=p_sub,
            reference_cam_mm=pos, direction_cam=direc,
            attention_hw=token_attention_map(out))

    def visible_ids(self, prediction: AirwayPrediction) -> list[int]:
        """Airway ids predicted visible at this predictor's threshold."""
        return prediction.visible_ids(self.threshold)


def pitch_yaw_to(prediction: AirwayPrediction, airway_id: int) -> tuple[float, float]:
    """Pitch and yaw (radians) that turn the camera toward ``airway_id``'s reference point
    (:func:`~app.pipeline.perception.steering_angles`); raises ``ValueError`` for an id the
    prediction does not cover (whether it is visible is the caller's decision)."""
    a = len(prediction.p_visible)
    if not 0 <= int(airway_id) < a:
        raise ValueError(f"airway_id must be in 0..{a - 1}, got {airway_id}")
    return steering_angles(prediction.reference_cam_mm[int(airway_id)])


def attention_overlay(image: NDArray[np.uint8],
                      attention: AmaptPrediction | AmaptOutput | NDArray, *,
                      alpha: float = 0.45) -> NDArray[np.uint8]:
    """The frame with the network's attention blended over it as a heat map (Fig. 4b).

    ``attention`` is an :class:`AmaptPrediction`, an :class:`AmaptOutput` (image 0) or an
    (h, w) token map. The map is scaled to [0, 1] by its maximum, resized bilinearly to the
    frame, coloured (OpenCV's JET: blue low, red high) and mixed in with weight ``alpha``.
    Returns (H, W, 3) uint8 RGB, the frame's size.
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.dtype} {img.shape}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if isinstance(attention, AmaptOutput):
        grid = token_attention_map(attention)
    elif isinstance(attention, AmaptPrediction):
        if attention.attention_hw is None:
            raise ValueError("the prediction carries no attention map")
        grid = attention.attention_hw
    else:
        grid = np.asarray(attention, dtype=np.float32)
    if grid.ndim != 2:
        raise ValueError(f"attention map must be (h, w), got shape {grid.shape}")
    peak = float(grid.max())
    norm = grid / peak if peak > 0 else np.zeros_like(grid)
    h, w = img.shape[:2]
    heat = cv2.resize(norm.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    colour = cv2.applyColorMap(np.clip(heat * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)
    colour = cv2.cvtColor(colour, cv2.COLOR_BGR2RGB)
    mixed = (1.0 - alpha) * img.astype(np.float32) + alpha * colour.astype(np.float32)
    return np.clip(np.rint(mixed), 0, 255).astype(np.uint8)
