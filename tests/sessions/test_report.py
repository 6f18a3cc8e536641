"""The session report on synthetic session folders: figures, comparison, paired stats, HTML."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from app.pipeline.airway_tree import AirwayTree, Branch
from app.pipeline.transforms import make_transform, rotation_about_axis
from app.sessions import SessionError, write_result
from app.sessions._svg import Series, chart, nice_ticks
from app.sessions.report import (
    build_report,
    perception_label,
    report_html,
    session_figures,
    side_by_side,
    write_report,
)
from tests.processes import ended_pid
from tests.sessions.synthetic import record_synthetic

TRUE_CT_T_EM = make_transform(rotation_about_axis([0, 0, 1], 0.3), [10.0, -5.0, 2.0])


def straight_tree() -> AirwayTree:
    """One branch along +z from 0 to 100 mm (0.5 mm apart): distance = radius off the z axis."""
    z = np.arange(0.0, 100.5, 0.5)
    pts = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    tan = np.tile([0.0, 0.0, 1.0], (len(z), 1))
    return AirwayTree((Branch(0, None, (), 0, "Trachea", pts, tan, np.full(len(z), 8.0)),))


def make_session(folder, *, model: str, seed: int, rms: float, offset_mm: float,
                 landmarks: int = 3, time_s: float = 40.0, reg_shift_mm: float = 1.0,
                 truth: bool = True, summary_te: float | None = None, outcome: str = "done"):
    """A recorded synthetic session with registration.json and (optionally) ground truth.

    The true tip runs up the z axis ``offset_mm`` off it (so the path error is exactly
    ``offset_mm``); the registration is the truth shifted by ``reg_shift_mm`` along x (so every
    target error is exactly ``reg_shift_mm``).
    """
    rec, _ = record_synthetic(folder, close=False)
    est = TRUE_CT_T_EM.copy()
    est[0, 3] += reg_shift_mm
    write_result(folder, "registration", {
        "ct_T_em": est.tolist(), "rms_mm": rms,
        "quality": {"residuals_mm": [0.5, 1.5, None, 2.5]}})
    if truth:
        t = np.arange(0.0, 10.0, 0.5)
        pos = np.stack([np.full_like(t, offset_mm), np.zeros_like(t), 5 * t], axis=1)
        write_result(folder, "ground_truth", {
            "ct_T_em": TRUE_CT_T_EM.tolist(),
            "targets_ct": {"RUL": [1.0, 2.0, 3.0], "LLL": [-4.0, 5.0, 60.0]},
            "tip_path": {"t_s": (t + 100).tolist(), "position_ct": pos.tolist()}})
    summary = {"outcome": outcome, "rms_mm": rms, "landmarks_reached": landmarks,
               "completion_time_s": time_s}
    if summary_te is not None:
        summary["target_error_mm"] = summary_te
    rec.close(summary=summary)
    meta_path = folder / "session.json"  # what drove it: as the workstation records it
    meta = json.loads(meta_path.read_text())
    meta["extra"].update(seed=seed, model=model)
    meta_path.write_text(json.dumps(meta))
    return folder


def test_session_figures_known_answers(tmp_path):
    f = session_figures(make_session(tmp_path / "s1", model="amapt", seed=1, rms=1.2,
                                     offset_mm=3.0, reg_shift_mm=2.0),
                        reference=straight_tree())
    assert (f.outcome, f.landmarks_reached, f.completion_time_s) == ("done", 3, 40.0)
    assert f.condition == "amapt" and f.seed == 1 and f.case_id == "case-7"
    assert f.rms_mm == pytest.approx(1.2)
    assert f.target_error_mm == pytest.approx(2.0)  # a 2 mm shift misplaces every target by 2
    assert f.path_error.mean_mm == pytest.approx(3.0) and f.path_error.max_mm == pytest.approx(3)
    np.testing.assert_allclose(f.path_error_mm, 3.0)
    assert f.path_t_s[0] == pytest.approx(100.0)
    np.testing.assert_array_equal(np.isnan(f.residuals_mm), [False, False, True, False])


def test_summary_target_error_wins_and_no_truth_no_path_error(tmp_path):
    f = session_figures(make_session(tmp_path / "s", model="oracle", seed=1, rms=1.0,
                                     offset_mm=1.0, truth=False, summary_te=0.7),
                        reference=straight_tree())
    assert f.target_error_mm == pytest.approx(0.7)
    assert f.path_error is None and f.path_error_mm is None


def test_not_a_session_is_an_error(tmp_path):
    with pytest.raises(SessionError, match="does not exist"):
        session_figures(tmp_path / "nothing")


def test_side_by_side_rows(tmp_path):
    a = session_figures(make_session(tmp_path / "a", model="amapt", seed=1, rms=1.25,
                                     offset_mm=1.0))
    b = session_figures(make_session(tmp_path / "b", model="oracle", seed=1, rms=2.5,
                                     offset_mm=1.0, landmarks=5))
    rows = side_by_side([a, b])
    assert rows[0] == ("", a.session_id, b.session_id)
    by_label = {r[0]: r[1:] for r in rows}
    assert by_label["registration RMS (mm)"] == ("1.25", "2.50")
    assert by_label["landmarks reached"] == ("3", "5")
    assert by_label["path traversal error, mean (mm)"] == ("-", "-")  # no reference given


def _pairs(tmp_path):
    folders = []
    for seed, (ra, rb) in enumerate([(1.0, 2.0), (1.5, 2.0), (0.5, 2.5)]):
        folders.append(make_session(tmp_path / f"a{seed}", model="amapt", seed=seed, rms=ra,
                                    offset_mm=1.0 + seed))
        folders.append(make_session(tmp_path / f"b{seed}", model="oracle", seed=seed, rms=rb,
                                    offset_mm=2.0))
    return folders


def test_report_pairs_the_two_conditions_by_case_and_seed(tmp_path):
    rep = build_report(_pairs(tmp_path), reference=straight_tree())
    la, lb, comps = rep.paired
    assert (la, lb) == ("amapt", "oracle")
    rms = comps["rms_mm"]
    # differences a - b: -1.0, -0.5, -2.0 -> mean -7/6
    assert rms.n == 3 and rms.mean_difference == pytest.approx(-7 / 6)
    assert math.isfinite(rms.t_test_p)
    assert rms.wilcoxon_p == pytest.approx(0.25)  # all 3 one way: the least it can be
    assert any("with 3 pairs the Wilcoxon test cannot reach p < 0.05" in n for n in rep.notes)
    assert comps["path_error_mean_mm"].mean_a == pytest.approx(2.0)  # offsets 1, 2, 3
    mean, sd, n = rep.means["rms_mm"]
    assert n == 6 and mean == pytest.approx(9.5 / 6)


def test_a_repeated_case_and_seed_pairs_the_later_session_with_a_note(tmp_path):
    folders = _pairs(tmp_path)
    folders.append(make_session(tmp_path / "a0-again", model="amapt", seed=0, rms=3.0,
                                offset_mm=1.0))  # recorded after a0: it is the one paired
    rep = build_report(folders, reference=straight_tree())
    rms = rep.paired[2]["rms_mm"]
    assert rms.n == 3 and rms.mean_difference == pytest.approx((1.0 - 0.5 - 2.0) / 3)
    assert any("a0 repeated by a0-again" in n for n in rep.notes)


def test_an_aborted_survey_has_no_completion_time_and_its_pair_is_counted_out(tmp_path):
    folders = _pairs(tmp_path)
    folders[2] = make_session(tmp_path / "a1-aborted", model="amapt", seed=1, rms=1.5,
                              offset_mm=2.0, time_s=300.0, outcome="aborted")  # time limit
    rep = build_report(folders, reference=straight_tree())
    assert rep.means["completion_time_s"][2] == 5  # the 300 s of the abort is not one
    t = rep.paired[2]["completion_time_s"]
    assert (t.n, t.n_dropped) == (2, 1)
    # every completed pair took 40 s: no difference, no test (not p = 0)
    assert t.mean_difference == 0.0 and math.isnan(t.t_test_p)
    html = report_html(rep)
    assert "pairs left out" in html


def test_report_with_explicit_groups(tmp_path):
    folders = _pairs(tmp_path)
    figs = [session_figures(f) for f in folders]
    ids = [f.session_id for f in figs]
    rep = build_report(folders, groups=([ids[0]], [ids[1]]), labels=("first", "second"))
    la, lb, comps = rep.paired
    assert (la, lb) == ("first", "second") and comps["rms_mm"].n == 1
    assert math.isnan(comps["rms_mm"].t_test_p)  # one pair: no test
    with pytest.raises(ValueError, match="equal"):
        build_report(folders, groups=([ids[0]], []))
    with pytest.raises(ValueError, match="no sessions"):
        build_report([])


def test_html_is_self_contained_and_written_atomically(tmp_path):
    rep = build_report(_pairs(tmp_path), reference=straight_tree())
    out = write_report(tmp_path / "out" / "report.html", rep, title="Bench <A & B>")
    html = out.read_text()
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")
    assert "Bench &lt;A &amp; B&gt;" in html
    for caption in ("Table I", "Table II", "Table III", "Path traversal error over time",
                    "Registration residuals per point"):
        assert caption in html
    assert html.count("<svg") == 2 and "<polyline" in html and "<circle" in html
    assert not re.search(r"(src|href)=['\"]?(http|/)", html)  # nothing fetched
    assert [p.name for p in out.parent.iterdir()] == ["report.html"]  # no temporary left


def test_html_without_truth_says_no_data(tmp_path):
    f = make_session(tmp_path / "s", model="amapt", seed=0, rms=1.0, offset_mm=1.0, truth=False)
    html = report_html(build_report([f]))
    assert "no data" in html and "no reference centerline" in html


def test_nice_ticks_and_chart_validation():
    assert nice_ticks(0.0, 9.3) == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
    assert nice_ticks(0.2, 0.2) == [0.2, 0.4, 0.6, 0.8, 1.0, 1.2]
    with pytest.raises(ValueError, match="kind"):
        chart([], title="t", x_label="x", y_label="y", kind="bars")
    with pytest.raises(ValueError, match="equal-length"):
        chart([Series("s", [1, 2], [1])], title="t", x_label="x", y_label="y")


def test_reference_only_for_its_plan(tmp_path):
    folder = make_session(tmp_path / "s", model="amapt", seed=0, rms=1.0, offset_mm=2.0)
    tree = straight_tree()
    same = session_figures(folder, reference=tree, reference_plan_id="plan-3")
    other = session_figures(folder, reference=tree, reference_plan_id="another CT")
    assert same.path_error.mean_mm == pytest.approx(2.0) and other.path_error is None


AMAPT_PERCEPTION = {"kind": "amapt", "model": "amapt_default.pt", "model_sha256": "0123abcd" * 8,
                    "backbone": "resnet18", "image_size": [160, 160], "precision": "int8",
                    "roll_views": 4, "threshold": 0.5}


def test_perception_label_names_the_weights_and_how_they_ran():
    assert perception_label(AMAPT_PERCEPTION) == (
        "amapt_default.pt 0123abcd, resnet18 160 px int8, 4 views")
    assert perception_label({**AMAPT_PERCEPTION, "image_size": [160, 192],  # (H, W)
                             "roll_views": 1}) == (
        "amapt_default.pt 0123abcd, resnet18 192 x 160 px int8, 1 view")
    assert perception_label({**AMAPT_PERCEPTION, "model": None}).startswith("? 0123abcd")
    assert perception_label({"kind": "oracle", "label_size_px": 224}) == "oracle"
    for unusable in (None, "amapt", {}, {"kind": 3}):
        assert perception_label(unusable) == "-"


def test_sessions_show_what_perceived_in_the_table_and_the_html(tmp_path):
    folder = make_session(tmp_path / "a", model="amapt", seed=1, rms=1.0, offset_mm=1.0)
    meta = json.loads((folder / "session.json").read_text())
    meta["extra"]["perception"] = AMAPT_PERCEPTION
    (folder / "session.json").write_text(json.dumps(meta))
    old = make_session(tmp_path / "b", model="oracle", seed=1, rms=1.0, offset_mm=1.0)
    a, b = session_figures(folder), session_figures(old)
    assert a.perception.startswith("amapt_default.pt 0123abcd") and b.perception == "-"
    rows = {r[0]: r[1:] for r in side_by_side([a, b])}
    assert rows["perception"] == (a.perception, "-")
    html = report_html(build_report([folder, old]))
    assert "<th>perception</th>" in html and "resnet18 160 px int8, 4 views" in html


def test_figures_of_a_killed_session_with_an_odd_summary(tmp_path):
    from app.sessions import Status

    folder = record_synthetic(tmp_path / "s", seconds=0.2)[1].folder
    meta = json.loads((folder / "session.json").read_text())
    meta.update(status=Status.RECORDING, summary=["not", "a", "mapping"],
                writer=dict(meta["writer"], pid=ended_pid()))  # as a killed one leaves
    (folder / "session.json").write_text(json.dumps(meta))
    f = session_figures(folder)
    assert f.outcome == Status.INTERRUPTED and f.landmarks_reached is None
