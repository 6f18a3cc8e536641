"""AMAPT dataset: label geometry on tubes with known answers, poses, shards and the manifest."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline
from app.pipeline.amapt._dataset_shape import ModeGroup, draw_reshape, offset_surface
from app.pipeline.amapt._dataset_tubes import TubeConfig
from app.pipeline.amapt.dataset import (
    AppearanceConfig,
    DatasetConfig,
    DatasetError,
    FrameGenerator,
    LabelConfig,
    LabelMaker,
    LensDistortion,
    LumenScene,
    PoseConfig,
    ShapeConfig,
    branch_weights,
    camera_pose,
    generate_dataset,
    mesh_signed_distance,
    open_dataset,
    reshaped_scene,
    sample_pose,
    scene_base,
)
from app.pipeline.phantom import cones_mesh
from app.pipeline.render import CameraModel, EndoscopeRenderer
from app.pipeline.sdf import RoundCone, union_sdf

CAM = CameraModel(64, 64, math.radians(60))
STEP_MM = 0.5


def _tree(segments, parents, radii):
    """Branches along straight segments [(a, b)], ``parents[i]`` the parent id (None: root)."""
    children = {i: tuple(j for j, p in enumerate(parents) if p == i) for i in range(len(parents))}
    gens: list[int] = []
    out = []
    for i, ((a, b), p, r) in enumerate(zip(segments, parents, radii, strict=True)):
        pts = resample_polyline(np.array([a, b], dtype=float), STEP_MM)
        gens.append(0 if p is None else gens[p] + 1)
        out.append(Branch(i, p, children[i], gens[i], None, pts, polyline_tangents(pts),
                          np.full(len(pts), float(r))))
    return AirwayTree(tuple(out))


def _scene(segments, parents, radii):
    cones = [RoundCone(tuple(a), tuple(b), r, r) for (a, b), r in zip(segments, radii, strict=True)]
    mesh = cones_mesh(tuple(cones), STEP_MM)
    tree = _tree(segments, parents, radii)
    return LumenScene(tree, mesh.vertices, mesh.faces, "synthetic"), cones


@pytest.fixture(scope="module")
def straight():
    """A 5 mm tube along +z from 0 to 60 mm: branch 0 to z = 30, branch 1 (its child) on."""
    return _scene([((0, 0, 0), (0, 0, 30)), ((0, 0, 30), (0, 0, 60))], [None, 0], [5.0, 5.0])


@pytest.fixture(scope="module")
def bifurcation():
    """Trachea 0 along +z to z = 30 (r 5 mm), children 1 and 2 leaving at +-30 deg (r 3 mm)."""
    s, c = math.sin(math.radians(30)), math.cos(math.radians(30))
    end = (0, 0, 30)
    return _scene([((0, 0, 0), end), (end, (20 * s, 0, 30 + 20 * c)),
                   (end, (-20 * s, 0, 30 + 20 * c))], [None, 0, 0], [5.0, 3.0, 3.0])


def _view(scene, position, forward, roll=0.0, labels=None, lens=None):
    pose = camera_pose(np.asarray(position, float), np.asarray(forward, float), roll)
    depth = EndoscopeRenderer(scene.vertices_ct, scene.faces, camera=CAM).render(pose).depth_mm
    return pose, depth, LabelMaker(scene.tree, CAM, labels)(pose, depth, lens)


def test_camera_pose_is_opencv():
    pose = camera_pose(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 2.0]), 0.3)
    r = pose[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r[:, 2], [0, 0, 1], atol=1e-12)  # +z is the viewing direction
    np.testing.assert_allclose(np.cross(r[:, 0], r[:, 1]), r[:, 2], atol=1e-12)  # x right, y down


def test_a_branch_behind_the_camera_is_invisible(straight):
    scene, _ = straight
    _, _, lab = _view(scene, (0, 0, 30), (0, 0, 1))  # at the joint, looking distally
    assert not lab.is_vis[0] and lab.is_vis[1]
    assert not lab.sub_vis[0]  # the bifurcation point is at z = 0 in cam: not in front
    _, _, back = _view(scene, (0, 0, 30), (0, 0, -1))  # retrograde: the other way round
    assert back.is_vis[0] and not back.is_vis[1]


def test_furthest_point_and_tangent_on_the_axis_and_the_40_mm_limit(straight):
    scene, _ = straight
    # on the axis at z = 5 looking +z: the points run to z = 60; the furthest within 40 mm is
    # z = 45 (branch 1, index (45 - 30) / 0.5 = 30), seen at (0, 0, 40) in cam on the optical axis
    _, _, lab = _view(scene, (0, 0, 5), (0, 0, 1))
    assert lab.is_vis[0] and lab.is_vis[1] and lab.point_index[1] == 30
    np.testing.assert_allclose(lab.position_mm[1], [0, 0, 40], atol=1e-6)
    np.testing.assert_allclose(lab.direction[1], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(lab.ref_px[1], [(CAM.width - 1) / 2, (CAM.height - 1) / 2],
                               atol=1e-6)
    # branch 0 is seen to its end (z = 30, 25 mm away); its bifurcation is visible
    np.testing.assert_allclose(lab.position_mm[0], [0, 0, 25], atol=1e-6)
    assert lab.sub_vis[0] and not lab.sub_vis[1]  # branch 1 has no children
    _, _, near = _view(scene, (0, 0, 5), (0, 0, 1), labels=LabelConfig(max_distance_mm=20.0))
    np.testing.assert_allclose(near.position_mm[0], [0, 0, 20], atol=1e-6)
    assert not near.is_vis[1] and not near.sub_vis[0]  # z >= 30 is beyond 20 mm


def test_furthest_point_in_a_tilted_rolled_camera(straight):
    scene, _ = straight
    c = np.array([0.0, 0.0, 5.2])
    fwd = np.array([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))])
    pose, _, lab = _view(scene, c, fwd, roll=0.7)
    r = pose[:3, :3]
    # the axis point at z = 45 is 39.8 mm away (z = 45.5 is beyond 40 mm), 20 deg off the view
    expected = r.T @ (np.array([0.0, 0.0, 45.0]) - c)
    np.testing.assert_allclose(lab.position_mm[1], expected, atol=1e-6)
    np.testing.assert_allclose(lab.direction[1], r.T @ [0, 0, 1], atol=1e-9)
    k = CAM.K
    np.testing.assert_allclose(lab.ref_px[1], [k[0, 0] * expected[0] / expected[2] + k[0, 2],
                                               k[1, 1] * expected[1] / expected[2] + k[1, 2]],
                               atol=1e-6)


def test_invisible_ids_and_missing_branches_are_zeros(straight):
    scene, _ = straight
    _, _, lab = _view(scene, (0, 0, 30), (0, 0, 1))
    assert lab.is_vis.shape == (300,) and lab.position_mm.shape == (300, 3)
    assert not lab.is_vis[2:].any() and not lab.sub_vis[2:].any()
    assert np.all(lab.position_mm[~lab.is_vis] == 0) and np.all(lab.direction[~lab.is_vis] == 0)
    assert np.all(np.isnan(lab.ref_px[~lab.is_vis])) and np.all(np.isfinite(lab.ref_px[1]))


def test_a_tube_behind_a_wall_is_not_visible():
    # two parallel 3 mm tubes 8 mm apart: from inside tube 0, tube 1's axis at z 14-39 mm is in
    # the 60 deg field of view and within 40 mm, but the ray to it leaves tube 0 at x = 3
    scene, _ = _scene([((0, 0, 0), (0, 0, 50)), ((8, 0, 0), (8, 0, 50))], [None, 0], [3.0, 3.0])
    pose, depth, lab = _view(scene, (0, 0, 2), (0, 0, 1))
    assert lab.is_vis[0] and not lab.is_vis[1]
    unoccluded = LabelMaker(scene.tree, CAM)(pose, np.full_like(depth, np.inf))
    assert unoccluded.is_vis[1]  # the depth buffer is what hides it


def test_a_branch_around_a_bend_is_hidden():
    # an L: up +z to z = 30, then along +x; branch 2 (x 10-30 at z = 30) is in the field of view
    # from (0, 0, 2) for x < 16 but hidden behind the wall of the vertical tube
    seg = [((0, 0, 0), (0, 0, 30)), ((0, 0, 30), (10, 0, 30)), ((10, 0, 30), (30, 0, 30))]
    scene, _ = _scene(seg, [None, 0, 1], [5.0, 5.0, 5.0])
    pose, depth, lab = _view(scene, (0, 0, 2), (0, 0, 1))
    assert lab.is_vis[0] and lab.sub_vis[0]  # the corner (0, 0, 30) is seen along the axis
    assert lab.is_vis[1] and not lab.sub_vis[1]  # branch 1's start is seen, not its end
    assert lab.point_index[1] < len(scene.tree[1].points) - 1
    assert not lab.is_vis[2]
    assert LabelMaker(scene.tree, CAM)(pose, np.full_like(depth, np.inf)).is_vis[2]


def test_sub_vis_is_the_visible_bifurcation_of_a_parent(bifurcation):
    scene, _ = bifurcation
    _, _, lab = _view(scene, (0, 0, 5), (0, 0, 1))
    assert lab.is_vis[:3].all()
    assert lab.sub_vis[0] and not lab.sub_vis[1] and not lab.sub_vis[2]  # leaves: no bifurcation
    # beyond range: the bifurcation 25 mm ahead is not counted with a 20 mm limit
    _, _, near = _view(scene, (0, 0, 5), (0, 0, 1), labels=LabelConfig(max_distance_mm=20.0))
    assert near.is_vis[0] and not near.sub_vis[0]
    # out of the field of view: looking sideways from the trachea's wall
    _, _, side = _view(scene, (0, 0, 15), (1, 0, 0))
    assert not side.sub_vis[0]


def test_lens_distortion_round_trip_and_labels(straight):
    lens = LensDistortion(CAM, -0.2)
    mx, my = lens.source_maps()
    src = np.stack([mx.ravel(), my.ravel()], axis=1)
    u, v = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    np.testing.assert_allclose(lens.distort_px(src), np.stack([u.ravel(), v.ravel()], 1),
                               atol=1e-3)
    assert (mx[0, 0], my[0, 0]) == pytest.approx((0.0, 0.0), abs=1e-4)  # corners stay put
    assert src.min() >= -1e-4 and src.max() <= CAM.width - 1 + 1e-4  # samples inside the render
    with pytest.raises(ValueError, match="k1"):
        LensDistortion(CAM, 0.1)
    scene, _ = straight
    c, fwd = (0.0, 0.0, 5.0), (0.2, 0.1, 1.0)
    _, _, plain = _view(scene, c, fwd)
    _, _, bent = _view(scene, c, fwd, lens=lens)
    np.testing.assert_allclose(bent.ref_px[1], lens.distort_px(plain.ref_px[1:2])[0], atol=1e-9)


def _draw_poses(scene, cfg: PoseConfig, n: int, seed: int):
    """``n`` poses drawn in ``scene`` (kept inside its mesh), the rng, the signed distance and
    the camera positions."""
    sdf = mesh_signed_distance(scene.vertices_ct, scene.faces)
    rng = np.random.default_rng(seed)
    poses = [sample_pose(scene.tree, rng, cfg, signed_distance=sdf) for _ in range(n)]
    return poses, rng, sdf, np.array([p.ct_T_cam[:3, 3] for p in poses])


def test_poses_stay_inside_the_lumen(bifurcation):
    scene, cones = bifurcation
    cfg = PoseConfig(max_offset_fraction=0.95, wall_clearance_mm=1.0, turn_fraction=0.0)
    poses, rng, sdf, pos = _draw_poses(scene, cfg, 150, 3)
    assert union_sdf(pos, cones).max() < -0.8  # 1 mm clearance, less the mesh's facets
    assert {p.branch_id for p in poses} == {0, 1, 2}
    for p in poses:
        t = scene.tree[p.branch_id].tangents[p.point_index]
        assert p.ct_T_cam[:3, 2] @ t >= math.cos(cfg.view_max_rad) - 1e-9
        assert abs(np.linalg.det(p.ct_T_cam[:3, :3]) - 1) < 1e-9
    retro = sample_pose(scene.tree, rng, PoseConfig(retrograde_fraction=1.0), signed_distance=sdf)
    assert retro.retrograde and retro.ct_T_cam[:3, 2] @ scene.tree[retro.branch_id].tangents[
        retro.point_index] < 0
    only_trachea = PoseConfig(generation_weights=(1.0,), deeper_weight=0.0)
    assert {sample_pose(scene.tree, rng, only_trachea).branch_id for _ in range(20)} == {0}


@pytest.fixture(scope="module")
def side_branch():
    """Trachea 0 along +z to z = 30 (r 5 mm); child 1 leaves at 90 deg along +x, child 2
    goes straight on (r 3 mm): a right-upper-lobe-like turn."""
    end = (0, 0, 30)
    return _scene([((0, 0, 0), end), (end, (20, 0, 30)), (end, (0, 0, 50))], [None, 0, 0],
                  [5.0, 3.0, 3.0])


def test_turn_poses_look_from_the_parent_toward_the_child_near_the_bifurcation(side_branch):
    scene, cones = side_branch
    cfg = PoseConfig(turn_fraction=1.0, view_sigma_rad=0.0, wall_clearance_mm=1.0)
    poses, rng, sdf, pos = _draw_poses(scene, cfg, 200, 4)
    assert all(p.turn for p in poses)
    fwd = np.array([p.ct_T_cam[:3, 2] for p in poses])
    assert union_sdf(pos, cones).max() < -0.8  # inside, with the clearance
    # how far the centerline point lies from the bifurcation (before it, or after it)
    along = np.array([np.linalg.norm(scene.tree[p.branch_id].points[p.point_index] - (0, 0, 30))
                      for p in poses])
    in_parent = np.array([p.branch_id == 0 for p in poses])
    assert along[in_parent].max() <= cfg.turn_before_mm + 0.5
    assert along[~in_parent].max() <= cfg.turn_after_mm + 0.5
    # no tilt: every view lies between +z (the parent) and one child's direction
    assert np.all(fwd[:, 1] == pytest.approx(0.0, abs=1e-9)) and np.all(fwd[:, 0] >= -1e-9)
    sideways = np.degrees(np.arctan2(fwd[:, 0], fwd[:, 2]))
    assert sideways.max() > 75  # turning into the side branch: nearly along +x
    far = in_parent & (along > 9.0)  # 9 mm before it: at most a quarter of the turn
    assert far.any() and sideways[far].max() <= 90 * 0.25 + 1e-6
    # a pose of the plain kind still looks along its branch
    plain = sample_pose(scene.tree, rng, replace(cfg, turn_fraction=0.0), signed_distance=sdf)
    assert not plain.turn
    assert plain.ct_T_cam[:3, 2] @ scene.tree[plain.branch_id].tangents[plain.point_index] > 0.99
    with pytest.raises(ValueError, match="turn_fraction"):
        PoseConfig(turn_fraction=1.5)


def test_branch_weights_follow_generation_and_square_root_of_length(bifurcation):
    scene, _ = bifurcation
    tree = scene.tree
    root_len = math.sqrt(tree[0].length_mm)
    child_len = np.array([math.sqrt(tree[k].length_mm) for k in (1, 2)])
    w = branch_weights(tree, PoseConfig())  # the trachea weighs twice a main bronchus
    np.testing.assert_allclose(w, np.r_[2 * root_len, child_len] / (2 * root_len
                                                                     + child_len.sum()))
    deep = branch_weights(tree, PoseConfig(generation_weights=(1.0,), deeper_weight=0.25))
    np.testing.assert_allclose(deep[1:] / deep[0], 0.25 * child_len / root_len)
    with pytest.raises(DatasetError, match="no branch is wide enough"):
        branch_weights(tree, PoseConfig(min_radius_mm=100.0))


def test_a_centerline_outside_the_mesh_is_refused(bifurcation):
    scene, _ = bifurcation
    with pytest.raises(DatasetError, match="outside the lumen mesh"):
        sample_pose(scene.tree, np.random.default_rng(0), signed_distance=lambda p: np.ones(len(p)),
                    max_tries=5)


def _small(frames_per_shard=3, enabled=True):
    return DatasetConfig(camera=CameraModel(32, 24, math.radians(60)),
                         frames_per_shard=frames_per_shard,
                         appearance=AppearanceConfig(enabled=enabled))


def test_appearance_changes_the_image_not_the_pose(bifurcation):
    scene, _ = bifurcation
    plain = FrameGenerator(scene, _small(enabled=False)).frame(5, 0)
    gen = FrameGenerator(scene, _small())
    rich = gen.frame(5, 0)
    np.testing.assert_array_equal(plain.pose.ct_T_cam, rich.pose.ct_T_cam)  # pose drawn first
    assert plain.lens_k1 == 0.0 and -0.2 <= rich.lens_k1 <= 0.0
    assert rich.image.shape == (24, 32, 3) and not np.array_equal(plain.image, rich.image)
    means = np.array([gen.frame(5, k).image.reshape(-1, 3).mean(axis=0) for k in range(6)])
    assert np.ptp(means, axis=0).max() > 5  # colour and exposure vary from frame to frame
    assert plain.branch_id_at_center in (0, 1, 2)


def test_mottling_follows_the_drawn_wavelength(bifurcation):
    """Sub-millimetre mottling (as on real mucosa and the simulator camera) is in the training
    range, and a finer wavelength puts more detail into the image than a coarse one."""
    scene, _ = bifurcation
    assert AppearanceConfig().texture_wavelength_mm[0] < 0.8
    quiet = dict(texture_contrast=(0.3, 0.3), vessel_probability=0.0, blur_probability=0.0,
                 motion_blur_probability=0.0, noise_sigma=(0.0, 0.0), shot_noise=(0.0, 0.0),
                 jpeg_probability=0.0, lens_k1=(0.0, 0.0))

    def detail(lam):
        cfg = DatasetConfig(camera=CAM, appearance=AppearanceConfig(
            texture_wavelength_mm=(lam, lam), **quiet))
        gen = FrameGenerator(scene, cfg)
        grey = [gen.frame(3, k).image.astype(float).mean(axis=-1) for k in range(4)]
        return np.mean([np.abs(np.diff(g, axis=1)).mean() for g in grey])

    assert detail(0.7) > 2.0 * detail(8.0)
    with pytest.raises(ValueError, match="texture_wavelength_mm"):
        AppearanceConfig(texture_wavelength_mm=(0.0, 2.0))


def test_manifest_round_trip_and_a_corrupted_shard(bifurcation, tmp_path):
    scene, _ = bifurcation
    calls = []
    ds = generate_dataset(scene, tmp_path / "ds", 5, seed=1, config=_small(),
                          progress=lambda f, m: calls.append(f))
    assert calls[-1] == pytest.approx(1.0) and len(ds) == 5 and len(ds.shards) == 2
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert m["format_version"] == 1 and m["max_airways"] == 300 and m["n_frames"] == 5
    assert m["camera"]["width"] == 32 and m["camera"]["fov_deg"] == pytest.approx(60.0)
    assert m["branch_exists"][:4] == [True, True, True, False] and len(m["branch_exists"]) == 300
    assert [s["n_frames"] for s in m["shards"]] == [3, 2] and m["seed"] == 1
    again = open_dataset(tmp_path / "ds")
    data = again.load()
    assert data["images"].shape == (5, 24, 32, 3) and data["images"].dtype == np.uint8
    assert data["is_vis"].shape == (5, 300) and data["is_vis"].dtype == np.uint8
    assert data["position_mm"].dtype == np.float32 and data["ct_T_cam"].dtype == np.float64
    assert np.all(np.isnan(data["ref_px"][data["is_vis"] == 0]))
    assert data["is_vis"][:, 3:].sum() == 0 and data["is_vis"].sum() > 0
    np.testing.assert_array_equal(again.frame(4)["images"], data["images"][4])
    np.testing.assert_array_equal(data["frame_index"], np.arange(5))
    # flip one byte of the second shard (same size): its hash no longer matches
    shard = tmp_path / "ds" / "shard_00001.npz"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    ds = open_dataset(tmp_path / "ds")
    ds.load_shard(0)
    with pytest.raises(DatasetError, match="shard_00001.npz: sha256"):
        ds.load_shard(1)
    with pytest.raises(DatasetError, match="sha256"):
        ds.verify()


def test_damaged_manifests_are_refused(bifurcation, tmp_path):
    scene, _ = bifurcation
    generate_dataset(scene, tmp_path / "ds", 2, config=_small(enabled=False))
    path = tmp_path / "ds" / "manifest.json"
    good = json.loads(path.read_text())
    path.write_text(json.dumps({**good, "format_version": 99}))
    with pytest.raises(DatasetError, match="format_version 99"):
        open_dataset(tmp_path / "ds")
    path.write_text(json.dumps({**good, "n_frames": 7}))
    with pytest.raises(DatasetError, match="n_frames 7"):
        open_dataset(tmp_path / "ds")
    for field, value in (("plan", "synthetic"), ("shards", 3), ("n_frames", "2"),
                         ("camera", {**good["camera"], "width": 1}),
                         ("camera", {**good["camera"], "fov_deg": True}),
                         ("branch_exists", [1] * good["max_airways"])):
        path.write_text(json.dumps({**good, field: value}))  # the wrong type: named, not a crash
        with pytest.raises(DatasetError, match=f"field '{field}'"):
            open_dataset(tmp_path / "ds")
    path.write_text(json.dumps(good))
    (tmp_path / "ds" / "shard_00000.npz").unlink()
    with pytest.raises(DatasetError, match="shard_00000.npz"):
        open_dataset(tmp_path / "ds")
    with pytest.raises(DatasetError, match="manifest"):
        open_dataset(tmp_path / "nowhere")


def test_determinism_by_seed_and_resume(bifurcation, tmp_path):
    scene, _ = bifurcation
    cfg = _small(frames_per_shard=2)
    a = generate_dataset(scene, tmp_path / "a", 4, seed=7, config=cfg).load()
    b = generate_dataset(scene, tmp_path / "b", 4, seed=7, config=cfg).load()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    c = generate_dataset(scene, tmp_path / "c", 4, seed=8, config=cfg).load()
    assert not np.array_equal(a["ct_T_cam"], c["ct_T_cam"])
    # an interrupted run (3 frames) resumed to 4 gives the same frames
    generate_dataset(scene, tmp_path / "r", 3, seed=7, config=cfg)
    with pytest.raises(FileExistsError, match="resume or overwrite"):
        generate_dataset(scene, tmp_path / "r", 4, seed=7, config=cfg)
    with pytest.raises(DatasetError, match="seed"):
        generate_dataset(scene, tmp_path / "r", 4, seed=9, config=cfg, resume=True)
    with pytest.raises(DatasetError, match="generator"):  # frames of another shading
        generate_dataset(scene, tmp_path / "r", 4, seed=7, resume=True,
                         config=replace(cfg, smooth_shading=not cfg.smooth_shading))
    with pytest.raises(ValueError, match="not both"):
        generate_dataset(scene, tmp_path / "r", 4, seed=7, config=cfg, resume=True,
                         overwrite=True)
    shard = tmp_path / "r" / "shard_00000.npz"
    good = shard.read_bytes()
    shard.write_bytes(good[:100] + bytes([good[100] ^ 0xFF]) + good[101:])  # same size
    with pytest.raises(DatasetError, match="shard_00000"):  # found before rendering on
        generate_dataset(scene, tmp_path / "r", 4, seed=7, config=cfg, resume=True)
    assert len(open_dataset(tmp_path / "r")) == 3  # nothing appended
    shard.write_bytes(good)
    r = generate_dataset(scene, tmp_path / "r", 4, seed=7, config=cfg, resume=True)
    assert [s["n_frames"] for s in r.shards] == [2, 1, 1]
    for key, arr in r.load().items():
        np.testing.assert_array_equal(arr, a[key])


def test_worker_processes_write_the_same_frames(bifurcation, tmp_path):
    scene, _ = bifurcation
    cfg = _small(frames_per_shard=2)
    one = generate_dataset(scene, tmp_path / "one", 5, seed=7, config=cfg)
    calls: list[float] = []
    two = generate_dataset(scene, tmp_path / "two", 5, seed=7, config=cfg, workers=2,
                           progress=lambda f, m: calls.append(f))
    assert [s["n_frames"] for s in two.shards] == [2, 2, 1]
    for key, arr in two.load().items():
        np.testing.assert_array_equal(arr, one.load()[key])
    assert calls[-1] == pytest.approx(1.0) and calls == sorted(calls)
    with pytest.raises(ValueError, match="workers"):
        generate_dataset(scene, tmp_path / "none", 5, config=cfg, workers=0)


def test_a_stopped_parallel_run_keeps_its_complete_shards(bifurcation, tmp_path):
    scene, _ = bifurcation
    cfg = _small(frames_per_shard=2)

    def stop_after_the_first_shard(fraction: float, message: str) -> None:
        if fraction >= 0.4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(scene, tmp_path / "s", 6, seed=7, config=cfg, workers=2,
                         progress=stop_after_the_first_shard)
    kept = open_dataset(tmp_path / "s")
    assert len(kept) == 2 and [s["n_frames"] for s in kept.shards] == [2]
    done = generate_dataset(scene, tmp_path / "s", 6, seed=7, config=cfg, resume=True,
                            workers=2)
    assert len(done) == 6


# --- reshaped scenes ---------------------------------------------------------------------------
def test_reshaping_maps_mesh_and_tree_together(bifurcation):
    """A reshaped copy moves the mesh and the centerline through one smooth map: the tangents
    stay the polyline's, the radii scale, nothing folds, and the centerline stays inside the
    reshaped lumen as far from its wall as before (within the map's strain)."""
    scene, _ = bifurcation
    cfg = ShapeConfig(scale=(0.9, 1.1), bends=ModeGroup(2.0, (15.0, 40.0), 6),
                      wall=ModeGroup(0.5, (3.0, 8.0), 8), smoothing_iterations=(0, 0))
    moved = reshaped_scene(scene, cfg, seed=4, key=0)
    assert moved.faces is scene.faces or np.array_equal(moved.faces, scene.faces)
    d = np.linalg.norm(moved.vertices_ct - scene.vertices_ct, axis=1)
    assert 0.3 < np.median(d) < 8.0
    pts = np.random.default_rng(2).uniform(-30, 30, size=(500, 3))
    f = draw_reshape(np.random.default_rng(1), cfg, np.zeros(3), points=pts)
    jac = np.stack([f.push_vectors(pts, np.tile(e, (len(pts), 1))) for e in np.eye(3)], -1)
    np.testing.assert_allclose(jac, f.jacobian(pts), atol=1e-12)
    assert np.linalg.det(jac).min() >= cfg.min_jacobian  # folds nothing
    wild = replace(cfg, wall=ModeGroup(3.0, (2.0, 3.0), 8))  # would fold: the modes shrink
    assert draw_reshape(np.random.default_rng(1), wild, np.zeros(3), points=pts).min_jacobian(
        pts) >= cfg.min_jacobian
    eps = 1e-4  # the Jacobian is the map's derivative
    e0 = eps * np.eye(3)[0]
    np.testing.assert_allclose((f(pts + e0) - f(pts - e0)) / (2 * eps), jac[..., 0], atol=1e-6)
    for b0, b1 in zip(scene.tree.branches, moved.tree.branches, strict=True):
        chord = np.diff(b1.points, axis=0)
        chord /= np.linalg.norm(chord, axis=1, keepdims=True)
        assert np.min(np.sum(chord * b1.tangents[:-1], axis=1)) > 0.99
        np.testing.assert_allclose(b1.radii / b0.radii, b1.radii[0] / b0.radii[0])
    sdf0 = mesh_signed_distance(scene.vertices_ct, scene.faces)
    sdf1 = mesh_signed_distance(moved.vertices_ct, moved.faces)
    axis0 = np.concatenate([b.points for b in scene.tree.branches])
    axis1 = np.concatenate([b.points for b in moved.tree.branches])
    assert sdf1(axis1).max() < 0
    np.testing.assert_allclose(sdf1(axis1), sdf0(axis0), atol=1.5)


def test_reshaped_scenes_smooth_the_wall_by_a_drawn_number_of_passes(bifurcation):
    """Each reshaped mesh is Taubin-smoothed by a drawn number of passes: smoothing takes the
    short wall modes' bumps down again (here, with no bend or scale: their spread about the
    original wall), keeps the faces and leaves the tree alone."""
    scene, _ = bifurcation
    bumps = ShapeConfig(scale=(1.0, 1.0), bends=ModeGroup(0.0, (30.0, 120.0), 0),
                        wall=ModeGroup(0.3, (2.0, 4.0), 8))
    rough = reshaped_scene(scene, replace(bumps, smoothing_iterations=(0, 0)), 4, 0)
    smooth = reshaped_scene(scene, replace(bumps, smoothing_iterations=(300, 300)), 4, 0)
    np.testing.assert_array_equal(rough.faces, smooth.faces)
    for b0, b1 in zip(rough.tree.branches, smooth.tree.branches, strict=True):
        np.testing.assert_array_equal(b0.points, b1.points)
    wall = mesh_signed_distance(scene.vertices_ct, scene.faces)
    z = scene.vertices_ct[:, 2]
    tube = (z > 6.0) & (z < 22.0)  # the trachea's wall, away from its cap and the junction
    off_rough = np.std(wall(rough.vertices_ct[tube]))  # the bumps' spread about the wall
    off_smooth = np.std(wall(smooth.vertices_ct[tube]))
    assert off_rough > 0.04  # mm: the bumps are there
    assert off_smooth < 0.75 * off_rough
    with pytest.raises(ValueError, match="smoothing_iterations"):
        ShapeConfig(smoothing_iterations=(5, 2))


def test_copies_of_the_plans_mesh_are_pushed_out_along_their_normals(bifurcation):
    """A copy of the plan's mesh starts pushed out by a drawn distance: every vertex lies that
    far outside the plan's wall, the axis that much deeper inside, whichever way the faces are
    wound; faces and tree are the plan's, and a zero range leaves the plan's scene itself."""
    scene, _ = bifurcation
    v, f, tree = scene.vertices_ct, scene.faces, scene.tree
    wall = mesh_signed_distance(v, f)
    axis = np.concatenate([b.points for b in tree.branches])
    for faces in (f, f[:, ::-1]):
        out = offset_surface(v, faces, tree, 0.5)
        np.testing.assert_allclose(np.median(wall(out)), 0.5, atol=0.05)
        assert np.percentile(wall(out), 5) > 0.4
        deeper = wall(axis) - mesh_signed_distance(out, f)(axis)
        np.testing.assert_allclose(np.median(deeper), 0.5, atol=0.05)
    np.testing.assert_array_equal(offset_surface(v, f, tree, 0.0), v)
    fixed = ShapeConfig(tubes=TubeConfig(fraction=0.0), wall_offset_mm=(0.5, 0.5))
    base = scene_base(scene, fixed, 3, 0)
    assert base.faces is f and base.tree is tree
    np.testing.assert_allclose(base.vertices_ct, offset_surface(v, f, tree, 0.5))
    assert scene_base(scene, replace(fixed, wall_offset_mm=(0.0, 0.0)), 3, 0) is scene
    assert scene_base(scene, ShapeConfig(tubes=TubeConfig(fraction=0.0)), 3, 0) is scene  # off
    drawn = ShapeConfig(tubes=TubeConfig(fraction=0.0), wall_offset_mm=(0.0, 0.6))  # per copy
    pushed = [np.median(wall(scene_base(scene, drawn, 3, k).vertices_ct)) for k in range(8)]
    assert min(pushed) >= -0.05 and max(pushed) <= 0.65 and max(pushed) - min(pushed) > 0.1
    with pytest.raises(ValueError, match="wall_offset_mm"):
        ShapeConfig(wall_offset_mm=(0.5, 0.2))


def test_a_coarse_mesh_is_not_smoothed_into_a_thinner_tube():
    """The passes are for a voxel-fine mesh: a cylinder of 60 mm faces (no voxel relief)
    would shrink to a thread under them, so it keeps its shape, and the tree stays inside."""
    mesh = trimesh.creation.cylinder(radius=5.0, height=60.0, sections=64)
    mesh.apply_translation([0.0, 0.0, 30.0])
    pts = np.linspace([0.0, 0.0, 2.0], [0.0, 0.0, 58.0], 57)
    tree = AirwayTree((Branch(0, None, (), 0, None, pts, polyline_tangents(pts),
                              np.full(len(pts), 5.0)),))
    scene = LumenScene(tree, np.asarray(mesh.vertices), np.asarray(mesh.faces), "tube")
    still = ShapeConfig(scale=(1.0, 1.0), bends=ModeGroup(0.0, (30.0, 120.0), 0),
                        wall=ModeGroup(0.0, (2.0, 4.0), 0), smoothing_iterations=(300, 300))
    kept = reshaped_scene(scene, still, 1, 0)
    np.testing.assert_allclose(kept.vertices_ct, scene.vertices_ct, atol=1e-9)
    shrunk = reshaped_scene(scene, replace(still, smoothing_max_edge_mm=100.0), 1, 0)
    assert np.linalg.norm(shrunk.vertices_ct[:, :2], axis=1).max() < 4.0  # what it guards
    with pytest.raises(ValueError, match="smoothing_max_edge_mm"):
        ShapeConfig(smoothing_max_edge_mm=0.0)


def test_reshaped_frames_are_deterministic_and_change_every_shape_group(bifurcation):
    scene, _ = bifurcation
    cfg = replace(_small(), shape=ShapeConfig(frames_per_shape=2))
    a, b = FrameGenerator(scene, cfg), FrameGenerator(scene, cfg)
    for k in (3, 0, 1, 5):  # any order: frame k depends on the seed and k alone
        np.testing.assert_array_equal(a.frame(7, k).image, b.frame(7, k).image)
    plain = FrameGenerator(scene, replace(cfg, shape=ShapeConfig(enabled=False)))
    assert reshaped_scene(scene, ShapeConfig(enabled=False), 7, 0) is scene
    same_pose = [a.frame(7, k).pose.ct_T_cam for k in range(4)]
    plain_pose = [plain.frame(7, k).pose.ct_T_cam for k in range(4)]
    for p, q in zip(same_pose, plain_pose, strict=True):
        assert not np.allclose(p, q)  # poses are drawn in the reshaped lumen
    m0 = reshaped_scene(scene, cfg.shape, 7, 0).vertices_ct
    m1 = reshaped_scene(scene, cfg.shape, 7, 1).vertices_ct
    assert not np.allclose(m0, m1)
    np.testing.assert_array_equal(m0, reshaped_scene(scene, cfg.shape, 7, 0).vertices_ct)
    with pytest.raises(ValueError, match="scale"):
        ShapeConfig(scale=(0.2, 1.0))
