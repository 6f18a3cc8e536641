"""Automatic airway segmentation on small phantoms (HFS, FFS, low dose) and the real cip-ct64 CT."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage as ndi

from app.pipeline.metrics import branches_detected, tree_length_detected
from app.pipeline.phantom import SIZES, PhantomConfig, build_phantom
from app.pipeline.segmentation import (
    AirwaySegmentation,
    SegmentationConfig,
    SegmentationError,
    _tube_walls,
    find_trachea_seed,
    segment_airways,
)
from app.pipeline.volume import CTVolume, SeriesInfo, load_ct

SMALL = SIZES["small"]
BRONCHI = ("RMB", "LMB", "RUL", "RLL", "LLL")


@pytest.fixture(scope="module")
def phantom():
    return build_phantom(PhantomConfig(seed=0, spacing_mm=SMALL))


@pytest.fixture(scope="module")
def seg(phantom) -> AirwaySegmentation:
    return segment_airways(phantom.ct)


@pytest.fixture(scope="module")
def truth(phantom):
    return phantom.truth.lumen_mask(phantom.ct)


def _leakage(mask, truth) -> float:
    return float((mask & ~truth).sum() / truth.sum())


def _reached(ct: CTVolume, mask, point_ct) -> bool:
    """Is a mask voxel within one voxel (26-neighbourhood) of the point?"""
    ijk = np.round(ct.ct_to_ijk(point_ct)[0]).astype(int)
    lo = np.maximum(ijk - 1, 0)
    hi = np.minimum(ijk + 2, ct.shape)
    return bool(mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].any())


def _midpoint(tree, name: str):
    b = tree.by_name(name)
    return b.points[len(b.points) // 2]


def _uniform_ct(hu: float, direction=None) -> CTVolume:
    m = np.diag([1.5, 1.5, 2.0, 1.0])
    if direction is not None:
        m[:3, :3] = direction @ m[:3, :3]
    return CTVolume(np.full((40, 40, 30), hu, dtype=np.int16), m,
                    SeriesInfo(source_path="", source_format="test"))


def test_seed_is_inside_the_trachea(phantom, seg):
    assert phantom.truth.lumen_sdf(seg.seed_ct[None])[0] < -2.0
    nearest = phantom.tree.nearest(seg.seed_ct[None])
    assert phantom.tree[int(nearest.branch_id[0])].name == "Trachea"


def test_mask_fields(seg, truth):
    assert seg.mask.dtype == bool and seg.mask.shape == truth.shape
    assert seg.volume_mm3 == pytest.approx(seg.mask.sum() * np.prod(SMALL))
    assert -1000 < seg.threshold_hu < -700
    # even at 1.6 x 1.6 x 2 mm voxels most of the lumen is found and little leaks
    assert (seg.mask & truth).sum() / truth.sum() >= 0.7
    assert _leakage(seg.mask, truth) <= 0.10


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "low_dose"), [(0, False), (3, True)])
def test_clinical_resolution_tree_detected_without_leaks(seed, low_dose):
    """The default phantom (0.8 x 0.8 x 1 mm) and a low-dose one (about 60 HU of noise)."""
    p = build_phantom(PhantomConfig(seed=seed, low_dose=low_dose))
    res = segment_airways(p.ct)
    truth = p.truth.lumen_mask(p.ct)
    assert _leakage(res.mask, truth) <= 0.05
    assert tree_length_detected(p.tree, res.mask, p.ct.ct_T_ijk) >= 0.85
    assert branches_detected(p.tree, res.mask, p.ct.ct_T_ijk) >= 0.80


@pytest.mark.parametrize("name", ("Trachea",) + BRONCHI)
def test_main_and_lobar_bronchi_reached(phantom, seg, name):
    assert _reached(phantom.ct, seg.mask, _midpoint(phantom.tree, name))


def test_one_connected_tree_without_holes(seg):
    from scipy import ndimage as ndi

    _, n = ndi.label(seg.mask, structure=np.ones((3, 3, 3)))
    assert n == 1
    assert np.array_equal(ndi.binary_fill_holes(seg.mask), seg.mask)


def test_feet_first_gives_the_same_result(phantom, seg):
    ffs = build_phantom(PhantomConfig(seed=0, spacing_mm=SMALL, patient_position="FFS"))
    res = segment_airways(ffs.ct)
    assert np.linalg.norm(res.seed_ct - seg.seed_ct) <= np.linalg.norm(SMALL)
    flipped = res.mask[::-1, :, ::-1]
    dice = 2 * (flipped & seg.mask).sum() / (flipped.sum() + seg.mask.sum())
    assert dice >= 0.99


def test_low_dose_phantom():
    p = build_phantom(PhantomConfig(seed=0, spacing_mm=SMALL, low_dose=True))
    res = segment_airways(p.ct)
    assert _leakage(res.mask, p.truth.lumen_mask(p.ct)) <= 0.15
    for name in ("Trachea", "RMB", "LMB"):
        assert _reached(p.ct, res.mask, _midpoint(p.tree, name)), name


def test_user_seed_and_threshold(phantom, seg, truth):
    seed = _midpoint(phantom.tree, "Trachea")
    res = segment_airways(phantom.ct, seed_ct=seed)
    assert np.allclose(res.seed_ct, seed)
    assert "seed given by the user" in res.notes
    dice = 2 * (res.mask & seg.mask).sum() / (res.mask.sum() + seg.mask.sum())
    assert dice >= 0.95
    low = segment_airways(phantom.ct, seed_ct=seed, threshold_hu=-950.0)
    assert low.threshold_hu == -950.0
    assert low.mask.sum() < seg.mask.sum()
    assert _leakage(low.mask, truth) <= 0.05


def test_refuses_bad_seeds(phantom):
    ct = phantom.ct
    corner = ct.ijk_to_ct([[1, 1, ct.shape[2] // 2]])[0]  # outside air, inside the volume
    with pytest.raises(SegmentationError, match="outside the body"):
        segment_airways(ct, seed_ct=corner)
    with pytest.raises(SegmentationError, match="outside the CT volume"):
        segment_airways(ct, seed_ct=ct.bounds_ct()[1] + 50.0)
    spine = phantom.tree.by_name("Trachea").points[0] + np.array([0.0, 60.0, 0.0])
    with pytest.raises(SegmentationError, match="not in air"):
        segment_airways(ct, seed_ct=spine)


def test_no_air_raises_a_clear_error():
    with pytest.raises(SegmentationError, match="no air .lowest value 40 HU"):
        segment_airways(_uniform_ct(40.0))


def _tracheostomy(phantom) -> tuple[CTVolume, np.ndarray]:
    """The phantom with a stoma: an 8 mm channel of air from the trachea to the air in front
    of the chest; and the channel's voxels."""
    ct = phantom.ct
    ijk = np.round(ct.ct_to_ijk(_midpoint(phantom.tree, "Trachea"))[0]).astype(int)
    hu = np.array(ct.hu)
    r = np.maximum(np.round(4.0 / ct.spacing_mm).astype(int), 1)
    i, k = slice(ijk[0] - r[0], ijk[0] + r[0] + 1), slice(ijk[2] - r[2], ijk[2] + r[2] + 1)
    anterior_is_low_j = ct.ct_T_ijk[1, 1] > 0  # LPS: anterior is -y
    j = slice(0, ijk[1] + 1) if anterior_is_low_j else slice(ijk[1], None)
    hu[i, j, k] = -1000
    channel = np.zeros(ct.shape, dtype=bool)
    channel[i, j, k] = True
    return CTVolume(hu, ct.ct_T_ijk, ct.info), channel


def test_a_tracheostomy_is_grown_inside_the_body_and_its_stoma_marked(phantom, seg, truth):
    # the air in front of the chest joins the airways through the stoma: without the body's
    # outline the growth is the whole room's air (refused); with it, the airways and the stoma
    ct, channel = _tracheostomy(phantom)
    tracheo = segment_airways(ct)
    assert any("air outside the body" in n for n in tracheo.notes)
    assert not (seg.mask & ~tracheo.mask).any()  # every airway voxel found without it
    extra = tracheo.mask & ~seg.mask
    assert extra.any() and not (extra & ~ndi.binary_dilation(channel, iterations=2)).any()
    assert len(tracheo.openings_ct) > 0 and len(seg.openings_ct) == 0
    front = phantom.ct.ijk_to_ct(np.argwhere(tracheo.mask))[:, 1].min()  # LPS: anterior is -y
    assert np.all(tracheo.openings_ct[:, 1] < front + 5.0)  # the stoma's mouth, at the skin


def test_a_large_air_space_inside_the_body_is_refused_with_the_cause(phantom):
    # air of 6 cm across at the carina (a bulla): inside the body, so not a stoma
    ct = phantom.ct
    ijk = np.round(ct.ct_to_ijk(phantom.tree.by_name("RMB").points[0])[0]).astype(int)
    hu = np.array(ct.hu)
    r = np.round(30.0 / ct.spacing_mm).astype(int)
    hu[tuple(slice(c - h, c + h + 1) for c, h in zip(ijk, r, strict=True))] = -1000
    with pytest.raises(SegmentationError, match="emphysema"):
        segment_airways(CTVolume(hu, ct.ct_T_ijk, ct.info))


def test_rounding_noise_in_the_affine_gives_the_same_mask(phantom, seg):
    # a loader's arithmetic leaves 1e-16 in ct_T_ijk; it changed 99 voxels of this mask when
    # the voxel size was taken from the matrix unrounded
    m = phantom.ct.ct_T_ijk.copy()
    m[:3, 2] = m[:3, 2] * (1 - 4e-16) + np.array([6e-17, -3e-16, 0.0])
    again = segment_airways(CTVolume(phantom.ct.hu, m, phantom.ct.info))
    np.testing.assert_array_equal(again.mask, seg.mask)


def test_only_a_ring_round_air_counts_as_a_tube_wall():
    # cross-sections: air round a tube with air inside it (the wall between is counted as
    # lumen), and a hole with nothing inside (two branches touching: left open)
    yy, xx = np.mgrid[-12:13, -12:13]
    r = np.hypot(yy, xx)
    tube = (r < 4) | ((r >= 6) & (r < 9))
    touching = (r >= 3) & (r < 6)
    mask = np.zeros((25, 25, 12), dtype=bool)
    mask[:, :, :6] = tube[:, :, None]
    mask[:, :, 6:] = touching[:, :, None]
    walls = _tube_walls(mask)
    assert np.array_equal(walls[:, :, 0], (r >= 4) & (r < 6))
    assert walls[:, :, :6].sum() == 6 * ((r >= 4) & (r < 6)).sum()
    assert not walls[:, :, 6:].any()


def test_oblique_volume_is_refused():
    c, s = np.cos(np.radians(50)), np.sin(np.radians(50))
    rot = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    with pytest.raises(SegmentationError, match="oblique"):
        find_trachea_seed(_uniform_ct(40.0, rot))


def test_progress_is_reported(phantom):
    calls: list[tuple[float, str]] = []
    segment_airways(phantom.ct, seed_ct=_midpoint(phantom.tree, "Trachea"),
                    threshold_hu=-900.0, progress=lambda f, m: calls.append((f, m)))
    fractions = [f for f, _ in calls]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0
    assert fractions == sorted(fractions)


def test_config_is_validated():
    with pytest.raises(ValueError, match="start_hu"):
        SegmentationConfig(start_hu=-700.0, stop_hu=-800.0)
    with pytest.raises(ValueError, match="trachea_area_mm2"):
        SegmentationConfig(trachea_area_mm2=(100.0, 50.0))


def test_real_ct_trachea_and_main_bronchi(shared_data):
    folder = shared_data / "cip-ct64"
    ct = load_ct(folder / "ct-64.nrrd")
    image = sitk.ReadImage(str(folder / "lm-64.nrrd"))  # a label map, not a CT: no load_ct
    assert np.allclose(image.GetOrigin(), ct.ct_T_ijk[:3, 3], atol=1e-3)
    assert np.allclose(image.GetSpacing(), ct.spacing_mm, atol=1e-4)
    assert np.allclose(np.reshape(image.GetDirection(), (3, 3)), ct.direction, atol=1e-6)
    label = sitk.GetArrayFromImage(image).transpose(2, 1, 0) == 512  # trachea + main bronchi
    assert label.shape == ct.shape
    res = segment_airways(ct)
    m = res.mask
    inter = (m & label).sum()
    assert 2 * inter / (m.sum() + label.sum()) >= 0.6  # measured 0.76
    assert inter / label.sum() >= 0.5  # recall, measured 0.65
    assert (m & ~label).sum() / label.sum() <= 0.1  # measured 0.057
    # both main bronchi: found label voxels more than 12 mm left and right of the seed
    ijk = np.argwhere(label & m)
    x = ct.ijk_to_ct(ijk)[:, 0]
    assert (x < res.seed_ct[0] - 12).sum() >= 10  # patient right (LPS -x)
    assert (x > res.seed_ct[0] + 12).sum() >= 10  # patient left
