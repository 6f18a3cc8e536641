"""Export of ``ct_T_em``: JSON, ITK .tfm, Slicer RAS text, DICOM Spatial Registration.

Every format is written and read back; the .tfm through SimpleITK, the DICOM file through
pydicom. Frames: ``p_ct = ct_T_em @ p_em`` (LPS mm); ``F = diag(-1, -1, 1, 1)``, ``p_RAS =
F @ p_LPS``.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom.uid import ExplicitVRLittleEndian

import app.pipeline.atomic as atomic
from app.pipeline.dicom_write import SeriesHeader, write_ct_series
from app.pipeline.export import (
    CONVENTION,
    LPS_TO_RAS,
    SPATIAL_REGISTRATION_STORAGE,
    ExportError,
    ExportMetadata,
    build_dicom_registration,
    check_ct_T_em,
    read_dicom_registration,
    read_itk_tfm,
    read_registration_result,
    read_slicer_matrix,
    read_transform_json,
    slicer_to_parent_ras,
    write_dicom_registration,
    write_itk_tfm,
    write_slicer_matrix,
    write_transform_json,
)
from app.pipeline.transforms import invert_transform, make_transform, rotation_about_axis
from app.pipeline.volume import SeriesInfo, load_ct

F = LPS_TO_RAS
CREATED = datetime(2026, 3, 4, 5, 6, 7, tzinfo=UTC)
RX90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +90 deg about x


@pytest.fixture
def ct_T_em() -> np.ndarray:
    """An arbitrary rigid pose (every rotation entry non-zero) far from the identity."""
    return make_transform(rotation_about_axis([1.0, -2.0, 0.5], 2.1), [-12.5, 140.25, -310.0])


def _apply(a_T_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    return (a_T_b @ np.append(p_b, 1.0))[:3]


# ------------------------------------------------------------------------------ validation
def _bad(kind: str) -> np.ndarray:
    m = make_transform(RX90, [1.0, 2.0, 3.0])
    if kind == "shape":
        return m[:3]
    if kind == "nan":
        m[1, 3] = np.nan
    elif kind == "last_row":
        m[3, 0] = 0.5
    elif kind == "scale":
        m[:3, :3] *= 1.01
    elif kind == "shear":
        m[0, 1] += 0.05
    elif kind == "reflection":
        m[:3, 0] *= -1.0
    return m


@pytest.mark.parametrize("kind, message", [
    ("shape", "shape"), ("nan", "non-finite"), ("last_row", "last row"),
    ("scale", "not orthonormal"), ("shear", "not orthonormal"), ("reflection", "reflection"),
])
def test_invalid_matrices_are_refused(kind: str, message: str, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match=message):
        check_ct_T_em(_bad(kind))
    for write in (write_transform_json, write_itk_tfm):
        with pytest.raises(ExportError, match=message):
            write(tmp_path / "out", _bad(kind))
    with pytest.raises(ExportError, match=message):
        write_slicer_matrix(tmp_path / "out", _bad(kind), em_input="file")
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_export_error_is_a_value_error() -> None:
    assert issubclass(ExportError, ValueError)
    with pytest.raises(ExportError, match="4x4 matrix of numbers"):
        check_ct_T_em([["a"] * 4] * 4)


# ------------------------------------------------------------------------------ JSON
def test_json_round_trip_with_metadata(ct_T_em: np.ndarray, tmp_path: Path) -> None:
    meta = ExportMetadata(rms_mm=1.75, confidence=0.93, ct_series_instance_uid="1.2.3",
                          ct_frame_of_reference_uid="1.2.4", created="2026-03-04T05:06:07Z")
    path = write_transform_json(tmp_path / "ct_T_em.json", ct_T_em, meta)
    doc = json.loads(path.read_text())
    assert (doc["from_frame"], doc["to_frame"], doc["units"], doc["coordinate_system"]) == (
        "em", "ct", "mm", "LPS")
    assert doc["convention"] == CONVENTION == "p_ct = ct_T_em @ p_em"
    assert doc["matrix"][0] == ct_T_em[0].tolist()  # row-major: first row is row 0
    got = read_transform_json(path)
    np.testing.assert_array_equal(got.ct_T_em, ct_T_em)  # repr floats: exact
    assert got.metadata == meta
    assert "ct_study_instance_uid" not in doc["metadata"]  # unset fields are left out


def test_json_without_metadata_reads_defaults(ct_T_em: np.ndarray, tmp_path: Path) -> None:
    got = read_transform_json(write_transform_json(tmp_path / "t.json", ct_T_em))
    assert got.metadata.rms_mm is None


@pytest.mark.parametrize("field, value, message", [
    ("from_frame", "ct", "from_frame must be 'em'"),
    ("to_frame", "em", "to_frame must be 'ct'"),
    ("units", "m", "units must be 'mm'"),
    ("coordinate_system", "RAS", "coordinate_system must be 'LPS'"),
    ("matrix", [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not orthonormal"),
    ("metadata", {"rms": 1.0}, "unknown keys"),
    ("metadata", {"rms_mm": -1.0}, "rms_mm must be finite and >= 0"),
    ("metadata", {"rms_mm": "1"}, "rms_mm must be a number"),
    ("metadata", {"created": 5}, "created must be text"),
    ("format_version", 2, "format_version"),
    ("matrix_layout", "column-major", "matrix_layout must be 'row-major'"),
    ("name", "em_T_ct", "name must be 'ct_T_em'"),
    ("format", "other-transform", "format must be 'spreg-transform'"),
])
def test_json_reader_refuses_bad_fields(field: str, value: object, message: str,
                                        ct_T_em: np.ndarray, tmp_path: Path) -> None:
    path = write_transform_json(tmp_path / "t.json", ct_T_em)
    doc = json.loads(path.read_text())
    doc[field] = value
    path.write_text(json.dumps(doc))
    with pytest.raises(ExportError, match=message):
        read_transform_json(path)


def test_json_reader_refuses_non_json(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    path.write_text("{not json")
    with pytest.raises(ExportError, match="is not JSON"):
        read_transform_json(path)


def test_registration_result_is_read(ct_T_em: np.ndarray, tmp_path: Path) -> None:
    path = tmp_path / "result.json"
    path.write_text(json.dumps({"ct_T_em": ct_T_em.tolist(), "rms_mm": 2.5,
                                "confidence": "high", "iterations": 12}))
    got = read_registration_result(path)
    np.testing.assert_array_equal(got.ct_T_em, ct_T_em)
    assert (got.metadata.rms_mm, got.metadata.confidence) == (2.5, "high")
    path.write_text(json.dumps({"rms_mm": 2.5}))
    with pytest.raises(ExportError, match="has no 'ct_T_em'"):
        read_registration_result(path)
    path.write_text(json.dumps({"ct_T_em": ct_T_em.tolist(), "coordinate_system": "RAS"}))
    with pytest.raises(ExportError, match="coordinate_system must be 'LPS'"):
        read_registration_result(path)


# ------------------------------------------------------------------------------ ITK .tfm
def test_tfm_read_by_simpleitk_maps_ct_to_em(ct_T_em: np.ndarray, tmp_path: Path) -> None:
    # ITK files hold the resampling transform fixed -> moving. With the CT as the fixed space
    # and the tracker as the moving one, the file is em_T_ct, so TransformPoint(p_ct) = p_em.
    path = write_itk_tfm(tmp_path / "ct_T_em.tfm", ct_T_em)
    assert path.read_text().splitlines()[:3] == [
        "#Insight Transform File V1.0", "#Transform 0", "Transform: AffineTransform_double_3_3"]
    tx = sitk.ReadTransform(str(path))
    p_em = np.array([12.0, -40.0, 95.5])
    p_ct = _apply(ct_T_em, p_em)
    np.testing.assert_allclose(tx.TransformPoint(p_ct.tolist()), p_em, atol=1e-9)
    affine = sitk.AffineTransform(tx)
    np.testing.assert_allclose(np.reshape(affine.GetMatrix(), (3, 3)),
                               ct_T_em[:3, :3].T, atol=1e-12)  # R of em_T_ct = R^T
    np.testing.assert_allclose(read_itk_tfm(path), ct_T_em, atol=1e-12)


def test_tfm_resamples_an_em_image_onto_the_ct_grid(ct_T_em: np.ndarray,
                                                     tmp_path: Path) -> None:
    # A bright voxel at p_em in an image laid out in the EM frame must appear at p_ct after
    # resampling onto a CT-frame grid with the file's transform (fixed = CT grid).
    p_em = np.array([4.0, 6.0, 8.0])
    em_img = sitk.Image(16, 16, 16, sitk.sitkFloat32)  # 1 mm voxels, origin 0: index = mm
    em_img[tuple(int(v) for v in p_em)] = 100.0
    p_ct = _apply(ct_T_em, p_em)
    ct_grid = sitk.Image(9, 9, 9, sitk.sitkFloat32)
    ct_grid.SetOrigin((p_ct - 4.0).tolist())  # p_ct is the centre voxel (4, 4, 4)
    tx = sitk.ReadTransform(str(write_itk_tfm(tmp_path / "t.tfm", ct_T_em)))
    out = sitk.GetArrayFromImage(sitk.Resample(em_img, ct_grid, tx, sitk.sitkNearestNeighbor))
    assert np.argwhere(out == 100.0).tolist() == [[4, 4, 4]]  # array order k, j, i


def test_tfm_reader_takes_simpleitk_files_with_a_centre(ct_T_em: np.ndarray,
                                                        tmp_path: Path) -> None:
    # ITK affine: x -> A (x - c) + c + t. Written by SimpleITK with a non-zero centre, the
    # same mapping must come back.
    em_T_ct = invert_transform(ct_T_em)
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(em_T_ct[:3, :3].ravel().tolist())
    c = np.array([30.0, -20.0, 10.0])
    tx.SetCenter(c.tolist())
    tx.SetTranslation((em_T_ct[:3, 3] - c + em_T_ct[:3, :3] @ c).tolist())
    path = tmp_path / "sitk.tfm"
    sitk.WriteTransform(tx, str(path))
    np.testing.assert_allclose(read_itk_tfm(path), ct_T_em, atol=1e-9)


@pytest.mark.parametrize("make", [
    lambda: sitk.Euler3DTransform(),
    lambda: sitk.VersorRigid3DTransform(),
])
def test_tfm_reader_takes_simpleitk_rigid_types(ct_T_em: np.ndarray, tmp_path: Path,
                                                make) -> None:
    # what SimpleITK's rigid registration writes: a rotation by parameters, with a centre
    em_T_ct = invert_transform(ct_T_em)
    tx = make()
    tx.SetCenter((30.0, -20.0, 10.0))
    tx.SetMatrix(em_T_ct[:3, :3].ravel().tolist())
    c = np.array(tx.GetCenter())
    tx.SetTranslation((em_T_ct[:3, 3] - c + em_T_ct[:3, :3] @ c).tolist())
    path = tmp_path / "rigid.tfm"
    sitk.WriteTransform(tx, str(path))
    assert "Affine" not in path.read_text()
    np.testing.assert_allclose(read_itk_tfm(path), ct_T_em, atol=1e-9)


@pytest.mark.parametrize("text, message", [
    ("hello\n", "not an ITK text transform"),
    ("#Insight Transform File V1.0\n#Transform 0\nTransform: BSplineTransform_double_3_3\n"
     "Parameters: 0 0 0 0 0 0\nFixedParameters: 0 0 0 0\n", "cannot be read"),
    ("#Insight Transform File V1.0\n#Transform 0\nTransform: ScaleTransform_double_3_3\n"
     "Parameters: 2 2 2\nFixedParameters: 0 0 0\n", "not orthonormal"),
    ("#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
     "Parameters: 1 0 0 0 1 0 0 0 1\nFixedParameters: 0 0 0\n", "expected 12 numbers"),
    ("#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
     "Parameters: 2 0 0 0 1 0 0 0 1 0 0 0\nFixedParameters: 0 0 0\n", "not orthonormal"),
    ("#Insight Transform File V1.0\n", "0 transforms"),
])
def test_tfm_reader_refuses(text: str, message: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.tfm"
    path.write_text(text)
    with pytest.raises(ExportError, match=message):
        read_itk_tfm(path)


# ------------------------------------------------------------------------------ Slicer RAS
def test_slicer_matrices_by_hand() -> None:
    # ct_T_em = Rx(+90 deg), R = [[1, 0, 0], [0, 0, -1], [0, 1, 0]], t = (10, 20, 30) mm;
    # f = (-1, -1, 1) is the diagonal of F, so F t = (-10, -20, 30) in both variants.
    # "file", F R F: entry (i, j) is f_i f_j R_ij:
    #   (0, 0): (-1)(-1)(1) = 1;  (1, 2): (-1)(1)(-1) = 1;  (2, 1): (1)(-1)(1) = -1.
    # "igtl", F R: entry (i, j) is f_i R_ij:
    #   (0, 0): (-1)(1) = -1;  (1, 2): (-1)(-1) = 1;  (2, 1): (1)(1) = 1.
    ct_T_em = make_transform(RX90, [10.0, 20.0, 30.0])
    file_expected = np.array([[1.0, 0.0, 0.0, -10.0],
                              [0.0, 0.0, 1.0, -20.0],
                              [0.0, -1.0, 0.0, 30.0],
                              [0.0, 0.0, 0.0, 1.0]])
    igtl_expected = np.array([[-1.0, 0.0, 0.0, -10.0],
                              [0.0, 0.0, 1.0, -20.0],
                              [0.0, 1.0, 0.0, 30.0],
                              [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(slicer_to_parent_ras(ct_T_em, em_input="file"),
                                  file_expected)
    np.testing.assert_array_equal(slicer_to_parent_ras(ct_T_em, em_input="igtl"),
                                  igtl_expected)


def test_slicer_matrices_place_em_points_on_the_ct(ct_T_em: np.ndarray) -> None:
    p_em = np.array([3.0, -7.0, 50.0])
    p_ct_ras = F[:3, :3] @ _apply(ct_T_em, p_em)  # where Slicer shows the CT point
    # loaded from an LPS file, the EM point is held in RAS as F p_em
    np.testing.assert_allclose(
        _apply(slicer_to_parent_ras(ct_T_em, em_input="file"), F[:3, :3] @ p_em),
        p_ct_ras, atol=1e-9)
    # streamed over OpenIGTLink, the EM numbers are used as they are
    np.testing.assert_allclose(_apply(slicer_to_parent_ras(ct_T_em, em_input="igtl"), p_em),
                               p_ct_ras, atol=1e-9)


def test_slicer_file_matrix_is_what_slicer_makes_of_the_tfm(ct_T_em: np.ndarray,
                                                            tmp_path: Path) -> None:
    # Slicer: ToParent_RAS = F inv(M) F for the file matrix M (LPS, resampling convention).
    tx = sitk.AffineTransform(sitk.ReadTransform(str(write_itk_tfm(tmp_path / "t.tfm",
                                                                   ct_T_em))))
    m = np.eye(4)
    m[:3, :3] = np.reshape(tx.GetMatrix(), (3, 3))
    m[:3, 3] = tx.GetTranslation()  # centre 0: translation = offset
    np.testing.assert_allclose(F @ np.linalg.inv(m) @ F,
                               slicer_to_parent_ras(ct_T_em, em_input="file"), atol=1e-12)


@pytest.mark.parametrize("em_input", ["file", "igtl"])
def test_slicer_text_round_trip(em_input: str, ct_T_em: np.ndarray, tmp_path: Path) -> None:
    path = write_slicer_matrix(tmp_path / "ct_T_em_slicer.txt", ct_T_em, em_input=em_input)
    lines = path.read_text().splitlines()
    assert len(lines) == 4 and all(len(ln.split()) == 4 for ln in lines)  # 16 numbers only
    np.testing.assert_array_equal(read_slicer_matrix(path, em_input=em_input), ct_T_em)


def test_slicer_text_copied_from_slicer_is_read(ct_T_em: np.ndarray, tmp_path: Path) -> None:
    # Slicer's Copy button writes 6 significant digits, a space after each value.
    m = slicer_to_parent_ras(ct_T_em, em_input="igtl")
    path = tmp_path / "copied.txt"
    path.write_text("".join("".join(f"{v:.6g} " for v in row) + "\n" for row in m))
    np.testing.assert_allclose(read_slicer_matrix(path, em_input="igtl"), ct_T_em, atol=1e-3)


def test_slicer_refusals(ct_T_em: np.ndarray, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="em_input must be 'file'"):
        slicer_to_parent_ras(ct_T_em, em_input="ras")  # type: ignore[arg-type]
    path = tmp_path / "m.txt"
    path.write_text("# RAS\n" + "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ExportError, match="only 16 numbers"):
        read_slicer_matrix(path, em_input="file")
    path.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(ExportError, match="got 12"):
        read_slicer_matrix(path, em_input="file")


# ------------------------------------------------------------------------------ DICOM REG
@pytest.fixture
def ct_info(tmp_path: Path) -> SeriesInfo:
    """SeriesInfo of a tiny CT series written by the phantom's DICOM writer, loaded back."""
    hu = np.full((6, 5, 4), -1000, dtype=np.int16)
    ct_T_ijk = np.diag([0.8, 0.8, 1.0, 1.0])
    ct_T_ijk[:3, 3] = [-100.0, -120.0, 30.0]
    write_ct_series(hu, ct_T_ijk, tmp_path / "ct", header=SeriesHeader(),
                    uid_entropy=["test_export"])
    info = load_ct(tmp_path / "ct").info
    assert info.frame_of_reference_uid and info.study_instance_uid
    return info


def test_dicom_registration_read_back_with_pydicom(ct_T_em: np.ndarray, ct_info: SeriesInfo,
                                                   tmp_path: Path) -> None:
    meta = ExportMetadata(rms_mm=1.5, confidence=0.8)
    path = write_dicom_registration(tmp_path / "reg.dcm", ct_T_em, ct_info, created=CREATED,
                                    metadata=meta, em_frame_of_reference_uid="1.2.826.0.1.9")
    assert path.read_bytes()[128:132] == b"DICM"
    ds = pydicom.dcmread(path)
    assert ds.file_meta.TransferSyntaxUID == ExplicitVRLittleEndian
    assert ds.SOPClassUID == ds.file_meta.MediaStorageSOPClassUID == SPATIAL_REGISTRATION_STORAGE
    assert ds.Modality == "REG"
    assert ds.StudyInstanceUID == ct_info.study_instance_uid
    assert ds.PatientID == ct_info.patient_id
    # PS3.3 C.20.2: items register their Frame of Reference (source) to the Registered RCS,
    # the instance's own Frame of Reference = the CT's; p_registered = M p_source.
    assert ds.FrameOfReferenceUID == ct_info.frame_of_reference_uid
    ct_item, em_item = ds.RegistrationSequence
    assert ct_item.FrameOfReferenceUID == ct_info.frame_of_reference_uid
    assert em_item.FrameOfReferenceUID == "1.2.826.0.1.9"
    identity = ct_item.MatrixRegistrationSequence[0].MatrixSequence[0]
    np.testing.assert_array_equal(
        np.reshape([float(v) for v in identity.FrameOfReferenceTransformationMatrix], (4, 4)),
        np.eye(4))
    matrix = em_item.MatrixRegistrationSequence[0].MatrixSequence[0]
    assert matrix.FrameOfReferenceTransformationMatrixType == "RIGID"
    values = [float(v) for v in matrix.FrameOfReferenceTransformationMatrix]
    assert len(values) == 16
    np.testing.assert_allclose(np.reshape(values, (4, 4)), ct_T_em, atol=1e-9)  # row-major
    assert "RMS 1.500 mm" in em_item.MatrixRegistrationSequence[0].\
        FrameOfReferenceTransformationComment
    got = read_dicom_registration(path)
    np.testing.assert_allclose(got.ct_T_em, ct_T_em, atol=1e-9)
    assert got.ct_frame_of_reference_uid == ct_info.frame_of_reference_uid
    assert got.em_frame_of_reference_uid == "1.2.826.0.1.9"
    assert got.sop_instance_uid == ds.SOPInstanceUID


def test_dicom_registration_gets_fresh_uids(ct_T_em: np.ndarray, ct_info: SeriesInfo) -> None:
    a = build_dicom_registration(ct_T_em, ct_info, created=CREATED)
    b = build_dicom_registration(ct_T_em, ct_info, created=CREATED)
    assert a.SOPInstanceUID != b.SOPInstanceUID
    assert a.RegistrationSequence[1].FrameOfReferenceUID != ct_info.frame_of_reference_uid


def test_dicom_registration_refused_without_ct_frame_of_reference(ct_T_em: np.ndarray,
                                                                  tmp_path: Path) -> None:
    nrrd = SeriesInfo(source_path="ct.nrrd", source_format="nrrd")
    with pytest.raises(ExportError, match="no DICOM Frame of Reference UID"):
        write_dicom_registration(tmp_path / "reg.dcm", ct_T_em, nrrd, created=CREATED)
    assert not (tmp_path / "reg.dcm").exists()


def test_dicom_reader_refuses_other_objects(ct_info: SeriesInfo, tmp_path: Path) -> None:
    ct_file = sorted((tmp_path / "ct").iterdir())[0]
    with pytest.raises(ExportError, match="is not a Spatial Registration"):
        read_dicom_registration(ct_file)


# ------------------------------------------------------------------------------ atomicity
def test_failed_write_leaves_no_partial_file(ct_T_em: np.ndarray, ct_info: SeriesInfo,
                                             tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    out.mkdir()
    old = out / "old.tfm"
    write_itk_tfm(old, ct_T_em)
    before = old.read_bytes()

    def crash(*_args: object) -> None:
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(atomic.os, "replace", crash)
    writers = [
        lambda p: write_transform_json(p, ct_T_em, overwrite=True),
        lambda p: write_itk_tfm(p, ct_T_em, overwrite=True),
        lambda p: write_slicer_matrix(p, ct_T_em, em_input="file", overwrite=True),
        lambda p: write_dicom_registration(p, ct_T_em, ct_info, created=CREATED,
                                           overwrite=True),
    ]
    for write in writers:
        with pytest.raises(OSError, match="simulated"):
            write(out / "new")
        with pytest.raises(OSError, match="simulated"):
            write(old)
    assert sorted(p.name for p in out.iterdir()) == ["old.tfm"]  # no temp files, no "new"
    assert old.read_bytes() == before


def test_existing_file_is_kept_without_overwrite(ct_T_em: np.ndarray, tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    path.write_text("keep me")
    with pytest.raises(FileExistsError, match="already exists"):
        write_transform_json(path, ct_T_em)
    assert path.read_text() == "keep me"
