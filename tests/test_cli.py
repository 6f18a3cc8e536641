"""The ``spreg`` command line: help, phantom writing, CT description, errors."""

from __future__ import annotations

import numpy as np
import pytest

from app.cli import build_parser, main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in ("demo", "phantom", "plan", "sim", "info", "register"):
        assert name in out


@pytest.mark.parametrize("command", ["demo", "phantom", "plan", "sim", "info", "register"])
def test_each_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    assert "usage: spreg " + command in capsys.readouterr().out


def test_demo_binds_localhost_by_default():
    args = build_parser().parse_args(["demo"])
    assert args.host == "127.0.0.1"


def test_phantom_then_info(tmp_path, capsys):
    out = tmp_path / "ph"
    png = tmp_path / "preview.png"
    assert main(["phantom", "--seed", "1", "--spacing", "3", "3", "3", "--out", str(out),
                 "--preview", str(png)]) == 0
    assert (out / "truth" / "tree.json").is_file()
    assert png.stat().st_size > 1000
    text = capsys.readouterr().out
    assert "generations 0-" in text
    assert main(["info", str(out / "dicom")]) == 0
    info = capsys.readouterr().out
    assert "modality    CT" in info
    assert "spacing     [3.0, 3.0, 3.0] mm" in info
    # writing again without --overwrite is refused, with a clear message and exit status 2
    assert main(["phantom", "--seed", "1", "--spacing", "3", "3", "3", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err


def test_info_reports_load_errors(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["info", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "empty") in err


def test_sim_picture(tmp_path, capsys):
    from PIL import Image

    png = tmp_path / "sim.png"
    assert main(["sim", "--spacing", "3", "3", "3", "--seconds", "1", "--png", str(png)]) == 0
    img = Image.open(png)
    assert img.size == (224 * 2 + 8, 224)  # virtual | gap | simulated camera
    assert "virtual bronchoscopy" in capsys.readouterr().out


def _export_result(tmp_path, confidence="high"):
    """A RESULT.json as `spreg register` writes it, and its ct_T_em."""
    import json

    from app.pipeline.transforms import make_transform, rotation_about_axis

    ct_T_em = make_transform(rotation_about_axis([0.3, 1.0, -0.2], 1.2), [5.0, -60.5, 210.0])
    path = tmp_path / f"result-{confidence}.json"
    path.write_text(json.dumps({"ct_T_em": ct_T_em.tolist(), "from_frame": "em",
                                "to_frame": "ct", "units": "mm", "coordinate_system": "LPS",
                                "rms_mm": 1.8, "confidence": confidence}))
    return path, ct_T_em


def test_export_refuses_a_low_confidence_registration_unless_told(tmp_path, capsys):
    from app.pipeline.export import read_transform_json

    result, _ = _export_result(tmp_path, confidence="low")
    out = tmp_path / "t.json"
    assert main(["export", str(result), "--out", str(out), "--format", "json"]) == 2
    assert "low-confidence" in capsys.readouterr().err and not out.exists()
    assert main(["export", str(result), "--out", str(out), "--format", "json",
                 "--allow-low-confidence"]) == 0
    assert read_transform_json(out).metadata.confidence == "low"


def test_export_files(tmp_path, capsys):
    import numpy as np

    from app.pipeline.dicom_write import SeriesHeader, write_ct_series
    from app.pipeline.export import (
        read_dicom_registration,
        read_itk_tfm,
        read_slicer_matrix,
        read_transform_json,
    )

    result, ct_T_em = _export_result(tmp_path)
    base = ["export", str(result), "--out"]
    assert main([*base, str(tmp_path / "t.json"), "--format", "json"]) == 0
    got = read_transform_json(tmp_path / "t.json")
    np.testing.assert_array_equal(got.ct_T_em, ct_T_em)
    assert (got.metadata.rms_mm, got.metadata.confidence) == (1.8, "high")
    assert main([*base, str(tmp_path / "t.tfm"), "--format", "tfm"]) == 0
    np.testing.assert_allclose(read_itk_tfm(tmp_path / "t.tfm"), ct_T_em, atol=1e-12)
    assert main([*base, str(tmp_path / "s.txt"), "--format", "slicer-ras"]) == 2
    assert "--em-input" in capsys.readouterr().err
    assert main([*base, str(tmp_path / "s.txt"), "--format", "slicer-ras",
                 "--em-input", "igtl"]) == 0
    np.testing.assert_array_equal(read_slicer_matrix(tmp_path / "s.txt", em_input="igtl"),
                                  ct_T_em)
    assert main([*base, str(tmp_path / "r.dcm"), "--format", "dicom-reg"]) == 2
    assert "needs --ct" in capsys.readouterr().err
    ct_T_ijk = np.diag([2.0, 2.0, 2.5, 1.0])
    write_ct_series(np.full((5, 4, 3), -1000, dtype=np.int16), ct_T_ijk, tmp_path / "ct",
                    header=SeriesHeader(), uid_entropy=["test_cli_export"])
    assert main([*base, str(tmp_path / "r.dcm"), "--format", "dicom-reg",
                 "--ct", str(tmp_path / "ct")]) == 0
    np.testing.assert_allclose(read_dicom_registration(tmp_path / "r.dcm").ct_T_em, ct_T_em,
                               atol=1e-9)
    # an existing file is kept unless --overwrite
    assert main([*base, str(tmp_path / "t.json"), "--format", "tfm"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert read_transform_json(tmp_path / "t.json").metadata.rms_mm == 1.8


def test_export_igtl(tmp_path, capsys):
    import signal
    import socket

    import numpy as np
    import pyigtl

    from app.pipeline.export import slicer_to_parent_ras

    result, ct_T_em = _export_result(tmp_path)

    def push_and_receive(*options: str) -> np.ndarray:
        handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
        for s, h in handlers.items():
            signal.signal(s, h)
        try:
            assert main(["export", str(result), "--format", "igtl",
                         "--port", str(server.server_address[1]), *options]) == 0
            got = server.wait_for_message("EMToCT", timeout=3.0)
        finally:
            server.stop()
        assert got is not None
        return got.matrix

    np.testing.assert_allclose(push_and_receive("--em-input", "lps"), ct_T_em,
                               atol=1e-4)  # float32 on the wire
    np.testing.assert_allclose(push_and_receive("--em-input", "igtl"),
                               slicer_to_parent_ras(ct_T_em, em_input="igtl"), atol=1e-4)
    assert "Slicer RAS" in capsys.readouterr().out
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed = str(s.getsockname()[1])
    assert main(["export", str(result), "--format", "igtl", "--port", closed,
                 "--em-input", "lps", "--timeout", "1"]) == 2
    assert "cannot connect" in capsys.readouterr().err
    # no receiver frame: refused before anything is sent
    assert main(["export", str(result), "--format", "igtl", "--port", closed]) == 2
    assert "--format igtl needs --em-input" in capsys.readouterr().err
    assert main(["export", str(result), "--format", "tfm", "--out", str(tmp_path / "t.tfm"),
                 "--em-input", "lps"]) == 2
    assert "--em-input lps is for --format igtl only" in capsys.readouterr().err


def test_export_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["export", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage: spreg export" in out and "dicom-reg" in out and "slicer-ras" in out


def _write_survey(path, points_em, tool_z_em):
    from app.pipeline.transforms import matrix_to_quaternion

    rows = ["t,x,y,z,qw,qx,qy,qz"]
    for i, (p, z) in enumerate(zip(points_em, tool_z_em, strict=True)):
        x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        q = matrix_to_quaternion(np.column_stack([x, np.cross(z, x), z]))
        rows.append(f"{i * 0.05:.2f}," + ",".join(f"{v:.4f}" for v in (*p, *q)))
    path.write_text("\n".join(rows) + "\n")


@pytest.fixture(scope="module")
def survey_files(tmp_path_factory):
    from scipy.spatial.transform import Rotation

    from app.pipeline.phantom import PhantomConfig, build_phantom
    from app.pipeline.plan import centerline_csv

    tree = build_phantom(PhantomConfig(seed=0, spacing_mm=(3.0, 3.0, 3.0))).tree
    d = tmp_path_factory.mktemp("register")
    (d / "centerline.csv").write_text(centerline_csv(tree))
    em_T_ct = np.eye(4)
    em_T_ct[:3, :3] = Rotation.from_rotvec([0.4, -1.9, 0.7]).as_matrix()
    em_T_ct[:3, 3] = [80.0, -40.0, 25.0]
    rng = np.random.default_rng(0)

    def place(names):
        p = np.concatenate([tree.by_name(n).points for n in names])
        z = np.concatenate([tree.by_name(n).tangents for n in names])
        return p @ em_T_ct[:3, :3].T + em_T_ct[:3, 3] + rng.normal(0, 0.5, p.shape), \
            z @ em_T_ct[:3, :3].T

    full = [place(["Trachea", "RMB", "BronInt", "RLL"]), place(["RMB", "RUL"]),
            place(["LMB", "LLL"]), place(["LMB", "LUL"])]
    _write_survey(d / "survey.csv", np.concatenate([p for p, _ in full]),
                  np.concatenate([z for _, z in full]))
    _write_survey(d / "trachea.csv", *place(["Trachea"]))
    _write_survey(d / "short.csv", *(a[:20] for a in place(["Trachea"])))
    return d, em_T_ct


def test_register_writes_the_result(survey_files, capsys):
    import json

    d, em_T_ct = survey_files
    out = d / "RESULT.json"
    code = main(["register", "--trajectory", str(d / "survey.csv"), "--centerline",
                 str(d / "centerline.csv"), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    r = json.loads(out.read_text())
    np.testing.assert_allclose(np.array(r["ct_T_em"]) @ em_T_ct, np.eye(4), atol=0.02 * 100)
    assert r["confidence"] == "high" and r["rms_mm"] < 1.5
    assert "confidence high" in capsys.readouterr().out
    again = ["register", "--trajectory", str(d / "survey.csv"), "--centerline",
             str(d / "centerline.csv"), "--out", str(out)]
    before = out.read_bytes()
    assert main(again) == 2 and "use --overwrite" in capsys.readouterr().err
    assert out.read_bytes() == before  # an earlier result is never replaced unasked
    assert main([*again, "--overwrite"]) == 0


def test_register_flags_a_trachea_only_survey(survey_files, capsys):
    import json

    d, _ = survey_files
    out = d / "RESULT-trachea.json"
    code = main(["register", "--trajectory", str(d / "trachea.csv"), "--centerline",
                 str(d / "centerline.csv"), "--out", str(out)])
    assert code == 3
    assert json.loads(out.read_text())["confidence"] == "low"
    assert "warning: the trajectory is nearly a straight line" in capsys.readouterr().err


def test_register_refuses_too_few_samples_and_writes_nothing(survey_files, capsys):
    d, _ = survey_files
    out = d / "RESULT-short.json"
    code = main(["register", "--trajectory", str(d / "short.csv"), "--centerline",
                 str(d / "centerline.csv"), "--out", str(out)])
    assert code == 2 and not out.exists()
    assert "at least 30 are needed" in capsys.readouterr().err


def test_register_needs_a_plan_folder(tmp_path, survey_files, capsys):
    d, _ = survey_files
    code = main(["register", "--trajectory", str(d / "survey.csv"), "--plan", str(tmp_path),
                 "--out", str(tmp_path / "r.json")])
    assert code == 2 and "is not a plan folder" in capsys.readouterr().err


def _tube_plan(path):
    """A plan folder whose lumen is a closed 5 mm tube along +z (0-60 mm), two branches."""
    import trimesh

    from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline
    from app.pipeline.plan import Plan, save_plan
    from app.pipeline.volume import SeriesInfo

    branches = []
    for i, (z0, z1) in enumerate([(2.0, 30.0), (30.0, 58.0)]):
        pts = resample_polyline(np.array([[0, 0, z0], [0, 0, z1]]), 0.5)
        branches.append(Branch(i, None if i == 0 else 0, (1,) if i == 0 else (), i, None, pts,
                               polyline_tangents(pts), np.full(len(pts), 5.0)))
    mesh = trimesh.creation.cylinder(radius=5.0, height=60.0, sections=64)
    mesh.apply_translation([0.0, 0.0, 30.0])
    plan = Plan(SeriesInfo("", "phantom"), (4, 4, 4), np.eye(4), np.ones((4, 4, 4), bool),
                AirwayTree(tuple(branches)), (), mesh, mesh, {}, {})
    return save_plan(plan, path)


def test_dataset_writes_resumes_and_refuses_to_overwrite(tmp_path, capsys):
    from app.pipeline.amapt.dataset import PoseConfig, TubeConfig, open_dataset

    plan = _tube_plan(tmp_path / "plan")
    out = tmp_path / "ds"
    common = ["dataset", str(plan), "--out", str(out), "--size", "32", "--shard-size", "2",
              "--quiet"]
    assert main([*common, "--n", "3"]) == 0
    assert "wrote" in capsys.readouterr().out and len(open_dataset(out)) == 3
    assert main([*common, "--n", "4"]) == 2
    assert "resume or overwrite" in capsys.readouterr().err
    assert main([*common, "--n", "6", "--resume", "--workers", "2"]) == 0
    ds = open_dataset(out)
    assert len(ds) == 6 and ds.frame(5)["images"].shape == (32, 32, 3)
    assert [s["n_frames"] for s in ds.shards] == [2, 1, 2, 1]
    assert ds.manifest["plan"]["path"] == str(plan)
    assert ds.manifest["generator"]["poses"]["deeper_weight"] == PoseConfig().deeper_weight
    only_main = tmp_path / "ds_main"
    assert main([*common[:3], str(only_main), *common[4:], "--n", "2",
                 "--deeper-weight", "0", "--tube-fraction", "0.25", "--turn-fraction", "0",
                 "--mesh-offset", "0", "0.4", "--generation-weights", "1", "1", "1", "2",
                 "--tube-prune", "0.5", "--tube-grow", "0.7"]) == 0
    generator = open_dataset(only_main).manifest["generator"]
    assert generator["poses"]["deeper_weight"] == 0.0
    assert generator["poses"]["generation_weights"] == [1.0, 1.0, 1.0, 2.0]
    assert ds.manifest["generator"]["poses"]["generation_weights"] == list(
        PoseConfig().generation_weights)
    assert generator["poses"]["turn_fraction"] == 0.0
    assert ds.manifest["generator"]["poses"]["turn_fraction"] == PoseConfig().turn_fraction > 0
    assert generator["shape"]["tubes"]["fraction"] == 0.25
    assert generator["shape"]["tubes"]["prune_probability"] == 0.5
    assert ds.manifest["generator"]["shape"]["tubes"]["prune_probability"] == 0.0
    assert generator["shape"]["tubes"]["grow_probability"] == 0.7
    assert ds.manifest["generator"]["shape"]["tubes"]["grow_probability"] == 0.0
    assert ds.manifest["generator"]["shape"]["tubes"]["fraction"] == TubeConfig().fraction
    assert generator["shape"]["wall_offset_mm"] == [0.0, 0.4]
    assert ds.manifest["generator"]["shape"]["wall_offset_mm"] == [0.0, 0.0]  # off by default
    assert main([*common[:3], str(tmp_path / "ds_off"), *common[4:], "--n", "2",
                 "--mesh-offset", "0.5", "0.1"]) == 2
    assert "wall_offset_mm" in capsys.readouterr().err
    assert main([*common[:3], str(tmp_path / "ds_neg"), *common[4:], "--n", "2",
                 "--generation-weights", "1", "-1"]) == 2
    assert "generation weights" in capsys.readouterr().err
    # frames from given camera poses (a drive's): recorded in the manifest; a bad file refused
    from app.pipeline.amapt.dataset import camera_pose
    from app.pipeline.amapt.given_poses import save_poses

    poses = np.stack([camera_pose(np.array([0.0, 1.0, z]), np.array([0.0, 0.3, 1.0]), 0.0)
                      for z in (10.0, 20.0)])
    save_poses(tmp_path / "drive.npz", poses, source="a drive")
    given = tmp_path / "ds_given"
    assert main([*common[:3], str(given), *common[4:], "--n", "4", "--poses",
                 str(tmp_path / "drive.npz"), "--poses-fraction", "0.5"]) == 0
    rec = open_dataset(given).manifest["generator"]["given_poses"]
    assert rec["n"] == 2 and rec["fraction"] == 0.5 and rec["source"] == "a drive"
    (tmp_path / "bad.npz").write_text("no poses")
    assert main([*common[:3], str(tmp_path / "ds_bad"), *common[4:], "--n", "2", "--poses",
                 str(tmp_path / "bad.npz")]) == 2
    assert "bad.npz: not a pose file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["dataset", "--help"])
    assert "usage: spreg dataset" in capsys.readouterr().out
