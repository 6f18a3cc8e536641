"""``spreg``: the SpReg workstation's command line.

Subcommands available now: ``demo`` (the browser workstation on the embedded phantom),
``serve`` (the browser workstation over CT folders), ``phantom``
(write a synthetic chest CT with its ground truth), ``plan`` (segmentation, centerline tree,
surfaces), ``sim`` (a picture of the simulator's camera beside the virtual bronchoscopy) and
``info`` (load a CT and describe it), ``dataset`` (labelled AMAPT training frames),
``train`` and ``average`` (AMAPT weights: train, average fine-tunes), ``traverse`` (a
simulated autonomous survey), ``register`` (DA-ICP of a trajectory to a centerline).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from app import __version__

log = logging.getLogger("spreg")


def _phantom_config(args: argparse.Namespace):
    from app.pipeline.phantom import SIZES, PhantomConfig

    spacing = tuple(args.spacing) if args.spacing else SIZES[args.size]
    return PhantomConfig(seed=args.seed, spacing_mm=spacing, low_dose=args.low_dose,
                         patient_position=args.patient_position)


def _add_phantom_options(p: argparse.ArgumentParser) -> None:
    from app.pipeline.phantom import SIZES

    p.add_argument("--seed", type=int, default=0, help="phantom seed (default 0: the demo's)")
    p.add_argument("--size", choices=sorted(SIZES), default="full",
                   help="voxel-size preset: full = 0.8 x 0.8 x 1.0 mm, small = 1.6 x 1.6 x 2.0 mm")
    p.add_argument("--spacing", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="voxel size in mm (overrides --size)")
    p.add_argument("--low-dose", action="store_true", help="triple the image noise (~60 HU)")
    p.add_argument("--patient-position", choices=("HFS", "FFS"), default="HFS",
                   help="head-first or feet-first supine (slice order and axes written)")


def _refuse_existing_out(args: argparse.Namespace) -> None:
    """FileExistsError when ``args.out`` exists and ``--overwrite`` was not given (checked
    before a command's work, so that a long run does not end in the refusal)."""
    if args.out.exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} already exists (use --overwrite to replace it)")


def cmd_phantom(args: argparse.Namespace) -> int:

    from app.pipeline.phantom import build_phantom, write_phantom
    from app.pipeline.preview import coronal_preview

    config = _phantom_config(args)
    _refuse_existing_out(args)  # before the build's seconds, not after
    log.info("building phantom seed %d at %s mm", config.seed, config.spacing_mm)
    phantom = build_phantom(config)
    out = write_phantom(phantom, args.out, overwrite=args.overwrite)
    tree = phantom.tree
    print(f"wrote {out}/dicom ({phantom.ct.shape[2]} slices of {phantom.ct.shape[0]} x "
          f"{phantom.ct.shape[1]}) and {out}/truth (tree: {len(tree)} branches, generations "
          f"0-{tree.max_generation})")
    if args.preview:
        _save_png(args.preview, coronal_preview(phantom.ct, tree))
        print(f"wrote {args.preview}")
    return 0


def _save_png(path: Path, image) -> None:
    """Write an RGB uint8 array as a PNG atomically (temporary file, then rename)."""
    import io

    from PIL import Image

    from app.pipeline.atomic import write_bytes_atomic

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    write_bytes_atomic(path, buf.getvalue())


def cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from app.pipeline.volume import load_ct

    ct = load_ct(args.ct_path, series_uid=args.series_uid)
    i = ct.info
    lo, hi = ct.bounds_ct()
    print(f"source      {i.source_path} ({i.source_format}, {i.n_files} files)")
    print(f"modality    {i.modality}   series {i.series_instance_uid or '-'}")
    print(f"description {i.series_description or '-'}")
    print(f"shape       {ct.shape} [i, j, k]   dtype {ct.hu.dtype}")
    print(f"spacing     {np.round(ct.spacing_mm, 4).tolist()} mm")
    print(f"extent LPS  {np.round(lo, 1).tolist()} .. {np.round(hi, 1).tolist()} mm")
    print(f"HU range    {int(ct.hu.min())} .. {int(ct.hu.max())}")
    for note in i.notes:
        print(f"note        {note}")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.pipeline.plan import load_plan, make_plan, save_plan
    from app.pipeline.segmentation import SegmentationError
    from app.pipeline.volume import load_ct

    _refuse_existing_out(args)
    ct = load_ct(args.ct_path, series_uid=args.series_uid)
    with tqdm(total=100, desc="planning", unit="%", disable=args.quiet,
              bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}") as bar:
        def progress(fraction: float, message: str) -> None:
            bar.n = round(100 * fraction)
            bar.set_postfix_str(message)
        try:
            plan = make_plan(ct, seed_ct=args.seed_point, threshold_hu=args.threshold,
                             progress=progress)
        except SegmentationError as e:
            raise SegmentationError(f"{e} (spreg plan ... --seed-point X Y Z, --threshold HU)"
                                    ) from e
    out = save_plan(plan, args.out, overwrite=args.overwrite)
    plan = load_plan(out)  # what was written is what is reported
    t = plan.timings_s
    print(f"wrote {out}: {len(plan.tree)} branches (generations 0-{plan.tree.max_generation}), "
          f"named {', '.join(sorted(plan.tree.names))}; {len(plan.landmarks)} landmarks")
    print("stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))
    for note in plan.notes:
        print(f"note: {note}")
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    import numpy as np

    from app.devices.base import RobotCommand
    from app.devices.sim.world import SimConfig, SimWorld, anatomy_from_phantom
    from app.pipeline.phantom import build_phantom
    from app.pipeline.render import EndoscopeRenderer, label_faces_by_branch

    phantom = build_phantom(_phantom_config(args))
    anatomy = anatomy_from_phantom(phantom.truth)
    world = SimWorld(anatomy, SimConfig(seed=args.sim_seed))
    dev = world.devices()
    dev.robot.command(RobotCommand(insertion_velocity_mm_s=8.0))
    world.run_for(args.seconds)
    frame = dev.camera.read()
    ct_T_cam = world._robot.tip_pose_ct() @ world.ground_truth().tip_T_cam
    mesh = anatomy.mesh
    renderer = EndoscopeRenderer(mesh.vertices, mesh.faces, camera=world.config.camera,
                                 face_branch_ids=label_faces_by_branch(mesh.vertices, mesh.faces,
                                                                       anatomy.tree))
    virtual = renderer.render(ct_T_cam).rgb
    gap = np.full((virtual.shape[0], 8, 3), 255, dtype=np.uint8)
    _save_png(args.png, np.concatenate([virtual, gap, frame.image], axis=1))
    print(f"wrote {args.png}: virtual bronchoscopy (left) and simulated camera (right) at "
          f"{world.t_s:.1f} s, {dev.robot.state().insertion_mm:.0f} mm inserted")
    return 0


def cmd_register(args: argparse.Namespace) -> int:
    from app.pipeline.registration import da_icp
    from app.pipeline.registration_io import (
        read_centerline_csv,
        read_trajectory_csv,
        write_result_json,
    )

    if args.plan is not None:
        target = args.plan / "centerline.csv"
        if not (args.plan / "plan.json").is_file() or not target.is_file():
            raise FileNotFoundError(f"{args.plan} is not a plan folder (no plan.json and "
                                    "centerline.csv; make one with spreg plan)")
    else:
        target = args.centerline
    _refuse_existing_out(args)
    traj = read_trajectory_csv(args.trajectory)
    for note in traj.notes:
        print(f"note: {args.trajectory}: {note}", file=sys.stderr)
    cl = read_centerline_csv(target)
    res = da_icp(traj.positions_em, cl.points_ct, cl.directions,
                 trajectory_directions=traj.directions_em(), trajectory_valid=traj.valid,
                 centerline_branch_ids=cl.branch_ids,
                 trachea_ct=None if args.no_trachea_start else cl.trachea())
    out = write_result_json(args.out, res, trajectory_path=args.trajectory, target_path=target,
                            software=f"spreg {__version__}")
    q = res.quality
    print(f"wrote {out}: RMS {q.rms_mm:.2f} mm, {100 * q.inlier_fraction:.0f} % inliers, "
          f"{q.n_points} points ({q.n_dropped} of {q.n_samples} samples "
          f"invalid), confidence {q.confidence}")
    if q.confidence != "high":
        for reason in q.reasons:
            print(f"warning: {reason}", file=sys.stderr)
        return 3
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from datetime import UTC, datetime

    from app.pipeline import export

    if args.format != "igtl" and args.out is None:
        raise ValueError(f"--out is required for --format {args.format}")
    if args.format == "slicer-ras" and args.em_input not in ("igtl", "file"):
        raise ValueError("--format slicer-ras needs --em-input: 'igtl' when the EM tool reaches "
                         "Slicer over OpenIGTLink (PLUS), 'file' when EM data are loaded from "
                         "LPS files")
    if args.format == "igtl" and args.em_input is None:  # no default: a wrong frame misplaces
        raise ValueError("--format igtl needs --em-input: 'lps' for a receiver working in the "
                         "CT's DICOM frame (ct_T_em as it is), 'igtl' or 'file' for 3D Slicer "
                         "(it reads the matrix as RAS) with the EM tool streamed over "
                         "OpenIGTLink or loaded from LPS files")
    if args.em_input == "lps" and args.format != "igtl":
        raise ValueError("--em-input lps is for --format igtl only")
    result = export.read_registration_result(args.result)
    if result.metadata.confidence == "low" and not args.allow_low_confidence:
        raise ValueError(f"{args.result} holds a low-confidence registration (its 'reasons' "
                         "say why): check it before a navigation system uses it, and pass "
                         "--allow-low-confidence to export it anyway")
    ct_T_em = result.ct_T_em
    now = datetime.now(UTC)
    meta = replace(result.metadata, created=result.metadata.created
                   or now.isoformat(timespec="seconds"), software_version=__version__)
    ct_info = None
    if args.ct is not None:
        from app.pipeline.volume import load_ct

        ct_info = load_ct(args.ct, series_uid=args.series_uid).info
        meta = replace(meta, ct_series_instance_uid=ct_info.series_instance_uid,
                       ct_study_instance_uid=ct_info.study_instance_uid,
                       ct_frame_of_reference_uid=ct_info.frame_of_reference_uid)
    out, fmt = args.out, args.format
    if fmt == "json":
        export.write_transform_json(out, ct_T_em, meta, overwrite=args.overwrite)
        print(f"wrote {out}: ct_T_em (em -> ct, LPS mm, {export.CONVENTION})")
    elif fmt == "tfm":
        export.write_itk_tfm(out, ct_T_em, overwrite=args.overwrite)
        print(f"wrote {out}: ITK AffineTransform holding em_T_ct (fixed = CT, moving = EM, "
              "LPS). In Slicer: load it, put EM data loaded from LPS files under it")
    elif fmt == "slicer-ras":
        export.write_slicer_matrix(out, ct_T_em, em_input=args.em_input,
                                   overwrite=args.overwrite)
        print(f"wrote {out}: Slicer 'to parent' matrix (RAS) for EM data arriving by "
              f"{'OpenIGTLink' if args.em_input == 'igtl' else 'LPS files'}. In Slicer: "
              "Transforms module, new transform, paste the file's 16 numbers; put the EM "
              "nodes under it")
    elif fmt == "dicom-reg":
        if ct_info is None:
            raise ValueError("--format dicom-reg needs --ct CT_PATH (the DICOM series whose "
                             "Frame of Reference the registration refers to)")
        export.write_dicom_registration(out, ct_T_em, ct_info, created=now, metadata=meta,
                                        overwrite=args.overwrite)
        reg = export.read_dicom_registration(out)
        print(f"wrote {out}: Spatial Registration, tracker FoR {reg.em_frame_of_reference_uid}"
              f" -> CT FoR {reg.ct_frame_of_reference_uid}")
    else:
        from app.devices.base import DeviceError
        from app.devices.igtl import push_transform

        matrix = ct_T_em if args.em_input == "lps" else export.slicer_to_parent_ras(
            ct_T_em, em_input=args.em_input)
        try:
            push_transform(matrix, args.host, args.port, args.device_name,
                           timeout_s=args.timeout)
        except DeviceError as e:
            print(f"spreg export: error: {e}", file=sys.stderr)
            return 2
        what = "ct_T_em (LPS)" if args.em_input == "lps" else "Slicer RAS 'to parent' matrix"
        print(f"sent {what} as TRANSFORM {args.device_name!r} to {args.host}:{args.port}")
    return 0


def _given_poses(args: argparse.Namespace):
    """``--poses`` files as a :class:`GivenPoses` (None without them)."""
    if not args.poses:
        return None
    from app.pipeline.amapt.given_poses import GivenPoses, load_poses

    ct_T_cam, source = load_poses(*args.poses)
    return GivenPoses(ct_T_cam, args.poses_fraction, source=source)


def cmd_dataset(args: argparse.Namespace) -> int:
    import dataclasses
    import math
    import time

    import numpy as np
    from tqdm import tqdm

    from app.pipeline.amapt.dataset import (
        AppearanceConfig,
        DatasetConfig,
        LumenScene,
        PoseConfig,
        ShapeConfig,
        TubeConfig,
        generate_dataset,
        open_dataset,
    )
    from app.pipeline.render import CameraModel

    tubes = TubeConfig(**({} if args.tube_fraction is None else {"fraction": args.tube_fraction}),
                       **({} if args.tube_prune is None
                          else {"prune_probability": args.tube_prune}),
                       **({} if args.tube_grow is None
                          else {"grow_probability": args.tube_grow}))
    config = DatasetConfig(
        shape=ShapeConfig(enabled=not args.no_reshape, tubes=tubes,
                          wall_offset_mm=tuple(args.mesh_offset)),
        camera=CameraModel(args.size, args.size, math.radians(args.fov)),
        frames_per_shard=args.shard_size,
        poses=dataclasses.replace(
            PoseConfig(), retrograde_fraction=args.retrograde,
            **({} if args.deeper_weight is None else {"deeper_weight": args.deeper_weight}),
            **({} if args.generation_weights is None
               else {"generation_weights": tuple(args.generation_weights)}),
            **({} if args.turn_fraction is None else {"turn_fraction": args.turn_fraction})),
        appearance=AppearanceConfig(enabled=not args.no_augment),
        given_poses=_given_poses(args))
    scene = LumenScene.from_plan(args.plan_dir)
    start = len(open_dataset(args.out)) if args.resume and (args.out / "manifest.json").exists() \
        else 0
    t0 = time.perf_counter()
    with tqdm(total=args.n, initial=start, desc="frames", unit="frame", disable=args.quiet) as bar:
        def progress(fraction: float, message: str) -> None:
            bar.update(round(fraction * args.n) - bar.n)
        try:
            ds = generate_dataset(scene, args.out, args.n, seed=args.seed, config=config,
                                  resume=args.resume, overwrite=args.overwrite, progress=progress,
                                  workers=args.workers)
        except KeyboardInterrupt:
            kept = len(open_dataset(args.out)) if (args.out / "manifest.json").exists() else 0
            print(f"interrupted: {kept} frames kept in {args.out}; add --resume to continue",
                  file=sys.stderr)
            raise
    elapsed = time.perf_counter() - t0
    labels = ds.load(keys=("is_vis", "sub_vis"))
    vis = labels["is_vis"].sum(axis=1)
    made = len(ds) - start
    rate = f", {made / elapsed:.1f} frames/s" if made and elapsed > 0 else ""
    print(f"wrote {args.out}: {len(ds)} frames of {args.size} x {args.size} px in "
          f"{len(ds.shards)} shards{rate}; airways visible per frame {vis.mean():.1f} "
          f"(none in {np.mean(vis == 0):.0%}), bifurcations {labels['sub_vis'].sum(1).mean():.1f}")
    return 0


def cmd_average(args: argparse.Namespace) -> int:
    from app.pipeline.amapt.model import average_models, save_model

    model, tree = average_models(args.models, args.weights)
    out = save_model(model, args.out, half=args.half, trained_on=tree)
    print(f"wrote {out}: the average of {len(args.models)} models (float32 inference until "
          "'spreg calibrate' measures its int8 calibration)")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import time

    from app.pipeline.amapt.dataset import open_dataset
    from app.pipeline.amapt.quantize import (
        calibrate_model_file,
        dataset_calibration_frames,
        int8_engine,
    )

    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    engine = int8_engine()
    if engine is None:
        raise SystemExit("this torch build has no quantised CPU engine: int8 inference is "
                         "unavailable here, the model runs in float32")
    frames = dataset_calibration_frames(open_dataset(args.dataset), args.frames)
    t0 = time.perf_counter()
    out = calibrate_model_file(args.model, frames, out=args.out)
    print(f"wrote {out}: int8 calibration of the backbone on {len(frames)} frames of "
          f"{args.dataset} ({engine} engine, {time.perf_counter() - t0:.0f} s)")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.pipeline.airway_tree import AirwayTree
    from app.pipeline.amapt.dataset import open_dataset
    from app.pipeline.amapt.train import TrainConfig, train

    ds = open_dataset(args.dataset)
    tree_path = args.tree
    if tree_path is None:  # the plan (or phantom) folder the data set was made from, if any
        src = Path(ds.manifest.get("plan", {}).get("path") or "")
        tree_path = next((p for p in (src / "tree.json", src / "truth" / "tree.json")
                          if str(src) and p.is_file()), None)
    tree = AirwayTree.load(tree_path) if tree_path else None
    if args.tree is None and tree is not None:
        from app.pipeline.amapt.dataset import tree_sha256

        if tree_sha256(tree) != ds.tree_sha256:
            print(f"note: {tree_path} is no longer the data set's airway tree (planned again?): "
                  "validation covers all airways", file=sys.stderr)
            tree = None
    if args.init is not None:
        from app.pipeline.amapt.model import read_model_tree

        init_tree = read_model_tree(args.init)
        if (init_tree is not None and ds.tree_sha256 is not None
                and init_tree["tree_sha256"] != ds.tree_sha256):
            print(f"note: {args.init} was trained on another airway tree: its backbone and "
                  "attention carry over, while its per-airway heads, which stand for that "
                  "tree's airway ids, are relearned for this data set's (a longer run than a "
                  "fine-tune on the same plan)", file=sys.stderr)
    config = TrainConfig(
        epochs=args.epochs, batch_size=args.batch, lr=args.lr, backbone=args.backbone,
        image_size=(args.size, args.size), kl=not args.no_kl, seed=args.seed, half=args.half,
        time_budget_s=None if args.time_budget is None else 60.0 * args.time_budget,
        max_steps=args.max_steps, device=args.device, lr_schedule=args.schedule,
        init_weights=None if args.init is None else str(args.init))
    with tqdm(total=1000, desc="training", disable=args.quiet,
              bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining} {postfix}"
              ) as bar:
        def progress(fraction: float, message: str) -> None:
            bar.update(round(1000 * fraction) - bar.n)
            bar.set_postfix_str(message)  # one redraw per step (about a second on a CPU)
        res = train(config, ds, args.out, resume=args.resume, tree=tree, progress=progress)
    why = ""
    if res.stopped_early:  # by one of the two limits; the step count tells which
        by_steps = config.max_steps is not None and res.steps >= config.max_steps
        why = " (max steps reached)" if by_steps else " (time budget reached)"
    print(f"wrote {res.model_path}: {res.steps} steps, {res.epochs_done} epochs in "
          f"{res.wall_s / 60:.1f} min{why}")
    val = res.history[-1].get("val") if res.history else None
    if val:
        print(f"validation ({'generations 0-3' if tree else 'all airways'}): isVis F1 "
              f"{val['is_vis_f1']:.3f}, subVis F1 {val['sub_vis_f1']:.3f}, position error "
              f"median {val['position_error_median_mm']:.1f} mm, orientation error median "
              f"{val['orientation_error_median_deg']:.1f} deg")
    return 0


def _add_train_parser(sub) -> None:
    p = sub.add_parser("train", help="train the AMAPT network on a data set",
                       description="Train AMAPT (Adam, eq. 10 with the paper's weights, synthetic "
                                   "gaze prior) on DATASET and write MODEL_DIR/model.pt, "
                                   "checkpoint.pt and history.json. Uses a GPU when present; "
                                   "under torchrun (WORLD_SIZE > 1) it trains with DDP.")
    p.add_argument("dataset", type=Path, help="data set folder written by 'spreg dataset'")
    p.add_argument("--out", required=True, type=Path, metavar="MODEL_DIR")
    p.add_argument("--epochs", type=int, default=120, help="epochs (120, the paper's)")
    p.add_argument("--batch", type=int, default=32, help="batch size per process (32)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (1e-4)")
    p.add_argument("--backbone", choices=("resnet18", "resnet50"), default="resnet18")
    p.add_argument("--size", type=int, default=160, help="network input width and height (160)")
    p.add_argument("--schedule", choices=("constant", "cosine"), default="constant",
                   help="learning rate: constant (the paper's) or a cosine fall to lr/50")
    p.add_argument("--init", type=Path, metavar="MODEL",
                   help="start from these weights (a model.pt of the same network)")
    p.add_argument("--no-kl", action="store_true", help="ablation: no gaze KL term (eq. 4)")
    p.add_argument("--seed", type=int, default=0, help="weights, split, order and gaze seed")
    p.add_argument("--resume", action="store_true", help="continue MODEL_DIR/checkpoint.pt")
    p.add_argument("--time-budget", type=float, metavar="MIN",
                   help="stop after this many minutes (checkpoint and model written)")
    p.add_argument("--max-steps", type=int, metavar="N",
                   help="stop after N optimizer steps in all (an ablation's equal share of "
                        "training; the cosine rate falls over them)")
    p.add_argument("--half", action="store_true", help="write model.pt in float16")
    p.add_argument("--device", help="cpu, cuda, cuda:1... (default: CUDA when present)")
    p.add_argument("--tree", type=Path, metavar="TREE_JSON",
                   help="airway tree for generation 0-3 metrics (default: the data set's plan)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("average", help="average the weights of AMAPT fine-tunes of one start",
                       description="Write the weight average ('model soup') of AMAPT models of "
                                   "the same network and airway tree, fine-tuned from one "
                                   "start (on other data or with other options).")
    p.add_argument("models", type=Path, nargs="+", metavar="MODEL", help="model files (2+)")
    p.add_argument("--out", required=True, type=Path, metavar="MODEL_PT")
    p.add_argument("--weights", type=float, nargs="+", metavar="W",
                   help="one weight per model (default: equal)")
    p.add_argument("--half", action="store_true", help="write float16")
    p.set_defaults(func=cmd_average)

    p = sub.add_parser("calibrate", help="measure an AMAPT model's int8 calibration",
                       description="Run frames of DATASET through MODEL's backbone, record the "
                                   "range of every activation and store it in the model file "
                                   "(or in the copy --out), atomically. The predictor then runs "
                                   "the backbone in int8 on the CPU, 1.5-4 times faster.")
    p.add_argument("model", type=Path, metavar="MODEL", help="model file")
    p.add_argument("dataset", type=Path, metavar="DATASET",
                   help="data set folder written by 'spreg dataset'")
    p.add_argument("--frames", type=int, default=256, help="frames to calibrate on (256)")
    p.add_argument("--out", type=Path, metavar="MODEL_PT",
                   help="write a calibrated copy instead of changing MODEL")
    p.set_defaults(func=cmd_calibrate)


def cmd_traverse(args: argparse.Namespace) -> int:
    from app.pipeline.plan import load_plan
    from app.pipeline.traversal import DEFAULT_LANDMARKS
    from app.survey import SurveyConfig, run_survey

    if not args.sim:
        raise ValueError("only simulated surveys run from the command line (add --sim); a "
                         "survey on real devices runs from the workstation (spreg serve)")
    plan = load_plan(args.plan)
    kind = args.perceiver
    if kind == "auto":
        from app.pipeline.amapt.predictor import default_model_path
        from app.survey import WeightsPlanMismatch, check_weights_fit_plan

        shipped = default_model_path()
        found = args.model is not None or shipped is not None
        if args.model is None and shipped is not None:
            try:
                check_weights_fit_plan(shipped, plan)
            except WeightsPlanMismatch:
                found = False
                print(f"note: the shipped AMAPT weights ({shipped.name}) were trained on the "
                      "default phantom's plan, not this one: driving with the simulator's "
                      "oracle perceiver (pass --model with weights trained for this plan)",
                      file=sys.stderr)
        elif not found:
            print("note: no AMAPT weights (data/amapt_default.pt or --model): driving with the "
                  "simulator's oracle perceiver", file=sys.stderr)
        kind = "amapt" if found else "oracle"
    cfg = SurveyConfig(seed=args.seed, perceiver=kind,
                       model_path=None if args.model is None else str(args.model),
                       roll_views=args.roll_views or SurveyConfig.roll_views,
                       precision=args.precision,
                       landmarks=tuple(args.landmarks) if args.landmarks else DEFAULT_LANDMARKS,
                       record_video=not args.no_video)
    cfg = dataclasses.replace(cfg, autopilot=dataclasses.replace(
        cfg.autopilot, time_limit_s=args.time_limit))

    def progress(st) -> None:
        if not args.quiet:
            print(f"  {st.elapsed_s:6.1f} s  {st.state:8s} {st.mode:9s} -> {st.target_name:8s} "
                  f"landmarks {len(st.landmarks_reached)}", file=sys.stderr)

    from app.ct_source import case_id_of

    res = run_survey(plan, args.out, cfg, case_id=args.case or case_id_of(plan.ct_info),
                     plan_id=str(args.plan), progress=progress)
    if (res.folder.parent / "sessions.db").is_file():  # a workstation's sessions root
        from app.sessions import SessionIndex

        SessionIndex(res.folder.parent).update(res.folder)
        print(f"indexed in {res.folder.parent / 'sessions.db'} (the page's Review tab lists it)")
    st = res.status
    print(f"survey {st.state} in {st.elapsed_s:.1f} s simulated ({kind} perceiver): "
          f"{len(st.landmarks_reached)} landmarks reached ({', '.join(st.landmarks_reached)})"
          + (f"; {st.reason}" if st.reason and (st.state != "done" or st.landmarks_skipped)
             else ""))
    if res.registration is None:
        print(f"registration failed: {res.registration_error}", file=sys.stderr)
        return 3
    q = res.registration.quality
    print(f"wrote {res.folder / 'registration.json'}: RMS {q.rms_mm:.2f} mm, "
          f"{100 * q.inlier_fraction:.0f} % inliers, confidence {q.confidence}; "
          f"simulator truth in {res.folder / 'ground_truth.json'}")
    for reason in q.reasons:
        print(f"warning: {reason}", file=sys.stderr)
    return 0 if res.completed and q.confidence == "high" else 3


def _add_traverse_parser(sub) -> None:
    p = sub.add_parser("traverse", help="run a whole autonomous survey on the simulator",
                       description="Drive the simulated patient of PLAN (a phantom's exact "
                                   "anatomy when the plan's CT is a phantom, else the planned "
                                   "surface) through the registration landmarks, recording a "
                                   "session into SESSION_DIR, then register it (DA-ICP) into "
                                   "SESSION_DIR/registration.json. Exit 0 when every landmark "
                                   "was reached and the registration is confident, 3 otherwise.")
    p.add_argument("--plan", required=True, type=Path, help="plan folder (spreg plan)")
    p.add_argument("--sim", action="store_true", help="on the simulator (required for now)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed: patient pose, noise")
    p.add_argument("--out", required=True, type=Path, metavar="SESSION_DIR",
                   help="session folder to create (must not exist)")
    p.add_argument("--perceiver", choices=("auto", "amapt", "oracle"), default="auto",
                   help="AMAPT network, or the simulator's oracle (true geometry; the upper "
                        "bound); auto: AMAPT when weights are found")
    p.add_argument("--model", type=Path, help="AMAPT weights (default data/amapt_default.pt)")
    p.add_argument("--roll-views", type=int, choices=(1, 2, 4), default=None,
                   help="quarter-turned views of each frame the AMAPT predictor averages "
                        "(default 4; 1: the frame alone, the fastest)")
    p.add_argument("--precision", choices=("auto", "int8", "float32"), default="auto",
                   help="the AMAPT backbone's arithmetic on the CPU; auto (default): int8 when "
                        "the weights carry an int8 calibration (spreg calibrate), else float32")
    p.add_argument("--landmarks", nargs="+", metavar="NAME",
                   help="airways to visit in order (default: RMB RUL BronInt RML RLL LMB LUL "
                        "LLL)")
    p.add_argument("--time-limit", type=float, default=300.0, help="seconds simulated (300)")
    p.add_argument("--no-video", action="store_true", help="do not record the camera video")
    p.add_argument("--case", help="case id for the session index (default: ct- and a hash "
                                  "of the CT's SeriesInstanceUID; no patient data)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_traverse)


def cmd_demo(args: argparse.Namespace) -> int:
    from app.ui.launch import build_demo, serve_forever

    print("Preparing the embedded phantom (the first run builds and caches it, about 12 s)...")
    app = build_demo(_phantom_config(args), host=args.host, port=args.port,
                     sessions_root=args.sessions, sim_seed=args.sim_seed)
    serve_forever(app, args.host)
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from app.ui.launch import build_serve, serve_forever
    from app.workflow_devices import backend_from_args

    app = build_serve(args.ct_root, host=args.host, port=args.port,
                      sessions_root=args.sessions, sim_seed=args.sim_seed,
                      backend=backend_from_args(args))
    serve_forever(app, args.host)
    return 0


def _add_server_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--sessions", type=Path, metavar="DIR",
                   help="session folders and their index sessions.db (default: $SPREG_SESSIONS "
                        "or sessions/ in the cache)")
    p.add_argument("--sim-seed", type=int, default=0,
                   help="simulated session seed: hidden patient placement, breathing, noise")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spreg",
        description="SpReg workstation: autonomous CT-to-patient registration for robotic "
                    "bronchoscopy. Run 'spreg COMMAND --help' for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"spreg {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("demo", help="start the web workstation on the embedded simulated patient",
                       description="Start the browser workstation on the synthetic phantom (built "
                                   "and cached on first use) with simulated devices, and serve "
                                   "it until Ctrl-C.")
    _add_server_options(p)
    _add_phantom_options(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("serve", help="start the web workstation over your CT folders",
                       description="Start the browser workstation; CTs are loaded from the page, "
                                   "browsing the --ct-root folders (nothing outside them is "
                                   "readable) or uploading a DICOM zip. Devices: the simulator "
                                   "(a simulated patient made from the planned CT).")
    p.add_argument("--ct-root", type=Path, action="append", required=True, metavar="DIR",
                   help="a folder the page may browse for CTs (repeat for several)")
    from app.workflow_devices import add_device_options

    add_device_options(p)  # --devices sim|igtl, --igtl HOST:PORT, --igtl-device, --video
    _add_server_options(p)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("phantom", help="write a synthetic chest CT and its ground truth",
                       description="Write OUT/dicom/ (a CT series) and OUT/truth/ (tree.json, "
                                   "phantom.json). Deterministic for a given seed and size.")
    _add_phantom_options(p)
    p.add_argument("--out", required=True, type=Path, help="output folder (must not exist)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--preview", type=Path, help="also write a coronal PNG with the tree drawn")
    p.set_defaults(func=cmd_phantom)

    p = sub.add_parser("plan", help="plan a CT: airway segmentation, centerline tree, surfaces",
                       description="Segment the airways of a CT, extract the named centerline "
                                   "tree and landmarks, build the surfaces, and write PLAN_DIR "
                                   "(plan.json, mask.nrrd, tree.json, centerline.csv, lumen.ply, "
                                   "lumen_display.ply).")
    p.add_argument("ct_path", type=Path, help="DICOM folder, .zip, .nii(.gz), .nrrd or .mha")
    p.add_argument("--out", required=True, type=Path, help="plan folder to write")
    p.add_argument("--series-uid", help="SeriesInstanceUID to load when the folder has several")
    p.add_argument("--seed-point", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="a point in the trachea (LPS mm) when the automatic search fails")
    p.add_argument("--threshold", type=float, metavar="HU",
                   help="grow the airways at this HU instead of choosing automatically")
    p.add_argument("--overwrite", action="store_true", help="replace PLAN_DIR if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("sim", help="run the simulator a few seconds and save a picture",
                       description="Drive the simulated scope down the phantom's trachea and save "
                                   "the virtual bronchoscopy and the simulated camera frame at the "
                                   "same pose, side by side.")
    _add_phantom_options(p)
    p.add_argument("--sim-seed", type=int, default=0,
                   help="session seed: hidden patient placement, breathing, noise")
    p.add_argument("--seconds", type=float, default=6.0, help="how long to drive (s)")
    p.add_argument("--png", required=True, type=Path, help="picture to write")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser(
        "register", help="register an EM trajectory to the CT centerline (DA-ICP)",
        description="DA-ICP of a trajectory CSV (t,x,y,z,qw,qx,qy,qz[,quality][,valid]; em mm) "
                    "to a centerline (x,y,z,dx,dy,dz,branch_id,generation; ct LPS mm). Writes "
                    "RESULT.json with ct_T_em (row-major), rms_mm, confidence and the quality "
                    "report. Exit status 0: high confidence; 3: written, but low confidence "
                    "(the reasons are printed); 2: refused (nothing written).")
    p.add_argument("--trajectory", type=Path, required=True, metavar="TRAJ.csv")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--centerline", type=Path, metavar="CENTERLINE.csv")
    g.add_argument("--plan", type=Path, metavar="PLAN_DIR", help="use the plan's centerline.csv")
    p.add_argument("--out", type=Path, required=True, metavar="RESULT.json")
    p.add_argument("--no-trachea-start", action="store_true",
                   help="do not assume the survey starts in the trachea (search all axes; "
                        "finds a wrong pose far more often, then flagged low confidence)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing RESULT.json")
    p.set_defaults(func=cmd_register)

    p = sub.add_parser(
        "export", help="export ct_T_em to a navigation system (file or OpenIGTLink)",
        description="Export RESULT.json's ct_T_em (EM tracker -> CT, LPS mm). Formats: json "
                    "(ct_T_em with frames and metadata), tfm (ITK text transform holding "
                    "em_T_ct, the resampling direction; Slicer reads it as the right 'to "
                    "parent' for EM data loaded from LPS files), slicer-ras (16 numbers to "
                    "paste into Slicer's Transforms module; needs --em-input), dicom-reg "
                    "(DICOM Spatial Registration; needs --ct from DICOM), igtl (one TRANSFORM "
                    "message to an OpenIGTLink server).")
    p.add_argument("result", type=Path, metavar="RESULT.json",
                   help="registration result with ct_T_em (4x4, row-major)")
    p.add_argument("--format", required=True,
                   choices=("json", "tfm", "slicer-ras", "dicom-reg", "igtl"))
    p.add_argument("--out", type=Path, metavar="PATH", help="file to write (not for igtl)")
    p.add_argument("--overwrite", action="store_true", help="replace PATH if it exists")
    p.add_argument("--allow-low-confidence", action="store_true",
                   help="export a registration its quality report flags as low confidence "
                        "(refused otherwise: 'spreg register' exits 3 for those)")
    p.add_argument("--ct", type=Path, metavar="CT_PATH",
                   help="the registered CT: its UIDs go into the export (dicom-reg needs it)")
    p.add_argument("--series-uid", help="SeriesInstanceUID to load when CT_PATH has several")
    p.add_argument("--em-input", choices=("lps", "igtl", "file"),
                   help="how the receiver reads the matrix (needed by slicer-ras and igtl): "
                        "3D Slicer with the EM data streamed over OpenIGTLink (igtl) or "
                        "loaded from LPS files (file); or, for igtl only, a receiver in the "
                        "CT's DICOM frame (lps: ct_T_em as it is)")
    p.add_argument("--host", default="127.0.0.1", help="OpenIGTLink server (igtl)")
    p.add_argument("--port", type=int, default=18944, help="OpenIGTLink port (default 18944)")
    p.add_argument("--device-name", default="EMToCT",
                   help="TRANSFORM device name (default EMToCT: maps EM into CT)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="connection timeout for igtl (s)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("dataset", help="render labelled AMAPT training frames from a plan",
                       description="Render virtual bronchoscopy frames from camera poses drawn "
                                   "inside the plan's lumen, randomise their appearance, label "
                                   "every airway id (isVis, subVis, reference point and "
                                   "direction) and write versioned shards with a manifest to "
                                   "OUT. Deterministic for a given seed.")
    p.add_argument("plan_dir", type=Path, help="plan folder written by 'spreg plan'")
    p.add_argument("--n", type=int, required=True,
                   help="number of frames (in total, with --resume)")
    p.add_argument("--out", required=True, type=Path, help="dataset folder to write")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    p.add_argument("--size", type=int, default=224, help="image width and height in px (224)")
    p.add_argument("--fov", type=float, default=60.0, help="horizontal field of view in degrees")
    p.add_argument("--shard-size", type=int, default=256, help="frames per shard file (256)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="processes rendering shards in parallel (default 1; the files are the "
                        "same for any N)")
    p.add_argument("--retrograde", type=float, default=0.0, metavar="FRACTION",
                   help="fraction of views looking proximally (default 0)")
    p.add_argument("--deeper-weight", type=float, metavar="W",
                   help="pose weight of a branch beyond generation 3 relative to a main one "
                        "(default 0.1, PoseConfig's; 0 keeps every pose in generations 0-3)")
    p.add_argument("--generation-weights", type=float, nargs="+", metavar="W",
                   help="pose weight of a branch of generation 0, 1, 2... (default 2 1 1 1, "
                        "PoseConfig's; the generations after the last get --deeper-weight)")
    p.add_argument("--turn-fraction", type=float, metavar="F",
                   help="share of poses near a bifurcation looking part of the way into a "
                        "child, as while turning into it (default 0.25, PoseConfig's; 0: "
                        "poses along the centerline only)")
    p.add_argument("--no-augment", action="store_true",
                   help="plain renderer appearance (no domain randomisation, no lens distortion)")
    p.add_argument("--no-reshape", action="store_true",
                   help="every frame from the plan's own mesh (by default each 128 frames come "
                        "from a smoothly reshaped copy of mesh and tree)")
    p.add_argument("--tube-fraction", type=float, metavar="F",
                   help="share of the reshaped copies built on a tube model of the plan's tree "
                        "instead of its mesh (default 0.5, TubeConfig's; 0: the mesh only)")
    p.add_argument("--tube-prune", type=float, metavar="P",
                   help="chance that a tube model leaves out a branch of generation 5 or deeper "
                        "with its subtree (default 0, TubeConfig's: every branch built)")
    p.add_argument("--tube-grow", type=float, metavar="P",
                   help="chance that a tube model continues a leaf of generation 4 or deeper "
                        "by a made-up airway past the plan's end (default 0, TubeConfig's)")
    p.add_argument("--mesh-offset", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("LO", "HI"),
                   help="push each reshaped copy of the plan's mesh out along its normals by a "
                        "draw from LO-HI mm (default 0 0: off; 0 0.6 was tried, see the README)")
    p.add_argument("--poses", type=Path, nargs="+", metavar="NPZ",
                   help="camera pose files (e.g. from bench/drive_perception.py --poses-out: "
                        "the views an AMAPT-driven survey took) to draw a share of the frames "
                        "from, each jittered")
    p.add_argument("--poses-fraction", type=float, default=0.3, metavar="F",
                   help="share of the frames from --poses (default 0.3)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted dataset in OUT (same plan, seed and options)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete OUT's manifest and shards and start again")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_dataset)
    _add_train_parser(sub)

    _add_traverse_parser(sub)

    p = sub.add_parser("info", help="load a CT and describe it",
                       description="Load a DICOM folder or .zip, NIfTI, NRRD or MHA, exactly as "
                                   "the workstation does, and print its geometry and metadata.")
    p.add_argument("ct_path", type=Path, help="DICOM folder, .zip, .nii(.gz), .nrrd or .mha")
    p.add_argument("--series-uid", help="SeriesInstanceUID to load when the folder has several")
    p.set_defaults(func=cmd_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet = getattr(args, "quiet", False) and not args.verbose  # warnings and errors only
    logging.basicConfig(level=logging.DEBUG if args.verbose else
                        logging.WARNING if quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except (ValueError, FileExistsError, OSError) as e:
        print(f"spreg {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
