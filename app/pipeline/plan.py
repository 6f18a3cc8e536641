"""The plan: CT reference, airway mask, centerline tree, surfaces and landmarks, in one folder.

``make_plan(ct)`` runs the stages (segmentation -> centerline -> names and landmarks ->
surfaces) and returns a :class:`Plan`; :func:`save_plan` writes it atomically (a failed or
interrupted save leaves no folder) and :func:`load_plan` reads it back.

Folder layout (schema version 1)::

    plan.json         format, schema and software versions, the CT reference (source, UIDs,
                      shape, ct_T_ijk), parameters, per-stage timings (s), landmarks, notes
    mask.nrrd         airway mask (uint8 0/1) on the CT grid, LPS
    tree.json         the AirwayTree (format in app.pipeline.airway_tree)
    centerline.csv    x,y,z,dx,dy,dz,branch_id,generation  (LPS mm; registration target)
    lumen.ply         smooth closed lumen surface for rendering (LPS mm)
    lumen_display.ply decimated surface for the browser (at most 50 000 faces)
"""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import trimesh
from numpy.typing import NDArray

from app import __version__
from app.pipeline.airway_names import Landmark, name_branches
from app.pipeline.airway_tree import AirwayTree
from app.pipeline.atomic import (
    atomic_dir,
    restore_interrupted,
    write_json_atomic,
    write_text_atomic,
)
from app.pipeline.centerline import CenterlineConfig, extract_centerline_tree
from app.pipeline.segmentation import SegmentationConfig, segment_airways
from app.pipeline.sitk_io import from_sitk, to_sitk
from app.pipeline.surface import decimate, mesh_from_mask
from app.pipeline.volume import CTVolume, SeriesInfo

__all__ = [
    "PLAN_SCHEMA_VERSION",
    "Plan",
    "PlanConfig",
    "PlanError",
    "centerline_csv",
    "load_plan",
    "make_plan",
    "save_plan",
]

PLAN_SCHEMA_VERSION = 1
DISPLAY_MAX_FACES = 50_000
RENDER_MAX_FACES = 400_000

Progress = Callable[[float, str], None]


class PlanError(ValueError):
    """A plan that cannot be made or read; the message says what failed and what to do."""


@dataclass(frozen=True)
class PlanConfig:
    """Parameters of every planning stage."""

    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    centerline: CenterlineConfig = field(default_factory=CenterlineConfig)
    surface_smoothing_mm: float = 0.6
    surface_taubin_iterations: int = 150


@dataclass(frozen=True, eq=False)
class Plan:
    """Everything later steps trust: all geometry in LPS mm (the ``ct`` frame)."""

    ct_info: SeriesInfo
    ct_shape: tuple[int, int, int]
    ct_T_ijk: NDArray[np.float64]
    mask: NDArray[np.bool_]
    tree: AirwayTree
    landmarks: tuple[Landmark, ...]
    lumen_mesh: trimesh.Trimesh
    display_mesh: trimesh.Trimesh
    parameters: dict
    timings_s: dict[str, float]
    notes: tuple[str, ...] = ()


def make_plan(ct: CTVolume, *, config: PlanConfig | None = None,
              seed_ct: NDArray | None = None, threshold_hu: float | None = None,
              progress: Progress | None = None,
              clock: Callable[[], float] = time.perf_counter,
              stage_hook: Callable[[str, str], None] | None = None) -> Plan:
    """Plan from a CT: segmentation, centerline tree, names and landmarks, surfaces.

    ``seed_ct`` (LPS mm, inside the trachea) and ``threshold_hu`` override the automatic choices
    when they fail. ``progress(fraction, message)`` is called as stages advance, and
    ``stage_hook(stage, "start" | "end")`` around each stage (e.g. to measure its memory).
    """
    cfg = config or PlanConfig()
    report = progress or (lambda f, m: None)
    timings: dict[str, float] = {}

    hook = stage_hook or (lambda name, when: None)

    def stage(name: str, lo: float, hi: float):
        def sub(f: float, message: str) -> None:
            report(lo + (hi - lo) * f, f"{name}: {message}")
        return sub

    hook("segmentation", "start")
    t = clock()
    seg = segment_airways(ct, config=cfg.segmentation, seed_ct=seed_ct, threshold_hu=threshold_hu,
                          progress=stage("segmentation", 0.0, 0.5))
    timings["segmentation"] = clock() - t
    hook("segmentation", "end")
    hook("centerline", "start")
    t = clock()
    try:
        raw_tree = extract_centerline_tree(seg.mask, ct.ct_T_ijk, config=cfg.centerline,
                                           progress=stage("centerline", 0.5, 0.75),
                                           openings_ct=seg.openings_ct)
    except ValueError as e:
        raise PlanError(f"centerline extraction failed: {e}. Check the segmentation (seed "
                        "point, threshold) and plan again.") from e
    named = name_branches(raw_tree)
    timings["centerline"] = clock() - t
    hook("centerline", "end")
    hook("surface", "start")
    t = clock()
    report(0.8, "surfaces: marching cubes")
    lumen = mesh_from_mask(seg.mask, ct.ct_T_ijk, smoothing_mm=cfg.surface_smoothing_mm,
                           taubin_iterations=cfg.surface_taubin_iterations)
    lumen = decimate(lumen, RENDER_MAX_FACES)
    display = decimate(lumen, DISPLAY_MAX_FACES)
    timings["surface"] = clock() - t
    hook("surface", "end")
    report(1.0, f"plan ready: {len(named.tree)} branches")
    params = {"segmentation": asdict(cfg.segmentation), "centerline": asdict(cfg.centerline),
              "surface_smoothing_mm": cfg.surface_smoothing_mm,
              "surface_taubin_iterations": cfg.surface_taubin_iterations,
              "seed_ct": None if seed_ct is None else [float(v) for v in seed_ct],
              "threshold_hu": threshold_hu,
              "chosen": {"seed_ct": [float(v) for v in seg.seed_ct],
                         "threshold_hu": float(seg.threshold_hu)}}
    return Plan(ct.info, ct.shape, ct.ct_T_ijk, seg.mask, named.tree, named.landmarks, lumen,
                display, params, timings,
                tuple(ct.info.notes) + tuple(seg.notes) + tuple(named.notes))


def centerline_csv(tree: AirwayTree) -> str:
    """The centerline as CSV text: ``x,y,z,dx,dy,dz,branch_id,generation`` (LPS mm)."""
    buf = io.StringIO()
    buf.write("x,y,z,dx,dy,dz,branch_id,generation\n")
    for b in tree.branches:
        for p, d in zip(b.points, b.tangents, strict=True):
            buf.write(f"{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},{d[0]:.6f},{d[1]:.6f},{d[2]:.6f},"
                      f"{b.id},{b.generation}\n")
    return buf.getvalue()


def _write_mask(path: Path, mask: NDArray[np.bool_], ct_T_ijk: NDArray) -> None:
    sitk.WriteImage(to_sitk(mask.astype(np.uint8), ct_T_ijk), str(path), useCompression=True)


def _read_mask(path: Path) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    mask, ct_T_ijk = from_sitk(sitk.ReadImage(str(path)))
    return mask.astype(bool), ct_T_ijk


def save_plan(plan: Plan, out_dir: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write the plan folder atomically (see the module docstring)."""
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        _write_mask(tmp / "mask.nrrd", plan.mask, plan.ct_T_ijk)
        plan.tree.save(tmp / "tree.json")
        write_text_atomic(tmp / "centerline.csv", centerline_csv(plan.tree))
        plan.lumen_mesh.export(tmp / "lumen.ply")
        plan.display_mesh.export(tmp / "lumen_display.ply")
        write_json_atomic(tmp / "plan.json", {
            "format": "spreg-plan",
            "schema_version": PLAN_SCHEMA_VERSION,
            "software_version": __version__,
            "frame": "LPS",
            "unit": "mm",
            "ct": {**asdict(plan.ct_info), "shape": list(plan.ct_shape),
                   "ct_T_ijk": plan.ct_T_ijk.tolist()},
            "parameters": plan.parameters,
            "timings_s": plan.timings_s,
            "landmarks": [asdict(lm) for lm in plan.landmarks],
            "branches": len(plan.tree),
            "names": plan.tree.names,
            "notes": list(plan.notes),
        }, indent=1)
    return Path(out_dir)


def load_plan(plan_dir: str | os.PathLike) -> Plan:
    """Read a plan folder written by :func:`save_plan` (one that a re-plan killed mid-rename
    had moved aside is put back first)."""
    d = Path(plan_dir)
    restore_interrupted(d)
    try:
        doc = json.loads((d / "plan.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PlanError(f"{d}: not a readable plan folder ({e})") from e
    if doc.get("format") != "spreg-plan":
        raise PlanError(f"{d / 'plan.json'}: not a SpReg plan")
    if doc.get("schema_version") != PLAN_SCHEMA_VERSION:
        raise PlanError(f"{d / 'plan.json'}: schema version {doc.get('schema_version')} is not "
                        f"supported (this software reads version {PLAN_SCHEMA_VERSION})")
    try:
        mask, ct_T_ijk = _read_mask(d / "mask.nrrd")
        tree = AirwayTree.load(d / "tree.json")
        lumen = trimesh.load_mesh(d / "lumen.ply", process=False)
        display = trimesh.load_mesh(d / "lumen_display.ply", process=False)
    except (OSError, RuntimeError, ValueError) as e:
        raise PlanError(f"{d}: a plan file is missing or damaged ({e}); plan the CT again") from e
    ct = dict(doc["ct"])
    shape = tuple(ct.pop("shape"))
    ct.pop("ct_T_ijk")
    ct["notes"] = tuple(ct.get("notes", ()))
    info = SeriesInfo(**ct)
    landmarks = tuple(Landmark(lm["key"], lm["description"], int(lm["branch_id"]),
                               tuple(lm["point_ct"])) for lm in doc["landmarks"])
    return Plan(info, shape, ct_T_ijk, mask, tree, landmarks, lumen, display, doc["parameters"],
                doc["timings_s"], tuple(doc.get("notes", ())))
