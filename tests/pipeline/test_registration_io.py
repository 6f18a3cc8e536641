"""Trajectory and centerline CSVs, and the registration result JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.pipeline.registration import RegistrationError, da_icp
from app.pipeline.registration_io import (
    read_centerline_csv,
    read_trajectory_csv,
    result_to_dict,
    write_result_json,
)
from app.pipeline.transforms import matrix_to_quaternion, rotation_about_axis

HEADER = "t,x,y,z,qw,qx,qy,qz"


def test_trajectory_round_trip_with_dropouts_and_validity(tmp_path):
    r = rotation_about_axis([0, 1, 0], 0.3)
    q = matrix_to_quaternion(r)
    p = tmp_path / "traj.csv"
    p.write_text(f"{HEADER},quality,valid\n"
                 f"0.00,1,2,3,{q[0]},{q[1]},{q[2]},{q[3]},0.9,1\n"
                 "0.05,nan,nan,nan,nan,nan,nan,nan,,0\n"
                 f"0.10,1.5,2,3,{q[0]},{q[1]},{q[2]},{q[3]},0.8,0\n"
                 f"0.15,2,2,3,{q[0]},{q[1]},{q[2]},{q[3]},0.7,1\n")
    t = read_trajectory_csv(p)
    np.testing.assert_allclose(t.t_s, [0, 0.05, 0.1, 0.15])
    assert t.valid.tolist() == [True, False, False, True]
    np.testing.assert_allclose(t.positions_em[3], [2, 2, 3])
    z = t.tool_z_em()
    np.testing.assert_allclose(z[0], r[:, 2], atol=1e-12)  # the sensor's +z column
    assert np.all(np.isnan(z[1]))
    assert t.quality[0] == pytest.approx(0.9) and np.isnan(t.quality[1])


def test_trajectory_without_optional_columns(tmp_path):
    p = tmp_path / "traj.csv"
    p.write_text(f"{HEADER}\n0,1,2,3,1,0,0,0\n1,4,5,6,1,0,0,0\n")
    t = read_trajectory_csv(p)
    assert t.valid.all() and np.isnan(t.quality).all()


def test_a_trajectory_of_positions_only_has_no_directions(tmp_path):
    # a tracker that exports positions only (no orientation): registered by position alone
    p = tmp_path / "traj.csv"
    p.write_text("t,x,y,z\n0,1,2,3\n0.05,4,5,6\n0.1,,5,6\n")
    t = read_trajectory_csv(p)
    assert t.valid.tolist() == [True, True, False] and not t.has_orientation
    assert t.directions_em() is None and "no quaternion columns" in t.notes[0]
    with_q = tmp_path / "q.csv"
    with_q.write_text(f"{HEADER}\n0,1,2,3,1,0,0,0\n")
    assert read_trajectory_csv(with_q).directions_em().shape == (1, 3)


@pytest.mark.parametrize(("text", "message"), [
    ("", "empty file"),
    ("t,x,y,z,qw,qx,qy\n0,1,2,3,1,0,0\n", "qw, qx, qy without qz"),
    ("t,x,y\n0,1,2\n", "missing column.*z"),
    (f"{HEADER}\n0,1,2,three,1,0,0,0\n", "line 2, column z: 'three' is not a number"),
    (f"{HEADER}\n0,1,2,3,1,0,0,0\n1,1,2\n2,1,2,3,1,0,0,0\n", "line 3: 3 cells"),
    (f"{HEADER}\n1,1,2,3,1,0,0,0\n0.5,1,2,3,1,0,0,0\n", "line 3: time goes backwards"),
    (f"{HEADER}\n,1,2,3,1,0,0,0\n", "line 2: every sample needs a time"),
])
def test_bad_trajectory_files_name_the_problem(tmp_path, text, message):
    p = tmp_path / "traj.csv"
    p.write_text(text)
    with pytest.raises(RegistrationError, match=message):
        read_trajectory_csv(p)


def test_a_cut_short_last_row_is_dropped_with_a_note_and_a_bom_is_read(tmp_path):
    p = tmp_path / "traj.csv"
    text = f"\ufeff{HEADER}\n0,1,2,3,1,0,0,0\n0.05,1,2,3,1,0,0,0\n0.1,1,2"  # Excel's BOM
    p.write_text(text, encoding="utf-8")
    traj = read_trajectory_csv(p)
    assert traj.t_s.tolist() == [0.0, 0.05]
    assert traj.notes == ("dropped the last row (3 of 8 cells: file cut short)",)


def test_missing_file():
    with pytest.raises(RegistrationError, match="trajectory file not found"):
        read_trajectory_csv("/nonexistent/traj.csv")


def _centerline_text(n=20):
    rows = ["x,y,z,dx,dy,dz,branch_id,generation"]
    for i in range(n):
        rows.append(f"0,0,{-i},0,0,-2,{0 if i < 12 else 1},{0 if i < 12 else 1}")
    return "\n".join(rows) + "\n"


def test_centerline_reading_normalises_and_finds_the_trachea(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text(_centerline_text())
    c = read_centerline_csv(p)
    np.testing.assert_allclose(c.directions, np.tile([0, 0, -1.0], (20, 1)))
    assert c.trachea().shape == (12, 3)
    assert c.trachea()[0, 2] == 0.0  # from the top down
    assert c.branch_ids.tolist().count(1) == 8
    lines = _centerline_text().splitlines()
    p.write_text("\n".join([lines[0], *lines[12:0:-1], *lines[13:]]) + "\n")  # carina up
    np.testing.assert_allclose(read_centerline_csv(p).trachea()[:, 2], -np.arange(12.0))


@pytest.mark.parametrize(("edit", "message"), [
    (lambda s: s.replace("0,0,-3,0,0,-2", "0,0,-3,0,0,0"), "line 5: zero direction"),
    (lambda s: s.replace("0,0,-3,0,0,-2", "0,nan,-3,0,0,-2"), "line 5: empty or non-finite"),
    (lambda s: "\n".join(s.splitlines()[:5]) + "\n", "only 4 centerline points"),
])
def test_bad_centerline_files_name_the_problem(tmp_path, edit, message):
    p = tmp_path / "c.csv"
    p.write_text(edit(_centerline_text()))
    with pytest.raises(RegistrationError, match=message):
        read_centerline_csv(p)


def test_result_json_is_complete_and_atomic(tmp_path):
    rng = np.random.default_rng(0)
    s = np.linspace(0, 1, 300)
    # a planar Y: enough shape for a unique fit
    c = np.concatenate([np.column_stack([0 * s, 0 * s, -60 * s]),
                        np.column_stack([30 * s, 0 * s, -60 - 30 * s]),
                        np.column_stack([-30 * s, 10 * s, -60 - 30 * s])])
    t = np.eye(4)
    t[:3, 3] = [5.0, -3.0, 2.0]
    traj = c - t[:3, 3] + rng.normal(0, 0.2, c.shape)
    res = da_icp(traj, c, config=None)
    out = write_result_json(tmp_path / "RESULT.json", res)
    d = json.loads(out.read_text())
    m = np.array(d["ct_T_em"])
    assert m.shape == (4, 4) and m[3].tolist() == [0, 0, 0, 1]
    for key in ("rms_mm", "confidence", "reasons", "quality", "from_frame", "to_frame", "units"):
        assert key in d
    assert d["from_frame"] == "em" and d["to_frame"] == "ct" and d["coordinate_system"] == "LPS"
    assert len(d["quality"]["residuals_mm"]) == res.n_points
    assert [p.name for p in tmp_path.iterdir()] == ["RESULT.json"]  # no temp file left
    assert result_to_dict(res)["confidence"] in ("high", "low")
