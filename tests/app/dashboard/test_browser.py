"""The dashboard page in headless Chromium (Playwright) as a tablet user meets it: layout, touch
jogging, swipes that scroll, refusals, the tare step, uncertainty, stale marks, reload.

Uses Debian's Chromium at /usr/bin/chromium (never a downloaded browser); skipped with the
reason when it or the playwright package is missing. Screenshots go to artifacts/dashboard/.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ..conftest_helpers import wait_for
from .._browser import ARTIFACTS, VIEWPORTS, require_chromium, tablet_context
from .._browser import api as _api
from .._browser import open_dashboard as _open
from .._browser import overlaps as _overlaps
from .._browser import state as _state
from .._dashboard import SAFE_Q_DEG, LiveServer, free_port, make_settings, near

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[3]
PROBE_JS = ROOT / "bench" / "browser_probe.js"

require_chromium()  # else the module is skipped, and says why


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    settings = make_settings(tmp_path_factory.mktemp("browser"), enable_scene=True, port=free_port(),
                             preview_process=True, sim_force=(0.0, 0.0, 0.0))
    with LiveServer(settings) as server:
        yield server


@pytest.fixture(scope="module")
def context(live):  # closes before the server stops (no stream left open at shutdown)
    with tablet_context(init_script=PROBE_JS) as ctx:
        yield ctx


def _home(live, q=(0.0, 0.0, 0.0)):
    _api(live, "POST", "/api/stop/release")
    assert _api(live, "PUT", "/api/simulation/load", {"force_n": [0, 0, 0]}).status_code == 200
    assert _api(live, "PUT", "/api/joints", {"q_deg": list(q)}).status_code == 200
    wait_for(lambda: near(_state(live)["joints"]["present_deg"], q) and not _state(live)["joints"]["moving"], 20,
             what=f"the robot at {q}")


def _gesture(page, x0, y0, x1, y1, steps=10):
    """A finger from (x0, y0) to (x1, y1) in CSS pixels, a few tens of ms per step (CDP touch
    events: Playwright's touchscreen only taps)."""
    cdp = page.context.new_cdp_session(page)

    def touch(kind, points):
        cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [{"x": x, "y": y} for x, y in points]})

    touch("touchStart", [(x0, y0)])
    for k in range(1, steps + 1):
        page.wait_for_timeout(25)
        touch("touchMove", [(x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps)])
    touch("touchEnd", [])
    cdp.detach()


def _centre(box):
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def _inside(box, w, h):
    return box is not None and box["x"] >= 0 and box["y"] >= 0 and box["x"] + box["width"] <= w + 0.5 and (
        box["y"] + box["height"] <= h + 0.5)


@pytest.mark.parametrize("viewport", list(VIEWPORTS))
def test_the_page_and_the_scene_on_a_tablet(context, live, viewport):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page = _open(context, live, viewport)
    w, h = VIEWPORTS[viewport]
    canvas = page.frame_locator("#viser").locator("canvas[data-engine]")
    box = canvas.bounding_box()
    assert box["width"] > 200 and box["height"] > 200
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(canvas.screenshot(), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.std() > 5  # the scene drew something
    view = page.locator("#view").bounding_box()
    for sel in ("#btn-stop", "#q0", "#n0", "#q2", "#n2", "#btn-est-joints", "#btn-set-ref", "#btn-est-force",
                "#btn-cancel", "#pill-safe", "#pill-force", "#btn-go"):
        b = page.locator(sel).bounding_box()
        assert _inside(b, w, h), (viewport, sel, b)
        assert not _overlaps(b, view), (viewport, sel)
        if sel.startswith("#btn") or sel.startswith("#n") or sel.startswith("#q"):
            assert b["height"] >= 44, (sel, b)  # touch targets (every control: test_browser_glance.py)
    assert "GPa" in page.locator("#pill-safe").inner_text()  # the stress, always in view
    assert page.locator("#cams canvas").count() == 2
    wait_for(lambda: page.evaluate("Array.from(document.querySelectorAll('#cams canvas')).every(c => c.dataset.seq)"),
             30, what="camera panels")
    for k in range(2):  # drawn by the previews worker: the rods show on the background
        shot = cv2.imdecode(np.frombuffer(page.locator("#cams canvas").nth(k).screenshot(), np.uint8),
                            cv2.IMREAD_GRAYSCALE)
        assert shot.std() > 5, k
    assert "taken " in page.locator("#cams figcaption").first.inner_text()
    # the 3-D view's own panel holds view options only: no joint sliders, no buttons that act
    frame = page.frame_locator("#viser")
    assert frame.locator("[role=slider]").count() == 0
    note = page.locator("#model-note").inner_text().lower()
    assert page.locator("#pill-model").inner_text() == "uncalibrated" and "uncalibrated" in note
    # the nominal cameras: what a vision-corrected move costs with them, where it is asked for
    assert "not registered" in page.locator("label:has(#corrected)").get_attribute("title")
    _no_card_over_another_and_a_plot_with_legend_and_time_axis(page, viewport)
    page.wait_for_timeout(1000)
    page.screenshot(path=str(ARTIFACTS / f"{viewport}.png"))
    page.close()


CARDS = ("#view", "#card-joints", "#card-state", "#card-runs", "#card-cameras", "#card-calibration")


def _no_card_over_another_and_a_plot_with_legend_and_time_axis(page, viewport):
    """Issue 23: the force plot lay under the Calibration card at 1180 x 820, without a legend
    or a time axis."""
    import cv2
    import numpy as np

    boxes = {sel: page.locator(sel).bounding_box() for sel in CARDS}
    for i, a in enumerate(CARDS):
        for b in CARDS[i + 1:]:
            assert not _overlaps(boxes[a], boxes[b]), (viewport, a, b, boxes[a], boxes[b])
    plot = page.locator("#force-plot").bounding_box()
    state = boxes["#card-state"]
    assert state["y"] <= plot["y"] and plot["y"] + plot["height"] <= state["y"] + state["height"] + 0.5
    page.select_option("#plot-source", "fused")
    page.wait_for_timeout(1500)  # the fused stream, 10 messages a second
    img = cv2.imdecode(np.frombuffer(page.locator("#force-plot").screenshot(), np.uint8), cv2.IMREAD_COLOR)
    h = img.shape[0]
    top, bottom = img[: int(0.12 * h)], img[int(0.86 * h):]
    for bgr in ((77, 72, 229), (108, 164, 48), (253, 139, 61)):  # the legend's fx, fy, fz swatches
        assert (np.abs(top.astype(int) - bgr).sum(axis=2) < 40).sum() > 10, bgr
    assert (bottom.max(axis=2) > 120).sum() > 30  # the time axis' labels
    page.select_option("#plot-source", "vision")


def test_previews_are_fetched_when_new_not_polled_and_follow_a_move(context, live):
    """The previews worker fetches a camera's preview when the state stream announces a new one:
    a resting robot costs the tablet only the slow fallback poll (about one request a second per
    camera, where a 60 ms poll made 33), and a move still shows within a fraction of a second."""
    _home(live)
    page = _open(context, live, "portrait", scene=False)
    seqs = "Array.from(document.querySelectorAll('#cams canvas')).map(c => c.dataset.seq)"
    wait_for(lambda: all(page.evaluate(seqs)), 30, what="camera panels")
    frames = []
    page.on("request", lambda r: frames.append(r.url) if "/frame.jpg" in r.url else None)
    page.wait_for_timeout(1500)  # the last move's previews settle
    frames.clear()
    page.wait_for_timeout(4000)
    assert len(frames) <= 2 * 5, frames  # at rest: the fallback alone (2 cameras, 1 per s)
    shown = page.evaluate(seqs)
    ages_before = page.evaluate("window.__previewAges.length")
    assert _api(live, "PUT", "/api/joints", {"q_deg": [6.0, 0.0, 0.0]}).status_code == 200
    wait_for(lambda: all(a != b for a, b in zip(page.evaluate(seqs), shown)), 5, what="new previews on both panels")
    ages = page.evaluate(f"window.__previewAges.slice({ages_before})")
    # shown within a second of being taken: the figure itself (0.06 s median, target 0.3 s at p95)
    # is the dashboard benchmark's; beside another test worker on 2 cores the first new preview
    # after a move took 0.53 to 0.55 s
    assert ages and max(ages) < 1.0, ages
    assert " ms later" in page.locator("#cams figcaption").first.inner_text()  # and the caption says so
    page.close()


def test_a_sideways_drag_of_the_thumb_jogs_the_joint(context, live):
    _home(live)
    page = _open(context, live, "portrait", scene=False)
    thumb = page.locator("#q0 .thumb").bounding_box()
    track = page.locator("#q0 .rail").bounding_box()  # the thumb's centre travels on the rail
    x, y = _centre(thumb)
    _gesture(page, x, y, x + 0.2 * track["width"], y + 3)  # 20 % of the rail: 18 deg
    s = wait_for(lambda: (s := _state(live))["joints"]["commanded_deg"][0] > 10.0 and s, 10, what="q1 commanded")
    assert s["joints"]["commanded_deg"][1:] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert 14.0 < s["joints"]["commanded_deg"][0] < 22.0
    # the keyboard steps 0.1 deg
    page.locator("#q2").focus()
    for _ in range(10):
        page.keyboard.press("ArrowRight")
    wait_for(lambda: _state(live)["joints"]["commanded_deg"][2] == pytest.approx(1.0, abs=0.05), 10, what="q3 at 1 deg")
    page.close()


def test_a_vertical_swipe_on_a_slider_scrolls_and_a_tap_on_the_track_does_not_jump(context, live):
    _home(live)
    page = _open(context, live, "portrait", scene=False)
    page.evaluate("document.body.style.minHeight = '3000px'")  # room to scroll
    before = _state(live)["joints"]["commanded_deg"]
    scroll0 = page.evaluate("document.scrollingElement.scrollTop + document.getElementById('layout').scrollTop")
    for sel in ("#q0 .thumb", "#q1"):
        x, y = _centre(page.locator(sel).bounding_box())
        _gesture(page, x, y, x + 6, y - 250)  # mainly vertical: a scroll
    page.wait_for_timeout(400)
    scroll1 = page.evaluate("document.scrollingElement.scrollTop + document.getElementById('layout').scrollTop")
    assert scroll1 > scroll0 + 50  # the page scrolled
    track = page.locator("#q2").bounding_box()
    page.touchscreen.tap(track["x"] + 0.8 * track["width"], track["y"] + track["height"] / 2)  # tap far from the thumb
    page.wait_for_timeout(400)
    assert _state(live)["joints"]["commanded_deg"] == pytest.approx(before, abs=1e-6)
    page.close()


def test_a_refused_value_is_not_sent_again_with_the_next_joint(context, live):
    _home(live)
    page = _open(context, live, "landscape", scene=False)
    bodies = []
    page.on("request", lambda r: bodies.append(json.loads(r.post_data)) if r.url.endswith("/api/joints") else None)
    page.locator("#n0").fill("95")
    page.locator("#n0").press("Enter")
    wait_for(lambda: "refused" in page.locator("#joint-msg").inner_text(), 10, what="the refusal shown")
    assert "outside the joint box" in page.locator("#joint-msg").inner_text()
    wait_for(lambda: page.locator("#n0").input_value() == "0.0", 5, what="q1's box back at the commanded 0")
    page.locator("#n1").fill("5")
    page.locator("#n1").press("Enter")
    wait_for(lambda: _state(live)["joints"]["commanded_deg"][1] == pytest.approx(5.0, abs=1e-6), 10)
    assert bodies[-1] == {"q_deg": [0.0, 5.0, 0.0]}
    page.close()


def test_tare_uncertainty_stale_marks_and_reload(context, live):
    _home(live, SAFE_Q_DEG)
    page = _open(context, live, "portrait", scene=False)
    assert page.locator("#s-ref").inner_text().startswith("none")
    # a reference taken with a load hanging is flagged on the page
    assert _api(live, "PUT", "/api/simulation/load", {"force_n": [0, 0, -0.3]}).status_code == 200
    page.locator("#btn-set-ref").tap()
    wait_for(lambda: "hung on the simulated sphere" in page.locator("#ref-warning").inner_text(), 60, 0.2,
             what="the loaded-reference warning")
    # the proper order: unloaded reference, then the load, then the force
    assert _api(live, "PUT", "/api/simulation/load", {"force_n": [0, 0, 0]}).status_code == 200
    page.locator("#btn-set-ref").tap()
    wait_for(lambda: page.locator("#ref-warning").inner_text() == "" and not page.locator("#s-ref").inner_text()
             .startswith("none"), 60, 0.2, what="an unloaded reference")
    ref_id = _state(live)["reference"]["run_id"]
    assert ref_id in page.locator("#s-ref").inner_text()
    assert _api(live, "PUT", "/api/simulation/load", {"force_n": [0, 0, -0.3]}).status_code == 200
    assert page.locator("#tare").is_checked()
    page.locator("#btn-est-force").tap()
    wait_for(lambda: "±" in page.locator("#pill-force").inner_text(), 60, 0.2, what="the force with its uncertainty")
    est = _state(live)["estimates"]["force"]
    assert est["tared"] and est["reference_run_id"] == ref_id and est["reliable"]
    assert f"{est['force_norm_n']:.3f}" in page.locator("#pill-force").inner_text()
    assert "±" in page.locator("#s-force").inner_text() and ref_id in page.locator("#s-force").inner_text()
    viser_free_text = page.locator("#s-qest").inner_text()
    assert "±" in viser_free_text  # the reference's joints with their uncertainty
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "force_estimate_portrait.png"))
    # the estimates survive a reload, the plot too
    page.reload()
    wait_for(lambda: f"{est['force_norm_n']:.3f}" in page.locator("#pill-force").inner_text(), 20, what="after reload")
    assert page.evaluate("plotBuf.length") >= 1
    # once the robot moves, the estimate is marked stale
    assert _api(live, "PUT", "/api/joints", {"q_deg": [0.0, 0.0, 0.0]}).status_code == 200
    wait_for(lambda: "stale" in page.locator("#pill-force").get_attribute("class"), 15, what="the stale mark")
    assert "stale" in page.locator("#s-force").get_attribute("class")
    page.close()


# --- issue 23: the page's frictions --------------------------------------------------------------
def test_while_stopped_the_controls_are_inactive_and_a_drag_sends_nothing(context, live):
    _home(live)
    page = _open(context, live, "landscape", scene=False)
    assert _api(live, "POST", "/api/stop", {"reason": "test"}).status_code == 200
    wait_for(lambda: page.locator("#pill-mode").inner_text() == "STOPPED", 10, what="the stop shown")
    sent = []
    page.on("request", lambda r: sent.append(r.url) if "/api/joints" in r.url or "/api/platform" in r.url else None)
    thumb = page.locator("#q0 .thumb").bounding_box()
    track = page.locator("#q0").bounding_box()
    x, y = _centre(thumb)
    _gesture(page, x, y, x + 0.3 * track["width"], y + 2, steps=12)  # a drag that sent 11 refused requests
    page.wait_for_timeout(500)
    assert sent == []
    assert "Release stop" in page.locator("#joint-msg").inner_text()
    assert "Release stop" in page.locator("#stop-note").inner_text()
    assert page.evaluate("document.body.classList.contains('stopped')")
    assert page.locator("#btn-go").is_disabled() and page.locator(".jog button").first.is_disabled()
    assert float(page.evaluate("getComputedStyle(document.querySelector('#card-joints .slider')).opacity")) < 0.6
    # the API's own refusal names the button too
    r = _api(live, "PUT", "/api/joints", {"q_deg": [1.0, 0.0, 0.0]})
    assert r.status_code == 409 and "Release stop button" in r.json()["detail"]
    page.locator("#btn-release").tap()
    wait_for(lambda: page.locator("#pill-mode").inner_text() == "ready", 10, what="released")
    assert not page.locator("#btn-go").is_disabled() and page.locator("#stop-note").inner_text() == ""
    page.close()


def test_cancel_stops_tracking_for_good(context, live):
    _home(live)
    page = _open(context, live, "portrait", scene=False)
    page.locator("#track").tap()
    page.locator("#tare").tap()  # untared: no reference needed
    page.locator("#btn-est-force").tap()
    wait_for(lambda: (a := _state(live)["active_run"]) and a["track"], 30, what="the tracking run")
    wait_for(lambda: page.locator("#btn-est-force").is_disabled(), 5, what="the button off while tracking")
    assert "Cancel it first" in page.locator("#btn-est-force").get_attribute("title")
    page.locator("#btn-est-force").tap(force=True)  # a second tap does nothing
    assert _api(live, "GET", "/api/estimations?status=queued").json()["data"] == []
    page.locator("#btn-cancel").tap()
    wait_for(lambda: _state(live)["active_run"] is None, 30, what="the run cancelled")
    page.wait_for_timeout(1500)
    assert _state(live)["active_run"] is None  # and nothing started after it
    assert not page.locator("#btn-est-force").is_disabled()
    page.close()


def test_the_target_and_load_boxes_follow_the_state_and_a_point_out_of_reach_is_offered(context, live):
    _home(live)
    page = _open(context, live, "landscape", scene=False)
    assert _api(live, "PUT", "/api/joints", {"q_deg": [20.0, 10.0, 5.0]}).status_code == 200
    assert _api(live, "PUT", "/api/simulation/load", {"force_n": [0, 0, -0.25]}).status_code == 200
    wait_for(lambda: not _state(live)["joints"]["moving"], 15, what="the move")
    p = _state(live)["platform"]["position_m"]
    want = [f"{1000 * v:.1f}" for v in p]
    wait_for(lambda: [page.locator(f"#{i}").get_attribute("placeholder") for i in ("tx", "ty", "tz")] == want, 5,
             what="the target boxes showing where the sphere is")
    assert [page.locator(f"#{i}").input_value() for i in ("tx", "ty", "tz")] == ["", "", ""]
    wait_for(lambda: page.locator("#sim-fz").get_attribute("placeholder") == "-0.250", 5, what="the load box")
    # Go with only z typed keeps x and y where they are; far too high: the nearest point is offered
    page.locator("#tz").fill("200")
    page.locator("#btn-go").tap()
    wait_for(lambda: page.locator("#btn-nearest").is_visible(), 20, what="the nearest point offered")
    assert "nearest point" in page.locator("#platform-msg").inner_text()
    assert page.locator("#tz").input_value() == ""  # sent: the box shows the state again
    page.locator("#btn-nearest").tap()
    wait_for(lambda: "moving to" in page.locator("#platform-msg").inner_text(), 20, what="the move to it")
    wait_for(lambda: not _state(live)["joints"]["moving"], 20, what="there")
    assert _state(live)["platform"]["position_m"][2] > p[2] + 0.01  # it went up, to the edge of the workspace
    page.close()


def test_the_model_calibration_shows_its_poses_and_asks_before_moving(context, live):
    _home(live)
    page = _open(context, live, "landscape", scene=False)
    page.locator("#card-calibration > summary").tap()
    page.locator("#mcal-start").tap()
    wait_for(lambda: page.locator("#mcal-plan li").count() == 4, 10, what="the 4 poses listed")
    items = page.locator("#mcal-plan li").all_inner_texts()
    assert items[0].startswith("pose 1: (0.0, 0.0, 0.0)") and "held out" in items[3] and "g hung" in items[1]
    assert "confirm" in page.locator("#mcal-msg").inner_text()
    assert _api(live, "GET", "/api/calibration/model").status_code == 404  # nothing started, nothing moved
    assert not _state(live)["joints"]["moving"]
    page.locator("#mcal-back").tap()
    assert page.locator("#mcal-plan").is_hidden() and page.locator("#mcal-start").is_visible()
    page.locator("#mcal-start").tap()
    page.locator("#mcal-confirm").tap()
    wait_for(lambda: _api(live, "GET", "/api/calibration/model").status_code == 200, 10, what="the run started")
    assert _api(live, "DELETE", "/api/calibration/model").status_code == 200
    def over():
        r = _api(live, "GET", "/api/calibration/model")
        return r.status_code == 404 or r.json()["status"] not in ("running", "waiting")

    wait_for(over, 60, what="the run cancelled")
    _api(live, "DELETE", "/api/calibration/model")  # its record too
    page.close()


# --- the 3-D view's rendering budget (static/viser_render.js) ---------------------------------
_RENDER_STATE_JS = """() => { const s = window.__trirodRenderState;
  return s && {renderer: s.renderer, software: s.software, capFps: s.capFps, tailFps: s.tailFps,
               contexts: s.contexts.map(({canvas, ...c}) => ({...c, view: canvas.hasAttribute("data-engine")}))}; }"""

# a loop in the view's page that draws a point with WebGL in every animation frame it gets, as a
# scene that changes all the time would; returns a function counting its frames over a window
_DRAW_LOOP_JS = """() => {
  const c = document.createElement("canvas"); c.width = c.height = 8; document.body.appendChild(c);
  const gl = c.getContext("webgl");
  const sh = (kind, src) => { const s = gl.createShader(kind); gl.shaderSource(s, src); gl.compileShader(s); return s; };
  const prog = gl.createProgram();
  gl.attachShader(prog, sh(gl.VERTEX_SHADER, "void main(){gl_Position=vec4(0.,0.,0.,1.);gl_PointSize=4.;}"));
  gl.attachShader(prog, sh(gl.FRAGMENT_SHADER, "void main(){gl_FragColor=vec4(1.);}"));
  gl.linkProgram(prog); gl.useProgram(prog);
  const loop = window.__drawLoop = { frames: 0 };
  const tick = () => { gl.clear(gl.COLOR_BUFFER_BIT); gl.drawArrays(gl.POINTS, 0, 1); loop.frames += 1; requestAnimationFrame(tick); };
  requestAnimationFrame(tick);
}"""
_COUNT_JS = """async (ms) => { const s = window.__trirodRenderState;
  const f0 = window.__drawLoop.frames, m0 = s.messages, t0 = performance.now();
  await new Promise((r) => setTimeout(r, ms));
  const dt = (performance.now() - t0) / 1000;
  return [(window.__drawLoop.frames - f0) / dt, (s.messages - m0) / dt]; }"""


def _view_frame(page):
    frame = page.frame(url=lambda u: "/viser" in u)
    assert frame is not None
    return frame


def test_the_3d_view_on_a_software_renderer_draws_without_msaa_and_a_touch_lifts_its_frame_budget(context, live):
    _home(live)
    page = _open(context, live, "landscape")
    frame = _view_frame(page)
    st = frame.evaluate(_RENDER_STATE_JS)
    assert st["software"] and "SwiftShader" in st["renderer"], st  # headless Chromium: WebGL in software
    assert st["capFps"] == 30 and st["tailFps"] == 4
    assert any(c["view"] for c in st["contexts"]), st
    assert all(not c["antialias"] and not c["preserveDrawingBuffer"] for c in st["contexts"]), st
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(page.frame_locator("#viser").locator("canvas[data-engine]").screenshot(),
                                     np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.std() > 5  # the scene still draws
    frame.evaluate(_DRAW_LOOP_JS)
    page.wait_for_timeout(300)
    idle, messages = frame.evaluate(_COUNT_JS, 2000)  # no one touches the view: frames as the budget allows
    assert 1.5 <= idle <= min(31, 5 + messages), (idle, messages)  # 4 per s, more after scene messages
    box = page.locator("#view").bounding_box()
    x, y = _centre(box)
    rates = []
    for _ in range(3):  # a finger on the view: frames as fast as they come, for about 1 s
        page.touchscreen.tap(x, y + 0.3 * box["height"])
        rates.append(frame.evaluate(_COUNT_JS, 700)[0])
    page.wait_for_timeout(1200)
    again, messages = frame.evaluate(_COUNT_JS, 2000)
    assert again <= min(31, 5 + messages), (again, messages)  # the budget holds again
    frame.evaluate("(() => { const s = window.__trirodRenderState; s.saved = [s.capFps, s.tailFps]; s.capFps = s.tailFps = 0; })()")
    free = frame.evaluate(_COUNT_JS, 1500)[0]  # what this machine does without a budget, now
    frame.evaluate("(() => { const s = window.__trirodRenderState; [s.capFps, s.tailFps] = s.saved; })()")
    lifted = max(rates)
    assert free > 1.5 * max(idle, again), (free, idle, again)
    assert lifted > 0.6 * free and lifted > 1.3 * max(idle, again), (lifted, rates, free, idle, again)
    page.close()


def test_with_a_gpu_the_3d_view_keeps_msaa_and_no_frame_budget(context, live):
    page = context.new_page()
    page.add_init_script("window.__trirodRender = {renderer: 'ANGLE (NVIDIA, NVIDIA GeForce GTX 1650 Direct3D11)'}")
    page.set_viewport_size({"width": 1180, "height": 820})
    page.goto(live.url + "/")
    page.frame_locator("#viser").locator("canvas[data-engine]").wait_for(state="visible", timeout=40_000)
    frame = _view_frame(page)
    st = frame.evaluate(_RENDER_STATE_JS)
    assert not st["software"] and st["capFps"] == 0 and st["tailFps"] == 0
    view = [c for c in st["contexts"] if c["view"]]  # three.js's canvas: the contexts as viser asks for them
    assert len(view) == 1 and view[0]["antialias"] and view[0]["preserveDrawingBuffer"], st
    frame.evaluate(_DRAW_LOOP_JS)
    page.wait_for_timeout(300)
    # not spaced: the software budget would hold the frames to 30 a second; more than 31 says
    # there is none (a fixed 35 failed once at 34 under the suite's load on a slow host)
    assert frame.evaluate(_COUNT_JS, 1500)[0] > 31
    page.close()
