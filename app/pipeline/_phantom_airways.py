"""Ground-truth airway tree of the synthetic phantom.

The central airways (trachea to segmental bronchi) follow a seed-jittered anatomical table in
LPS; below the segmental level the tree grows by Kitaoka-style rules (Kitaoka et al., J Appl
Physiol 1999): a flow split ratio r sets the child diameters through d_child = d r^(1/n),
n = 3 (Murray), and the branching angles through cos(theta) = (1 + r^(4/n) - (1 - r)^(4/n)) /
(2 r^(2/n)); each child is 3.5-4.5 diameters long; each branching plane is turned about
90 degrees from its parent's. A child is kept only if it lies inside the lungs with a margin and
clear of the other airways, so the tree stays confined to the lungs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from app.pipeline._phantom_body import BodyModel
from app.pipeline.airway_tree import AirwayTree, Branch, resample_polyline
from app.pipeline.sdf import RoundCone
from app.pipeline.transforms import rotation_about_axis

__all__ = ["AirwayModel", "grow_airways", "WALL_FRACTION"]

#: Airway wall thickness as a fraction of the lumen diameter (literature: 10-15 %).
WALL_FRACTION = 0.12
_DIAMETER_EXPONENT = 3.0
_MIN_RADIUS_MM = 0.6

# key, parent key, anatomical name, direction (LPS, +x left, +y posterior, +z superior),
# length range (mm), radius as a fraction of the parent's distal radius.
_TABLE: tuple[tuple[str, str, str | None, tuple[float, float, float], tuple[float, float],
                     tuple[float, float]], ...] = (
    ("RUL", "RMB", "RUL", (-0.85, 0.1, 0.5), (10, 15), (0.58, 0.66)),
    ("BronInt", "RMB", "BronInt", (-0.2, 0.1, -1.0), (20, 27), (0.78, 0.85)),
    ("RML", "BronInt", "RML", (-0.35, -0.8, -0.5), (10, 14), (0.55, 0.62)),
    ("RLL", "BronInt", "RLL", (-0.15, 0.35, -1.0), (9, 13), (0.80, 0.86)),
    ("LUL", "LMB", "LUL", (0.75, -0.45, 0.45), (10, 14), (0.70, 0.77)),
    ("LLL", "LMB", "LLL", (0.30, 0.30, -1.0), (12, 17), (0.75, 0.82)),
    ("RB1", "RUL", "RB1", (-0.2, 0.0, 1.0), (9, 13), (0.70, 0.78)),
    ("RUL-t", "RUL", None, (-0.6, 0.0, 0.3), (5, 7), (0.78, 0.84)),
    ("RB2", "RUL-t", "RB2", (-0.4, 0.9, 0.3), (9, 13), (0.72, 0.80)),
    ("RB3", "RUL-t", "RB3", (-0.4, -0.9, 0.1), (9, 13), (0.72, 0.80)),
    ("RB4", "RML", "RB4", (-0.7, -0.6, -0.2), (9, 12), (0.72, 0.80)),
    ("RB5", "RML", "RB5", (0.1, -0.8, -0.5), (9, 12), (0.72, 0.80)),
    ("RB6", "RLL", "RB6", (-0.2, 0.95, 0.15), (8, 12), (0.62, 0.70)),
    ("RLL-b1", "RLL", None, (-0.1, 0.15, -1.0), (6, 9), (0.82, 0.88)),
    ("RB7", "RLL-b1", "RB7", (0.35, 0.0, -1.0), (9, 12), (0.58, 0.66)),
    ("RLL-b2", "RLL-b1", None, (-0.2, 0.2, -1.0), (5, 8), (0.84, 0.90)),
    ("RB8", "RLL-b2", "RB8", (-0.3, -0.6, -0.8), (9, 12), (0.70, 0.78)),
    ("RLL-b3", "RLL-b2", None, (-0.2, 0.4, -1.0), (5, 8), (0.80, 0.86)),
    ("RB9", "RLL-b3", "RB9", (-0.8, 0.1, -0.6), (9, 12), (0.74, 0.80)),
    ("RB10", "RLL-b3", "RB10", (0.0, 0.8, -0.6), (9, 12), (0.74, 0.80)),
    ("LUL-u", "LUL", None, (0.2, -0.2, 1.0), (8, 11), (0.76, 0.82)),
    ("Lingula", "LUL", "Lingula", (0.45, -0.75, -0.5), (12, 16), (0.64, 0.72)),
    ("LB1+2", "LUL-u", "LB1+2", (0.2, 0.5, 0.85), (9, 13), (0.74, 0.80)),
    ("LB3", "LUL-u", "LB3", (0.2, -0.9, 0.3), (9, 13), (0.72, 0.78)),
    ("LB4", "Lingula", "LB4", (0.8, -0.5, 0.0), (9, 12), (0.74, 0.80)),
    ("LB5", "Lingula", "LB5", (0.2, -0.7, -0.7), (9, 12), (0.74, 0.80)),
    ("LB6", "LLL", "LB6", (0.2, 0.95, 0.15), (8, 12), (0.62, 0.70)),
    ("LLL-b1", "LLL", None, (0.2, 0.2, -1.0), (6, 9), (0.82, 0.88)),
    ("LB7+8", "LLL-b1", "LB7+8", (0.1, -0.6, -0.8), (9, 12), (0.70, 0.78)),
    ("LLL-b2", "LLL-b1", None, (0.3, 0.3, -1.0), (5, 8), (0.82, 0.88)),
    ("LB9", "LLL-b2", "LB9", (0.8, 0.1, -0.6), (9, 12), (0.74, 0.80)),
    ("LB10", "LLL-b2", "LB10", (0.05, 0.8, -0.6), (9, 12), (0.74, 0.80)),
)


@dataclass
class _Node:
    key: str
    name: str | None
    start: NDArray[np.float64]
    end: NDArray[np.float64]
    r_start: float
    r_end: float
    generation: int
    plane_normal: NDArray[np.float64]
    segmental: bool = False
    children: list[_Node] = field(default_factory=list)

    @property
    def direction(self) -> NDArray[np.float64]:
        d = self.end - self.start
        return d / np.linalg.norm(d)


@dataclass(frozen=True)
class AirwayModel:
    """The phantom's airways: the centerline tree and one exact round cone per branch."""

    tree: AirwayTree
    lumen: tuple[RoundCone, ...]  # indexed by branch id
    vessels: tuple[RoundCone, ...]  # pulmonary arteries beside the intrapulmonary bronchi


def _unit(v) -> NDArray[np.float64]:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _jitter(rng: np.random.Generator, d: NDArray, sigma_rad: float) -> NDArray[np.float64]:
    axis = np.cross(d, rng.normal(size=3))
    return _unit(rotation_about_axis(axis, rng.normal(0.0, sigma_rad)) @ d)


def _perpendicular(d: NDArray) -> NDArray[np.float64]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return _unit(np.cross(d, helper))


def _kitaoka_angle(r: float) -> float:
    n = _DIAMETER_EXPONENT
    c = (1 + r ** (4 / n) - (1 - r) ** (4 / n)) / (2 * r ** (2 / n))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


class _Occupancy:
    """Sample points of the tubes placed so far, for clearance tests."""

    def __init__(self) -> None:
        self.points = np.zeros((0, 3))
        self.radii = np.zeros(0)
        self.owner: list[int] = []

    def add(self, node: _Node, uid: int) -> None:
        n = max(int(np.linalg.norm(node.end - node.start) / 1.0), 2)
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        pts = node.start + t * (node.end - node.start)
        r = (node.r_start + t[:, 0] * (node.r_end - node.r_start)) * (1 + 2 * WALL_FRACTION)
        self.points = np.vstack([self.points, pts])
        self.radii = np.concatenate([self.radii, r])
        self.owner.extend([uid] * len(pts))

    def clear(self, pts: NDArray, r_outer: float, ignore: set[int]) -> bool:
        if not len(self.points):
            return True
        keep = np.array([o not in ignore for o in self.owner])
        if not keep.any():
            return True
        d = np.linalg.norm(pts[:, None, :] - self.points[keep][None], axis=2)
        return bool(np.all(d > r_outer + self.radii[keep][None] + 0.8))


def grow_airways(rng: np.random.Generator, body: BodyModel, *, trachea_length_mm: float,
                 trachea_radius_mm: float, max_generation: int,
                 extra_branch_probability: float) -> AirwayModel:
    """Build the phantom's airway tree inside ``body`` (see the module docstring)."""
    carina = body.carina
    up = _unit([0.0, -np.sin(np.radians(rng.uniform(6, 12))), 1.0])  # trachea top is anterior
    down = -up
    trachea = _Node("Trachea", "Trachea", carina + trachea_length_mm * up, carina.copy(),
                    trachea_radius_mm, trachea_radius_mm * rng.uniform(0.95, 0.99), 0,
                    np.array([0.0, 1.0, 0.0]))
    nodes: dict[str, _Node] = {"Trachea": trachea}

    def child(parent: _Node, key: str, name: str | None, direction: NDArray, length: float,
              ratio: float) -> _Node:
        r0 = parent.r_end * ratio
        node = _Node(key, name, parent.end.copy(), parent.end + length * direction, r0,
                     r0 * rng.uniform(0.96, 0.99), parent.generation + 1,
                     _unit(np.cross(parent.direction, direction)))
        parent.children.append(node)
        nodes[key] = node
        return node

    # main bronchi: the right one shorter and steeper (smaller angle to the trachea axis)
    for key, angle_deg, side, length, ratio in (
        ("RMB", rng.uniform(20, 30), -1.0, rng.uniform(18, 25), rng.uniform(0.72, 0.80)),
        ("LMB", rng.uniform(38, 48), 1.0, rng.uniform(42, 52), rng.uniform(0.62, 0.70)),
    ):
        lateral = np.array([side, 0.0, 0.0])
        axis = _unit(np.cross(down, lateral))
        d = rotation_about_axis(axis, np.radians(angle_deg)) @ down
        d = _unit(d + np.array([0.0, np.tan(np.radians(rng.uniform(4, 10))), 0.0]))
        child(trachea, key, key, d, length, ratio)
    for key, parent, name, direction, lengths, ratios in _TABLE:
        d = _jitter(rng, _unit(direction), np.radians(7.0))
        length = 1.15 * rng.uniform(*lengths)
        node = child(nodes[parent], key, name, d, length, rng.uniform(*ratios))
        node.segmental = name is not None and name[:2] in ("RB", "LB")

    occupancy = _Occupancy()
    uid_of: dict[int, int] = {}
    for uid, node in enumerate(nodes.values()):
        uid_of[id(node)] = uid
        occupancy.add(node, uid)

    # grow below the segmental bronchi, breadth first
    queue = [n for n in nodes.values() if n.segmental]
    next_uid = len(nodes)
    while queue:
        parent = queue.pop(0)
        target = max(max_generation, _segmental_generation(parent) + 1)
        if rng.uniform() < extra_branch_probability:
            target += 1
        if parent.generation >= target or parent.r_end < _MIN_RADIUS_MM * 1.3:
            continue
        kids = _try_bifurcation(rng, parent, body, occupancy, uid_of)
        for kid in kids:
            kid.segmental = False
            kid_target_gen = target
            parent.children.append(kid)
            uid_of[id(kid)] = next_uid
            occupancy.add(kid, next_uid)
            next_uid += 1
            if kid.generation < kid_target_gen:
                queue.append(kid)
    return _to_model(trachea, body, rng)


def _segmental_generation(node: _Node) -> int:
    return node.generation - (0 if node.segmental else 1)


def _try_bifurcation(rng: np.random.Generator, parent: _Node, body: BodyModel,
                     occupancy: _Occupancy, uid_of: dict[int, int]) -> list[_Node]:
    d = parent.direction
    minor = rng.uniform(0.36, 0.5)
    r_major = parent.r_end * (1 - minor) ** (1 / _DIAMETER_EXPONENT)
    r_minor = parent.r_end * minor ** (1 / _DIAMETER_EXPONENT)
    th_major, th_minor = _kitaoka_angle(1 - minor), _kitaoka_angle(minor)
    base = parent.plane_normal - (parent.plane_normal @ d) * d
    base = _unit(base) if np.linalg.norm(base) > 1e-6 else _perpendicular(d)
    jitter = rng.normal(0.0, np.radians(15.0))
    ignore = {uid_of[id(parent)]}
    lengths = [rng.uniform(3.5, 4.5) * 2 * r for r in (r_major, r_minor)]
    for shrink in (1.0, 0.7):
        for turn_deg in (90, 60, 120, 30, 150, 0):
            for sign in (1.0, -1.0):
                n = rotation_about_axis(d, np.radians(turn_deg) + jitter) @ base
                e = sign * _unit(np.cross(n, d))
                dirs = (np.cos(th_major) * d + np.sin(th_major) * e,
                        np.cos(th_minor) * d - np.sin(th_minor) * e)
                kids = []
                for direction, r, length in zip(dirs, (r_major, r_minor), lengths, strict=True):
                    length = max(length * shrink, 3.0)
                    r_end = r * rng.uniform(0.96, 0.99)
                    if r_end < _MIN_RADIUS_MM:
                        return []
                    kid = _Node("", None, parent.end.copy(), parent.end + length * direction,
                                r, r_end, parent.generation + 1, _unit(n))
                    if not _fits(kid, body, occupancy, ignore):
                        break
                    kids.append(kid)
                if len(kids) == 2:
                    return kids
    return []


def _fits(kid: _Node, body: BodyModel, occupancy: _Occupancy, ignore: set[int]) -> bool:
    t = np.linspace(0.35, 1.0, 8)[:, None]
    pts = kid.start + t * (kid.end - kid.start)
    r_outer = kid.r_start * (1 + 2 * WALL_FRACTION)
    if np.any(body.lung_sdf(pts) > -(r_outer + 1.5)):
        return False
    return occupancy.clear(pts, r_outer, ignore)


def _to_model(root: _Node, body: BodyModel, rng: np.random.Generator) -> AirwayModel:
    order: list[_Node] = []
    queue = [root]
    while queue:
        n = queue.pop(0)
        order.append(n)
        queue.extend(n.children)
    index = {id(n): i for i, n in enumerate(order)}
    parent_of: dict[int, int | None] = {0: None}
    for n in order:
        for c in n.children:
            parent_of[index[id(c)]] = index[id(n)]
    branches, lumen, vessels = [], [], []
    for i, n in enumerate(order):
        pts = resample_polyline(np.stack([n.start, n.end]), 0.5)
        t = np.linspace(0.0, 1.0, len(pts))
        radii = n.r_start + t * (n.r_end - n.r_start)
        tangents = np.repeat(n.direction[None], len(pts), axis=0)
        branches.append(Branch(i, parent_of[i], tuple(index[id(c)] for c in n.children),
                               n.generation, n.name, pts, tangents, radii))
        lumen.append(RoundCone(tuple(n.start), tuple(n.end), n.r_start, n.r_end))
        if n.generation >= 2 and np.all(body.lung_sdf(np.stack([n.start, n.end])) < 0):
            side = _unit(np.cross(n.direction, n.plane_normal))
            if rng.uniform() < 0.5:
                side = -side
            rv0, rv1 = 0.85 * n.r_start, 0.85 * n.r_end
            offset = side * (n.r_start * (1 + 2 * WALL_FRACTION) + rv0 + 0.6)
            vessels.append(RoundCone(tuple(n.start + offset), tuple(n.end + offset), rv0, rv1))
    return AirwayModel(AirwayTree(tuple(branches)), tuple(lumen), tuple(vessels))
