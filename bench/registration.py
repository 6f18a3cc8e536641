"""Benchmark: DA-ICP against plain point-to-point ICP on simulated registration surveys.

``python bench/registration.py [--surveys 100]`` builds surveys of phantom trees (trachea, then
into and back out of RUL, BronInt-RLL, LUL and LLL, as the traversal drives), moves every sample
by the simulated patient's breathing at its own time (20 Hz along the survey), adds EM noise
(0.5 mm per axis) and places the survey in the tracker's frame by a random rigid transform at
three rotation levels (<= 15 deg, <= 45 deg, arbitrary; translation up to 100 mm). A
registration succeeds when the mean error at six targets (the lobar bifurcations and the main
carina) is under 3 mm. Prints success rate, median target error and median runtime for DA-ICP
and for plain ICP (Open3D, started from aligned centroids) in the same run; writes
``bench/out/registration.json``.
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
from app.pipeline.registration import da_icp, icp_point_to_point

TARGETS = ("RUL", "BronInt", "RML", "LUL", "LLL", "Trachea")  # distal ends: bifurcations


def _survey(tree) -> np.ndarray:
    def there_and_back(names):
        go = np.concatenate([tree.by_name(n).points for n in names])
        return np.concatenate([go, go[::-1]])

    return np.concatenate([tree.by_name("Trachea").points[20:],
                           there_and_back(["RMB", "RUL"]),
                           there_and_back(["RMB", "BronInt", "RLL"]),
                           there_and_back(["LMB", "LUL"]),
                           there_and_back(["LMB", "LLL"])])


def _rotation(rng, level_deg: float | None) -> np.ndarray:
    if level_deg is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(0, level_deg))).as_matrix()


def _target_error(ct_T_em: np.ndarray, em_T_ct: np.ndarray, targets: np.ndarray) -> float:
    err = ct_T_em @ em_T_ct
    return float(np.linalg.norm(targets @ err[:3, :3].T + err[:3, 3] - targets, axis=1).mean())


def main(n_surveys: int) -> None:
    rng = np.random.default_rng(0)
    levels = {"<=15deg": 15.0, "<=45deg": 45.0, "arbitrary": None}
    trees = [build_phantom(PhantomConfig(seed=s, spacing_mm=(3.0, 3.0, 3.0))) for s in range(5)]
    rows = {(m, lv): {"ok": 0, "err": [], "ms": []} for m in ("da_icp", "icp") for lv in levels}
    for i in range(n_surveys):
        ph = trees[i % len(trees)]
        tree = ph.tree
        anatomy = Anatomy(ph.truth.lumen_mesh(step_mm=1.5), tree, ph.truth.lumen)
        patient = SimPatient(anatomy, np.random.default_rng(1000 + i))
        survey = _survey(tree)
        t_s = np.arange(len(survey)) / 20.0 / 2.0  # two points per 1 mm at 20 Hz and 10 mm/s
        moved = survey + np.concatenate([patient.displacement_ct(p[None], t)
                                         for p, t in zip(survey, t_s, strict=True)])
        targets = np.array([tree.by_name(n).points[-1] for n in TARGETS])
        for name, level in levels.items():
            em_T_ct = np.eye(4)
            em_T_ct[:3, :3] = _rotation(rng, level)
            em_T_ct[:3, 3] = rng.uniform(-100, 100, 3)
            traj = moved @ em_T_ct[:3, :3].T + em_T_ct[:3, 3] + rng.normal(0, 0.5, moved.shape)
            for method in ("da_icp", "icp"):
                t0 = time.perf_counter()
                if method == "da_icp":
                    ct_T_em = da_icp(traj, tree.all_points(),
                                     np.concatenate([b.tangents for b in tree.branches]),
                                     trachea_ct=tree.by_name("Trachea").points).ct_T_em
                else:
                    ct_T_em = icp_point_to_point(traj, tree.all_points())
                ms = 1e3 * (time.perf_counter() - t0)
                e = _target_error(ct_T_em, em_T_ct, targets)
                r = rows[(method, name)]
                r["ok"] += e < 3.0
                r["err"].append(e)
                r["ms"].append(ms)
    print(f"{'method':<8} {'rotation':<10} {'success_%':>9} {'median_err_mm':>13} {'median_ms':>9}")
    out = []
    for (method, level), r in rows.items():
        row = {"method": method, "rotation": level, "surveys": n_surveys,
               "success_pct": 100.0 * r["ok"] / n_surveys,
               "median_target_error_mm": float(np.median(r["err"])),
               "median_ms": float(np.median(r["ms"]))}
        out.append(row)
        print(f"{method:<8} {level:<10} {row['success_pct']:>9.1f} "
              f"{row['median_target_error_mm']:>13.2f} {row['median_ms']:>9.0f}")
    d = Path(__file__).resolve().parent / "out"
    d.mkdir(exist_ok=True)
    (d / "registration.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--surveys", type=int, default=100)
    main(ap.parse_args().surveys)
