"""The plan: make, save atomically, load back; failures say what failed and what to do."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from app.cli import main
from app.pipeline.phantom import PhantomConfig, build_phantom, write_phantom
from app.pipeline.plan import (
    PLAN_SCHEMA_VERSION,
    PlanError,
    centerline_csv,
    load_plan,
    make_plan,
    save_plan,
)
from app.pipeline.segmental_names import SEGMENTAL_NAMES
from app.pipeline.segmentation import SegmentationError
from app.pipeline.volume import CTVolume, SeriesInfo

SPACING = (1.0, 1.0, 1.25)


@pytest.fixture(scope="module")
def phantom():
    return build_phantom(PhantomConfig(seed=1, spacing_mm=SPACING))


LOADER_NOTE = "chose CT series 1.2.3 among 2 series"


@pytest.fixture(scope="module")
def plan(phantom):
    ct = phantom.ct  # with a note of the loader's, as a folder of two series gives
    info = replace(ct.info, notes=(LOADER_NOTE,))
    return make_plan(CTVolume(ct.hu, ct.ct_T_ijk, info))


def test_plan_contents(phantom, plan):
    assert plan.mask.shape == phantom.ct.shape
    for name in ("Trachea", "RMB", "LMB", "RUL", "BronInt", "RML", "RLL", "LUL", "Lingula", "LLL"):
        plan.tree.by_name(name)
    assert {lm.key for lm in plan.landmarks} >= {"carina", "rmb_bifurcation", "lmb_bifurcation"}
    assert plan.lumen_mesh.is_watertight
    assert len(plan.display_mesh.faces) <= 50_000
    assert set(plan.timings_s) == {"segmentation", "centerline", "surface"}
    assert all(t >= 0 for t in plan.timings_s.values())
    assert plan.parameters["chosen"]["threshold_hu"] < -800
    assert plan.notes[0] == LOADER_NOTE  # the loader's notes reach the plan's (page, CLI)


def test_a_field_of_view_that_cuts_the_trachea_short_keeps_it_the_root(phantom, plan):
    # the CT's top 20 mm above the carina: the trachea's thinned end lies below apical
    # bronchi's ends, which must not become the root
    carina = plan.tree[0].points[-1]
    ct = phantom.ct
    z = (ct.ct_T_ijk @ np.stack([np.zeros(ct.shape[2]), np.zeros(ct.shape[2]),
                                 np.arange(ct.shape[2]), np.ones(ct.shape[2])]))[2]
    keep = np.flatnonzero(z <= carina[2] + 20.0)
    m = ct.ct_T_ijk.copy()
    m[:3, 3] += m[:3, 2] * keep.min()
    cut = CTVolume(np.ascontiguousarray(np.asarray(ct.hu)[:, :, keep.min():keep.max() + 1]), m,
                   ct.info)
    short = make_plan(cut)
    assert np.linalg.norm(short.tree[0].points[-1] - carina) < 3.0
    assert short.tree.by_name("Trachea").id == 0 and {"RMB", "LMB"} <= set(short.tree.names)


def _central(names) -> set[str]:
    """The names above the segmental level (which a change of a few voxels may leave out)."""
    return {n for n in names if n not in SEGMENTAL_NAMES}


def _with_tube(ct: CTVolume, trachea: np.ndarray, tip_above_carina_mm: float) -> CTVolume:
    """The CT with an endotracheal tube down the trachea: a wall of 1.5 mm at +150 HU, air
    inside and air between it and the trachea's wall, from the top of the volume down to
    ``tip_above_carina_mm`` above the carina."""
    i, j, k = np.indices(ct.shape).reshape(3, -1)
    xyz = ct.ijk_to_ct(np.stack([i, j, k], axis=1))
    up = np.argsort(trachea[:, 2])
    cx = np.interp(xyz[:, 2], trachea[up, 2], trachea[up, 0])
    cy = np.interp(xyz[:, 2], trachea[up, 2], trachea[up, 1])
    r = np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy)
    down_to = xyz[:, 2] > trachea[:, 2].min() + tip_above_carina_mm
    hu = np.asarray(ct.hu, dtype=np.int16).copy().reshape(-1)
    hu[down_to & (r < 4.0)] = -1000
    hu[down_to & (r >= 4.0) & (r < 5.5)] = 150
    return CTVolume(hu.reshape(ct.shape), ct.ct_T_ijk, ct.info)


def test_an_endotracheal_tube_gives_the_tree_without_it(phantom, plan):
    # air inside the tube and around it, the wall between them: the wall is counted as lumen
    # so that the trachea is one tube to the carina, not a skeleton looping round the wall
    assert not any("tube wall" in n for n in plan.notes)
    carina = plan.tree[0].points[-1]
    tubed = make_plan(_with_tube(phantom.ct, phantom.tree[0].points, 30.0))
    assert np.linalg.norm(tubed.tree[0].points[-1] - carina) < 3.0
    assert _central(tubed.tree.names) == _central(plan.tree.names)
    assert abs(len(tubed.tree) - len(plan.tree)) <= 2
    assert any("tube wall" in n for n in tubed.notes)


def test_a_tracheostomy_plans_like_the_airway_without_its_stoma(phantom, plan):
    from tests.pipeline.test_segmentation import _tracheostomy

    stoma = make_plan(_tracheostomy(phantom)[0])  # refused before: the room's air joined in
    assert any("air outside the body" in n for n in stoma.notes)
    assert _central(stoma.tree.names) == _central(plan.tree.names)  # the stoma: no bronchus
    assert sum(b.parent_id == 0 for b in stoma.tree.branches) == 2
    assert np.linalg.norm(stoma.tree[0].points[-1] - plan.tree[0].points[-1]) < 3.0
    for a, b in zip(stoma.landmarks, plan.landmarks, strict=True):
        assert a.key == b.key and np.linalg.norm(np.subtract(a.point_ct, b.point_ct)) < 3.0


def _with_tracheal_bronchus(ct: CTVolume, trachea: np.ndarray, above_mm: float) -> CTVolume:
    """The CT with a right tracheal bronchus: a 3 mm airway leaving the trachea ``above_mm``
    above the carina, 24 mm up and to the right, dividing into two of 2 mm (walls of 1.2 mm at
    +45 HU drawn in the lung only)."""
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(trachea, axis=0), axis=1))]
    start = trachea[np.searchsorted(arc, arc[-1] - above_mm)]

    def tube(a, d, length, r):
        d = np.asarray(d, float) / np.linalg.norm(d)
        return a, a + length * d, r

    stem = tube(start, (-0.8, 0.05, 0.45), 24.0, 3.0)
    tubes = [stem, tube(stem[1], (-0.9, -0.2, 0.5), 14.0, 2.0),
             tube(stem[1], (-0.4, 0.3, 0.9), 14.0, 2.0)]
    xyz = ct.ijk_to_ct(np.indices(ct.shape).reshape(3, -1).T)
    near = np.linalg.norm(xyz - start, axis=1) < 50.0
    lumen, wall = np.zeros(len(xyz), bool), np.zeros(len(xyz), bool)
    for a, b, r in tubes:
        ab = b - a
        t = np.clip(((xyz[near] - a) @ ab) / (ab @ ab), 0.0, 1.0)
        d = np.linalg.norm(xyz[near] - (a + t[:, None] * ab), axis=1)
        lumen[near] |= d <= r
        wall[near] |= d <= r + 1.2
    hu = np.asarray(ct.hu, dtype=np.int16).copy().reshape(-1)
    hu[wall & ~lumen & (hu < -500) & (hu > -960)] = 45
    hu[lumen] = -1000
    return CTVolume(hu.reshape(ct.shape), ct.ct_T_ijk, ct.info)


def test_a_tracheal_bronchus_is_named_and_the_carina_stays(phantom, plan):
    # before, the tracheal bronchus was taken for the RMB and the distal trachea for the LMB
    tb = make_plan(_with_tracheal_bronchus(phantom.ct, phantom.tree[0].points, 25.0))
    names = tb.tree.names
    assert {"Tracheal bronchus", "Distal trachea"} <= set(names)
    assert _central(names) - {"Tracheal bronchus", "Distal trachea"} == _central(plan.tree.names)
    assert tb.tree[names["Tracheal bronchus"]].parent_id == 0
    assert any("tracheal bronchus (right)" in n for n in tb.notes)
    for a, b in zip(tb.landmarks, plan.landmarks, strict=True):
        assert a.key == b.key and np.linalg.norm(np.subtract(a.point_ct, b.point_ct)) < 3.0


def test_save_and_load_round_trip(plan, tmp_path):
    out = save_plan(plan, tmp_path / "plan")
    back = load_plan(out)
    np.testing.assert_array_equal(back.mask, plan.mask)
    np.testing.assert_allclose(back.ct_T_ijk, plan.ct_T_ijk, atol=1e-6)
    assert len(back.tree) == len(plan.tree) and back.tree.names == plan.tree.names
    assert back.landmarks == plan.landmarks
    assert len(back.display_mesh.faces) == len(plan.display_mesh.faces)
    doc = json.loads((out / "plan.json").read_text())
    assert doc["schema_version"] == PLAN_SCHEMA_VERSION and doc["frame"] == "LPS"
    assert doc["software_version"]
    lines = (out / "centerline.csv").read_text().splitlines()
    assert lines[0] == "x,y,z,dx,dy,dz,branch_id,generation"
    assert len(lines) == 1 + sum(len(b.points) for b in plan.tree.branches)
    x, y, z, dx, dy, dz, bid, gen = lines[1].split(",")
    assert int(bid) == 0 and int(gen) == 0
    assert abs(np.linalg.norm([float(dx), float(dy), float(dz)]) - 1) < 1e-5
    assert not [p for p in tmp_path.iterdir() if p.name != "plan"]  # no temporary leftovers


def test_failed_save_leaves_no_folder(plan, tmp_path, monkeypatch):
    import app.pipeline.plan as plan_module

    def broken(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr(plan_module, "centerline_csv", broken)
    with pytest.raises(OSError, match="disk full"):
        save_plan(plan, tmp_path / "plan")
    assert list(tmp_path.iterdir()) == []


def test_damaged_plan_is_refused(plan, tmp_path):
    out = save_plan(plan, tmp_path / "plan")
    (out / "tree.json").write_text("{")
    with pytest.raises(PlanError, match="missing or damaged"):
        load_plan(out)
    with pytest.raises(PlanError, match="not a readable plan"):
        load_plan(tmp_path / "nowhere")


def test_centerline_csv_matches_tree(plan):
    text = centerline_csv(plan.tree)
    rows = np.loadtxt(text.splitlines()[1:], delimiter=",")
    np.testing.assert_allclose(rows[:, :3], plan.tree.all_points(), atol=1e-4)


def _body_ct(lung: bool, noise: float = 0.0) -> CTVolume:
    """A body of soft tissue in air; with ``lung`` an air-filled lung but no trachea."""
    shape = (80, 70, 60)
    ii, jj, kk = np.indices(shape)
    hu = np.full(shape, -1000.0)
    body = ((ii - 40) / 35.0) ** 2 + ((jj - 35) / 28.0) ** 2 <= 1
    hu[body] = 40.0
    if lung:
        hu[(((ii - 40) / 20.0) ** 2 + ((jj - 35) / 15.0) ** 2 <= 1) & (kk > 10) & (kk < 50)] = -850
    hu += np.random.default_rng(0).normal(0, noise, shape)
    m = np.diag([2.0, 2.0, 2.5, 1.0])
    return CTVolume(np.clip(np.rint(hu), -1024, 3071).astype(np.int16), m,
                    SeriesInfo(source_path="", source_format="test"))


def test_ct_without_airways_says_what_to_do():
    with pytest.raises(SegmentationError, match="no trachea found.*covers the chest.*seed point"):
        make_plan(_body_ct(lung=True))


def test_ct_without_air_is_refused():
    ct = _body_ct(lung=False)
    hu = ct.hu.copy()
    hu[hu < 0] = 20  # e.g. a scan cropped inside the body
    with pytest.raises(SegmentationError, match="no air"):
        make_plan(CTVolume(hu, ct.ct_T_ijk, ct.info))


def test_extreme_noise_is_refused():
    ph = build_phantom(PhantomConfig(seed=0, spacing_mm=(2.0, 2.0, 2.5), noise_hu=300.0))
    with pytest.raises(SegmentationError, match="too noisy.*smoother kernel"):
        make_plan(ph.ct)


def test_cli_plan(tmp_path, capsys):
    ph = build_phantom(PhantomConfig(seed=2, spacing_mm=SPACING))
    write_phantom(ph, tmp_path / "ph")
    out = tmp_path / "plan"
    assert main(["plan", str(tmp_path / "ph" / "dicom"), "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "Trachea" in text and "landmarks" in text and "segmentation" in text
    assert load_plan(out).tree.by_name("LMB")
    assert main(["plan", str(tmp_path / "ph" / "dicom"), "--out", str(out), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    # a CT without airways: exit 2 and a message that says what to do
    empty = tmp_path / "abdomen.nrrd"
    import SimpleITK as sitk

    ct = _body_ct(lung=True)
    img = sitk.GetImageFromArray(np.ascontiguousarray(ct.hu.transpose(2, 1, 0)))
    img.SetSpacing((2.0, 2.0, 2.5))
    sitk.WriteImage(img, str(empty))
    assert main(["plan", str(empty), "--out", str(tmp_path / "p2"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no trachea found" in err and "--seed-point X Y Z" in err
    assert not (tmp_path / "p2").exists()
