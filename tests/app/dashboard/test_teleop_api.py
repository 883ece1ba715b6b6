"""``WS /api/teleop`` against the in-process app on the simulated robot: one holder at a time,
explicit take and release, a short master run end to end, the hold of a lost master, refusals
(Origin, token, bad messages), the simulated wall, and the messages' one schema."""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import pytest
from starlette.websockets import WebSocketDisconnect

from app.contracts.teleop import teleop_messages_schema

from ..conftest_helpers import wait_for
from .._dashboard import client_for, make_settings, near, present_deg

TOKEN = "s3cret-token-for-tests"
HOME_DEG = [30.0, 30.0, 30.0]
SCHEMA_FILE = Path(__file__).resolve().parents[3] / "docs" / "teleop_messages.schema.json"


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("teleop"), sim_force=(0.0, 0.0, 0.0)))


def _home(client) -> None:
    assert client.put("/api/joints", json={"q_deg": HOME_DEG}).status_code == 200
    wait_for(lambda: near(present_deg(client), HOME_DEG, 0.2) and not client.get("/api/state").json()["joints"]["moving"],
             10, what="the home pose")


def _until(ws, pred, limit: int = 2000) -> dict:
    """The first message ``pred`` accepts (force messages arrive at 100 Hz, stats every second)."""
    for _ in range(limit):
        msg = json.loads(ws.receive_text())
        if pred(msg):
            return msg
    raise AssertionError("no such message")


class _Hand:
    def __init__(self, ws) -> None:
        self.ws, self.seq = ws, 0
        self._keep: threading.Thread | None = None
        self._stop = threading.Event()

    def send(self, x, *, enable: bool = True, clutch: bool = False) -> float:
        self.seq += 1
        t = time.monotonic()
        self.ws.send_text(json.dumps({"type": "sample", "seq": self.seq, "t": t, "position_m": list(x),
                                      "enable": enable, "clutch": clutch, "work_j": 0.0}))
        return t

    def keep(self, x):
        """Go on sending ``x`` at 100 Hz (a master does not fall silent while the test reads);
        returns the seq it starts from."""
        start = self.seq + 1

        def run():
            while not self._stop.is_set():
                self.send(x)
                time.sleep(0.01)

        self._keep = threading.Thread(target=run, daemon=True)
        self._keep.start()
        return start

    def stop(self) -> None:
        self._stop.set()
        if self._keep is not None:
            self._keep.join(2)


def test_sessions_watch_until_they_take_control_and_one_holds_it_at_a_time(app):
    with app.websocket_connect("/api/teleop") as a, app.websocket_connect("/api/teleop") as b:
        first = json.loads(a.receive_text())
        assert first["type"] == "status" and first["holder"] is None and not first["you_hold_control"]
        a.send_text(json.dumps({"type": "hello", "name": "master A"}))
        a.send_text(json.dumps({"type": "take"}))
        held = _until(a, lambda m: m["type"] == "status" and m["you_hold_control"])
        assert held["holder"]["name"] == "master A"
        b.send_text(json.dumps({"type": "hello", "name": "master B"}))
        b.send_text(json.dumps({"type": "take"}))
        refused = _until(b, lambda m: m["type"] == "error")
        assert "control is held by master A" in refused["detail"] and "take_over" in refused["detail"]
        assert app.get("/api/state").json()["teleop"]["holder"]["name"] == "master A"
        b.send_text(json.dumps({"type": "take", "take_over": True}))  # explicit: A is told who took it
        _until(b, lambda m: m["type"] == "status" and m["you_hold_control"])
        told = _until(a, lambda m: m["type"] == "status" and "taken over by master B" in m["reason"])
        assert not told["you_hold_control"] and told["holder"]["name"] == "master B"
        a.send_text(json.dumps({"type": "release"}))
        assert "does not hold control" in _until(a, lambda m: m["type"] == "error")["detail"]
        b.send_text(json.dumps({"type": "release"}))
        _until(b, lambda m: m["type"] == "status" and m["holder"] is None)
    assert wait_for(lambda: app.get("/api/state").json()["teleop"]["holder"] is None, 5)


def test_the_line_checks_kernels_load_before_a_masters_stream_opens(app, monkeypatch):
    # their first call loads them (about 0.1 s): in the control thread it would stall the first
    # engaged period, so the take loads them first, off the control thread
    import app.dashboard.teleop as teleop_module
    from app.dashboard.teleop_control import load_line_kernels

    calls = []
    service = app.app.state.teleop

    def recording(config):
        calls.append((config, service.motion._stream is not None, threading.current_thread().name))
        load_line_kernels(config)

    monkeypatch.setattr(teleop_module, "load_line_kernels", recording)
    with app.websocket_connect("/api/teleop") as ws:
        ws.send_text(json.dumps({"type": "hello", "name": "warm"}))
        ws.send_text(json.dumps({"type": "take"}))
        _until(ws, lambda m: m["type"] == "status" and m["you_hold_control"])
        wait_for(lambda: service.motion._stream is not None, 5, what="the stream")
        ws.send_text(json.dumps({"type": "release"}))
        _until(ws, lambda m: m["type"] == "status" and m["holder"] is None)
    assert len(calls) == 1
    config, stream_open, thread = calls[0]
    assert config is app.app.state.hub.setup.config and not stream_open
    assert thread != "trirod-control"


def test_a_master_moves_the_sphere_and_gets_the_force_of_each_period_back(app):
    _home(app)
    start = present_deg(app)
    with app.websocket_connect("/api/teleop") as ws:
        hand = _Hand(ws)
        ws.send_text(json.dumps({"type": "hello", "name": "e2e", "mapping": {"scale": 1.0}}))
        ws.send_text(json.dumps({"type": "take"}))
        _until(ws, lambda m: m["type"] == "status" and m["you_hold_control"])
        hand.send([0.0, 0.0, 0.0])
        engaged = _until(ws, lambda m: m["type"] == "force" and m["state"] == "engaged")
        target0 = engaged["target_m"]
        # while a master streams, the page's goals are refused (409) and say why
        r = app.put("/api/joints", json={"q_deg": [31.0, 30.0, 30.0]})
        assert r.status_code == 409 and "teleoperation master (e2e" in r.json()["detail"]
        for k in range(1, 41):  # 2 mm along x over about 0.4 s
            hand.send([0.002 * k / 40, 0.0, 0.0])
            time.sleep(0.01)
        first = hand.keep([0.002, 0.0, 0.0])
        try:
            time.sleep(0.3)
            last = _until(ws, lambda m: m["type"] == "force" and m["state"] == "engaged" and m["echo"]["seq"] > first + 20)
        finally:
            hand.stop()
        assert last["limited"] == ""
        assert abs(last["target_m"][0] - target0[0] - 0.002) < 1e-6  # the handle's 2 mm, scale 1
        assert last["q_rad"] != engaged["q_rad"]
        moved = wait_for(lambda: (d := present_deg(app)) != start and d, 5, what="the robot to move")
        assert abs(moved[0] - start[0]) > 0.5  # about a degree of q1 for 2 mm along x
        # every sample the hand sent is counted (the stats come once a second: the first after the
        # last sample arrived), none lost
        sent = hand.seq
        stats = _until(ws, lambda m: m["type"] == "stats" and m["samples_received"] >= sent)
        assert stats["samples_received"] == sent and stats["samples_lost"] == 0 and stats["samples_used"] > 5
        ws.send_text(json.dumps({"type": "release"}))
        _until(ws, lambda m: m["type"] == "status" and m["holder"] is None)
    r = app.put("/api/joints", json={"q_deg": HOME_DEG})  # control released: the page's goals again
    assert r.status_code == 200


def test_a_silent_master_holds_the_robot_and_a_lost_one_lets_go_of_control(app):
    _home(app)
    with app.websocket_connect("/api/teleop") as ws:
        hand = _Hand(ws)
        ws.send_text(json.dumps({"type": "take"}))
        _until(ws, lambda m: m["type"] == "status" and m["you_hold_control"])
        hand.send([0.0, 0.0, 0.0])
        _until(ws, lambda m: m["type"] == "force" and m["state"] == "engaged")
        t_last = time.monotonic()  # no sample from now on
        silent = _until(ws, lambda m: m["type"] == "force" and m["state"] == "silent")
        assert silent["t"] - t_last <= 0.5 and "the robot holds" in silent["reason"]
        q_held = silent["q_rad"]
        again = _until(ws, lambda m: m["type"] == "force" and m["t"] > silent["t"] + 0.3)
        assert again["q_rad"] == q_held and again["fade"] == 0.0 and again["force_n"] == [0.0, 0.0, 0.0]
    # the socket closed: control is let go, the page's goals work again
    wait_for(lambda: app.get("/api/state").json()["teleop"]["holder"] is None, 5, what="control let go")
    assert app.put("/api/joints", json={"q_deg": HOME_DEG}).status_code == 200


def test_a_bad_message_is_answered_with_an_error_and_changes_nothing(app):
    with app.websocket_connect("/api/teleop") as ws:
        json.loads(ws.receive_text())
        ws.send_text(json.dumps({"type": "sample", "seq": 1, "t": 0.0, "position_m": [0, 0, "x"], "enable": True}))
        err = _until(ws, lambda m: m["type"] == "error")
        assert err["detail"].startswith("message refused") and err["errors"][0]["loc"][:2] == ["sample", "position_m"]
        ws.send_text(json.dumps({"type": "mapping", "mapping": {"scale": 0.0}}))
        assert "scale" in _until(ws, lambda m: m["type"] == "error")["detail"]
        ws.send_text("not json")
        assert _until(ws, lambda m: m["type"] == "error")["detail"].startswith("message refused")
        ws.send_text(json.dumps({"type": "sample", "seq": 2, "t": 0.0, "position_m": [0, 0, 0], "enable": True}))
        assert "does not hold control" in _until(ws, lambda m: m["type"] == "error")["detail"]
    assert app.get("/api/state").json()["teleop"]["holder"] is None


def test_a_page_of_another_origin_cannot_open_the_channel(app):
    with pytest.raises(WebSocketDisconnect) as info:
        with app.websocket_connect("/api/teleop", headers={"Origin": "http://attacker.example"}) as ws:
            ws.receive_text()
    assert info.value.code == 1008
    with app.websocket_connect("/api/teleop", headers={"Origin": "http://127.0.0.1:8080"}) as ws:
        assert json.loads(ws.receive_text())["type"] == "status"  # the page's own origin


def test_a_token_server_needs_the_token_even_to_watch(tmp_path):
    for c in client_for(make_settings(tmp_path, host="0.0.0.0", token=TOKEN, anonymous_read=True)):
        with pytest.raises(WebSocketDisconnect) as info:
            with c.websocket_connect("/api/teleop") as ws:
                ws.receive_text()
        assert info.value.code == 1008
        with c.websocket_connect("/api/teleop", headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
            assert json.loads(ws.receive_text())["type"] == "status"


def test_a_spring_wall_in_the_simulated_world_pushes_the_sphere(app):
    _home(app)
    p = app.get("/api/state").json()["platform"]["position_m"]
    body = {"point_m": [p[0] - 0.002, p[1], p[2]], "normal": [-1.0, 0.0, 0.0], "stiffness_n_m": 800.0}
    r = app.put("/api/simulation/wall", json=body)
    assert r.status_code == 200 and r.json()["wall"]["stiffness_n_m"] == 800.0
    sim = wait_for(lambda: (s := app.get("/api/simulation").json())["force_n"][0] < -0.05 and s, 5, what="the push")
    assert sim["load_n"] == [0.0, 0.0, 0.0] and sim["wall"]["normal"] == [-1.0, 0.0, 0.0]
    assert app.put("/api/simulation/wall", json={**body, "normal": [0.0, 0.0, 0.0]}).status_code == 422
    r = app.delete("/api/simulation/wall")
    assert r.status_code == 200 and r.json()["wall"] is None
    wait_for(lambda: app.get("/api/simulation").json()["force_n"] == [0.0, 0.0, 0.0], 5, what="the wall gone")


def test_the_schema_file_is_the_contract():
    assert json.loads(SCHEMA_FILE.read_text()) == teleop_messages_schema()


def test_the_masters_frame_turns_the_handle(app):
    """A rotated master: its x is the world's y (the target moves along y)."""
    _home(app)
    with app.websocket_connect("/api/teleop") as ws:
        hand = _Hand(ws)
        ws.send_text(json.dumps({"type": "hello", "name": "turned",
                                 "mapping": {"rotation_vector_rad": [0.0, 0.0, math.pi / 2], "scale": 0.5}}))
        ws.send_text(json.dumps({"type": "take"}))
        _until(ws, lambda m: m["type"] == "status" and m["you_hold_control"])
        hand.send([0.0, 0.0, 0.0])
        t0 = _until(ws, lambda m: m["type"] == "force" and m["state"] == "engaged")["target_m"]
        start = hand.keep([0.002, 0.0, 0.0])
        try:
            time.sleep(0.2)
            t1 = _until(ws, lambda m: m["type"] == "force" and m["state"] == "engaged"
                        and m["echo"]["seq"] > start + 10)["target_m"]
        finally:
            hand.stop()
        assert abs(t1[1] - t0[1] - 0.001) < 1e-6 and abs(t1[0] - t0[0]) < 1e-9
        ws.send_text(json.dumps({"type": "release"}))
        _until(ws, lambda m: m["type"] == "status" and m["holder"] is None)
