"""Faults reach the user: the servo simulator killed under a running server (a lost port),
lost packets that must not drop an accepted goal, start-up errors as one line.

``trirod serve --serial-port socket://...`` runs against ``trirod sim-servos --tcp`` as two
processes, as on a lab machine with a real bus."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from ..conftest_helpers import wait_for
from .._dashboard import SAFE_Q_DEG, client_for, free_port, make_settings, near

ROOT = Path(__file__).resolve().parents[3]


def _sim(port: int, *faults: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "sim-servos", "--tcp", str(port), *faults],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline().strip()
    assert line.startswith("socket://"), (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


class _Serve:
    def __init__(self, tmp: Path, sim_port: int) -> None:
        self.port = free_port()
        self.log = tmp / "serve.log"
        self.url = f"http://127.0.0.1:{self.port}"
        env = dict(os.environ)
        env.pop("TRIROD_TOKEN", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port), "--data-dir", str(tmp / "data"),
             "--serial-port", f"socket://127.0.0.1:{sim_port}", "--log-level", "info"],
            cwd=ROOT, env=env, stdout=open(tmp / "serve.out", "w"), stderr=open(self.log, "w"))
        wait_for(lambda: self._up(), 120, 0.2, what="trirod serve on the simulated bus")

    def _up(self) -> bool:
        assert self.proc.poll() is None, (self.log.read_text()[-3000:])
        try:
            return httpx.get(self.url + "/api/health", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    def __call__(self, method: str, path: str, body=None):
        return httpx.request(method, self.url + path, json=body, timeout=10)

    def state(self) -> dict:
        return self("GET", "/api/state").json()

    def close(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture()
def bus(tmp_path):
    sim_port = free_port()
    sim = _sim(sim_port)
    serve = _Serve(tmp_path, sim_port)
    yield serve, sim_port, [sim]
    serve.close()


def test_a_lost_servo_port_is_a_latched_stop_with_stale_joints_little_log_and_recovery(bus):
    serve, sim_port, sims = bus
    assert serve("PUT", "/api/joints", {"q_deg": [3.0, 2.0, 1.0]}).status_code == 200
    wait_for(lambda: near(serve.state()["joints"]["present_deg"], [3.0, 2.0, 1.0]), 15, what="the first move")
    lines_before = len(serve.log.read_text().splitlines())
    sims[0].kill()  # kill -9: the port goes away mid-stream
    sims[0].wait(5)
    s = wait_for(lambda: (s := serve.state())["mode"] == "stopped" and s, 5, 0.02, what="the latched stop")
    assert s["stop"]["source"] == "bus" and "lost" in s["stop"]["reason"]
    assert s["robot"]["connected"] is False and s["robot"]["fault"]
    wait_for(lambda: serve.state()["joints"]["stale"], 2, what="stale joints")
    assert near(serve.state()["joints"]["present_deg"], [3.0, 2.0, 1.0])  # the last good reading, flagged
    r = serve("POST", "/api/stop", {"reason": "pressed while the bus is gone"})
    assert r.status_code == 200  # a stop is never refused
    r = serve("PUT", "/api/joints", {"q_deg": [1.0, 1.0, 1.0]})
    assert r.status_code == 409
    r = serve("POST", "/api/stop/release")
    assert r.status_code == 409 and "cannot release" in r.json()["detail"]
    time.sleep(3.0)  # 300 control periods with no bus
    assert serve.state()["joints"]["read_age_s"] > 3.0  # the age of the last good reading, growing
    grown = serve.log.read_text().splitlines()[lines_before:]
    assert len(grown) <= 12, grown  # one line per change of state, no traceback per period
    assert not any("Traceback" in line for line in grown)
    sims.append(_sim(sim_port))  # the bus is back
    wait_for(lambda: serve.state()["robot"]["connected"] or serve("POST", "/api/stop/release").status_code == 200,
             15, 0.3, what="the server to reach the bus again")
    if serve.state()["mode"] == "stopped":
        assert serve("POST", "/api/stop/release").status_code == 200
    s = serve.state()
    assert s["mode"] == "running" and s["robot"]["connected"] and not s["joints"]["stale"]
    assert serve("PUT", "/api/joints", {"q_deg": [4.0, 4.0, 4.0]}).status_code == 200
    wait_for(lambda: near(serve.state()["joints"]["present_deg"], [4.0, 4.0, 4.0]), 15, what="moving again")
    for sim in sims:
        sim.kill()


@pytest.mark.parametrize("fault", ["overload", "overheating"])
def test_a_servo_alert_on_the_real_driver_is_a_servo_stop_at_once(tmp_path, fault):
    """The driver raises the alert once (torque off); the state shows a stop by the servo, not a lost bus."""
    for client in client_for(make_settings(tmp_path)):
        servo = client.app.state.motion.robot.robot.simulator.simulator.servo(2)
        (servo.inject_overload if fault == "overload" else servo.inject_overheating)()
        s = wait_for(lambda: (s := client.get("/api/state").json())["mode"] == "stopped" and s, 2.0,
                     what="the servo stop in the state")
        assert s["stop"]["source"] == "servo" and s["stop"]["reason"] == f"servo 2: reports {fault}; torque turned off"
        time.sleep(0.3)  # longer than a lost bus takes to latch: the bus answers, the joints are fresh
        s = client.get("/api/state").json()
        assert s["stop"]["source"] == "servo" and s["robot"]["connected"] and not s["joints"]["stale"]
        r = client.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)})
        assert r.status_code == 409 and f"reports {fault}" in r.json()["detail"], r.text
        if fault == "overheating":
            servo.heat_offset = 0.0  # cooled down: a reboot clears the error
        assert client.post("/api/stop/release").status_code == 200
        assert client.get("/api/state").json()["mode"] == "running"
        assert client.put("/api/joints", json={"q_deg": list(SAFE_Q_DEG)}).status_code == 200


def test_lost_and_corrupt_packets_do_not_drop_an_accepted_goal(tmp_path):
    sim_port = free_port()
    sim = _sim(sim_port, "--faults", '{"timeout": 0.25, "crc": 0.05}')  # some transactions fail all retries
    serve = _Serve(tmp_path, sim_port)
    try:
        for k in range(12):
            goal = [4.0 + (k % 3) * 4.0, 6.0, 2.0 + (k % 2) * 4.0]
            r = serve("PUT", "/api/joints", {"q_deg": goal})
            if r.status_code != 200:  # a goal refused because of a fault says why, in the answer
                assert r.status_code in (409, 503), r.text
                continue
            s = wait_for(lambda: (s := serve.state())["joints"]["moving"] is False and s, 20, what=f"goal {k}")
            assert s["mode"] == "running", s["stop"]
            assert near(s["joints"]["present_deg"], goal), (k, goal, s["joints"]["present_deg"], s["message"])
    finally:
        serve.close()
        sim.kill()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--serial-port", "/dev/no-such-device"], "cannot open servo port"),
        (["--config", "{missing}"], "config file not found"),
        (["--config", "{bad_toml}"], "not valid TOML"),
        (["--calibration", "{bad_json}"], "not valid JSON"),
        (["--camera", "0", "--serial-port", "/dev/no-such-device"], "--calibration"),
        (["--data-dir", "{garbage_store}"], "cannot be used as the run store"),
        (["--token", "        ", "--host", "0.0.0.0"], "token"),
    ],
)
def test_start_up_errors_are_one_line_and_a_non_zero_exit(tmp_path, args, needle):
    files = {"missing": tmp_path / "nope.toml", "bad_toml": tmp_path / "bad.toml", "bad_json": tmp_path / "bad.json",
             "garbage_store": tmp_path / "store"}
    files["bad_toml"].write_text("[robot\nrod_length = ")
    files["bad_json"].write_text("{not json")
    files["garbage_store"].mkdir()
    (files["garbage_store"] / "runs.sqlite3").write_bytes(b"garbage" * 200)
    args = [a.format(**{k: str(v) for k, v in files.items()}) for a in args]
    if "--data-dir" not in args:
        args += ["--data-dir", str(tmp_path / "data")]
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", str(free_port()), *args],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], r.stderr[-2000:]
