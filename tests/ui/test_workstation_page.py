"""The browser workstation in a real browser (Debian's chromium driven by playwright).

One server on the small phantom with the real simulator, autopilot and oracle perceiver; the
tests run in order on one page (plus a second client for the control rule) and save
screenshots under tests/ui/_screenshots/ (git-ignored).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from app.pipeline.phantom import SIZES, PhantomConfig
from app.workflow import Step, StepStatus
from tests.ui._browser import CHROMIUM, FLAGS, free_port

SHOTS = Path(__file__).parent / "_screenshots"

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def sync_api():
    api = pytest.importorskip("playwright.sync_api",
                              reason="playwright is not installed (pip install playwright)")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"Debian's chromium not found at {CHROMIUM} (apt-get install chromium)")
    return api


@pytest.fixture(scope="module")
def app(sync_api, tmp_path_factory):
    from app.ui.launch import build_demo
    from app.workflow_backend import SimBackend

    no_weights = SimBackend(tmp_path_factory.mktemp("weights") / "absent.pt")  # the oracle
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SPREG_CACHE", str(tmp_path_factory.mktemp("cache")))
        a = build_demo(PhantomConfig(seed=0, spacing_mm=SIZES["small"]), port=free_port(),
                       sessions_root=tmp_path_factory.mktemp("sessions"), backend=no_weights)
    yield a
    a.stop()


@pytest.fixture(scope="module")
def browser(sync_api):
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        yield b
        b.close()


def _open(browser, app):
    ctx = browser.new_context(viewport={"width": 1400, "height": 900}, accept_downloads=True)
    pg = ctx.new_page()
    pg.set_default_timeout(90_000)
    pg.goto(f"http://127.0.0.1:{app.port}")
    pg.get_by_text("You are client", exact=False).first.wait_for()
    return pg


@pytest.fixture(scope="module")
def page(browser, app):
    SHOTS.mkdir(exist_ok=True)
    pg = _open(browser, app)
    yield pg
    pg.context.close()


def shot(page, name: str) -> None:
    page.screenshot(path=str(SHOTS / f"{name}.png"))


_MARK_PRESS = """() => document.addEventListener("pointerdown",
    () => { window.__spregPressedAt = Date.now(); }, {capture: true, once: true})"""


def click(page, app, label: str, timeout_s: float = 30.0) -> float:
    """Click a button and return the seconds from the press in the page (its pointerdown; the
    browser and the server share this machine's clock) until its callback ran on the server.
    Playwright's own waiting for the button (scrolling, a busy page) is not counted."""
    ev = app.stats.event(label)
    ev.clear()
    page.evaluate(_MARK_PRESS)
    page.get_by_role("button", name=label, exact=True).first.click()
    assert ev.wait(timeout_s), f"{label}: the click did not reach the server"
    pressed_ms = page.evaluate("() => window.__spregPressedAt")
    return app.stats.actions_wall[label] - pressed_ms / 1000.0


def text(page, fragment: str) -> None:
    page.get_by_text(fragment, exact=False).first.wait_for()


def tab(page, name: str) -> None:
    page.get_by_role("tab", name=name).first.click()


def test_bad_upload_is_explained_on_the_page(page, app, tmp_path):
    click(page, app, "Take control")
    text(page, "you have control")
    bad = tmp_path / "not_a_ct.zip"
    bad.write_bytes(b"this is not a zip archive")
    page.locator("input[type=file]").first.set_input_files(str(bad))
    text(page, "not a zip file")
    text(page, ".zip of one DICOM CT series")
    shot(page, "01_bad_upload")


def test_load_plan_model(page, app):
    click(page, app, "Load the demo phantom")
    text(page, "loaded the CT (case")
    text(page, "(hidden)")  # de-identified display by default
    click(page, app, "Plan")
    text(page, "branches (generations")
    click(page, app, "Prepare model")
    text(page, "oracle perceiver drives")  # the note of the chosen model (shown before too)
    end = time.monotonic() + 120
    while app.workflow.snapshot().step(Step.MODEL).status not in (
            StepStatus.DONE, StepStatus.FAILED) and time.monotonic() < end:
        time.sleep(0.2)
    model = app.workflow.snapshot().step(Step.MODEL)
    assert model.status is StepStatus.DONE, model
    shot(page, "02_planned")


def wait_state(app, states: tuple[str, ...], timeout_s: float) -> bool:
    """Wait until the autopilot is in one of ``states``; True if it got there in time."""
    end = time.monotonic() + timeout_s
    while live_state(app) not in states and time.monotonic() < end:
        time.sleep(0.1)
    return live_state(app) in states


def live_state(app) -> str:
    """The autopilot's state, or "" while the drive's devices are still opening."""
    live = app.workflow.live_status()
    return "" if live is None else live.state


def hold(page, app, timeout_s: float = 60.0) -> None:
    """Pause the survey so that it cannot finish while the test looks around (the oracle
    drives the small phantom in under a minute). A watchdog stop (a starved simulator) is
    resumed first, since only a driving autopilot can be paused."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        state = live_state(app)
        if state in ("paused", "manual", "done", "aborted"):
            return
        if state == "stopped":
            click(page, app, "Resume")  # refused on the page if the state moved on: re-checked
        elif state == "running":
            click(page, app, "Pause")
        wait_state(app, ("paused", "manual", "done", "aborted"), 2.0)
    raise AssertionError(f"could not pause the survey: {app.workflow.snapshot().drive}")


def _camera_rate(app, seconds: float) -> float:
    """New simulator camera frames per second (server side) over ``seconds``."""
    first = app.workflow.live_status().last_frame
    t0 = time.monotonic()
    time.sleep(seconds)
    last = app.workflow.live_status().last_frame
    if first is None or last is None:
        return 0.0
    return (last.index - first.index) / (time.monotonic() - t0)


def test_drive_with_live_views_teleoperation_and_emergency_stop(page, app):
    start = click(page, app, "Start traversal")
    # hold the survey at once: the oracle drives the small phantom in under a minute of robot
    # time (bounded by the robot's speed, not the CPU), and the checks below must not race it;
    # the camera keeps streaming while paused
    hold(page, app)
    assert app.workflow.live_status().state == "paused", app.workflow.snapshot().drive
    tab(page, "Views")
    img = page.locator("img[src^='blob:']").first
    img.wait_for()
    seen = {img.get_attribute("src")}
    end = time.monotonic() + 60
    while len(seen) < 4 and time.monotonic() < end:
        seen.add(img.get_attribute("src"))
        time.sleep(0.2)
    assert len(seen) >= 4, "the live view did not update in the browser"
    page.get_by_text("Show attention / gaze").first.click()
    text(page, "Traversal error over time")
    camera_fps = _camera_rate(app, 3.0)
    fps = app.stats.fps()
    compose_ms = 1000 * float(np.median(list(app.stats.compose_s) or [0.0]))
    shot(page, "03_live_views")
    tab(page, "Procedure")
    page.get_by_text("Manual teleoperation").first.click()
    events = app.workflow.sessions_root / app.workflow.snapshot().session_id / "events.jsonl"
    streaming_latency = click(page, app, "Take over")  # the latency with streaming ON
    tab(page, "Views")
    page.get_by_text("Show attention / gaze").first.click()  # off again, and streaming
    page.get_by_text("Stream live views").first.click()  # off: the simulator needs the CPU
    tab(page, "Procedure")
    for _ in range(4):  # the watchdog may stop the robot in between (a starved simulator)
        state = app.workflow.live_status().state
        if state == "manual":
            break
        hold(page, app)  # take over from a pause: no race with the watchdog
        click(page, app, "Take over")
        if wait_state(app, ("manual",), 5.0):
            break
    assert app.workflow.live_status().state == "manual", app.workflow.snapshot().drive
    text(page, "State manual")
    shot(page, "04_teleoperation")
    click(page, app, "Insert")
    click(page, app, "Hand back")
    time.sleep(1.0)  # the recorder flushes twice a second
    kinds = [json.loads(line)["kind"] for line in events.read_text().splitlines()]
    after = kinds[len(kinds) - kinds[::-1].index("takeover"):]
    # handed back, or the camera watchdog stopped the robot during manual control (safety)
    assert "handback" in after or "watchdog" in after, kinds
    # E-STOP at once, while most of the survey is still to drive
    assert app.workflow.live_status().state in ("running", "stopped"), app.workflow.snapshot()
    estop = click(page, app, "EMERGENCY STOP")
    assert wait_state(app, ("stopped",), 10.0), app.workflow.snapshot().drive
    text(page, "Resume to continue the survey")
    shot(page, "05_emergency_stop")
    click(page, app, "Resume")
    end = time.monotonic() + 120  # enough of a survey to register (the simulator may lag)
    while app.workflow.live_status().state in ("running", "stopped") \
            and len(app.workflow.live_status().landmarks_reached) < 4 \
            and time.monotonic() < end:
        if app.workflow.live_status().state == "stopped":  # the watchdog (a starved simulator)
            click(page, app, "Resume")
        time.sleep(0.5)
    print(f"\nlive views {fps:.1f} frames/s pushed server side (simulator camera "
          f"{camera_fps:.1f} new frames/s, compose {compose_ms:.0f} ms median); callbacks: "
          f"start {start:.2f} s, take over {streaming_latency:.2f} s (streaming on), "
          f"E-STOP {estop:.2f} s (streaming paused)")
    # the latencies are measurements for the figures, printed, not asserted: a busy
    # CI machine must not turn a timing into a red test
    if app.workflow.snapshot().step(Step.DRIVE).status is StepStatus.RUNNING:
        click(page, app, "Stop")  # (the survey may end on its own just before the press)
    end = time.monotonic() + 30
    while app.workflow.snapshot().step(Step.DRIVE).status is StepStatus.RUNNING \
            and time.monotonic() < end:
        time.sleep(0.2)
    assert app.workflow.snapshot().step(Step.DRIVE).status is StepStatus.DONE, \
        app.workflow.snapshot().step(Step.DRIVE)
    text(page, "EM samples; reached")


def test_register_accept_export_tfm_and_failed_push(page, app, tmp_path):
    from app.workflow import Step, StepStatus

    click(page, app, "Register (DA-ICP)")
    assert app.workflow.wait_idle(90)
    v = app.workflow.snapshot().step(Step.REGISTER)
    assert v.status is StepStatus.DONE, v
    text(page, "accept or reject")
    click(page, app, "Accept")
    text(page, "accepted: RMS")
    shot(page, "06_registered")
    with page.expect_download() as dl:
        click(page, app, "Download .tfm")
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    assert path.suffix == ".tfm" and "AffineTransform_double_3_3" in path.read_text()
    click(page, app, "Push over OpenIGTLink")  # no receiver frame chosen: nothing is sent
    text(page, "no receiver frame chosen")
    page.locator("input[value=\"choose the receiver's frame\"]").first.click()
    page.get_by_role("option", name="ct_T_em as is (LPS)").first.click()
    click(page, app, "Push over OpenIGTLink")  # nothing listens on 127.0.0.1:18944 here
    text(page, "cannot connect to OpenIGTLink server")
    text(page, "listens at that host and port")
    shot(page, "07_export")
    tab(page, "Views")
    page.get_by_text("Stream live views").first.click()  # the virtual view, registered
    text(page, "CT slices at the registered tip")
    time.sleep(1.0)
    shot(page, "08_registered_views")
    page.get_by_text("Stream live views").first.click()
    tab(page, "Procedure")


def test_review_a_recorded_session_and_download_its_report(page, app, tmp_path):
    tab(page, "Review")
    page.get_by_role("button", name="Refresh list").first.click()
    page.locator("td", has_text="phantom-seed0").first.wait_for()
    page.get_by_role("button", name="Open session").first.click()
    text(page, "predictions; RMS")
    text(page, "mapped into the loaded CT")  # accepted above, on this CT: over the airway
    slider = page.get_by_role("slider").last
    slider.focus()
    for _ in range(20):
        slider.press("ArrowRight")
    text(page, "Prediction at")  # the recorded prediction of the frame shown
    shot(page, "09_review")
    with page.expect_download() as dl:
        page.get_by_role("button", name="Download report (all listed)").first.click()
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    html = path.read_text()
    assert path.suffix == ".html" and "Table I" in html and "<svg" in html
    assert "Path traversal error over time" in html and "phantom-seed0" in html
    tab(page, "Procedure")


def test_two_clients_one_controller(page, browser, app):
    other = _open(browser, app)
    try:
        text(other, "you are observing")
        assert other.get_by_role("button", name="Start traversal").first.is_disabled()
        assert other.get_by_role("button", name="EMERGENCY STOP").first.is_enabled()
        shot(other, "10_observer")
        click(page, app, "Pass control")
        text(other, "you have control")
        text(page, "you are observing")
        assert page.get_by_role("button", name="Plan", exact=True).first.is_disabled()
    finally:
        other.context.close()
    text(page, "nobody has control")  # the controller left: control is free again
