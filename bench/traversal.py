"""Benchmark: autonomous registration surveys on the simulator (paper section III, Table II).

``python bench/traversal.py --plan PLAN [--cases 6] [--first-case 0] [--drivers amapt amapt-nokl
oracle] [--model PT] [--model-nokl PT]`` runs one headless survey per case (simulator seeds
``--first-case`` on, 0..N-1 by default:
patient pose, breathing phase, EM noise 0.5 mm / 0.5 deg, breathing on) for each driver:

- ``amapt``: the AMAPT predictor on the simulated camera's frames (``--model``, default the
  shipped ``data/amapt_default.pt``);
- ``amapt-nokl``: the same trained without the gaze KL term (``--model-nokl``);
- ``oracle``: perfect perception from the simulator's true geometry (the upper bound).

Per case it reports whether every landmark was reached, the path traversal error (true tip
to the nearest true centerline point, over time at 20 Hz: mean, SD, max), the task
completion time (simulated seconds), the target error after DA-ICP (mean over six targets:
the main carina and the lobar bifurcations), whether the tip ever left the lumen, and the
registration's confidence, and, as a check on the controller's own account of the landmarks
it reached, how near the true tip came to each one's bifurcation (``far_mm``: the farthest
of those; the controller counts a landmark when it sees the bifurcation within 14 mm, so
about 15 mm is the most expected). Then per driver the means, and paired comparisons (t-test and
Wilcoxon) of each driver against ``amapt`` over the cases. Writes
``bench/out/traversal.json``. Without ``--plan`` it plans the default phantom first.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from app.pipeline.metrics import compare_paired, path_traversal_error, target_errors_mm
from app.pipeline.plan import load_plan
from app.pipeline.render import CameraModel
from app.pipeline.traversal import plan_route
from app.survey import SurveyConfig, run_survey, simulated_patient

DRIVERS = ("amapt", "amapt-nokl", "oracle")


def _default_plan(work: Path) -> Path:
    from app.cli import main as spreg
    from app.pipeline.phantom import PhantomConfig, cached_phantom

    phantom = cached_phantom(PhantomConfig())
    plan = work / "plan"
    if spreg(["plan", str(phantom / "dicom"), "--out", str(plan)]) != 0:
        raise SystemExit("planning the default phantom failed")
    return plan


def run_case(plan, anatomy, driver: str, seed: int, out: Path, models: dict,
             time_limit_s: float = 300.0, roll_views: int = SurveyConfig.roll_views,
             precision: str = SurveyConfig.precision) -> dict:
    kind = "oracle" if driver == "oracle" else "amapt"
    cfg = SurveyConfig(seed=seed, perceiver=kind, model_path=models.get(driver),
                       roll_views=roll_views, precision=precision, record_video=False)
    cfg = replace(cfg, autopilot=replace(cfg.autopilot, time_limit_s=time_limit_s))
    if kind == "oracle":  # its frames are not looked at: render them small
        cfg = replace(cfg, sim=replace(cfg.sim, camera=CameraModel(64, 64,
                                                                   cfg.sim.camera.fov_rad)))
    t0 = time.perf_counter()
    res = run_survey(plan, out / f"{driver}-{seed}", cfg, case_id=f"bench-{seed}",
                     anatomy=anatomy)
    wall = time.perf_counter() - t0
    truth = res.ground_truth
    reference = anatomy[1].tree if anatomy[1] is not None else plan.tree
    path = np.array(truth["tip_path"]["position_ct"])
    pe = path_traversal_error(path, reference)
    row = {"driver": driver, "seed": seed, "state": res.status.state,
           "reason": res.status.reason, "all_landmarks": res.completed,
           "landmarks_reached": len(res.status.landmarks_reached),
           "landmarks": list(res.status.landmarks_reached),
           "landmarks_skipped": list(res.status.landmarks_skipped),
           "path_error_mean_mm": pe.mean_mm, "path_error_sd_mm": pe.sd_mm,
           "path_error_max_mm": pe.max_mm, "elapsed_s": res.status.elapsed_s,
           "completion_time_s": res.status.elapsed_s if res.status.state == "done" else None,
           "max_wall_sdf_mm": float(anatomy[0].sdf(path).max()), "wall_s": wall,
           "target_error_mm": None, "confidence": None}
    # check the controller's own account against the truth: how near the true tip came to
    # each reported landmark's bifurcation (the planned airway's distal end)
    route = plan_route(plan.tree)
    ends = {route.landmark_name(b): plan.tree[b].points[-1] for b in route.landmark_ids}
    row["landmark_approach_mm"] = {
        n: float(np.linalg.norm(path - ends[n], axis=1).min()) for n in row["landmarks"]
        if n in ends}
    if res.registration is not None:
        targets = np.array(list(truth["targets_ct"].values()))
        te = target_errors_mm(res.registration.ct_T_em, np.array(truth["ct_T_em"]), targets)
        row["target_error_mm"] = float(te.mean())
        row["confidence"] = res.registration.confidence
    return row


def _finite_mean(values: list) -> float:
    """The mean of the values that are given and finite (NaN when none is)."""
    v = np.array([np.nan if x is None else x for x in values], dtype=float)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")


def summarise(rows: list[dict], drivers: list[str]) -> dict:
    out: dict = {"per_driver": {}, "paired_vs_amapt": {}}
    metrics = ("path_error_mean_mm", "completion_time_s", "target_error_mm")
    for d in drivers:
        rs = [r for r in rows if r["driver"] == d]
        out["per_driver"][d] = {
            "cases": len(rs), "all_landmarks": sum(r["all_landmarks"] for r in rs),
            "wall_penetrations": sum(r["max_wall_sdf_mm"] > 0 for r in rs),
            **{m: _finite_mean([r[m] for r in rs]) for m in metrics}}
    if "amapt" in drivers:
        base = {r["seed"]: r for r in rows if r["driver"] == "amapt"}
        for d in drivers:
            if d == "amapt":
                continue
            pairs = [(base[r["seed"]], r) for r in rows if r["driver"] == d and r["seed"] in base]
            out["paired_vs_amapt"][d] = {}
            for m in metrics:  # a failed case is None: left out of the tests, and counted
                c = compare_paired([ra[m] for ra, _ in pairs], [rb[m] for _, rb in pairs])
                if c.n >= 2:
                    out["paired_vs_amapt"][d][m] = asdict(c)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plan", type=Path, help="plan folder (default: plan the default phantom)")
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--first-case", type=int, default=0, metavar="SEED",
                    help="first simulator seed (default 0): other seeds check the same code on "
                         "cases it was not developed on")
    ap.add_argument("--drivers", nargs="+", choices=DRIVERS, default=list(DRIVERS))
    ap.add_argument("--model", help="AMAPT weights (default data/amapt_default.pt)")
    ap.add_argument("--model-nokl", help="AMAPT weights trained without the KL term")
    ap.add_argument("--time-limit", type=float, default=300.0, help="per survey, simulated s")
    ap.add_argument("--roll-views", type=int, choices=(1, 2, 4), default=SurveyConfig.roll_views,
                    help="quarter-turned views per frame the AMAPT predictor averages")
    ap.add_argument("--precision", choices=("auto", "int8", "float32"), default="auto",
                    help="the AMAPT backbone's arithmetic (auto: int8 when the weights are "
                         "calibrated)")
    args = ap.parse_args()
    drivers = list(args.drivers)
    if "amapt-nokl" in drivers and not args.model_nokl:
        print("no --model-nokl: skipping the amapt-nokl driver")
        drivers.remove("amapt-nokl")
    with tempfile.TemporaryDirectory(prefix="spreg-bench-") as tmp:
        work = Path(tmp)
        plan_dir = args.plan or _default_plan(work)
        plan = load_plan(plan_dir)
        anatomy = simulated_patient(plan)
        models = {"amapt": args.model, "amapt-nokl": args.model_nokl}
        rows = []
        head = (f"{'driver':11s} {'seed':>4s} {'state':8s} {'lm':>2s} {'path_mm':>7s} "
                f"{'sd':>5s} {'max':>5s} {'time_s':>6s} {'TE_mm':>6s} {'conf':5s} {'wall_s':>6s} "
                f"{'far_mm':>6s}")
        print(head)
        for seed in range(args.first_case, args.first_case + args.cases):
            for d in drivers:
                r = run_case(plan, anatomy, d, seed, work, models, args.time_limit,
                             args.roll_views, args.precision)
                rows.append(r)
                te = "-" if r["target_error_mm"] is None else f"{r['target_error_mm']:.2f}"
                print(f"{d:11s} {seed:4d} {r['state']:8s} {r['landmarks_reached']:2d} "
                      f"{r['path_error_mean_mm']:7.2f} {r['path_error_sd_mm']:5.2f} "
                      f"{r['path_error_max_mm']:5.2f} {r['elapsed_s']:6.1f} {te:>6s} "
                      f"{r['confidence'] or '-':5s} {r['wall_s']:6.0f} "
                      f"{max(r['landmark_approach_mm'].values(), default=0.0):6.1f}", flush=True)
    summary = summarise(rows, drivers)
    print("\nper driver (means over cases):")
    for d, s in summary["per_driver"].items():
        print(f"  {d:11s} all landmarks {s['all_landmarks']}/{s['cases']}, wall penetrations "
              f"{s['wall_penetrations']}, path error {s['path_error_mean_mm']:.2f} mm, completion "
              f"time {s['completion_time_s']:.1f} s (completed surveys), target error "
              f"{s['target_error_mm']:.2f} mm")
    for d, ms in summary["paired_vs_amapt"].items():
        for m, c in ms.items():
            print(f"  {d} vs amapt, {m}: {c['mean_b']:.2f} vs {c['mean_a']:.2f} "
                  f"(t-test p={c['t_test_p']:.3g}, Wilcoxon p={c['wilcoxon_p']:.3g})")
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    (out / "traversal.json").write_text(json.dumps({"rows": rows, "summary": summary,
                                                    "plan": str(plan_dir)}, indent=1))


if __name__ == "__main__":
    main()
