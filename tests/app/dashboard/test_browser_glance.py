"""Issue 27, the page read at a glance, checked as its tablet session was: headless Chromium at
820 x 1180 and 1180 x 820 with touch, every control's box measured (44 x 44 px at least), every
form control's visible label read, a positioning run compared with the state and the 3-D view,
the calibration in use after a reload (and no 404 polled meanwhile), and the software
renderer's notice in a corner of the view, dismissed for good.

test_browser.py's setup (Debian's Chromium, skipped with the reason when it or playwright is
missing); screenshots go to artifacts/dashboard/glance_*.png.
"""

from __future__ import annotations

import json
import math
import time
from types import SimpleNamespace

import httpx
import numpy as np
import pytest

from ..conftest_helpers import wait_for
from .._browser import ARTIFACTS, VIEWPORTS, require_chromium, tablet_context, tap
from .._browser import api as _api
from .._browser import open_dashboard as _open
from .._browser import overlaps as _overlaps
from .._browser import state as _state
from .._dashboard import LiveServer, free_port, make_settings, near, wait_run

pytestmark = pytest.mark.browser

TOUCH_PX = 44.0
"""The smallest touch target (the common guideline, WCAG 2.5.5 and the platforms')."""
OFFSETS_DEG = (0.21, -0.34, 0.12)
"""The joint offsets of the calibrated configuration this server starts with."""
RECORD_RUN = SimpleNamespace(  # what a model calibration run of an earlier session had found
    id="5e1f0c2a9b7d", spec=SimpleNamespace(mass_g=50.0, poses=[0, 1, 2]),
    result={"joint_offsets_deg": list(OFFSETS_DEG), "stiffness_scale": 1.012, "stiffness_calibrated": True,
            "force_model_error": 0.02, "fit_rms_px": 0.137, "joint_error_rms_deg_before": 0.412,
            "joint_error_rms_deg_after": 0.061, "held_out_error_max_deg_before": 0.533,
            "held_out_error_max_deg_after": 0.094, "rms_px_before": 0.41, "rms_px_after": 0.22,
            "refined_cameras": False})
MADE_AT = 1_767_000_000.0
"""When that calibration was applied [Unix s] (late December 2025)."""

require_chromium()  # else the module is skipped, and says why


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The simulated robot with the 3-D view, started on a data directory where a model
    calibration of an earlier session left its configuration and its record (as its apply
    writes them), so that the calibration card has a calibrated model to tell about."""
    from app.dashboard.model_calibration import model_record
    from model import DEFAULT_CONFIG, save_config

    data = tmp_path_factory.mktemp("glance")
    settings = make_settings(data, enable_scene=True, port=free_port(), sim_force=(0.0, 0.0, 0.0))
    save_config(DEFAULT_CONFIG.replace(joint_offsets=tuple(math.radians(v) for v in OFFSETS_DEG),
                                       stiffness_scale=1.012), settings.saved_config_path)
    settings.saved_model_record_path.write_text(json.dumps(model_record(RECORD_RUN, MADE_AT)))
    with LiveServer(settings) as server:
        yield server


@pytest.fixture(scope="module")
def context(live):
    with tablet_context() as ctx:
        yield ctx


def _home(live, q=(0.0, 0.0, 0.0)):
    assert _api(live, "PUT", "/api/joints", {"q_deg": list(q)}).status_code == 200
    wait_for(lambda: near((s := _state(live))["joints"]["present_deg"], q) and not s["joints"]["moving"], 20,
             what=f"the robot at {q}")


# every control a finger can reach, measured as laid out (not rendered: skipped), with its label
_CONTROLS_JS = """() => {
  const out = [];
  for (const el of document.querySelectorAll("button, input, select, textarea, summary, a[href], .slider .thumb")) {
    const r = el.getBoundingClientRect();
    if (r.width === 0 && r.height === 0) continue;  // not laid out: hidden
    const labels = el.labels ? Array.from(el.labels).filter((l) => l.getBoundingClientRect().width > 0)
      .map((l) => l.innerText.trim()).filter(Boolean) : [];
    out.push({ id: el.id || el.className || el.tagName, tag: el.tagName.toLowerCase(), type: el.type || "",
               text: (el.innerText || "").trim().slice(0, 40), w: r.width, h: r.height, labels });
  }
  return out;
}"""


def test_every_control_is_a_44_px_target_with_a_visible_label_at_both_sizes(context, live):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    _home(live)
    page = _open(context, live, "portrait", scene=False)
    tap(page, "#card-calibration > summary")  # its controls too
    wait_for(lambda: page.locator("#cal-open").is_visible(), 5, what="the calibration card open")
    for viewport, (w, h) in VIEWPORTS.items():
        page.set_viewport_size({"width": w, "height": h})
        page.wait_for_timeout(200)
        controls = page.evaluate(_CONTROLS_JS)
        assert len(controls) >= 40, len(controls)
        small = [c for c in controls if c["w"] < TOUCH_PX - 0.5 or c["h"] < TOUCH_PX - 0.5]
        assert small == [], (viewport, small)
        kinds = {(c["tag"], c["type"]) for c in controls}
        assert {("input", "checkbox"), ("input", "number"), ("select", "select-one"), ("a", "")} <= kinds, kinds
        # every form control says what it is, in words on the screen
        unlabelled = [c for c in controls if c["tag"] in ("input", "select") and not c["labels"]]
        assert unlabelled == [], (viewport, unlabelled)
        by_id = {c["id"]: c for c in controls}
        assert [by_id[i]["labels"] for i in ("tx", "ty", "tz")] == [["x"], ["y"], ["z"]]
        assert page.locator("#card-joints h3.sub").inner_text().replace("\n", " ") == "Sphere (mm)"  # the unit
        assert [by_id[f"n{k}"]["labels"] for k in range(3)] == [["q1"], ["q2"], ["q3"]]
        assert "(deg)" in page.locator("#card-joints h2").inner_text()
        assert by_id["jog-step"]["labels"] == ["move by"] and by_id["plot-source"]["labels"] == ["force plot of"]
        assert by_id["corrected"]["labels"] == ["camera-corrected"]
        # the cryptic words are gone, the documentation is one tap away
        text = page.locator("body").inner_text()
        assert "sphere mm" not in text and "F -" not in text
        assert page.locator("#pill-force").inner_text() == "no force estimate"
        assert page.locator("#link-docs").get_attribute("href") == "/docs"
        page.screenshot(path=str(ARTIFACTS / f"glance_{viewport}.png"))
    page.close()
    docs = _api(live, "GET", "/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()


def test_a_thumb_covers_neither_its_label_at_0_deg_nor_its_number_box_at_90_deg(context, live):
    page = _open(context, live, "portrait", scene=False)
    for q, end in ((0.0, "left"), (90.0, "right")):
        _home(live, (q, q, q))
        wait_for(lambda: page.locator("#n2").input_value() == f"{q:.1f}", 5, what="the boxes at the joints")
        for viewport, (w, h) in VIEWPORTS.items():
            page.set_viewport_size({"width": w, "height": h})
            page.wait_for_timeout(200)
            for k in range(3):
                row = page.locator(".joint").nth(k)
                thumb = row.locator(".thumb").bounding_box()
                assert thumb["width"] >= TOUCH_PX and thumb["height"] >= TOUCH_PX, thumb
                slider, label, box = (row.locator(s).bounding_box() for s in (".slider", "label", "input"))
                assert not _overlaps(thumb, box) and not _overlaps(thumb, label), (viewport, q, k, thumb, box, label)
                if end == "right":  # at the end of its rail: flush with the slider's right edge, short of the box
                    assert thumb["x"] + thumb["width"] == pytest.approx(slider["x"] + slider["width"], abs=1.0)
                    assert box["x"] - (thumb["x"] + thumb["width"]) >= 8
                else:
                    assert thumb["x"] == pytest.approx(slider["x"], abs=1.0)
    page.close()
    _home(live)


def _green(img) -> np.ndarray:
    """Where an RGB image is green as the measured sphere's wireframe is (shaded); viser's
    "Connected" icon is green too, so the tests compare images with and without the wireframe."""
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return (g > 110) & (g > r + 60) & (g > b + 25)


def _canvas_rgb(page):
    import cv2

    png = page.frame_locator("#viser").locator("canvas[data-engine]").screenshot()
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_a_positioning_run_names_both_positions_on_the_page_in_the_state_and_in_the_3d_view(context, live):
    from app.dashboard.scene import MEASURED_RGB, MODEL_LABEL, STALE_RGB

    _home(live, (10.0, 10.0, 10.0))
    page = _open(context, live, "landscape")
    assert "not measured yet" in page.locator("#s-meas").inner_text() and page.locator("#row-diff").is_hidden()
    start = np.asarray(_state(live)["platform"]["position_m"])
    target_mm = np.round(1e3 * start + [3.0, -2.0, -8.0], 1)
    for k, axis in enumerate("xyz"):  # typed by touch, as a person does
        tap(page, f"#t{axis}")
        page.keyboard.type(f"{target_mm[k]:.1f}")
    tap(page, "#corrected")
    assert page.locator("#corrected").is_checked()
    tap(page, "#btn-go")
    wait_for(lambda: "positioning run" in page.locator("#platform-msg").inner_text(), 10, what="the run queued")
    run_id = page.locator("#platform-msg").inner_text().split("positioning run ")[1].split(":")[0]
    with httpx.Client(base_url=live.url, timeout=10) as client:
        run = wait_run(client, run_id, 120)
    out = run["position_outcome"]
    assert run["status"] == "done" and out["success"], run["message"]
    st = wait_for(lambda: (s := _state(live))["active_run"] is None and s["platform"]["measured"]["run_id"] == run_id
                  and s, 10, what="the state after the run")
    model = np.asarray(st["platform"]["position_m"])
    measured = st["platform"]["measured"]
    meas = np.asarray(measured["position_m"])
    target = target_mm / 1e3
    assert np.linalg.norm(meas - target) <= 1e-4 + 1e-9  # the cameras see the sphere on target (0.1 mm)
    dist = measured["model_distance_m"]
    assert dist == pytest.approx(np.linalg.norm(model - meas), abs=1e-9) and dist > 0.3e-3  # the model's mismatch

    # the page: both positions, named, with their difference, and the run's message says why they differ
    fmt = lambda a: ", ".join(f"{1e3 * v:.2f}" for v in a)  # noqa: E731 - the page's own format
    wait_for(lambda: fmt(meas) in page.locator("#s-meas").inner_text(), 5, what="the measured sphere shown")
    assert page.locator("#s-pos").inner_text() == fmt(model) + " mm"
    names = page.locator("#card-state th").all_inner_texts()
    assert "sphere\nmodel at the present joints" in names and "sphere\nmeasured by the cameras" in names
    assert page.locator("#s-diff").inner_text().startswith(f"{1e3 * dist:.2f} mm")
    said = page.locator("#run-msg").inner_text()
    assert f"the cameras measure the sphere {1e3 * out['error_m']:.3f} mm from the target" in said, said
    assert f"the model at the present joints puts it {1e3 * out['model_error_m']:.2f} mm away" in said, said
    wait_for(lambda: f"the cameras measure {1e3 * out['error_m']:.3f} mm from the target, the model "
             f"{1e3 * out['model_error_m']:.2f} mm" in page.locator("#runs li").first.inner_text(), 5,
             what="the run in the Estimation list")
    # a corrected Go with empty boxes stays where the cameras see the sphere, an open-loop one where the model does
    assert [page.locator(f"#t{a}").get_attribute("placeholder") for a in "xyz"] == [f"{1e3 * v:.1f}" for v in meas]
    tap(page, "#corrected")
    assert [page.locator(f"#t{a}").get_attribute("placeholder") for a in "xyz"] == [f"{1e3 * v:.1f}" for v in model]

    # the 3-D view: the model's sphere (solid) and the cameras' (a green wireframe), each labelled
    scene = live.server.config.app.state.scene
    wait_for(lambda: scene.measured.visible, 5, what="the measured sphere drawn")
    assert np.asarray(scene.measured.position) == pytest.approx(meas, abs=1e-9)
    assert np.asarray(scene.sphere.position) == pytest.approx(model, abs=1e-9)
    assert tuple(scene.measured.color) == tuple(MEASURED_RGB)
    assert scene.measured_label.text == f"measured by the cameras: the model is {1e3 * dist:.2f} mm off"
    assert scene.model_label.visible and scene.model_label.text == MODEL_LABEL
    page.wait_for_timeout(1500)
    shown = _green(_canvas_rgb(page))
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "glance_positioning_landscape.png"))
    scene.show_measured.value = False  # the view option: the wireframe goes (what the pixels show is it)
    wait_for(lambda: not scene.measured.visible, 5, what="the wireframe hidden")
    page.wait_for_timeout(1500)
    hidden = _green(_canvas_rgb(page))
    scene.show_measured.value = True
    assert (shown & ~hidden).sum() >= 30 and (hidden & ~shown).sum() <= 5, (shown.sum(), hidden.sum())

    # the robot moves on: the measurement is of another pose, and all three places say so
    tap(page, 'button[aria-label="z plus"]')
    wait_for(lambda: _state(live)["platform"]["measured"]["stale"], 20, what="the stale measurement")
    wait_for(lambda: "stale" in page.locator("#s-meas").inner_text(), 5, what="the page's stale mark")
    assert page.locator("#row-diff").is_hidden()
    wait_for(lambda: tuple(scene.measured.color) == tuple(STALE_RGB), 5, what="the grey wireframe")
    assert "stale" in scene.measured_label.text
    page.close()


def test_after_a_reload_the_calibration_card_says_what_is_in_use_and_polls_no_404(context, live):
    # the cameras as `trirod calibrate cameras` writes them (a board on the fixture, per-camera RMS)
    cams = _api(live, "GET", "/api/calibration").json()["cameras"]
    made = time.time()
    entry = {"made_at": made, "board": {"type": "charuco", "cols": 9, "rows": 6, "square_m": 0.02},
             "fixture": {"center_m": [0, 0, 0.08], "rotation_vector": [0, 0, 0]}, "rms_px": [0.051, 0.062],
             "warnings": [], "report": "calibration.report.json"}
    assert _api(live, "PUT", "/api/calibration", {"cameras": cams, "calibration": entry}).status_code == 200
    page = _open(context, live, "portrait", scene=False)
    page.reload()  # what a person sees after a reload, before opening anything
    wait_for(lambda: "in use" in page.locator("#cal-summary").inner_text(), 10, what="the card's summary")
    line = page.locator("#cal-summary").inner_text()
    assert "cameras board-calibrated" in line and "RMS 0.06 px" in line, line
    assert "model calibrated" in line and "joints error 0.06°" in line, line
    bad, errors, polls = [], [], []
    page.on("response", lambda r: bad.append((r.status, r.url)) if r.status >= 400 else None)
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("request", lambda r: polls.append(time.monotonic()) if "/api/calibration/overview" in r.url else None)
    tap(page, "#card-calibration > summary")
    page.wait_for_timeout(4600)  # open: it polls every 2 s
    assert bad == [] and errors == [], (bad, errors)
    assert len(polls) >= 3 and all(1.5 < b - a < 2.8 for a, b in zip(polls, polls[1:])), polls
    cameras, model = (page.locator("#cal-in-use td").nth(k).inner_text() for k in range(2))
    date = page.evaluate("(t) => new Date(t * 1000).toLocaleString([], {dateStyle: 'medium', timeStyle: 'short'})",
                         made)
    assert "calibrated with a printed board (ChArUco 9 x 6, 20 mm squares)" in cameras and f"made {date}" in cameras
    assert "reprojection RMS left 0.051 px, right 0.062 px" in cameras and "registered to the robot's frame" in cameras
    model_date = page.evaluate(
        "(t) => new Date(t * 1000).toLocaleString([], {dateStyle: 'medium', timeStyle: 'short'})", MADE_AT)
    assert f"calibrated by the model calibration run {RECORD_RUN.id}" in model and f"made {model_date}" in model
    assert "joints error RMS 0.412° before, 0.061° after" in model and "held-out pose 0.533° before, 0.094° after" in model
    assert "joint offsets 0.210, -0.340, 0.120°, EI scale 1.0120 (with 50 g)" in model, model
    page.screenshot(path=str(ARTIFACTS / "glance_calibration_portrait.png"))
    page.close()


def _robot_box(img, offset):
    """The robot on the screen, as a box in page coordinates: its orange sphere and its dark base
    (a blob: thin dark strokes, text, opened away) in a canvas screenshot with nothing over it."""
    import cv2

    r, g, b = (img[..., k].astype(int) for k in range(3))
    sphere = (r > 150) & (r - b > 100) & (g > 80) & (g < r - 20)
    base = cv2.morphologyEx(((r < 70) & (g < 70) & (b < 80)).astype(np.uint8), cv2.MORPH_OPEN,
                            np.ones((7, 7), np.uint8)).astype(bool)
    assert sphere.sum() >= 5 and base.sum() >= 50, (sphere.sum(), base.sum())
    ys, xs = np.nonzero(sphere | base)
    return {"x": offset["x"] + xs.min(), "y": offset["y"] + ys.min(), "width": xs.max() - xs.min() + 1,
            "height": ys.max() - ys.min() + 1}


def test_the_software_renderer_notice_sits_in_a_corner_and_stays_dismissed(context, live):
    _home(live, (20.0, 20.0, 20.0))
    scene = live.server.config.app.state.scene
    scene.show_cameras.value = False  # the frustums' images show orange rods: the sphere alone is orange
    notice_sel = "#webgl-software-rendering"
    for viewport in VIEWPORTS:
        page = _open(context, live, viewport)
        view = page.frame_locator("#viser")
        notice = view.locator(notice_sel)
        notice.wait_for(state="visible", timeout=10_000)
        box, area = notice.bounding_box(), page.locator("#view").bounding_box()
        assert box["x"] - area["x"] <= 16 and area["y"] + area["height"] - (box["y"] + box["height"]) <= 16, (box, area)
        assert box["height"] <= 60 and box["width"] <= 0.45 * area["width"], box  # one short line, in the corner
        canvas = view.locator("canvas[data-engine]").bounding_box()
        frame = page.frame(url=lambda u: "/viser" in u)
        frame.evaluate(f"document.querySelector('{notice_sel}').style.visibility = 'hidden'")  # the scene alone
        page.wait_for_timeout(300)
        robot = _robot_box(_canvas_rgb(page), canvas)  # where the robot is on the screen
        frame.evaluate(f"document.querySelector('{notice_sel}').style.visibility = ''")
        assert not _overlaps(box, robot), (box, robot)
        close = view.locator(f"{notice_sel} .mantine-Notification-closeButton").bounding_box()
        assert close["width"] >= TOUCH_PX - 0.5 and close["height"] >= TOUCH_PX - 0.5, close
        if viewport == "landscape":  # dismissed by a tap: gone, and gone after a reload too
            page.touchscreen.tap(close["x"] + close["width"] / 2, close["y"] + close["height"] / 2)
            notice.wait_for(state="hidden", timeout=5_000)
            page.reload()
            view.locator("canvas[data-engine]").wait_for(state="visible", timeout=40_000)
            page.wait_for_timeout(1500)
            assert not view.locator(notice_sel).is_visible()
            assert page.frame(url=lambda u: "/viser" in u).evaluate("window.__trirodRenderState.noticeDismissed")
        page.close()
    scene.show_cameras.value = True
    _home(live)
