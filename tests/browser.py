"""Headless Chromium checks of pages as a person sees them (Playwright driving Debian's chromium).

Screenshots go to `$SECL_TEST_ARTIFACTS` (default `.secl/test-artifacts/browser` in the checkout),
kept after the run.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def artifacts_dir() -> Path:
    d = Path(os.environ.get("SECL_TEST_ARTIFACTS", REPO / ".secl" / "test-artifacts")) / "browser"
    d.mkdir(parents=True, exist_ok=True)
    return d


def chromium_path() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    raise AssertionError("no chromium on PATH: scripts/install.sh installs Debian's chromium (make install)")


BROKEN_IMAGES = "() => Array.from(document.images).filter(i => !i.complete || i.naturalWidth === 0).length"
VIDEOS = "() => Array.from(document.querySelectorAll('video')).map(v => v.videoWidth)"  # 0 = cannot play
HEADINGS = "() => Array.from(document.querySelectorAll('h1,h2,h3,h4')).map(h => h.textContent.trim())"
# MLflow draws run charts with Plotly: one `path.js-line` per trace, "M x,y L x,y ..." (one L per extra point)
LINE_POINTS = ("() => Array.from(document.querySelectorAll('svg .scatterlayer path.js-line'))"
               ".map(p => (p.getAttribute('d') || '').split('L').length)")


def open_report(path: Path, shot: str) -> dict:
    """Headings, broken-image count and image count of a local HTML file; full-page screenshot."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1300, "height": 1000})
            page.goto(path.resolve().as_uri(), wait_until="load")
            page.wait_for_timeout(1500)  # videos decode their metadata
            out = {"headings": page.evaluate(HEADINGS), "broken_images": page.evaluate(BROKEN_IMAGES),
                   "images": page.evaluate("() => document.images.length"), "videos": page.evaluate(VIDEOS)}
            page.screenshot(path=str(artifacts_dir() / shot), full_page=True)
            return out
        finally:
            browser.close()


def mlflow_metric_chart(url: str, search: str, shot: str, timeout_s: float = 180) -> dict:
    """Open an MLflow run page's Model metrics tab, filter the charts by `search`, and return the
    page title and the point count of every drawn line (waits until one is drawn)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            try:
                # not "networkidle": the run page polls (auto-refresh), so the network may never go idle
                page.goto(url, wait_until="load", timeout=timeout_s * 1000)
                box = page.get_by_placeholder("Search metric charts")
                box.wait_for(timeout=timeout_s * 1000)
                box.fill(search)
                page.wait_for_selector("svg .scatterlayer path.js-line", timeout=timeout_s * 1000)
            except Exception as e:  # keep what the page showed, for whoever reads the failure
                page.screenshot(path=str(artifacts_dir() / f"FAILED_{shot}"), full_page=True)
                raise AssertionError(f"{url}: {type(e).__name__}: {e}\npage text: "
                                     f"{page.inner_text('body')[-3000:]}") from e
            page.wait_for_timeout(1500)  # let every chart of the filtered section draw
            out = {"title": page.title(), "line_points": page.evaluate(LINE_POINTS),
                   "text": page.inner_text("body")[:20000]}
            page.screenshot(path=str(artifacts_dir() / shot), full_page=False)
            return out
        finally:
            browser.close()
