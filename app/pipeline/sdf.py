"""Signed distance functions (negative inside, mm) for tubular anatomy.

A branch of the airway lumen is a *round cone*: the union of spheres swept from centre ``a``
(radius ``r_a``) to centre ``b`` (radius ``r_b``). Its distance is exact (closed form), so the
union of branches, the minimum of their distances, is an exact lumen surface for the
simulator and the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["RoundCone", "round_cone_sdf", "union_sdf"]


@dataclass(frozen=True)
class RoundCone:
    """A tapered capsule from ``a`` to ``b`` (LPS mm) with end radii in mm."""

    a: tuple[float, float, float]
    b: tuple[float, float, float]
    r_a: float
    r_b: float

    def bounds(self, margin_mm: float = 0.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Axis-aligned (min, max) box containing the cone plus ``margin_mm``."""
        a, b = np.asarray(self.a), np.asarray(self.b)
        r = max(self.r_a, self.r_b) + margin_mm
        return np.minimum(a, b) - r, np.maximum(a, b) + r

    def scaled(self, factor: float) -> RoundCone:
        """The same axis with both radii multiplied by ``factor``."""
        return RoundCone(self.a, self.b, self.r_a * factor, self.r_b * factor)

    def to_list(self) -> list[float]:
        return [*self.a, *self.b, self.r_a, self.r_b]

    @classmethod
    def from_list(cls, v: list[float]) -> RoundCone:
        if len(v) != 8:
            raise ValueError(f"a round cone needs 8 numbers, got {len(v)}")
        return cls(tuple(v[0:3]), tuple(v[3:6]), float(v[6]), float(v[7]))  # type: ignore[arg-type]


def round_cone_sdf(points: ArrayLike, cone: RoundCone) -> NDArray[np.float64]:
    """Exact signed distance (mm) from (..., 3) points to a round cone.

    The closed form follows the standard derivation: project on the axis, compare with the
    cone's tangent angle, and fall back to the end spheres beyond it. A cone one of whose end
    spheres contains the other is that sphere.

    >>> c = RoundCone((0, 0, 0), (0, 0, 10), 2.0, 1.0)
    >>> round_cone_sdf(np.array([[0, 0, 0], [5, 0, 0], [0, 0, 13]]), c).round(6)
    array([-2.,  3.,  2.])
    """
    p = np.asarray(points, dtype=np.float64)
    arrays = _cone_arrays([cone])
    return _cones_distance(p.reshape(-1, 3), *arrays)[:, 0].reshape(p.shape[:-1])


def _cone_arrays(cones: list[RoundCone]) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    a = np.array([c.a for c in cones], dtype=np.float64).reshape(-1, 3)
    b = np.array([c.b for c in cones], dtype=np.float64).reshape(-1, 3)
    r1 = np.array([c.r_a for c in cones], dtype=np.float64)
    r2 = np.array([c.r_b for c in cones], dtype=np.float64)
    return a, b, r1, r2


def _cones_distance(p: NDArray, a: NDArray, b: NDArray, r1: NDArray, r2: NDArray) -> NDArray:
    """(N, C) exact distances from N points to C round cones (see :func:`round_cone_sdf`)."""
    ba = b - a
    l2 = np.einsum("ij,ij->i", ba, ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / np.maximum(l2, 1e-300)
    pa = p[:, None, :] - a[None]
    y = np.einsum("ncj,cj->nc", pa, ba)
    z = y - l2
    xv = pa * l2[None, :, None] - y[..., None] * ba[None]
    x2 = np.einsum("ncj,ncj->nc", xv, xv)
    y2 = y * y * l2
    z2 = z * z * l2
    k = np.sign(rr) * rr * rr * x2
    far_end = np.sign(z) * a2 * z2 > k
    near_end = np.sign(y) * a2 * y2 < k
    with np.errstate(invalid="ignore"):
        side = (np.sqrt(np.maximum(x2 * a2 * il2, 0.0)) + y * rr) * il2 - r1
    d = np.where(far_end, np.sqrt(x2 + z2) * il2 - r2,
                 np.where(near_end, np.sqrt(x2 + y2) * il2 - r1, side))
    sphere = rr * rr >= l2  # one end sphere holds the other (zero length included)
    if sphere.any():
        centre = np.where((r1 >= r2)[:, None], a, b)
        ds = np.linalg.norm(p[:, None, :] - centre[None], axis=2) - np.maximum(r1, r2)
        d = np.where(sphere[None], ds, d)
    return d


def union_sdf(points: ArrayLike, cones: list[RoundCone], *, chunk: int = 2048
              ) -> NDArray[np.float64]:
    """Signed distance (mm) from (N, 3) points to the union of ``cones`` (all cones at once)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not cones:
        return np.full(len(p), np.inf)
    arrays = _cone_arrays(list(cones))
    out = np.empty(len(p))
    for start in range(0, len(p), chunk):
        out[start:start + chunk] = _cones_distance(p[start:start + chunk], *arrays).min(axis=1)
    return out
