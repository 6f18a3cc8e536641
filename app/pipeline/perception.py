"""What the traversal needs to know from one endoscope frame, whoever computes it.

The AMAPT predictor (:mod:`app.pipeline.amapt.predictor`) and the simulator's oracle (which
reads the true geometry, for the upper-bound benchmark only) both produce an
:class:`AirwayPrediction`; the controller (:mod:`app.pipeline.traversal`) consumes it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["AirwayPrediction", "Perceiver", "PredictionSmoother", "describe_perceiver",
           "steering_angles"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class AirwayPrediction:
    """Per airway id (A = the network's ``max_airways``) for one frame.

    Attributes
    ----------
    t_s : float
        Timestamp of the frame the prediction was made from (the camera's clock).
    frame_index : int
    p_visible : (A,) float
        Probability that the airway is visible (isVis).
    p_sub_visible : (A,) float
        Probability that its distal bifurcation is visible (subVis).
    reference_cam_mm : (A, 3) float
        The furthest visible centerline point of the airway in the ``cam`` frame (OpenCV:
        +z forward, +x right, +y down), mm.
    direction_cam : (A, 3) float
        The unit centerline tangent there (distal), ``cam`` frame.
    """

    t_s: float
    frame_index: int
    p_visible: NDArray[np.float64]
    p_sub_visible: NDArray[np.float64]
    reference_cam_mm: NDArray[np.float64]
    direction_cam: NDArray[np.float64]

    def __post_init__(self) -> None:
        """Non-finite values (a network's NaN) never reach the controller: a non-finite
        probability reads 0, and an airway with a non-finite reference point or direction
        reads not visible, its point and direction zero and +z."""
        p, sub = np.asarray(self.p_visible, float), np.asarray(self.p_sub_visible, float)
        ref, d = np.asarray(self.reference_cam_mm, float), np.asarray(self.direction_cam, float)
        if p.ndim != 1 or sub.shape != p.shape or ref.shape != (len(p), 3) \
                or d.shape != ref.shape:
            return  # not per-airway arrays: left as they are for the consumer to refuse
        bad = ~(np.all(np.isfinite(ref), axis=1) & np.all(np.isfinite(d), axis=1))
        if not (bad.any() or not np.all(np.isfinite(p)) or not np.all(np.isfinite(sub))):
            return
        logger.warning("frame %s: non-finite prediction for airway(s) %s; read as not visible",
                       self.frame_index, np.flatnonzero(bad | ~np.isfinite(p)).tolist()[:10])
        p = np.where(np.isfinite(p) & ~bad, p, 0.0)
        sub = np.where(np.isfinite(sub) & ~bad, sub, 0.0)
        ref = np.where(bad[:, None], 0.0, ref)
        d = np.where(bad[:, None], np.array([0.0, 0.0, 1.0]), d)
        for name, value in (("p_visible", p), ("p_sub_visible", sub),
                            ("reference_cam_mm", ref), ("direction_cam", d)):
            object.__setattr__(self, name, value)

    def visible(self, airway_id: int, threshold: float = 0.5) -> bool:
        return 0 <= airway_id < len(self.p_visible) and self.p_visible[airway_id] >= threshold

    def sub_visible(self, airway_id: int, threshold: float = 0.5) -> bool:
        return 0 <= airway_id < len(self.p_sub_visible) and \
            self.p_sub_visible[airway_id] >= threshold

    def visible_ids(self, threshold: float = 0.5) -> list[int]:
        return [int(i) for i in np.flatnonzero(self.p_visible >= threshold)]


@runtime_checkable
class Perceiver(Protocol):
    """Turns a camera frame into an :class:`AirwayPrediction`."""

    def predict(self, image: NDArray[np.uint8], t_s: float, frame_index: int
                ) -> AirwayPrediction: ...


def describe_perceiver(perceiver: Perceiver) -> dict:
    """A JSON-able description of ``perceiver`` for a session's metadata: its own
    ``describe()`` when it has one (the AMAPT predictor: weights, precision, roll views),
    else its class name."""
    describe = getattr(perceiver, "describe", None)
    if callable(describe):
        return dict(describe())
    return {"kind": type(perceiver).__name__}


def steering_angles(reference_cam_mm: NDArray) -> tuple[float, float]:
    """Pitch and yaw errors (radians) that turn the camera's +z toward a point in ``cam``.

    With the tip frame ``R_x(pitch) R_y(yaw)`` (the robot's bending convention), yaw turns +z
    toward +x and a positive pitch turns it toward -y, so a point right of centre needs
    ``+atan2(x, z)`` yaw and a point below centre ``-atan2(y, z)`` pitch.
    """
    x, y, z = (float(v) for v in reference_cam_mm)
    return -math.atan2(y, max(z, 1e-6)), math.atan2(x, max(z, 1e-6))


class PredictionSmoother:
    """Exponential smoothing of per-airway predictions over consecutive frames.

    A network's per-frame outputs flicker (an airway at the edge of view, a reference point
    jumping along a branch); the controller should react to what persists. With weight
    ``alpha`` on the new frame: probabilities are averaged; a reference point and direction
    are averaged while the airway was and is visible (``threshold``), taken as they are when
    it appears, and held (not faded toward zero) while it is dropping out. A gap longer than
    ``max_gap_s`` between frames starts afresh. ``alpha = 1`` passes predictions through.
    """

    def __init__(self, alpha: float = 0.6, *, threshold: float = 0.5,
                 max_gap_s: float = 0.5) -> None:
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {alpha}")
        self.alpha, self.threshold, self.max_gap_s = float(alpha), float(threshold), max_gap_s
        self._last: AirwayPrediction | None = None

    def reset(self) -> None:
        self._last = None

    def __call__(self, pred: AirwayPrediction) -> AirwayPrediction:
        last = self._last
        if self.alpha == 1.0 or last is None or not (0 <= pred.t_s - last.t_s <= self.max_gap_s) \
                or last.p_visible.shape != pred.p_visible.shape:
            self._last = pred
            return pred
        a = self.alpha
        p = a * pred.p_visible + (1 - a) * last.p_visible
        sub = a * pred.p_sub_visible + (1 - a) * last.p_sub_visible
        now = pred.p_visible >= self.threshold
        before = last.p_visible >= self.threshold
        both = (now & before)[:, None]
        ref = np.where(both, a * pred.reference_cam_mm + (1 - a) * last.reference_cam_mm,
                       np.where(now[:, None], pred.reference_cam_mm, last.reference_cam_mm))
        d = np.where(both, a * pred.direction_cam + (1 - a) * last.direction_cam,
                     np.where(now[:, None], pred.direction_cam, last.direction_cam))
        n = np.linalg.norm(d, axis=1, keepdims=True)
        d = np.where(n > 1e-9, d / np.maximum(n, 1e-9), d)
        out = AirwayPrediction(pred.t_s, pred.frame_index, p, sub, ref, d)
        self._last = out
        return out
