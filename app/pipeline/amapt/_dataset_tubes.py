"""Tube models of a planned airway tree (private to :mod:`.dataset`).

A network trained on frames of one lumen mesh learns that mesh's own surface, down to the
fraction-of-a-millimetre relief the segmentation and marching cubes left on it, and uses it to
tell airways apart. Smooth reshaping (:mod:`._dataset_shape`) moves the relief but keeps the
mesh's vertices and faces, and the network still found it: shown another surface of the same
airways (on the default phantom the true one, within 0.4 mm of the plan's at 90 % of its
vertices), its scores fell from those on the plan's own mesh to those of a new patient.

Some training scenes are therefore rebuilt from the plan's centerline tree alone, a surface the
plan's mesh has never been: every branch a chain of round cones through its centerline points
(the tree's radii, median-filtered and smoothed along the branch, times a random factor per
branch), the lumen their union, meshed by marching cubes of its exact distance on a grid of
random step. Each copy has its own cone spacing, radii and triangulation, so no two share a
relief; where two daughters leave their parent their cones cross in a crease. The tree is the
plan's own, so every label holds unchanged.

The deep end of a plan's tree is the least sure part of it: the segmentation cuts thin airways
short, splits them early or misses them, so a patient's branches past the segmental airways
seldom match the plan's. Shown them, a network learns to tell a segmental airway from its
neighbours by the plan's own deep branches it sees ahead (on the default phantom: leave out
the tube model's branches past generation 4 and a network trained without this finds three
segmental airways from inside in 1-9 of 41-47 frames each instead of 23-29). Tube models can
therefore leave out deep subtrees (``TubeConfig.prune_probability``); what a copy leaves out is not
labelled visible in its frames and gets no camera poses.

The other side of the same uncertainty: a segmented leaf is seldom where the patient's airway
ends. On the default phantom the plan's lumen lacks a quarter of the true surface of
generations 6 and 7, where the true airways run on past the plan's blind ends. Tube models can
therefore grow made-up airways past the plan's leaves (``TubeConfig.grow_probability``): a
tapering stem along the leaf's last tangent, often dividing in two, so that whether a deep
branch ends, and how it goes on, tells nothing. The growth has no airway id: it is never
labelled and gets no poses, and it does not change the labels of the plan's airways other than
by what it hides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter1d, median_filter

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.phantom import cones_mesh
from app.pipeline.sdf import RoundCone

__all__ = ["TubeConfig", "draw_tube_mesh", "grown_airways", "pruned_subtrees", "tree_cones"]

#: radii below this (mm) are raised to it: a tube thinner than the grid would break apart
MIN_RADIUS_MM = 0.5


@dataclass(frozen=True)
class TubeConfig:
    """How often and how tube-model scenes are drawn (ranges are uniform, inclusive; mm).

    Attributes
    ----------
    fraction : float
        Share of the reshaped scenes built on a tube model instead of the plan's mesh.
    spacing_mm : (float, float)
        Distance between the centerline points that bound one cone.
    radius_smoothing_mm : (float, float)
        Gaussian width (along the branch) that smooths each branch's radii after a 5-point
        median: a distance-transform radius jumps by a voxel from one point to the next, and a
        chain of cones would show every jump as a ring.
    radius_factor : (float, float)
        Factor on each branch's radii (one draw per branch). A distance-transform radius, the
        largest sphere inside the segmented voxels, falls short of the wall by up to half a
        voxel, so the range reaches above 1 more than below.
    wall_offset_mm : (float, float)
        Added to every radius of a copy (one draw per copy, after the factor). A tree's
        radii are the distance transform's largest inscribed spheres, measured from a
        centerline a fraction of a voxel off the true axis, so they fall short of the wall:
        on the default phantom's plan (0.8 x 0.8 x 1 mm voxels) by 0.3-0.5 mm (median per
        generation 0-3), while its mesh lies only 0.10-0.12 mm inside the true wall. Every
        copy drawn at or below the plan's radii would teach the network a narrower lumen than
        the patient's.
    step_mm : (float, float)
        The marching-cubes grid step.
    prune_probability : float
        Chance that a branch of generation ``prune_from_generation`` or deeper is left out of
        a copy with everything beyond it (one draw per such branch; 0: every branch built).
    prune_from_generation : int
        The shallowest generation that may be left out.
    grow_probability : float
        Chance that a leaf of the copy (a branch of generation ``grow_from_generation`` or
        deeper with none of its children built) is continued by a made-up airway
        (:func:`grown_airways`; 0: never).
    grow_from_generation : int
        The shallowest generation whose leaves may grow.
    """

    fraction: float = 0.5
    spacing_mm: tuple[float, float] = (0.75, 2.5)
    radius_smoothing_mm: tuple[float, float] = (2.0, 8.0)
    radius_factor: tuple[float, float] = (0.95, 1.15)
    wall_offset_mm: tuple[float, float] = (0.0, 0.6)
    step_mm: tuple[float, float] = (0.5, 0.8)
    prune_probability: float = 0.0
    prune_from_generation: int = 5
    grow_probability: float = 0.0
    grow_from_generation: int = 4

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {self.fraction}")
        for name in ("spacing_mm", "radius_smoothing_mm", "radius_factor", "step_mm"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be 0 < low <= high, got {(lo, hi)}")
        lo, hi = self.wall_offset_mm
        if not 0 <= lo <= hi:
            raise ValueError(f"wall_offset_mm must be 0 <= low <= high, got {(lo, hi)}")
        if not 0.0 <= self.prune_probability <= 1.0:
            raise ValueError(f"prune_probability must be in [0, 1], got {self.prune_probability}")
        if self.prune_from_generation < 1:
            raise ValueError("prune_from_generation must be >= 1 (the trachea stays), got "
                             f"{self.prune_from_generation}")
        if not 0.0 <= self.grow_probability <= 1.0:
            raise ValueError(f"grow_probability must be in [0, 1], got {self.grow_probability}")
        if self.grow_from_generation < 1:
            raise ValueError("grow_from_generation must be >= 1, got "
                             f"{self.grow_from_generation}")


def tree_cones(tree: AirwayTree, *, spacing_mm: float = 1.0, smoothing_mm: float = 0.0,
               radius_factors: np.ndarray | None = None,
               radius_offset_mm: float = 0.0,
               leave_out: frozenset[int] = frozenset()) -> tuple[RoundCone, ...]:
    """Round cones along every branch of ``tree``, between centerline points about
    ``spacing_mm`` apart (each branch's first and last point kept, so a child starts where its
    parent ends). The radii are median-filtered over 5 points, smoothed by a Gaussian of
    ``smoothing_mm`` along the branch (0: not), multiplied by ``radius_factors[branch
    index]`` (default 1) and widened by ``radius_offset_mm``. Branch ids in ``leave_out`` get
    no cones."""
    if spacing_mm <= 0:
        raise ValueError(f"spacing_mm must be > 0, got {spacing_mm}")
    cones: list[RoundCone] = []
    for k, b in enumerate(tree.branches):
        pts = np.asarray(b.points, dtype=np.float64)
        if len(pts) == 0 or b.id in leave_out:
            continue
        radii = np.asarray(b.radii, dtype=np.float64)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        if len(radii) >= 5:
            radii = median_filter(radii, size=5, mode="nearest")
        if smoothing_mm > 0 and len(radii) > 1 and arc[-1] > 0:
            sigma_points = smoothing_mm / (arc[-1] / (len(radii) - 1))
            radii = gaussian_filter1d(radii, sigma_points, mode="nearest")
        factor = 1.0 if radius_factors is None else float(radius_factors[k])
        radii = np.maximum(radii * factor + radius_offset_mm, MIN_RADIUS_MM)
        n = max(int(round(arc[-1] / spacing_mm)), 1)
        keep = np.searchsorted(arc, np.linspace(0.0, arc[-1], n + 1)).clip(0, len(pts) - 1)
        keep = np.unique(np.concatenate([[0], keep, [len(pts) - 1]]))
        if len(keep) == 1:  # a one-point branch: a sphere
            keep = np.array([0, 0])
        for i, j in zip(keep[:-1], keep[1:], strict=True):
            cones.append(RoundCone(tuple(pts[i]), tuple(pts[j]),  # type: ignore[arg-type]
                                   float(radii[i]), float(radii[j])))
    if not cones:
        raise ValueError("the tree has no centerline points to build tubes on")
    return tuple(cones)


def pruned_subtrees(rng: np.random.Generator, tree: AirwayTree, probability: float,
                    from_generation: int) -> frozenset[int]:
    """Ids of the branches left out when each branch of generation ``from_generation`` or
    deeper is dropped, with its subtree, with ``probability`` (no draw when it is 0)."""
    if probability <= 0:
        return frozenset()
    gone: set[int] = set()
    for b in tree.branches:  # parents come before their children
        parent_gone = b.parent_id is not None and b.parent_id in gone
        drop = b.generation >= from_generation and rng.random() < probability
        if parent_gone or drop:
            gone.add(b.id)
    return frozenset(gone)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _turned(rng: np.random.Generator, direction: np.ndarray, angle_rad: float) -> np.ndarray:
    """``direction`` turned by ``angle_rad`` toward a random perpendicular."""
    d = _unit(direction)
    side = _unit(np.cross(d, rng.normal(size=3)))
    return _unit(np.cos(angle_rad) * d + np.sin(angle_rad) * side)


#: made-up airways: stem length, stem bend, chance of dividing, daughters' angle and length
GROW_STEM_MM = (5.0, 15.0)
GROW_BEND_DEG = 15.0
GROW_DIVIDE = 0.6
GROW_DAUGHTER_DEG = (20.0, 45.0)
GROW_DAUGHTER_MM = (4.0, 10.0)


def grown_airways(rng: np.random.Generator, tree: AirwayTree, probability: float,
                  from_generation: int, leave_out: frozenset[int] = frozenset(), *,
                  radius_offset_mm: float = 0.0) -> tuple[RoundCone, ...]:
    """Made-up continuations of the leaves of ``tree`` without ``leave_out``: each branch of
    generation ``from_generation`` or deeper whose children are all left out (or that has
    none) is continued, with ``probability``, by a stem along its last tangent (bent by up to
    ``GROW_BEND_DEG``, 0.7-0.9 of the leaf's end radius tapering by a sixth) that divides, with
    chance ``GROW_DIVIDE``, into two narrower daughters on opposite sides. Radii are widened by
    ``radius_offset_mm`` like the tree's (:func:`tree_cones`)."""
    if probability <= 0:
        return ()
    cones: list[RoundCone] = []

    def cone(a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> None:
        cones.append(RoundCone(tuple(a), tuple(b),  # type: ignore[arg-type]
                               max(ra + radius_offset_mm, MIN_RADIUS_MM),
                               max(rb + radius_offset_mm, MIN_RADIUS_MM)))

    for b in tree.branches:
        if (b.id in leave_out or b.generation < from_generation or len(b.points) < 2
                or not all(c in leave_out for c in b.child_ids)):
            continue
        if rng.random() >= probability:
            continue
        end = np.asarray(b.points[-1], dtype=np.float64)
        r0 = float(np.median(np.asarray(b.radii)[-5:])) * float(rng.uniform(0.7, 0.9))
        length = float(rng.uniform(*GROW_STEM_MM))
        bend = np.radians(GROW_BEND_DEG)
        d1 = _turned(rng, b.tangents[-1], float(rng.uniform(0, bend)))
        mid = end + 0.5 * length * d1
        d2 = _turned(rng, d1, float(rng.uniform(0, bend)))
        tip = mid + 0.5 * length * d2
        r_mid, r_tip = r0 * 11 / 12, r0 * 5 / 6
        cone(end, mid, r0, r_mid)
        cone(mid, tip, r_mid, r_tip)
        if rng.random() < GROW_DIVIDE:
            side = _unit(np.cross(d2, rng.normal(size=3)))
            for sign in (1.0, -1.0):
                a = np.radians(float(rng.uniform(*GROW_DAUGHTER_DEG)))
                d = _unit(np.cos(a) * d2 + sign * np.sin(a) * side)
                r = r_tip * float(rng.uniform(0.65, 0.85))
                cone(tip, tip + float(rng.uniform(*GROW_DAUGHTER_MM)) * d, r, 0.8 * r)
    return tuple(cones)


def draw_tube_mesh(rng: np.random.Generator, tree: AirwayTree, config: TubeConfig
                   ) -> tuple[trimesh.Trimesh, frozenset[int]]:
    """A tube-model lumen of ``tree`` with its parameters drawn from ``config``, and the ids
    of the branches it leaves out."""
    spacing = float(rng.uniform(*config.spacing_mm))
    smoothing = float(rng.uniform(*config.radius_smoothing_mm))
    factors = rng.uniform(*config.radius_factor, size=len(tree.branches))
    step = float(rng.uniform(*config.step_mm))
    offset = float(rng.uniform(*config.wall_offset_mm))
    gone = pruned_subtrees(rng, tree, config.prune_probability, config.prune_from_generation)
    cones = tree_cones(tree, spacing_mm=spacing, smoothing_mm=smoothing,
                       radius_factors=factors, radius_offset_mm=offset, leave_out=gone)
    if config.grow_probability > 0:  # no draw otherwise: the copies stay as they were
        cones += grown_airways(rng, tree, config.grow_probability, config.grow_from_generation,
                               gone, radius_offset_mm=offset)
    return cones_mesh(cones, step), gone
