"""``/api/tare-map`` and ``trirod tare-map survey`` on the in-process app (simulated robot): a
survey becomes the map the force stream tares untared vision by, kept across a restart; bad
surveys are refused and change nothing; the token guards it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli.record import ApiClient
from app.cli.tare_map import survey
from model.estimation.tare_map import survey_joints

from .._dashboard import client_for, make_settings, near, present_deg, wait_run
from ..conftest_helpers import wait_for

TOKEN = "s3cret-token-for-tests"


def _points(n: int = 3) -> list[dict]:
    q = survey_joints(np.radians([22.0] * 3), np.radians([38.0] * 3), n)
    f = np.array([0.07, -0.15, -0.02]) + 0.02 * np.sin(3 * q)
    return [{"q_rad": a.tolist(), "force_n": b.tolist()} for a, b in zip(q, f)]


def test_a_survey_becomes_the_map_the_force_stream_tares_by_and_survives_a_restart(tmp_path) -> None:
    settings = make_settings(tmp_path)
    for c in client_for(settings):
        assert c.get("/api/tare-map").status_code == 404
        r = c.put("/api/tare-map", json={"points": _points(), "source": "test"})
        assert r.status_code == 200, r.text
        kept = r.json()
        assert kept["points"] == 27 and kept["source"] == "test"
        assert np.allclose(kept["q_min_deg"], 22.0) and np.allclose(kept["q_max_deg"], 38.0)
        assert c.get("/api/tare-map").json() == kept
        tmap = c.app.state.force.tare_map
        assert tmap is not None and tmap.covers(np.radians([30.0, 30.0, 30.0]))
    for c in client_for(settings):  # a new server on the same data directory
        assert c.get("/api/tare-map").json() == kept
        assert c.app.state.force.tare_map is not None
        assert c.delete("/api/tare-map").status_code == 200
        assert c.get("/api/tare-map").status_code == 404 and c.app.state.force.tare_map is None
        assert not (tmp_path / "tare_map.json").exists()
        assert c.delete("/api/tare-map").status_code == 404


@pytest.mark.parametrize("body, why", [
    ({"points": _points()[:3]}, "too few"),
    ({"points": [_points()[0]] * 5}, "one pose repeated"),
    ({"points": [{"q_rad": [0.1, 0.2], "force_n": [0, 0, 0]}] * 4}, "two joints"),
    ({"points": [{"q_rad": [0.1, 0.2, 0.3], "force_n": [0, 0, "x"]}] * 4}, "a string"),
    ({"points": _points(), "extra": 1}, "an unknown field"),
])
def test_bad_surveys_are_refused_and_change_nothing(tmp_path, body, why) -> None:
    for c in client_for(make_settings(tmp_path)):
        assert c.put("/api/tare-map", json={"points": _points()}).status_code == 200
        before = c.get("/api/tare-map").json()
        r = c.put("/api/tare-map", json=body)
        assert r.status_code == 422, (why, r.text)
        assert c.get("/api/tare-map").json() == before


def test_the_tare_map_needs_the_token(tmp_path) -> None:
    for c in client_for(make_settings(tmp_path, host="0.0.0.0", token=TOKEN, anonymous_read=True)):
        assert c.put("/api/tare-map", json={"points": _points()}).status_code == 401
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert c.put("/api/tare-map", json={"points": _points()}, headers=auth).status_code == 200
        assert c.delete("/api/tare-map").status_code == 401
        assert c.get("/api/tare-map").status_code == 200  # reading it is a read


def test_a_survey_on_the_twin_tares_untared_vision_at_a_loaded_pose(tmp_path) -> None:
    """The survey client end to end: 8 poses about the home pose, the map fitted by the server;
    then, with 0.3 N hung on the sphere, the force stream's untared vision is tared by the map
    (``vision.tare: "map"``) and within 30 mN of the twin's true force (untared: 0.1 to 0.2 N off)."""
    home = [30.0, 30.0, 30.0]
    for c in client_for(make_settings(tmp_path, sim_force=(0.0, 0.0, 0.0))):
        assert c.put("/api/joints", json={"q_deg": home}).status_code == 200
        wait_for(lambda: near(present_deg(c), home, 0.2) and not c.get("/api/state").json()["joints"]["moving"], 15,
                 what="the home pose")
        api = ApiClient("", None, client=c)
        grid = survey_joints(np.radians(np.subtract(home, 4.0)), np.radians(np.add(home, 4.0)), 2)
        points = survey(api, grid)
        assert len(points) == 8
        assert c.put("/api/tare-map", json={"points": points}).status_code == 200
        assert c.put("/api/joints", json={"q_deg": [31.0, 29.0, 30.5]}).status_code == 200
        wait_for(lambda: not c.get("/api/state").json()["joints"]["moving"], 15, what="the test pose")
        assert c.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.3]}).status_code == 200
        truth = np.array(c.get("/api/simulation").json()["force_n"])
        run = c.post("/api/estimations", json={"kind": "force", "options": {"tare": False}}).json()
        with c.websocket_connect("/api/force/ws") as ws:
            def tared_by_the_map():
                msg = json.loads(ws.receive_text())
                v = msg.get("vision")
                return msg if v is not None and v["tare"] == "map" and v["accepted"] else None
            msg = wait_for(tared_by_the_map, 60, 0.0, "a map-tared vision estimate")
        assert np.max(np.abs(np.asarray(msg["vision"]["force_n"]) - truth)) < 0.03, (msg["vision"], truth)
        done = wait_run(c, run["id"])
        assert done["status"] == "done" and done["result"]["tared"] is False  # its record stays untared
