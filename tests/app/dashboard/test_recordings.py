"""Recordings through the API on the simulated robot: the file read back with the mcap reader
(topics, schemas, counts, timestamps), replayed with the dashboard, estimated again offline,
and a file cut by ``kill -9`` of a real server."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from app.cli import main as cli_main
from app.dashboard.main import create_app
from app.dashboard.replay import REPLAY_REFUSAL, build_replay_setup
from app.recording import reader as R
from app.recording import topics as T

from .._dashboard import RECORDING_PORTS, DashboardClient, client_for, free_port_in, make_settings, wait_run
from ..conftest_helpers import wait_for

NAMES = ("left", "right")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A recording of a move, of joints tracked for 2.5 s, of an unloaded reference and of tared
    forces tracked for 2 s under a hung load; then its record and the file."""
    tmp = tmp_path_factory.mktemp("rec")
    for client in client_for(make_settings(tmp)):
        r = client.post("/api/recordings", json={"duration_s": 120.0})
        assert r.status_code == 201, r.text
        rec = r.json()
        assert client.post("/api/recordings", json={}).status_code == 409  # one at a time
        assert client.put("/api/joints", json={"q_deg": [10.0, 15.0, 5.0]}).status_code == 200
        wait_for(lambda: not client.get("/api/state").json()["joints"]["moving"], 10)
        run = client.post("/api/estimations", json={"kind": "joints",
                                                    "options": {"track": True, "duration_s": 2.5}}).json()
        assert wait_run(client, run["id"], 120)["status"] == "done"
        assert client.put("/api/simulation/load", json={"force_n": [0.0, 0.0, 0.0]}).status_code == 200
        ref = client.post("/api/estimations", json={"kind": "joints", "options": {"set_reference": True}}).json()
        assert wait_run(client, ref["id"], 120)["status"] == "done"
        assert client.put("/api/simulation/load", json={"force_n": [0.0, 0.0, -0.2]}).status_code == 200
        run = client.post("/api/estimations", json={"kind": "force",
                                                    "options": {"track": True, "duration_s": 2.0}}).json()
        assert wait_run(client, run["id"], 120)["status"] == "done"
        final = client.delete(f"/api/recordings/{rec['id']}").json()
        listed = client.get("/api/recordings").json()
        download = client.get(f"/api/recordings/{rec['id']}/file")
        yield {"client": client, "record": final, "listed": listed, "path": tmp / "recordings" / final["file"],
               "download": download, "tmp": tmp}


def test_a_recording_made_through_the_api_holds_every_topic(recorded):
    rec, path = recorded["record"], recorded["path"]
    assert rec["status"] == "done" and rec["stop_reason"].startswith("stopped") and rec["dropped"] == {}
    assert rec["frame_rate_hz"] == 3.0
    assert recorded["listed"]["count"] == 1 and recorded["listed"]["data"][0]["id"] == rec["id"]
    assert recorded["download"].status_code == 200 and recorded["download"].content == path.read_bytes()
    info = R.summarize(path)
    assert info.complete and not info.cut
    assert dict(info.counts) == rec["messages"]
    for topic in (T.SERVOS, T.FORCE, T.CAPTURES, T.TRUTH, T.ESTIMATE_JOINTS, T.ESTIMATE_FORCE, T.REFERENCE,
                  T.EVENTS, T.TF, T.SCENE, *(T.reference_image_topic(n) for n in NAMES),
                  *(T.image_topic(n) for n in NAMES), *(T.calibration_topic(n) for n in NAMES)):
        assert info.counts[topic] > 0, topic
    assert info.schemas[T.image_topic("left")] == "foxglove.CompressedImage"
    assert info.schemas[T.SCENE] == "foxglove.SceneUpdate" and info.schemas[T.TF] == "foxglove.FrameTransforms"
    assert info.schemas[T.ESTIMATE_JOINTS] == "trirod.Estimate" and info.schemas[T.FORCE] == "trirod.ForceMessage"
    assert set(info.attachments) == {T.ATTACH_CONFIG, T.ATTACH_CALIBRATION}
    # every capture has its frames, its truth (the twin) and its servo joints
    assert info.counts[T.CAPTURES] == info.counts[T.TRUTH] == info.counts[T.image_topic("right")]
    # the servos at the control rate: one message per reading, in order, 100 Hz nominal
    servos = R.read_json(path, [T.SERVOS])[T.SERVOS]
    t = np.array([d["t_monotonic"] for _, d in servos])
    assert np.all(np.diff(t) > 0)
    assert len(servos) > 0.5 * 100 * (t[-1] - t[0])


def test_frames_carry_their_capture_times_and_estimates_their_frames(recorded):
    path = recorded["path"]
    sets = list(R.frame_sets(path))
    docs = R.read_json(path, [T.ESTIMATE_JOINTS, T.EVENTS])
    for fs in sets:
        assert fs.log_time == int(round(fs.record["time"] * 1e9))
        assert fs.record["q_measured_rad"] is not None and fs.truth is not None
        assert sorted(fs.frames) == sorted(NAMES)
    captured = {round(fs.record["time"], 6) for fs in sets}
    estimates = [d for _, d in docs[T.ESTIMATE_JOINTS]]
    assert estimates and all(round(e["captured_at"], 6) in captured for e in estimates)
    img = sets[0].images(NAMES)[0]
    assert img.shape == (1920, 2560) and img.dtype == np.uint8
    assert any(d["kind"] == "recording" for _, d in docs[T.EVENTS])


def test_offline_estimation_equals_the_live_estimates_within_a_tenth_of_a_sigma(recorded, tmp_path, capsys):
    path = recorded["path"]
    out = tmp_path / "joints.csv"
    assert cli_main(["estimate", "joints", "--recording", str(path), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    live = {round(d["captured_at"], 6): d for _, d in R.read_json(path, [T.ESTIMATE_JOINTS])[T.ESTIMATE_JOINTS]}
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == summary["captures"] == R.summarize(path).counts[T.CAPTURES]
    compared = 0
    for row in rows:
        e = live.get(round(float(row["time"]), 6))
        if e is None:
            continue
        q = np.array([float(row[f"q{i}_deg"]) for i in (1, 2, 3)])
        diff = np.abs(q - np.asarray(e["q_deg"])) / np.asarray(e["q_std_deg"])
        assert np.all(diff < 0.1), (diff, q, e["q_deg"])
        compared += 1
    assert compared >= 3
    # the twin's truth rides along: the score is that of the rows (the nominal model, uncalibrated,
    # is off the twin's true joints by the design spread, about a degree at most)
    err = [abs(float(row[f"q{i}_deg"]) - float(row[f"true_q{i}_deg"])) for row in rows for i in (1, 2, 3)]
    assert summary["truth"]["with_truth"] == len(rows)
    assert summary["truth"]["mean_abs_deg"] == pytest.approx(np.mean(err), abs=1e-3) and np.mean(err) < 2.0


def test_a_lossless_recording_is_estimated_again_offline_bit_for_bit(tmp_path, capsys):
    """PNG frames are the live frames: each tracked capture, estimated again by its run's own
    tracker with the same history, is the live estimate to the last bit (JPEG's compression is
    the only difference left above)."""
    for client in client_for(make_settings(tmp_path)):
        rec = client.post("/api/recordings", json={"image_encoding": "png", "frame_rate_hz": 0}).json()
        run = client.post("/api/estimations", json={"kind": "joints",
                                                    "options": {"track": True, "duration_s": 1.5}}).json()
        assert wait_run(client, run["id"], 120)["status"] == "done"
        final = client.delete(f"/api/recordings/{rec['id']}").json()
    assert final["dropped"] == {}
    path = tmp_path / "recordings" / final["file"]
    out = tmp_path / "joints.mcap"
    assert cli_main(["estimate", "joints", "--recording", str(path), "-o", str(out), "--json"]) == 0
    capsys.readouterr()
    live = {round(d["captured_at"], 6): d for _, d in R.read_json(path, [T.ESTIMATE_JOINTS])[T.ESTIMATE_JOINTS]}
    offline = [d for _, d in R.read_json(out, [T.ESTIMATE_JOINTS])[T.ESTIMATE_JOINTS]]
    by_time = {round(d["captured_at"], 6): d for d in offline}
    assert len(live) >= 2 and set(live) <= set(by_time)  # every live estimate's frames are in the file
    for t, e in live.items():
        d = by_time[t]
        assert d["q_rad"] == e["q_rad"] and d["q_std_rad"] == e["q_std_rad"] and d["tracking"] == e["tracking"]


def test_offline_tared_forces_equal_the_live_ones_within_a_tenth_of_a_sigma(recorded, tmp_path, capsys):
    path = recorded["path"]
    out = tmp_path / "force.mcap"
    assert cli_main(["estimate", "force", "--recording", str(path), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    live = {round(d["captured_at"], 6): d for _, d in R.read_json(path, [T.ESTIMATE_FORCE])[T.ESTIMATE_FORCE]}
    offline = R.read_json(out, [T.ESTIMATE_FORCE])[T.ESTIMATE_FORCE]
    assert len(offline) == summary["captures"] > 0
    compared = 0
    for _, e in offline:
        ref = live.get(round(e["captured_at"], 6))
        if ref is None:
            continue
        assert e["tared"] and e["reference_run_id"] == ref["reference_run_id"]
        diff = np.abs(np.subtract(e["force_n"], ref["force_n"])) / np.asarray(ref["force_std_n"])
        assert np.all(diff < 0.1), (diff, e["force_n"], ref["force_n"])
        compared += 1
    assert compared >= 3
    assert summary["truth"]["mean_abs_fz_n"] < 0.01  # the hung 0.2 N, tared


def test_the_estimation_benchmark_scores_a_twin_recording(recorded, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert cli_main(["bench", "estimation", "--recording", str(recorded["path"]), "-o", str(out)]) == 0
    result = json.loads(out.read_text())
    info = R.summarize(recorded["path"])
    assert result["captures"] == info.counts[T.CAPTURES]
    assert result["joints"]["estimates"] == info.counts[T.CAPTURES] and result["joints"]["with_truth"] > 0
    assert 0 < result["force"]["estimates"] <= info.counts[T.CAPTURES] and result["force"]["mean_abs_fz_n"] < 0.01
    assert cli_main(["bench", "solver", "--recording", str(recorded["path"])]) == 2
    assert "only for the estimation benchmark" in capsys.readouterr().err


def test_trirod_record_starts_a_recording_and_downloads_the_finished_file(tmp_path, capsys):
    from .._dashboard import LiveServer

    settings = make_settings(tmp_path / "data", port=free_port_in(RECORDING_PORTS))
    out = tmp_path / "run.mcap"
    with LiveServer(settings) as server:
        assert cli_main(["record", "--url", server.url, "-o", str(out), "--duration", "1.5"]) == 0
        assert cli_main(["record", "--url", server.url, "-o", str(out), "--duration", "1"]) == 2  # exists
    said = capsys.readouterr()
    assert "wrote" in said.out and "exists" in said.err
    info = R.summarize(out)
    assert info.complete and info.counts[T.SERVOS] > 50 and info.counts[T.CAPTURES] >= 2
    kept = list((tmp_path / "data" / "recordings").glob("*.mcap"))
    assert len(kept) == 1 and kept[0].read_bytes() == out.read_bytes()


def test_a_replay_serves_the_recording_and_commands_no_robot(recorded):
    path = recorded["path"]
    settings = make_settings(recorded["tmp"] / "replay")
    with DashboardClient(create_app(settings, setup=build_replay_setup(path))) as client:
        assert client.get("/api/health").json()["replay"] == path.name
        for method, url, body in (("PUT", "/api/joints", {"q_deg": [1.0, 2.0, 3.0]}),
                                  ("PUT", "/api/platform", {"target_m": [0.0, 0.0, 0.15]}),
                                  ("PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, -0.1]}),
                                  ("POST", "/api/stop", None)):
            r = client.request(method, url, json=body)
            assert r.status_code == 409 and r.json()["detail"] == REPLAY_REFUSAL, (url, r.text)
        assert client.post("/api/recordings", json={}).status_code == 409
        status = client.put("/api/replay", json={"playing": False, "position_s": 0.0}).json()
        assert status["playing"] is False and status["duration_s"] > 2.5 and status["frames"] > 0
        servos = R.read_json(path, [T.SERVOS])[T.SERVOS]
        first = np.degrees(servos[0][1]["positions_rad"])
        wait_for(lambda: np.allclose(client.get("/api/state").json()["joints"]["present_deg"], first, atol=1e-6), 10)
        end = client.put("/api/replay", json={"position_s": status["duration_s"]}).json()
        last = np.degrees(servos[-1][1]["positions_rad"])
        wait_for(lambda: np.allclose(client.get("/api/state").json()["joints"]["present_deg"], last, atol=1e-6), 10)
        assert end["position_s"] == pytest.approx(status["duration_s"])
        assert not np.allclose(first, last)  # the recording moved the robot to (10, 15, 5) deg
        assert client.put("/api/replay", json={"speed": 0}).status_code == 422
        # an estimate of replayed frames is the live one of the same frames (the reference's)
        live = R.read_json(path, [T.ESTIMATE_JOINTS])[T.ESTIMATE_JOINTS][-1][1]
        at = client.put("/api/replay", json={"position_s": live["captured_at"] - status["started_at"] + 1e-3}).json()
        servo_then = [d for t, d in servos if t * 1e-9 <= at["started_at"] + at["position_s"]][-1]
        wait_for(lambda: np.allclose(client.get("/api/state").json()["joints"]["present_rad"],
                                     servo_then["positions_rad"], atol=1e-9), 10)
        run = client.post("/api/estimations", json={"kind": "joints"}).json()
        done = wait_run(client, run["id"], 120)
        assert done["status"] == "done" and done["result"]["captured_at"] != live["captured_at"]
        diff = np.abs(np.subtract(done["result"]["q_deg"], live["q_deg"])) / np.asarray(live["q_std_deg"])
        assert np.all(diff < 0.1), diff


def test_a_finished_recording_is_removed_by_delete_and_a_running_one_stopped(recorded):
    client = recorded["client"]
    rec = client.post("/api/recordings", json={"duration_s": 60.0, "image_encoding": "png"}).json()
    assert rec["status"] == "recording" and rec["image_encoding"] == "png"
    assert client.get(f"/api/recordings/{rec['id']}/file").status_code == 409
    stopped = client.delete(f"/api/recordings/{rec['id']}").json()
    assert stopped["status"] == "done" and stopped["stop_reason"].startswith("stopped")
    assert R.summarize(recorded["tmp"] / "recordings" / rec["file"]).complete
    removed = client.delete(f"/api/recordings/{rec['id']}").json()
    assert removed["status"] == "removed" and not (recorded["tmp"] / "recordings" / rec["file"]).exists()
    assert client.get(f"/api/recordings/{rec['id']}").status_code == 404
    bad = client.post("/api/recordings", json={"duration_s": -1, "image_encoding": "gif"})
    assert bad.status_code == 422 and {e["loc"][-1] for e in bad.json()["errors"]} == {"duration_s", "image_encoding"}


@pytest.mark.slow
def test_a_server_killed_mid_recording_leaves_a_file_that_reads_to_its_last_chunk(tmp_path):
    """A real ``trirod serve`` subprocess, SIGKILLed while it records."""
    import httpx

    port = free_port_in(RECORDING_PORTS)
    env = {**os.environ, "TRIROD_DATA_DIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        def up():
            try:
                return httpx.get(f"{url}/api/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 180, 0.5, "the server to start")
        rec = httpx.post(f"{url}/api/recordings", json={"duration_s": 120.0}, timeout=10).json()
        httpx.post(f"{url}/api/estimations", json={"kind": "joints", "options": {"track": True}}, timeout=10)
        wait_for(lambda: httpx.get(f"{url}/api/recordings/{rec['id']}", timeout=5).json()["messages"].get(
            T.image_topic("left"), 0) >= 3, 120, 0.2, "frames in the file")
        time.sleep(0.8)  # past a flush period: frames are in complete chunks
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    path = tmp_path / "recordings" / rec["file"]
    info = R.Scan()
    sets = list(R.frame_sets(path, info=info))
    assert not info.complete
    assert len(sets) >= 3 and info.counts[T.SERVOS] > 50
    assert [s.record["capture"] for s in sets] == list(range(len(sets)))
    assert all(math.isfinite(s.record["time"]) for s in sets)
    # a new server on the same data directory reports it as interrupted
    for client in client_for(make_settings(tmp_path)):
        listed = client.get(f"/api/recordings/{rec['id']}").json()
        assert listed["status"] == "interrupted" and listed["bytes"] == path.stat().st_size


def test_replay_and_offline_estimation_errors_are_one_line(recorded, tmp_path, capsys):
    missing = str(tmp_path / "missing.mcap")
    for argv in (["replay", missing], ["estimate", "joints", "--recording", missing, "-o", str(tmp_path / "o.csv")],
                 ["estimate", "joints", "--recording", str(recorded["path"])],
                 ["estimate", "joints", "--recording", str(recorded["path"]), "-o", str(tmp_path / "o.txt")],
                 ["estimate", "force", "--recording", str(recorded["path"]), "--q-deg", "1", "2", "3", "-o",
                  str(tmp_path / "f.csv")],
                 ["estimate", "joints", "--images", "a.png", "b.png"]):
        assert cli_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, (argv, err)
