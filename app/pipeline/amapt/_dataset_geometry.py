"""Camera poses inside the lumen and the AMAPT labels of a view (private to :mod:`.dataset`).

See :mod:`app.pipeline.amapt.dataset` for the rules; the code below implements them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.render import CameraModel
from app.pipeline.transforms import check_transform

__all__ = [
    "MAX_AIRWAYS",
    "FrameLabels",
    "LabelConfig",
    "LabelMaker",
    "PoseConfig",
    "SampledPose",
    "camera_pose",
    "sample_pose",
]

#: Airway ids the network addresses (the paper's upper limit, section II-A).
MAX_AIRWAYS = 300

SignedDistance = Callable[[NDArray[np.float64]], NDArray[np.float64]]


class DatasetError(ValueError):
    """Bad dataset input or a damaged dataset folder; the message names the file or field."""


# --- poses -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseConfig:
    """How camera poses are drawn inside the lumen (lengths in mm, angles in radians).

    Attributes
    ----------
    generation_weights : tuple of float
        Relative weight of branches of generation 0, 1, 2, ... (the traversal's main airways);
        generations beyond the tuple get ``deeper_weight``. A branch's chance is its weight
        times ``sqrt(length)`` (so the long trachea does not crowd out short lobar bronchi).
        The trachea weighs 2: it is one long branch, so at the square root its poses lay less
        than half as densely per mm as the main bronchi's, yet every survey drives its whole
        length and then the approach to the main carina. ``deeper_weight`` is 0.1: a tree has
        many more deep branches than main ones, so at 0.3 over half the poses lay beyond the
        lobar bronchi the survey drives. On the default phantom's plan the old weights put 47 %
        of the poses in generations 0-3 and 8 % in the trachea, these 75 % and 21 %. Deep
        airways are still labelled in every frame and still seen from poses of their own.
    min_radius_mm : float
        Branches whose median radius is below this are too narrow for a scope: never a pose
        (they are still labelled).
    max_offset_fraction : float
        The camera leaves the axis by ``f * (r - wall_clearance_mm)``, ``f = max * sqrt(U)``
        (uniform over the disc), in a uniform direction perpendicular to the airway.
    wall_clearance_mm : float
        The camera centre keeps at least ``min(wall_clearance_mm, r / 2)`` from the lumen
        surface (checked on the mesh when a signed distance is given).
    view_sigma_rad, view_max_rad : float
        The view direction tilts away from the local airway direction (tangent averaged over
        ``tangent_window_mm``) by a half-normal angle of this sigma, redrawn above the maximum,
        towards a uniform azimuth.
    retrograde_fraction : float
        Chance of looking proximally instead. 0 by default: the scope is advanced distally and
        its camera looks along its tip, so a retrograde view of the main airways does not occur
        in the traversal (the labels would be valid for one).
    turn_fraction : float
        Chance that a pose is a *turn*: the camera near a bifurcation, looking part of the way
        from the parent's direction to a child's, as the scope looks while it turns into that
        child. The child is drawn with the branch weights; the camera lies on the centerline
        from ``turn_before_mm`` before the child's first point (in the parent) to
        ``turn_after_mm`` after it (in the child), offset and tilted as any pose; the view axis
        turns from the parent's end direction toward the child's start direction (each
        averaged over ``tangent_window_mm``, the child's over twice that) by a uniform share
        of the angle between them, at most ``1 + s / turn_before_mm`` of it at ``s`` mm before
        the bifurcation (at least a quarter). Poses along the centerline alone look along it,
        so a sharp side branch such as a right upper lobe is seldom seen from where the scope
        must turn into it (0.25 by default; 0 draws exactly the poses of before).
    """

    generation_weights: tuple[float, ...] = (2.0, 1.0, 1.0, 1.0)
    deeper_weight: float = 0.1
    min_radius_mm: float = 1.0
    max_offset_fraction: float = 0.7
    wall_clearance_mm: float = 1.0
    view_sigma_rad: float = math.radians(15.0)
    view_max_rad: float = math.radians(40.0)
    retrograde_fraction: float = 0.0
    tangent_window_mm: float = 3.0
    turn_fraction: float = 0.25
    turn_before_mm: float = 12.0
    turn_after_mm: float = 6.0

    def __post_init__(self) -> None:
        if not 0 <= self.max_offset_fraction < 1:
            raise ValueError(f"max_offset_fraction must be in [0, 1), got "
                             f"{self.max_offset_fraction}")
        if not 0 <= self.retrograde_fraction <= 1:
            raise ValueError(f"retrograde_fraction must be in [0, 1], got "
                             f"{self.retrograde_fraction}")
        if self.view_sigma_rad < 0 or not 0 <= self.view_max_rad < math.pi / 2:
            raise ValueError("view_sigma_rad must be >= 0 and view_max_rad in [0, pi/2)")
        if min(self.generation_weights, default=0) < 0 or self.deeper_weight < 0:
            raise ValueError("generation weights must be non-negative")
        if not 0 <= self.turn_fraction <= 1:
            raise ValueError(f"turn_fraction must be in [0, 1], got {self.turn_fraction}")
        if self.turn_before_mm < 0 or self.turn_after_mm < 0:
            raise ValueError("turn_before_mm and turn_after_mm must be non-negative")


@dataclass(frozen=True)
class SampledPose:
    """One drawn camera pose and where it came from."""

    ct_T_cam: NDArray[np.float64]  # (4, 4), OpenCV camera in LPS mm
    branch_id: int
    point_index: int
    offset_mm: float
    tilt_rad: float
    retrograde: bool
    turn: bool = False
    given: bool = False  # a jittered copy of a given pose (see .given_poses), not a draw


def camera_pose(position_ct: NDArray, forward_ct: NDArray, roll_rad: float) -> NDArray[np.float64]:
    """``ct_T_cam`` of an OpenCV camera at ``position_ct`` looking along ``forward_ct``.

    At ``roll_rad = 0`` the image +x axis is the unit vector ``forward x a`` (``a`` the world
    axis least aligned with ``forward``); roll turns +x towards +y about the viewing axis.
    Columns of the rotation are (+x right, +y down, +z forward) in ``ct``.
    """
    z = np.asarray(forward_ct, dtype=np.float64)
    z = z / np.linalg.norm(z)
    a = np.eye(3)[int(np.argmin(np.abs(z)))]
    x0 = np.cross(z, a)
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(z, x0)
    x = math.cos(roll_rad) * x0 + math.sin(roll_rad) * y0
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = position_ct
    return m


def _perpendicular_basis(t: NDArray) -> tuple[NDArray, NDArray]:
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    u = np.cross(t, a)
    u /= np.linalg.norm(u)
    return u, np.cross(t, u)


def branch_weights(tree: AirwayTree, config: PoseConfig, max_airways: int = MAX_AIRWAYS,
                   absent: frozenset[int] = frozenset()) -> NDArray[np.float64]:
    """(n_branches,) probabilities of drawing each branch (0 where not addressable, narrow or
    ``absent`` from the scene's lumen)."""
    g = config.generation_weights
    w = np.zeros(len(tree))
    for br in tree.branches[:max_airways]:
        if float(np.median(br.radii)) < config.min_radius_mm or br.id in absent:
            continue
        gw = g[br.generation] if br.generation < len(g) else config.deeper_weight
        w[br.id] = gw * math.sqrt(max(br.length_mm, 1.0))
    if w.sum() <= 0:
        raise DatasetError("no branch is wide enough and weighted for camera poses "
                           f"(min_radius_mm={config.min_radius_mm})")
    return w / w.sum()


def _unit(v: NDArray) -> NDArray[np.float64] | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else None


def _slerp(a: NDArray, b: NDArray, u: float) -> NDArray[np.float64]:
    """The unit vector ``u`` of the way from unit ``a`` to unit ``b`` along the great circle."""
    omega = math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0)))
    if omega < 1e-6:
        return a.copy()
    if math.pi - omega < 1e-6:  # opposite: any great circle will do
        b = np.asarray(_perpendicular_basis(a)[0])
        omega = math.pi / 2
        u *= 2
    v = (math.sin((1 - u) * omega) * a + math.sin(u * omega) * b) / math.sin(omega)
    return v / np.linalg.norm(v)


def _place(br, i: int, axis: NDArray, rng: np.random.Generator, cfg: PoseConfig,
           signed_distance: SignedDistance | None, retrograde_fraction: float,
           turn: bool = False) -> SampledPose | None:
    """Offset, tilt and roll a camera at point ``i`` of branch ``br`` looking about ``axis``
    (the offset is perpendicular to ``axis``); None when no offset keeps the clearance."""
    u, v = _perpendicular_basis(axis)
    r = float(br.radii[i])
    clearance = min(cfg.wall_clearance_mm, r / 2)
    phi = rng.uniform(0, 2 * math.pi)
    offset = cfg.max_offset_fraction * math.sqrt(rng.random()) * max(r - clearance, 0.0)
    tilt = abs(rng.normal(0.0, cfg.view_sigma_rad)) if cfg.view_sigma_rad > 0 else 0.0
    while tilt > cfg.view_max_rad:
        tilt = abs(rng.normal(0.0, cfg.view_sigma_rad))
    psi = rng.uniform(0, 2 * math.pi)
    roll = rng.uniform(0, 2 * math.pi)
    retro = bool(rng.random() < retrograde_fraction)
    radial = math.cos(phi) * u + math.sin(phi) * v
    position = None
    for _halving in range(6):
        cand = br.points[i] + offset * radial
        if signed_distance is None or signed_distance(cand[None])[0] <= -clearance:
            position = cand
            break
        offset = offset / 2 if _halving < 4 else 0.0
    if position is None:
        return None
    ax = -axis if retro else axis
    forward = math.cos(tilt) * ax + math.sin(tilt) * (math.cos(psi) * u + math.sin(psi) * v)
    return SampledPose(camera_pose(position, forward, roll), br.id, i, float(offset),
                       float(tilt), retro, turn)


def _mean_direction(tangents: NDArray, fallback: NDArray) -> NDArray[np.float64]:
    """The unit mean of ``tangents``, or ``fallback`` where they cancel."""
    d = _unit(np.asarray(tangents, dtype=np.float64).sum(axis=0))
    return fallback if d is None else d


def _point_step(br) -> float:
    """Mean spacing of a branch's centerline points (mm)."""
    return max(br.length_mm / max(len(br.points) - 1, 1), 1e-6)


def _turn_pose(tree: AirwayTree, rng: np.random.Generator, cfg: PoseConfig,
               p_branch: NDArray, signed_distance: SignedDistance | None) -> SampledPose | None:
    """A camera turning from a parent into a child (see ``PoseConfig.turn_fraction``)."""
    w = np.array([p_branch[b.id] if b.parent_id is not None and b.parent_id >= 0 else 0.0
                  for b in tree.branches])
    if w.sum() <= 0:
        return None
    child = tree[int(rng.choice(len(w), p=w / w.sum()))]
    parent = tree[child.parent_id]
    s = rng.uniform(-cfg.turn_before_mm, cfg.turn_after_mm)
    br = parent if s < 0 else child
    k = int(round(s / _point_step(br)))
    i = max(len(br.points) - 1 + k, 0) if s < 0 else min(k, len(br.points) - 1)
    n = max(int(round(cfg.tangent_window_mm / _point_step(parent))), 1)
    pd = _mean_direction(parent.tangents[-n:], parent.tangents[-1])
    cn = max(int(round(2 * cfg.tangent_window_mm / _point_step(child))), 1)
    cd = _mean_direction(child.tangents[:cn], child.tangents[0])
    share = max(0.25, min(1.0, 1.0 + s / cfg.turn_before_mm)) if cfg.turn_before_mm > 0 \
        else 1.0
    axis = _slerp(pd, cd, float(rng.uniform(0.0, share)))
    return _place(br, i, axis, rng, cfg, signed_distance, 0.0, turn=True)


def sample_pose(tree: AirwayTree, rng: np.random.Generator, config: PoseConfig | None = None, *,
                signed_distance: SignedDistance | None = None,
                weights: NDArray | None = None, max_tries: int = 50) -> SampledPose:
    """Draw a camera pose inside the lumen (see :class:`PoseConfig` for the distributions).

    ``signed_distance`` maps (N, 3) LPS points to mm (negative inside the lumen); without it
    only the tree radius bounds the offset. An offset that fails the clearance is halved (down
    to the axis); a centerline point that fails it is redrawn, ``max_tries`` times at most.
    With ``turn_fraction`` 0 no extra random number is drawn: the poses are those of before.
    """
    cfg = config or PoseConfig()
    p_branch = branch_weights(tree, cfg) if weights is None else weights
    for _ in range(max_tries):
        if cfg.turn_fraction > 0 and rng.random() < cfg.turn_fraction:
            pose = _turn_pose(tree, rng, cfg, p_branch, signed_distance)
            if pose is not None:
                return pose
            continue
        br = tree[int(rng.choice(len(p_branch), p=p_branch))]
        i = int(rng.integers(len(br.points)))
        half = max(int(round(cfg.tangent_window_mm / 0.5)), 0)
        t = _mean_direction(br.tangents[max(i - half, 0): i + half + 1], br.tangents[i])
        pose = _place(br, i, t, rng, cfg, signed_distance, cfg.retrograde_fraction)
        if pose is not None:
            return pose
    raise DatasetError(f"no camera pose inside the lumen after {max_tries} tries: the tree's "
                       "centerline lies outside the lumen mesh (is the mesh from the same plan?)")


# --- labels ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LabelConfig:
    """The visibility rule (see :mod:`app.pipeline.amapt.dataset`).

    Attributes
    ----------
    max_distance_mm : float
        Farthest visible centerline point (Euclidean distance from the camera centre; 4 cm in
        the paper).
    min_depth_mm : float
        A point must be at least this far in front of the camera (z in ``cam``).
    occlusion_tolerance_fraction : float
        A point is occluded when the rendered wall at its pixel is nearer than its depth by more
        than this fraction of the local lumen radius.
    neighbourhood_px : int
        The wall depth compared is the farthest in a (2n + 1)^2 window around the pixel (a
        one-pixel allowance for rays that graze a silhouette).
    """

    max_distance_mm: float = 40.0
    min_depth_mm: float = 0.1
    occlusion_tolerance_fraction: float = 0.3
    neighbourhood_px: int = 1


@dataclass(frozen=True, eq=False)
class FrameLabels:
    """AMAPT labels of one view for airway ids ``0 .. A-1``.

    Attributes
    ----------
    is_vis, sub_vis : (A,) bool
    position_mm : (A, 3) float64
        Furthest visible centerline point in ``cam`` (mm); zeros where not visible.
    direction : (A, 3) float64
        Unit distal tangent there, in ``cam``; zeros where not visible.
    ref_px : (A, 2) float64
        (column, row) of that point in the (distorted) image; NaN where not visible.
    point_index : (A,) int64
        Its index along the branch; -1 where not visible.
    """

    is_vis: NDArray[np.bool_]
    sub_vis: NDArray[np.bool_]
    position_mm: NDArray[np.float64]
    direction: NDArray[np.float64]
    ref_px: NDArray[np.float64]
    point_index: NDArray[np.int64]


class LabelMaker:
    """Computes :class:`FrameLabels` for one tree and camera (the centerline stacked once)."""

    def __init__(self, tree: AirwayTree, camera: CameraModel, config: LabelConfig | None = None,
                 *, max_airways: int = MAX_AIRWAYS, absent: frozenset[int] = frozenset()
                 ) -> None:
        """``absent``: ids of branches the scene's lumen leaves out (never visible; a branch
        whose children are all absent has no bifurcation to see)."""
        self.camera = camera
        self.config = config or LabelConfig()
        self.max_airways = int(max_airways)
        branches = tree.branches[:max_airways]
        self._points = np.concatenate([b.points for b in branches])
        self._tangents = np.concatenate([b.tangents for b in branches])
        self._radii = np.concatenate([b.radii for b in branches])
        self._bid = np.concatenate([np.full(len(b.points), b.id) for b in branches])
        self._idx = np.concatenate([np.arange(len(b.points)) for b in branches])
        ends = np.cumsum([len(b.points) for b in branches]) - 1
        self._last = ends  # global index of each branch's distal (bifurcation) point
        self._has_children = np.array([any(c not in absent for c in b.child_ids)
                                       for b in branches])
        self._present = ~np.isin(self._bid, np.fromiter(absent, dtype=np.int64, count=len(absent)))
        self._n = len(branches)

    def visible_points(self, ct_T_cam: NDArray, depth_mm: NDArray, lens=None
                       ) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
        """Per stacked centerline point: visible?, position in ``cam`` (mm), image pixel."""
        cam, cfg = self.camera, self.config
        m = check_transform(ct_T_cam, "ct_T_cam")
        depth = np.asarray(depth_mm, dtype=np.float32)
        if depth.shape != (cam.height, cam.width):
            raise ValueError(f"depth_mm must have shape {(cam.height, cam.width)}, got "
                             f"{depth.shape}")
        p_cam = (self._points - m[:3, 3]) @ m[:3, :3]
        z = p_cam[:, 2]
        cand = ((z > cfg.min_depth_mm) & (np.linalg.norm(p_cam, axis=1) <= cfg.max_distance_mm)
                & self._present)
        k = cam.K
        zs = np.where(cand, z, 1.0)
        px = np.stack([k[0, 0] * p_cam[:, 0] / zs + k[0, 2], k[1, 1] * p_cam[:, 1] / zs + k[1, 2]],
                      axis=1)
        col, row = np.rint(px[:, 0]), np.rint(px[:, 1])
        cand &= (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        out_px = px
        if lens is not None and not lens.is_identity:
            out_px = lens.distort_px(px)
            cand &= ((out_px[:, 0] >= -0.5) & (out_px[:, 0] < cam.width - 0.5)
                     & (out_px[:, 1] >= -0.5) & (out_px[:, 1] < cam.height - 0.5))
        wall = np.where(np.isfinite(depth), depth, np.float32(1e9))
        n = int(cfg.neighbourhood_px)
        if n > 0:
            wall = cv2.dilate(wall, np.ones((2 * n + 1, 2 * n + 1), np.uint8))
        c_i = np.where(cand, col, 0).astype(np.int64)
        r_i = np.where(cand, row, 0).astype(np.int64)
        tol = cfg.occlusion_tolerance_fraction * self._radii
        visible = cand & (wall[r_i, c_i] >= z - tol)
        return visible, p_cam, out_px

    def __call__(self, ct_T_cam: NDArray, depth_mm: NDArray, lens=None) -> FrameLabels:
        """Labels of the view from ``ct_T_cam`` whose rendered linear depth is ``depth_mm``.

        ``lens`` (a :class:`~._dataset_appearance.LensDistortion`) moves the pixels, and a point
        must fall inside the distorted image as well; the depth is the pinhole render's.
        """
        a = self.max_airways
        visible, p_cam, px = self.visible_points(ct_T_cam, depth_mm, lens)
        g = np.arange(len(visible))
        best = np.full(self._n, -1, dtype=np.int64)
        np.maximum.at(best, self._bid[visible], g[visible])  # distal-most visible point
        is_vis = np.zeros(a, bool)
        sub_vis = np.zeros(a, bool)
        pos = np.zeros((a, 3))
        direc = np.zeros((a, 3))
        ref = np.full((a, 2), np.nan)
        pidx = np.full(a, -1, dtype=np.int64)
        ok = best >= 0
        ids = np.nonzero(ok)[0]
        sel = best[ok]
        is_vis[ids] = True
        sub_vis[: self._n] = visible[self._last] & self._has_children
        pos[ids] = p_cam[sel]
        r = np.asarray(ct_T_cam, dtype=np.float64)[:3, :3]
        d = self._tangents[sel] @ r
        direc[ids] = d / np.linalg.norm(d, axis=1, keepdims=True)
        ref[ids] = px[sel]
        pidx[ids] = self._idx[sel]
        return FrameLabels(is_vis, sub_vis, pos, direc, ref, pidx)
