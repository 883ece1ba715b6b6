"""The page's Record button and a replay's bar, in headless Chromium (Debian's, through Playwright)."""

from __future__ import annotations


import httpx
import pytest

from app.dashboard.replay import build_replay_setup

from ..conftest_helpers import wait_for
from .._browser import ARTIFACTS, require_chromium, tablet_context
from .._dashboard import RECORDING_PORTS, LiveServer, free_port_in, make_settings

pytestmark = pytest.mark.browser


require_chromium()  # else the module is skipped, and says why


@pytest.fixture(scope="module")
def browser():
    with tablet_context() as ctx:
        yield ctx


def test_the_record_button_records_shows_time_and_size_then_stops_and_a_replay_plays_it(browser, tmp_path):
    settings = make_settings(tmp_path / "live", port=free_port_in(RECORDING_PORTS), sim_force=(0.0, 0.0, 0.0))
    with LiveServer(settings) as server:
        page = browser.new_page()
        page.goto(server.url + "/", wait_until="load")
        button = page.locator("#btn-record")
        button.tap()
        wait_for(lambda: "0:0" in button.inner_text() and " MB" in button.inner_text(), 15, 0.1, "time and size")
        wait_for(lambda: "0:02" in button.inner_text(), 15, 0.1, "the elapsed time to grow")
        box = button.bounding_box()
        assert box is not None and box["x"] + box["width"] <= 820 - 96  # beside STOP, on a portrait tablet
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "recording_portrait.png"))
        button.tap()
        wait_for(lambda: page.locator("#run-msg").inner_text().startswith("recording saved"), 15, 0.1, "saved")
        assert "Rec" in button.inner_text()
        recs = httpx.get(server.url + "/api/recordings", timeout=10).json()
        assert recs["count"] == 1 and recs["data"][0]["status"] == "done"
        assert recs["data"][0]["file"] in page.locator("#run-msg").inner_text()
        assert recs["data"][0]["messages"]["/servos"] > 100
        assert recs["data"][0]["messages"]["/captures"] >= 3  # frames at 3 Hz while no run takes them
        page.close()
    path = tmp_path / "live" / "recordings" / recs["data"][0]["file"]
    replay = make_settings(tmp_path / "replay", port=free_port_in(RECORDING_PORTS))
    with LiveServer(replay, setup=build_replay_setup(path)) as server:
        page = browser.new_page()
        page.goto(server.url + "/", wait_until="load")
        wait_for(lambda: page.locator("#replay-bar").is_visible(), 15, 0.1, "the replay bar")
        assert path.name in page.locator("#replay-file").get_attribute("title")
        box = page.locator("#replay-speed").bounding_box()
        assert box is not None and box["x"] + box["width"] <= 820  # the whole bar fits a portrait tablet
        for hidden in ("#btn-stop", "#btn-record", "#card-joints .joint", "#card-joints .jog"):
            assert not page.locator(hidden).first.is_visible(), hidden
        page.locator("#replay-play").tap()  # pause
        wait_for(lambda: httpx.get(server.url + "/api/replay", timeout=5).json()["playing"] is False, 10, 0.1)
        page.locator("#replay-speed").select_option("2")
        wait_for(lambda: httpx.get(server.url + "/api/replay", timeout=5).json()["speed"] == 2.0, 10, 0.1)
        page.screenshot(path=str(ARTIFACTS / "replay_portrait.png"))
        page.close()
