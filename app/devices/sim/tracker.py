"""The simulated EM tracker: samples at 20 Hz with noise, dropouts, outliers and distortion.

A sample is the true pose of the sensor in the field generator's frame, ``em_T_ct`` applied to
the tip's pose displaced by breathing, then corrupted:

- noise: Gaussian, ``noise_mm`` per axis in position and ``noise_rad`` per axis of a small
  rotation vector;
- field distortion: a smooth position-dependent offset (``distortion_per_m`` mm of error per
  metre from the field generator's centre), reported as lower quality;
- dropouts: a sample is missing with probability ``dropout_probability`` (in bursts of
  ``dropout_burst`` samples), flagged invalid (never a NaN pose);
- outliers: with probability ``outlier_probability`` a sample jumps by ``outlier_mm``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.devices.base import TrackerSample, TrackerStatus

__all__ = ["EmNoiseConfig", "SimEmTrackerCore"]


@dataclass(frozen=True)
class EmNoiseConfig:
    rate_hz: float = 20.0
    noise_mm: float = 0.5
    noise_rad: float = float(np.radians(0.5))
    dropout_probability: float = 0.0
    dropout_burst: int = 3
    outlier_probability: float = 0.0
    outlier_mm: float = 15.0
    distortion_per_m: float = 0.0


class SimEmTrackerCore:
    """Makes samples from true poses (private to the simulator)."""

    def __init__(self, rng: np.random.Generator, config: EmNoiseConfig | None = None) -> None:
        self.config = config or EmNoiseConfig()
        self._rng = rng
        self._drop_left = 0
        # a fixed random direction field for the distortion
        self._distortion = rng.normal(size=(3, 3))

    def sample(self, t_s: float, em_T_tip_true: NDArray) -> TrackerSample:
        c = self.config
        rng = self._rng
        if self._drop_left > 0:
            self._drop_left -= 1
            return TrackerSample(t_s, None, False, TrackerStatus.MISSING, 0.0)
        if c.dropout_probability > 0 and rng.uniform() < c.dropout_probability:
            self._drop_left = max(c.dropout_burst - 1, 0)
            return TrackerSample(t_s, None, False, TrackerStatus.MISSING, 0.0)
        m = np.array(em_T_tip_true, dtype=np.float64)
        quality = 1.0
        if c.distortion_per_m > 0:
            p_m = m[:3, 3] / 1000.0
            offset = c.distortion_per_m * (self._distortion @ p_m)
            m[:3, 3] += offset
            quality = float(np.clip(1.0 - np.linalg.norm(offset) / 5.0, 0.0, 1.0))
        m[:3, 3] += rng.normal(0.0, c.noise_mm, 3)
        rot = Rotation.from_rotvec(rng.normal(0.0, c.noise_rad, 3)).as_matrix()
        m[:3, :3] = m[:3, :3] @ rot
        if c.outlier_probability > 0 and rng.uniform() < c.outlier_probability:
            jump = rng.normal(size=3)
            m[:3, 3] += c.outlier_mm * jump / np.linalg.norm(jump)
        status = TrackerStatus.OK if quality > 0.8 else TrackerStatus.DISTORTED
        return TrackerSample(t_s, m, True, status, quality)
