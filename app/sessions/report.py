"""Session figures, side-by-side comparison and a self-contained HTML report (no UI).

Per session (:func:`session_figures`), from its folder alone:

- outcome, landmarks reached, completion time (``session.json``'s summary);
- what perceived (``extra.perception``: the AMAPT weights, their digest, input size, backbone
  precision and roll views, or the oracle), :func:`perception_label`;
- registration RMS and per-point residuals (``registration.json``, ``quality.residuals_mm``);
- target error: the summary's (the workstation's, simulation only), else the one in
  ``registration.json``, else computed from ``ground_truth.json`` (the simulator's true
  ``ct_T_em`` and targets) with :func:`app.pipeline.metrics.target_errors_mm`;
- path traversal error over time (the paper's Fig. 4a), when ``ground_truth.json`` holds the
  true tip path and a reference centerline (an :class:`~app.pipeline.airway_tree.AirwayTree`:
  the phantom's truth or the plan) is given: :func:`app.pipeline.metrics.path_traversal_error`.

:func:`build_report` gathers a selection, its means and SDs, and, between two conditions (two
lists of sessions paired in order, or the two perceivers of the selection paired by case and
seed), paired statistics per figure (:func:`app.pipeline.metrics.compare_paired`): the
paper's Tables I-III. :func:`report_html` renders it with inline SVG plots (Figs. 4a and 7);
:func:`write_report` writes it atomically.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from html import escape
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.atomic import write_text_atomic
from app.pipeline.metrics import (
    PairedComparison,
    PathError,
    compare_paired,
    path_traversal_error,
    target_errors_mm,
)
from app.sessions._svg import Series, chart
from app.sessions.reader import (
    finite_number,
    read_session_json,
    session_status,
    summary_figures,
)

__all__ = ["METRICS", "Report", "SessionFigures", "build_report", "format_metric",
           "perception_label", "report_html", "session_figures", "side_by_side", "write_report"]


@dataclass(frozen=True, eq=False)
class SessionFigures:
    """The figures of one session; None where the session does not tell.

    ``condition`` is what drove it (the workstation's model, or the survey's perceiver);
    ``perception`` the perceiver in detail (:func:`perception_label`; "-" when not recorded);
    ``path_t_s``/``path_error_mm`` the true tip's distance to the reference centerline over
    time (simulation only); ``residuals_mm`` DA-ICP's per-point residuals.
    """

    session_id: str
    case_id: str
    created: str
    condition: str
    seed: int | None
    outcome: str
    landmarks_reached: int | None
    completion_time_s: float | None
    rms_mm: float | None
    target_error_mm: float | None
    path_error: PathError | None = None
    path_t_s: NDArray[np.float64] | None = None
    path_error_mm: NDArray[np.float64] | None = None
    residuals_mm: NDArray[np.float64] | None = None
    perception: str = "-"

    @property
    def path_error_mean_mm(self) -> float | None:
        return None if self.path_error is None else self.path_error.mean_mm


#: The compared figures: (attribute, label, format).
METRICS: tuple[tuple[str, str, str], ...] = (
    ("landmarks_reached", "landmarks reached", "d"),
    ("completion_time_s", "completion time (s)", ".1f"),
    ("rms_mm", "registration RMS (mm)", ".2f"),
    ("target_error_mm", "target error (mm)", ".2f"),
    ("path_error_mean_mm", "path traversal error, mean (mm)", ".2f"),
)


def format_metric(value: float | None, fmt: str) -> str:
    """``value`` in ``fmt`` ("-" for None/NaN)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(int(value) if fmt == "d" else float(value), fmt)


def _json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) else None




def perception_label(perception: object) -> str:
    """One line for a session's ``extra.perception`` (what
    :func:`app.pipeline.perception.describe_perceiver` recorded): for AMAPT the weights file,
    the first 8 hex digits of its SHA-256, the backbone, input size, backbone precision and
    roll views, e.g. ``"amapt_default.pt 1a2b3c4d, resnet18 160 px float32, 4 views"``; the
    kind for anything else (``"oracle"``); "-" when nothing usable was recorded."""
    if not isinstance(perception, dict) or not isinstance(perception.get("kind"), str):
        return "-"
    if perception["kind"] != "amapt":
        return perception["kind"]
    sha = perception.get("model_sha256")
    size = perception.get("image_size")
    model = perception.get("model")
    parts = [(model if isinstance(model, str) and model else "?")
             + (f" {sha[:8]}" if isinstance(sha, str) and sha else "")]
    net = " ".join(str(x) for x in (
        perception.get("backbone"),  # the input size as width x height
        (" x ".join(str(v) for v in dict.fromkeys(reversed(size))) + " px")
        if isinstance(size, list) and size else None,
        perception.get("precision")) if x)
    if net:
        parts.append(net)
    views = perception.get("roll_views")
    if isinstance(views, int) and not isinstance(views, bool):
        parts.append(f"{views} view{'s' if views != 1 else ''}")
    return ", ".join(parts)


def _target_error(recorded: float | None, reg: dict | None, truth: dict | None
                  ) -> float | None:
    for v in (recorded, finite_number((reg or {}).get("target_error_mm"))):
        if v is not None:
            return v
    if reg is None or truth is None or not truth.get("targets_ct") or "ct_T_em" not in reg:
        return None
    targets = np.array(list(truth["targets_ct"].values()), dtype=np.float64)
    return float(target_errors_mm(np.array(reg["ct_T_em"]), np.array(truth["ct_T_em"]),
                                  targets).mean())


def session_figures(folder: str | os.PathLike, *, reference: AirwayTree | None = None,
                    reference_plan_id: str | None = None) -> SessionFigures:
    """The figures of the session in ``folder`` (see the module docstring).

    ``reference`` is used for the path error only for sessions of ``reference_plan_id``
    (their ``plan_id``), or for every session when that is None.

    Raises
    ------
    app.sessions.SessionError
        If ``folder`` is not a readable session.
    """
    p = Path(folder)
    meta = read_session_json(p)
    extra = meta.get("extra") or {}
    reg = _json(p / "registration.json")
    truth = _json(p / "ground_truth.json")
    figures = summary_figures(meta, reg)
    residuals = None
    if reg is not None and isinstance(reg.get("quality"), dict):
        r = reg["quality"].get("residuals_mm")
        if isinstance(r, list) and r:
            residuals = np.array([math.nan if v is None else v for v in r], dtype=np.float64)
    path_err = t_s = err = None
    tip = (truth or {}).get("tip_path") or {}
    if reference_plan_id is not None and meta.get("plan_id") != reference_plan_id:
        reference = None
    if reference is not None and tip.get("position_ct"):
        pos = np.asarray(tip["position_ct"], dtype=np.float64).reshape(-1, 3)
        t_s = np.asarray(tip.get("t_s", ()), dtype=np.float64).reshape(-1)
        if len(t_s) != len(pos):  # no times (a hand-made file): no error-over-time curve
            t_s = np.zeros(0)
        err = reference.nearest(pos).distance_mm
        path_err = path_traversal_error(pos, reference)
    seed = extra.get("seed", extra.get("sim_seed"))
    return SessionFigures(
        session_id=str(meta.get("session_id") or p.name), case_id=str(meta.get("case_id", "")),
        created=str(meta.get("created", "")),
        condition=str(extra.get("model") or extra.get("perceiver") or extra.get("backend")
                      or "-"),
        seed=seed if isinstance(seed, int) else None,
        outcome=figures.outcome or session_status(meta) or "-",
        landmarks_reached=figures.landmarks_reached,
        completion_time_s=figures.completion_time_s, rms_mm=figures.rms_mm,
        target_error_mm=_target_error(figures.target_error_mm, reg, truth),
        path_error=path_err,
        path_t_s=t_s, path_error_mm=err, residuals_mm=residuals,
        perception=perception_label(extra.get("perception")))


def side_by_side(figures: Sequence[SessionFigures]) -> list[tuple[str, ...]]:
    """Rows (figure, value per session): the comparison table, header row first."""
    rows = [("", *(f.session_id for f in figures)),
            ("case", *(f.case_id for f in figures)),
            ("condition", *(f.condition for f in figures)),
            ("perception", *(f.perception for f in figures)),
            ("outcome", *(f.outcome for f in figures))]
    for attr, label, fmt in METRICS:
        rows.append((label, *(format_metric(getattr(f, attr), fmt) for f in figures)))
    return rows


@dataclass(frozen=True, eq=False)
class Report:
    """A selection of sessions, its statistics and (optionally) a paired comparison.

    ``means`` maps each metric attribute to (mean, SD, n) over the sessions that have it;
    ``paired`` is (label A, label B, {attribute: PairedComparison}) or None.
    """

    figures: tuple[SessionFigures, ...]
    means: dict[str, tuple[float, float, int]]
    paired: tuple[str, str, dict[str, PairedComparison]] | None = None
    notes: tuple[str, ...] = field(default=())


def _means(figures: Sequence[SessionFigures]) -> dict[str, tuple[float, float, int]]:
    out = {}
    for attr, _, _ in METRICS:
        v = np.array([getattr(f, attr) for f in figures if getattr(f, attr) is not None],
                     dtype=np.float64)
        if len(v):
            out[attr] = (float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else math.nan,
                         len(v))
    return out


def _paired(a: Sequence[SessionFigures], b: Sequence[SessionFigures]
            ) -> dict[str, PairedComparison]:
    out = {}
    for attr, _, _ in METRICS:  # a figure missing on either side (a failed case) is None:
        c = compare_paired([getattr(f, attr) for f in a],  # left out, and counted
                           [getattr(f, attr) for f in b])
        if c.n:
            out[attr] = c
    return out


def _pair_by_condition(figures: Sequence[SessionFigures]):
    conditions = sorted({f.condition for f in figures})
    if len(conditions) != 2:
        return None
    key: dict[str, dict[tuple, SessionFigures]] = {c: {} for c in conditions}
    repeats: list[str] = []
    for f in sorted(figures, key=lambda f: f.created):  # the latest of repeats is paired
        seen = key[f.condition].get((f.case_id, f.seed))
        if seen is not None:
            repeats.append(f"{f.condition}: {seen.session_id} repeated by {f.session_id} (case "
                           f"{f.case_id}, seed {f.seed}); the later one is paired")
        key[f.condition][(f.case_id, f.seed)] = f
    common = sorted(set(key[conditions[0]]) & set(key[conditions[1]]), key=str)
    if not common:
        return None
    return (conditions[0], conditions[1], [key[conditions[0]][k] for k in common],
            [key[conditions[1]][k] for k in common], repeats)


def build_report(folders: Sequence[str | os.PathLike], *, reference: AirwayTree | None = None,
                 reference_plan_id: str | None = None,
                 groups: tuple[Sequence[str], Sequence[str]] | None = None,
                 labels: tuple[str, str] = ("A", "B")) -> Report:
    """The report over the sessions in ``folders``.

    ``groups`` names two equal-length lists of session ids compared pair by pair (A[i] with
    B[i]); without it, a selection driven by exactly two conditions is compared across them,
    paired by case and seed.
    """
    if not folders:
        raise ValueError("no sessions selected for the report")
    figures = tuple(session_figures(f, reference=reference, reference_plan_id=reference_plan_id)
                    for f in folders)
    by_id = {f.session_id: f for f in figures}
    paired, notes = None, []
    if groups is not None:
        a_ids, b_ids = groups
        if len(a_ids) != len(b_ids) or not a_ids:
            raise ValueError(f"groups must be two equal, non-empty lists of session ids, got "
                             f"{len(a_ids)} and {len(b_ids)}")
        missing = [s for s in (*a_ids, *b_ids) if s not in by_id]
        if missing:
            raise ValueError(f"sessions not in the selection: {', '.join(missing)}")
        paired = (labels[0], labels[1], _paired([by_id[s] for s in a_ids],
                                                [by_id[s] for s in b_ids]))
    else:
        found = _pair_by_condition(figures)
        if found is not None:
            ca, cb, fa, fb, repeats = found
            paired = (ca, cb, _paired(fa, fb))
            notes.append(f"{ca} vs {cb}: {len(fa)} pairs of sessions with the same case and "
                         "seed")
            notes.extend(repeats)
    if paired is not None:
        few = sorted({c.n for c in paired[2].values() if 2 <= c.n <= 5})
        if few:  # its smallest two-sided p is 2 / 2**n: 0.0625 for 5 pairs
            least = ", ".join(f"{2 / 2 ** n:.3g} for {n}" for n in few)
            notes.append(f"with {' or '.join(map(str, few))} pairs the Wilcoxon test cannot "
                         "reach p < 0.05 whatever the differences (its smallest two-sided p "
                         f"is 2 / 2^n: {least}); a p above 0.05 does not show the two alike")
    if reference is None:
        notes.append("path traversal error left out: no reference centerline was given")
    elif any(f.path_error is None for f in figures):
        notes.append("path traversal error only for simulated sessions of the reference's CT")
    return Report(figures, _means(figures), paired, tuple(notes))


# ---------------------------------------------------------------------- HTML
_STYLE = ("body{font-family:sans-serif;margin:2em;color:#222}table{border-collapse:collapse;"
          "margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
          "th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}"
          "figure{margin:1em 0}figcaption{font-size:90%;color:#555}")


def _table(rows: Sequence[Sequence[str]], caption: str) -> str:
    head = "".join(f"<th>{escape(c)}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in r) + "</tr>"
                   for r in rows[1:])
    return f"<table><caption>{escape(caption)}</caption><tr>{head}</tr>{body}</table>"


def _p(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v:.3g}"


def report_html(report: Report, *, title: str = "SpReg session report",
                generated: datetime | None = None) -> str:
    """The report as one self-contained HTML page (tables, inline SVG plots)."""
    when = (generated or datetime.now(UTC)).isoformat(timespec="seconds")
    figs = report.figures
    table1 = [("session", "case", "condition", "perception", "outcome",
               *(label for _, label, _ in METRICS))]
    table1 += [(f.session_id, f.case_id, f.condition, f.perception, f.outcome,
                *(format_metric(getattr(f, a), fmt) for a, _, fmt in METRICS)) for f in figs]
    table2 = [("figure", "mean", "SD", "n")]
    table2 += [(label, format_metric(report.means[a][0], ".2f"),
                format_metric(report.means[a][1], ".2f"), str(report.means[a][2]))
               for a, label, _ in METRICS if a in report.means]
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{escape(title)}</title>"
             f"<style>{_STYLE}</style></head><body><h1>{escape(title)}</h1>"
             f"<p>{len(figs)} sessions; generated {escape(when)}. Target and path errors "
             "come from the simulator's hidden truth (simulation only).</p>",
             _table(table1, "Table I. Per-session figures"),
             _table(table2, "Table II. Means over the selection")]
    if report.paired is not None:
        la, lb, comps = report.paired
        table3 = [("figure", "n", "pairs left out", f"mean {la}", f"mean {lb}",
                   f"mean {la} - {lb}", "SD of difference", "paired t-test p", "Wilcoxon p")]
        table3 += [(label, str(c.n), str(c.n_dropped), f"{c.mean_a:.2f}", f"{c.mean_b:.2f}",
                    f"{c.mean_difference:.2f}", format_metric(c.sd_difference, ".2f"),
                    _p(c.t_test_p), _p(c.wilcoxon_p))
                   for a, label, _ in METRICS if (c := comps.get(a)) is not None]
        parts.append(_table(table3, f"Table III. Paired comparison, {la} vs {lb}"))
    parts += [f"<p><em>{escape(n)}</em></p>" for n in report.notes]
    path_series = [Series(f.session_id, f.path_t_s - f.path_t_s[0], f.path_error_mm)
                   for f in figs if f.path_error_mm is not None and len(f.path_t_s)]
    parts.append("<figure>" + chart(path_series, title="Path traversal error over time",
                                    x_label="time since start (s)", y_label="error (mm)")
                 + "<figcaption>Fig. 4a style: distance of the true tip to the reference "
                   "centerline.</figcaption></figure>")
    res_series = [Series(f.session_id, np.arange(len(f.residuals_mm)), f.residuals_mm)
                  for f in figs if f.residuals_mm is not None]
    parts.append("<figure>" + chart(res_series, title="Registration residuals per point",
                                    x_label="trajectory point", y_label="residual (mm)",
                                    kind="points")
                 + "<figcaption>Fig. 7 style: DA-ICP residual of each registered EM point."
                   "</figcaption></figure></body></html>\n")
    return "".join(parts)


def write_report(path: str | os.PathLike, report: Report, **html_options) -> Path:
    """Write :func:`report_html` to ``path`` atomically (a reader never sees half a file)."""
    return write_text_atomic(path, report_html(report, **html_options))
