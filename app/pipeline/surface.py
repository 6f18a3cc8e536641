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
