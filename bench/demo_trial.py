"""Benchmark: a new user's run of the demo, timed from ``spreg demo`` to a downloaded .tfm.

``python bench/demo_trial.py`` starts ``spreg demo`` with a fresh cache and session folder,
then drives the page in Debian's chromium (playwright) as a user would: take control, load the
demo phantom, plan, prepare the model, start the traversal, wait for the survey to end,
register, accept, download the .tfm. Prints the wall time at each step and the live views'
frame rate the server logged while streaming; the server's output and two screenshots go to
``bench/out/``.
"""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def main() -> None:
    from playwright.sync_api import sync_playwright

    sys.path.insert(0, str(ROOT))
    from tests.ui._browser import CHROMIUM, FLAGS, free_port

    port = free_port()
    work = Path(tempfile.mkdtemp(prefix="spreg-trial-"))
    env = dict(os.environ, SPREG_CACHE=str(work / "cache"), SPREG_SESSIONS=str(work / "sessions"))
    OUT.mkdir(exist_ok=True)
    t0 = time.monotonic()

    def mark(what: str) -> None:
        print(f"{time.monotonic() - t0:6.1f} s  {what}", flush=True)

    with open(OUT / "demo_trial_server.log", "w") as log:
        proc = subprocess.Popen([str(Path(sys.executable).parent / "spreg"), "demo", "--port",
                                 str(port)], env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            while True:
                try:
                    urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=1)
                    break
                except OSError:
                    if time.monotonic() - t0 > 300:
                        raise SystemExit("the server did not come up in 5 min") from None
                    time.sleep(1)
            mark("server up")
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
                ctx = browser.new_context(viewport={"width": 1400, "height": 900},
                                          accept_downloads=True)
                page = ctx.new_page()
                page.set_default_timeout(240_000)
                page.goto(f"http://127.0.0.1:{port}")

                def press(name: str) -> None:
                    page.get_by_role("button", name=name, exact=True).first.click()

                def see(fragment: str) -> None:
                    page.get_by_text(fragment, exact=False).first.wait_for()

                see("You are client")
                press("Take control")
                see("you have control")
                mark("control")
                press("Load the demo phantom")
                see("loaded the CT (case")
                mark("CT loaded")
                press("Plan")
                see("branches (generations")
                mark("planned")
                press("Prepare model")
                # the Model step done, its message the note of the perceiver prepared: the
                # shipped AMAPT weights, or the oracle where none are shipped
                page.get_by_text(re.compile("done — (AMAPT|No trained|the simulator's oracle)")
                                 ).first.wait_for()
                mark("model ready")
                press("Start traversal")
                mark("traversal started")
                page.get_by_role("tab", name="Views").first.click()  # watch it, as a user would
                # the survey's end in the Drive step's status: complete, landmarks given up, or
                # aborted (on a machine too busy to perceive at 15 Hz the simulated world waits
                # for perception, so this takes longer than the survey's simulated time)
                ended = page.get_by_text(re.compile(r"(done|stopped|aborted) after \d+ s")).first
                ended.wait_for(state="attached", timeout=1_200_000)  # in the hidden tab
                mark("survey ended: " + ended.text_content().split("\n")[0])
                page.get_by_role("tab", name="Procedure").first.click()
                press("Register (DA-ICP)")
                see("confidence")
                mark("registered")
                page.screenshot(path=str(OUT / "demo_trial_registered.png"))
                press("Accept")
                mark("accepted")
                with page.expect_download() as download:
                    press("Download .tfm")
                size = Path(download.value.path()).stat().st_size
                mark(f"downloaded {download.value.suggested_filename} ({size} bytes)")
                page.screenshot(path=str(OUT / "demo_trial_export.png"))
                print(page.get_by_text("confidence", exact=False).first.inner_text())
                browser.close()
        finally:
            proc.terminate()
            proc.wait(10)
    rates = [float(m.group(1)) for m in re.finditer(
        r"live views: ([0-9.]+) frames/s", (OUT / "demo_trial_server.log").read_text())]
    if rates:
        print(f"live views while streaming (server log, every 10 s): min {min(rates):.1f}, "
              f"median {statistics.median(rates):.1f} frames/s over {len(rates)} reports")


if __name__ == "__main__":
    main()
