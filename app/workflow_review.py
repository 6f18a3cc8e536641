"""The Review tab's work, UI-free: recorded sessions compared, reported and replayed.

:class:`Review` reads the session index and folders (never the running procedure): it
compares two sessions side by side (:func:`app.sessions.report.side_by_side`), builds the
HTML report of a selection (:mod:`app.sessions.report`; written atomically under
``<sessions root>/reports/`` and returned for download), and, for the replay, finds the
recorded prediction of the frame shown at a time (:func:`prediction_at`) and the frame its EM
trajectory is drawn in (:meth:`Review.replay_frame`).

The path traversal error needs a reference centerline; ``reference()`` gives the current
one (the phantom's truth when the CT is a phantom, else the plan) and the plan id of the CT it
belongs to, so that only that CT's sessions are measured against it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
from numpy.typing import NDArray

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.atomic import write_bytes_atomic
from app.pipeline.transforms import check_transform
from app.sessions import PredictionRecord, Session, SessionEntry, SessionIndex, load_session
from app.sessions.report import build_report, report_html, session_figures, side_by_side
from app.workflow_export import ExportFile

__all__ = ["REPORTS_FOLDER", "Reference", "Review", "ReplayFrame", "prediction_at"]

#: Folder (under the sessions root) where reports are kept.
REPORTS_FOLDER = "reports"

Reference = Callable[[], tuple[AirwayTree | None, str | None]]


def _no_reference() -> tuple[AirwayTree | None, str | None]:
    return None, None


def _no_plan() -> str | None:
    return None


@dataclass(frozen=True)
class ReplayFrame:
    """Where a replayed trajectory is drawn: ``ct_T_em`` maps the session's EM samples into
    the loaded CT (None: drawn as recorded, in the tracker's frame) and ``note`` says why."""

    ct_T_em: NDArray[np.float64] | None
    note: str


def prediction_at(session: Session, t_s: float, frame_index: int | None = None
                  ) -> PredictionRecord | None:
    """The recorded prediction for camera frame ``frame_index`` if there is one, else the
    last prediction made at or before ``t_s`` (None before the first)."""
    preds = session.predictions
    if not preds:
        return None
    if frame_index is not None:
        for p in preds:  # predictions are few per frame and in order
            if p.frame_index == frame_index:
                return p
    times = np.array([p.t_s for p in preds])
    k = int(np.searchsorted(times, t_s, side="right")) - 1
    return None if k < 0 else preds[k]


class Review:
    """See the module docstring."""

    def __init__(self, index: SessionIndex, reference: Reference = _no_reference,
                 plan_id: Callable[[], str | None] = _no_plan) -> None:
        self.index = index
        self.reference = reference
        self.plan_id = plan_id

    def replay_frame(self, session: Session) -> ReplayFrame:
        """The frame to draw ``session``'s trajectory in: the loaded CT, through the
        registration accepted in that session, when the session was recorded on the CT now
        loaded (its ``plan_id``); the tracker's own frame otherwise (no accepted registration,
        another CT or none, or a damaged transform), so that a trajectory is never drawn over
        an airway it was not registered to."""
        reg = session.results.get("registration") or {}
        if not reg.get("accepted") or "ct_T_em" not in reg:
            return ReplayFrame(None, "no registration was accepted in this session: the "
                               "trajectory is drawn as recorded, in the tracker's frame")
        current = self.plan_id()
        recorded = session.meta.get("plan_id")
        if current is None or recorded is None or recorded != current:
            where = "no CT is planned" if current is None else "the CT loaded is another one"
            return ReplayFrame(None, f"{where} (the session's plan {recorded or 'unknown'}): "
                               "the trajectory is drawn as recorded, in the tracker's frame")
        try:
            ct_T_em = check_transform(np.asarray(reg["ct_T_em"], dtype=np.float64), "ct_T_em")
        except (TypeError, ValueError) as e:
            return ReplayFrame(None, f"the session's registration is damaged ({e}): the "
                               "trajectory is drawn as recorded, in the tracker's frame")
        rms = reg.get("rms_mm")
        rms_text = f" (RMS {rms:.2f} mm)" if isinstance(rms, (int, float)) else ""
        return ReplayFrame(ct_T_em, "the trajectory is mapped into the loaded CT by the "
                           f"registration accepted in this session{rms_text}")

    def entries(self, limit: int = 20) -> list[SessionEntry]:
        """The newest indexed sessions, newest first."""
        return self.index.list(limit=limit)

    def open(self, session_id: str) -> Session:
        """The recorded session (close it when done)."""
        return load_session(self.index.folder_of(session_id))

    def compare(self, a: str, b: str) -> list[tuple[str, ...]]:
        """The side-by-side table of sessions ``a`` and ``b`` (header row first)."""
        tree, plan_id = self.reference()
        return side_by_side([session_figures(self.index.folder_of(s), reference=tree,
                                             reference_plan_id=plan_id) for s in (a, b)])

    def report(self, session_ids: Sequence[str], *, compare_two: bool = False,
               when: datetime | None = None) -> ExportFile:
        """The HTML report of ``session_ids``; with ``compare_two`` the first two are also
        compared pair-wise (Table III with n = 1). Kept in ``reports/`` and returned."""
        ids = list(dict.fromkeys(session_ids))
        if not ids:
            raise ValueError("no sessions to report on: record one first")
        if compare_two and len(ids) != 2:
            raise ValueError("choose two different sessions to compare")
        tree, plan_id = self.reference()
        rep = build_report([self.index.folder_of(s) for s in ids], reference=tree,
                           reference_plan_id=plan_id,
                           groups=([ids[0]], [ids[1]]) if compare_two else None,
                           labels=(ids[0], ids[1]) if compare_two else ("A", "B"))
        now = when or datetime.now(UTC)
        html = report_html(rep, title="SpReg session report", generated=now)
        name = f"spreg_report_{now.strftime('%Y%m%d-%H%M%S')}_{len(ids)}_sessions.html"
        data = html.encode("utf-8")
        write_bytes_atomic(self.index.root / REPORTS_FOLDER / name, data)
        return ExportFile(name, data, "text/html")
