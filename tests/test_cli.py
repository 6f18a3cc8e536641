"""The ``spreg`` command line: help, phantom writing, CT description, errors."""

from __future__ import annotations

import pytest

from app.cli import build_parser, main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in ("demo", "phantom", "plan", "sim", "info"):
        assert name in out


@pytest.mark.parametrize("command", ["demo", "phantom", "plan", "sim", "info"])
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
