"""Regenerate the README's pictures: ``python docs/make_figures.py`` (needs Debian's chromium).

- docs/phantom_coronal.png: the default phantom's coronal slice through the carina with the
  ground-truth tree drawn over it (colour = generation);
- docs/plan_coronal.png: the same slice with the tree planned from the CT;
- docs/preview_page.png: the web page of ``make demo``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from PIL import Image

from app.pipeline.phantom import PhantomConfig, build_phantom
from app.pipeline.plan import make_plan
from app.pipeline.preview import coronal_preview

DOCS = Path(__file__).resolve().parent
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def main() -> None:
    ph = build_phantom(PhantomConfig())
    Image.fromarray(coronal_preview(ph.ct, ph.tree, max_width_px=640)).save(
        DOCS / "phantom_coronal.png", optimize=True)
    plan = make_plan(ph.ct)
    y = float(ph.tree[0].points[-1, 1])
    Image.fromarray(coronal_preview(ph.ct, plan.tree, y_mm=y, max_width_px=640)).save(
        DOCS / "plan_coronal.png", optimize=True)

    from playwright.sync_api import sync_playwright

    from app.ui.preview_app import build_phantom_preview

    app = build_phantom_preview(PhantomConfig(), port=8097)
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(
                tempfile.mkdtemp(), executable_path="/usr/bin/chromium", headless=True,
                args=FLAGS, viewport={"width": 1280, "height": 760})
            page = ctx.new_page()
            page.set_default_timeout(90_000)
            page.goto("http://127.0.0.1:8097")
            page.get_by_text("Not yet available").first.wait_for()
            time.sleep(20)  # software WebGL on 2 cores: let the mesh and slice arrive
            for close in page.get_by_role("button").all():  # dismiss viser's WebGL notice
                if (close.get_attribute("class") or "").find("CloseButton") >= 0:
                    close.click()
            time.sleep(2)
            page.screenshot(path=str(DOCS / "preview_page.png"))
            ctx.close()
    finally:
        app.stop()


if __name__ == "__main__":
    main()
