"""Benchmark: DA-ICP against plain point-to-point ICP on simulated registration surveys.

``python bench/registration.py [--surveys 100]`` builds surveys of phantom trees (trachea, then
into and back out of RUL, BronInt-RLL, LUL and LLL, as the traversal drives), moves every sample
by the simulated patient's breathing at its own time (20 Hz along the survey), adds EM noise
(0.5 mm per axis) and places the survey in the tracker's frame by a random rigid transform at
three rotation levels (<= 15 deg, <= 45 deg, arbitrary; translation up to 100 mm). A
registration succeeds when the mean error at six targets (the lobar bifurcations and the main
carina) is under 3 mm. The tool's distal axis gets 0.5 deg noise per axis. Prints success rate,
median target error and median runtime for DA-ICP, DA-ICP with the fixed 10 % trim of before
the adaptive one, the CustusX-style baseline and plain ICP (Open3D, started from aligned
centroids) in the same run; ``--before-mm 40`` begins each survey 40 mm before the trachea (the
mouth or the tube, 40 degrees off its axis). It also prints how often DA-ICP's confidence flag was
low on a success or high on a failure, and the runtime for about 1,000 samples against about
20,000 centerline points; writes ``bench/out/registration.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from app.devices.sim.anatomy import Anatomy
from app.devices.sim.patient import SimPatient
from app.pipeline.phantom import PhantomConfig, build_phantom
from app.pipeline.registration import DaIcpConfig, da_icp
from app.pipeline.registration_baselines import icp_custusx_style, icp_point_to_point

TARGETS = ("RUL", "BronInt", "RML", "LUL", "LLL", "Trachea")  # distal ends: bifurcations


def _survey(tree, before_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Survey points (ct mm) and the tool's distal axis at each (it points distally while the
    scope retracts too); with ``before_mm``, first that much recorded in the mouth or tube,
    40 degrees off the trachea's axis, before entering it (points 0.5 mm apart)."""
    def there_and_back(names):
        go = np.concatenate([tree.by_name(n).points for n in names])
        z = np.concatenate([tree.by_name(n).tangents for n in names])
        return np.concatenate([go, go[::-1]]), np.concatenate([z, z[::-1]])

    trachea = tree.by_name("Trachea").points
    parts = []
    if before_mm > 0:
        axis = (trachea[-1] - trachea[0]) / np.linalg.norm(trachea[-1] - trachea[0])
        side = np.cross(axis, [1.0, 0.0, 0.0])
        bent = Rotation.from_rotvec(np.radians(40) * side / np.linalg.norm(side)).apply(axis)
        steps = np.arange(before_mm, 0.0, -0.5)[:, None]
        parts.append((trachea[0] - steps * bent, np.tile(bent, (len(steps), 1))))
        parts.append((trachea[:20], tree.by_name("Trachea").tangents[:20]))
    parts += [(trachea[20:], tree.by_name("Trachea").tangents[20:]),
             there_and_back(["RMB", "RUL"]), there_and_back(["RMB", "BronInt", "RLL"]),
             there_and_back(["LMB", "LUL"]), there_and_back(["LMB", "LLL"])]
    return np.concatenate([p for p, _ in parts]), np.concatenate([z for _, z in parts])


def _rotation(rng, level_deg: float | None) -> np.ndarray:
    if level_deg is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(0, level_deg))).as_matrix()


def _target_error(ct_T_em: np.ndarray, em_T_ct: np.ndarray, targets: np.ndarray) -> float:
    err = ct_T_em @ em_T_ct
    return float(np.linalg.norm(targets @ err[:3, :3].T + err[:3, 3] - targets, axis=1).mean())


METHODS = ("da_icp", "da_icp_fixed_trim", "custusx", "icp")


def _register(method: str, tree, traj: np.ndarray, tool_z: np.ndarray):
    """Returns ``ct_T_em`` and DA-ICP's confidence (None for the baselines)."""
    c = tree.all_points()
    vc = np.concatenate([b.tangents for b in tree.branches])
    if method.startswith("da_icp"):  # fixed trim: 10 % always, as before 2026-12-24
        cfg = DaIcpConfig()
        if method == "da_icp_fixed_trim":
            cfg = DaIcpConfig(max_trim_fraction=cfg.trim_fraction)
        ids = np.concatenate([np.full(len(b.points), b.id) for b in tree.branches])
        res = da_icp(traj, c, vc, trajectory_directions=tool_z, centerline_branch_ids=ids,
                     trachea_ct=tree.by_name("Trachea").points, config=cfg)
        return res.ct_T_em, res.confidence
    if method == "custusx":
        return icp_custusx_style(traj, tool_z, c, vc), None
    return icp_point_to_point(traj, c), None


def _runtime_case(rng) -> dict:
    """About 1,000 trajectory points against about 20,000 centerline points: the generation-9
    phantom tree resampled at 0.16 mm, surveyed with 0.5 mm between samples."""
    tree = build_phantom(PhantomConfig(seed=0, spacing_mm=(3.0, 3.0, 3.0), max_generation=9)).tree
    survey, tool_z = _survey(tree)
    dense, dense_v = [], []
    for b in tree.branches:
        n = max(2, int(round(len(b.points) * 0.5 / 0.16)))
        s = np.linspace(0, len(b.points) - 1, n)
        i = np.minimum(s.astype(int), len(b.points) - 2)
        f = (s - i)[:, None]
        dense.append(b.points[i] * (1 - f) + b.points[i + 1] * f)
        dense_v.append(b.tangents[i])
    c, vc = np.concatenate(dense), np.concatenate(dense_v)
    em_T_ct = np.eye(4)
    em_T_ct[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    traj = survey @ em_T_ct[:3, :3].T + rng.normal(0, 0.5, survey.shape)
    z = tool_z @ em_T_ct[:3, :3].T
    times = []
    for _ in range(21):
        t0 = time.perf_counter()
        res = da_icp(traj, c, vc, trajectory_directions=z,
                     trachea_ct=tree.by_name("Trachea").points)
        times.append(1e3 * (time.perf_counter() - t0))
    return {"trajectory_samples": len(traj), "trajectory_points_thinned": res.n_points,
            "centerline_points": len(c), "median_ms": float(np.median(times)),
            "min_ms": float(np.min(times))}


def main(n_surveys: int, before_mm: float = 0.0) -> None:
    rng = np.random.default_rng(0)
    levels = {"<=15deg": 15.0, "<=45deg": 45.0, "arbitrary": None}
    trees = [build_phantom(PhantomConfig(seed=s, spacing_mm=(3.0, 3.0, 3.0))) for s in range(5)]
    rows = {(m, lv): {"ok": 0, "err": [], "ms": [], "low_ok": 0, "high_fail": 0}
            for m in METHODS for lv in levels}
    for i in range(n_surveys):
        ph = trees[i % len(trees)]
        tree = ph.tree
        anatomy = Anatomy(ph.truth.lumen_mesh(step_mm=1.5), tree, ph.truth.lumen)
        patient = SimPatient(anatomy, np.random.default_rng(1000 + i))
        survey, tool_z = _survey(tree, before_mm)
        t_s = np.arange(len(survey)) / 20.0 / 2.0  # two points per 1 mm at 20 Hz and 10 mm/s
        moved = survey + np.concatenate([patient.displacement_ct(p[None], t)
                                         for p, t in zip(survey, t_s, strict=True)])
        targets = np.array([tree.by_name(n).points[-1] for n in TARGETS])
        for name, level in levels.items():
            em_T_ct = np.eye(4)
            em_T_ct[:3, :3] = _rotation(rng, level)
            em_T_ct[:3, 3] = rng.uniform(-100, 100, 3)
            traj = moved @ em_T_ct[:3, :3].T + em_T_ct[:3, 3] + rng.normal(0, 0.5, moved.shape)
            z = tool_z + rng.normal(0, np.radians(0.5), tool_z.shape)  # 0.5 deg per axis
            z = (z / np.linalg.norm(z, axis=1, keepdims=True)) @ em_T_ct[:3, :3].T
            for method in METHODS:
                t0 = time.perf_counter()
                ct_T_em, confidence = _register(method, tree, traj, z)
                ms = 1e3 * (time.perf_counter() - t0)
                e = _target_error(ct_T_em, em_T_ct, targets)
                r = rows[(method, name)]
                r["ok"] += e < 3.0
                r["err"].append(e)
                r["ms"].append(ms)
                r["low_ok"] += confidence == "low" and e < 3.0
                r["high_fail"] += confidence == "high" and e >= 3.0
    print(f"{'method':<8} {'rotation':<10} {'success_%':>9} {'median_err_mm':>13} "
          f"{'median_ms':>9} {'low_conf_on_success':>19} {'high_conf_on_failure':>20}")
    out: dict = {"surveys": []}
    for (method, level), r in rows.items():
        ours = method.startswith("da_icp")
        row = {"method": method, "rotation": level, "surveys": n_surveys,
               "success_pct": 100.0 * r["ok"] / n_surveys,
               "median_target_error_mm": float(np.median(r["err"])),
               "median_ms": float(np.median(r["ms"])),
               "low_confidence_on_success": r["low_ok"] if ours else None,
               "high_confidence_on_failure": r["high_fail"] if ours else None}
        out["surveys"].append(row)
        flags = (f"{r['low_ok']:>19} {r['high_fail']:>20}" if ours
                 else f"{'-':>19} {'-':>20}")
        print(f"{method:<8} {level:<10} {row['success_pct']:>9.1f} "
              f"{row['median_target_error_mm']:>13.2f} {row['median_ms']:>9.0f} {flags}")
    out["runtime"] = _runtime_case(rng)
    rt = out["runtime"]
    print(f"runtime: {rt['trajectory_samples']} samples ({rt['trajectory_points_thinned']} after "
          f"thinning) against {rt['centerline_points']} centerline points: median "
          f"{rt['median_ms']:.0f} ms, min {rt['min_ms']:.0f} ms")
    d = Path(__file__).resolve().parent / "out"
    d.mkdir(exist_ok=True)
    (d / "registration.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--surveys", type=int, default=100)
    ap.add_argument("--before-mm", type=float, default=0.0,
                    help="begin each survey this far before the trachea (mouth, tube)")
    args = ap.parse_args()
    main(args.surveys, args.before_mm)
