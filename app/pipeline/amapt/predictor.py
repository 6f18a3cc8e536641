"""Live AMAPT inference: one endoscope frame -> :class:`AirwayPrediction` (paper section II-A).

:class:`AmaptPredictor` satisfies :class:`app.pipeline.perception.Perceiver`: per frame, the
probability that each airway id is visible (isVis) and that its bifurcation is (subVis), its
reference point in the camera frame ``cam`` (OpenCV, mm) and the unit centerline direction
there. :func:`pitch_yaw_to` gives the steering angles toward one airway's reference point, and
:func:`attention_overlay` the picture of where the network looked (paper Fig. 4b).

Speed. The frame is resized to the model's ``image_size`` (the field of view is unchanged, so
the outputs in ``cam`` are too) and run under :func:`torch.inference_mode`. With the default
network (resnet18 at 160 x 160 px) one frame takes about 20 ms on 2 CPU cores: 50 frames/s,
measured by ``bench/amapt.py``. ``num_threads`` sets torch's intra-op threads, which is a
process-wide setting.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from app.pipeline.amapt.model import AmaptOutput, load_model, preprocess
from app.pipeline.perception import AirwayPrediction, steering_angles

__all__ = [
    "AmaptPrediction",
    "AmaptPredictor",
    "attention_overlay",
    "default_model_path",
    "pitch_yaw_to",
    "token_attention_map",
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
    """

    def __init__(self, model_path: str | os.PathLike, device: str | torch.device = "cpu",
                 threshold: float = 0.5, num_threads: int | None = None,
                 airways: int | None = None) -> None:
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        if airways is not None and airways < 1:
            raise ValueError(f"airways must be >= 1, got {airways}")
        self.device = torch.device(device)
        if self.device.type == "cpu":
            torch.set_num_threads(int(num_threads or os.cpu_count() or 1))
        elif num_threads:
            torch.set_num_threads(int(num_threads))
        self.model = load_model(model_path, device=self.device)
        self.model_path = Path(model_path)
        self.threshold = float(threshold)
        self.airways = None if airways is None else min(int(airways), self.model.max_airways)
        self.last_output: AmaptOutput | None = None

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
        return preprocess(img, device=self.device)

    def forward(self, image: NDArray[np.uint8]) -> AmaptOutput:
        """The raw network output for one (H, W, 3) uint8 RGB frame (batch of one)."""
        with torch.inference_mode():
            out = self.model(self._input(image))
        self.last_output = out
        return out

    def predict(self, image: NDArray[np.uint8], t_s: float, frame_index: int) -> AmaptPrediction:
        """The :class:`~app.pipeline.perception.Perceiver` call: one frame's prediction."""
        out = self.forward(image)
        p_vis = out.is_vis_prob[0].double().cpu().numpy()
        p_sub = out.sub_vis_prob[0].double().cpu().numpy()
        if self.airways is not None:  # ids the plan has not: no label ever trained them
            p_vis[self.airways:] = 0.0
            p_sub[self.airways:] = 0.0
        return AmaptPrediction(
            t_s=float(t_s), frame_index=int(frame_index),
            p_visible=p_vis, p_sub_visible=p_sub,
            reference_cam_mm=out.position_mm[0].double().cpu().numpy(),
            direction_cam=out.direction[0].double().cpu().numpy(),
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
