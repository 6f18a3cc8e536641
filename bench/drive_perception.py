"""Diagnostic: how AMAPT's predictions differ from the truth along a real AMAPT-driven survey.

``python bench/drive_perception.py --plan PLAN [--model PT] [--seed 0] [--time-limit 60]
[--poses-out NPZ] [--expert-share BETA] [--session DIR]``
drives one simulated survey with the AMAPT perceiver (as ``bench/traversal.py --drivers
amapt``) and, at every camera frame, also asks the simulator's oracle (perfect labels from the
true pose and the true anatomy) for the same frame. The poses are the ones the controller
really takes: turning into branches, close to bifurcations, retracting, touching walls. Per
airway of the route it reports, over the frames where the oracle sees it: how often AMAPT
sees it too (recall, at 0.5), the median reference-point error (mm), the median error of the
reference point's distance (AMAPT's minus the truth's: a positive bias puts the point too far
ahead), the median angle between the two reference points as seen from the camera (what the
steering uses, deg) and the median direction error (deg); the same again for the frames with
the true reference point within ``--near-mm`` (12 mm), where the controller decides to turn;
and how often AMAPT sees the airway when the oracle does not (false positives, per frame).
Writes ``bench/out/drive_perception.json`` (the per-frame records too).

``--poses-out FILE`` also writes the true camera pose of every frame (for ``spreg dataset
--poses``: training frames from the views a drive takes, DAgger-style), and ``--expert-share
BETA`` lets the oracle drive that share of 1.5 s blocks (DAgger's mixed policy), so a drive gets
past where AMAPT alone stops. ``--session DIR`` keeps the recorded session.

This is how the right-upper-lobe failure was found (at the junction the models placed the
main bronchus's end 5-10 mm too far ahead and the lobe's mouth too near the axis).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.devices.sim.oracle import OraclePerceiver
from app.pipeline.amapt.given_poses import save_poses
from app.pipeline.plan import load_plan
from app.pipeline.traversal import plan_route
from app.survey import SurveyConfig, run_survey, simulated_patient

OUT = Path(__file__).resolve().parent / "out"


class ComparingPerceiver:
    """Passes the driving perceiver's prediction on; records the oracle's beside it."""

    def __init__(self, driving, world, tree, airways: list[int], expert_share: float = 0.0,
                 block_s: float = 1.5, seed: int = 0) -> None:
        self.driving = driving
        self.expert_share = expert_share
        self.block_s = block_s
        self._rng = np.random.default_rng(seed)
        self._block = (-1, False)  # (index, the oracle drives)
        self.oracle = OraclePerceiver(world, tree)
        self.world = world
        self.airways = airways
        self.frames: list[dict] = []
        self.poses: list[np.ndarray] = []  # the true ct_T_cam of each frame

    def predict(self, image, t_s: float, frame_index: int):
        p = self.driving.predict(image, t_s, frame_index)
        o = self.oracle.predict(image, t_s, frame_index)
        self.poses.append(self.world.true_ct_T_cam())
        block = int(t_s // self.block_s)
        if block != self._block[0]:
            self._block = (block, bool(self._rng.random() < self.expert_share))
        rec: dict = {"t_s": float(t_s), "airways": {}}
        for i in self.airways:
            rec["airways"][i] = {
                "p": float(p.p_visible[i]), "sub_p": float(p.p_sub_visible[i]),
                "vis": bool(o.p_visible[i] > 0.5), "sub": bool(o.p_sub_visible[i] > 0.5),
                "ref": p.reference_cam_mm[i].tolist(), "ref_true": o.reference_cam_mm[i].tolist(),
                "dir": p.direction_cam[i].tolist(), "dir_true": o.direction_cam[i].tolist()}
        rec["expert"] = self._block[1]
        self.frames.append(rec)
        return o if self._block[1] else p


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-9 or nb < 1e-9:
        return math.nan
    return math.degrees(math.acos(float(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def airway_report(frames: list[dict], airway: int, near_mm: float) -> dict:
    """The numbers of the module docstring for one airway."""
    seen, near, fp, n_unseen = [], [], 0, 0
    for f in frames:
        r = f["airways"][airway]
        if not r["vis"]:
            n_unseen += 1
            fp += r["p"] >= 0.5
            continue
        ref, ref_t = np.array(r["ref"]), np.array(r["ref_true"])
        row = {"hit": r["p"] >= 0.5, "err": float(np.linalg.norm(ref - ref_t)),
               "bias": float(np.linalg.norm(ref) - np.linalg.norm(ref_t)),
               "bearing": _angle_deg(ref, ref_t),
               "dir": _angle_deg(np.array(r["dir"]), np.array(r["dir_true"]))}
        seen.append(row)
        if np.linalg.norm(ref_t) <= near_mm:
            near.append(row)

    def stats(rows: list[dict]) -> dict:
        if not rows:
            return {"frames": 0}
        hits = [x for x in rows if x["hit"]]

        def med(key: str) -> float:
            return float(np.nanmedian([x[key] for x in hits])) if hits else math.nan

        return {"frames": len(rows), "recall": len(hits) / len(rows), "position_mm": med("err"),
                "distance_bias_mm": med("bias"), "bearing_deg": med("bearing"),
                "direction_deg": med("dir")}

    return {"seen": stats(seen), "near": stats(near),
            "false_positive_rate": fp / n_unseen if n_unseen else math.nan}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plan", type=Path, required=True, help="plan folder")
    ap.add_argument("--model", help="AMAPT weights (default data/amapt_default.pt)")
    ap.add_argument("--seed", type=int, default=0, help="simulator seed (case)")
    ap.add_argument("--time-limit", type=float, default=60.0, help="simulated s")
    ap.add_argument("--near-mm", type=float, default=12.0)
    ap.add_argument("--poses-out", type=Path, metavar="NPZ",
                    help="write the true camera pose of every frame (ct_T_cam, for "
                         "'spreg dataset --poses': training frames from the poses a drive takes)")
    ap.add_argument("--expert-share", type=float, default=0.0, metavar="BETA",
                    help="share of 1.5 s blocks driven by the oracle instead of AMAPT (DAgger's "
                         "mixed policy: the drive gets past where AMAPT alone stops and visits "
                         "AMAPT's own states further on; default 0, AMAPT only)")
    ap.add_argument("--session", type=Path,
                    help="keep the recorded session here (default: a temporary folder)")
    args = ap.parse_args()
    plan = load_plan(args.plan)
    route = plan_route(plan.tree)
    airways = sorted(set(route.ids))
    cfg = SurveyConfig(seed=args.seed, perceiver="amapt", model_path=args.model,
                       record_video=False)
    cfg = replace(cfg, autopilot=replace(cfg.autopilot, time_limit_s=args.time_limit))
    taps: list[ComparingPerceiver] = []

    def wrap(perceiver, world):
        taps.append(ComparingPerceiver(perceiver, world, plan.tree, airways,
                                       args.expert_share, seed=args.seed))
        return taps[-1]

    with tempfile.TemporaryDirectory(prefix="spreg-drive-") as tmp:
        res = run_survey(plan, args.session or Path(tmp) / "session", cfg,
                         anatomy=simulated_patient(plan), wrap_perceiver=wrap)
    frames = taps[0].frames
    if args.poses_out:
        save_poses(args.poses_out, np.array(taps[0].poses), source=f"drive seed {args.seed}")
    print(f"survey: {res.status.state} ({res.status.reason or 'done'}), landmarks "
          f"{', '.join(res.status.landmarks_reached) or 'none'}, {len(frames)} frames")
    print(f"{'airway':9s} {'frames':>6s} {'recall':>6s} {'pos_mm':>6s} {'bias':>6s} "
          f"{'bear':>5s} {'dir':>5s} | near: {'frames':>6s} {'recall':>6s} {'pos_mm':>6s} "
          f"{'bias':>6s} {'bear':>5s} | {'FP':>5s}")
    report = {}
    for i in airways:
        rep = airway_report(frames, i, args.near_mm)
        report[route.names.get(i, str(i))] = rep
        s, n = rep["seen"], rep["near"]
        if not s["frames"]:
            continue
        near = (f"{n['frames']:6d} {n['recall']:6.2f} {n['position_mm']:6.1f} "
                f"{n['distance_bias_mm']:6.1f} {n['bearing_deg']:5.1f}" if n["frames"]
                else f"{0:6d}" + " " * 28)
        print(f"{route.names.get(i, str(i)):9s} {s['frames']:6d} {s['recall']:6.2f} "
              f"{s['position_mm']:6.1f} {s['distance_bias_mm']:6.1f} {s['bearing_deg']:5.1f} "
              f"{s['direction_deg']:5.1f} | near: {near} | {rep['false_positive_rate']:5.2f}")
    OUT.mkdir(exist_ok=True)
    doc = {"plan": str(args.plan), "model": args.model, "seed": args.seed,
           "state": res.status.state, "reason": res.status.reason,
           "landmarks": list(res.status.landmarks_reached), "near_mm": args.near_mm,
           "airways": report, "frames": frames}
    (OUT / "drive_perception.json").write_text(json.dumps(doc, default=float))


if __name__ == "__main__":
    main()
