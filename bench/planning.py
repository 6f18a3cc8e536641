"""Benchmark: planning quality against truth, per-stage time and peak memory.

``python bench/planning.py`` plans the default phantom, three other seeds (one low-dose) and a
clinical-size 512 x 512 x 400 phantom at 0.7 x 0.7 x 1.0 mm, each in a fresh process so that
its peak memory is its own, prints a table and writes ``bench/out/planning.json``.

Measures (generations 0-6; ``app.pipeline.metrics``): TD, BD, leakage, centerline mean distance
to truth (mm), lobar-name accuracy, segmental names (right of those assigned), the lumen
surface's offset from the true wall (median per generation 0-4, mm, negative inside: the range
over those generations is printed); per
stage, time and peak traced memory (tracemalloc, which numpy reports its arrays to) besides
the process's peak resident memory. The baseline in the
same run is the central-airway stage alone (a single explosion-controlled threshold,
``SegmentationConfig`` with the distal stage off), so the gain of the distal stage is a ratio
measured on the same machine.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import time
from pathlib import Path

CASES = {
    "default": dict(seed=0),
    "seed1": dict(seed=1),
    "seed2": dict(seed=2),
    "seed3-low-dose": dict(seed=3, low_dose=True),
    "clinical-512": dict(seed=0, spacing_mm=(0.7, 0.7, 1.0), matrix=(512, 512, 400)),
}


def _run(name: str, kwargs: dict, baseline: bool, queue) -> None:
    from app.pipeline.metrics import score_planning, surface_offset_mm
    from app.pipeline.phantom import PhantomConfig, build_phantom
    from app.pipeline.plan import PlanConfig, make_plan
    from app.pipeline.segmentation import SegmentationConfig

    t0 = time.perf_counter()
    ph = build_phantom(PhantomConfig(**kwargs))
    t_build = time.perf_counter() - t0
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cfg = PlanConfig()
    if baseline:
        cfg = PlanConfig(segmentation=SegmentationConfig(central_max_hu=-700.0,
                                                         tube_contrast_hu=0.0))
    import tracemalloc

    peaks: dict[str, float] = {}

    def hook(stage: str, when: str) -> None:
        if when == "start":
            tracemalloc.reset_peak()
        else:
            peaks[stage] = tracemalloc.get_traced_memory()[1] / 2**30

    tracemalloc.start()
    t0 = time.perf_counter()
    plan = make_plan(ph.ct, config=cfg, stage_hook=hook)
    t_plan = time.perf_counter() - t0
    tracemalloc.stop()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    s = score_planning(plan.mask, plan.tree, ph.truth.lumen_mask(ph.ct), ph.tree, ph.ct.ct_T_ijk)
    offsets = surface_offset_mm(plan.lumen_mesh.vertices, ph.truth.lumen_sdf, ph.tree)
    queue.put({
        "case": name + (" (baseline)" if baseline else ""), "shape": list(ph.ct.shape),
        "build_s": t_build, "plan_s": t_plan, "stages_s": plan.timings_s,
        "peak_gb": peak / 2**20, "peak_before_plan_gb": before / 2**20,
        "stage_peak_gb": peaks,
        "td": s.tree_length_detected, "bd": s.branches_detected, "leakage": s.leakage,
        "centerline_mm": s.centerline_distance_mm, "names": s.name_accuracy,
        "segments_assigned": len(s.segment_names_correct),
        "segments_right": sum(s.segment_names_correct.values()),
        "branches": len(plan.tree), "true_branches": len(ph.tree),
        "surface_offset_mm": {o.generation: o.median_mm for o in offsets},
    })


def main(cases: list[str], baseline: bool) -> None:
    ctx = mp.get_context("spawn")
    rows = []
    for name in cases:
        for base in ([False, True] if baseline and name != "clinical-512" else [False]):
            q = ctx.Queue()
            p = ctx.Process(target=_run, args=(name, CASES[name], base, q))
            p.start()
            rows.append(q.get())
            p.join()
            r = rows[-1]
            st = r["stages_s"]
            print(f"{r['case']:<26} {str(tuple(r['shape'])):>16} plan {r['plan_s']:5.1f} s "
                  f"(seg {st['segmentation']:.1f}, cl {st['centerline']:.1f}, "
                  f"surf {st['surface']:.1f})  peak {r['peak_gb']:.1f} GB (stages "
                  f"{max(r['stage_peak_gb'].values()):.1f})  "
                  f"TD {r['td']:.3f}  BD {r['bd']:.3f}  leak {r['leakage']:.3f}  "
                  f"cl {r['centerline_mm']:.2f} mm  names {r['names']:.0%}  segments "
                  f"{r['segments_right']}/{r['segments_assigned']} right  "
                  f"surface {min(r['surface_offset_mm'].values()):+.2f}.."
                  f"{max(r['surface_offset_mm'].values()):+.2f} mm", flush=True)
    out = Path(__file__).resolve().parent / "out"
    out.mkdir(exist_ok=True)
    (out / "planning.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--no-baseline", action="store_true", help="skip the baseline runs")
    a = ap.parse_args()
    main(a.cases, not a.no_baseline)
