"""The Review panel without a browser (a viser server's GUI): where a replay is drawn."""

from __future__ import annotations

import numpy as np
import viser

from app.pipeline.transforms import make_transform, rotation_about_axis, transform_points
from app.sessions import SessionIndex, write_result
from app.ui.review import ReviewPanel
from app.workflow_review import Review
from tests.sessions.synthetic import record_synthetic


def test_a_replay_follows_the_ct_loaded_after_the_session_was_opened(tmp_path):
    folder = record_synthetic(tmp_path / "s", seconds=0.5)[1].folder  # recorded on "plan-3"
    ct_T_em = make_transform(rotation_about_axis([0, 0, 1], 0.3), [10.0, -5.0, 2.0])
    write_result(folder, "registration", {"accepted": True, "ct_T_em": ct_T_em.tolist(),
                                          "rms_mm": 1.2})
    index = SessionIndex(tmp_path)
    index.update(folder)
    loaded = {"plan": "plan-3"}
    review = Review(index, plan_id=lambda: loaded["plan"])
    drawn: list[np.ndarray] = []
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        panel = ReviewPanel(server, review, lambda pts, upto: drawn.append(pts))  # type: ignore[arg-type]
        panel.pick.value = folder.name
        panel.open()
        em = panel.session.em.position_mm
        np.testing.assert_allclose(drawn[-1], transform_points(ct_T_em, em))
        assert "mapped into the loaded CT" in panel.info.content
        loaded["plan"] = "another-ct"  # the physician loads another patient's CT
        panel.seek()
        np.testing.assert_array_equal(drawn[-1], em)  # as recorded, not over its airways
        assert "the CT loaded is another one" in panel.info.content
        loaded["plan"] = "plan-3"
        panel.seek()
        np.testing.assert_allclose(drawn[-1], transform_points(ct_T_em, em))
        panel.session.close()
    finally:
        server.stop()
