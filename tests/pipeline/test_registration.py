"""DA-ICP on surveys of the phantom's tree with known transforms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.pipeline.phantom import PhantomConfig, build_phantom
from app.pipeline.registration import (
    DaIcpConfig,
    RegistrationError,
    da_icp,
    principal_directions,
    thin_trajectory,
)
from app.pipeline.transforms import invert_transform


@pytest.fixture(scope="module")
def tree():
    return build_phantom(PhantomConfig(seed=0, spacing_mm=(3.0, 3.0, 3.0))).tree


def _survey(tree):
    """Down the trachea, then into each lobar bronchus and back (as a traversal drives)."""
    def there_and_back(names):
        go = np.concatenate([tree.by_name(n).points for n in names])
        return np.concatenate([go, go[::-1]])

    return np.concatenate([tree.by_name("Trachea").points[20:],
                           there_and_back(["RMB", "BronInt", "RLL"]),
                           there_and_back(["RMB", "RUL"]),
                           there_and_back(["LMB", "LLL"]),
                           there_and_back(["LMB", "LUL"])])


def _random_pose(rng):
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-100, 100, 3)
    return t


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_arbitrary_pose_is_recovered(tree, seed):
    rng = np.random.default_rng(seed)
    em_T_ct = _random_pose(rng)
    survey = _survey(tree)
    trajectory_em = survey @ em_T_ct[:3, :3].T + em_T_ct[:3, 3] + rng.normal(0, 0.5, survey.shape)
    centerline = tree.all_points()
    tangents = np.concatenate([b.tangents for b in tree.branches])
    res = da_icp(trajectory_em, centerline, tangents, trachea_ct=tree.by_name("Trachea").points)
    err = res.ct_T_em @ em_T_ct  # identity when right
    angle = np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1)))
    targets = np.array([tree.by_name(n).points[-1] for n in ("RUL", "BronInt", "LUL", "LLL")])
    target_error = np.linalg.norm(targets @ err[:3, :3].T + err[:3, 3] - targets, axis=1)
    assert angle < 1.0 and target_error.max() < 1.0
    assert res.converged and 0.3 < res.rms_mm < 1.0  # about the 0.5 mm per-axis noise
    np.testing.assert_allclose(res.ct_T_em, invert_transform(em_T_ct), atol=2.0)


def test_noise_free_known_answer_from_a_nearby_start(tree):
    em_T_ct = _random_pose(np.random.default_rng(7))
    survey = _survey(tree)
    trajectory_em = survey @ em_T_ct[:3, :3].T + em_T_ct[:3, 3]
    truth = invert_transform(em_T_ct)
    start = truth.copy()
    start[:3, :3] = Rotation.from_rotvec(np.radians(10) * np.array([0.6, 0.0, 0.8])).as_matrix() \
        @ truth[:3, :3]
    cfg = DaIcpConfig(tolerance_mm=1e-4, max_iterations=1000)
    res = da_icp(trajectory_em, tree.all_points(), init_ct_T_em=start, config=cfg)
    # without noise every survey point comes back onto itself, up to the 0.5 mm spacing of the
    # centerline samples (point-to-point matching can slide by less than one sample)
    err = res.ct_T_em @ em_T_ct
    back = survey @ err[:3, :3].T + err[:3, 3]
    assert np.linalg.norm(back - survey, axis=1).max() < 0.5


def test_thinning_drops_nan_and_keeps_one_millimetre_spacing():
    p = np.zeros((10, 3))
    p[:, 0] = np.arange(10) * 0.4  # 0.4 mm steps
    p[3] = np.nan
    kept = thin_trajectory(p, 1.0)
    # x = 0, 0.4, 0.8, (NaN dropped), 1.6, 2.0, 2.4, 2.8, ...: the first at least 1 mm from 0
    # is 1.6, the next at least 1 mm from 1.6 is 2.8
    np.testing.assert_allclose(kept[:, 0], [0.0, 1.6, 2.8])
    assert np.all(np.linalg.norm(np.diff(kept, axis=0), axis=1) >= 1.0)


def test_principal_directions_follow_a_line():
    t = np.linspace(0, 20, 41)[:, None]
    line = t * np.array([[0.6, 0.0, 0.8]])
    d = principal_directions(line, 3.0)
    np.testing.assert_allclose(np.abs(d @ [0.6, 0.0, 0.8]), 1.0, atol=1e-9)


def test_too_few_points_are_refused(tree):
    short = tree.by_name("Trachea").points[:40]  # 19.5 mm: fewer than 20 points 1 mm apart
    with pytest.raises(RegistrationError, match=r"only 1\d valid trajectory points.*at least 30"):
        da_icp(short, tree.all_points())
    with pytest.raises(RegistrationError, match="shape"):
        da_icp(np.zeros((5, 2)), tree.all_points())
    with pytest.raises(RegistrationError, match="centerline"):
        da_icp(_survey(tree), np.zeros((3, 3)))


def test_plain_icp_baseline_works_from_a_small_rotation_only(tree):
    from app.pipeline.registration import icp_point_to_point

    survey = _survey(tree)
    targets = np.array([tree.by_name(n).points[-1] for n in ("RUL", "BronInt", "LUL", "LLL")])

    def target_error(rotvec_deg):
        em_T_ct = np.eye(4)
        em_T_ct[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
        em_T_ct[:3, 3] = [30.0, -20.0, 10.0]
        traj = survey @ em_T_ct[:3, :3].T + em_T_ct[:3, 3]
        err = icp_point_to_point(traj, tree.all_points()) @ em_T_ct
        return np.linalg.norm(targets @ err[:3, :3].T + err[:3, 3] - targets, axis=1).mean()

    assert target_error([0.0, 0.0, 8.0]) < 1.0  # close enough: plain ICP converges
    assert target_error([0.0, 150.0, 0.0]) > 10.0  # upside down: it has no global search
