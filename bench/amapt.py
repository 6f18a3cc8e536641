"""Benchmark: AMAPT perception on the simulated endoscope camera, with and without the gaze KL.

``python bench/amapt.py --model KL.pt --ablation NOKL.pt --tree PLAN/tree.json`` (the plan
the weights were trained on; weights of another tree are refused) draws held-out camera poses inside
the default phantom's generation 0-3 airways (seed ``--seed``, never used for training data),
renders each with the simulator's camera (:class:`app.devices.sim.camera.SimCameraCore`: its
own mucosa texture, highlights, vignetting, lens distortion and noise, unlike the training
renderer), labels it with :class:`~app.pipeline.amapt.dataset.LabelMaker` from the virtual
renderer's depth at the same pose, and reports per model: isVis F1 over generations 0-3,
subVis F1 (same ids), the median reference-point position error (mm) and orientation error
(deg) over truly visible airways of those generations, and the predictor's frames per second
on this machine (224 x 224 camera frames, resize included). The model without the KL term
is the baseline in the same run (same data, same seed). Writes ``bench/out/amapt.json``.

``--train`` first makes the models: a data set of ``--frames`` frames from the phantom (the
training renderer, ``spreg dataset``'s defaults at ``--size`` px) in ``--work``, then trains
both variants with the same seed: the KL one for ``--budget-min / 2`` minutes of wall time,
the ablation for as many optimizer steps as that one made.

Acceptance (issue 6): isVis F1 >= 0.90, subVis F1 >= 0.85, position median <= 3 mm,
orientation median <= 10 deg, >= 15 frames/s on the 2-core CPU.

``--gap PLAN_DIR`` also scores the first model on the same poses shown four more ways: by the
training renderer on the plan's mesh (its own look), by the camera on the plan's mesh without
its mottling, by the camera on the plan's mesh, and by the camera on a tube model of the plan's
tree (the same airways on a surface that is not the plan's). From one to the next, one
difference to the benchmark's frames is added: the camera's look, its texture, the true
anatomy; the tube model tells a surface the network learned from airways it learned.

``--roll-views 1 4`` (the default: the frame alone, and the workstation's four views) scores
each model once per number of quarter-turned views per frame
(:class:`~app.pipeline.amapt.predictor.AmaptPredictor`'s ``roll_views``: the frame and its
turns run as one batch, the answers turned back and averaged); the frames per second are
then those of the whole batch.

``--precision auto float32`` scores each model with the backbone in each precision
(:class:`~app.pipeline.amapt.predictor.AmaptPredictor`'s ``precision``: ``auto``, the
default, is int8 when the model file has an int8 calibration, see ``spreg calibrate``); the
``prec`` column says which ran.

``--breakdown`` adds where the first model's errors are (in its last run: the last
``--precision`` with the last ``--roll-views`` count): per airway the positives, true and
false positives and false negatives of isVis and subVis, and isVis recall by the true
reference point's distance.

``--turn-fraction F`` makes that share of the held-out poses turn poses (near a bifurcation,
looking part of the way into a child, as while the robot turns into it); the default 0 keeps
the benchmark's poses, the same as every earlier run.

``--poses NPZ ...`` scores on given camera poses instead (``--n`` of them, evenly spaced): the
views of closed-loop drives (``bench/drive_perception.py --poses-out``), where a survey is won
or lost, rather than poses drawn along the centerline.

Labels use the pinhole field of view; the simulated camera's barrel distortion shows a little
more near the corners, so an airway seen only there counts as not visible.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from app.devices.sim.camera import CameraAppearance, SimCameraCore
from app.devices.sim.world import anatomy_from_phantom
from app.pipeline.amapt.dataset import (
    DatasetConfig,
    FrameGenerator,
    LabelMaker,
    LumenScene,
    PoseConfig,
    generate_dataset,
    mesh_signed_distance,
    open_dataset,
    sample_pose,
    tree_cones,
)
from app.pipeline.amapt.predictor import AmaptPredictor, default_model_path
from app.pipeline.amapt.train import TrainConfig, eval_airway_mask, perception_metrics, train
from app.pipeline.phantom import PhantomConfig, build_phantom, cache_root, cones_mesh
from app.pipeline.render import CameraModel, EndoscopeRenderer
from app.survey import SurveyConfig

OUT = Path(__file__).resolve().parent / "out"
SIM_CAMERA = CameraModel(224, 224, math.radians(60))  # the simulator's default camera
#: Held-out poses in the airways the traversal drives: generations 0-3 only, along the
#: centerline without turn poses (the same poses as every earlier run of this benchmark).
MAIN_AIRWAYS = PoseConfig(generation_weights=(1.0, 1.0, 1.0, 1.0), deeper_weight=0.0,
                          turn_fraction=0.0)
LABEL_KEYS = ("is_vis", "sub_vis", "position_mm", "direction")


@functools.cache
def _phantom():
    """The default phantom's truth (the tree does not depend on the voxel size) and the
    simulator's mesh of it."""
    truth = build_phantom(PhantomConfig(spacing_mm=(3.0, 3.0, 3.0))).truth
    return truth, anatomy_from_phantom(truth).mesh


def held_out_poses(n: int, seed: int, tree, signed_distance,
                   poses: PoseConfig = MAIN_AIRWAYS) -> list:
    """``n`` camera poses inside the generation 0-3 airways of ``tree``, kept inside the
    lumen by ``signed_distance`` (the true anatomy's); ``poses`` replaces the benchmark's
    pose distribution (e.g. with turn poses)."""
    return [sample_pose(tree, np.random.default_rng([seed, 2, k]), poses,
                        signed_distance=signed_distance) for k in range(n)]


def held_out_frames(n: int, seed: int, tree=None, *, mesh=None,
                    appearance: CameraAppearance | None = None,
                    poses: PoseConfig = MAIN_AIRWAYS, given: np.ndarray | None = None) -> dict:
    """``n`` simulated-camera frames at held-out poses and their labels.

    ``tree`` gives the airway ids to label with (a plan's tree: the ids a plan-trained model
    uses); default the phantom's true tree. The camera sees the true anatomy unless ``mesh``
    (vertices, faces) replaces it; ``appearance`` replaces the camera's default look. The
    poses depend only on ``n``, ``seed``, ``tree`` and ``poses``, unless ``given`` (N, 4, 4)
    ``ct_T_cam`` replaces them (``n`` of them, evenly spaced, when there are more).
    """
    truth, true_mesh = _phantom()
    tree = tree or truth.tree
    tv, tf = np.asarray(true_mesh.vertices), np.asarray(true_mesh.faces)
    if given is None:
        drawn = held_out_poses(n, seed, tree, mesh_signed_distance(tv, tf), poses)
        camera_poses = [p.ct_T_cam for p in drawn]
        camera_branch = np.array([p.branch_id for p in drawn], dtype=np.int64)
    else:
        camera_poses = list(given[np.linspace(0, len(given) - 1, min(n, len(given))).astype(int)])
        camera_branch = np.full(len(camera_poses), -1, dtype=np.int64)
    v, f = (tv, tf) if mesh is None else mesh
    sim = SimCameraCore(v, f, np.random.default_rng([seed, 1]), camera=SIM_CAMERA,
                        appearance=appearance)
    virtual = EndoscopeRenderer(v, f, camera=SIM_CAMERA)
    labeler = LabelMaker(tree, SIM_CAMERA)
    out: dict[str, list] = {k: [] for k in ("images", *LABEL_KEYS)}
    for k, ct_T_cam in enumerate(camera_poses):
        out["images"].append(sim.render(ct_T_cam, t_s=k / 30.0))
        lab = labeler(ct_T_cam, virtual.render(ct_T_cam).depth_mm)
        for key in LABEL_KEYS:
            out[key].append(getattr(lab, key))
    arrays = {k: np.stack(a) for k, a in out.items()}
    arrays["camera_branch"] = camera_branch
    return _with_eval_airways(arrays, tree, labeler.max_airways)


def training_renderer_frames(n: int, seed: int, scene: LumenScene,
                             poses: PoseConfig = MAIN_AIRWAYS) -> dict:
    """The held-out poses as the training renderer draws them on ``scene`` (a plan's: its own
    randomised look and lens), labelled the way training frames are."""
    truth, true_mesh = _phantom()
    sdf = mesh_signed_distance(np.asarray(true_mesh.vertices), np.asarray(true_mesh.faces))
    gen = FrameGenerator(scene, DatasetConfig(camera=SIM_CAMERA))
    frames = [gen.render_at(pose, np.random.default_rng([seed, 3, k]))
              for k, pose in enumerate(held_out_poses(n, seed, scene.tree, sdf, poses))]
    data = {"images": np.stack([fr.image for fr in frames])}
    for key in LABEL_KEYS:
        data[key] = np.stack([getattr(fr.labels, key) for fr in frames])
    return _with_eval_airways(data, scene.tree, gen.config.max_airways)


def _with_eval_airways(arrays: dict, tree, max_airways: int) -> dict:
    exists = np.arange(max_airways) < len(tree)
    arrays["airways"] = eval_airway_mask(exists, tree, max_generation=3)
    return arrays


def _tube_model(tree) -> tuple[np.ndarray, np.ndarray]:
    """The tree's tubes with the middle of the training draws' parameters (1.5 mm cones, radii
    smoothed over 4 mm, factor 1, a 0.6 mm grid): a surface of the plan's airways that is not
    its mesh."""
    mesh = cones_mesh(tree_cones(tree, spacing_mm=1.5, smoothing_mm=4.0), 0.6)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def domain_gap(model: Path, n: int, seed: int, plan_dir: Path,
               poses: PoseConfig = MAIN_AIRWAYS) -> list[dict]:
    """One model on the same held-out poses shown five ways, from the training renderer to
    the benchmark's camera: where between them the scores are lost."""
    scene = LumenScene.from_plan(plan_dir)
    tree, planned = scene.tree, (scene.vertices_ct, scene.faces)
    ways = {
        "training renderer, planned mesh": lambda: training_renderer_frames(n, seed, scene, poses),
        "camera without mottling, planned mesh": lambda: held_out_frames(
            n, seed, tree, mesh=planned, appearance=CameraAppearance(texture_contrast=0.0),
            poses=poses),
        "camera, planned mesh": lambda: held_out_frames(n, seed, tree, mesh=planned,
                                                        poses=poses),
        "camera, tube model of the planned tree": lambda: held_out_frames(
            n, seed, tree, mesh=_tube_model(tree), poses=poses),
        "camera, true anatomy (the benchmark)": lambda: held_out_frames(n, seed, tree,
                                                                        poses=poses),
    }
    return [{"variant": name, **evaluate(model, make())} for name, make in ways.items()]


def evaluate(model_path: Path, data: dict, roll_views: int = 1,
             predictions: dict | None = None, precision: str = "auto") -> dict:
    """Metrics and inference speed of one model on the held-out frames, each frame run as
    ``roll_views`` quarter-turned views (the predictor's test-time augmentation) with the
    backbone in ``precision``; the probabilities go into ``predictions`` (``p_vis``,
    ``p_sub``) when it is given."""
    pred = AmaptPredictor(model_path, num_threads=None, roll_views=roll_views,
                          precision=precision)
    n = len(data["images"])
    p_vis, p_sub, pos, direc, times = [], [], [], [], []
    pred.predict(data["images"][0], 0.0, 0)  # warm-up
    for k in range(n):
        t0 = time.perf_counter()
        p = pred.predict(data["images"][k], k / 30.0, k)
        times.append(time.perf_counter() - t0)
        p_vis.append(p.p_visible)
        p_sub.append(p.p_sub_visible)
        pos.append(p.reference_cam_mm)
        direc.append(p.direction_cam)
    labels = {k: data[k] for k in ("is_vis", "sub_vis", "position_mm", "direction")}
    a = pred.model.max_airways
    if a != labels["is_vis"].shape[1]:
        raise ValueError(f"{model_path}: the model addresses {a} airways, the labels "
                         f"{labels['is_vis'].shape[1]}")
    m = perception_metrics(np.stack(p_vis), np.stack(p_sub), np.stack(pos), np.stack(direc),
                           labels, data["airways"])
    if predictions is not None:
        predictions.update(p_vis=np.stack(p_vis), p_sub=np.stack(p_sub))
    cfg = pred.model.config
    return {"model": str(model_path), "backbone": cfg.backbone,
            "input_px": list(cfg.image_size), "roll_views": roll_views,
            "precision": pred.precision, **m.report(),
            "inference_ms_median": 1e3 * float(np.median(times)),
            "inference_fps": 1.0 / float(np.median(times))}


#: Bands of the true reference point's distance from the camera for the breakdown, mm.
DISTANCE_BANDS_MM = (0.0, 5.0, 10.0, 20.0, 30.0, 40.0)


def error_breakdown(p_vis: np.ndarray, p_sub: np.ndarray, data: dict, names: dict[int, str],
                    threshold: float = 0.5) -> dict:
    """Where one model's isVis and subVis errors are: per evaluated airway the positives,
    true positives, false positives and false negatives (and, for drawn poses, the positives and
    true positives among the frames taken inside that airway), and isVis recall per band of the true
    reference point's distance (an airway seen only up to a few mm ahead: the camera near the
    end of the airway it is in, or a side branch's mouth)."""
    cols = np.nonzero(data["airways"])[0]
    dist = np.linalg.norm(data["position_mm"], axis=-1)
    per_airway = []
    for a in cols:
        row: dict = {"id": int(a), "name": names.get(int(a), f"#{a}")}
        for key, p in (("is_vis", p_vis), ("sub_vis", p_sub)):
            t, y = data[key][:, a].astype(bool), p[:, a] >= threshold
            row[key] = {"positives": int(t.sum()), "tp": int((t & y).sum()),
                        "fp": int((~t & y).sum()), "fn": int((t & ~y).sum())}
        cam = data.get("camera_branch")
        if cam is not None and (cam >= 0).any():  # drawn poses: the network must know where it is
            inside = (cam == a) & data["is_vis"][:, a].astype(bool)
            row["is_vis_inside"] = {"positives": int(inside.sum()),
                                    "tp": int((inside & (p_vis[:, a] >= threshold)).sum())}
        per_airway.append(row)
    t = data["is_vis"][:, cols].astype(bool)
    y = p_vis[:, cols] >= threshold
    d = dist[:, cols]
    bands = []
    for lo, hi in zip(DISTANCE_BANDS_MM[:-1], DISTANCE_BANDS_MM[1:], strict=True):
        s = t & (d >= lo) & (d < hi)
        bands.append({"from_mm": lo, "to_mm": hi, "positives": int(s.sum()),
                      "recall": float((y & s).sum() / s.sum()) if s.any() else float("nan")})
    return {"per_airway": per_airway, "is_vis_recall_by_distance": bands}


def print_breakdown(b: dict) -> None:
    print("errors of the first model (its last precision and roll-view count):")
    has_inside = any("is_vis_inside" in r for r in b["per_airway"])
    print("  airway           isVis pos   tp   fp   fn | subVis pos   tp   fp   fn"
          + (" | from inside pos   tp" if has_inside else ""))
    for r in b["per_airway"]:
        v, s = r["is_vis"], r["sub_vis"]
        i = r.get("is_vis_inside")
        inside = f" | {i['positives']:>15} {i['tp']:>4}" if i else ""
        print(f"  {r['id']:>3} {r['name']:<12} {v['positives']:>5} {v['tp']:>4} {v['fp']:>4} "
              f"{v['fn']:>4} | {s['positives']:>10} {s['tp']:>4} {s['fp']:>4} {s['fn']:>4}"
              + inside)
    print("  isVis recall by the true reference point's distance: " + ", ".join(
        f"{b_['from_mm']:g}-{b_['to_mm']:g} mm {b_['recall']:.2f} ({b_['positives']})"
        for b_ in b["is_vis_recall_by_distance"]))


def train_both(work: Path, frames: int, size: int, budget_min: float, lr: float,
               seed: int) -> tuple[Path, Path]:
    """Data set + the two variants (with and without KL) in ``work``; returns their models."""
    truth, mesh = _phantom()
    scene = LumenScene(truth.tree, np.asarray(mesh.vertices), np.asarray(mesh.faces),
                       "default phantom (seed 0) truth")
    cfg = DatasetConfig(camera=CameraModel(size, size, math.radians(60)))
    ds_dir = work / "dataset"
    if (ds_dir / "manifest.json").exists():
        ds = generate_dataset(scene, ds_dir, frames, seed=seed, config=cfg, resume=True)
    else:
        ds = generate_dataset(scene, ds_dir, frames, seed=seed, config=cfg)
    paths: list[Path] = []
    steps = None  # the ablation takes as many steps as the KL variant made in its budget
    for name, kl in (("kl", True), ("nokl", False)):
        config = TrainConfig(lr=lr, image_size=(size, size), kl=kl, seed=seed, half=True,
                             time_budget_s=None if steps else 60.0 * budget_min / 2,
                             max_steps=steps)
        out = work / name
        res = train(config, open_dataset(ds_dir), out, resume=(out / "checkpoint.pt").exists(),
                    tree=truth.tree)
        print(f"trained {name}: {res.steps} steps, {res.epochs_done} epochs, "
              f"{res.wall_s / 60:.1f} min, {len(ds)} frames")
        paths.append(res.model_path)
        steps = res.steps
    return paths[0], paths[1]


COLUMNS = [("variant", "{:<8}"), ("precision", "{:>7}"), ("roll_views", "{:>5d}"),
           ("is_vis_f1", "{:>9.3f}"),
           ("sub_vis_f1", "{:>10.3f}"),
           ("position_error_median_mm", "{:>7.2f}"), ("orientation_error_median_deg", "{:>8.1f}"),
           ("inference_fps", "{:>6.1f}"), ("n_visible", "{:>9d}")]
HEADERS = ["variant", "prec", "views", "isVis_F1", "subVis_F1", "pos_mm", "orient_deg", "fps",
           "n_visible"]


def _check_models_name_the_tree(models: dict, tree, tree_path) -> None:
    """Exit when a model was trained on another airway tree than the labels' (the plan's with
    ``--tree``, else the phantom's truth, whose ids are ordered otherwise): its ids would be
    scored against other airways' labels, and the figures would mean nothing."""
    from app.pipeline.amapt.model import weights_tree_mismatch

    for name, path in models.items():
        why = weights_tree_mismatch(path, tree)
        if why is not None:
            labels = f"--tree {tree_path}" if tree_path else "the phantom's true tree"
            raise SystemExit(f"{path} ({name}) was trained on another airway tree than the "
                             f"labels' ({labels}: {why}); pass --tree PLAN/tree.json of the "
                             "plan it was trained on (for the shipped weights, the default "
                             "phantom's plan, e.g. out/plan1/tree.json)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, help="model with the KL term (default: the shipped)")
    ap.add_argument("--ablation", type=Path, help="model trained without the KL term")
    ap.add_argument("--tree", type=Path, metavar="TREE_JSON",
                    help="airway ids the models were trained on (a plan's tree.json; default: "
                         "the phantom's true tree)")
    ap.add_argument("--n", type=int, default=1000,
                    help="held-out frames (1000: fewer hold too few visible airways for a "
                         "stable F1; see the README)")
    ap.add_argument("--seed", type=int, default=2024, help="held-out pose seed (2024)")
    ap.add_argument("--gap", type=Path, metavar="PLAN_DIR",
                    help="also score --model on the same poses drawn by the training renderer "
                         "and by the camera on this plan's mesh, with and without its mottling "
                         "(where the held-out scores are lost; uses the plan's airway ids)")
    ap.add_argument("--turn-fraction", type=float, default=0.0, metavar="F",
                    help="share of held-out poses near a bifurcation looking part of the way "
                         "into a child (default 0: the benchmark's poses, along the centerline)")
    ap.add_argument("--poses", type=Path, nargs="+", metavar="NPZ",
                    help="score on these camera poses instead (e.g. bench/drive_perception.py "
                         "--poses-out files: the views of closed-loop drives; --n of them, "
                         "evenly spaced) on the phantom's true anatomy")
    ap.add_argument("--roll-views", type=int, nargs="+", choices=(1, 2, 4),
                    default=[1, SurveyConfig.roll_views], metavar="V",
                    help="score each model with each of these numbers of quarter-turned views "
                         "per frame (1, 2, 4; default 1 and the workstation's 4)")
    ap.add_argument("--precision", nargs="+", choices=("auto", "int8", "float32"),
                    default=["auto"], metavar="P",
                    help="backbone precision(s) to score: auto (int8 when the file is "
                         "calibrated), int8, float32 (default: auto)")
    ap.add_argument("--breakdown", action="store_true",
                    help="also print where the first model's errors are: per airway, and "
                         "isVis recall by the true reference point's distance")
    ap.add_argument("--train", action="store_true", help="make both models first")
    ap.add_argument("--work", type=Path, default=cache_root() / "amapt_bench",
                    help="folder for --train's data set and models")
    ap.add_argument("--frames", type=int, default=8000, help="--train: data set size")
    ap.add_argument("--size", type=int, default=160, help="--train: image and input px")
    ap.add_argument("--budget-min", type=float, default=30.0,
                    help="--train: wall-time budget for both variants together (minutes)")
    ap.add_argument("--lr", type=float, default=1e-4, help="--train: Adam learning rate")
    ap.add_argument("--train-seed", type=int, default=0, help="--train: data and weights seed")
    args = ap.parse_args()
    models = {"kl": args.model or default_model_path(), "no_kl": args.ablation}
    if args.train:
        models["kl"], models["no_kl"] = train_both(args.work, args.frames, args.size,
                                                   args.budget_min, args.lr, args.train_seed)
    models = {k: v for k, v in models.items() if v is not None}
    if not models:
        raise SystemExit("no model: pass --model / --ablation, or --train")
    t0 = time.perf_counter()
    tree = None
    if args.tree is None and args.gap is not None:
        args.tree = args.gap / "tree.json"
    if args.tree is not None:
        from app.pipeline.airway_tree import AirwayTree

        tree = AirwayTree.load(args.tree)
    _check_models_name_the_tree(models, tree or _phantom()[0].tree, args.tree)
    try:  # PoseConfig checks the share
        poses = dataclasses.replace(MAIN_AIRWAYS, turn_fraction=args.turn_fraction)
    except ValueError as e:
        raise SystemExit(f"--turn-fraction: {e}") from None
    given = None
    if args.poses and args.gap is not None:
        raise SystemExit("--gap draws its own held-out poses: it does not combine with --poses")
    if args.poses:
        from app.pipeline.amapt.given_poses import load_poses

        given = load_poses(*args.poses)[0]
    data = held_out_frames(args.n, args.seed, tree, poses=poses, given=given)
    print(f"{len(data['images'])} held-out simulated-camera frames in "
          f"{time.perf_counter() - t0:.0f} s; "
          f"{int(data['is_vis'][:, data['airways']].sum())} visible (frame, airway) pairs of "
          f"generations 0-3")
    first_pred: dict = {}
    runs = [(name, path, prec, views) for name, path in models.items()
            for prec in args.precision for views in args.roll_views]
    first = runs[0][0]  # the breakdown is of the first model's last run (views, precision)
    rows = [{"variant": name, **evaluate(Path(path), data, views,
                                         first_pred if name == first else None, prec)}
            for name, path, prec, views in runs]
    print(f"CPU: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (fps is this "
          "machine's, shared)")
    print(" ".join(f"{h:>{len(fmt.format(rows[0][c]))}}" for h, (c, fmt) in
                   zip(HEADERS, COLUMNS, strict=True)))
    for r in rows:
        print(" ".join(fmt.format(r[c]) for c, fmt in COLUMNS))
    breakdown = None
    if args.breakdown:
        truth_tree = tree or _phantom()[0].tree
        names = {b.id: b.label for b in truth_tree.branches}
        breakdown = error_breakdown(first_pred["p_vis"], first_pred["p_sub"], data, names)
        print_breakdown(breakdown)
    gap = []
    if args.gap is not None:
        gap = domain_gap(Path(models.get("kl") or next(iter(models.values()))), args.n,
                         args.seed, args.gap, poses)
        print("domain gap (same poses, the first model):")
        for r in gap:
            print(f"  {r['variant']:<40}" + " ".join(fmt.format(r[c]) for c, fmt in COLUMNS[3:7]))
    OUT.mkdir(exist_ok=True)
    report = {"held_out": {"n_frames": len(data["images"]), "seed": args.seed,
                           "camera": "SimCameraCore 224 x 224 px, 60 deg",
                           "poses": ("given (--poses)" if args.poses
                                     else "inside generations 0-3"),
                           "turn_fraction": args.turn_fraction,
                           "given_poses": [str(p) for p in args.poses or []],
                           "airways": "generations 0-3"},
              "cpu": {"cores": os.cpu_count(), "load_average_1min": os.getloadavg()[0]},
              "acceptance": {"is_vis_f1": 0.90, "sub_vis_f1": 0.85,
                             "position_error_median_mm": 3.0,
                             "orientation_error_median_deg": 10.0, "inference_fps": 15.0},
              "rows": rows, "domain_gap": gap, "breakdown": breakdown}
    (OUT / "amapt.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {OUT / 'amapt.json'}")


if __name__ == "__main__":
    main()
