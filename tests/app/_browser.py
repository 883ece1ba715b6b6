"""Headless Chromium for the browser tests: Debian's binary driven by Playwright, as a tablet
(touch) with a fresh profile. One definition of the browser's path, flags and launch."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts" / "dashboard"
"""Where the browser tests leave their screenshots."""


def require_chromium():
    """Playwright's sync API; the calling test module is skipped without Chromium or Playwright."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"Chromium not installed at {CHROMIUM} (make browser installs it as root)", allow_module_level=True)
    return pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")


@contextmanager
def tablet_context(width: int = 820, height: int = 1180, *, init_script: Path | None = None) -> Iterator:
    """A persistent browser context with touch at ``width`` x ``height``, its profile removed after."""
    sync_api = require_chromium()
    profile = tempfile.mkdtemp(prefix="trirod-chromium-")
    try:
        with sync_api.sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                       args=CHROMIUM_ARGS, has_touch=True,
                                                       viewport={"width": width, "height": height})
            if init_script is not None:
                ctx.add_init_script(path=str(init_script))
            ctx.set_default_timeout(30_000)
            try:
                yield ctx
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


VIEWPORTS = {"portrait": (820, 1180), "landscape": (1180, 820)}
"""The lab tablet, both ways up."""


def api(live, method: str, path: str, body=None):
    """One request to the live server (httpx response)."""
    import httpx

    return httpx.request(method, live.url + path, json=body, timeout=10)


def state(live) -> dict:
    return api(live, "GET", "/api/state").json()


def open_dashboard(context, live, viewport: str, *, scene: bool = True):
    """A new page of the dashboard at one of :data:`VIEWPORTS`, once its state stream (and,
    with ``scene``, the 3-D view) is live."""
    from .conftest_helpers import wait_for

    w, h = VIEWPORTS[viewport]
    page = context.new_page()
    page.set_viewport_size({"width": w, "height": h})
    page.goto(live.url + "/")
    if scene:
        page.frame_locator("#viser").locator("canvas[data-engine]").wait_for(state="visible", timeout=40_000)
    wait_for(lambda: page.locator("#pill-mode").inner_text() in ("ready", "moving"), 20, what="the state stream")
    return page


def tap(page, selector: str, *, min_px: float | None = None) -> None:
    """A finger's tap on the middle of ``selector`` (scrolled into view); ``min_px``: the box
    must be at least that large each way (a touch target)."""
    loc = page.locator(selector)
    loc.scroll_into_view_if_needed()
    box = loc.bounding_box()
    if min_px is not None:
        assert box["height"] >= min_px and box["width"] >= min_px, (selector, box)
    page.touchscreen.tap(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


def overlaps(a: dict, b: dict) -> bool:
    """Whether two bounding boxes overlap."""
    return not (a["x"] + a["width"] <= b["x"] or b["x"] + b["width"] <= a["x"] or
                a["y"] + a["height"] <= b["y"] or b["y"] + b["height"] <= a["y"])
