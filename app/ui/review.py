"""The Review tab of one client: recorded sessions listed, replayed, compared and reported.

The list comes from the session index (date, case, outcome, target error, RMS, completion
time). *Open* loads session A; the timeline slider then shows the recorded frame at that
time with the prediction recorded for it drawn over it (reference points, target in yellow)
and the EM trajectory up to it in this browser's 3D view: mapped into the CT by the
registration accepted in that session when it was recorded on the CT loaded now, else as
recorded in the tracker's frame (:meth:`app.workflow_review.Review.replay_frame`; the panel
says which). *Compare* puts A and B side by side;
the report buttons download the HTML report (A vs B, or every listed session) built by
:class:`app.workflow_review.Review`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import viser

from app.pipeline.transforms import transform_points
from app.sessions import PredictionRecord, Session
from app.ui._frames import caption, placeholder, with_reference_points
from app.workflow_review import ReplayFrame, Review, prediction_at

__all__ = ["ReviewPanel", "sessions_table"]

log = logging.getLogger(__name__)


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def sessions_table(review: Review, limit: int = 20) -> tuple[str, list[str]]:
    """A markdown table of the newest sessions and their ids (newest first)."""
    rows = review.entries(limit)
    lines = ["| date (UTC) | case | outcome | target error mm | RMS mm | time s |",
             "|---|---|---|---|---|---|"]
    for e in rows:
        lines.append(f"| {e.created[:19].replace('T', ' ')} | {e.case_id} | {e.outcome} | "
                     f"{_num(e.target_error_mm)} | {_num(e.rms_mm)} | "
                     f"{_num(e.completion_time_s, '.0f')} |")
    if not rows:
        lines.append("| no sessions recorded yet | | | | | |")
    return "\n".join(lines), [e.session_id for e in rows]


def _markdown_table(rows: list[tuple[str, ...]]) -> str:
    head, *body = rows
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in body])


def _prediction_text(p: PredictionRecord | None, names: Mapping[int, str]) -> str:
    if p is None:
        return "no prediction recorded before this time"
    seen = ", ".join(names.get(a, str(a)) for a, v in sorted(p.visible.items()) if v >= 0.5)
    target = "-" if p.target_id is None else names.get(p.target_id, str(p.target_id))
    return (f"Prediction at {p.t_s:.2f} s (frame {p.frame_index}): visible {seen or 'none'}; "
            f"target **{target}**")


class ReviewPanel:
    """See the module docstring. ``show_trajectory(points_em or None, upto)`` draws in 3D;
    ``names()`` gives airway names for the overlay (the current route's, or none)."""

    def __init__(self, client: viser.ClientHandle, review: Review,
                 show_trajectory: Callable[[Any, int], None],
                 names: Callable[[], Mapping[int, str]] = dict) -> None:
        self.client = client
        self.review = review
        self.show_trajectory = show_trajectory
        self.names = names
        self.session: Session | None = None
        self._points: Any = None  # the open session's EM positions in the frame drawn in
        self._placed_for: str | None = None  # the plan loaded when they were placed
        self._frame_note = self._info_head = self._info_notes = ""
        gui = client.gui
        self.table = gui.add_markdown("")
        self.pick = gui.add_dropdown("Session A", ("-",))
        self.other = gui.add_dropdown("Session B", ("-",))
        self._button("Refresh list", self.refresh)
        self._button("Open session", self.open)
        self._button("Compare A and B", self.compare)
        self._button("Download report (A vs B)", lambda: self.download(compare_two=True))
        self._button("Download report (all listed)", lambda: self.download(compare_two=False))
        self.compared = gui.add_markdown("")
        self.info = gui.add_markdown("")
        self.time = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.1, initial_value=0.0)
        self.time.on_update(lambda _: self._guarded(self.seek))
        self.image = gui.add_image(placeholder(("open a session",)), label="Recorded endoscope",
                                   format="jpeg", jpeg_quality=80)
        self.prediction = gui.add_markdown("")
        self.refresh()

    def _button(self, label: str, fn: Callable[[], None]) -> None:
        self.client.gui.add_button(label).on_click(lambda _: self._guarded(fn))

    def _guarded(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception as e:  # a damaged session must not break the page
            log.exception("review failed")
            self.client.add_notification("Review failed", str(e), color="red",
                                         auto_close_seconds=8.0)

    def refresh(self) -> None:
        table, ids = sessions_table(self.review)
        self.table.content = table
        self._ids = ids
        self.pick.options = tuple(ids) or ("-",)
        self.other.options = tuple(ids) or ("-",)
        if len(ids) > 1:
            self.other.value = ids[1]

    def _chosen(self, *dropdowns) -> list[str]:
        ids = [d.value for d in dropdowns]
        if "-" in ids:
            raise ValueError("no session chosen: record one first (Procedure tab)")
        return ids

    def open(self) -> None:
        (sid,) = self._chosen(self.pick)
        if self.session is not None:
            self.session.close()
        s = self.session = self.review.open(sid)
        self._place(s)
        t = s.em.t_s
        t0 = float(t[0]) if len(t) else 0.0
        t1 = float(t[-1]) if len(t) else 1.0
        self.time.min, self.time.max = round(t0, 1), round(max(t1, t0 + 0.1), 1)
        self.time.value = self.time.min
        summary = s.summary
        notes = "".join(f"\n- note: {n}" for n in s.notes)
        reg = s.results.get("registration", {})
        self._info_head = (
            f"**{sid}**: status {s.status}, outcome {summary.get('outcome', '-')}; "
            f"{len(s.em)} EM samples, {len(s.frames)} frames, {len(s.predictions)} "
            f"predictions; RMS {_num(reg.get('rms_mm'))} mm. 3D (purple): ")
        self._info_notes = notes
        self._show_info()
        self.seek()

    def _place(self, s: Session) -> None:
        """Map the session's EM positions into the frame they are drawn in, for the plan
        loaded now (:meth:`Review.replay_frame`)."""
        self._placed_for = self.review.plan_id()
        frame: ReplayFrame = self.review.replay_frame(s)
        pts = s.em.position_mm
        self._points = pts if frame.ct_T_em is None else transform_points(frame.ct_T_em, pts)
        self._frame_note = frame.note

    def _show_info(self) -> None:
        self.info.content = self._info_head + self._frame_note + self._info_notes

    def compare(self) -> None:
        a, b = self._chosen(self.pick, self.other)
        self.compared.content = _markdown_table(self.review.compare(a, b))

    def download(self, *, compare_two: bool) -> None:
        ids = self._chosen(self.pick, self.other) if compare_two else list(self._ids)
        f = self.review.report(ids, compare_two=compare_two)
        self.client.send_file_download(f.filename, f.content, save_immediately=True)

    def seek(self) -> None:
        s = self.session
        if s is None:
            return
        if self.review.plan_id() != self._placed_for:  # another CT loaded since it was opened
            self._place(s)
            self._show_info()
        t = float(self.time.value)
        upto = int(np.searchsorted(s.em.t_s, t, side="right"))
        self.show_trajectory(self._points, upto)
        frame = s.frame_at(t) if len(s.frames) else None
        names = self.names()
        pred = prediction_at(s, t, None if frame is None else frame.index)
        if frame is None:
            self.image.image = placeholder(("no frame recorded", f"before {t:.1f} s"))
        else:
            img = frame.image
            if pred is not None:
                img = with_reference_points(img, pred.reference_points_cam_mm, names,
                                            pred.target_id)
            self.image.image = caption(img, f"t = {frame.t_s:.2f} s")
        self.prediction.content = _prediction_text(pred, names)
