"""The access guard: served host names (DNS rebinding), the page's own origin (cross-site
requests and WebSockets), and one token rule for REST, streams and the 3-D view."""

from __future__ import annotations

import pytest
from starlette.websockets import WebSocketDisconnect

from app.dashboard.access import AccessRule, presented_token, same_origin, split_host
from app.dashboard.settings import Settings

from .._dashboard import SAFE_Q_DEG, client_for, make_settings, near, present_deg

TOKEN = "s3cret-token-for-tests"
EVIL_HOST = {"Host": "attacker.example:8080"}
EVIL_ORIGIN = {"Origin": "http://attacker.example"}


@pytest.fixture(scope="module")
def loopback(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("loop"), sim_force=(0.0, 0.0, 0.0)))


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("sec"), host="0.0.0.0", token=TOKEN))


# --- the rule itself -------------------------------------------------------------------------
def test_host_values_are_split_into_name_and_port():
    assert split_host("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert split_host("[::1]:8080") == ("::1", 8080)
    assert split_host("LocalHost") == ("localhost", None)
    assert split_host("user@attacker.example") == ("", None)
    assert split_host("") == ("", None)


def test_an_origin_is_the_servers_own_only_with_the_same_name_and_port():
    assert same_origin("http://127.0.0.1:8080", "127.0.0.1:8080")
    assert same_origin("https://robot.lab", "robot.lab")  # a proxy on the default port
    assert same_origin("http://robot.lab", "robot.lab:80")
    assert not same_origin("http://127.0.0.1:9999", "127.0.0.1:8080")
    assert not same_origin("http://attacker.example:8080", "127.0.0.1:8080")
    assert not same_origin("null", "127.0.0.1:8080")
    assert not same_origin("file://", "127.0.0.1:8080")


def test_the_token_comes_from_the_bearer_header_or_the_pages_cookie():
    assert presented_token({"authorization": "Bearer abc"}) == "abc"
    assert presented_token({"cookie": "x=1; trirod_token=s%20t"}) == "s t"
    assert presented_token({"authorization": "Basic abc", "cookie": "trirod_token=c"}) == "c"
    assert presented_token({}) == ""


def test_a_loopback_server_answers_to_loopback_names_and_the_allowed_ones_only(tmp_path):
    rule = AccessRule.from_settings(Settings(data_dir=tmp_path, allowed_hosts=("robot.lab",)))
    for ok in ("127.0.0.1:8080", "localhost:8080", "[::1]:8080", "robot.lab"):
        assert rule.host_refusal({"host": ok}) is None, ok
    for bad in ("attacker.example:8080", "127.0.0.1.attacker.example", "", "0.0.0.0:8080"):
        assert "DNS rebinding" in rule.host_refusal({"host": bad}), bad
    with pytest.raises(ValueError, match="allowed_hosts"):
        Settings(data_dir=tmp_path, allowed_hosts=("*.lab",))


# --- DNS rebinding and cross-site requests on the default loopback server --------------------
def test_a_rebound_host_name_cannot_move_the_robot(loopback):
    before = present_deg(loopback)
    r = loopback.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}, headers=EVIL_HOST)
    assert r.status_code == 400 and "attacker.example" in r.json()["detail"]
    assert loopback.get("/api/state", headers=EVIL_HOST).status_code == 400  # nor read it
    assert loopback.get("/", headers=EVIL_HOST).status_code == 400
    with pytest.raises(WebSocketDisconnect) as info:
        with loopback.websocket_connect("/api/state/ws", headers=EVIL_HOST) as ws:
            ws.receive_text()
    assert info.value.code == 1008
    assert near(present_deg(loopback), before, 1e-6)
    assert loopback.get("/api/state").json()["joints"]["commanded_deg"] == pytest.approx(before, abs=1e-6)


def test_a_cross_site_page_can_neither_stop_nor_move_the_robot(loopback):
    r = loopback.post("/api/stop", headers=EVIL_ORIGIN)  # a "simple" POST needs no preflight
    assert r.status_code == 403 and "another origin" in r.json()["detail"]
    r = loopback.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}, headers=EVIL_ORIGIN)
    assert r.status_code == 403
    r = loopback.post("/api/stop", headers={"Sec-Fetch-Site": "cross-site"})
    assert r.status_code == 403
    assert loopback.get("/api/state").json()["stop"]["active"] is False
    # the page itself (its own origin) and clients without an Origin (curl, scripts) pass
    assert loopback.post("/api/stop", headers={"Origin": "http://127.0.0.1:8080"}).status_code == 200
    assert loopback.get("/api/state").json()["stop"]["active"] is True
    assert loopback.post("/api/stop/release").status_code == 200


def test_a_cross_site_page_cannot_open_the_websockets(loopback):
    for path in ("/api/state/ws", "/api/force/ws"):
        with pytest.raises(WebSocketDisconnect) as info:
            with loopback.websocket_connect(path, headers=EVIL_ORIGIN) as ws:
                ws.receive_text()
        assert info.value.code == 1008, path
    with loopback.websocket_connect("/api/state/ws", headers={"Origin": "http://localhost:8080",
                                                                "Host": "localhost:8080"}) as ws:
        assert ws.receive_text().startswith("{")


def test_cross_site_reads_get_no_cors_permission(loopback):
    r = loopback.get("/api/state", headers=EVIL_ORIGIN)  # a read may pass; the browser hides it
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


# --- off loopback: one token rule for reads and writes ----------------------------------------
READS = ["/api/state", "/api/estimations", "/api/cameras", "/api/calibration", "/api/simulation",
         "/api/estimations/force-history", "/api/cameras/0/frame.jpg"]


def test_off_loopback_reads_need_the_token_too(secured):
    for path in READS:
        r = secured.get(path)
        assert r.status_code == 401, path
        assert r.headers["www-authenticate"] == "Bearer" and "token" in r.json()["detail"]
    good = {"Authorization": f"Bearer {TOKEN}"}
    assert secured.get("/api/state", headers=good).status_code == 200
    assert secured.get("/api/calibration", headers=good).status_code == 200


def test_the_page_and_liveness_stay_readable_without_the_data_directory(secured):
    assert secured.get("/").status_code == 200
    assert secured.get("/static/app.js").status_code == 200
    assert secured.get("/openapi.json").status_code == 200
    health = secured.get("/api/health").json()
    assert health["auth_required"] and health["read_requires_token"]
    assert health["data_dir"] is None  # where the data are kept is not told to strangers
    full = secured.get("/api/health", headers={"Authorization": f"Bearer {TOKEN}"}).json()
    assert full["data_dir"]


@pytest.mark.parametrize("way", ["header", "cookie"])
def test_the_streams_take_the_same_header_and_cookie(secured, way):
    for path in ("/api/state/ws", "/api/force/ws"):
        with pytest.raises(WebSocketDisconnect) as info:
            with secured.websocket_connect(path) as ws:
                ws.receive_text()
        assert info.value.code == 1008
        with pytest.raises(WebSocketDisconnect):  # a token in the URL is not one of the ways
            with secured.websocket_connect(f"{path}?token={TOKEN}") as ws:
                ws.receive_text()
    headers = {"Authorization": f"Bearer {TOKEN}"} if way == "header" else {}
    if way == "cookie":
        secured.cookies.set("trirod_token", TOKEN)
    try:
        with secured.websocket_connect("/api/state/ws", headers=headers) as ws:
            assert ws.receive_text().startswith("{")
        with secured.websocket_connect("/api/force/ws", headers=headers) as ws:
            assert '"fused"' in ws.receive_text()
        assert secured.get("/api/cameras/0/frame.jpg", headers=headers).status_code in (200, 503)
        assert secured.get("/api/state", headers=headers).status_code == 200
    finally:
        secured.cookies.clear()


def test_anonymous_read_lets_viewers_read_but_not_command(tmp_path):
    for c in client_for(make_settings(tmp_path, host="0.0.0.0", token=TOKEN, anonymous_read=True)):
        assert c.get("/api/state").status_code == 200
        assert c.get("/api/health").json()["read_requires_token"] is False
        with c.websocket_connect("/api/state/ws") as ws:
            assert ws.receive_text().startswith("{")
        assert c.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 401
        spec = c.get("/openapi.json").json()
        assert "security" not in spec["paths"]["/api/state"]["get"]
        assert spec["paths"]["/api/joints"]["put"]["security"]
