"""The shipped AMAPT weights fit the plan of the demo's phantom, as planned by this code: a
change to CT loading or planning that alters that tree would silently demote the demo to the
oracle (the weights are refused on any other tree)."""

from __future__ import annotations

from app.pipeline.phantom import PhantomConfig, cached_phantom
from app.pipeline.plan import make_plan
from app.pipeline.volume import load_ct
from app.survey import check_weights_fit_plan
from app.workflow_backend import DEFAULT_WEIGHTS


def test_the_shipped_weights_fit_the_demo_phantoms_plan(tmp_path, monkeypatch):
    assert DEFAULT_WEIGHTS.is_file(), "data/amapt_default.pt is shipped with the code"
    monkeypatch.setenv("SPREG_CACHE", str(tmp_path))
    plan = make_plan(load_ct(cached_phantom(PhantomConfig(seed=0)) / "dicom"))  # as the demo
    check_weights_fit_plan(DEFAULT_WEIGHTS, plan)  # raises WeightsPlanMismatch otherwise
