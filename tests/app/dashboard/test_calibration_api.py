"""Calibration from the REST API on the simulated robot: a camera calibration session with the
printed board (held up by the simulated person at the session's poses) and a model
calibration run (poses, the known mass, the fit, apply), each checked against the twin's
truth, which the server never shows: the twin of the same seed built here independently.

The camera calibration is checked with the issue's acceptance figures (focal 0.05 %, centre
0.2 mm, orientation 0.05 deg; about a third of each is used by these 10 views); the model
calibration by the joints error at a pose the fit did not see (the library's own test allows
0.15 deg) and by the offsets the twin really has (0.35 deg: they also absorb its other
mismatches, see tests/app/test_calibrate_model_cli.py).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from model import DEFAULT_CONFIG, load_config, solve
from model.estimation import uncertainty_from_dict
from model.imaging.camera import camera_from_dict, load_cameras
from model.imaging.twin import make_twin

from .._dashboard import client_for, make_settings, near, present_deg, wait_run
from ..conftest_helpers import wait_for

VIEWS = 10
FOCAL_REL, CENTRE_MM, ROTATION_DEG = 5e-4, 0.2, 0.05


@pytest.fixture(scope="module")
def twin():
    return make_twin(0, nominal_config=DEFAULT_CONFIG)  # the simulated robot's (settings.twin_seed = 0)


@pytest.fixture(scope="module")
def camera_client(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("camcal"), sim_force=(0.0, 0.0, 0.0)))


@pytest.fixture(scope="module")
def model_client(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("modelcal"), sim_force=(0.0, 0.0, 0.0)))


def pose_error(got, true):
    rv, _ = cv2.Rodrigues(got.R_cam_world @ true.R_cam_world.T)
    return 1e3 * np.linalg.norm(got.center_world - true.center_world), math.degrees(np.linalg.norm(rv))


# --- camera calibration -------------------------------------------------------------------------


def test_a_camera_session_calibrates_the_twins_true_cameras_and_saves_on_confirmation(camera_client, twin):
    c = camera_client
    before = c.get("/api/calibration").json()
    assert before["registered"] is False  # the simulated setup starts with the nominal cameras
    r = c.post("/api/calibration/camera", json={})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["status"] == "open" and s["needs_reference"] and s["simulated_holder"]
    assert s["board"]["type"] == "charuco" and s["board"]["cols"] == 9 and s["board"]["marker_m"] == pytest.approx(0.015)
    assert s["cameras"] == ["left", "right"] and "reference view" in s["message"]
    ov = c.get("/api/calibration/overview")  # what the page's card polls: never a 404
    assert ov.status_code == 200 and ov.json()["camera_session"]["id"] == s["id"] and ov.json()["model_run"] is None
    assert ov.json()["in_use"]["cameras"]["kind"] == "nominal" and ov.json()["in_use"]["model"]["calibrated"] is False
    t_open = time.time()
    for k in range(VIEWS):
        r = c.post("/api/calibration/camera/views")
        assert r.status_code == 201, r.text
    s = r.json()
    views = s["views"]
    assert [v["id"] for v in views] == list(range(VIEWS)) and [v["reference"] for v in views] == [True] + [False] * 9
    # the reference board on its fixture is seen whole by both cameras (9 x 6 corners)
    assert [cam["corners"] for cam in views[0]["cameras"]] == [54, 54]
    assert sum(cam["found"] for v in views for cam in v["cameras"]) >= 15
    jpg = c.get(views[0]["cameras"][1]["preview_url"])
    assert jpg.status_code == 200 and jpg.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(jpg.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3) and (img[..., 1] > img[..., 2] + 80).sum() > 54  # the green corners drawn
    # nothing is in use before the calibration is saved
    assert c.get("/api/calibration").json() == before

    r = c.post("/api/calibration/camera/calibrate")
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["status"] == "calibrated"
    rep = s["report"]
    assert rep["rms_px"] < 0.1 and rep["reference_view"] == 0 and len(rep["cameras"]) == 2
    for cam in rep["cameras"]:
        assert cam["reference"]["seen"] and 40 < cam["reference"]["obliquity_deg"] < 50
        assert len(cam["views"]) == VIEWS and all(v["used"] or v["reason"] for v in cam["views"])
        assert 0 < cam["coverage"] < 1
    assert [w for w in rep["warnings"] if "cover" in w]  # 10 views do not cover half of the images
    (st,) = rep["stereo"]
    true_baseline = 1e3 * np.linalg.norm(twin.cameras[0].center_world - twin.cameras[1].center_world)
    assert abs(st["baseline_mm"] - true_baseline) < 0.2 and st["epipolar_rms_px"] < 0.15
    got = [camera_from_dict(x) for x in s["result"]]
    for g, true in zip(got, twin.cameras):
        assert abs(g.fx / true.fx - 1) < FOCAL_REL and abs(g.fy / true.fy - 1) < FOCAL_REL
        pos, rot = pose_error(g, true)
        assert pos < CENTRE_MM and rot < ROTATION_DEG, (g.name, pos, rot)
    # what saving would change, against the nominal cameras in use (the twin's are off by up to 0.2 %)
    nominal = [camera_from_dict(x) for x in before["cameras"]]
    for ch, g, n in zip(s["changes"], got, nominal):
        assert ch["focal_change_percent"] == pytest.approx(100 * (g.fx / n.fx - 1), abs=1e-9)
    assert c.get("/api/calibration").json() == before

    r = c.post("/api/calibration/camera/save")
    assert r.status_code == 200 and r.json()["status"] == "saved"
    now = c.get("/api/calibration").json()
    assert now["cameras"] == s["result"] and now["source"].endswith("calibration.json")
    source = Path(now["source"])
    saved = load_cameras(source)
    assert [pose_error(a, b)[0] for a, b in zip(saved, got)] == [0.0, 0.0]
    report_file = source.with_name("calibration.report.json")
    assert json.loads(report_file.read_text())["rms_px"] == pytest.approx(rep["rms_px"])
    assert c.get("/api/state").json()["cameras"]["calibration_source"] == now["source"]
    # the board on its fixture placed them in the robot's frame: the file says so, and so does the state
    assert json.loads(source.read_text())["calibration"]["fixture"] == rep["fixture"]
    assert now["registered"] is True and c.get("/api/state").json()["cameras"]["registered"] is True
    assert c.get("/api/calibration/camera").status_code == 404  # the session is closed
    # what is in use now, when it was made, the quality it reached (the page's card after a reload)
    ov = c.get("/api/calibration/overview").json()
    assert ov["camera_session"] is None and ov["model_run"] is None
    cams = ov["in_use"]["cameras"]
    assert cams["kind"] == "board" and cams["registered"] and cams["source"] == now["source"]
    assert t_open <= cams["made_at"] <= time.time() and cams["file_saved_at"] >= cams["made_at"] - 1
    assert cams["rms_px"] == pytest.approx([cam["rms_px"] for cam in rep["cameras"]])
    assert cams["cameras"] == ["left", "right"] and cams["board"] and cams["report"] == "calibration.report.json"
    assert any("cover" in w for w in cams["warnings"])


def test_a_discarded_session_changes_nothing(camera_client):
    c = camera_client
    before = c.get("/api/calibration").json()
    assert c.post("/api/calibration/camera", json={"board": {"type": "chessboard", "cols": 9, "rows": 6}}).status_code == 201
    s = c.post("/api/calibration/camera/views").json()
    assert s["views"][0]["reference"] and [cam["corners"] for cam in s["views"][0]["cameras"]] == [54, 54]
    # removing the reference makes the next capture the reference again
    s = c.delete("/api/calibration/camera/views/0").json()
    assert s["views"] == [] and s["needs_reference"]
    assert c.get("/api/calibration/camera/views/0/cameras/0.jpg").status_code == 404
    r = c.delete("/api/calibration/camera")
    assert r.status_code == 200 and r.json()["status"] == "discarded"
    assert c.get("/api/calibration/camera").status_code == 404
    assert c.get("/api/calibration").json() == before


def test_camera_session_refusals_are_409_and_missing_things_404(camera_client):
    c = camera_client
    assert c.post("/api/calibration/camera/views").status_code == 404
    assert c.post("/api/calibration/camera/calibrate").status_code == 404
    assert c.post("/api/calibration/camera", json={}).status_code == 201
    try:
        r = c.post("/api/calibration/camera", json={})
        assert r.status_code == 409 and "is open" in r.json()["detail"]
        r = c.post("/api/calibration/camera/calibrate")
        assert r.status_code == 409 and "at least 3" in r.json()["detail"]
        r = c.post("/api/calibration/camera/save")
        assert r.status_code == 409 and "run the calibration first" in r.json()["detail"]
        assert c.delete("/api/calibration/camera/views/7").status_code == 404
        r = c.post("/api/calibration/model", json={})
        assert r.status_code == 409 and "camera calibration session" in r.json()["detail"]
    finally:
        c.delete("/api/calibration/camera")


@pytest.mark.parametrize("body, field", [
    ({"board": {"type": "chessboard", "cols": 8, "rows": 6}}, "chessboard"),  # ambiguous frame
    ({"board": {"type": "charuco", "marker_ratio": 1.2}}, "marker_ratio"),
    ({"board": {"type": "charuco", "dictionary": "DICT_4X4_50"}}, "dictionary"),
    ({"board": {"type": "charuco", "cols": "9"}}, "cols"),
    ({"board": {"cols": 9}}, "board"),
    ({"fixture": {"center_m": [0, 0, 0.8]}}, "center_m"),
    ({"fixture": {"azimuth_deg": 45}}, "azimuth_deg"),
    ({"free_k3": 1}, "free_k3"),
])
def test_bad_session_requests_get_422_with_the_field(camera_client, body, field):
    r = camera_client.post("/api/calibration/camera", json=body)
    assert r.status_code == 422, r.text
    assert any(field in [str(p) for p in e["loc"]] for e in r.json()["errors"]), r.json()
    assert camera_client.get("/api/calibration/camera").status_code == 404


# --- model calibration -------------------------------------------------------------------------


def _wait_model(client, pred, timeout=180.0, what="the model calibration"):
    def ready():
        run = client.get("/api/calibration/model").json()
        return run if pred(run) else None

    return wait_for(ready, timeout, 0.2, what)


def test_a_model_calibration_that_asks_for_the_mass_waits_for_the_person_and_cancels_cleanly(model_client):
    c = model_client
    body = {"poses": [{"q_rad": [0, 0, 0]}, {"q_rad": [0.2, 0.2, 0.2], "load": True}], "held_out_rad": None,
            "mass_g": 40, "hang": "ask"}
    c.put("/api/simulation/load", json={"force_n": [0, 0, -0.1]})
    r = c.post("/api/calibration/model", json=body)
    assert r.status_code == 409 and "a load hangs" in r.json()["detail"]
    c.put("/api/simulation/load", json={"force_n": [0, 0, 0]})
    assert c.post("/api/calibration/model/mass", json={"action": "hung", "mass_g": 40}).status_code == 404
    r = c.post("/api/calibration/model", json=body)
    assert r.status_code == 201, r.text
    assert c.post("/api/calibration/model", json=body).status_code == 409  # one run at a time
    assert c.post("/api/calibration/camera", json={}).status_code == 409  # no board in the workspace now
    run = _wait_model(c, lambda j: j["status"] == "waiting", 60, "the request to hang the mass")
    assert run["waiting_for"]["action"] == "hang" and run["waiting_for"]["mass_g"] == 40
    assert near(run["waiting_for"]["q_deg"], [math.degrees(0.2)] * 3, 1e-3)
    assert [s["loaded"] for s in run["samples"]] == [False, False]  # both poses captured unloaded
    assert c.post("/api/calibration/model/mass", json={"action": "removed"}).status_code == 409
    assert c.post("/api/calibration/model/apply").status_code == 409
    # the person hangs 35 g (not the 40 asked for) and says so
    c.put("/api/simulation/load", json={"force_n": [0, 0, -0.035 * 9.81]})
    r = c.post("/api/calibration/model/mass", json={"action": "hung", "mass_g": 35})
    assert r.status_code == 200, r.text
    run = _wait_model(c, lambda j: j["status"] == "waiting" and j["waiting_for"]["action"] == "remove", 60,
                      "the request to remove the mass")
    assert run["samples"][-1]["loaded"] and run["samples"][-1]["mass_g"] == 35
    r = c.delete("/api/calibration/model")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert c.get("/api/calibration/model").status_code == 404
    c.put("/api/simulation/load", json={"force_n": [0, 0, 0]})
    s = c.get("/api/state").json()
    assert s["robot"]["calibrated"] is False and "model calibration" not in s["message"]


@pytest.mark.parametrize("body, field", [
    ({"poses": [{"q_rad": [0, 0, 0]}]}, "poses"),  # at least two poses
    ({"poses": [{"q_rad": [0, 0]}, {"q_rad": [0, 0, 0]}]}, "q_rad"),
    ({"mass_g": 0}, "mass_g"),
    ({"mass_g": 500}, "mass_g"),
    ({"hang": "later"}, "hang"),
    ({"poses": [{"q_rad": [0, 0, 0], "load": "yes"}, {"q_rad": [0, 0, 0]}]}, "load"),
])
def test_bad_model_calibration_requests_get_422(model_client, body, field):
    r = model_client.post("/api/calibration/model", json=body)
    assert r.status_code == 422, r.text
    assert any(field in [str(p) for p in e["loc"]] for e in r.json()["errors"]), r.json()
    assert model_client.get("/api/calibration/model").status_code == 404


def test_model_calibration_refuses_poses_outside_the_joint_box(model_client):
    r = model_client.post("/api/calibration/model", json={"poses": [{"q_rad": [0, 0, 0]}, {"q_rad": [0, 0, 2.0]}]})
    assert r.status_code == 409 and r.json()["detail"].startswith("poses[1].q_rad")


def test_the_model_calibration_reduces_the_joints_error_and_is_used_once_applied(model_client, twin, tmp_path):
    c = model_client
    r = c.post("/api/calibration/model", json={})  # the default poses, 50 g at two of them, a held-out pose
    assert r.status_code == 201, r.text
    run = _wait_model(c, lambda j: j["status"] not in ("running", "waiting"), 240, "the fit")
    assert run["status"] == "fitted", run["error"]
    assert [(s["pose"], s["loaded"]) for s in run["samples"]] == [(0, False), (1, False), (1, True), (2, False),
                                                                 (2, True), (-1, False)]
    res = run["result"]
    assert res["refined_cameras"] is True  # the nominal cameras are not registered: their poses are fitted too
    true_offsets = np.degrees(twin.config.joint_offsets)
    assert np.max(np.abs(np.asarray(res["joint_offsets_deg"]) - true_offsets)) < 0.35
    assert res["stiffness_calibrated"] and 0.95 < res["stiffness_scale"] < 1.05
    assert res["held_out_error_max_deg_after"] < 0.15 < res["held_out_error_max_deg_before"]
    assert res["joint_error_rms_deg_after"] < 0.5 * res["joint_error_rms_deg_before"]
    assert res["rms_px_after"] < res["rms_px_before"]
    assert all(abs(f[2]) < 0.03 * 0.4905 for f in res["force_errors_n"])  # the tared fz at the known loads
    # nothing is in use before apply: the nominal model, not calibrated
    s = c.get("/api/state").json()
    assert s["robot"]["calibrated"] is False

    # the joints at a pose the fit never saw, estimated through the API, against the twin's true joints
    def joints_error(q_deg):
        assert c.put("/api/joints", json={"q_deg": q_deg}).status_code == 200
        wait_for(lambda: near(present_deg(c), q_deg) and not c.get("/api/state").json()["joints"]["moving"], 20)
        got = wait_run(c, c.post("/api/estimations", json={"kind": "joints"}).json()["id"])
        assert got["status"] == "done", got["message"]
        return np.max(np.abs(np.asarray(got["result"]["q_deg"]) - np.asarray(present_deg(c)))), \
            np.max(got["result"]["q_std_deg"])

    probe = [20.0, 35.0, 25.0]
    nominal_error, nominal_sd = joints_error(probe)
    assert c.get("/api/calibration/overview").json()["model_run"]["id"] == run["id"]
    t_apply = time.time()
    r = c.post("/api/calibration/model/apply")
    assert r.status_code == 200 and r.json()["status"] == "applied", r.text
    # the calibration in use says when it was made, by which run and the residuals it reached
    use = c.get("/api/calibration/overview").json()["in_use"]
    m, cams = use["model"], use["cameras"]
    assert m["calibrated"] and m["run_id"] == run["id"] and t_apply <= m["made_at"] <= time.time()
    for key in ("joint_error_rms_deg_before", "joint_error_rms_deg_after", "held_out_error_max_deg_before",
                "held_out_error_max_deg_after", "fit_rms_px", "stiffness_scale"):
        assert m[key] == pytest.approx(res[key]), key
    assert m["joint_offsets_deg"] == pytest.approx(res["joint_offsets_deg"], abs=1e-4)
    assert m["mass_g"] == 50.0 and m["refined_cameras"] is True and m["uncertainty"] is True
    assert cams["kind"] == "refined" and not cams["registered"] and cams["run_id"] == run["id"]
    assert cams["fit_rms_px"] == pytest.approx(res["fit_rms_px"]) and cams["made_at"] == m["made_at"]
    s = c.get("/api/state").json()
    assert s["robot"]["calibrated"] is True
    calibrated_error, calibrated_sd = joints_error(probe)
    assert calibrated_error < 0.15 < nominal_error
    # the estimates' covariance is what the calibration left of the model's errors, no longer
    # the design spread: narrower, and still covering the error
    assert calibrated_sd < 0.5 * nominal_sd and calibrated_error < 3 * calibrated_sd, (calibrated_sd, nominal_sd)
    # saved in the data directory: the configuration and the refined cameras
    source = c.get("/api/calibration").json()["source"]
    cfg = load_config(Path(source).with_name("robot.toml"))
    saved = uncertainty_from_dict(json.loads(Path(source).with_name("robot.uncertainty.json").read_text()), 2)
    assert "calibration" in saved.source and np.all(saved.sd >= 0)
    record = json.loads(Path(source).with_name("robot.calibration.json").read_text())  # a restart shows it again
    assert record["run_id"] == run["id"] and record["joint_error_rms_deg_after"] == pytest.approx(
        res["joint_error_rms_deg_after"])
    np.testing.assert_allclose(cfg.joint_offsets, res["joint_offsets_rad"], atol=1e-9)
    assert cfg.stiffness_scale == pytest.approx(res["stiffness_scale"])
    assert [camera_from_dict(x).fx for x in c.get("/api/calibration").json()["cameras"]] == pytest.approx(
        [x["K"][0][0] for x in res["cameras"]])
    # the motion service solves the calibrated model: the state's sphere is where it puts it
    s = c.get("/api/state").json()
    eq = solve(cfg, np.radians(s["joints"]["present_deg"]))
    assert np.max(np.abs(np.asarray(s["platform"]["position_m"]) - eq.platform_position)) < 1e-6
    eq_nominal = solve(DEFAULT_CONFIG, np.radians(s["joints"]["present_deg"]))
    assert np.linalg.norm(eq_nominal.platform_position - eq.platform_position) > 1e-4
    assert c.get("/api/calibration/model").status_code == 404


# --- registered cameras: kept by the model calibration, used to position the sphere -------------


@pytest.fixture(scope="module")
def registered_client(tmp_path_factory):
    yield from client_for(make_settings(tmp_path_factory.mktemp("registered"), sim_force=(0.0, 0.0, 0.0)))


def test_registered_cameras_are_kept_by_the_model_calibration_and_put_the_sphere_within_0_1_mm(
        registered_client, twin):
    """Cameras registered by the board on its fixture (here the twin's true ones, as a perfect
    board calibration would give, with the entry `trirod calibrate cameras` writes): the model
    calibration keeps their poses by default, and a vision-corrected move through the API
    puts the simulated robot's real sphere within the paper's 0.1 mm, to whole servo ticks."""
    from model.imaging.calibration import DEFAULT_FIXTURE
    from model.imaging.camera import camera_to_dict
    from model.imaging.twin import twin_equilibrium

    c = registered_client
    cams = [camera_to_dict(cam) for cam in twin.cameras]
    entry = {"board": {"type": "charuco"}, "fixture": {"center_m": list(DEFAULT_FIXTURE.center),
                                                       "rotation_vector": list(DEFAULT_FIXTURE.rotation_vector)}}
    r = c.put("/api/calibration", json={"cameras": cams, "calibration": entry})
    assert r.status_code == 200, r.text
    assert r.json()["registered"] is True and c.get("/api/state").json()["cameras"]["registered"] is True

    r = c.post("/api/calibration/model", json={"poses": [{"q_rad": [0, 0, 0]}, {"q_rad": [0.4, 0.1, 0.25]},
                                                         {"q_rad": [0.2, 0.5, 0.35]}], "held_out_rad": None})
    assert r.status_code == 201, r.text
    run = _wait_model(c, lambda j: j["status"] not in ("running", "waiting"), 240, "the fit")
    assert run["status"] == "fitted", run["error"]
    res = run["result"]
    assert res["refined_cameras"] is False
    assert [x["tvec"] for x in res["cameras"]] == [x["tvec"] for x in cams]
    assert c.post("/api/calibration/model/apply").status_code == 200
    now = c.get("/api/calibration").json()
    assert now["registered"] is True and [x["rvec"] for x in now["cameras"]] == [x["rvec"] for x in cams]
    assert json.loads(Path(now["source"]).read_text())["calibration"]["fixture"] == entry["fixture"]

    target = np.asarray(solve(DEFAULT_CONFIG, np.radians([30.0, 45.0, 20.0])).platform_position)
    r = c.post("/api/platform/corrected", json={"target_m": target.tolist(), "tolerance_m": 5e-5,
                                                "max_corrections": 3})
    assert r.status_code == 201, r.text
    run = wait_run(c, r.json()["id"], 120)
    out = run["position_outcome"]
    assert run["status"] == "done" and out["success"], run["message"]
    q = np.asarray(out["steps"][-1]["q_rad"])
    tick = 2 * np.pi / 4096
    assert np.allclose(q / tick - np.round(q / tick), 0.0, atol=1e-6)  # whole ticks of the simulated servos
    # the truth: where the simulated servos really hold the joints (within their own deadband of the goal)
    world = c.app.state.motion.robot.robot.simulator
    q_true = world.true_q()
    assert np.max(np.abs(q_true - q)) < 3 * tick
    true = np.asarray(twin_equilibrium(twin, q_true).platform_position)
    assert np.linalg.norm(true - np.asarray(out["measured_m"])) <= 0.03e-3  # the cameras' measurement is right
    assert np.linalg.norm(true - target) <= 0.1e-3, np.linalg.norm(true - target)
