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
