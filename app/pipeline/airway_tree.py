"""The airway centerline tree shared by planning, perception, traversal and registration.

Branch ids are dense integers in breadth-first order from the trachea (id 0). Each branch holds
its centerline proximal -> distal at about 0.5 mm spacing in LPS millimetres (``ct`` frame),
unit tangents pointing distally, and the lumen radius at each point.

JSON layout (``tree.json``)::

    {"format": "spreg-airway-tree", "version": 1, "frame": "LPS", "unit": "mm",
     "branches": [{"id": 0, "parent": null, "children": [1, 2], "generation": 0,
                   "name": "Trachea", "points": [[x, y, z], ...],
                   "tangents": [[dx, dy, dz], ...], "radii": [r, ...]}, ...]}
"""

from __future__ import annotations

import json
import os
from collections import deque
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from app.pipeline.atomic import write_json_atomic

__all__ = [
    "ANATOMICAL_NAMES",
    "AirwayTree",
    "AirwayTreeError",
    "Branch",
    "NearestCenterline",
    "resample_polyline",
    "polyline_tangents",
]

FORMAT = "spreg-airway-tree"
VERSION = 1

#: Names used for the central airways (DESIGN.md); segmental names follow the RB1..RB10 /
#: LB1+2..LB10 pattern.
ANATOMICAL_NAMES = (
    "Trachea", "RMB", "LMB", "RUL", "BronInt", "RML", "RLL", "LUL", "Lingula", "LLL",
)


class AirwayTreeError(ValueError):
    """An inconsistent airway tree (ids, parents, generations, or point arrays)."""


def resample_polyline(points: ArrayLike, step_mm: float = 0.5) -> NDArray[np.float64]:
    """Resample an (N, 3) polyline at equal arc-length steps, keeping both end points.

    The step is the largest value not above ``step_mm`` that divides the length evenly.

    >>> resample_polyline([[0, 0, 0], [0, 0, 2.0]], 0.5)[:, 2]
    array([0. , 0.5, 1. , 1.5, 2. ])
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise ValueError(f"points must have shape (N>=2, 3), got {p.shape}")
    if step_mm <= 0:
        raise ValueError(f"step_mm must be positive, got {step_mm}")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = s[-1]
    if length == 0:
        raise ValueError("polyline has zero length")
    n = max(int(np.ceil(length / step_mm - 1e-9)), 1)
    t = np.linspace(0.0, length, n + 1)
    return np.stack([np.interp(t, s, p[:, d]) for d in range(3)], axis=1)


def polyline_tangents(points: ArrayLike) -> NDArray[np.float64]:
    """Unit tangents (N, 3) of an (N, 3) polyline by central differences, pointing to the end."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise ValueError(f"points must have shape (N>=2, 3), got {p.shape}")
    d = np.gradient(p, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("polyline has repeated points")
    return d / n


@dataclass(frozen=True, eq=False)
class Branch:
    """One airway segment between two bifurcations (or a bifurcation and an end).

    Attributes
    ----------
    id, parent_id : int, int or None
        Breadth-first id; the parent's id (None for the trachea).
    child_ids : tuple of int
    generation : int
        0 for the trachea, parent's + 1 otherwise.
    name : str or None
        Anatomical name where known (``Trachea``, ``RMB``, ..., ``RB1``).
    points : (N, 3) float64
        Centerline, proximal -> distal, LPS mm, about 0.5 mm apart.
    tangents : (N, 3) float64
        Unit tangents pointing distally.
    radii : (N,) float64
        Lumen radius in mm at each point.
    """

    id: int
    parent_id: int | None
    child_ids: tuple[int, ...]
    generation: int
    name: str | None
    points: NDArray[np.float64]
    tangents: NDArray[np.float64]
    radii: NDArray[np.float64]

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        tan = np.asarray(self.tangents, dtype=np.float64)
        rad = np.asarray(self.radii, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            raise AirwayTreeError(f"branch {self.id}: points must be (N>=2, 3), got {pts.shape}")
        if tan.shape != pts.shape or rad.shape != (len(pts),):
            raise AirwayTreeError(
                f"branch {self.id}: tangents {tan.shape} / radii {rad.shape} do not match "
                f"points {pts.shape}"
            )
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(tan)) and np.all(np.isfinite(rad))):
            raise AirwayTreeError(f"branch {self.id}: non-finite values")
        if np.any(np.abs(np.linalg.norm(tan, axis=1) - 1) > 1e-6):
            raise AirwayTreeError(f"branch {self.id}: tangents must be unit vectors")
        if np.any(rad <= 0):
            raise AirwayTreeError(f"branch {self.id}: radii must be positive")
        for name, arr in (("points", pts), ("tangents", tan), ("radii", rad)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "child_ids", tuple(int(c) for c in self.child_ids))

    @property
    def length_mm(self) -> float:
        """Arc length of the centerline in mm."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    @property
    def label(self) -> str:
        """The anatomical name, or ``"#<id>"``."""
        return self.name if self.name else f"#{self.id}"

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "parent": self.parent_id,
            "children": list(self.child_ids),
            "generation": self.generation,
            "name": self.name,
            "points": np.round(self.points, 6).tolist(),
            "tangents": np.round(self.tangents, 9).tolist(),
            "radii": np.round(self.radii, 6).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Branch:
        try:
            return cls(
                id=int(d["id"]),
                parent_id=None if d["parent"] is None else int(d["parent"]),
                child_ids=tuple(d["children"]),
                generation=int(d["generation"]),
                name=d.get("name"),
                points=np.asarray(d["points"], dtype=np.float64),
                tangents=_renormalise(np.asarray(d["tangents"], dtype=np.float64)),
                radii=np.asarray(d["radii"], dtype=np.float64),
            )
        except KeyError as e:
            raise AirwayTreeError(f"branch entry lacks field {e}") from e


def _renormalise(v: NDArray[np.float64]) -> NDArray[np.float64]:
    if v.ndim != 2 or v.shape[1] != 3:
        return v
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


@dataclass(frozen=True)
class NearestCenterline:
    """Result of :meth:`AirwayTree.nearest`: per query point, distance, branch and point index."""

    distance_mm: NDArray[np.float64]
    branch_id: NDArray[np.int64]
    point_index: NDArray[np.int64]
    point_ct: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class AirwayTree:
    """A rooted airway tree; ``branches[i].id == i`` and ids are in breadth-first order."""

    branches: tuple[Branch, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "branches", tuple(self.branches))
        b = self.branches
        if not b:
            raise AirwayTreeError("an airway tree needs at least one branch")
        for i, br in enumerate(b):
            if br.id != i:
                raise AirwayTreeError(
                    f"branch ids must be dense 0..{len(b) - 1}; found {br.id} at {i}"
                )
        if b[0].parent_id is not None or b[0].generation != 0:
            raise AirwayTreeError("branch 0 (trachea) must have no parent and generation 0")
        for br in b[1:]:
            if br.parent_id is None or not 0 <= br.parent_id < len(b):
                raise AirwayTreeError(f"branch {br.id} has invalid parent {br.parent_id}")
            parent = b[br.parent_id]
            if br.id not in parent.child_ids:
                raise AirwayTreeError(f"branch {br.id} not listed among its parent's children")
            if br.generation != parent.generation + 1:
                raise AirwayTreeError(
                    f"branch {br.id}: generation {br.generation} != parent's + 1"
                )
        for br in b:
            for c in br.child_ids:
                if not 0 <= c < len(b) or b[c].parent_id != br.id:
                    raise AirwayTreeError(f"branch {br.id} lists child {c} whose parent differs")
        order = [br.id for br in self.breadth_first()]
        if order != list(range(len(b))):
            raise AirwayTreeError("branch ids are not in breadth-first order")

    # --- structure -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.branches)

    def __getitem__(self, branch_id: int) -> Branch:
        return self.branches[branch_id]

    def breadth_first(self):
        """Iterate branches breadth-first from the trachea, children in listed order."""
        queue = deque([0])
        while queue:
            br = self.branches[queue.popleft()]
            yield br
            queue.extend(br.child_ids)

    def by_name(self, name: str) -> Branch:
        """The branch with anatomical name ``name`` (KeyError if absent)."""
        for br in self.branches:
            if br.name == name:
                return br
        raise KeyError(f"no branch named {name!r}")

    @property
    def names(self) -> dict[str, int]:
        """Anatomical name -> branch id, for named branches."""
        return {br.name: br.id for br in self.branches if br.name}

    @property
    def max_generation(self) -> int:
        return max(br.generation for br in self.branches)

    def ancestors(self, branch_id: int) -> list[int]:
        """Ids from ``branch_id`` up to the trachea, both included."""
        out = [branch_id]
        while self.branches[out[-1]].parent_id is not None:
            out.append(self.branches[out[-1]].parent_id)
        return out

    def subtree(self, branch_id: int) -> list[int]:
        """Ids of ``branch_id`` and of every branch below it (depth first)."""
        out, stack = [], [branch_id]
        while stack:
            b = stack.pop()
            out.append(b)
            stack.extend(self.branches[b].child_ids)
        return out

    def subtree_points(self, branch_id: int) -> NDArray[np.float64]:
        """The centerline points of ``branch_id`` and of every branch below it, (N, 3) LPS mm."""
        return np.concatenate([self.branches[b].points for b in self.subtree(branch_id)])

    def path(self, from_id: int, to_id: int) -> list[int]:
        """Branch ids travelled from ``from_id`` to ``to_id`` through their common ancestor.

        Both ends are included; e.g. from RUL to LMB: ``[RUL, RMB, Trachea, LMB]``.
        """
        for bid in (from_id, to_id):
            if not 0 <= bid < len(self.branches):
                raise KeyError(f"no branch {bid}")
        up = self.ancestors(from_id)
        down = self.ancestors(to_id)
        common = next(a for a in up if a in set(down))
        return up[: up.index(common) + 1] + list(reversed(down[: down.index(common)]))

    def leaves(self) -> list[int]:
        return [br.id for br in self.branches if not br.child_ids]

    # --- geometry --------------------------------------------------------------------------------
    @cached_property
    def _stacked(self) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
        pts = np.concatenate([br.points for br in self.branches])
        bid = np.concatenate([np.full(len(br.points), br.id) for br in self.branches])
        idx = np.concatenate([np.arange(len(br.points)) for br in self.branches])
        return pts, bid.astype(np.int64), idx.astype(np.int64)

    @cached_property
    def _kdtree(self) -> cKDTree:
        return cKDTree(self._stacked[0])

    def all_points(self) -> NDArray[np.float64]:
        """(M, 3) every centerline point of every branch, in id order."""
        return self._stacked[0]

    def nearest(self, points_ct: ArrayLike) -> NearestCenterline:
        """Nearest centerline point to each (N, 3) query point (LPS mm)."""
        q = np.asarray(points_ct, dtype=np.float64).reshape(-1, 3)
        d, i = self._kdtree.query(q)
        pts, bid, idx = self._stacked
        return NearestCenterline(d, bid[i], idx[i], pts[i])

    def total_length_mm(self) -> float:
        return float(sum(br.length_mm for br in self.branches))

    # --- serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "frame": "LPS",
            "unit": "mm",
            "branches": [br.to_dict() for br in self.branches],
        }

    @classmethod
    def from_dict(cls, d: dict) -> AirwayTree:
        if d.get("format") != FORMAT:
            raise AirwayTreeError(f"not a {FORMAT} document (format={d.get('format')!r})")
        if d.get("version") != VERSION:
            raise AirwayTreeError(f"unsupported {FORMAT} version {d.get('version')!r}")
        if d.get("frame") != "LPS" or d.get("unit") != "mm":
            raise AirwayTreeError("airway tree must be in frame LPS, unit mm")
        return cls(tuple(Branch.from_dict(b) for b in d["branches"]))

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``tree.json`` atomically (temporary file, then rename)."""
        return write_json_atomic(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> AirwayTree:
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise AirwayTreeError(f"{p}: cannot read airway tree: {e}") from e
        try:
            return cls.from_dict(d)
        except AirwayTreeError as e:
            raise AirwayTreeError(f"{p}: {e}") from e
