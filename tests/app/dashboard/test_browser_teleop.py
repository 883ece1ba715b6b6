"""The "Teleoperation" card in headless Chromium (Playwright) on a portrait tablet: it shows the
master that holds control and its energy; "Take control" asks before it takes control over,
"Release" gives it back (test_browser.py's setup: Debian's Chromium, skipped with the reason
when it or playwright is missing)."""

from __future__ import annotations

import json
import threading
import time

import pytest

from .._browser import ARTIFACTS, require_chromium, tablet_context
from .._dashboard import LiveServer, free_port, make_settings
from ..conftest_helpers import wait_for

pytestmark = pytest.mark.browser

W, H = 820, 1180

require_chromium()  # else the module is skipped, and says why


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    settings = make_settings(tmp_path_factory.mktemp("browser-teleop"), port=free_port(), sim_force=(0.0, 0.0, 0.0))
    with LiveServer(settings) as server:
        yield server


class _Master:
    """A master in a thread: takes control, streams a still handle at 200 Hz, keeps every message."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self.ws = connect(url.replace("http", "ws", 1) + "/api/teleop", compression=None)
        self.messages: list[dict] = []
        self.stop = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        self.ws.send(json.dumps({"type": "hello", "name": "bench arm"}))
        self.ws.send(json.dumps({"type": "take"}))
        threading.Thread(target=self._send, daemon=True).start()

    def _read(self) -> None:
        try:
            for raw in self.ws:
                self.messages.append(json.loads(raw))
        except Exception:  # noqa: BLE001 - closed
            pass

    def _send(self) -> None:
        seq = 0
        while not self.stop.is_set():
            seq += 1
            try:
                self.ws.send(json.dumps({"type": "sample", "seq": seq, "t": time.monotonic(),
                                         "position_m": [0.0, 0.0, 0.0], "enable": True, "work_j": 0.0}))
            except Exception:  # noqa: BLE001 - closed
                return
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.ws.close()


def _wait_for_dialogs(page, dialogs: list[str], n: int, timeout_s: float = 30.0) -> None:
    """Wait until ``n`` dialogs were answered. Playwright's sync API runs event handlers only
    inside its own calls, so the wait is one of them (a plain sleep would never see a dialog)."""
    deadline = time.monotonic() + timeout_s
    while len(dialogs) < n:
        if time.monotonic() > deadline:
            raise AssertionError(f"{n} dialog(s) expected within {timeout_s:.0f} s, {len(dialogs)} came")
        page.wait_for_timeout(50)


def test_the_card_shows_the_master_and_takes_control_over_only_when_asked_to(live):
    master = None
    with tablet_context(W, H) as ctx:
        try:
            page = ctx.new_page()
            page.goto(live.url + "/")
            wait_for(lambda: page.locator("#pill-mode").inner_text() in ("ready", "moving"), 20, what="the state")
            assert page.locator("#tele-summary").inner_text() == "nobody holds control"
            page.locator("#card-teleop > summary").click()
            master = _Master(live.url)
            wait_for(lambda: "bench arm holds control" in page.locator("#tele-summary").inner_text(), 20,
                     what="the card to name the master")
            wait_for(lambda: "mJ" in page.locator("#card-teleop").inner_text(), 10, what="the energy")
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            page.locator("#card-teleop").screenshot(path=str(ARTIFACTS / "teleop-card.png"))
            dialogs: list[str] = []

            def answer(d):
                dialogs.append(d.message)
                d.dismiss() if len(dialogs) == 1 else d.accept()

            page.on("dialog", answer)
            page.locator("#tele-take").click()  # first asked and declined: the master keeps control
            _wait_for_dialogs(page, dialogs, 1)
            assert "control is held by bench arm" in dialogs[0]
            time.sleep(0.5)
            assert "bench arm holds control" in page.locator("#tele-summary").inner_text()
            page.locator("#tele-take").click()  # asked again and accepted
            _wait_for_dialogs(page, dialogs, 2)
            wait_for(lambda: "this page holds control" in page.locator("#tele-summary").inner_text(), 20,
                     what="the page to hold control")
            wait_for(lambda: any(m["type"] == "status" and "taken over by dashboard page" in m["reason"]
                                 for m in master.messages), 10, what="the master to be told")
            page.locator("#tele-release").click()
            wait_for(lambda: page.locator("#tele-summary").inner_text() == "nobody holds control", 20,
                     what="control released")
        finally:
            if master is not None:
                master.close()
