"""Random smooth reshaping of a lumen scene (private to :mod:`.dataset`).

A network trained on frames of one mesh can learn that mesh's exact shape instead of the
airways' layout, and then fails on the patient, whose lumen is never exactly the segmented one.
Training frames can therefore be drawn from reshaped copies of the scene: the mesh *and* the
centerline tree go through the same smooth map, so every label stays consistent with the image.

The map is ``x' = c + S (x - c) + sum_k a_k sin(2 pi w_k . x + phi_k)``: an axis-aligned scale
``S`` about the scene's centre ``c`` and sinusoidal displacement modes of random direction,
wavelength and phase in two groups: long *bends* that curve and stretch whole airways, and short
*wall* modes that move the small bumps of a segmented surface (the patient's wall has other
bumps than the segmentation's). Tangents follow the map's Jacobian; radii the scale's geometric
mean. The amplitudes shrink until the Jacobian's determinant is at least ``min_jacobian`` on
the scene's points, so the map folds nothing there.

The reshaped mesh is then smoothed by a random number of Taubin passes
(:func:`app.pipeline.surface.smooth_surface`), from none (the segmentation's and the wall
modes' bumps as they are) to a smooth wall: the patient's wall has its own relief, and a network
that keys on the planned surface's voxel-scale relief (under the endoscope's light it shows as
rings along the trachea) loses the airway where the real wall is smoother.

Before any of that, a copy of the plan's mesh can be pushed out along its normals by a random
distance (``wall_offset_mm``, off by default; :func:`offset_surface`), to draw a lumen wider
than the segmented one (see :class:`ShapeConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.amapt._dataset_tubes import TubeConfig

__all__ = ["ModeGroup", "ShapeConfig", "SmoothReshape", "draw_reshape", "offset_surface",
           "reshape_tree"]

@dataclass(frozen=True)
class ModeGroup:
    """Sinusoidal displacement modes: ``modes`` of them, wavelengths log-uniform in
    ``wavelength_mm``, peak amplitudes equal, giving ``displacement_mm`` RMS together."""

    displacement_mm: float
    wavelength_mm: tuple[float, float]
    modes: int

    def __post_init__(self) -> None:
        if self.displacement_mm < 0 or self.modes < 0:
            raise ValueError("displacement_mm and modes must be >= 0")
        lo, hi = self.wavelength_mm
        if not 0 < lo <= hi:
            raise ValueError(f"wavelength_mm must be 0 < low <= high, got {self.wavelength_mm}")


@dataclass(frozen=True)
class ShapeConfig:
    """How training scenes are reshaped (lengths in mm).

    Attributes
    ----------
    enabled : bool
        Off: every frame shows the plan's own mesh.
    frames_per_shape : int
        Consecutive frames (``index // frames_per_shape``) share one reshaped scene; building
        its ray-casting structures costs about as much as rendering a few frames.
    scale : (float, float)
        Range of each axis's scale factor about the scene's centre (uniform).
    bends : ModeGroup
        Long modes (against the airways' diameters): they bend and stretch airways.
    wall : ModeGroup
        Short modes of a fraction of a millimetre: the wall's small bumps move (the planned
        surface lies within about 0.4 mm of the truth at 90 % of its vertices on the phantom).
    min_jacobian : float
        Smallest determinant of the map's Jacobian allowed on the scene's points.
    smoothing_iterations : (int, int)
        Range (inclusive, uniform) of Taubin passes applied to each reshaped mesh.
    smoothing_max_edge_mm : float
        The passes are for a segmentation's marching-cubes mesh (edges about a voxel long);
        a mesh whose median edge is longer than this has no voxel relief to soften, and
        hundreds of passes over its few long edges would shrink it, so it is left unsmoothed.
    tubes : TubeConfig
        The share of the copies that start from a tube model of the plan's tree instead of its
        mesh, and how those are drawn (:mod:`._dataset_tubes`).
    wall_offset_mm : (float, float)
        Range (uniform) of the distance a copy of the plan's mesh is pushed out along its
        normals before it is reshaped (one draw per copy; tube models have their own,
        ``tubes.wall_offset_mm``). Off by default: the plan's mesh is close to the true wall
        (on the default phantom a median 0.10-0.12 mm inside it in generations 0-4,
        :func:`~app.pipeline.metrics.surface_offset_mm`), and with 0-0.6 mm two fine-tunes
        scored lower on the plan's mesh and no higher on the true anatomy (see the README).
    """

    enabled: bool = True
    frames_per_shape: int = 128
    scale: tuple[float, float] = (0.95, 1.05)
    bends: ModeGroup = field(default_factory=lambda: ModeGroup(2.0, (30.0, 120.0), 6))
    wall: ModeGroup = field(default_factory=lambda: ModeGroup(0.4, (4.0, 12.0), 8))
    min_jacobian: float = 0.5
    smoothing_iterations: tuple[int, int] = (0, 300)
    smoothing_max_edge_mm: float = 2.0
    tubes: TubeConfig = field(default_factory=TubeConfig)
    wall_offset_mm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.frames_per_shape < 1:
            raise ValueError(f"frames_per_shape must be >= 1, got {self.frames_per_shape}")
        s_lo, s_hi = self.scale
        if not 0.5 <= s_lo <= s_hi <= 2.0:
            raise ValueError(f"scale must be 0.5 <= low <= high <= 2, got {self.scale}")
        if not 0 < self.min_jacobian < s_lo ** 3:
            raise ValueError(f"min_jacobian must be in (0, scale low^3), got {self.min_jacobian}")
        i_lo, i_hi = self.smoothing_iterations
        if not 0 <= i_lo <= i_hi:
            raise ValueError("smoothing_iterations must be 0 <= low <= high, got "
                             f"{self.smoothing_iterations}")
        o_lo, o_hi = self.wall_offset_mm
        if not 0 <= o_lo <= o_hi:
            raise ValueError(f"wall_offset_mm must be 0 <= low <= high, got {(o_lo, o_hi)}")
        if not self.smoothing_max_edge_mm > 0:
            raise ValueError("smoothing_max_edge_mm must be > 0, got "
                             f"{self.smoothing_max_edge_mm}")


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

    def jacobian(self, points: NDArray) -> NDArray[np.float64]:
        """(N, 3, 3) Jacobians at (N, 3) points."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cos = np.cos(2 * math.pi * p @ self.wave_vectors.T + self.phases)  # (N, K)
        rates = 2 * math.pi * self.wave_vectors  # (K, 3): d arg_k / dx
        jac = np.einsum("nk,ki,kj->nij", cos, self.amplitudes, rates)
        return jac + np.diag(self.scale)

    def min_jacobian(self, points: NDArray) -> float:
        """Smallest Jacobian determinant at (N, 3) points."""
        return float(np.linalg.det(self.jacobian(points)).min())

    @property
    def radius_factor(self) -> float:
        """How radii scale: the geometric mean of the axis scales."""
        return float(np.prod(self.scale) ** (1.0 / 3.0))


def _draw_modes(rng: np.random.Generator, group: ModeGroup
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    k = group.modes
    lo, hi = group.wavelength_mm
    wavelength = np.exp(rng.uniform(math.log(lo), math.log(hi), size=k))
    dirs = rng.normal(size=(k, 3))
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    amp = rng.normal(size=(k, 3))
    amp /= np.maximum(np.linalg.norm(amp, axis=1, keepdims=True), 1e-12)
    # a sine has mean square 1/2: k modes of peak a give an RMS of a * sqrt(k / 2)
    peak = group.displacement_mm / math.sqrt(k / 2) if k else 0.0
    return dirs / wavelength[:, None], amp * peak


def draw_reshape(rng: np.random.Generator, config: ShapeConfig, centre: NDArray,
                 points: NDArray | None = None) -> SmoothReshape:
    """A random map drawn from ``config`` about ``centre``; its modes shrink (by 0.7 at a
    time) until the Jacobian's determinant is at least ``config.min_jacobian`` at ``points``."""
    scale = rng.uniform(*config.scale, size=3)
    w1, a1 = _draw_modes(rng, config.bends)
    w2, a2 = _draw_modes(rng, config.wall)
    waves, amps = np.concatenate([w1, w2]), np.concatenate([a1, a2])
    phases = rng.uniform(0, 2 * math.pi, size=len(waves))
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    f = SmoothReshape(centre, scale, waves, amps, phases)
    if points is not None and len(waves):
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        while f.min_jacobian(p) < config.min_jacobian:
            f = SmoothReshape(centre, scale, waves, f.amplitudes * 0.7, phases)
    return f


def reshape_tree(tree: AirwayTree, f: SmoothReshape) -> AirwayTree:
    """The tree through ``f``: points mapped, tangents pushed and renormalised, radii scaled."""
    branches = []
    for b in tree.branches:
        t = f.push_vectors(b.points, b.tangents)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        branches.append(replace(b, points=f(b.points), tangents=t,
                                radii=np.asarray(b.radii) * f.radius_factor))
    return AirwayTree(tuple(branches))


def offset_surface(vertices: NDArray, faces: NDArray, tree: AirwayTree,
                   distance_mm: float) -> NDArray[np.float64]:
    """The vertices of a lumen mesh moved ``distance_mm`` outward along their normals (same
    faces; a negative distance moves them inward).

    Which way is out comes from the winding, taken as a whole: the vertex normals
    of a consistently wound mesh all point out or all in, and out is the way most of them point
    away from their nearest centerline point (one decision for the mesh, so a vertex whose
    nearest axis point lies in another airway, at a carina, still moves into the wall).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if distance_mm == 0 or not len(v):
        return v.copy()
    normals = trimesh.Trimesh(v, np.asarray(faces), process=False).vertex_normals
    axis = np.concatenate([b.points for b in tree.branches])
    _, nearest = cKDTree(axis).query(v)
    away = np.einsum("ij,ij->i", normals, v - axis[nearest])
    sign = 1.0 if np.median(away) >= 0 else -1.0
    return v + (sign * distance_mm) * normals
