"""The simulated patient's true anatomy: the lumen's signed distance and surface (``ct`` mm).

For a phantom the lumen is exact (its round cones); for a real CT it is the planned surface
(signed distance by ray parity in open3d). Negative inside the lumen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.sdf import RoundCone, union_sdf

__all__ = ["Anatomy"]


@dataclass(frozen=True, eq=False)
class Anatomy:
    """Lumen surface and signed distance of the simulated patient (all in ``ct``, mm)."""

    mesh: trimesh.Trimesh
    tree: AirwayTree
    cones: tuple[RoundCone, ...] = ()

    def __post_init__(self) -> None:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(self.mesh.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(self.mesh.faces, dtype=np.uint32)))
        object.__setattr__(self, "_scene", scene)

    def sdf(self, points_ct: NDArray) -> NDArray[np.float64]:
        """Signed distance (mm, negative inside the lumen) at (N, 3) points."""
        p = np.asarray(points_ct, dtype=np.float64).reshape(-1, 3)
        if not self.cones:
            t = o3d.core.Tensor(p.astype(np.float32))
            return self._scene.compute_signed_distance(t).numpy().astype(np.float64)
        return union_sdf(p, list(self.cones))

    def gradient(self, points_ct: NDArray, h_mm: float = 0.05) -> NDArray[np.float64]:
        """(N, 3) unit outward normals of the distance field (central differences)."""
        p = np.asarray(points_ct, dtype=np.float64).reshape(-1, 3)
        g = np.zeros_like(p)
        for a in range(3):
            e = np.zeros(3)
            e[a] = h_mm
            g[:, a] = (self.sdf(p + e) - self.sdf(p - e)) / (2 * h_mm)
        n = np.linalg.norm(g, axis=1, keepdims=True)
        return np.divide(g, n, out=np.zeros_like(g), where=n > 0)

