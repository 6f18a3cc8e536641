"""Given camera poses (the views a drive took) as a share of a dataset's frames."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.pipeline.amapt._dataset_shape import offset_surface
from app.pipeline.amapt._dataset_tubes import TubeConfig
from app.pipeline.amapt.dataset import (
    AppearanceConfig,
    DatasetConfig,
    DatasetError,
    FrameGenerator,
    LumenScene,
    ShapeConfig,
    camera_pose,
    generate_dataset,
    open_dataset,
)
from app.pipeline.amapt.given_poses import GivenPoses, PoseFileError, load_poses, save_poses
from app.pipeline.render import CameraModel
from tests.pipeline.amapt.test_dataset import _scene


@pytest.fixture(scope="module")
def tube():
    """A 5 mm tube along +z from 0 to 60 mm: branch 0 to z = 30, branch 1 on."""
    return _scene([((0, 0, 0), (0, 0, 30)), ((0, 0, 30), (0, 0, 60))], [None, 0], [5.0, 5.0])[0]


def _cfg(given: GivenPoses | None) -> DatasetConfig:
    return DatasetConfig(camera=CameraModel(32, 24, math.radians(60)), frames_per_shard=4,
                         appearance=AppearanceConfig(enabled=False), given_poses=given)


def _poses() -> np.ndarray:
    """Two cameras inside the tube (looking into the wall at 60 deg, and down the axis), one
    outside it."""
    tilted = np.array([math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))])
    return np.stack([camera_pose(np.array([1.0, 0, 40]), tilted, 0.0),
                     camera_pose(np.array([0.0, 0, 10]), np.array([0.0, 0, 1]), 0.0),
                     camera_pose(np.array([20.0, 0, 10]), np.array([0.0, 0, 1]), 0.0)])


def test_pose_files_round_trip_and_bad_ones_are_refused(tmp_path):
    poses = _poses()
    save_poses(tmp_path / "a.npz", poses[:2], source="drive seed 1")
    save_poses(tmp_path / "b.npz", poses[2:], source="drive seed 2")
    both, source = load_poses(tmp_path / "a.npz", tmp_path / "b.npz")
    np.testing.assert_array_equal(both, poses)
    assert source == "drive seed 1; drive seed 2"
    bad = poses.copy()
    bad[0, :3, :3] *= 2.0  # a scaled rotation is no camera pose
    with pytest.raises(PoseFileError, match="not a proper rotation"):
        save_poses(tmp_path / "c.npz", bad)
    bad[0] = np.nan
    with pytest.raises(PoseFileError, match="non-finite"):
        save_poses(tmp_path / "c.npz", bad)
    (tmp_path / "d.npz").write_bytes(b"not a zip")
    with pytest.raises(PoseFileError, match="d.npz: not a pose file"):
        load_poses(tmp_path / "d.npz")
    assert not (tmp_path / "c.npz").exists()


def test_a_share_of_frames_comes_from_the_given_poses_jittered(tube):
    given = GivenPoses(_poses(), fraction=0.5, position_sigma_mm=0.5,
                       tilt_sigma_rad=math.radians(3.0))
    gen = FrameGenerator(tube, _cfg(given))
    n, from_given = 60, []
    for k in range(n):
        fr = gen.frame(3, k)
        centre = fr.pose.ct_T_cam[:3, 3]
        assert math.hypot(centre[0], centre[1]) < 5.0  # never the pose outside the tube
        if fr.pose.given:
            base = min(given.ct_T_cam[:2], key=lambda p: np.linalg.norm(p[:3, 3] - centre))
            assert np.linalg.norm(base[:3, 3] - centre) < 3.0
            from_given.append((fr, base))
    share = len(from_given) / n
    assert 0.3 < share < 0.7  # about half
    assert all(not np.allclose(fr.pose.ct_T_cam, p) for fr, p in from_given)  # jittered
    tilted = [(fr, p) for fr, p in from_given if p[2, 2] < 0.9]
    assert tilted, "the tilted pose was drawn"
    for fr, p in tilted:
        view = fr.pose.ct_T_cam[:3, 2]
        assert math.degrees(math.acos(np.clip(view @ p[:3, 2], -1, 1))) < 15.0  # jittered only
        assert fr.pose.branch_id == 1 and fr.pose.tilt_rad > math.radians(45)
    # frame k depends on the seed and k alone
    again = FrameGenerator(tube, _cfg(given)).frame(3, 7)
    np.testing.assert_array_equal(again.pose.ct_T_cam, gen.frame(3, 7).pose.ct_T_cam)


def test_given_poses_are_shown_on_the_plans_mesh_widened_by_the_middle_of_the_copies_range(tube):
    """The drive's poses were taken in airways wider than the segmented lumen: their frames are
    the frames of the plan's mesh pushed out by the middle of ``shape.wall_offset_mm``."""
    given = GivenPoses(_poses()[:2], fraction=1.0)

    def gen(scene, offsets):
        shape = ShapeConfig(wall_offset_mm=offsets, tubes=TubeConfig(fraction=0.0))
        return FrameGenerator(scene, replace(_cfg(given), shape=shape))

    wider = LumenScene(tube.tree, offset_surface(tube.vertices_ct, tube.faces, tube.tree, 0.4),
                       tube.faces)
    for k in range(3):
        shown = gen(tube, (0.2, 0.6)).frame(3, k)
        assert shown.pose.given
        np.testing.assert_array_equal(shown.image, gen(wider, (0.0, 0.0)).frame(3, k).image)
        assert not np.array_equal(shown.image, gen(tube, (0.0, 0.0)).frame(3, k).image)


def test_the_manifest_records_the_given_poses_and_refuses_a_resume_with_others(tube, tmp_path):
    poses = _poses()
    cfg = _cfg(GivenPoses(poses, fraction=0.5, source="drive seed 1"))
    generate_dataset(tube, tmp_path / "d", 4, seed=1, config=cfg)
    rec = open_dataset(tmp_path / "d").manifest["generator"]["given_poses"]
    assert rec["n"] == 3 and rec["fraction"] == 0.5 and rec["source"] == "drive seed 1"
    other = _cfg(GivenPoses(poses[:2], fraction=0.5))
    with pytest.raises(DatasetError, match="generator"):
        generate_dataset(tube, tmp_path / "d", 8, seed=1, config=other, resume=True)
    assert "given_poses" not in _cfg(None).generator_params()


def test_poses_all_outside_the_plans_lumen_are_refused(tube):
    outside = _poses()[2:]
    with pytest.raises(DatasetError, match="none of the 1 given camera poses lies inside"):
        FrameGenerator(tube, _cfg(GivenPoses(outside, fraction=0.3)))
    with pytest.raises(ValueError, match="fraction"):
        GivenPoses(outside, fraction=0.0)
