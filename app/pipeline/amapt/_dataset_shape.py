"""Random smooth reshaping of a lumen scene (private to :mod:`.dataset`).

A network trained on frames of one mesh can learn that mesh's exact shape instead of the
airways' layout, and then fails on the patient, whose lumen is never exactly the segmented one.
Training frames can therefore be drawn from reshaped copies of the scene: the mesh *and* the
centerline tree go through the same smooth map, so every label stays consistent with the image.

The map is ``x' = c + S (x - c) + sum_k a_k sin(2 pi w_k . x + phi_k)``: an axis-aligned scale
``S`` about the scene's centre ``c`` and a few sinusoidal displacement modes of random direction,
wavelength and phase. Tangents follow the map's Jacobian; radii the scale's geometric mean. The
modes' amplitudes are capped so the Jacobian stays close to the identity (the map folds
nothing: a tube stays a tube and branches keep their order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree

__all__ = ["ShapeConfig", "SmoothReshape", "draw_reshape", "reshape_tree"]

#: Largest sum of the modes' peak strain (|a| * 2 pi / wavelength): the Jacobian's deviation from
#: ``S`` never exceeds it, so the map stays one-to-one with margin.
_MAX_STRAIN = 0.35


@dataclass(frozen=True)
class ShapeConfig:
    """How training scenes are reshaped (lengths in mm).

    Attributes
    ----------
    enabled : bool
        Off: every frame shows the plan's own mesh.
    frames_per_shape : int
        Consecutive frames (``index // frames_per_shape``) share one reshaped scene; building
        its ray-casting structures costs about as much as rendering a few dozen frames.
    displacement_mm : float
        Root-mean-square displacement of the modes together (before the strain cap).
    wavelength_mm : (float, float)
        Range of the modes' wavelengths (log-uniform): long against the airways' diameters,
        so the map bends and stretches airways rather than denting their walls.
    modes : int
    scale : (float, float)
        Range of each axis's scale factor about the scene's centre (uniform).
    """

    enabled: bool = True
    frames_per_shape: int = 64
    displacement_mm: float = 2.0
    wavelength_mm: tuple[float, float] = (30.0, 120.0)
    modes: int = 6
    scale: tuple[float, float] = (0.95, 1.05)

    def __post_init__(self) -> None:
        if self.frames_per_shape < 1:
            raise ValueError(f"frames_per_shape must be >= 1, got {self.frames_per_shape}")
        if self.displacement_mm < 0 or self.modes < 0:
            raise ValueError("displacement_mm and modes must be >= 0")
        lo, hi = self.wavelength_mm
        if not 0 < lo <= hi:
            raise ValueError(f"wavelength_mm must be 0 < low <= high, got {self.wavelength_mm}")
        s_lo, s_hi = self.scale
        if not 0.5 <= s_lo <= s_hi <= 2.0:
            raise ValueError(f"scale must be 0.5 <= low <= high <= 2, got {self.scale}")


@dataclass(frozen=True, eq=False)
class SmoothReshape:
    """The map ``x' = c + S (x - c) + sum_k a_k sin(2 pi w_k . x + phi_k)`` (LPS mm)."""

    centre: NDArray[np.float64]  # (3,)
    scale: NDArray[np.float64]  # (3,)
    wave_vectors: NDArray[np.float64]  # (K, 3), cycles per mm
    amplitudes: NDArray[np.float64]  # (K, 3), mm
    phases: NDArray[np.float64]  # (K,)

    def __call__(self, points: NDArray) -> NDArray[np.float64]:
        """Map (N, 3) points."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        arg = 2 * math.pi * p @ self.wave_vectors.T + self.phases  # (N, K)
        return self.centre + (p - self.centre) * self.scale + np.sin(arg) @ self.amplitudes

    def push_vectors(self, points: NDArray, vectors: NDArray) -> NDArray[np.float64]:
        """The Jacobian at (N, 3) ``points`` applied to (N, 3) ``vectors``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        v = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
        arg = 2 * math.pi * p @ self.wave_vectors.T + self.phases
        rate = 2 * math.pi * (v @ self.wave_vectors.T) * np.cos(arg)  # (N, K)
        return v * self.scale + rate @ self.amplitudes

    @property
    def radius_factor(self) -> float:
        """How radii scale: the geometric mean of the axis scales."""
        return float(np.prod(self.scale) ** (1.0 / 3.0))


def draw_reshape(rng: np.random.Generator, config: ShapeConfig,
                 centre: NDArray) -> SmoothReshape:
    """A random map drawn from ``config`` about ``centre`` (identity when disabled)."""
    k = config.modes if config.enabled else 0
    scale = (rng.uniform(*config.scale, size=3) if config.enabled else np.ones(3))
    lo, hi = config.wavelength_mm
    wavelength = np.exp(rng.uniform(math.log(lo), math.log(hi), size=k))
    dirs = rng.normal(size=(k, 3))
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    amp_dirs = rng.normal(size=(k, 3))
    amp_dirs /= np.maximum(np.linalg.norm(amp_dirs, axis=1, keepdims=True), 1e-12)
    # each mode's sine has mean square 1/2: k modes of peak a give an RMS of a * sqrt(k / 2)
    peak = config.displacement_mm / math.sqrt(k / 2) if k else 0.0
    amplitudes = amp_dirs * peak
    strain = float(np.sum(peak * 2 * math.pi / wavelength)) if k else 0.0
    if strain > _MAX_STRAIN:
        amplitudes *= _MAX_STRAIN / strain
    return SmoothReshape(np.asarray(centre, dtype=np.float64).reshape(3), scale,
                         dirs / wavelength[:, None] if k else np.zeros((0, 3)), amplitudes,
                         rng.uniform(0, 2 * math.pi, size=k))


def reshape_tree(tree: AirwayTree, f: SmoothReshape) -> AirwayTree:
    """The tree through ``f``: points mapped, tangents pushed and renormalised, radii scaled."""
    branches = []
    for b in tree.branches:
        t = f.push_vectors(b.points, b.tangents)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        branches.append(replace(b, points=f(b.points), tangents=t,
                                radii=np.asarray(b.radii) * f.radius_factor))
    return AirwayTree(tuple(branches))
