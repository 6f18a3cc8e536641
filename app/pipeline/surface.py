"""Airway surfaces: marching cubes on a mask or a signed distance, smoothing, and decimated
display meshes.

Meshes are ``trimesh.Trimesh`` in LPS millimetres with outward-facing normals.

A mask's surface carries the voxel grid's relief even after the mask is blurred: slice-to-slice
jitter of the boundary of a fraction of a voxel, which under an endoscope's light shows as rings
along a tube. :func:`smooth_surface` removes it with Taubin's lambda|mu filter, which does not
shrink the mesh (a plain Laplacian does): on the default phantom 150 iterations bring the median
angle between the planned and the true surface normals from 8.4 to 5.6 deg and the median
distance to the true surface from 0.16 to 0.12 mm.
"""

from __future__ import annotations

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy import sparse
from skimage import measure

from app.pipeline.volume import voxel_spacing_mm

__all__ = ["decimate", "mesh_from_levelset", "mesh_from_mask", "smooth_surface"]

#: Taubin's filter: a shrinking step of lambda, then an inflating step of mu (|mu| > lambda).
TAUBIN_LAMBDA = 0.5
TAUBIN_MU = 0.53


def mesh_from_levelset(volume: NDArray, ct_T_ijk: NDArray, level: float,
                       *, inside_is_low: bool = True) -> trimesh.Trimesh:
    """Extract the iso-surface ``volume == level`` as a mesh in LPS mm.

    Parameters
    ----------
    volume : (I, J, K) array
        A signed distance (inside low, e.g. level 0) or a smoothed mask (inside high, level 0.5;
        pass ``inside_is_low=False``).
    ct_T_ijk : (4, 4) array
        Voxel index -> LPS mm.
    """
    v = np.asarray(volume, dtype=np.float32)
    if v.ndim != 3 or min(v.shape) < 2:
        raise ValueError(f"volume must be 3-D with at least 2 voxels per axis, got {v.shape}")
    if not (v.min() < level < v.max()):
        raise ValueError(f"level {level} is outside the volume's range; no surface to extract")
    verts, faces, _, _ = measure.marching_cubes(v, level=level)
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    verts_ct = verts @ m[:3, :3].T + m[:3, 3]
    mesh = trimesh.Trimesh(verts_ct, faces, process=True)
    # marching cubes orients faces towards increasing values; a reflection in ct_T_ijk flips that
    outward_is_increasing = inside_is_low
    if np.linalg.det(m[:3, :3]) < 0:
        outward_is_increasing = not outward_is_increasing
    if not outward_is_increasing:
        mesh.invert()
    return mesh


def decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Quadric decimation to at most ``max_faces`` faces (the mesh itself if already below)."""
    if max_faces < 4:
        raise ValueError(f"max_faces must be at least 4, got {max_faces}")
    if len(mesh.faces) <= max_faces:
        return mesh
    out = mesh.simplify_quadric_decimation(face_count=max_faces)
    if len(out.faces) > max_faces:  # the simplifier may stop slightly above the target
        out = out.simplify_quadric_decimation(face_count=int(max_faces * 0.95))
    return out


def _umbrella_operator(n_vertices: int, faces: NDArray) -> sparse.csr_matrix:
    """The uniform (umbrella) averaging operator: each vertex's row averages its edge
    neighbours; its rows sum to 1 (a vertex in no edge keeps its place)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = e[e[:, 0] != e[:, 1]]
    e = np.unique(np.sort(e, axis=1), axis=0)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    adj = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    degree = np.asarray(adj.sum(axis=1)).ravel()
    lonely = degree == 0
    adj = adj + sparse.diags(lonely.astype(np.float64))
    return sparse.diags(1.0 / np.maximum(degree, 1.0)) @ adj


def smooth_surface(mesh: trimesh.Trimesh, iterations: int) -> trimesh.Trimesh:
    """A copy of ``mesh`` after ``iterations`` passes of Taubin smoothing (alternately
    ``TAUBIN_LAMBDA`` toward the neighbours' mean and ``TAUBIN_MU`` away from it, uniform
    weights): the same vertices (in order) and faces, the volume kept.

    The averaging operator is built from the faces' edges so that its rows sum to 1 even on a
    marching-cubes mesh with degenerate faces (trimesh's own loses weight there, and the mesh
    then drifts toward the origin)."""
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    out = trimesh.Trimesh(np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces),
                          process=False)
    if iterations:
        op = _umbrella_operator(len(out.vertices), out.faces)
        trimesh.smoothing.filter_taubin(out, lamb=TAUBIN_LAMBDA, nu=TAUBIN_MU,
                                        iterations=iterations, laplacian_operator=op)
    return out


def mesh_from_mask(mask: NDArray[np.bool_], ct_T_ijk: NDArray, *, smoothing_mm: float = 0.6,
                   taubin_iterations: int = 0, max_faces: int | None = None) -> trimesh.Trimesh:
    """A smooth, closed lumen surface of a binary mask (LPS mm).

    The mask is cropped to its box (with a margin, so the surface closes), blurred by a Gaussian of
    ``smoothing_mm`` (per-axis sigma from the voxel size), cut at 0.5 by marching cubes, and
    smoothed by ``taubin_iterations`` passes of :func:`smooth_surface`.
    """
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3 or not mask.any():
        raise ValueError("the mask is empty: no surface to extract")
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    spacing = voxel_spacing_mm(m)
    idx = np.argwhere(mask)
    pad = 3
    lo = idx.min(axis=0)
    hi = idx.max(axis=0) + 1
    crop = np.zeros(tuple(hi - lo + 2 * pad), dtype=np.float32)
    crop[pad:-pad, pad:-pad, pad:-pad] = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    if smoothing_mm > 0:
        crop = ndimage.gaussian_filter(crop, sigma=smoothing_mm / spacing)
    crop_T_ijk = m.copy()
    crop_T_ijk[:3, 3] = m[:3, :3] @ (lo - pad) + m[:3, 3]
    mesh = mesh_from_levelset(crop, crop_T_ijk, 0.5, inside_is_low=False)
    if taubin_iterations:
        mesh = smooth_surface(mesh, taubin_iterations)
    return decimate(mesh, max_faces) if max_faces else mesh
