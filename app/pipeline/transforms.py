"""Rigid transforms as 4x4 homogeneous matrices named ``a_T_b``.

``a_T_b`` maps points from frame ``b`` into frame ``a``: ``p_a = a_T_b @ p_b``. Compose by
matching the inner letters: ``a_T_c = a_T_b @ b_T_c``. All matrices are float64, millimetres.

Examples
--------
>>> import numpy as np
>>> ct_T_em = make_transform(rotation_about_axis([0, 0, 1], np.pi / 2), [10.0, 0.0, 0.0])
>>> transform_points(ct_T_em, np.array([[1.0, 0.0, 0.0]])).round(6)
array([[10.,  1.,  0.]])
>>> np.allclose(invert_transform(ct_T_em) @ ct_T_em, np.eye(4))
True
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "TransformError",
    "check_transform",
    "invert_transform",
    "make_transform",
    "rotation_about_axis",
    "transform_points",
    "transform_vectors",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
]

_ORTHO_TOL = 1e-6


class TransformError(ValueError):
    """A matrix that is not a proper rigid 4x4 transform."""


def check_transform(a_T_b: ArrayLike, name: str = "transform") -> NDArray[np.float64]:
    """Return ``a_T_b`` as a float64 (4, 4) array after checking it is rigid.

    Raises
    ------
    TransformError
        If the shape is not (4, 4), a value is not finite, the last row is not [0, 0, 0, 1], or
        the rotation block is not orthonormal with determinant +1.
    """
    m = np.asarray(a_T_b, dtype=np.float64)
    if m.shape != (4, 4):
        raise TransformError(f"{name} must have shape (4, 4), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise TransformError(f"{name} has non-finite values")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=_ORTHO_TOL):
        raise TransformError(f"{name} last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0:
        raise TransformError(f"{name} rotation block is not a proper rotation")
    return m


def make_transform(rotation: ArrayLike, translation_mm: ArrayLike) -> NDArray[np.float64]:
    """Build ``a_T_b`` from a (3, 3) rotation and a (3,) translation in mm."""
    r = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation_mm, dtype=np.float64)
    if r.shape != (3, 3):
        raise TransformError(f"rotation must have shape (3, 3), got {r.shape}")
    if t.shape != (3,):
        raise TransformError(f"translation_mm must have shape (3,), got {t.shape}")
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return check_transform(m, "make_transform result")


def invert_transform(a_T_b: ArrayLike) -> NDArray[np.float64]:
    """Return ``b_T_a`` for a rigid ``a_T_b`` (exact: transpose of the rotation)."""
    m = check_transform(a_T_b, "a_T_b")
    inv = np.eye(4)
    inv[:3, :3] = m[:3, :3].T
    inv[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return inv


def _as_points(points: ArrayLike, name: str) -> NDArray[np.float64]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    return p


def transform_points(a_T_b: ArrayLike, points_b: ArrayLike) -> NDArray[np.float64]:
    """Map (N, 3) points from frame ``b`` to frame ``a`` (rotation and translation)."""
    m = np.asarray(a_T_b, dtype=np.float64)
    p = _as_points(points_b, "points_b")
    return p @ m[:3, :3].T + m[:3, 3]


def transform_vectors(a_T_b: ArrayLike, vectors_b: ArrayLike) -> NDArray[np.float64]:
    """Rotate (N, 3) direction vectors from frame ``b`` to frame ``a`` (no translation)."""
    m = np.asarray(a_T_b, dtype=np.float64)
    v = _as_points(vectors_b, "vectors_b")
    return v @ m[:3, :3].T


def rotation_about_axis(axis: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    """Rodrigues rotation matrix: right-handed rotation by ``angle_rad`` about ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if a.shape != (3,) or not np.isfinite(n) or n == 0:
        raise ValueError(f"axis must be a non-zero finite 3-vector, got {a!r}")
    x, y, z = a / n
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def quaternion_to_matrix(wxyz: ArrayLike) -> NDArray[np.float64]:
    """(4,) or (N, 4) unit quaternions (w, x, y, z) to (3, 3) or (N, 3, 3) rotations."""
    q = np.asarray(wxyz, dtype=np.float64)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    if q.shape[1] != 4:
        raise ValueError(f"quaternions must have shape (N, 4), got {q.shape}")
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if not np.all(np.isfinite(norm)) or np.any(norm == 0):
        raise ValueError("quaternions must be finite and non-zero")
    w, x, y, z = (q / norm).T
    r = np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)
    return r[0] if single else r


def matrix_to_quaternion(rotation: ArrayLike) -> NDArray[np.float64]:
    """(3, 3) rotation to a unit quaternion (w, x, y, z) with w >= 0."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {r.shape}")
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q
