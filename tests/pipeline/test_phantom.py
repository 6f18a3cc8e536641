"""The synthetic chest phantom: anatomy, image, determinism, DICOM and truth round trips."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from app.pipeline.phantom import (
    SIZES,
    PhantomConfig,
    build_phantom,
    cached_phantom,
    load_phantom_truth,
    write_phantom,
)
from app.pipeline.volume import load_ct

SMALL = SIZES["small"]
LOBAR = ("Trachea", "RMB", "LMB", "RUL", "BronInt", "RML", "RLL", "LUL", "Lingula", "LLL")
EXPECTED_PARENT = {
    "RMB": "Trachea", "LMB": "Trachea", "RUL": "RMB", "BronInt": "RMB", "RML": "BronInt",
    "RLL": "BronInt", "LUL": "LMB", "LLL": "LMB", "Lingula": "LUL",
}


@pytest.fixture(scope="module")
def phantom():
    return build_phantom(PhantomConfig(seed=0, spacing_mm=SMALL))


@pytest.fixture(scope="module")
def written(phantom, tmp_path_factory):
    return write_phantom(phantom, tmp_path_factory.mktemp("ph") / "seed0")


def _angle_deg(u, v) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(u, v), -1, 1))))


def test_default_config_meets_resolution_bounds():
    sx, sy, sz = PhantomConfig().spacing_mm
    assert sx <= 0.8 and sy <= 0.8 and sz <= 1.0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_central_anatomy(seed):
    tree = build_phantom(PhantomConfig(seed=seed, spacing_mm=(3.0, 3.0, 3.0))).tree
    trachea = tree.by_name("Trachea")
    assert 100.0 <= trachea.length_mm <= 120.0
    assert 15.0 <= 2 * trachea.radii.max() <= 18.0
    for name in LOBAR:
        tree.by_name(name)  # raises KeyError if absent
    for child, parent in EXPECTED_PARENT.items():
        assert tree[tree.by_name(child).parent_id].name == parent
    rmb, lmb = tree.by_name("RMB"), tree.by_name("LMB")
    axis = trachea.tangents[-1]
    # right main bronchus: shorter and steeper (closer to the trachea's axis) than the left
    assert rmb.length_mm < lmb.length_mm
    assert _angle_deg(axis, rmb.tangents[0]) < _angle_deg(axis, lmb.tangents[0])
    # LPS: the right bronchus heads to -x (patient right), the left one to +x
    assert rmb.points[-1, 0] < trachea.points[-1, 0] < lmb.points[-1, 0]
    assert tree.max_generation >= 6
    gens = np.bincount([b.generation for b in tree.branches])
    assert gens[6] >= 16, gens  # generation 6 is populated, not a single stray branch
    assert len(tree) <= 300
    segmental = [n for n in tree.names if n[:2] in ("RB", "LB")]
    assert len(segmental) >= 18


def test_child_diameters_shrink_and_tree_points_are_half_mm(phantom):
    for br in phantom.tree.branches:
        steps = np.linalg.norm(np.diff(br.points, axis=0), axis=1)
        assert steps.max() <= 0.5 + 1e-9
        for c in br.child_ids:
            assert phantom.tree[c].radii[0] < br.radii[0]
            np.testing.assert_allclose(phantom.tree[c].points[0], br.points[-1])


def test_deterministic_and_seed_dependent(phantom):
    again = build_phantom(PhantomConfig(seed=0, spacing_mm=SMALL))
    np.testing.assert_array_equal(again.ct.hu, phantom.ct.hu)
    np.testing.assert_array_equal(again.ct.ct_T_ijk, phantom.ct.ct_T_ijk)
    assert len(again.tree) == len(phantom.tree)
    for a, b in zip(again.tree.branches, phantom.tree.branches, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
    other = build_phantom(PhantomConfig(seed=1, spacing_mm=SMALL))
    assert other.tree[0].length_mm != phantom.tree[0].length_mm


def test_image_tissues(phantom):
    ct, truth = phantom.ct, phantom.truth
    trachea = phantom.tree[0]
    mid = trachea.points[len(trachea.points) // 2]
    lumen_hu = _hu_at(ct, mid + np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0]]))
    assert lumen_hu.mean() < -950
    # airway wall: soft tissue just outside the lumen of the trachea (wall is 12 % of diameter)
    r = trachea.radii[len(trachea.points) // 2]
    wall = _hu_at(ct, mid + np.array([[r + 1.0, 0, 0], [-(r + 1.0), 0, 0]]))
    assert np.all(wall > -300)
    # lung parenchyma near the leaves, away from the airways: about -850 HU
    mask = truth.lumen_mask(ct)
    lung = (ct.hu > -950) & (ct.hu < -700)
    assert 0.05 < lung.mean() < 0.5
    assert -880 < ct.hu[lung].mean() < -820
    # the lumen mask is air in the image (deep voxels, below partial volume)
    deep = mask & (ct.hu < 0)
    assert ct.hu[deep].mean() < -850
    # bone (ribs, spine) and air outside the body are present
    assert (ct.hu > 500).sum() > 100
    assert ct.hu[0, 0, :].mean() < -950


def _hu_at(ct, points):
    ijk = np.rint(ct.ct_to_ijk(points)).astype(int)
    return ct.hu[ijk[:, 0], ijk[:, 1], ijk[:, 2]].astype(float)


def test_noise_level_follows_config():
    quiet = build_phantom(PhantomConfig(seed=2, spacing_mm=(3.0, 3.0, 3.0), noise_hu=0.0))
    noisy = build_phantom(PhantomConfig(seed=2, spacing_mm=(3.0, 3.0, 3.0), noise_hu=20.0))
    low = build_phantom(PhantomConfig(seed=2, spacing_mm=(3.0, 3.0, 3.0), noise_hu=20.0,
                                      low_dose=True))
    inside = (quiet.ct.hu > -900) & (quiet.ct.hu < 2900)  # away from the -1024 clip
    d = noisy.ct.hu.astype(float) - quiet.ct.hu
    assert 19.0 < d[inside].std() < 21.0
    d_low = low.ct.hu.astype(float) - quiet.ct.hu
    assert 57.0 < d_low[inside & (quiet.ct.hu > -800)].std() < 63.0


def test_leaves_lie_in_lung_parenchyma(phantom):
    ct, tree = phantom.ct, phantom.tree
    samples = []
    for leaf in tree.leaves():
        br = tree[leaf]
        d = br.tangents[-1]
        side = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        samples.append(br.points[-1] + side * (br.radii[-1] * 1.24 + 4.0))
    hu = _hu_at(ct, np.array(samples))
    assert np.median(hu) < -650


def test_dicom_series_reads_back_bit_exact(phantom, written):
    ct = load_ct(written / "dicom")
    assert ct.info.modality == "CT"
    np.testing.assert_array_equal(ct.hu, phantom.ct.hu)
    np.testing.assert_allclose(ct.ct_T_ijk, phantom.ct.ct_T_ijk, atol=1e-6)


def _read_with_simpleitk(folder):
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    img = reader.Execute()
    arr = sitk.GetArrayFromImage(img).transpose(2, 1, 0)  # [k, j, i] -> [i, j, k]
    m = np.eye(4)
    m[:3, :3] = np.array(img.GetDirection()).reshape(3, 3) @ np.diag(img.GetSpacing())
    m[:3, 3] = img.GetOrigin()
    return arr, m


@pytest.mark.parametrize("position", ["HFS", "FFS"])
def test_independent_reader_agrees(position, tmp_path):
    ph = build_phantom(PhantomConfig(seed=3, spacing_mm=(2.5, 2.5, 3.0), patient_position=position))
    out = write_phantom(ph, tmp_path / "p")
    arr, m = _read_with_simpleitk(out / "dicom")
    np.testing.assert_array_equal(arr, ph.ct.hu)
    np.testing.assert_allclose(m, ph.ct.ct_T_ijk, atol=1e-5)


def test_feet_first_describes_the_same_patient():
    cfg = dict(seed=4, spacing_mm=(3.0, 3.0, 3.0))
    hfs = build_phantom(PhantomConfig(**cfg))
    ffs = build_phantom(PhantomConfig(**cfg, patient_position="FFS"))
    np.testing.assert_array_equal(ffs.ct.hu, hfs.ct.hu[::-1, :, ::-1])
    # the same voxel centre in LPS holds the same value
    np.testing.assert_allclose(ffs.ct.ijk_to_ct([[0, 0, 0]]),
                               hfs.ct.ijk_to_ct([[hfs.ct.shape[0] - 1, 0, hfs.ct.shape[2] - 1]]))
    np.testing.assert_array_equal(ffs.truth.lumen_mask(ffs.ct),
                                  hfs.truth.lumen_mask(hfs.ct)[::-1, :, ::-1])


def test_truth_round_trip_and_exact_lumen(phantom, written):
    truth = load_phantom_truth(written)
    assert truth.config == phantom.truth.config
    assert len(truth.tree) == len(phantom.tree)
    for a, b in zip(truth.tree.branches, phantom.tree.branches, strict=True):
        assert (a.name, a.parent_id, a.generation) == (b.name, b.parent_id, b.generation)
        np.testing.assert_allclose(a.points, b.points, atol=1e-6)
    # on the centerline the distance to the wall is minus the local radius (interior points,
    # away from junctions where a wider parent overlaps)
    tr = truth.tree[0]
    pts = tr.points[10:-40]
    np.testing.assert_allclose(truth.lumen_sdf(pts), -tr.radii[10:-40], atol=0.05)
    far = tr.points[5] + np.array([50.0, 0, 0])
    assert truth.lumen_sdf(far[None])[0] > 30.0


def test_lumen_mesh_is_watertight_and_decimated(phantom):
    mesh = phantom.truth.lumen_mesh(step_mm=1.0)
    assert mesh.is_watertight
    # volume of the exact union is at least the trachea's cylinder
    tr = phantom.tree[0]
    assert mesh.volume > np.pi * tr.radii.min() ** 2 * tr.length_mm
    small = phantom.truth.lumen_mesh(step_mm=1.0, max_faces=5000)
    assert len(small.faces) <= 5000


def test_cached_phantom_builds_once(tmp_path, monkeypatch):
    monkeypatch.setenv("SPREG_CACHE", str(tmp_path))
    cfg = PhantomConfig(seed=5, spacing_mm=(3.0, 3.0, 3.0))
    first = cached_phantom(cfg)
    stamp = (first / "truth" / "phantom.json").stat().st_mtime_ns
    assert cached_phantom(cfg) == first
    assert (first / "truth" / "phantom.json").stat().st_mtime_ns == stamp
    assert first.parent == tmp_path / "phantoms"
    assert load_ct(first / "dicom").shape == build_phantom(cfg).ct.shape


def test_write_refuses_existing_folder_and_leaves_nothing_on_failure(phantom, tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(FileExistsError):
        write_phantom(phantom, tmp_path / "exists")
    broken = type(phantom)(type(phantom.ct)(phantom.ct.hu.astype(np.float32), phantom.ct.ct_T_ijk,
                                            phantom.ct.info), phantom.truth)
    with pytest.raises(ValueError, match="integral"):
        write_phantom(broken, tmp_path / "half")
    assert not (tmp_path / "half").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["exists"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"spacing_mm": (0.0, 1.0, 1.0)}, "spacing_mm"),
        ({"max_generation": 2}, "max_generation"),
        ({"patient_position": "HFP"}, "patient_position"),
    ],
)
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PhantomConfig(**kwargs)
