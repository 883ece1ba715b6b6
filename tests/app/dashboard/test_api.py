"""The REST API of ``trirod serve`` on the simulated robot (FastAPI TestClient): every route
answers with its contract, bad input stops at the edge, the paper's workflow works."""

from __future__ import annotations

import json
import time

import cv2
import jsonschema
import numpy as np
import pytest

from ..conftest_helpers import wait_for
from .._dashboard import DashboardClient, SAFE_Q_DEG, STRICT_ROBOT, UNSAFE_Q_DEG, client_for, make_settings, near, present_deg, wait_run


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("api"), sim_force=(0.0, 0.0, 0.0)))


@pytest.fixture()
def home(client):
    """Each test starts with the robot released, unloaded and at rest at q = 0."""
    client.post("/api/stop/release")
    client.put("/api/simulation/load", json={"force_n": [0, 0, 0]})
    r = client.put("/api/joints", json={"q_deg": [0, 0, 0]})
    assert r.status_code == 200, r.text
    wait_for(lambda: near(present_deg(client), [0, 0, 0]) and not client.get("/api/state").json()["joints"]["moving"],
             15, what="the robot at home")
    return client


def _validator(client, name: str):
    """A JSON-schema validator for component ``name`` of the app's own /openapi.json."""
    spec = client.get("/openapi.json").json()
    schema = {"$ref": f"#/components/schemas/{name}", "components": spec["components"]}
    return jsonschema.Draft202012Validator(schema)


def test_what_the_state_routes_send_validates_against_the_published_schema(client):
    state = _validator(client, "StatePublic")
    state.validate(client.get("/api/state").json())
    with client.stream("GET", "/api/state/stream", params={"limit": 3, "rate_hz": 30}) as r:
        lines = list(r.iter_lines())
    events = [json.loads(line[6:]) for line in lines if line.startswith("data: ")]
    ids = [int(line[4:]) for line in lines if line.startswith("id: ")]
    assert len(events) == 3 and ids == [e["seq"] for e in events]
    for e in events:
        state.validate(e)
    with client.websocket_connect("/api/state/ws?rate_hz=40") as ws:
        state.validate(json.loads(ws.receive_text()))


def test_the_sse_operation_declares_a_text_stream_and_names_its_events(client):
    op = client.get("/openapi.json").json()["paths"]["/api/state/stream"]["get"]["responses"]["200"]
    assert set(op["content"]) == {"text/event-stream"}  # no JSON object schema on a text stream
    assert op["content"]["text/event-stream"]["schema"]["type"] == "string"
    assert "StatePublic" in op["description"]
    with client.stream("GET", "/api/state/stream", params={"limit": 1}) as r:
        assert r.headers["content-type"].startswith("text/event-stream")


def test_the_stream_resumes_after_the_last_event_id(client):
    seq = client.get("/api/state").json()["seq"]
    with client.stream("GET", "/api/state/stream", params={"limit": 2, "rate_hz": 50, "on_change": True},
                       headers={"Last-Event-ID": str(seq + 10**9)}) as r:
        first = next(line for line in r.iter_lines() if line.startswith("id: "))
    assert int(first[4:]) >= seq  # nothing older than asked for but the 1 s heartbeat of the newest


def test_health_names_no_internal_port(client):
    h = client.get("/api/health").json()
    assert h["status"] == "ok" and "simulated" in h["robot"] and h["cameras"] == "2 cameras"
    assert h["auth_required"] is False and h["view"] in ("at /viser/", "disabled")
    assert "127.0.0.1:" not in json.dumps(h)
    assert client.get("/docs").status_code == 200 and "cdn.jsdelivr" not in client.get("/docs").text


def test_state_reports_joints_pose_stress_and_safety(home):
    s = home.get("/api/state").json()
    assert s["mode"] == "running" and s["stop"]["active"] is False and s["robot"]["connected"] is True
    assert near(s["joints"]["present_deg"], [0, 0, 0]) and s["joints"]["stale"] is False
    x, y, z = s["platform"]["position_m"]
    assert abs(x) < 1e-3 and abs(y) < 1e-3 and z == pytest.approx(0.16168, abs=1e-3)  # design.md revision 2
    m = s["model"]
    assert m["max_stress_pa"] == pytest.approx(0.72e9, rel=0.05) and m["safe_stress_pa"] == pytest.approx(3.0e9)
    assert m["safe"] is True and m["stable"] is True
    assert s["joints"]["safe_band_deg"] == [[0.0, 90.0]] * 3


@pytest.mark.parametrize("goal", [(45.0, 45.0, 45.0), (90.0, 90.0, 90.0)])
def test_the_whole_joint_box_is_reachable_on_the_default_robot(home, goal):
    r = home.put("/api/joints", json={"q_deg": list(goal)})
    assert r.status_code == 200, r.text
    wait_for(lambda: near(present_deg(home), goal), 15, what=f"the robot at {goal}")
    assert home.get("/api/state").json()["model"]["safe"] is True


def test_an_unsafe_goal_is_refused_with_the_limit_and_the_robot_stays(tmp_path):
    config = tmp_path / "strict.toml"
    config.write_text(STRICT_ROBOT)
    for strict in client_for(make_settings(tmp_path, config_file=config)):
        r = strict.put("/api/joints", json={"q_deg": list(UNSAFE_Q_DEG)})
        assert r.status_code == 409
        detail = r.json()["detail"]
        assert "exceeds the safe limit 2.40 GPa" in detail and "the path is safe up to q = (" in detail
        s = strict.get("/api/state").json()
        assert s["joints"]["commanded_deg"] == pytest.approx([0, 0, 0], abs=1e-6)
        assert near(s["joints"]["present_deg"], [0, 0, 0]) and s["message"].startswith("refused")


@pytest.mark.parametrize(
    "body, field",
    [
        ({"q_rad": [0.1, 0.2]}, "q_rad"),
        ({"q_rad": [0.1, 0.2, 0.3, 0.4]}, "q_rad"),
        ({"q_rad": [0.1, 0.2, 0.3], "q_deg": [1, 2, 3]}, None),
        ({}, None),
        ({"q_rad": ["a", 0, 0]}, "q_rad"),
        ({"q_deg": ["6", "6", "6"]}, "q_deg"),
        ({"q_deg": [True, 0, 0]}, "q_deg"),
        ({"q_deg": None}, "q_deg"),
        ({"q": [0, 0, 0]}, "q"),
    ],
)
def test_bad_joint_commands_get_422_with_the_field_and_change_nothing(home, body, field):
    r = home.put("/api/joints", json=body)
    assert r.status_code == 422, r.text
    err = r.json()
    assert isinstance(err["detail"], str) and err["detail"]
    if field is not None:
        assert any(field in [str(p) for p in e["loc"]] for e in err["errors"]), err
    _validator(home, "ErrorPublic").validate(err)
    assert home.get("/api/state").json()["joints"]["commanded_deg"] == pytest.approx([0, 0, 0], abs=1e-6)


def test_goals_outside_this_robots_joint_box_are_refused_as_a_conflict(home):
    for body in ({"q_deg": [100, 0, 0]}, {"q_rad": [0, -0.1, 0]}):
        r = home.put("/api/joints", json=body)
        assert r.status_code == 409 and "outside the joint box" in r.json()["detail"], r.text
    r = home.post("/api/estimations", json={"kind": "joints", "options": {"q_rad": [2.0, 0, 0]}})
    assert r.status_code == 409 and "outside the joint box" in r.json()["detail"], r.text
    assert home.get("/api/state").json()["joints"]["commanded_deg"] == pytest.approx([0, 0, 0], abs=1e-6)


def test_nan_and_broken_json_get_422(home):
    for raw in (b'{"q_rad": [NaN, 0, 0]}', b'{"q_rad": [1e400, 0, 0]}', b'{"q_rad": [0, 0', b"\xff\xfe\x00"):
        r = home.put("/api/joints", content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 422 and isinstance(r.json()["detail"], str), raw


@pytest.mark.parametrize(
    "body",
    [
        {"kind": "bogus"},
        {"kind": "force", "method": "nope"},
        {"kind": "force", "options": {"track": "yes"}},
        {"kind": "force", "options": {"tare": "yes"}},
        {"kind": "joints", "options": {"q_deg": "123"}},
        {"kind": "joints", "options": {"q_deg": ["1", "2", "3"]}},
        {"kind": "force", "options": {"track": True, "duration_s": -1}},
        {"kind": "force", "options": {"duration_s": 5}},
        {"kind": "joints", "options": {"no_such_option": 1}},
        {"kind": "joints", "options": {"tare": True}},
        {"kind": "force", "options": {"set_reference": True}},
        {"kind": "force", "options": {"q_rad": [0.1, 0.2, 0.3]}},
        {"kind": "force", "extra": 1},
    ],
)
def test_bad_estimation_requests_get_422(home, body):
    r = home.post("/api/estimations", json=body)
    assert r.status_code == 422, (body, r.text)
    assert isinstance(r.json()["detail"], str)


def test_emergency_stop_latches_until_released(home):
    r = home.post("/api/stop", json={"reason": "test"})
    assert r.status_code == 200 and r.json() == {"stopped": True, "reason": "test"}
    s = home.get("/api/state").json()
    assert s["mode"] == "stopped" and s["stop"] == {**s["stop"], "active": True, "reason": "test", "source": "user"}
    r = home.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)})
    assert r.status_code == 409 and "stopped" in r.json()["detail"]
    assert near(present_deg(home), [0, 0, 0])
    assert home.post("/api/stop/release").json() == {"stopped": False, "reason": ""}
    assert home.put("/api/joints", json={"q_deg": [1, 1, 1]}).status_code == 200


def test_a_stop_of_the_servo_layer_shows_in_the_state(home):
    """The servos may stop on their own (alert, overload): the state says so and holds."""
    servo_robot = home.app.state.motion.robot.robot  # the hardware facade under the driver
    servo_robot.emergency_stop("servo 2 reports overload (test)")
    s = wait_for(lambda: (st := home.get("/api/state").json())["mode"] == "stopped" and st, 2, what="stopped")
    assert s["stop"]["reason"] == "servo 2 reports overload (test)" and s["stop"]["source"] == "servo"
    r = home.put("/api/joints", json={"q_deg": [1, 1, 1]})
    assert r.status_code == 409 and "overload" in r.json()["detail"]
    assert home.post("/api/stop/release").json()["stopped"] is False
    assert home.put("/api/joints", json={"q_deg": [1, 1, 1]}).status_code == 200


def test_camera_frames_with_and_without_overlay(client):
    cams = client.get("/api/cameras").json()
    assert cams["count"] == 2 and cams["unavailable"] is None
    assert [c["name"] for c in cams["data"]] == ["left", "right"]
    wait_for(lambda: client.get("/api/cameras/0/frame.jpg").status_code == 200, 30, what="a first frame")
    for i in range(2):
        plain = client.get(f"/api/cameras/{i}/frame.jpg")
        over = client.get(f"/api/cameras/{i}/frame.jpg", params={"overlay": True})
        assert plain.headers["content-type"] == over.headers["content-type"] == "image/jpeg"
        a = cv2.imdecode(np.frombuffer(plain.content, np.uint8), cv2.IMREAD_COLOR)
        b = cv2.imdecode(np.frombuffer(over.content, np.uint8), cv2.IMREAD_COLOR)
        assert a.shape == b.shape == (360, 480, 3)
        chroma = lambda im: int((np.abs(im[..., 2].astype(int) - im[..., 0].astype(int)) > 60).sum())  # noqa: E731
        assert chroma(a) < 50 < 500 < chroma(b)
    r = client.get("/api/cameras/2/frame.jpg")
    assert r.status_code == 404 and "does not exist" in r.json()["detail"]


def test_calibration_round_trip_and_a_calibration_of_other_cameras_is_refused(client):
    cal = client.get("/api/calibration").json()
    _validator(client, "CalibrationPublic").validate(cal)
    changed = json.loads(json.dumps(cal["cameras"]))
    changed[1]["tvec"][0] += 0.001
    r = client.put("/api/calibration", json={"cameras": changed})
    assert r.status_code == 200, r.text
    again = client.get("/api/calibration").json()
    assert again["cameras"][1]["tvec"][0] == pytest.approx(changed[1]["tvec"][0])
    saved = again["source"]
    assert saved.endswith("calibration.json")
    before = open(saved).read()
    for w, h in ((100, 75), (2560, 100), (10**9, 10**9)):
        wrong = json.loads(json.dumps(cal["cameras"]))
        for c in wrong:
            c["width"], c["height"] = w, h
        r = client.put("/api/calibration", json={"cameras": wrong})
        if max(w, h) <= 20000:  # of another size than the live frames: a conflict with this setup
            assert r.status_code == 409 and "live frames are 2560 x 1920" in r.json()["detail"], (w, h, r.text)
        else:  # not a camera at all: invalid
            assert r.status_code == 422, (w, h, r.text)
    r = client.put("/api/calibration", json={"cameras": cal["cameras"][:1]})
    assert r.status_code == 409 and "the setup has 2" in r.json()["detail"]
    for bad in ([{}], [dict(cal["cameras"][0], K=[[1, 0], [0, 1]]), cal["cameras"][1]],
                [dict(cal["cameras"][0], K=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), cal["cameras"][1]]):
        assert client.put("/api/calibration", json={"cameras": bad}).status_code == 422
    assert open(saved).read() == before  # a refused calibration changes nothing
    assert client.put("/api/calibration", json={"cameras": cal["cameras"]}).status_code == 200  # restore


def test_a_calibration_whose_cameras_do_not_see_the_robot_is_refused(client):
    cal = client.get("/api/calibration").json()
    saved = cal["source"]
    before = open(saved).read() if saved.endswith(".json") else None
    behind = json.loads(json.dumps(cal["cameras"]))
    behind[1]["rvec"] = [0.0, 0.0, 0.0]  # above the robot, looking up: it is behind the camera
    behind[1]["tvec"] = [0.0, 0.0, -0.5]
    far = json.loads(json.dumps(cal["cameras"]))
    far[0]["tvec"] = [0.0, 0.0, 1e9]
    aside = json.loads(json.dumps(cal["cameras"]))
    aside[0]["K"][0][2] += 5000.0  # the principal point far off: the sphere leaves the image
    for cams, camera, words in ((behind, cal["cameras"][1]["name"], "behind it"),
                                (far, cal["cameras"][0]["name"], "m away"),
                                (aside, cal["cameras"][0]["name"], "outside its 2560 x 1920 image")):
        r = client.put("/api/calibration", json={"cameras": cams})
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert "does not see the robot" in detail and f"camera {camera}" in detail and words in detail, detail
    if before is not None:
        assert open(saved).read() == before
    assert client.get("/api/calibration").json()["cameras"] == cal["cameras"]  # nothing changed
    run = wait_run(client, client.post("/api/estimations", json={"kind": "joints"}).json()["id"])
    assert run["status"] == "done", run


def test_simulated_load(home):
    r = home.put("/api/simulation/load", json={"force_n": [0.0, 0.01, -0.2]})
    assert r.status_code == 200 and r.json()["force_n"] == pytest.approx([0.0, 0.01, -0.2])
    assert home.get("/api/state").json()["simulation"]["force_n"] == pytest.approx([0.0, 0.01, -0.2])
    for bad in ([0, 0, -3], [0, 0], [0, 0, "x"], [False, 0, 0]):
        r = home.put("/api/simulation/load", json={"force_n": bad})
        assert r.status_code == 422, (bad, r.text)


def test_paper_workflow_reference_unloaded_then_tared_force(home):
    """The unloaded reference first (its joints estimated), then a 30.6 g mass: the tared force
    comes within 20 mN of the truth with an honest uncertainty; the untared one is refused trust."""
    assert home.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
    r = home.post("/api/estimations", json={"kind": "force"})
    assert r.status_code == 409 and "no unloaded reference" in r.json()["detail"]
    ref = wait_run(home, home.post("/api/estimations",
                                   json={"kind": "joints", "options": {"set_reference": True}}).json()["id"])
    _validator(home, "Run").validate(ref)
    assert ref["status"] == "done" and ref["result"]["reliable"], ref["message"]
    assert ref["result"]["q_deg"] == pytest.approx(SAFE_Q_DEG, abs=2.0)
    assert ref["result"]["q_std_deg"] is not None
    s = home.get("/api/state").json()
    assert s["reference"]["run_id"] == ref["id"] and s["reference"]["load_warning"] == ""
    assert home.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.3]}).status_code == 200
    force = wait_run(home, home.post("/api/estimations", json={"kind": "force"}).json()["id"])
    assert force["status"] == "done", force["message"]
    est = force["result"]
    assert est["tared"] is True and est["reference_run_id"] == ref["id"] and est["reliable"] is True
    assert est["force_n"] == pytest.approx([0.0, 0.0, -0.3], abs=0.02)
    # an honest band of the uncalibrated model: sideways a few mN; along the load the design
    # spread's stiffness (the rods' diameter and modulus) leaves about 7 % of |f| (20.4 to
    # 22.3 mN here), which the estimate's error (under 1 mN) is well inside
    sd = est["force_std_n"]
    assert 0 < sd[0] < 0.01 and 0 < sd[1] < 0.01 and 0.01 < sd[2] < 0.1 * 0.3, (sd, est["force_n"])
    assert force["timings"]["capture_s"] > 0 and force["timings"]["fit_s"] > 0
    s = home.get("/api/state").json()
    assert s["estimates"]["force"]["run_id"] == force["id"] and s["estimates"]["force_stale"] is False
    untared = wait_run(home, home.post("/api/estimations", json={"kind": "force", "options": {"tare": False}}).json()["id"])
    assert untared["result"]["reliable"] is False and "untared" in untared["result"]["message"]
    assert home.put("/api/joints", json={"q_deg": [0, 0, 0]}).status_code == 200
    wait_for(lambda: home.get("/api/state").json()["estimates"]["force_stale"], 10, what="the estimate marked stale")


def test_a_reference_taken_with_a_load_hanging_warns(home):
    assert home.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
    assert home.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.3]}).status_code == 200
    ref = {"kind": "joints", "options": {"set_reference": True}}
    run = wait_run(home, home.post("/api/estimations", json=ref).json()["id"])
    assert run["status"] == "done" and "0.300 N hung on the simulated sphere" in run["message"], run["message"]
    assert "0.300 N" in home.get("/api/state").json()["reference"]["load_warning"]


def test_a_tracking_run_starts_each_frame_from_the_servos_and_can_be_cancelled(home):
    r = home.post("/api/estimations", json={"kind": "joints", "options": {"track": True}})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    wait_for(lambda: (a := home.get("/api/state").json()["active_run"]) and a["iterations"] >= 3 and a, 30,
             what="three tracked estimates")
    est = home.get("/api/state").json()["estimates"]["joints"]
    assert est["reliable"] and est["tracking"] == "measured", est  # the servos' joints at the capture, and the offset
    # a second tracking run (a second tap) would wait behind the endless one and start on Cancel: refused
    second = home.post("/api/estimations", json={"kind": "force", "options": {"track": True, "tare": False}})
    assert second.status_code == 409 and "cancel it first" in second.json()["detail"], second.text
    r = home.delete(f"/api/estimations/{run_id}")
    assert r.status_code == 200
    run = wait_run(home, run_id, 60)
    assert run["status"] == "cancelled" and run["message"] == "cancelled" and run["result"] is not None
    assert home.delete(f"/api/estimations/{run_id}").status_code == 409
    time.sleep(0.5)
    assert home.get("/api/state").json()["active_run"] is None  # nothing started after the cancel


def test_a_tared_force_tracking_run_refines_frame_by_frame(home):
    """A tracked tared force follows the hanging load and says how its last frame was made
    (which frames are photometric is tested deterministically in test_estimators)."""
    assert home.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
    ref = wait_run(home, home.post("/api/estimations", json={"kind": "joints", "options": {"set_reference": True}})
                   .json()["id"])
    assert ref["status"] == "done", ref["message"]
    assert home.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.3]}).status_code == 200
    time.sleep(0.3)  # the simulated sphere takes the load
    body = {"kind": "force", "options": {"track": True, "tare": True, "duration_s": 3}}
    run = wait_run(home, home.post("/api/estimations", json=body).json()["id"])
    assert run["status"] == "done", run["message"]
    assert run["iterations"] >= 3
    result = run["result"]
    assert result["tracking"] in {"photometric", "full"} and result["reliable"] and result["tared"], result
    assert result["force_n"][2] == pytest.approx(-0.3, abs=0.02)
    assert result["reference_run_id"] == ref["id"]


def test_without_estimators_runs_get_503_with_the_reason(tmp_path):
    from dataclasses import replace


    from app.dashboard.main import create_app
    from app.dashboard.setup import build_setup

    settings = make_settings(tmp_path)
    setup = replace(build_setup(settings), estimators_unavailable="estimators not available: not in this build")
    with DashboardClient(create_app(settings, setup=setup)) as c:
        r = c.post("/api/estimations", json={"kind": "joints"})
        assert r.status_code == 503 and r.json()["detail"] == "estimators not available: not in this build"
        assert c.get("/api/state").json()["estimators_unavailable"] == r.json()["detail"]
        assert c.get("/api/estimations/methods").json() == {"joints": [], "force": [], "unavailable": r.json()["detail"]}
        assert c.put("/api/joints", json={"q_deg": [1, 1, 1]}).status_code == 200  # the rest works


def test_no_request_gets_a_500(client):
    cases = [
        ("GET", "/api/cameras/99/frame.jpg", None), ("GET", "/api/cameras/-1/frame.jpg", None),
        ("GET", "/api/cameras/x/frame.jpg", None), ("GET", "/api/estimations/nope", None),
        ("DELETE", "/api/estimations/nope", None), ("GET", "/api/estimations?limit=0", None),
        ("GET", "/api/estimations?status=bogus", None), ("PUT", "/api/calibration", {"nope": 1}),
        ("POST", "/api/stop", {"reason": 5}), ("PUT", "/api/joints", [1, 2, 3]),
        ("GET", "/api/state/stream?rate_hz=0", None),
    ]
    for method, path, body in cases:
        r = client.request(method, path, json=body)
        assert 400 <= r.status_code < 500, (method, path, body, r.status_code, r.text)
        assert isinstance(r.json()["detail"], str) and r.json()["detail"], (method, path)


def test_a_body_over_the_limit_is_413_and_changes_nothing(home):
    big = b'{"q_deg": [1, 2, 3], "pad": "' + b"x" * 1_000_000 + b'"}'
    r = home.put("/api/joints", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "request body over" in r.json()["detail"]

    def chunks():
        yield big[:1000]
        for k in range(1000, len(big), 65536):
            yield big[k:k + 65536]

    r = home.put("/api/joints", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413  # a streamed body cannot slip past
    assert home.get("/api/state").json()["joints"]["commanded_deg"] == pytest.approx([0, 0, 0], abs=1e-6)


def test_a_method_an_api_route_lacks_is_405_with_allow(client):
    r = client.options("/api/joints")
    assert r.status_code == 405 and r.headers["allow"] == "PUT"
    r = client.request("PATCH", "/api/estimations")
    assert r.status_code == 405 and set(r.headers["allow"].split(", ")) == {"GET", "POST"}
    assert client.get("/api/nope").status_code == 404 and isinstance(client.get("/api/nope").json()["detail"], str)


def test_the_sphere_goes_to_a_point_on_a_checked_straight_line(home):
    start = np.asarray(home.get("/api/state").json()["platform"]["position_m"])
    target = (start + [0.006, -0.004, -0.012]).tolist()
    r = home.put("/api/platform", json={"target_m": target})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["waypoints"] >= 25 and np.allclose(body["model_position_m"], target, atol=1e-6)
    q = body["q_deg"]
    wait_for(lambda: near(present_deg(home), q) and not home.get("/api/state").json()["joints"]["moving"], 20,
             what="the joints of the target")
    reached = np.asarray(home.get("/api/state").json()["platform"]["position_m"])
    assert np.linalg.norm(reached - target) < 0.3e-3  # within the servos' resolution (0.088 deg)


def test_a_point_out_of_reach_is_refused_with_the_nearest_safe_point(home):
    r = home.put("/api/platform", json={"target_m": [0.0, 0.0, 0.200], "path": "joints"})
    assert r.status_code == 409 and "nearest" in r.json()["detail"], r.text
    r = home.put("/api/platform", json={"target_m": [0.0, 0.0, 0.200]})
    assert r.status_code == 409 and "out of reach" in r.json()["detail"], r.text
    nearest = r.json()["nearest_m"]  # the point offered, in the error body
    assert nearest[2] == pytest.approx(0.16168, abs=1e-4) and abs(nearest[0]) < 1e-6
    assert home.get("/api/state").json()["joints"]["commanded_deg"] == pytest.approx([0, 0, 0], abs=1e-6)
    r = home.put("/api/platform", json={"target_m": nearest})  # one request to go there
    assert r.status_code == 200, r.text
    for bad in ({"target_m": [0, 0]}, {"target_m": ["0", 0, 0.1]}, {"target_m": [0, 0, 0.1], "path": "curve"},
                {"target_m": [0, 0, 0.1], "force_n": [0, 0, -5]}):
        assert home.put("/api/platform", json=bad).status_code == 422, bad


def test_a_vision_corrected_move_measures_the_sphere_after_each_move(home):
    start = np.asarray(home.get("/api/state").json()["platform"]["position_m"])
    target = (start + [0.004, 0.002, -0.010]).tolist()
    r = home.post("/api/platform/corrected", json={"target_m": target, "tolerance_m": 2e-3, "max_corrections": 2})
    assert r.status_code == 201, r.text
    run = wait_run(home, r.json()["id"], 90)
    _validator(home, "Run").validate(run)
    out = run["position_outcome"]
    assert run["kind"] == "position" and run["status"] == "done" and out["success"], run["message"]
    assert out["corrections"] == 0 and len(out["steps"]) == 1  # the model alone lands within 2 mm
    assert out["open_loop_error_m"] == pytest.approx(out["error_m"]) and out["error_m"] < 2e-3
    assert np.linalg.norm(np.asarray(out["measured_m"]) - target) == pytest.approx(out["error_m"], abs=1e-9)
    # the two positions of the sphere, named and never mixed: the cameras' measurement and the model
    # at the present joints (the state's platform.position_m), with their difference (issue 27)
    st = home.get("/api/state").json()
    _validator(home, "StatePublic").validate(st)
    model, measured = np.asarray(st["platform"]["position_m"]), st["platform"]["measured"]
    assert measured["run_id"] == run["id"] and not measured["stale"]
    assert measured["position_m"] == out["measured_m"] and measured["target_m"] == pytest.approx(target, abs=1e-9)
    diff = np.asarray(measured["model_minus_measured_m"])
    np.testing.assert_allclose(diff, model - np.asarray(out["measured_m"]), atol=2e-9)
    assert measured["model_distance_m"] == pytest.approx(np.linalg.norm(diff), abs=1e-9)
    assert 0.2e-3 < measured["model_distance_m"] < 3e-3  # the twin is not the nominal model: a visible mismatch
    np.testing.assert_allclose(out["model_m"], model, atol=1e-6)  # the outcome's model is the state's
    assert out["model_error_m"] == pytest.approx(np.linalg.norm(model - target), abs=1e-6)
    said = st["message"]
    assert f"the cameras measure the sphere {out['error_m'] * 1e3:.3f} mm from the target" in said, said
    assert f"the model at the present joints puts it {out['model_error_m'] * 1e3:.2f} mm away" in said, said
    # a tolerance finer than the servos' ticks reach (0.088 deg: 0.06 to 0.1 mm at the sphere): the
    # loop corrects until no whole tick brings the sphere nearer, and the run says it fell short
    r = home.post("/api/platform/corrected", json={"target_m": target, "tolerance_m": 1e-5, "max_corrections": 3})
    run = wait_run(home, r.json()["id"], 120)
    out = run["position_outcome"]
    assert out is not None, run["message"]
    assert run["status"] == "failed" and not out["success"] and 2 <= len(out["steps"]) <= 4
    assert "nearest point the servos'" in out["message"] or out["corrections"] == 3, out["message"]
    assert run["message"] == out["message"] and out["error_m"] < 0.1e-3
    assert home.get("/api/state").json()["platform"]["measured"]["run_id"] == run["id"]  # the latest measurement
    # once the robot moves, the measurement is of another pose: stale, and no difference is offered
    assert home.put("/api/joints", json={"q_deg": [0, 0, 0]}).status_code == 200
    wait_for(lambda: home.get("/api/state").json()["platform"]["measured"]["stale"], 15, what="the stale mark")
    measured = home.get("/api/state").json()["platform"]["measured"]
    assert measured["model_minus_measured_m"] is None and measured["model_distance_m"] is None
    for bad in ({"target_m": [0, 0]}, {"target_m": [0, 0, 0.15], "tolerance_m": 0}, {"target_m": [0, 0, 0.15],
                                                                                       "max_corrections": 10}):
        assert home.post("/api/platform/corrected", json=bad).status_code == 422


def test_a_preview_the_client_has_is_not_sent_again(home):

    time.sleep(0.5)  # at rest: no new preview comes
    r = home.get("/api/cameras/0/frame.jpg")
    assert r.status_code == 200 and abs(float(r.headers["x-frame-time"]) - time.time()) < 60
    again = home.get("/api/cameras/0/frame.jpg", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == r.headers["etag"]


def test_at_rest_with_no_subscriber_the_servos_are_read_at_the_idle_rate(home):
    """Nothing to compute when nothing changes: at rest the control loop reads 20 times a second
    (a fault is still seen within 0.05 s), every reading again once a force stream client connects."""
    from app.dashboard.motion import IDLE_RATE_HZ

    motion = home.app.state.motion
    stamps: list[float] = []
    motion.on_reading.append(lambda reading, _part: stamps.append(reading.timestamp))
    try:
        time.sleep(0.5)
        stamps.clear()
        time.sleep(2.0)
        idle = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        assert 0.6 * IDLE_RATE_HZ < idle < 1.3 * IDLE_RATE_HZ, idle
        state = home.get("/api/state").json()
        with home.websocket_connect("/api/force/ws") as ws:
            ws.receive_text()
            stamps.clear()
            msgs = [json.loads(ws.receive_text()) for _ in range(40)]
        full = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        assert full > 1.5 * max(idle, IDLE_RATE_HZ), (full, idle)  # 100 Hz nominally, on a loaded machine fewer
        assert np.all(np.diff([m["seq"] for m in msgs]) == 1)  # and every reading sent
        assert state["joints"]["read_age_s"] < 2.0 / IDLE_RATE_HZ + 0.1
    finally:
        motion.on_reading.pop()


def test_read_age_is_the_age_of_the_servo_reading_at_rest(home):
    time.sleep(1.5)  # at rest: no new state is published, the servos are read all the while
    ages = [home.get("/api/state").json()["joints"]["read_age_s"] for _ in range(3)]
    assert max(ages) < 0.25, ages
    with home.stream("GET", "/api/state/stream?limit=1") as r:
        line = next(x for x in r.iter_lines() if x.startswith("data:"))
    assert json.loads(line[5:])["joints"]["read_age_s"] < 0.25


def test_the_force_stream_sends_the_fused_force_at_the_control_rate(home):

    with home.websocket_connect("/api/force/ws") as ws:
        t0 = time.perf_counter()
        msgs = [json.loads(ws.receive_text()) for _ in range(60)]
        rate = 59 / (time.perf_counter() - t0)
    assert rate > 50  # 100 Hz nominally; the test client and a busy machine slow the reader
    schema = json.loads((__import__("pathlib").Path(__file__).parents[3] / "docs" / "force_message.schema.json")
                        .read_text())
    for m in msgs:
        jsonschema.validate(m, schema)
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs) and msgs[0]["type"] and len(msgs[-1]["fused"]["force_n"]) == 3
    s = home.get("/api/state").json()["force_sources"]
    assert s is not None and len(s["fused"]["sd_n"]) == 3
    with home.websocket_connect("/api/force/ws?rate_hz=10") as ws:
        t0 = time.perf_counter()
        for _ in range(6):
            ws.receive_text()
        assert 6 / (time.perf_counter() - t0) < 15  # decimated for a page


def test_a_tared_vision_force_joins_the_fused_stream(home):
    assert home.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
    ref = wait_run(home, home.post("/api/estimations", json={"kind": "joints", "options": {"set_reference": True}})
                   .json()["id"])
    assert ref["status"] == "done", ref["message"]
    assert home.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.3]}).status_code == 200
    for _ in range(2):  # a new load is fused once a second frame agrees (an outlier is held back)
        force = wait_run(home, home.post("/api/estimations", json={"kind": "force"}).json()["id"])
        assert force["status"] == "done"
    latest = force["result"]["force_n"]

    def vision_is_the_latest_estimate():  # the state's force part is republished a few times a second
        s = home.get("/api/state").json()["force_sources"]
        return s if s and s["vision"] and s["vision"]["force_n"] == pytest.approx(latest, abs=1e-6) else None

    s = wait_for(vision_is_the_latest_estimate, 5, what="the latest vision estimate in the force stream")
    assert s["vision_age_s"] is not None and s["vision_age_s"] < 10
    # at rest the currents say little (stiction): the fused force follows the tared vision
    assert s["fused"]["force_n"] == pytest.approx(force["result"]["force_n"], abs=0.01)
    assert s["fused"]["force_n"][2] == pytest.approx(-0.3, abs=0.02)


def test_the_force_stream_needs_the_token_off_loopback(tmp_path):
    from starlette.websockets import WebSocketDisconnect

    token = "s3cret-token-for-tests"
    for c in client_for(make_settings(tmp_path, host="0.0.0.0", token=token)):
        with pytest.raises(WebSocketDisconnect) as info:
            with c.websocket_connect("/api/force/ws") as ws:
                ws.receive_text()
        assert info.value.code == 1008
        with c.websocket_connect("/api/force/ws", headers={"Authorization": f"Bearer {token}"}) as ws:
            assert json.loads(ws.receive_text())["fused"]


def test_a_new_calibration_makes_the_reference_stale(home):
    assert home.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
    ref = wait_run(home, home.post("/api/estimations", json={"kind": "joints", "options": {"set_reference": True}})
                   .json()["id"])
    assert ref["status"] == "done" and home.get("/api/state").json()["reference"]["stale"] is False
    cal = home.get("/api/calibration").json()
    assert home.put("/api/calibration", json={"cameras": cal["cameras"]}).status_code == 200
    assert home.get("/api/state").json()["reference"]["stale"] is True
    r = home.post("/api/estimations", json={"kind": "force"})
    assert r.status_code == 409 and "calibration changed" in r.json()["detail"]


# --- these leave an unloaded reference behind: last in the module ---------------------------
def test_the_docs_request_examples_are_valid_requests(home):
    """/docs prefills POST /api/estimations with the first example: each answers 201 in order."""
    op = home.get("/openapi.json").json()["paths"]["/api/estimations"]["post"]
    examples = op["requestBody"]["content"]["application/json"]["examples"]
    assert list(examples)[0] == "joints"
    assert home.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
    wait_for(lambda: near(present_deg(home), SAFE_Q_DEG), 15, what="the robot at the pose")
    for name, ex in examples.items():
        r = home.post("/api/estimations", json=ex["value"])
        assert r.status_code == 201, (name, r.text)
        run = wait_run(home, r.json()["id"], 90) if name != "tracking" else None
        assert run is None or run["status"] == "done", (name, run)
    home.delete(f"/api/estimations/{r.json()['id']}")
    wait_for(lambda: home.get("/api/state").json()["active_run"] is None, 30, what="the tracking run cancelled")


def test_a_full_queue_answers_429_with_retry_after(home):
    from app.dashboard.runs import MAX_QUEUED

    first = home.post("/api/estimations", json={"kind": "force", "options": {"track": True, "tare": False}})
    assert first.status_code == 201
    ids = [first.json()["id"]]
    try:
        for _ in range(MAX_QUEUED):
            r = home.post("/api/estimations", json={"kind": "joints"})
            if r.status_code == 201:
                ids.append(r.json()["id"])
        r = home.post("/api/estimations", json={"kind": "joints"})
        assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1, (r.status_code, r.headers)
        doc = home.get("/openapi.json").json()["paths"]["/api/estimations"]["post"]["responses"]["429"]
        assert "Retry-After" in doc["headers"]
    finally:
        for i in reversed(ids):
            home.delete(f"/api/estimations/{i}")
    wait_for(lambda: home.get("/api/state").json()["active_run"] is None, 30, what="every run cancelled")


def test_the_websockets_are_described_in_asyncapi_beside_the_openapi(home):
    doc = home.get("/asyncapi.json").json()
    assert doc["asyncapi"].startswith("3.") and doc["info"]["version"] == home.get("/openapi.json").json()["info"]["version"]
    assert doc["info"]["version"] == home.get("/api/health").json()["version"]
    from starlette.routing import WebSocketRoute

    app_ws = {r.path for r in home.app.routes if isinstance(r, WebSocketRoute) and "{" not in r.path}
    documented = {c["address"] for c in doc["channels"].values()}
    assert app_ws - {"/viser"} <= documented, (app_ws, documented)
    # the payload schemas are the messages' own: a received message of each stream validates

    def validator(name):
        return jsonschema.Draft202012Validator({"$ref": f"#/components/schemas/{name}", "components": doc["components"]})

    with home.websocket_connect("/api/force/ws") as ws:
        validator("ForceMessage").validate(json.loads(ws.receive_text()))
    with home.websocket_connect("/api/state/ws") as ws:
        validator("StatePublic").validate(json.loads(ws.receive_text()))
    with home.websocket_connect("/api/teleop") as ws:
        validator("TeleopServerMessage").validate(json.loads(ws.receive_text()))
    validator("TeleopClientMessage").validate({"type": "sample", "seq": 1, "t": 0.5, "position_m": [0, 0, 0.01],
                                               "enable": True})
