"""DICOM series loading: rescale, pixel data length, series choice, mixed content, decoding,
spacing (review fixes in :mod:`app.pipeline._dicom` and :mod:`app.pipeline._dicom_scan`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.encaps import encapsulate
from pydicom.uid import (
    MPEG2MPML,
    DeflatedExplicitVRLittleEndian,
    RLELossless,
    SecondaryCaptureImageStorage,
)

from app.pipeline._dicom_scan import starts_like_dicom
from app.pipeline.volume import CTLoadError, load_ct
from tests.pipeline.dicom_factory import SeriesGeometry, SeriesUids, random_stored, write_series
from tests.pipeline.dicom_factory import random_series as _series

GEOM = SeriesGeometry()


def _edit(path: Path, fn) -> None:
    ds = pydicom.dcmread(path)
    fn(ds)
    ds.save_as(path, enforce_file_format=False)


# --- 1. RescaleSlope / RescaleIntercept -----------------------------------------------------


@pytest.mark.parametrize("keyword", ["RescaleSlope", "RescaleIntercept"])
def test_rescale_absent_on_every_slice_refused(tmp_path: Path, keyword: str) -> None:
    _, paths = _series(tmp_path, tweak=lambda k, ds: delattr(ds, keyword))
    with pytest.raises(CTLoadError, match=f"{keyword} is missing or empty in every slice"):
        load_ct(tmp_path)  # was: silently 1 / 0 (HU off by 1024 for unsigned storage)


def test_rescale_empty_value_refused_naming_the_file(tmp_path: Path) -> None:
    def empty(k: int, ds: pydicom.Dataset) -> None:
        if k == 2:
            ds.RescaleIntercept = None  # present, zero length

    _, paths = _series(tmp_path, tweak=empty)
    with pytest.raises(CTLoadError, match="RescaleIntercept is missing or empty in 1 of 8") as e:
        load_ct(tmp_path)
    assert e.value.path == str(paths[2]) and e.value.files == (str(paths[2]),)


def test_rescale_on_some_slices_only_refused(tmp_path: Path) -> None:
    def drop(k: int, ds: pydicom.Dataset) -> None:
        if k in (5, 6):
            del ds.RescaleIntercept

    _, paths = _series(tmp_path, tweak=drop)
    with pytest.raises(CTLoadError, match=r"in 2 of 8 slices .* while the others carry it") as e:
        load_ct(tmp_path)
    assert set(e.value.files) == {str(paths[5]), str(paths[6])}


def test_rescale_slope_zero_refused(tmp_path: Path) -> None:
    def zero(k: int, ds: pydicom.Dataset) -> None:
        if k == 4:
            ds.RescaleSlope = 0

    _, paths = _series(tmp_path, tweak=zero)
    with pytest.raises(CTLoadError, match="RescaleSlope is 0") as err:
        load_ct(tmp_path)  # was: read as 1
    assert err.value.path == str(paths[4])


def test_dicom_without_air_refused_as_not_hu(tmp_path: Path) -> None:
    _series(tmp_path, rescale=(1.0, 0.0))  # stored 0..3000 as HU: no air anywhere
    with pytest.raises(CTLoadError, match=r"no voxel below -500 HU \(lowest 0\)"):
        load_ct(tmp_path)


# --- 2. pixel data length -------------------------------------------------------------------


def test_excess_native_pixel_data_refused(tmp_path: Path) -> None:
    def narrow(k: int, ds: pydicom.Dataset) -> None:
        if k == 1:
            ds.Columns = 15  # the data holds 16 columns: the image would be sheared

    _, paths = _series(tmp_path, tweak=narrow)
    with pytest.raises(CTLoadError, match=r"1 corrupt.*pixel data too long \(384 bytes") as e:
        load_ct(tmp_path)
    assert e.value.files == (str(paths[1]),)


def test_odd_length_pixel_data_with_one_pad_byte_loads(tmp_path: Path) -> None:
    geom = SeriesGeometry(shape=(5, 3, 4))  # 15 pixels of 8 bits: one pad byte

    def eight_bit(k: int, ds: pydicom.Dataset) -> None:
        ds.BitsAllocated = ds.BitsStored = 8
        ds.HighBit, ds.PixelRepresentation = 7, 0
        ds.PixelData = (stored[:, :, k].T % 256).astype(np.uint8).tobytes() + b"\0"

    stored = random_stored(geom.shape, seed=2)
    write_series(tmp_path, stored, geom, tweak=eight_bit)
    assert len(pydicom.dcmread(next(tmp_path.iterdir())).PixelData) == 16
    vol = load_ct(tmp_path)
    np.testing.assert_array_equal(vol.hu, (stored % 256).astype(np.int32) - 1024)


def test_pixel_length_warning_while_decoding_is_corrupt(tmp_path: Path) -> None:
    def deflate(k: int, ds: pydicom.Dataset) -> None:  # deflated: not checked by the scan
        ds.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
        ds.Rows = 11  # one row of excess data: pydicom only warns and drops it

    _, paths = _series(tmp_path, tweak=deflate)
    with pytest.raises(CTLoadError, match="8 corrupt.*excess padding") as err:
        load_ct(tmp_path)  # was: loaded 11 of 12 rows
    assert set(err.value.files) == {str(p) for p in paths}


# --- 5. series choice -----------------------------------------------------------------------


def _typed(kind: str):
    def tweak(k: int, ds: pydicom.Dataset) -> None:
        ds.ImageType = kind.split("\\")

    return tweak


def test_original_series_preferred_to_a_derived_one_with_more_slices(tmp_path: Path) -> None:
    original, derived = SeriesUids(), SeriesUids()
    orig, _ = _series(tmp_path, prefix="A", uids=original, tweak=_typed("ORIGINAL\\PRIMARY\\AXIAL"))
    more = SeriesGeometry(shape=(16, 12, 12))
    _series(tmp_path, more, seed=1, prefix="B", uids=derived, tweak=_typed("DERIVED\\SECONDARY"))
    vol = load_ct(tmp_path)  # was: the derived series (more slices), silently
    assert vol.info.series_instance_uid == original.series
    np.testing.assert_array_equal(vol.hu, orig.astype(np.int32) - 1024)
    (note,) = vol.info.notes
    assert "ORIGINAL/PRIMARY before DERIVED/SECONDARY" in note and derived.series in note


@pytest.mark.parametrize("kind", ["DERIVED\\SECONDARY\\MIP", "ORIGINAL\\PRIMARY\\LOCALIZER"])
def test_mip_and_localizer_series_never_taken_by_default(tmp_path: Path, kind: str) -> None:
    axial, other = SeriesUids(), SeriesUids()
    _series(tmp_path, prefix="A", uids=axial, tweak=_typed("DERIVED\\SECONDARY\\AXIAL"))
    more = SeriesGeometry(shape=(16, 12, 12))
    _series(tmp_path, more, seed=1, prefix="B", uids=other, tweak=_typed(kind))
    assert load_ct(tmp_path).info.series_instance_uid == axial.series
    named = load_ct(tmp_path, series_uid=other.series)  # only when named
    assert named.shape == (16, 12, 12)


def test_only_mip_series_refused_by_default(tmp_path: Path) -> None:
    uids = SeriesUids()
    _series(tmp_path, uids=uids, tweak=_typed("DERIVED\\SECONDARY\\MIP"))
    with pytest.raises(CTLoadError, match="only localizer, MIP or MinIP CT series"):
        load_ct(tmp_path)
    assert load_ct(tmp_path, series_uid=uids.series).shape == GEOM.shape


# --- 6. preamble-less files -----------------------------------------------------------------


def test_preamble_less_file_cut_short_is_corrupt_not_ignored(tmp_path: Path) -> None:
    _, paths = _series(tmp_path)
    ds = pydicom.dcmread(paths[-1])
    ds.preamble = None
    del ds.file_meta
    ds.save_as(paths[-1], implicit_vr=True, little_endian=True, enforce_file_format=False)
    paths[-1].write_bytes(paths[-1].read_bytes()[:120])  # cut before SeriesInstanceUID
    with pytest.raises(CTLoadError, match="1 corrupt") as err:
        load_ct(tmp_path)  # was: ignored as non-DICOM, loading 7 of 8 slices
    assert err.value.files == (str(paths[-1]),)


def test_starts_like_dicom() -> None:
    implicit = b"\x08\x00\x16\x00" + (26).to_bytes(4, "little")  # (0008,0016), 26 bytes
    assert starts_like_dicom(implicit, 400)
    assert starts_like_dicom(b"\x08\x00\x05\x00CS\x0a\x00", 400)  # explicit VR
    assert not starts_like_dicom(b"\x08\x00 junk that is not", 400)
    assert not starts_like_dicom(b"PK\x03\x04\x14\x00\x00\x00", 400)


# --- 7. mixed content within one series -----------------------------------------------------


def test_localizer_and_other_sop_class_in_the_series_dropped_with_note(tmp_path: Path) -> None:
    uids = SeriesUids()
    stored, _ = _series(tmp_path, uids=uids)
    scout = SeriesGeometry(shape=(16, 12, 1), iop=(1.0, 0.0, 0.0, 0.0, 0.0, -1.0))
    write_series(
        tmp_path,
        random_stored(scout.shape),
        scout,
        uids=uids,
        prefix="A",
        tweak=_typed("ORIGINAL\\PRIMARY\\LOCALIZER"),
    )
    sc = write_series(tmp_path, random_stored(scout.shape), scout, uids=uids, prefix="Z")
    _edit(sc[0], lambda ds: setattr(ds, "SOPClassUID", SecondaryCaptureImageStorage))
    vol = load_ct(tmp_path)  # was: refused, blaming the orientation of a good slice
    np.testing.assert_array_equal(vol.hu, stored.astype(np.int32) - 1024)
    (note,) = vol.info.notes
    assert "dropped 2 image(s)" in note and "LOCALIZER" in note
    assert "Secondary Capture Image Storage" in note and "A0000.dcm" in note


@pytest.mark.parametrize("keyword", ["FrameOfReferenceUID", "PatientID"])
def test_mixed_frame_or_patient_refused(tmp_path: Path, keyword: str) -> None:
    def mix(k: int, ds: pydicom.Dataset) -> None:
        if k >= 5:
            setattr(ds, keyword, "1.2.3.4.5")

    _series(tmp_path, tweak=mix)
    with pytest.raises(CTLoadError, match=f"mixes 2 different {keyword} values"):
        load_ct(tmp_path)  # was: loaded


def test_orientation_outlier_named_even_when_it_sorts_first(tmp_path: Path) -> None:
    _, paths = _series(tmp_path)
    first = min(paths, key=lambda p: p.name)
    _edit(first, lambda ds: setattr(ds, "ImageOrientationPatient", [1, 0, 0, 0, 0, -1]))
    with pytest.raises(CTLoadError, match=r"orientation.*1 of 8 slices") as err:
        load_ct(tmp_path)
    assert err.value.path == str(first) and err.value.files == (str(first),)


# --- 8. compressed slices -------------------------------------------------------------------


def test_truncated_slices_with_a_decoder_all_listed_as_corrupt(tmp_path: Path) -> None:
    _, paths = _series(tmp_path, tweak=lambda k, ds: ds.compress(RLELossless))
    for i in (2, 5):
        data = paths[i].read_bytes()
        paths[i].write_bytes(data[: len(data) - 150])  # cut inside the RLE fragment
    with pytest.raises(CTLoadError, match="2 corrupt or truncated") as err:
        load_ct(tmp_path)  # was: "install a decoder", naming only the first
    assert set(err.value.files) == {str(paths[2]), str(paths[5])}
    assert "install" not in str(err.value)


def test_no_decoder_gives_the_install_hint(tmp_path: Path) -> None:
    def mpeg(k: int, ds: pydicom.Dataset) -> None:
        if k == 0:
            ds.file_meta.TransferSyntaxUID = MPEG2MPML
            ds.PixelData = encapsulate([b"\0\0\1\xb3 not really a stream " * 4])
            ds["PixelData"].VR = "OB"

    _, paths = _series(tmp_path, tweak=mpeg)
    with pytest.raises(CTLoadError, match="MPEG2.*no decoder is installed") as err:
        load_ct(tmp_path)
    assert err.value.path == str(paths[0])


# --- 10. slice spacing ----------------------------------------------------------------------


def test_positions_rounded_to_a_tenth_of_a_mm_load(tmp_path: Path) -> None:
    geom = SeriesGeometry(shape=(16, 12, 24), slice_step=0.625, origin=(-100.0, -80.0, 20.03))
    pos = geom.positions()
    pos[:, 2] = np.round(pos[:, 2], 1)  # steps of 0.6 and 0.7 mm
    _series(tmp_path, geom, positions=pos)
    vol = load_ct(tmp_path)  # was: refused as non-uniform
    assert abs(vol.spacing_mm[2] - 0.625) < 0.005


def test_positions_far_off_a_uniform_grid_refused(tmp_path: Path) -> None:
    geom = SeriesGeometry(shape=(16, 12, 24), slice_step=2.5)
    pos = geom.positions()
    pos[:, 2] = np.round(pos[:, 2])  # whole millimetres: steps of 2 and 3 mm, 0.5 mm off
    _, paths = _series(tmp_path, geom, positions=pos)
    with pytest.raises(CTLoadError, match="mm off the best uniform grid"):
        load_ct(tmp_path)
