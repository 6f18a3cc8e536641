"""The Procedure panel without a browser: the Drive step's state line, which buttons may act."""

from __future__ import annotations

from app.pipeline.phantom import SIZES, PhantomConfig, cached_phantom
from app.ui import panels
from app.ui.panels import drive_markdown
from app.workflow import DriveView, Step, StepStatus, Workflow
from tests.workflow_fakes import ScriptedBackend


def _drive(**kw) -> DriveView:
    base = dict(state="running", mode="advance", target_name="RUL",
                landmarks_reached=("Carina", "RMB"), progress=0.2, elapsed_s=12.4,
                n_em_samples=248, reason=None, speed=1.0, real_time_factor=None)
    return DriveView(**{**base, **kw})


def test_the_drive_line_says_where_it_is_and_what_it_reached():
    assert drive_markdown(None) == ""
    text = drive_markdown(_drive())
    assert text.startswith("State **running** (advance), toward RUL; 12 s, 248 EM samples")
    assert text.endswith("landmarks reached: Carina, RMB")
    assert "Reason: watchdog" in drive_markdown(_drive(state="stopped", reason="watchdog: x"))


def test_a_world_that_waits_for_perception_says_its_pace():
    assert "real time" not in drive_markdown(_drive(real_time_factor=0.97))  # kept up
    slow = drive_markdown(_drive(real_time_factor=0.1, speed=2.0))
    assert "has run at 0.20 x real time on average (asked: 2 x): it waits for the autopilot" in slow
    assert "simulated seconds" in slow
    done = drive_markdown(_drive(state="done", real_time_factor=0.15,
                                 reason="every landmark reached"))
    assert "world ran at 0.15 x real time" in done
    assert done.endswith("Outcome: every landmark reached")


def test_step_buttons_are_enabled_only_when_their_step_can_act(tmp_path, monkeypatch):
    monkeypatch.setenv("SPREG_CACHE", str(tmp_path / "cache"))
    folder = cached_phantom(PhantomConfig(seed=0, spacing_mm=SIZES["small"]))
    wf = Workflow(ct_roots=[folder], sessions_root=tmp_path / "s", backend=ScriptedBackend())
    wf.client_joined(1)
    wf.request_control(1)
    snap = wf.snapshot()
    assert not panels._can_plan(snap) and not panels._can_start(snap)
    assert not panels._pending(snap) and not panels._accepted(snap)
    wf.load_ct_path(1, str(folder / "dicom"))
    assert wf.wait_idle(60) and wf.snapshot().step(Step.LOAD_CT).status is StepStatus.DONE
    snap = wf.snapshot()
    assert panels._can_plan(snap) and not panels._can_prepare(snap)
    assert not panels._driving(snap) and not panels._can_register(snap)
