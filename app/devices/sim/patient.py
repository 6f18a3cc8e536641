"""The simulated patient: where the anatomy lies in the tracker's frame, and how it breathes.

``em_T_ct`` is drawn per session (any rotation, translation up to ``max_translation_mm``) and
kept private: only :class:`~app.devices.sim.world.GroundTruth` hands it to metrics. Breathing
displaces the anatomy periodically, from nothing at the trachea's top to the full amplitude at
the deepest branches, mostly towards the feet and a little anteriorly (inspiration). An optional
static CT-to-body divergence (the patient on the table is not exactly the patient in the CT)
warps the anatomy smoothly by up to ``divergence_mm`` distally.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.devices.sim.anatomy import Anatomy

__all__ = ["BreathingConfig", "SimPatient"]


@dataclass(frozen=True)
class BreathingConfig:
    """Breathing motion; None values are drawn from the session's seed."""

    rate_hz: float | None = None  # drawn in [0.2, 0.3]
    amplitude_mm: float | None = None  # distal amplitude, drawn in [3, 5]
    enabled: bool = True


class SimPatient:
    """Hidden placement and breathing of the anatomy (see the module docstring)."""

    def __init__(self, anatomy: Anatomy, rng: np.random.Generator, *,
                 max_translation_mm: float = 100.0,
                 breathing: BreathingConfig | None = None,
                 divergence_mm: float = 0.0) -> None:
        self.anatomy = anatomy
        b = breathing or BreathingConfig()
        rot = Rotation.random(random_state=rng).as_matrix()
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        shift = direction * max_translation_mm * rng.uniform() ** (1 / 3)  # uniform in a ball
        self._em_T_ct = np.eye(4)
        self._em_T_ct[:3, :3] = rot
        self._em_T_ct[:3, 3] = shift
        self.rate_hz = b.rate_hz if b.rate_hz is not None else float(rng.uniform(0.2, 0.3))
        self.amplitude_mm = (b.amplitude_mm if b.amplitude_mm is not None
                             else float(rng.uniform(3.0, 5.0)))
        self.breathing = b.enabled
        self._phase = float(rng.uniform(0.0, 2 * np.pi))
        tree = anatomy.tree
        self._top = tree[0].points[0]
        depth = np.linalg.norm(tree.all_points() - self._top, axis=1).max()
        self._depth_mm = max(float(depth), 1.0)
        d = np.array([0.0, -0.35, -1.0])  # LPS: inferior and a little anterior
        self._dir = d / np.linalg.norm(d)
        # CT-to-body divergence: a static smooth warp (low-frequency waves, 80-200 mm long),
        # zero at the trachea's top and up to ``divergence_mm`` distally
        self.divergence_mm = float(divergence_mm)
        k = rng.normal(size=(3, 3))
        self._warp_k = k / np.linalg.norm(k, axis=1, keepdims=True) * (
            2 * np.pi / rng.uniform(80.0, 200.0, (3, 1)))
        self._warp_dir = rng.normal(size=(3, 3))
        self._warp_dir /= np.linalg.norm(self._warp_dir, axis=1, keepdims=True)
        self._warp_phase = rng.uniform(0, 2 * np.pi, 3)

    def displacement_ct(self, points_ct: NDArray, t_s: float) -> NDArray[np.float64]:
        """(N, 3) displacement (mm, ``ct`` axes) of anatomy points at time ``t_s``: breathing
        plus the static CT-to-body divergence."""
        p = np.asarray(points_ct, dtype=np.float64).reshape(-1, 3)
        scale = np.clip(np.linalg.norm(p - self._top, axis=1) / self._depth_mm, 0.0, 1.0)
        out = np.zeros_like(p)
        if self.breathing:
            cycle = 0.5 * (1.0 - np.cos(2 * np.pi * self.rate_hz * t_s + self._phase))
            out += (self.amplitude_mm * cycle * scale)[:, None] * self._dir
        if self.divergence_mm:
            waves = np.sin(p @ self._warp_k.T + self._warp_phase)  # (N, 3) in [-1, 1]
            out += (self.divergence_mm * scale / np.sqrt(3))[:, None] * (waves @ self._warp_dir)
        return out
