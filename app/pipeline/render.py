"""Endoluminal pinhole rendering of a lumen mesh (virtual bronchoscopy).

The camera follows the OpenCV convention (``cam`` frame: +z viewing direction, +x image right,
+y image down); a pose is ``ct_T_cam`` (LPS mm). Rays are built here from the intrinsics, unit
length, so open3d's hit distance is in mm (this avoids ``create_rays_pinhole``'s rotated image
and non-unit rays). The light sits at the tip: Lambertian diffuse plus Blinn-Phong specular,
both with inverse-square falloff. Shading is flat (each face's own normal) by default, the
fastest; ``smooth=True`` interpolates the area-weighted vertex normals by the hit's barycentric
coordinates (Phong shading, about 10 % slower), so that a segmented mesh's facets do not show as
flat polygons: the AMAPT training frames and the simulated camera use it, so that a network does
not learn the facets of one mesh. Outputs per pixel:
colour, linear depth (z in ``cam``, mm) and the branch id of the surface hit (-1 where nothing
is hit).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.transforms import check_transform

_THREADS = os.cpu_count() or 1

__all__ = [
    "CameraModel",
    "EndoscopeRenderer",
    "RenderResult",
    "Shading",
    "label_faces_by_branch",
]


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera: image size in pixels and horizontal field of view (radians)."""

    width: int = 256
    height: int = 256
    fov_rad: float = math.radians(60.0)

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f"image size must be at least 2 x 2, got {self.width} x {self.height}")
        if not 0 < self.fov_rad < math.pi:
            raise ValueError(f"fov_rad must be in (0, pi), got {self.fov_rad}")

    @property
    def fx(self) -> float:
        """Focal length in pixels (square pixels: fy = fx)."""
        return (self.width / 2) / math.tan(self.fov_rad / 2)

    @property
    def K(self) -> NDArray[np.float64]:  # noqa: N802 - the usual name of the intrinsic matrix
        """3x3 intrinsics with the principal point at the image centre."""
        return np.array([[self.fx, 0.0, (self.width - 1) / 2],
                         [0.0, self.fx, (self.height - 1) / 2],
                         [0.0, 0.0, 1.0]])

    def ray_directions(self) -> NDArray[np.float64]:
        """(H, W, 3) unit ray directions in ``cam`` through each pixel centre."""
        k = self.K
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones(u.shape)], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Shading:
    """Appearance of the virtual bronchoscopy (the renderer's default, deliberately plain)."""

    colour: tuple[float, float, float] = (0.86, 0.55, 0.50)  # RGB of the mucosa, 0-1
    ambient: float = 0.04
    diffuse: float = 1.0
    specular: float = 0.25
    shininess: float = 32.0  # rounded to a power of two
    light_mm: float = 25.0  # the falloff is 1 / (1 + (d / light_mm)^2)
    exposure: float = 1.5


@dataclass(frozen=True, eq=False)
class RenderResult:
    """One rendered frame.

    Attributes
    ----------
    rgb : (H, W, 3) uint8
    depth_mm : (H, W) float32
        Linear depth (z in ``cam``) of the surface hit; inf where nothing is hit.
    branch_id : (H, W) int32
        Branch id of the triangle hit; -1 where nothing is hit or faces carry no ids.
    """

    rgb: NDArray[np.uint8]
    depth_mm: NDArray[np.float32]
    branch_id: NDArray[np.int32]


def label_faces_by_branch(vertices_ct: NDArray, faces: NDArray, tree: AirwayTree
                          ) -> NDArray[np.int32]:
    """Branch id of each face: the branch whose centerline is nearest the face's centroid."""
    v = np.asarray(vertices_ct, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    centroids = v[f].mean(axis=1)
    return tree.nearest(centroids).branch_id.astype(np.int32)


def _vertex_normals(vertices: NDArray[np.float32], faces: NDArray) -> NDArray[np.float32]:
    """Unit vertex normals from open3d: the sum of the adjacent faces' normals weighted by their
    areas (the faces' winding orients them)."""
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices.astype(np.float64)),
                                  o3d.utility.Vector3iVector(faces.astype(np.int32)))
    m.compute_vertex_normals()
    return np.asarray(m.vertex_normals, dtype=np.float32)


class EndoscopeRenderer:
    """Ray-cast renderer of one lumen mesh (see the module docstring).

    Parameters
    ----------
    vertices_ct : (V, 3) float
        Mesh vertices, LPS mm.
    faces : (F, 3) int
    face_branch_ids : (F,) int, optional
        Branch id per face (see :func:`label_faces_by_branch`).
    camera, shading : CameraModel, Shading
    smooth : interpolated vertex normals (True) or the faces' own normals (False, the default).
    """

    def __init__(self, vertices_ct: NDArray, faces: NDArray, *,
                 face_branch_ids: NDArray | None = None, camera: CameraModel | None = None,
                 shading: Shading | None = None, smooth: bool = False) -> None:
        v = np.ascontiguousarray(vertices_ct, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.uint32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
            raise ValueError(f"need (V, 3) vertices and (F>0, 3) faces, got {v.shape}, {f.shape}")
        if f.max() >= len(v):
            raise ValueError("faces index vertices that do not exist")
        self.camera = camera or CameraModel()
        self.shading = shading or Shading()
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        # the three corner normals of every face (F, 9), for Phong interpolation; None: flat
        self._corner_normals = _vertex_normals(v, f)[f].reshape(len(f), 9) if smooth else None
        self._dirs_cam = self.camera.ray_directions().reshape(-1, 3).astype(np.float32)
        self._rays = np.empty((len(self._dirs_cam), 6), dtype=np.float32)  # reused per frame
        if face_branch_ids is None:
            self._face_ids = np.full(len(f) + 1, -1, dtype=np.int32)
        else:
            ids = np.asarray(face_branch_ids, dtype=np.int32)
            if ids.shape != (len(f),):
                raise ValueError(f"face_branch_ids must have shape ({len(f)},), got {ids.shape}")
            self._face_ids = np.concatenate([ids, [-1]]).astype(np.int32)

    def cast(self, ct_T_cam: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(distance_mm (N,), face index (N,) int32 with -1 for a miss, normals_ct (N, 3),
        dirs_ct)."""
        dist, prim, normals, dirs = self._cast(ct_T_cam)
        return dist, prim, normals, dirs.copy()

    def _cast(self, ct_T_cam: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """As :meth:`cast`, the ray directions a view of the buffer reused by the next cast."""
        m = check_transform(ct_T_cam, "ct_T_cam")
        rays = self._rays
        rays[:, :3] = m[:3, 3]
        np.matmul(self._dirs_cam, m[:3, :3].T.astype(np.float32), out=rays[:, 3:])
        hit = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=_THREADS)
        dist = hit["t_hit"].numpy()
        # uint32 ids read as int32 without a copy: open3d's INVALID_ID (2^32 - 1, nothing hit)
        # is -1 then (meshes have far fewer than 2^31 faces)
        prim = hit["primitive_ids"].numpy().view(np.int32)
        if self._corner_normals is None:
            return dist, prim, hit["primitive_normals"].numpy(), rays[:, 3:]
        # Phong normals: point = (1 - u - w) p0 + u p1 + w p2 (Embree's barycentrics)
        uv = hit["primitive_uvs"].numpy()
        u, w = uv[:, 0], uv[:, 1]
        corners = self._corner_normals.take(np.maximum(prim, 0), axis=0)  # misses: face 0
        w0 = np.float32(1.0) - u - w
        normals = np.empty((len(prim), 3), dtype=np.float32)
        for c in range(3):
            col = corners[:, c] * w0
            col += corners[:, 3 + c] * u
            col += corners[:, 6 + c] * w
            normals[:, c] = col
        norm = np.sqrt(np.einsum("ij,ij->i", normals, normals))
        normals /= np.maximum(norm, np.float32(1e-12))[:, None]
        return dist, prim, normals, rays[:, 3:]

    def render(self, ct_T_cam: NDArray) -> RenderResult:
        """Render the view from pose ``ct_T_cam`` (4x4, LPS mm)."""
        cam = self.camera
        sh = self.shading
        dist, prim, normals, dirs = self._cast(ct_T_cam)  # dist is inf where nothing is hit
        # in place, in float32, scaled to 0-255 up front, one channel at a time (1-D arrays:
        # numpy's (N, 3) broadcasting costs several times more): the cast dominates
        cos_i = normals[:, 0] * dirs[:, 0]
        cos_i += normals[:, 1] * dirs[:, 1]
        cos_i += normals[:, 2] * dirs[:, 2]
        np.abs(cos_i, out=cos_i)  # light at the eye: L = -ray
        falloff = dist * np.float32(1.0 / sh.light_mm)
        np.multiply(falloff, falloff, out=falloff)
        falloff += np.float32(1.0)
        np.reciprocal(falloff, out=falloff)  # 1 / (1 + (d / light)^2); 0 for misses
        diffuse = cos_i * falloff
        diffuse *= np.float32(255.0 * sh.diffuse)
        diffuse += np.float32(255.0 * sh.ambient) * (prim >= 0)
        spec = cos_i  # Blinn-Phong: the half vector is the view direction here
        for _ in range(max(int(round(math.log2(max(sh.shininess, 1.0)))), 0)):
            np.multiply(spec, spec, out=spec)  # cos^(2^k)
        spec *= falloff
        spec *= np.float32(255.0 * sh.specular * sh.exposure)
        rgb = np.empty((len(dist), 3), dtype=np.uint8)
        channel = np.empty_like(diffuse)
        for c, value in enumerate(sh.colour):
            np.multiply(diffuse, np.float32(value * sh.exposure), out=channel)
            channel += spec
            np.clip(channel, 0.0, 255.0, out=channel)
            rgb[:, c] = channel
        depth = dist * self._dirs_cam[:, 2]
        ids = self._face_ids.take(prim)  # -1 (a miss) takes the last entry, -1
        shape = (cam.height, cam.width)
        return RenderResult(rgb.reshape(*shape, 3), depth.reshape(shape), ids.reshape(shape))
