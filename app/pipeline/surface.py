"""Airway surfaces: marching cubes on a mask or a signed distance, and decimated display meshes.

Meshes are ``trimesh.Trimesh`` in LPS millimetres with outward-facing normals.
"""

from __future__ import annotations

import numpy as np
import trimesh
from numpy.typing import NDArray
from skimage import measure

__all__ = ["decimate", "mesh_from_levelset"]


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


def mesh_from_mask(mask: NDArray[np.bool_], ct_T_ijk: NDArray, *, smoothing_mm: float = 0.6,
                   max_faces: int | None = None) -> trimesh.Trimesh:
    """A smooth, closed lumen surface of a binary mask (LPS mm).

    The mask is cropped to its box (with a margin, so the surface closes), blurred by a Gaussian of
    ``smoothing_mm`` (per-axis sigma from the voxel size) and cut at 0.5 by marching cubes.
    """
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3 or not mask.any():
        raise ValueError("the mask is empty: no surface to extract")
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    spacing = np.linalg.norm(m[:3, :3], axis=0)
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
    return decimate(mesh, max_faces) if max_faces else mesh
