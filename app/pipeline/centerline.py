"""Airway mask -> centerline tree (:class:`~app.pipeline.airway_tree.AirwayTree`).

Steps, every length in mm:

1. crop the mask to its bounding box and resample it to an isotropic grid in the volume's own
   axes (spacing clipped to 0.5-1.0 mm) by linear interpolation of the mask and a 0.5 cut;
2. skeletonize (scikit-image, Lee's 3-D thinning); the lumen radius at each skeleton voxel is the
   Euclidean distance to the nearest background voxel;
3. build the 26-neighbour voxel graph and take its shortest-path tree from the root, the
   skeleton end point highest in the patient (+z in LPS, from ``ct_T_ijk``, not the array order):
   this removes skeleton loops;
4. prune terminal spurs shorter than max(3 mm, 1.5 x the radius where they join), repeatedly;
   collapse internal segments shorter than the local radius (two skeleton junctions of one
   bifurcation) and merge chains through single-child points (degree-2 merging);
5. order the branches breadth-first from the trachea (children from patient right to left),
   give generations, smooth each centerline (Gaussian, sigma 1.5 mm, end points fixed), resample
   it at 0.5 mm, and take distal tangents and radii along it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import networkx as nx
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.morphology import skeletonize

from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline
from app.pipeline.volume import voxel_spacing_mm

__all__ = ["CenterlineConfig", "CenterlineError", "extract_centerline_tree"]

Progress = Callable[[float, str], None]


class CenterlineError(ValueError):
    """The mask does not give a usable airway tree."""


@dataclass(frozen=True)
class CenterlineConfig:
    """Parameters of :func:`extract_centerline_tree` (all lengths in mm)."""

    iso_spacing_min_mm: float = 0.5
    iso_spacing_max_mm: float = 1.0
    spur_min_mm: float = 3.0
    spur_radius_factor: float = 1.5
    internal_merge_factor: float = 1.0
    smoothing_sigma_mm: float = 1.5
    point_step_mm: float = 0.5
    #: the root is the highest skeleton end at least this fraction of the widest radius wide
    root_radius_fraction: float = 0.5


def _resample_isotropic(mask: NDArray[np.bool_], ct_T_ijk: NDArray, step_mm: float
                        ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Crop to the mask's box and resample to cubic voxels of ``step_mm`` (same axes)."""
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(axis=0) - 2, 0)
    hi = np.minimum(idx.max(axis=0) + 3, mask.shape)
    crop = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    spacing = voxel_spacing_mm(ct_T_ijk)
    factor = spacing / step_mm
    out_shape = np.maximum(np.round((np.array(crop.shape) - 1) * factor).astype(int) + 1, 1)
    coords = [np.arange(n) / f for n, f in zip(out_shape, factor, strict=True)]
    if np.allclose(factor, 1.0):
        iso = crop.copy()
    else:
        iso = np.zeros(tuple(out_shape), dtype=bool)
        src = crop.astype(np.float32)
        # slab by slab along the last axis to bound memory
        gi, gj = np.meshgrid(coords[0], coords[1], indexing="ij")
        for k, ck in enumerate(coords[2]):
            pts = np.stack([gi, gj, np.full_like(gi, ck)])
            iso[:, :, k] = ndimage.map_coordinates(src, pts, order=1, mode="nearest") >= 0.5
    iso_T_ijk = np.eye(4)
    iso_T_ijk[:3, :3] = ct_T_ijk[:3, :3] @ np.diag(1.0 / factor)
    iso_T_ijk[:3, 3] = ct_T_ijk[:3, :3] @ lo + ct_T_ijk[:3, 3]
    return iso, iso_T_ijk


_OFFSETS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                     if (a, b, c) > (0, 0, 0)])


def _voxel_graph(skel: NDArray[np.bool_], step_mm: float) -> tuple[nx.Graph, NDArray[np.int64]]:
    coords = np.argwhere(skel)
    index = np.full(skel.shape, -1, dtype=np.int64)
    index[tuple(coords.T)] = np.arange(len(coords))
    g = nx.Graph()
    g.add_nodes_from(range(len(coords)))
    padded = np.pad(index, 1, constant_values=-1)
    for off in _OFFSETS:
        nb = padded[tuple((coords + 1 + off).T)]
        ok = nb >= 0
        w = float(np.linalg.norm(off)) * step_mm
        g.add_weighted_edges_from((int(a), int(b), w) for a, b in
                                  zip(np.nonzero(ok)[0], nb[ok], strict=True))
    return g, coords


@dataclass
class _Seg:
    """A branch under construction: voxel ids from its proximal junction to its end."""

    voxels: list[int]
    children: list[_Seg]


def _segments(children_of: dict[int, list[int]], root: int) -> _Seg:
    def walk(start: int, prefix: list[int]) -> _Seg:
        path = prefix + [start]
        node = start
        while len(children_of.get(node, [])) == 1:
            node = children_of[node][0]
            path.append(node)
        seg = _Seg(path, [])
        seg.children = [walk(c, [node]) for c in children_of.get(node, [])]
        return seg

    return walk(root, [])


def _length(voxels: list[int], coords_mm: NDArray) -> float:
    p = coords_mm[voxels]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _prune(seg: _Seg, coords_mm: NDArray, radius: NDArray, cfg: CenterlineConfig) -> bool:
    """Remove short terminal spurs below ``seg`` (repeatedly); return True if anything changed."""
    changed = False
    for c in seg.children:
        changed |= _prune(c, coords_mm, radius, cfg)
    if len(seg.children) >= 2:
        junction_r = float(radius[seg.voxels[-1]])
        limit = max(cfg.spur_min_mm, cfg.spur_radius_factor * junction_r)
        keep = [c for c in seg.children
                if c.children or _length(c.voxels, coords_mm) >= limit]
        if not keep:  # every child is short: keep the longest one
            keep = [max(seg.children, key=lambda c: _length(c.voxels, coords_mm))]
        changed |= len(keep) != len(seg.children)
        seg.children = keep
    if len(seg.children) == 1:  # degree-2 merge
        only = seg.children[0]
        seg.voxels = seg.voxels + only.voxels[1:]
        seg.children = only.children
        changed = True
    return changed


def _collapse_internal(seg: _Seg, coords_mm: NDArray, radius: NDArray,
                       cfg: CenterlineConfig) -> None:
    """Short internal segments (two junctions of one bifurcation) hand their children up."""
    for c in seg.children:
        _collapse_internal(c, coords_mm, radius, cfg)
    out = []
    for c in seg.children:
        r = float(radius[seg.voxels[-1]])
        if c.children and _length(c.voxels, coords_mm) < cfg.internal_merge_factor * r:
            for gc in c.children:
                gc.voxels = [seg.voxels[-1]] + c.voxels[1:] + gc.voxels[1:]
                out.append(gc)
        else:
            out.append(c)
    seg.children = out


def _smooth(points: NDArray, cfg: CenterlineConfig) -> NDArray[np.float64]:
    p = resample_polyline(points, cfg.point_step_mm)
    if len(p) < 4:
        return p
    t = np.linspace(0.0, 1.0, len(p))[:, None]
    line = p[0] + t * (p[-1] - p[0])
    resid = ndimage.gaussian_filter1d(p - line, cfg.smoothing_sigma_mm / cfg.point_step_mm,
                                      axis=0, mode="constant")
    resid -= resid[0] + t * (resid[-1] - resid[0])  # keep both end points exactly
    return resample_polyline(line + resid, cfg.point_step_mm)


def _drop_openings(seg: _Seg, coords_mm: NDArray, radius: NDArray, openings: cKDTree,
                   margin_mm: float) -> None:
    """Remove the end branches that end at an opening to the outside (a stoma): there the
    lumen does not end inside the body, it leaves it."""
    for c in seg.children:
        _drop_openings(c, coords_mm, radius, openings, margin_mm)
    def leaves(c: _Seg) -> bool:
        end = c.voxels[-1]
        return not c.children and openings.query(coords_mm[end])[0] <= radius[end] + margin_mm
    if seg.children:
        seg.children = [c for c in seg.children if not leaves(c)] or seg.children[:1]


def extract_centerline_tree(mask: NDArray[np.bool_], ct_T_ijk: NDArray, *,
                            config: CenterlineConfig | None = None,
                            progress: Progress | None = None,
                            openings_ct: NDArray | None = None) -> AirwayTree:
    """The centerline tree of an airway mask (see the module docstring for the steps).

    Parameters
    ----------
    mask : (I, J, K) bool
        One connected airway tree on the CT grid.
    ct_T_ijk : (4, 4) float
        Voxel index -> LPS mm.
    openings_ct : (M, 3) float, optional
        Where the lumen leaves the body (a stoma, LPS mm): a branch ending there is not an
        airway and is left out (see
        :attr:`app.pipeline.segmentation.AirwaySegmentation.openings_ct`).

    Returns
    -------
    AirwayTree
        Branches breadth-first from the trachea, without anatomical names (see
        :func:`app.pipeline.airway_names.name_branches`).

    Raises
    ------
    CenterlineError
        For an empty mask, or one whose skeleton has no branch long enough to be a trachea.
    """
    cfg = config or CenterlineConfig()
    report = progress or (lambda f, m: None)
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3 or not mask.any():
        raise CenterlineError("the airway mask is empty: nothing to extract a centerline from")
    m = np.asarray(ct_T_ijk, dtype=np.float64)
    spacing = voxel_spacing_mm(m)
    step = float(np.clip(spacing.min(), cfg.iso_spacing_min_mm, cfg.iso_spacing_max_mm))
    report(0.05, f"resampling the mask to {step:.2f} mm voxels")
    iso, iso_T_ijk = _resample_isotropic(mask, m, step)
    report(0.25, "skeletonizing")
    skel = skeletonize(iso).astype(bool)
    if skel.sum() < 3:
        raise CenterlineError("the airway mask is too small to have a centerline")
    report(0.55, "measuring radii")
    edt = ndimage.distance_transform_edt(iso, sampling=step)
    g, coords = _voxel_graph(skel, step)
    coords_mm = coords @ iso_T_ijk[:3, :3].T + iso_T_ijk[:3, 3]
    radius = np.maximum(edt[tuple(coords.T)], 0.5 * step)
    # the largest connected piece of the skeleton is the tree
    comp = max(nx.connected_components(g), key=len)
    g = g.subgraph(comp)
    ends = [n for n in g.nodes if g.degree[n] <= 1] or list(g.nodes)
    # the root is the highest end of trachea calibre: where the field of view cuts the
    # trachea, its thinned end lies a radius below the cut, and an apical bronchus can end
    # higher; it is thin, the trachea is not
    wide = cfg.root_radius_fraction * float(np.max(radius[list(g.nodes)]))
    root = max([n for n in ends if radius[n] >= wide] or ends, key=lambda n: coords_mm[n, 2])
    report(0.65, "building the branch graph")
    pred = nx.dijkstra_predecessor_and_distance(g, root)[0]
    children_of: dict[int, list[int]] = {}
    for node, ps in pred.items():
        if ps:
            children_of.setdefault(ps[0], []).append(node)
    tree_root = _segments(children_of, root)
    if openings_ct is not None and len(openings_ct):
        _drop_openings(tree_root, coords_mm, radius, cKDTree(np.asarray(openings_ct)),
                       2.0 * step)
    for _ in range(50):
        if not _prune(tree_root, coords_mm, radius, cfg):
            break
    _collapse_internal(tree_root, coords_mm, radius, cfg)
    while _prune(tree_root, coords_mm, radius, cfg):
        pass
    report(0.85, "smoothing centerlines")
    tree = _to_tree(tree_root, coords_mm, radius, cfg)
    report(1.0, f"{len(tree)} branches")
    return tree


def _to_tree(root: _Seg, coords_mm: NDArray, radius: NDArray, cfg: CenterlineConfig
             ) -> AirwayTree:
    order: list[_Seg] = []
    queue = [root]
    while queue:
        s = queue.pop(0)
        # children from patient right (-x) to left (+x), by where they end
        s.children.sort(key=lambda c: coords_mm[c.voxels[-1], 0])
        order.append(s)
        queue.extend(s.children)
    index = {id(s): i for i, s in enumerate(order)}
    parent = {index[id(c)]: i for i, s in enumerate(order) for c in s.children}
    smoothed: dict[int, NDArray] = {}
    branches = []
    for i, s in enumerate(order):
        raw = coords_mm[s.voxels]
        if i in parent:  # start exactly at the parent's smoothed end point
            raw = np.vstack([smoothed[parent[i]][-1], raw[1:]]) if len(raw) > 1 else raw
        if len(raw) < 2:
            raw = np.vstack([raw, raw + 1e-3])
        pts = _smooth(raw, cfg)
        smoothed[i] = pts
        # radius: nearest skeleton voxel of this branch
        vox_mm = coords_mm[s.voxels]
        nearest = np.argmin(np.linalg.norm(pts[:, None] - vox_mm[None], axis=2), axis=1)
        r = ndimage.gaussian_filter1d(radius[np.asarray(s.voxels)][nearest], 2.0, mode="nearest")
        gen = 0
        j = i
        while j in parent:
            j = parent[j]
            gen += 1
        branches.append(Branch(i, parent.get(i), tuple(index[id(c)] for c in s.children), gen,
                               None, pts, polyline_tangents(pts), r))
    return AirwayTree(tuple(branches))
