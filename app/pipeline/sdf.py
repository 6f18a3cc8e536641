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
    cone's tangent angle, and fall back to the end spheres beyond it.

    >>> c = RoundCone((0, 0, 0), (0, 0, 10), 2.0, 1.0)
    >>> round_cone_sdf(np.array([[0, 0, 0], [5, 0, 0], [0, 0, 13]]), c).round(6)
    array([-2.,  3.,  2.])
    """
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(cone.a, dtype=np.float64)
    b = np.asarray(cone.b, dtype=np.float64)
    r1, r2 = float(cone.r_a), float(cone.r_b)
    ba = b - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    if rr * rr >= l2:
        # One end sphere holds the other (zero length included): the union is the larger one.
        # The closed form below needs l2 > rr**2 (its sqrt argument is x2 * a2 * il2).
        return np.linalg.norm(p - (a if r1 >= r2 else b), axis=-1) - max(r1, r2)
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    x_vec = pa * l2 - y[..., None] * ba
    x2 = np.einsum("...i,...i->...", x_vec, x_vec)
    y2 = y * y * l2
    z2 = z * z * l2
    k = np.sign(rr) * rr * rr * x2
    far_end = np.sign(z) * a2 * z2 > k
    near_end = np.sign(y) * a2 * y2 < k
    side = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - r1
    d_far = np.sqrt(x2 + z2) * il2 - r2
    d_near = np.sqrt(x2 + y2) * il2 - r1
    return np.where(far_end, d_far, np.where(near_end, d_near, side))


def union_sdf(points: ArrayLike, cones: list[RoundCone]) -> NDArray[np.float64]:
    """Signed distance (mm) from (N, 3) points to the union of ``cones``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(p), np.inf)
    for c in cones:
        np.minimum(out, round_cone_sdf(p, c), out=out)
    return out
