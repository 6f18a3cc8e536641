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
from app.pipeline.sdf import RoundCone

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
        if self.cones:
            a = np.array([c.a for c in self.cones], dtype=np.float64)
            b = np.array([c.b for c in self.cones], dtype=np.float64)
            r1 = np.array([c.r_a for c in self.cones], dtype=np.float64)
            r2 = np.array([c.r_b for c in self.cones], dtype=np.float64)
            object.__setattr__(self, "_cone_arrays", (a, b, r1, r2))

    def sdf(self, points_ct: NDArray) -> NDArray[np.float64]:
        """Signed distance (mm, negative inside the lumen) at (N, 3) points."""
        p = np.asarray(points_ct, dtype=np.float64).reshape(-1, 3)
        if not self.cones:
            t = o3d.core.Tensor(p.astype(np.float32))
            return self._scene.compute_signed_distance(t).numpy().astype(np.float64)
        out = np.empty(len(p))
        for start in range(0, len(p), 2048):  # all cones at once, points in chunks
            out[start:start + 2048] = _cones_sdf(p[start:start + 2048], *self._cone_arrays)
        return out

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


def _cones_sdf(p: NDArray, a: NDArray, b: NDArray, r1: NDArray, r2: NDArray) -> NDArray:
    """min over cones of the exact round-cone distance, for (N, 3) points and C cones.

    The same closed form as :func:`app.pipeline.sdf.round_cone_sdf`, broadcast over (N, C);
    cones whose end spheres contain each other reduce to the larger sphere.
    """
    ba = b - a  # (C, 3)
    l2 = np.einsum("ij,ij->i", ba, ba)  # (C,)
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / np.maximum(l2, 1e-12)
    pa = p[:, None, :] - a[None]  # (N, C, 3)
    y = np.einsum("ncj,cj->nc", pa, ba)
    z = y - l2
    xv = pa * l2[None, :, None] - y[..., None] * ba[None]
    x2 = np.einsum("ncj,ncj->nc", xv, xv)
    y2 = y * y * l2
    z2 = z * z * l2
    k = np.sign(rr) * rr * rr * x2
    far_end = np.sign(z) * a2 * z2 > k
    near_end = np.sign(y) * a2 * y2 < k
    side = (np.sqrt(np.maximum(x2 * a2 * il2, 0.0)) + y * rr) * il2 - r1
    d = np.where(far_end, np.sqrt(x2 + z2) * il2 - r2,
                 np.where(near_end, np.sqrt(x2 + y2) * il2 - r1, side))
    sphere = rr * rr >= l2  # one end sphere holds the other
    if sphere.any():
        big = np.where(r1 >= r2, 0, 1)
        centre = np.where(big[:, None] == 0, a, b)
        ds = np.linalg.norm(p[:, None, :] - centre[None], axis=2) - np.maximum(r1, r2)
        d = np.where(sphere[None], ds, d)
    return d.min(axis=1)
