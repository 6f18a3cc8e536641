"""DA-ICP on surveys of the phantom's tree with known transforms."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.pipeline.phantom import PhantomConfig, build_phantom
from app.pipeline.registration import (
    DaIcpConfig,
    RegistrationError,
    da_icp,
    outlier_fraction,
    principal_directions,
    thin_trajectory,
)
from app.pipeline.registration_quality import rotation_lever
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


def test_a_start_that_is_not_rigid_is_refused(tree):
    survey = _survey(tree)
    c = tree.all_points()
    for bad, why in ((np.diag([1.2, 1.2, 1.2, 1.0]), "orthonormal"),
                     (np.full((4, 4), np.nan), "non-finite")):
        with pytest.raises(RegistrationError, match=why):
            da_icp(survey, c, init_ct_T_em=bad)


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
    from app.pipeline.registration_baselines import icp_point_to_point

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


def _tool_axis_survey(tree):
    """The survey of :func:`_survey` with the tool's distal axis per point (it keeps pointing
    distally while the scope is pulled back)."""
    def there_and_back(names):
        z = np.concatenate([tree.by_name(n).tangents for n in names])
        return np.concatenate([z, z[::-1]])

    z = np.concatenate([tree.by_name("Trachea").tangents[20:],
                        there_and_back(["RMB", "BronInt", "RLL"]),
                        there_and_back(["RMB", "RUL"]),
                        there_and_back(["LMB", "LLL"]),
                        there_and_back(["LMB", "LUL"])])
    return _survey(tree), z


def _centerline(tree):
    return (tree.all_points(), np.concatenate([b.tangents for b in tree.branches]),
            np.concatenate([np.full(len(b.points), b.id) for b in tree.branches]))


def _place(points, em_T_ct, rng, noise_mm=0.5):
    return points @ em_T_ct[:3, :3].T + em_T_ct[:3, 3] + rng.normal(0, noise_mm, points.shape)


def test_signed_directions_and_a_full_report_on_a_good_survey(tree):
    rng = np.random.default_rng(11)
    em_T_ct = _random_pose(rng)
    survey, z = _tool_axis_survey(tree)
    c, vc, ids = _centerline(tree)
    res = da_icp(_place(survey, em_T_ct, rng), c, vc, trajectory_directions=z @ em_T_ct[:3, :3].T,
                 centerline_branch_ids=ids, trachea_ct=tree.by_name("Trachea").points)
    err = res.ct_T_em @ em_T_ct
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 1.0
    q = res.quality
    assert q.confidence == "high" and q.reasons == ()
    assert q.inlier_fraction > 0.95 and q.residuals_mm.shape == (q.n_points,)
    visited = {tree.by_name(n).id for n in ("RMB", "BronInt", "RLL", "RUL", "LMB", "LLL", "LUL")}
    covered = {b for b, mm in q.coverage_mm.items() if mm >= 10}
    assert visited <= covered and q.branches_beyond_trachea >= 7
    assert q.spread > 0.2 and q.converged and q.rotation_lever_mm > 10.0
    # the alternatives are other fits, not copies of the best, and all fit far worse
    from app.pipeline._icp_core import rotation_angle

    best = res.hypotheses[0][1][:3, :3]
    others = [rotation_angle(t[:3, :3] @ best.T) for _, t in res.hypotheses[1:]]
    assert others and min(others) > np.radians(10)
    assert 0.5 < q.hypothesis_gap_mm < np.inf


def test_a_survey_of_the_trachea_alone_is_flagged_low_confidence(tree):
    rng = np.random.default_rng(3)
    em_T_ct = _random_pose(rng)
    trachea = tree.by_name("Trachea")
    c, vc, ids = _centerline(tree)
    res = da_icp(_place(trachea.points, em_T_ct, rng), c, vc,
                 trajectory_directions=trachea.tangents @ em_T_ct[:3, :3].T,
                 centerline_branch_ids=ids, trachea_ct=trachea.points)
    assert res.confidence == "low"
    text = " ".join(res.quality.reasons)
    assert "straight line" in text and "rotation" in text
    # points at the carina may match the first millimetres of a main bronchus
    assert re.search(r"too few airways visited: [01] beyond the trachea", text)


def test_the_starts_refined_are_distinct_poses():
    from app.pipeline.registration import distinct_poses

    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 5, degrees=True).as_matrix()
    poses = np.array([np.eye(4), turn, turn @ turn @ turn @ turn, np.eye(4)])  # 0, 5, 20, 0 deg
    assert distinct_poses(poses, np.arange(4), 3, np.radians(10)) == [0, 2]
    assert distinct_poses(poses, np.array([1, 0, 2, 3]), 2, np.radians(10)) == [1, 2]


def test_the_rotation_lever_of_two_parallel_airways_is_their_half_distance():
    z = np.linspace(0.0, 50.0, 51)
    pts = np.concatenate([np.c_[np.full(51, 5.0), np.zeros(51), z],
                          np.c_[np.full(51, -5.0), np.zeros(51), z]])
    lever, axis = rotation_lever(pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)))
    assert lever == pytest.approx(5.0) and abs(axis[2]) == pytest.approx(1.0)
    lever, _ = rotation_lever(pts[:51], np.tile([0.0, 0.0, 1.0], (51, 1)))  # one line alone
    assert lever == pytest.approx(0.0, abs=1e-6)


def test_a_survey_of_one_lung_is_flagged_for_the_roll_it_leaves_loose(tree):
    rng = np.random.default_rng(5)
    em_T_ct = _random_pose(rng)
    go = [np.concatenate([tree.by_name(n).points for n in names])
          for names in (["RMB", "BronInt", "RLL"], ["RMB", "RUL"], ["BronInt", "RML"])]
    survey = np.concatenate([tree.by_name("Trachea").points[20:],
                             *(np.concatenate([g, g[::-1]]) for g in go)])
    c, vc, ids = _centerline(tree)
    res = da_icp(_place(survey, em_T_ct, rng), c, vc, centerline_branch_ids=ids,
                 trachea_ct=tree.by_name("Trachea").points)
    q = res.quality
    assert q.confidence == "low" and q.branches_beyond_trachea >= 3 and q.rotation_lever_mm < 6
    assert any("lever arm" in r and "head-foot" in r for r in q.reasons)


def test_another_patients_trajectory_is_flagged(tree):
    other = build_phantom(PhantomConfig(seed=3, spacing_mm=(3.0, 3.0, 3.0))).tree
    rng = np.random.default_rng(4)
    survey = _survey(other)
    survey = survey + np.sin(np.arange(len(survey))[:, None] / 15.0) * 4.0  # and a wobble
    c, vc, ids = _centerline(tree)
    res = da_icp(_place(survey, _random_pose(rng), rng), c, vc, centerline_branch_ids=ids,
                 trachea_ct=tree.by_name("Trachea").points)
    assert res.confidence == "low"
    assert any("residual" in r or "within" in r for r in res.quality.reasons)


def test_invalid_samples_are_dropped_counted_and_reported(tree):
    rng = np.random.default_rng(5)
    em_T_ct = _random_pose(rng)
    survey, z = _tool_axis_survey(tree)
    traj = _place(survey, em_T_ct, rng)
    traj[rng.random(len(traj)) < 0.3] = np.nan  # 30 % dropouts
    valid = np.ones(len(traj), bool)
    valid[:40] = False  # the tracker flagged these
    traj[:40] += 50.0  # and they are garbage: they must not be used
    c, vc, ids = _centerline(tree)
    res = da_icp(traj, c, vc, trajectory_directions=z @ em_T_ct[:3, :3].T,
                 trajectory_valid=valid, centerline_branch_ids=ids,
                 trachea_ct=tree.by_name("Trachea").points)
    q = res.quality
    assert q.n_samples == len(traj)
    assert q.n_dropped == int((np.isnan(traj[:, 0]) | ~valid).sum())
    assert any("invalid and dropped" in r for r in q.reasons) and q.confidence == "low"
    err = res.ct_T_em @ em_T_ct  # the pose itself is still right
    assert np.abs(err[:3, 3]).max() < 2.0


def test_nan_directions_drop_their_samples():
    pts = np.column_stack([np.arange(50.0), np.zeros(50), np.zeros(50)])
    z = np.tile([1.0, 0, 0], (50, 1))
    z[10] = np.nan
    z[11] = 0.0
    from app.pipeline.registration import prepare_trajectory
    prep = prepare_trajectory(pts, z)
    assert prep.n_dropped == 2 and len(prep.points_em) == 48
    np.testing.assert_allclose(np.linalg.norm(prep.tool_z_em, axis=1), 1.0)


def test_refusal_message_counts_the_invalid_samples(tree):
    traj = np.full((200, 3), np.nan)
    traj[:20] = np.column_stack([np.arange(20.0), np.zeros(20), np.zeros(20)])
    with pytest.raises(RegistrationError, match=r"only 20 valid .* \(180 of 200 samples invalid\)"):
        da_icp(traj, tree.all_points())


def test_custusx_style_baseline_from_an_upright_start(tree):
    from app.pipeline.registration_baselines import icp_custusx_style
    rng = np.random.default_rng(6)
    em_T_ct = np.eye(4)
    em_T_ct[:3, :3] = Rotation.from_rotvec(np.radians([3.0, -2.0, 4.0])).as_matrix()
    em_T_ct[:3, 3] = [40.0, -20.0, 10.0]
    survey, z = _tool_axis_survey(tree)
    c, vc, _ = _centerline(tree)
    t = icp_custusx_style(_place(survey, em_T_ct, rng), z @ em_T_ct[:3, :3].T, c, vc)
    err = t @ em_T_ct
    targets = np.array([tree.by_name(n).points[-1] for n in ("RUL", "BronInt", "LUL", "LLL")])
    assert np.linalg.norm(targets @ err[:3, :3].T + err[:3, 3] - targets, axis=1).mean() < 3.0


def test_batched_kabsch_recovers_known_rigid_transforms():
    from app.pipeline._icp_core import kabsch_batch
    rng = np.random.default_rng(8)
    src = rng.normal(size=(5, 20, 3))
    truth = np.tile(np.eye(4), (5, 1, 1))
    truth[:, :3, :3] = Rotation.random(5, random_state=rng).as_matrix()
    truth[:, :3, 3] = rng.uniform(-50, 50, (5, 3))
    dst = np.einsum("sij,snj->sni", truth[:, :3, :3], src) + truth[:, None, :3, 3]
    np.testing.assert_allclose(kabsch_batch(src, dst), truth, atol=1e-9)
    # a reflection is never returned: mirrored points give a proper rotation
    t = kabsch_batch(src[:1], src[:1] * [-1.0, 1.0, 1.0])[0]
    assert np.linalg.det(t[:3, :3]) > 0


def _angle_deg(ct_T_em, em_T_ct) -> float:
    err = ct_T_em @ em_T_ct
    return float(np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_recording_begun_before_the_trachea_is_still_registered(tree, seed):
    # 20 mm recorded in the mouth / tube, 40 degrees off the trachea, before entering it: the
    # trachea starts are misled (the head's direction is wrong), the axis starts are not
    trachea = tree.by_name("Trachea").points
    axis = (trachea[-1] - trachea[0]) / np.linalg.norm(trachea[-1] - trachea[0])
    side = np.cross(axis, [1.0, 0, 0])
    bent = Rotation.from_rotvec(np.radians(40) * side / np.linalg.norm(side)).as_matrix() @ axis
    pre = trachea[0] - np.linspace(20.0, 0.5, 40)[:, None] * bent
    survey, z = _tool_axis_survey(tree)
    path = np.concatenate([pre, trachea[:20], survey])
    tool_z = np.concatenate([np.tile(bent, (len(pre), 1)), tree.by_name("Trachea").tangents[:20],
                             z])
    rng = np.random.default_rng(seed)
    em_T_ct = _random_pose(rng)
    c, t, ids = _centerline(tree)
    res = da_icp(_place(path, em_T_ct, rng), c, t, trajectory_directions=tool_z @ em_T_ct[:3, :3].T,
                 centerline_branch_ids=ids, trachea_ct=trachea)
    assert _angle_deg(res.ct_T_em, em_T_ct) < 1.0 and res.confidence == "high"


def test_outlier_fraction_leaves_out_what_is_off_the_tree():
    rng = np.random.default_rng(0)
    on = np.abs(rng.normal(0, 1.0, 800))  # residuals of points in their airways
    off = np.linspace(3.0, 40.0, 200)  # a stretch going away from the tree: 20 %
    assert outlier_fraction(on, 0.1, 0.4) == pytest.approx(0.1)  # none: the fixed trim
    f = outlier_fraction(np.concatenate([on, off]), 0.1, 0.4)
    assert 0.18 <= f <= 0.25
    assert outlier_fraction(np.concatenate([on, off]), 0.1, 0.15) == pytest.approx(0.15)


def test_samples_off_the_tree_beyond_the_fixed_trim_do_not_tilt_the_fit(tree):
    # a quarter of the samples off the airways (wall contacts, a bad sensor stretch): 5-15 mm
    # from the survey in random directions. A fixed 10 % trim keeps most of them and tilts the
    # pose; the adaptive trim leaves them out
    survey, z = _tool_axis_survey(tree)
    c, t, ids = _centerline(tree)
    adaptive, fixed = [], []
    for seed in (1, 2, 3):
        rng = np.random.default_rng(seed)
        bad = rng.choice(len(survey), len(survey) // 4, replace=False)
        off = rng.normal(size=(len(bad), 3))
        path = survey.copy()
        path[bad] += (off / np.linalg.norm(off, axis=1, keepdims=True)
                      * rng.uniform(5, 15, (len(bad), 1)))
        em_T_ct = _random_pose(rng)
        args = dict(trajectory_directions=z @ em_T_ct[:3, :3].T, centerline_branch_ids=ids,
                    trachea_ct=tree.by_name("Trachea").points)
        traj = _place(path, em_T_ct, rng)
        adaptive.append(_angle_deg(da_icp(traj, c, t, **args).ct_T_em, em_T_ct))
        fixed.append(_angle_deg(da_icp(traj, c, t, config=DaIcpConfig(max_trim_fraction=0.1),
                                       **args).ct_T_em, em_T_ct))
    assert max(adaptive) < 0.3 and sum(adaptive) < 0.5 * sum(fixed)


def test_trachea_starts_skip_the_mouth_by_distance_travelled_not_by_noisy_arc(tree):
    # 40 mm in the mouth, 40 degrees off the trachea, then the trachea, with 0.5 mm of
    # tracker noise: the start taken 40 mm in must lie along the trachea (the noise's zigzag
    # once made the raw arc half as long again, and that start half in the mouth, 38 deg off)
    from app.pipeline._icp_starts import trachea_starts
    from app.pipeline.registration import prepare_trajectory

    trachea = tree.by_name("Trachea").points
    axis = (trachea[-1] - trachea[0]) / np.linalg.norm(trachea[-1] - trachea[0])
    side = np.cross(axis, [1.0, 0, 0])
    bent = Rotation.from_rotvec(np.radians(40) * side / np.linalg.norm(side)).as_matrix() @ axis
    path = np.concatenate([trachea[0] - np.arange(40.0, 0.0, -0.5)[:, None] * bent, trachea])
    rng = np.random.default_rng(0)
    em_T_ct = _random_pose(rng)
    b = prepare_trajectory(_place(path, em_T_ct, rng), min_spacing_mm=1.0).points_em
    starts = trachea_starts(b, trachea, 24, skips_mm=(40.0,))
    assert min(_angle_deg(s, em_T_ct) for s in starts) < 10.0


def test_a_glitch_sample_far_away_is_dropped_not_a_crash(tree):
    rng = np.random.default_rng(3)
    em_T_ct = _random_pose(rng)
    traj = _place(_survey(tree), em_T_ct, rng)
    traj[100] = [1e200, 0.0, 0.0]  # finite, but its square overflows
    res = da_icp(traj, tree.all_points(), trachea_ct=tree.by_name("Trachea").points)
    assert res.quality.n_dropped == 1 and _angle_deg(res.ct_T_em, em_T_ct) < 1.0


def test_a_head_that_comes_back_where_it_began_is_registered(tree):
    # the scope goes 15 mm in and straight back out first: the head has no direction
    trachea, tangents = tree.by_name("Trachea").points, tree.by_name("Trachea").tangents
    rng = np.random.default_rng(5)
    em_T_ct = _random_pose(rng)
    survey, z = _tool_axis_survey(tree)
    path = np.concatenate([trachea[:30], trachea[:30][::-1], survey])
    tool_z = np.concatenate([tangents[:30], tangents[:30][::-1], z])
    c, t, ids = _centerline(tree)
    res = da_icp(_place(path, em_T_ct, rng), c, t,  # was: "axis must be a non-zero" refusal
                 trajectory_directions=tool_z @ em_T_ct[:3, :3].T, centerline_branch_ids=ids,
                 trachea_ct=trachea)
    assert _angle_deg(res.ct_T_em, em_T_ct) < 1.0 and res.confidence == "high"


def test_one_far_spike_does_not_make_the_survey_look_like_a_line(tree):
    rng = np.random.default_rng(4)
    em_T_ct = _random_pose(rng)
    survey, z = _tool_axis_survey(tree)
    traj = _place(survey, em_T_ct, rng)
    traj[300] += 5e4  # a field-distortion spike 50 m off (under the 100 m glitch bound)
    c, t, ids = _centerline(tree)
    res = da_icp(traj, c, t, trajectory_directions=z @ em_T_ct[:3, :3].T,
                 centerline_branch_ids=ids, trachea_ct=tree.by_name("Trachea").points)
    assert res.quality.spread > 0.3 and not any("line" in r for r in res.quality.reasons)
    assert _angle_deg(res.ct_T_em, em_T_ct) < 1.0
