"""Security, CORS, persistence across restarts and the 3-D view of ``trirod serve``."""

from __future__ import annotations

import time

import numpy as np
import pytest
from starlette.websockets import WebSocketDisconnect

from app.contracts.estimates import EstimationOptions
from app.contracts.runs import Run
from app.dashboard.main import create_app
from app.dashboard.scene import FORCE_RGB, STALE_RGB
from app.dashboard.settings import Settings, is_loopback
from app.dashboard.store import INTERRUPTED_MESSAGE, RunStore, StoreError
from app.dashboard.viser_proxy import RENDER_SCRIPT, with_render_script

from ..conftest_helpers import wait_for
from .._dashboard import DashboardClient, SAFE_Q_DEG, client_for, make_settings, wait_run

TOKEN = "s3cret-token-for-tests"


def test_loopback_detection():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and is_loopback("127.3.2.1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20") and not is_loopback("example.org")


def test_binding_off_loopback_requires_a_token(tmp_path):
    with pytest.raises(ValueError, match="token is required"):
        Settings(host="0.0.0.0", data_dir=tmp_path)
    with pytest.raises(ValueError, match="at least 8"):
        Settings(host="0.0.0.0", data_dir=tmp_path, token="short")
    for blank in (" " * 12, " padded-token "):  # a header loses the spaces: it could never match
        with pytest.raises(ValueError, match="without spaces"):
            Settings(host="0.0.0.0", data_dir=tmp_path, token=blank)
    assert Settings(host="0.0.0.0", data_dir=tmp_path, token=TOKEN).auth_required


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("sec"), host="0.0.0.0", token=TOKEN))


def test_state_changing_requests_need_the_token(secured):
    c = secured
    assert c.get("/api/health").json()["auth_required"] is True
    for method, path, body in [
        ("PUT", "/api/joints", {"q_deg": [1, 1, 1]}),
        ("POST", "/api/estimations", {"kind": "force"}),
        ("DELETE", "/api/estimations/abc", None),
        ("PUT", "/api/calibration", {"cameras": [{}]}),
        ("POST", "/api/stop", None),
        ("POST", "/api/stop/release", None),
        ("PUT", "/api/simulation/load", {"force_n": [0, 0, -0.1]}),
    ]:
        r = c.request(method, path, json=body)
        assert r.status_code == 401, (method, path, r.status_code)
        assert "token" in r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
        r = c.request(method, path, json=body, headers={"Authorization": "Bearer wrong-token-value"})
        assert r.status_code == 401
    good = {"Authorization": f"Bearer {TOKEN}"}
    assert c.get("/api/state", headers=good).json()["joints"]["commanded_deg"] == pytest.approx([0, 0, 0], abs=1e-6)
    assert c.put("/api/joints", json={"q_deg": [1, 1, 1]}, headers=good).status_code == 200
    c.cookies.set("trirod_token", TOKEN)  # the dashboard page's cookie works too
    assert c.post("/api/stop").status_code == 200
    assert c.post("/api/stop/release").status_code == 200
    c.cookies.clear()


def test_the_openapi_names_the_token_as_a_security_scheme(secured):
    spec = secured.get("/openapi.json").json()
    schemes = spec["components"]["securitySchemes"]
    assert any(s["type"] == "http" and s["scheme"] == "bearer" for s in schemes.values())
    assert spec["paths"]["/api/joints"]["put"]["security"]
    assert spec["paths"]["/api/state"]["get"]["security"]  # off loopback reads need it too
    assert "security" not in spec["paths"]["/api/health"]["get"]


def test_cors_is_off_unless_asked_for(tmp_path):
    origin = "http://lab-tablet.example"
    with DashboardClient(create_app(make_settings(tmp_path / "a"))) as c:
        r = c.get("/api/state", headers={"Origin": origin})
        assert "access-control-allow-origin" not in r.headers
    with DashboardClient(create_app(make_settings(tmp_path / "b", cors_origins=(origin,)))) as c:
        r = c.get("/api/state", headers={"Origin": origin})
        assert r.headers["access-control-allow-origin"] == origin
        r = c.get("/api/state", headers={"Origin": "http://elsewhere.example"})
        assert "access-control-allow-origin" not in r.headers


def _run(run_id: str, status: str, **changes) -> Run:
    return Run(id=run_id, kind="joints", method="geom-lm", options=EstimationOptions(), status=status,
               created_at=time.time(), **changes)


def test_the_store_uses_wal_and_marks_cut_short_runs_keeping_their_results(tmp_path):
    path = tmp_path / "runs.sqlite3"
    store = RunStore(path)
    assert store.journal_mode == "wal"
    store.put(_run("a", "running", iterations=7))
    store.put(_run("b", "queued"))
    store.put(_run("c", "done", iterations=1))
    store._db.close()  # a crash: no orderly shutdown
    again = RunStore(path)
    assert again.interrupted_at_open == 2
    for run_id in ("a", "b"):
        run = again.get(run_id)
        assert run.status == "failed" and run.message == INTERRUPTED_MESSAGE and run.finished_at is not None
    assert again.get("a").iterations == 7
    assert again.get("c").status == "done"
    runs, total = again.list(limit=2)
    assert total == 3 and len(runs) == 2 and runs[0].created_at >= runs[1].created_at
    again.close()


def test_a_file_that_is_not_a_store_is_one_clear_error(tmp_path):
    path = tmp_path / "runs.sqlite3"
    path.write_bytes(b"this is not a database" * 100)
    with pytest.raises(StoreError, match="cannot be used as the run store"):
        RunStore(path)


def test_runs_survive_a_restart(tmp_path):
    settings = make_settings(tmp_path)
    with DashboardClient(create_app(settings)) as c:
        assert c.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
        finished = c.post("/api/estimations", json={"kind": "joints"}).json()["id"]
        before = wait_run(c, finished)
        assert before["status"] == "done"
        live = c.post("/api/estimations", json={"kind": "joints", "options": {"track": True}}).json()["id"]
        wait_for(lambda: (a := c.get("/api/state").json()["active_run"]) and a["iterations"] >= 1, 30)
        # the server stops while the tracking run is live
    with DashboardClient(create_app(settings)) as c:
        assert c.get(f"/api/estimations/{finished}").json() == before
        cut = c.get(f"/api/estimations/{live}").json()
        assert cut["status"] == "failed" and cut["message"] == INTERRUPTED_MESSAGE
        assert cut["result"] is not None and cut["iterations"] >= 1  # its partial results are kept


def test_the_3d_view_page_loads_the_render_script_before_viser(tmp_path):
    """viser's page gets static/viser_render.js as its first script (it must run before viser's
    to set the WebGL context's attributes and the frame budget)."""
    assert with_render_script(b"<!doctype html><HTML><Head lang=x><meta charset=utf-8></head>") == (
        b"<!doctype html><HTML><Head lang=x>" + RENDER_SCRIPT + b"<meta charset=utf-8></head>")
    assert with_render_script(b"<header>no head</header>") == b"<header>no head</header>"
    with DashboardClient(create_app(make_settings(tmp_path, enable_scene=True))) as c:
        html = c.get("/viser/").content
        assert html.count(RENDER_SCRIPT) == 1
        assert html.find(b"<script") == html.find(RENDER_SCRIPT) < html.find(b"<script", html.find(RENDER_SCRIPT) + 1)
        js = c.get("/static/viser_render.js")
        assert js.status_code == 200 and b"__trirodRenderState" in js.content


def test_the_3d_view_through_one_port_is_a_view_only(tmp_path):
    with DashboardClient(create_app(make_settings(tmp_path, enable_scene=True))) as c:
        assert c.get("/api/health").json()["view"] == "at /viser/"
        r = c.get("/viser/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html") and b"<html" in r.content
        with c.websocket_connect("/viser", subprotocols=["viser-v1.1.1"]) as ws:
            assert ws.accepted_subprotocol == "viser-v1.1.1"
            assert len(ws.receive_bytes()) > 100  # the scene's backlog: nodes and GUI
        # every input viser serves (to the proxy or to anything on its loopback port) is a view option
        scene = c.app.state.scene
        inputs = list(scene.server.gui._gui_input_handle_from_uuid.values())
        assert sorted(h.label for h in inputs) == ["Arrow shows", "Cameras", "Estimated shape", "Force arrow",
                                                  "Measured sphere"]
        before = c.get("/api/state").json()["joints"]["commanded_rad"]
        for h in inputs:  # runs its callbacks, as a client's update would
            h.value = "fused" if h.label == "Arrow shows" else not h.value
        time.sleep(0.2)
        assert c.get("/api/state").json()["joints"]["commanded_rad"] == before


def test_the_3d_view_draws_a_tared_force_estimate_its_ghost_and_its_stale_mark(tmp_path, caplog):
    """The arrow, its label and the ghost rods follow the estimate in the scene; once the robot
    moves they turn grey (viser's colour setters take arrays only: a tuple failed every update)."""
    caplog.set_level("ERROR", logger="trirod.scene")
    with DashboardClient(create_app(make_settings(tmp_path, enable_scene=True))) as c:
        scene = c.app.state.scene
        assert c.put("/api/simulation/load", json={"force_n": [0.0, 0.0, 0.0]}).status_code == 200
        assert c.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
        ref = wait_run(c, c.post("/api/estimations", json={"kind": "joints", "options": {"set_reference": True}})
                       .json()["id"])
        assert ref["status"] == "done", ref["message"]
        assert c.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.3]}).status_code == 200
        force = wait_run(c, c.post("/api/estimations", json={"kind": "force", "options": {"tare": True}}).json()["id"])
        assert force["status"] == "done", force["message"]
        norm = float(np.linalg.norm(force["result"]["force_n"]))
        wait_for(lambda: scene.force_arrow.visible and scene.ghost.visible, 5, what="the arrow and the ghost")
        tip = np.asarray(scene.force_arrow.points)[0]
        assert tip[1, 2] < tip[0, 2]  # points down, as the hanging mass pulls
        assert scene.force_label.text.startswith(f"F = {norm:.3f} +- ") and "stale" not in scene.force_label.text
        assert list(np.asarray(scene.force_arrow.colors).reshape(-1)[:3]) == list(FORCE_RGB)
        assert c.put("/api/joints", json={"q_deg": [12.0, 15.0, 5.0]}).status_code == 200
        wait_for(lambda: list(np.asarray(scene.ghost.colors).reshape(-1)[:3]) == list(STALE_RGB), 5,
                 what="the ghost marked stale after a move")
        assert list(np.asarray(scene.force_arrow.colors).reshape(-1)[:3]) == list(STALE_RGB)
        assert "(stale: the robot moved)" in scene.force_label.text
    assert not [r for r in caplog.records if r.name == "trirod.scene"], caplog.text


def test_the_3d_view_needs_the_token_off_loopback(tmp_path):
    settings = make_settings(tmp_path, enable_scene=True, host="0.0.0.0", token=TOKEN)
    with DashboardClient(create_app(settings)) as c:
        with pytest.raises(WebSocketDisconnect) as info:
            with c.websocket_connect("/viser/", subprotocols=["viser-v1.1.1"]) as ws:
                ws.receive_bytes()
        assert info.value.code == 1008
        c.cookies.set("trirod_token", TOKEN)
        with c.websocket_connect("/viser/", subprotocols=["viser-v1.1.1"]) as ws:
            assert len(ws.receive_bytes()) > 100
