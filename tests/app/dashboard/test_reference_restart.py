"""The unloaded reference is kept in the run store: a restarted server takes it up again (its
frames estimated again), and a tared force runs against it at once."""

from __future__ import annotations

from ..conftest_helpers import wait_for
from .._dashboard import SAFE_Q_DEG, client_for, make_settings, near, present_deg, wait_run


def test_the_reference_survives_a_restart(tmp_path) -> None:
    settings = make_settings(tmp_path, sim_force=(0.0, 0.0, 0.0))
    for c in client_for(settings):
        assert c.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
        wait_for(lambda: near(present_deg(c), SAFE_Q_DEG), 15, what="the robot at the pose")
        ref = wait_run(c, c.post("/api/estimations", json={"kind": "joints", "options": {"set_reference": True}})
                       .json()["id"])
        assert ref["status"] == "done", ref["message"]
        before = c.get("/api/state").json()["reference"]
        assert before["run_id"] == ref["id"]
    for c in client_for(settings):  # the same data directory: the servos start again at q = 0
        state = wait_for(lambda: (s := c.get("/api/state").json())["reference"] and s, 60,
                         what="the kept reference taken up again")
        after = state["reference"]
        assert after["run_id"] == before["run_id"] and after["captured_at"] == before["captured_at"]
        assert near(after["q_deg"], before["q_deg"], 1e-6)  # the same frames, the same estimate
        assert after["stale"] is True  # the robot is back at q = 0, away from the reference's joints
        assert c.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200
        wait_for(lambda: not c.get("/api/state").json()["reference"]["stale"], 15, what="back at the reference")
        assert c.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.3]}).status_code == 200
        r = c.post("/api/estimations", json={"kind": "force"})
        assert r.status_code == 201, r.text  # tared: against the kept reference
        force = wait_run(c, r.json()["id"])
        assert force["status"] == "done" and force["result"]["tared"]
        assert abs(force["result"]["force_n"][2] + 0.3) < 0.02
