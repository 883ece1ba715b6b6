"""The "Calibration" card in headless Chromium (Playwright) on a portrait tablet, by touch: a
camera calibration with the printed board from start to save (test_browser.py's setup:
Debian's Chromium, skipped with the reason when it or playwright is missing)."""

from __future__ import annotations


import httpx
import pytest

from .._browser import ARTIFACTS, require_chromium, tablet_context, tap
from .._dashboard import LiveServer, free_port, make_settings
from ..conftest_helpers import wait_for

pytestmark = pytest.mark.browser

W, H = 820, 1180

require_chromium()  # else the module is skipped, and says why


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    settings = make_settings(tmp_path_factory.mktemp("browser-cal"), port=free_port(), sim_force=(0.0, 0.0, 0.0))
    with LiveServer(settings) as server:
        yield server


@pytest.fixture(scope="module")
def page(live):
    with tablet_context(W, H) as ctx:
        pg = ctx.new_page()
        pg.goto(live.url + "/")
        wait_for(lambda: pg.locator("#pill-mode").inner_text() in ("ready", "moving"), 20, what="the state stream")
        yield pg


def test_a_camera_calibration_from_the_page(page, live):
    before = httpx.get(live.url + "/api/calibration").json()
    summary = page.locator("#card-calibration > summary").bounding_box()
    assert summary["x"] >= 0 and summary["x"] + summary["width"] <= W and summary["y"] + summary["height"] <= H
    assert not page.locator("#cal-open").is_visible()  # collapsed by default
    tap(page, "#card-calibration > summary", min_px=44)
    assert page.locator("#cal-open").is_visible() and page.locator("#cal-capture").is_disabled()
    tap(page, "#cal-open", min_px=44)
    wait_for(lambda: "reference view" in page.locator("#cal-msg").inner_text(), 10, what="the session")
    for k in range(1, 5):
        tap(page, "#cal-capture", min_px=44)
        wait_for(lambda n=k: page.locator(".cal-view").count() == n and page.locator("#cal-capture").is_enabled(), 60,
                 0.1, what=f"view {k}")
    first = page.locator(".cal-view").first
    assert "reference" in first.inner_text() and first.inner_text().count("54 corners") == 2
    wait_for(lambda: page.evaluate("Array.from(document.querySelectorAll('.cal-view img')).every(i => i.complete && "
                                   "i.naturalWidth === 640)"), 20, what="the detection previews")
    tap(page, "#cal-run", min_px=44)
    wait_for(lambda: "Report: RMS" in page.locator("#cal-report").inner_text(), 30, 0.1, what="the report")
    report = page.locator("#cal-report").inner_text()
    assert "left" in report and "right" in report and "less than 50 %" in report and "baseline" in report
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "calibration_portrait.png"))
    assert httpx.get(live.url + "/api/calibration").json() == before  # nothing saved yet
    tap(page, "#cal-save", min_px=44)
    wait_for(lambda: page.locator("#cal-msg").inner_text().startswith("saved"), 10, what="saved")
    after = httpx.get(live.url + "/api/calibration").json()
    assert after["source"].endswith("calibration.json") and after["cameras"] != before["cameras"]
    assert page.locator(".cal-view").count() == 0 and page.locator("#cal-open").is_enabled()
