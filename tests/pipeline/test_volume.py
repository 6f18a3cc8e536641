"""CT loaders: DICOM folders and zips, NIfTI/NRRD/MHA, and every refusal."""

from __future__ import annotations

import io
import os
import shutil
import stat
import struct
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from hypothesis import given, settings
from hypothesis import strategies as st
from pydicom.pixels import get_decoder

from app.pipeline._safe_zip import extract_zip_safely
from app.pipeline.volume import CTLoadError, load_ct
from tests.pipeline.dicom_factory import (
    SeriesGeometry,
    SeriesUids,
    make_bogus_jpeg2000,
    oblique_iop,
    random_stored,
    write_enhanced,
    write_series,
)
from tests.pipeline.dicom_factory import random_series as _series

GEOM = SeriesGeometry()


def _zip_folder(folder: Path, zpath: Path, sub: str = "study/series1/") -> Path:
    with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(sub, "")
        for f in sorted(folder.iterdir()):
            z.write(f, sub + f.name)
    return zpath


# --- DICOM: loading -------------------------------------------------------------------------


def test_series_loads_bit_exact_ordered_by_position(tmp_path: Path) -> None:
    stored, paths = _series(tmp_path / "s")
    vol = load_ct(tmp_path / "s")
    assert vol.shape == GEOM.shape
    assert vol.hu.dtype == np.int16
    np.testing.assert_array_equal(vol.hu, stored.astype(np.int32) - 1024)
    np.testing.assert_allclose(vol.ct_T_ijk, GEOM.ct_T_ijk(), atol=1e-9)
    np.testing.assert_allclose(vol.spacing_mm, [0.5, 0.75, 2.5])
    # file names and InstanceNumbers disagree with geometry, so passing means k follows IPP
    assert [p.name for p in paths] != sorted(p.name for p in paths)
    numbers = [int(pydicom.dcmread(p, stop_before_pixels=True).InstanceNumber) for p in paths]
    assert numbers != sorted(numbers)
    info = vol.info
    assert (info.source_format, info.modality, info.n_files) == ("dicom", "CT", 8)
    assert info.source_path == str(tmp_path / "s")
    assert info.patient_name == "Test^Phantom" and info.patient_id == "SYN001"
    assert info.study_date == "20240102" and info.manufacturer == "SynthCo"
    assert info.convolution_kernel == "B30f\\LUNG"
    assert info.slice_thickness_mm == 2.5
    assert info.series_instance_uid and info.frame_of_reference_uid and info.study_instance_uid
    assert info.notes == ()


def test_oblique_orientation_gives_ct_T_ijk_from_iop_ipp(tmp_path: Path) -> None:
    geom = SeriesGeometry(iop=oblique_iop(25.0, 15.0), origin=(12.5, -40.0, 100.0))
    _series(tmp_path, geom)
    vol = load_ct(tmp_path)
    np.testing.assert_allclose(vol.ct_T_ijk, geom.ct_T_ijk(), atol=1e-6)
    corners = vol.ijk_to_ct([[0, 0, k] for k in range(geom.shape[2])])
    np.testing.assert_allclose(corners, geom.positions(), atol=1e-6)


def test_signed_pixels_and_fractional_rescale_give_float32(tmp_path: Path) -> None:
    stored = random_stored(GEOM.shape, seed=3, signed=True)
    write_series(tmp_path, stored, GEOM, rescale=(0.5, -10.25))
    vol = load_ct(tmp_path)
    assert vol.hu.dtype == np.float32
    np.testing.assert_array_equal(vol.hu, stored.astype(np.float64) * 0.5 - 10.25)


def test_per_slice_rescale_is_applied(tmp_path: Path) -> None:
    stored = random_stored(GEOM.shape, seed=4)

    def intercept(k: int, ds: pydicom.Dataset) -> None:
        ds.RescaleIntercept = -1000 - k

    write_series(tmp_path, stored, GEOM, tweak=intercept)
    vol = load_ct(tmp_path)
    assert vol.hu.dtype == np.int16
    expected = stored.astype(np.int32) - 1000 - np.arange(GEOM.shape[2])
    np.testing.assert_array_equal(vol.hu, expected)


def test_nested_folders_and_non_dicom_files(tmp_path: Path) -> None:
    stored, _ = _series(tmp_path / "a" / "b")
    (tmp_path / "README.txt").write_text("not dicom\n")
    (tmp_path / "a" / "notes.bin").write_bytes(b"\x08\x00 junk that is not a data set" * 3)
    vol = load_ct(tmp_path)
    np.testing.assert_array_equal(vol.hu, stored.astype(np.int32) - 1024)
    assert any("ignored 2" in n for n in vol.info.notes)


def test_preamble_less_files_are_read(tmp_path: Path) -> None:
    stored, paths = _series(tmp_path)
    for p in paths[:3]:  # old-style files: no preamble, no DICM, no file meta
        ds = pydicom.dcmread(p)
        ds.preamble = None
        del ds.file_meta
        ds.save_as(p, implicit_vr=True, little_endian=True, enforce_file_format=False)
    assert paths[0].read_bytes()[128:132] != b"DICM"
    vol = load_ct(tmp_path)
    np.testing.assert_array_equal(vol.hu, stored.astype(np.int32) - 1024)


def test_two_series_default_most_slices_with_note_and_by_uid(tmp_path: Path) -> None:
    small = SeriesGeometry(shape=(16, 12, 6))
    study = SeriesUids()
    big_uids, small_uids = SeriesUids(study=study.study), SeriesUids(study=study.study)
    big, _ = _series(tmp_path, prefix="A", uids=big_uids, description="big")
    little, _ = _series(tmp_path, small, seed=1, prefix="B", uids=small_uids, description="sm")
    vol = load_ct(tmp_path)
    assert vol.info.series_instance_uid == big_uids.series
    assert vol.shape == (16, 12, 8)
    (note,) = vol.info.notes
    assert big_uids.series in note and "among 2 series" in note and "8 slices" in note
    assert small_uids.series in note and "6 slices" in note and "'sm'" in note
    chosen = load_ct(tmp_path, series_uid=small_uids.series)
    np.testing.assert_array_equal(chosen.hu, little.astype(np.int32) - 1024)
    with pytest.raises(CTLoadError, match=r"series 1\.2\.3 not found; available: .*8 slices"):
        load_ct(tmp_path, series_uid="1.2.3")


# --- DICOM: refusals ------------------------------------------------------------------------


def test_non_ct_modality_refused(tmp_path: Path) -> None:
    _series(tmp_path, modality="MR")
    with pytest.raises(CTLoadError, match="non-CT modality MR"):
        load_ct(tmp_path)


def test_given_uid_of_non_ct_series_refused(tmp_path: Path) -> None:
    uids = SeriesUids()
    _series(tmp_path, prefix="A")
    _series(tmp_path, prefix="B", modality="PT", uids=uids)
    with pytest.raises(CTLoadError, match="non-CT modality PT"):
        load_ct(tmp_path, series_uid=uids.series)


def test_missing_slices_refused_naming_neighbours(tmp_path: Path) -> None:
    pos = np.delete(SeriesGeometry(shape=(16, 12, 9)).positions(), 4, axis=0)
    _, paths = _series(tmp_path, positions=pos)
    with pytest.raises(CTLoadError, match=r"missing slices: a gap of 5\.000 mm") as err:
        load_ct(tmp_path)
    assert err.value.files == (str(paths[3]), str(paths[4]))
    assert paths[3].name in str(err.value) and paths[4].name in str(err.value)


def test_non_uniform_spacing_refused(tmp_path: Path) -> None:
    pos = GEOM.positions()
    pos[5:, 2] += 0.3  # one step of 2.8 mm among 2.5 mm steps
    _series(tmp_path, positions=pos)
    with pytest.raises(CTLoadError, match=r"non-uniform slice spacing: steps range from 2\.5"):
        load_ct(tmp_path)


def test_inconsistent_orientation_refused(tmp_path: Path) -> None:
    def rotate(k: int, ds: pydicom.Dataset) -> None:
        if k == 3:
            ds.ImageOrientationPatient = list(oblique_iop(1.0, 0.0))

    _, paths = _series(tmp_path, tweak=rotate)
    with pytest.raises(CTLoadError, match="inconsistent orientation") as err:
        load_ct(tmp_path)
    assert paths[3].name in str(err.value)


def test_inconsistent_pixel_spacing_refused(tmp_path: Path) -> None:
    def spacing(k: int, ds: pydicom.Dataset) -> None:
        if k == 2:
            ds.PixelSpacing = [0.75, 0.6]

    _series(tmp_path, tweak=spacing)
    with pytest.raises(CTLoadError, match="inconsistent PixelSpacing"):
        load_ct(tmp_path)


def _linear_series(folder: Path, geom: SeriesGeometry, pos: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """A series whose HU are a linear function of LPS position (rounded), at slice positions
    ``pos``; returns (the function's gradient and offset as one (4,) vector, the sheared
    ct_T_ijk the slices lie on)."""
    grid = geom.ct_T_ijk()
    grid[:3, 2] = (pos[-1] - pos[0]) / (len(pos) - 1)
    grid[:3, 3] = pos[0]
    coef = np.array([10.0, 20.0, 5.0, 1700.0])  # HU per mm of x, y, z, and at LPS 0
    ijk = np.stack(np.meshgrid(*map(np.arange, geom.shape), indexing="ij"), -1).reshape(-1, 3)
    lps = ijk @ grid[:3, :3].T + grid[:3, 3]
    stored = np.rint(lps @ coef[:3] + coef[3] + 1024).reshape(geom.shape)
    assert stored.min() > 0 and (stored - 1024).min() < -500
    write_series(folder, stored.astype(np.uint16), geom, positions=pos)
    return coef, grid


@pytest.mark.parametrize("how", ["positions sheared", "planes tilted"])
def test_a_gantry_tilted_series_is_resampled_onto_its_planes(tmp_path: Path, how: str) -> None:
    tilt = np.radians(12.0)
    k = np.arange(GEOM.shape[2])[:, None]
    if how == "positions sheared":  # axial planes, positions stepping along y as well as z
        geom = GEOM
        pos = np.asarray(GEOM.origin) + k * 2.5 * np.array([0.0, np.sin(tilt), np.cos(tilt)])
    else:  # planes tilted about x, positions stepping along the table (z)
        geom = SeriesGeometry(iop=(1.0, 0.0, 0.0, 0.0, np.cos(tilt), np.sin(tilt)))
        pos = np.asarray(GEOM.origin) + k * np.array([0.0, 0.0, 2.5])
    coef, sheared = _linear_series(tmp_path, geom, pos)
    vol = load_ct(tmp_path)
    m = vol.ct_T_ijk[:3, :3]
    gram = m.T @ m
    np.testing.assert_allclose(gram - np.diag(np.diag(gram)), 0.0, atol=1e-9)  # orthogonal
    np.testing.assert_allclose(vol.spacing_mm, [0.5, 0.75, 2.5 * np.cos(tilt)], atol=1e-9)
    np.testing.assert_allclose(vol.ct_T_ijk[:3, :2], sheared[:3, :2], atol=1e-12)  # same planes
    assert vol.shape[2] == GEOM.shape[2] and vol.shape[0] == GEOM.shape[0]
    assert vol.shape[1] == GEOM.shape[1] + 5  # 7 steps of 0.69 px, rounded up: nothing lost
    assert any("gantry tilt of 12.00 degrees" in n for n in vol.info.notes)
    # every voxel a slice covers holds the function at its position; the rest is the minimum
    ijk = np.stack(np.meshgrid(*map(np.arange, vol.shape), indexing="ij"), -1).reshape(-1, 3)
    lps = ijk @ m.T + vol.ct_T_ijk[:3, 3]
    src = (lps - sheared[:3, 3]) @ np.linalg.inv(sheared[:3, :3]).T
    covered = np.all((src > -1e-6) & (src < np.array(GEOM.shape) - 1 + 1e-6), axis=1)
    hu = np.asarray(vol.hu)[tuple(ijk.T)].astype(np.float64)
    ni, nj, nk = GEOM.shape
    assert covered.sum() >= ni * (nj - 1) * nk  # each slice's whole extent, but for rounding
    err = np.abs(hu - (lps @ coef[:3] + coef[3]))
    inner = np.all((src > 2) & (src < np.array(GEOM.shape) - 3), axis=1)
    np.testing.assert_array_less(err[covered], 2.0)  # the spline bends a little at the edges
    np.testing.assert_array_less(err[covered & inner], 1.0)  # rounding of input and output
    assert np.all(hu[~covered] == hu.min())


def test_a_tilt_beyond_what_gantries_do_is_refused(tmp_path: Path) -> None:
    tilt = np.radians(40.0)
    k = np.arange(GEOM.shape[2])[:, None]
    pos = np.asarray(GEOM.origin) + k * 2.5 * np.array([0.0, np.sin(tilt), np.cos(tilt)])
    _series(tmp_path, positions=pos)
    with pytest.raises(CTLoadError, match=r"40\.00 degrees off the slice normal.*broken"):
        load_ct(tmp_path)


def test_tilted_positions_off_one_line_are_refused(tmp_path: Path) -> None:
    tilt = np.radians(12.0)
    k = np.arange(GEOM.shape[2])[:, None]
    pos = np.asarray(GEOM.origin) + k * 2.5 * np.array([0.0, np.sin(tilt), np.cos(tilt)])
    pos[3, 0] += 1.0  # one slice 1 mm to the side
    _, paths = _series(tmp_path, positions=pos)
    with pytest.raises(CTLoadError, match=rf"off one line: {paths[3].name} lies 0\.8\d+ mm"):
        load_ct(tmp_path)


def test_one_slice_off_the_line_in_an_untilted_series_is_refused(tmp_path: Path) -> None:
    pos = GEOM.positions()
    pos[3, 1] += 0.5  # one slice shifted within its plane
    _, paths = _series(tmp_path, positions=pos)
    with pytest.raises(CTLoadError, match=rf"off one line: {paths[3].name} lies 0\.4\d+ mm"):
        load_ct(tmp_path)


def test_a_tilted_series_with_positions_rounded_to_a_tenth_loads(tmp_path: Path) -> None:
    """Positions written with 0.1 mm precision (as many scanners do) on thin slices: the
    rounding is no reason to refuse, and the fitted tilt is the true one."""
    tilt = np.radians(20.0)
    geom = SeriesGeometry(shape=(16, 12, 24))
    k = np.arange(geom.shape[2])[:, None]
    pos = np.round(np.asarray(geom.origin) + k * 0.625 / np.cos(tilt)
                   * np.array([0.0, np.sin(tilt), np.cos(tilt)]), 1)
    _series(tmp_path, geom=geom, positions=pos)
    vol = load_ct(tmp_path)
    assert [n for n in vol.info.notes if "tilt" in n] == [
        "gantry tilt of 19.92 degrees: each slice shifted within its plane onto an orthogonal "
        "grid (cubic interpolation)"]  # 19.92: the rounded positions' own tilt
    np.testing.assert_allclose(vol.spacing_mm[2], 0.625, atol=0.005)


def test_a_gantry_tilt_tag_the_positions_do_not_show_is_noted(tmp_path: Path) -> None:
    def tag(k: int, ds: pydicom.Dataset) -> None:
        ds.GantryDetectorTilt = 7.5

    stored, _ = _series(tmp_path / "tagged", tweak=tag)
    vol = load_ct(tmp_path / "tagged")
    np.testing.assert_array_equal(vol.hu, stored.astype(np.int32) - 1024)
    np.testing.assert_allclose(vol.ct_T_ijk, GEOM.ct_T_ijk(), atol=1e-9)
    assert any("GantryDetectorTilt says 7.5 degrees" in n for n in vol.info.notes)


def test_a_malformed_gantry_tilt_tag_is_noted_and_ignored(tmp_path: Path) -> None:
    def tag(k: int, ds: pydicom.Dataset) -> None:
        ds.GantryDetectorTilt = [1.5, 2.5]  # two values where one belongs

    _series(tmp_path, tweak=tag)
    vol = load_ct(tmp_path)
    assert any("GantryDetectorTilt is not one number" in n for n in vol.info.notes)


def test_undecodable_compressed_transfer_syntax_refused(tmp_path: Path) -> None:
    def j2k(k: int, ds: pydicom.Dataset) -> None:
        if k == 0:
            make_bogus_jpeg2000(ds)

    _, paths = _series(tmp_path, tweak=j2k)
    if get_decoder(pydicom.uid.JPEG2000Lossless).is_available:  # a broken slice: corrupt
        with pytest.raises(CTLoadError, match="1 corrupt or truncated") as err:
            load_ct(tmp_path)
        assert err.value.files == (str(paths[0]),)
        assert "pip install" not in str(err.value)
        return
    pattern = (
        r"cannot decode pixel data in transfer syntax JPEG 2000 Image Compression \(Lossless "
        r"Only\) \(1\.2\.840\.10008\.1\.2\.4\.90\).*pip install pylibjpeg pylibjpeg-openjpeg"
    )
    with pytest.raises(CTLoadError, match=pattern) as err:
        load_ct(tmp_path)
    assert err.value.path == str(paths[0])


def test_corrupt_and_truncated_files_all_listed(tmp_path: Path) -> None:
    _, paths = _series(tmp_path)
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[:-100])  # pixel data cut short
    paths[4].write_bytes(data[:600])  # cut right after the header
    paths[6].write_bytes(b"\0" * 128 + b"DICM" + b"\xff" * 64)  # magic, garbage
    short = pydicom.dcmread(paths[2])
    short.PixelData = short.PixelData[:100]  # well-formed element, too few bytes
    short.save_as(paths[2])
    with pytest.raises(CTLoadError, match="4 corrupt or truncated DICOM files") as err:
        load_ct(tmp_path)
    assert set(err.value.files) == {str(paths[i]) for i in (1, 2, 4, 6)}
    for i in (1, 2, 4, 6):
        assert paths[i].name in str(err.value)


def test_unknown_transfer_syntax_listed_as_corrupt(tmp_path: Path) -> None:
    _, paths = _series(tmp_path)
    ds = pydicom.dcmread(paths[3])
    ds.file_meta.TransferSyntaxUID = "1.2.3.4"  # its UID properties raise a bare ValueError
    ds.save_as(paths[3], enforce_file_format=False)
    with pytest.raises(CTLoadError, match="1 corrupt.*1.2.3.4 is not a known transfer") as err:
        load_ct(tmp_path)
    assert err.value.files == (str(paths[3]),)


def test_ct_file_cut_before_rows_refused_not_dropped(tmp_path: Path) -> None:
    _, paths = _series(tmp_path)  # paths are in geometric order: cut the last slice
    data = paths[-1].read_bytes()
    paths[-1].write_bytes(data[: data.index(b"\x28\x00\x10\x00US")])  # ends before Rows
    with pytest.raises(CTLoadError, match="CT image without Rows") as err:
        load_ct(tmp_path)  # was: silently loaded 7 of 8 slices
    assert err.value.files == (str(paths[-1]),)


def _set_raw(path: Path, keyword: str, value: bytes) -> None:
    """Store ``value`` as the raw bytes of ``keyword``, bypassing pydicom's validation."""
    ds = pydicom.dcmread(path)
    tag = pydicom.tag.Tag(keyword)
    vr = pydicom.datadict.dictionary_VR(tag)
    ds[tag] = pydicom.dataelem.RawDataElement(tag, vr, len(value), value, 0, False, True)
    ds.save_as(path)


@pytest.mark.filterwarnings("ignore:Invalid value for VR")
@pytest.mark.parametrize(
    ("keyword", "value"),
    [
        ("RescaleSlope", b"abc "),
        ("RescaleSlope", b"1\\2 "),
        ("RescaleIntercept", b"nan "),
        ("NumberOfFrames", b"x "),
    ],
)
def test_malformed_numeric_attribute_is_ctloaderror(tmp_path: Path, keyword, value) -> None:
    _, paths = _series(tmp_path)
    _set_raw(paths[2], keyword, value)
    with pytest.raises(CTLoadError, match=f"malformed {keyword}") as err:  # not a bare
        load_ct(tmp_path)  # ValueError / TypeError
    assert err.value.path == str(paths[2])


def test_huge_integral_rescale_gives_float32_not_overflow(tmp_path: Path) -> None:
    stored = random_stored(GEOM.shape, seed=5, signed=True)  # negative: air for the air check
    write_series(tmp_path, stored, GEOM, rescale=(1e30, 0.0))  # was: OverflowError
    vol = load_ct(tmp_path)
    assert vol.hu.dtype == np.float32
    np.testing.assert_allclose(vol.hu, stored.astype(np.float64) * 1e30, rtol=1e-6)


def test_empty_folder_refused(tmp_path: Path) -> None:
    (tmp_path / "README").write_text("hello")
    with pytest.raises(CTLoadError, match="no DICOM files found"):
        load_ct(tmp_path)


def test_single_slice_refused(tmp_path: Path) -> None:
    _series(tmp_path, SeriesGeometry(shape=(16, 12, 1)))
    with pytest.raises(CTLoadError, match="only a single slice"):
        load_ct(tmp_path)


def test_single_dicom_file_path_refused(tmp_path: Path) -> None:
    _, paths = _series(tmp_path)
    with pytest.raises(CTLoadError, match="single slice.*load its folder"):
        load_ct(paths[0])


def test_duplicate_positions_refused_naming_both(tmp_path: Path) -> None:
    pos = GEOM.positions()
    pos[6] = pos[5]
    _, paths = _series(tmp_path, positions=pos)
    with pytest.raises(CTLoadError, match="duplicate slice position") as err:
        load_ct(tmp_path)
    assert set(err.value.files) == {str(paths[5]), str(paths[6])}


def test_an_enhanced_ct_loads_like_its_single_frame_series(tmp_path: Path) -> None:
    """The same stack as one multi-frame file (frames out of order) and as single-frame
    slices: the same HU, bit for bit, and the same grid."""
    stored, _ = _series(tmp_path / "slices")
    order = np.random.default_rng(3).permutation(GEOM.shape[2])
    write_enhanced(tmp_path / "enhanced" / "ct.dcm", stored, GEOM, order=order)
    a, b = load_ct(tmp_path / "slices"), load_ct(tmp_path / "enhanced")
    np.testing.assert_array_equal(b.hu, a.hu)
    assert b.hu.dtype == a.hu.dtype == np.int16
    np.testing.assert_allclose(b.ct_T_ijk, a.ct_T_ijk, atol=1e-9)
    assert any("Enhanced CT: the 8 frames of 1 multi-frame" in n for n in b.info.notes)
    assert b.info.n_files == 1 and a.info.n_files == GEOM.shape[2]
    assert b.info.convolution_kernel == a.info.convolution_kernel  # from its functional group


def test_an_enhanced_series_is_counted_by_its_frames_when_choosing(tmp_path: Path) -> None:
    """One Enhanced CT file of 8 frames beats a 3-slice derived series beside it."""
    write_enhanced(tmp_path / "enhanced.dcm", random_stored(GEOM.shape), GEOM)

    def derived(k: int, ds: pydicom.Dataset) -> None:
        ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]

    few = SeriesGeometry(shape=(16, 12, 3))
    _series(tmp_path / "derived", geom=few, tweak=derived)
    vol = load_ct(tmp_path)
    assert vol.shape == GEOM.shape
    assert any("chose CT series" in n and "8 slices" in n for n in vol.info.notes)


def test_a_localizer_frame_is_dropped_like_a_localizer_slice(tmp_path: Path) -> None:
    def last_is_localizer(ds: pydicom.Dataset) -> None:
        for i, item in enumerate(ds.PerFrameFunctionalGroupsSequence):
            item.CTImageFrameTypeSequence = [pydicom.Dataset()]
            item.CTImageFrameTypeSequence[0].FrameType = (
                ["ORIGINAL", "PRIMARY", "LOCALIZER", "NONE"] if i == 7
                else ["ORIGINAL", "PRIMARY", "AXIAL", "NONE"])

    write_enhanced(tmp_path / "ct.dcm", random_stored(GEOM.shape), GEOM,
                   tweak=last_is_localizer)
    vol = load_ct(tmp_path)
    assert vol.shape == (16, 12, 7)
    assert any("dropped 1 image" in n and "LOCALIZER" in n and "ct.dcm[frame 8]" in n
               for n in vol.info.notes)


def test_an_enhanced_file_that_fails_to_decode_is_listed_once(tmp_path: Path,
                                                             monkeypatch) -> None:
    write_enhanced(tmp_path / "ct.dcm", random_stored(GEOM.shape), GEOM)

    def broken(self):
        raise ValueError("pixel data damaged")

    monkeypatch.setattr(pydicom.Dataset, "pixel_array", property(broken))
    with pytest.raises(CTLoadError, match=r"1 corrupt or truncated DICOM file.*ct\.dcm: "
                                          r"ValueError: pixel data damaged") as err:
        load_ct(tmp_path)
    assert err.value.files == (str(tmp_path / "ct.dcm"),)


def test_an_enhanced_file_of_two_time_points_says_so(tmp_path: Path) -> None:
    """Two phases in one file: every position twice (frames 1-4 and 5-8 of a 4-slice stack)."""
    def second_phase(ds: pydicom.Dataset) -> None:
        per = ds.PerFrameFunctionalGroupsSequence
        for i in range(4, 8):  # frames 5-8 at the positions of frames 1-4
            first = per[i - 4].PlanePositionSequence[0].ImagePositionPatient
            per[i].PlanePositionSequence[0].ImagePositionPatient = list(first)

    write_enhanced(tmp_path / "ct.dcm", random_stored((16, 12, 8)),
                   SeriesGeometry(shape=(16, 12, 8)), tweak=second_phase)
    with pytest.raises(CTLoadError, match="duplicate slice position.*several time points"):
        load_ct(tmp_path)


def test_an_enhanced_file_without_rows_is_refused_as_corrupt(tmp_path: Path) -> None:
    def no_rows(ds: pydicom.Dataset) -> None:
        del ds.Rows

    write_enhanced(tmp_path / "ct.dcm", random_stored(GEOM.shape), GEOM, tweak=no_rows)
    with pytest.raises(CTLoadError, match="CT image without Rows"):
        load_ct(tmp_path)


def test_an_enhanced_ct_without_per_frame_positions_is_refused(tmp_path: Path) -> None:
    def drop_one(ds: pydicom.Dataset) -> None:
        del ds.PerFrameFunctionalGroupsSequence[-1]

    write_enhanced(tmp_path / "ct.dcm", random_stored(GEOM.shape), GEOM, tweak=drop_one)
    with pytest.raises(CTLoadError, match="8 frames but 7 per-frame functional groups"):
        load_ct(tmp_path)


def test_an_enhanced_ct_frame_without_a_position_is_named(tmp_path: Path) -> None:
    def no_position(ds: pydicom.Dataset) -> None:
        del ds.PerFrameFunctionalGroupsSequence[4].PlanePositionSequence

    write_enhanced(tmp_path / "ct.dcm", random_stored(GEOM.shape), GEOM, tweak=no_position)
    with pytest.raises(CTLoadError, match=r"ct.dcm\[frame 5\].*ImagePositionPatient"):
        load_ct(tmp_path)


def test_enhanced_ct_frames_keep_the_series_rules(tmp_path: Path) -> None:
    """A missing frame is a gap, as a missing slice is."""
    order = [k for k in range(GEOM.shape[2]) if k != 4]
    write_enhanced(tmp_path / "ct.dcm", random_stored(GEOM.shape), GEOM, order=order)
    with pytest.raises(CTLoadError, match=r"missing slices: a gap of 5\.000 mm between "
                                          r"ct.dcm\[frame \d\] and ct.dcm\[frame \d\]"):
        load_ct(tmp_path)


# --- zip ------------------------------------------------------------------------------------


def test_zip_loads_like_the_folder(tmp_path: Path) -> None:
    stored, _ = _series(tmp_path / "s")
    zpath = _zip_folder(tmp_path / "s", tmp_path / "ct.zip")
    folder, zipped = load_ct(tmp_path / "s"), load_ct(zpath)
    np.testing.assert_array_equal(zipped.hu, folder.hu)
    np.testing.assert_array_equal(zipped.ct_T_ijk, folder.ct_T_ijk)
    assert zipped.info.source_format == "dicom-zip"
    assert zipped.info.source_path == str(zpath)


@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("../evil.dcm", "escapes the extraction folder"),
        ("a/../../evil.dcm", "escapes the extraction folder"),
        ("..\\evil.dcm", "escapes the extraction folder"),
        ("/etc/evil.dcm", "absolute path"),
        ("C:/evil.dcm", "absolute path"),
    ],
)
def test_zip_escaping_member_refused(tmp_path: Path, name: str, problem: str) -> None:
    zpath = tmp_path / "bad.zip"
    with zipfile.ZipFile(zpath, "w") as z:
        z.writestr("ok.txt", "fine")
        z.writestr(zipfile.ZipInfo(name), "gotcha")
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(CTLoadError, match=problem):
        extract_zip_safely(zpath, out)
    assert not (tmp_path / "evil.dcm").exists()
    assert list(out.iterdir()) == []  # refused before anything was written
    with pytest.raises(CTLoadError, match=problem):
        load_ct(zpath)


def test_zip_inner_dotdot_that_stays_inside_is_fine(tmp_path: Path) -> None:
    zpath = tmp_path / "ok.zip"
    with zipfile.ZipFile(zpath, "w") as z:
        z.writestr("a/../b/c.txt", "x")
    out = tmp_path / "out"
    out.mkdir()
    extract_zip_safely(zpath, out)
    assert (out / "b" / "c.txt").read_text() == "x"


def test_zip_symlink_member_refused(tmp_path: Path) -> None:
    info = zipfile.ZipInfo("link")
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    zpath = tmp_path / "link.zip"
    with zipfile.ZipFile(zpath, "w") as z:
        z.writestr(info, "/etc/passwd")
    with pytest.raises(CTLoadError, match="is a symbolic link"):
        load_ct(zpath)


def test_zip_too_many_files_refused(tmp_path: Path) -> None:
    zpath = tmp_path / "many.zip"
    with zipfile.ZipFile(zpath, "w") as z:
        for i in range(6):
            z.writestr(f"f{i}", "x")
    with pytest.raises(CTLoadError, match="6 members, more than the limit of 5"):
        extract_zip_safely(zpath, tmp_path, max_files=5)


def test_zip_size_limit_refused(tmp_path: Path) -> None:
    zpath = tmp_path / "big.zip"
    with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("zeros.bin", b"\0" * 10_000)
    with pytest.raises(CTLoadError, match="declares 10000 uncompressed bytes"):
        extract_zip_safely(zpath, tmp_path, max_total_bytes=5_000)
    extract_zip_safely(zpath, tmp_path, max_total_bytes=10_000)


def _patched_zip(payload: bytes, offset: int, fmt: str, value: int) -> bytes:
    """A one-member deflated zip with a field of its central directory entry overwritten."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("m.bin", payload)
    data = bytearray(buf.getvalue())
    cd = data.find(b"PK\x01\x02")
    struct.pack_into(fmt, data, cd + offset, value)
    return bytes(data)


def test_zip_lying_size_header_refused(tmp_path: Path) -> None:
    zpath = tmp_path / "liar.zip"
    zpath.write_bytes(_patched_zip(b"\0" * 50_000, 24, "<I", 10))  # declares 10 bytes
    with pytest.raises(CTLoadError, match="corrupt zip|more than the limit"):
        extract_zip_safely(zpath, tmp_path, max_total_bytes=1_000)


def test_zip_encrypted_member_refused(tmp_path: Path) -> None:
    zpath = tmp_path / "enc.zip"
    zpath.write_bytes(_patched_zip(b"secret", 8, "<H", 0x1))  # general purpose flag bit 0
    with pytest.raises(CTLoadError, match="is encrypted"):
        load_ct(zpath)


def test_zip_bytes_counted_while_streaming(tmp_path: Path, monkeypatch) -> None:
    zpath = tmp_path / "small.zip"
    with zipfile.ZipFile(zpath, "w") as z:
        z.writestr("a.bin", b"\0" * 100)
    # a reader that yields far more than the header declares (zipfile itself would catch this
    # by CRC; the counter must not depend on that)
    monkeypatch.setattr(zipfile.ZipFile, "open", lambda *a, **k: io.BytesIO(b"\0" * 50_000))
    with pytest.raises(CTLoadError, match="expands to more than the limit of 1000 bytes"):
        extract_zip_safely(zpath, tmp_path, max_total_bytes=1_000)


def test_zip_temporary_folder_removed(tmp_path: Path, monkeypatch) -> None:
    _series(tmp_path / "s")
    good = _zip_folder(tmp_path / "s", tmp_path / "ct.zip")
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("IM1.dcm", "not dicom")
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    load_ct(str(good))
    with pytest.raises(CTLoadError, match="no DICOM files found"):
        load_ct(bad)
    assert list(scratch.iterdir()) == []


def test_not_a_zip_refused(tmp_path: Path) -> None:
    zpath = tmp_path / "fake.zip"
    zpath.write_text("this is not a zip archive")
    with pytest.raises(CTLoadError, match="not a zip file or a corrupt zip"):
        load_ct(zpath)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.sampled_from(["..", ".", "a", "b", "", "\\", "/"]), max_size=8))
def test_zip_member_names_never_escape(tmp_path_factory, parts: list[str]) -> None:
    from app.pipeline._safe_zip import _member_target

    dest = Path(os.path.realpath(tmp_path_factory.getbasetemp()))
    name = "/".join(parts) + "x"
    try:
        target = _member_target(Path("z.zip"), dest, name)
    except CTLoadError:
        return
    assert target == dest or dest in target.parents


# --- image files ----------------------------------------------------------------------------


def _rotation(ax: float, ay: float, az: float) -> np.ndarray:
    return sitk.Euler3DTransform(
        (0, 0, 0), np.radians(ax), np.radians(ay), np.radians(az)
    ).GetMatrix()


@pytest.mark.parametrize(
    ("suffix", "fmt"),
    [
        (".nii.gz", "nifti"),
        (".nii", "nifti"),
        (".mha", "mha"),
        (".mhd", "mha"),
        (".nrrd", "nrrd"),
        (".nhdr", "nrrd"),
    ],
)
@pytest.mark.parametrize("dtype", [np.int16, np.float32])
def test_image_file_round_trip(tmp_path: Path, suffix: str, fmt: str, dtype) -> None:
    rng = np.random.default_rng(7)
    hu = rng.integers(-1024, 2000, size=(10, 9, 7)).astype(dtype)
    if dtype is np.float32:
        hu = hu + np.float32(0.25)
    image = sitk.GetImageFromArray(hu.transpose(2, 1, 0))  # ITK wants [k, j, i]
    image.SetSpacing((0.75, 0.5, 2.0))
    image.SetOrigin((-120.25, 30.5, -8.0))
    image.SetDirection(_rotation(10.0, -20.0, 35.0))
    sitk.WriteImage(image, str(tmp_path / f"ct{suffix}"))
    vol = load_ct(tmp_path / f"ct{suffix}")
    assert vol.hu.dtype == dtype and vol.info.source_format == fmt
    np.testing.assert_array_equal(vol.hu, hu)
    expected = np.eye(4)
    expected[:3, :3] = np.array(image.GetDirection()).reshape(3, 3) @ np.diag([0.75, 0.5, 2.0])
    expected[:3, 3] = image.GetOrigin()
    np.testing.assert_allclose(vol.ct_T_ijk, expected, atol=1e-6)


def test_image_integer_types_fitting_int16_become_int16(tmp_path: Path) -> None:
    values = np.arange(2 * 3 * 4, dtype=np.int32).reshape(2, 3, 4) - 1024
    sitk.WriteImage(sitk.GetImageFromArray(values), str(tmp_path / "i32.mha"))
    assert load_ct(tmp_path / "i32.mha").hu.dtype == np.int16
    values = np.full((2, 3, 4), 40000, dtype=np.int32)
    values[0, 0, 0] = -1000
    sitk.WriteImage(sitk.GetImageFromArray(values), str(tmp_path / "big.mha"))
    assert load_ct(tmp_path / "big.mha").hu.dtype == np.float32


def test_image_without_air_is_refused_as_not_hu(tmp_path: Path) -> None:
    # a label map (values 0..3) has no voxel near air's -1000 HU: not a CT in HU
    labels = np.zeros((6, 5, 4), dtype=np.uint8)
    labels[1:3, 1:3, 1:3] = 3
    sitk.WriteImage(sitk.GetImageFromArray(labels), str(tmp_path / "labels.nrrd"))
    with pytest.raises(CTLoadError, match=r"no voxel below -500 HU \(lowest 0\).*label map"):
        load_ct(tmp_path / "labels.nrrd")


def test_image_2d_and_4d_refused(tmp_path: Path) -> None:
    sitk.WriteImage(sitk.Image(8, 8, sitk.sitkInt16), str(tmp_path / "flat.nrrd"))
    with pytest.raises(CTLoadError, match="image is 2-D"):
        load_ct(tmp_path / "flat.nrrd")
    sitk.WriteImage(sitk.Image([4, 4, 4, 3], sitk.sitkInt16), str(tmp_path / "time.nii.gz"))
    with pytest.raises(CTLoadError, match="image is 4-D"):
        load_ct(tmp_path / "time.nii.gz")


def test_missing_path_unknown_extension_and_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(CTLoadError, match="no such file or folder"):
        load_ct(tmp_path / "nope")
    (tmp_path / "ct.png").write_bytes(b"x")
    with pytest.raises(CTLoadError, match="unsupported file type '.png'"):
        load_ct(tmp_path / "ct.png")
    (tmp_path / "bad.nrrd").write_text("garbage")
    with pytest.raises(CTLoadError, match="cannot read nrrd image"):
        load_ct(tmp_path / "bad.nrrd")


def _raw_nrrd(path: Path, space_line: str) -> None:
    """A tiny int16 NRRD written by hand, with ``space_line`` (or none when empty)."""
    hu = np.full((4, 3, 2), -1000, dtype="<i2")
    header = ["NRRD0004", "type: short", "dimension: 3", "sizes: 4 3 2", "endian: little",
              "encoding: raw"]
    if space_line:
        header.append(space_line)
        header.append("space directions: (1,0,0) (0,1,0) (0,0,2)")
        header.append("space origin: (0,0,0)")
    else:
        header.append("spacings: 1 1 2")
    path.write_bytes(("\n".join(header) + "\n\n").encode() + hu.tobytes(order="F"))


def test_nrrd_in_patient_space_loads(tmp_path: Path) -> None:
    _raw_nrrd(tmp_path / "ct.nrrd", "space: left-posterior-superior")
    vol = load_ct(tmp_path / "ct.nrrd")
    assert vol.shape == (4, 3, 2)
    np.testing.assert_allclose(np.diag(vol.ct_T_ijk)[:3], [1, 1, 2])


@pytest.mark.parametrize(
    ("space_line", "problem"),
    [("", "no 'space' field"), ("space: scanner-xyz", "'scanner-xyz', not an anatomical")],
)
def test_nrrd_without_patient_orientation_refused(tmp_path: Path, space_line, problem) -> None:
    _raw_nrrd(tmp_path / "ct.nrrd", space_line)
    with pytest.raises(CTLoadError, match=problem) as err:
        load_ct(tmp_path / "ct.nrrd")
    assert "left and right cannot be told apart" in str(err.value)


def test_analyze_style_nifti_refused(tmp_path: Path) -> None:
    image = sitk.GetImageFromArray(np.full((3, 4, 5), -1000, dtype=np.int16))
    sitk.WriteImage(image, str(tmp_path / "ct.nii"))
    assert load_ct(tmp_path / "ct.nii").shape == (5, 4, 3)  # ITK writes a qform: known
    raw = bytearray((tmp_path / "ct.nii").read_bytes())
    raw[252:256] = struct.pack("<hh", 0, 0)  # NIfTI-1 qform_code, sform_code: unknown
    (tmp_path / "ct.nii").write_bytes(bytes(raw))
    with pytest.raises(CTLoadError, match="qform_code and sform_code are both 0"):
        load_ct(tmp_path / "ct.nii")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_voxels_refused_with_count_and_place(tmp_path: Path, bad: float) -> None:
    hu = np.full((6, 5, 4), -1000.0, dtype=np.float32)  # [i, j, k]
    hu[2, 3, 1] = bad
    hu[4, 4, 3] = bad
    sitk.WriteImage(sitk.GetImageFromArray(hu.transpose(2, 1, 0)), str(tmp_path / "ct.mha"))
    with pytest.raises(CTLoadError, match=r"2 non-finite voxel\(s\).*\[i, j, k\] = \[2, 3, 1\]"):
        load_ct(tmp_path / "ct.mha")


def test_zip_refusal_names_the_member_not_the_temporary_folder(tmp_path: Path) -> None:
    _, paths = _series(tmp_path / "s")
    paths[3].unlink()  # a gap: refused naming its neighbours
    zpath = _zip_folder(tmp_path / "s", tmp_path / "ct.zip")
    with pytest.raises(CTLoadError, match="missing slice") as err:
        load_ct(zpath)
    text = str(err.value) + " ".join(err.value.files)
    assert f"{zpath}!study/series1/{paths[2].name}" in text
    assert "spreg-ct-zip-" not in text


# --- the real CT ----------------------------------------------------------------------------


def test_real_ct_dicom_and_nrrd_agree(shared_data: Path, tmp_path: Path) -> None:
    root = shared_data / "cip-ct64"
    dicom = load_ct(root / "ct-64Dicom")
    nrrd = load_ct(root / "ct-64.nrrd")
    assert dicom.shape == nrrd.shape == (64, 64, 79)
    assert dicom.hu.dtype == nrrd.hu.dtype == np.int16
    np.testing.assert_array_equal(dicom.hu, nrrd.hu)  # identical, slope 1 intercept 0
    # the DICOM positions are rounded to 0.001 mm, the NRRD keeps full precision
    np.testing.assert_allclose(dicom.ct_T_ijk, nrrd.ct_T_ijk, atol=1e-3)
    assert dicom.info.manufacturer == "GE Medical Systems" and dicom.info.n_files == 79
    assert (int(dicom.hu.min()), int(dicom.hu.max())) == (-1007, 1095)
    # the zip of the same folder loads identically
    shutil.make_archive(str(tmp_path / "ct64"), "zip", root, "ct-64Dicom")
    zipped = load_ct(tmp_path / "ct64.zip")
    np.testing.assert_array_equal(zipped.hu, dicom.hu)
