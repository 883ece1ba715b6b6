"""``trirod bench teleop``: a simulated haptic master drives the twin through ``WS /api/teleop``.

Starts ``trirod serve`` (simulated robot, twin seed ``--seed``, servos calibrated first by
``trirod calibrate servos`` on the same twin) in a subprocess on a loopback port
(``TRIROD_BENCH_PORT``, else a free one), then a master in this process: a 1 kHz client whose
virtual operator moves the handle (a rigid hand for free motion, a hand of stiffness 400 N/m,
damping 4 N s/m and 0.15 kg against the rendered force for contact; the device's loop keeps
its 1 ms steps when this process runs late, as a real device's real-time loop does). Cases
(``--case``):

- ``sinusoid``: 1 Hz, 10 mm amplitude along x, y and z (scale 1). Sphere tracking error: the
  twin's true sphere (its rods at the servos' joints of every period, solved after the run)
  against the handle's mapped position, both as displacements from where the master engaged
  (the model's static mismatch with the twin is the same at both ends and cancels); raw (at the
  same instant) and with the pure delay that fits best removed (a delay is the price of any
  link; the issue's 0.5 mm is a shape error). Baselines in the same run: the sinusoid along x
  without the handle's lead (``lead_s`` 0: the newest sample, led by its age alone), and sent
  as joint goals through ``PUT /api/joints`` (the queue of goals the stream replaces), inverse
  kinematics in the client.
- ``steps``: 3 mm steps of the handle; rise time, settled error.
- ``hung_load``: the handle held still at the home pose, the unloaded reference set there, a
  tared force tracking run on (vision at camera rate, fused), then loads of 0.1, 0.3, 0.5 N hung
  through ``PUT /api/simulation/load``: the rendered force against the twin's true force, settled
  (from ``SETTLE_S`` after each change), over every period, and each load's time to within
  20 mN. Baseline: the same loads without vision tracking.
- ``wall``: a spring wall (1000 N/m) 3 mm in +x; the hand pushes 8 mm into it (force scale 3),
  holds, comes back: with the passivity controller, and without it (baseline): the observer's
  energy, the handle's oscillation while it holds in contact, the rendered force against the
  true one. Both again with an untared force tracking run on, tared by a tare map surveyed
  about the home pose first (``trirod tare-map survey``'s procedure): the rendered force in
  contact against the true one, how often it was informative, the passivity figures.
- ``silent``: the master stops sending mid-motion (the socket open): when the robot's
  setpoint stops changing, when the force has faded; then it goes on (re-anchored, no jump).
- ``disconnect``: the same with the socket closed (watched through ``WS /api/state/ws``).

Round trip (sample sent -> the force message of the period that sent its servo goal back),
its p50 / p95, in every engaged case; baseline: ``WS /api/force/ws``'s servo read to receipt.
The load average is reported at the start and the end: the machine is shared.
"""

from __future__ import annotations

import gc
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .common import machine_info
from .serve import ServeProcess

ROOT = Path(__file__).resolve().parents[1]
CASES = ("sinusoid", "steps", "hung_load", "wall", "silent", "disconnect")
HOME_Q_DEG = (30.0, 30.0, 30.0)
TARGETS = {"tracking_p95_m": 0.5e-3, "rtt_p95_s": 0.020, "force_mean_error_n": 0.020, "hold_s": 0.100}
G = 9.81
SETTLE_S = 1.5
"""The hung-load case's settled periods start this long after a change of load [s]: a tared
vision estimate of the new load needs two frame sets (the filter's gate takes a change once a
second estimate agrees) and its latency; the periods before are the step response, reported
apart (the mean over every period and the time to within 20 mN of each load)."""


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------- server
def start_server(*, seed: int, servo_calibration: Path | None) -> ServeProcess:
    """``trirod serve`` on the twin of ``seed`` (``TRIROD_BENCH_PORT``: its port), with a servo calibration."""
    extra = ["--servo-calibration", str(servo_calibration)] if servo_calibration is not None else []
    return ServeProcess(["--twin-seed", str(seed), "--sim-force", "0", "0", "0", *extra],
                        port=int(os.environ.get("TRIROD_BENCH_PORT", "0")) or None, start_timeout_s=240.0,
                        prefix="trirod-bench-teleop-")


# --------------------------------------------------------------------------------------- master
class Master:
    """A 1 kHz master: sends samples, keeps every message, echoes its round trip back, and runs
    the passivity observer and controller at its own rate (``model.teleop.passivity_step``: the
    handle renders the server's force minus the damper) and reports the work of its force."""

    def __init__(self, url: str, *, name: str = "bench-master", mapping: dict | None = None,
                 passivity: bool = True) -> None:
        from websockets.sync.client import connect

        from model.teleop import PassivityOptions, PassivityState

        self.ws = connect(url, max_size=2**22, compression=None, open_timeout=10)
        self.messages: list[tuple[float, dict]] = []
        self.samples: list[tuple[int, float, np.ndarray, bool, bool]] = []
        self.force = np.zeros(3)
        """The server's latest force to render [N]."""
        self.rendered = np.zeros(3)
        """What the handle renders now: the server's force and the master's damper [N]."""
        self.passivity = passivity
        self.po = PassivityState()
        self.po_options = PassivityOptions()
        self.rendered_log: list[tuple[float, np.ndarray]] = []
        self._x_prev: np.ndarray | None = None
        self._t_prev: float | None = None
        self.rtt: float | None = None
        self.seq = 0
        self.closed = threading.Event()
        self._status = threading.Condition()
        self._reader = threading.Thread(target=self._read, name="bench-master-rx", daemon=True)
        self._reader.start()
        self.send({"type": "hello", "name": name, **({"mapping": mapping} if mapping else {})})

    def send(self, msg: dict) -> None:
        self.ws.send(json.dumps(msg))

    def _read(self) -> None:
        try:
            for raw in self.ws:
                t = time.monotonic()
                msg = json.loads(raw)
                if msg["type"] == "force":
                    self.force = np.asarray(msg["force_n"], dtype=float)
                    if msg["echo"] is not None and msg["state"] == "engaged":
                        self.rtt = t - msg["echo"]["t"]
                self.messages.append((t, msg))
                if msg["type"] in ("status", "error"):
                    with self._status:
                        self._status.notify_all()
        except Exception:  # noqa: BLE001 - the socket closed
            pass
        finally:
            self.closed.set()

    def wait_for(self, pred: Callable[[dict], bool], timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        seen = 0
        with self._status:
            while True:
                for _, m in self.messages[seen:]:
                    if pred(m):
                        return m
                seen = len(self.messages)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError("no such message")
                self._status.wait(min(left, 0.1))

    def take(self) -> None:
        self.send({"type": "take"})
        self.wait_for(lambda m: m["type"] == "status" and m["you_hold_control"], 5.0)

    def sample(self, x: np.ndarray, enable: bool = True, clutch: bool = False, *, t: float | None = None) -> None:
        """Send the handle at ``x`` [m]; ``t``: the instant of the device's loop it belongs to
        (default now). The observer and controller step over the time since the previous one."""
        from model.teleop import held_work, passivity_step

        t_sent = time.monotonic()
        t = t_sent if t is None else float(t)
        x = np.asarray(x, dtype=float)
        dx = np.zeros(3) if self._x_prev is None else x - self._x_prev
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        work = held_work(self.rendered, dx)  # the force held since the last sample: the one energy
        self.rendered, self.po = passivity_step(self.po, self.po_options, force_applied=self.rendered, displacement=dx,
                                                dt=dt, force=self.force, enabled=self.passivity)
        self.rendered_log.append((t, self.rendered.copy()))
        self._x_prev, self._t_prev = x, t
        msg = {"type": "sample", "seq": self.seq, "t": t_sent, "position_m": [float(v) for v in x], "enable": enable,
               "clutch": clutch, "work_j": work}
        if self.rtt is not None:
            msg["rtt_s"] = round(self.rtt, 6)
        self.ws.send(json.dumps(msg))
        self.samples.append((self.seq, t, np.array(x, dtype=float), enable, clutch))
        self.seq += 1

    def run(self, operator: Callable[[float, float, np.ndarray], tuple[np.ndarray, bool]], duration: float,
            rate: float = 1000.0) -> None:
        """``operator(t, dt, rendered) -> (x, enable)`` every ``1 / rate`` s of the device's clock for
        ``duration`` s (``rendered``: the force the handle applies to the hand now). A haptic
        device's loop is hard real-time: when this process runs late (a loaded machine) the steps
        it missed are run at once, each at its own instant and ``dt``, and all sent (the hand's
        physics and the passivity controller never take a longer step than the device's; the
        round trip of a sample counts from when it was sent). This process's garbage collector is
        held off meanwhile: a full collection here takes about 0.1 s (numpy, scipy and numba are
        loaded), a pause a device's loop does not have and that the server rightly takes for a
        silent master."""
        step = 1.0 / rate
        n = int(round(duration * rate))
        collecting = gc.isenabled()
        gc.disable()
        try:
            t0 = time.monotonic()
            k = 0
            while k < n:
                due = min(n, int((time.monotonic() - t0) / step) + 1)
                while k < due:
                    x, enable = operator(k * step, step, self.rendered)
                    self.sample(x, enable, t=t0 + k * step)
                    k += 1
                delay = t0 + k * step - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        finally:
            if collecting:
                gc.enable()

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:  # noqa: BLE001
            pass
        self.closed.wait(2.0)

    def forces(self, t_from: float = -math.inf, t_to: float = math.inf) -> list[tuple[float, dict]]:
        return [(t, m) for t, m in self.messages if m["type"] == "force" and t_from <= m["t"] <= t_to]

    def stats(self) -> dict | None:
        s = [m for _, m in self.messages if m["type"] == "stats"]
        return s[-1] if s else None


class Hand:
    """A hand on the handle: a spring-damper to its plan, with the handle's mass, pushed by the
    rendered force (semi-implicit Euler at the master's rate)."""

    def __init__(self, plan: Callable[[float], np.ndarray], *, stiffness: float = 400.0, damping: float = 4.0,
                 mass: float = 0.15) -> None:
        self.plan, self.k, self.b, self.m = plan, stiffness, damping, mass
        self.x = np.array(plan(0.0), dtype=float)
        self.v = np.zeros(3)

    def __call__(self, t: float, dt: float, force: np.ndarray) -> tuple[np.ndarray, bool]:
        dt = max(dt, 0.0)
        a = (self.k * (self.plan(t) - self.x) - self.b * self.v + force) / self.m
        self.v = self.v + a * dt
        self.x = self.x + self.v * dt
        return self.x.copy(), True


def rigid(plan: Callable[[float], np.ndarray]):
    return lambda t, dt, force: (np.asarray(plan(t), dtype=float), True)


# --------------------------------------------------------------------------------------- the twin's truth
class Truth:
    """The twin's true sphere and force at the servos' joints of each force message."""

    def __init__(self, seed: int) -> None:
        from model import DEFAULT_CONFIG
        from model.imaging.twin import make_twin

        self.config = make_twin(seed, nominal_config=DEFAULT_CONFIG).config
        self._eq = None

    def at(self, q: np.ndarray, load: np.ndarray, wall=None) -> tuple[np.ndarray, np.ndarray]:
        """(true sphere centre [m], true external force [N])."""
        from model import solve
        from model.mechanics.contact import wall_contact

        if wall is not None:
            c = wall_contact(self.config, q, wall, load, initial=self._eq)
            self._eq = c.equilibrium
            return np.array(c.equilibrium.platform_position), np.array(c.force)
        eq = solve(self.config, q, load, initial=self._eq)
        if not eq.converged:
            eq = solve(self.config, q, load)
        self._eq = eq
        return np.array(eq.platform_position), np.array(load, dtype=float)


def _pct(a, p) -> float | None:
    a = np.asarray(a, dtype=float)
    return None if a.size == 0 else float(np.percentile(a, p))


def _interp3(t: np.ndarray, ts: np.ndarray, xs: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, ts, xs[:, i]) for i in range(3)], axis=1)


def rtt_figures(master: Master, t_from: float, t_to: float) -> dict[str, Any]:
    """Round trips of the engaged periods between the times given (server clock = ours)."""
    rtt = [t - m["echo"]["t"] for t, m in master.forces(t_from, t_to) if m["echo"] and m["state"] == "engaged"]
    return {"n": len(rtt), "p50_s": _pct(rtt, 50), "p95_s": _pct(rtt, 95), "max_s": _pct(rtt, 100)}


def tracking_figures(master: Master, truth: Truth, t_engage: float, t_from: float, t_to: float, *,
                     scale: float = 1.0) -> dict[str, Any]:
    """Sphere displacement (true) against the handle's mapped displacement, from ``t_engage``."""
    forces = master.forces(t_engage - 0.05, t_to)
    ts = np.array([m["t"] for _, m in forces])
    p_true = np.array([truth.at(np.asarray(m["q_rad"]), np.zeros(3))[0] for _, m in forces])
    st = np.array([s[1] for s in master.samples])
    sx = np.array([s[2] for s in master.samples])
    p_des = scale * _interp3(ts, st, sx)
    i0 = int(np.searchsorted(ts, t_engage))
    base_true, base_des = p_true[i0], p_des[i0]
    win = (ts >= t_from) & (ts <= t_to)

    def errors(lag: float) -> np.ndarray:
        d = scale * _interp3(ts - lag, st, sx)
        return np.linalg.norm((p_true - base_true) - (d - base_des), axis=1)[win]

    raw = errors(0.0)
    lags = np.arange(-0.04, 0.0801, 0.001)  # a lead may overshoot: the best delay may be negative
    rms = [float(np.sqrt(np.mean(errors(L) ** 2))) for L in lags]
    best = float(lags[int(np.argmin(rms))])
    aligned = errors(best)
    return {"raw_p95_m": _pct(raw, 95), "raw_mean_m": float(np.mean(raw)), "delay_s": best,
            "aligned_p95_m": _pct(aligned, 95), "aligned_mean_m": float(np.mean(aligned)),
            "aligned_max_m": _pct(aligned, 100), "periods": int(win.sum())}


def link_figures(master: Master) -> dict[str, Any]:
    seqs = [m["seq"] for _, m in master.messages if m["type"] == "force"]
    gaps = sum(max(0, b - a - 1) for a, b in zip(seqs, seqs[1:]))
    st = master.stats() or {}
    return {"samples_sent": master.seq, "samples_received": st.get("samples_received"),
            "samples_lost": st.get("samples_lost"), "force_messages": len(seqs), "force_seq_gaps": gaps,
            "force_messages_dropped_by_server": st.get("force_messages_dropped"),
            "sample_interval_ms": st.get("sample_interval_ms"), "sample_jitter_ms": st.get("sample_jitter_ms"),
            "residence_ms": st.get("residence_ms"), "period_ms": st.get("period_ms"),
            "rtt_ms_server": st.get("rtt_ms")}


# --------------------------------------------------------------------------------------- the cases
def _home(server: ServeProcess) -> None:
    status, _ = server.request("PUT", "/api/joints", {"q_deg": list(HOME_Q_DEG)})
    if status != 200:
        raise RuntimeError(f"cannot go home: {status}")
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        st = server.state()
        if not st["joints"]["moving"] and all(abs(a - b) < 0.2 for a, b in zip(st["joints"]["present_deg"], HOME_Q_DEG)):
            return
        time.sleep(0.1)
    raise RuntimeError("the robot did not reach its home pose")


def _engaged_master(server: ServeProcess, mapping: dict | None = None, name: str = "bench-master",
                    passivity: bool = True) -> tuple[Master, float]:
    master = Master(f"{server.ws_base}/api/teleop", name=name, mapping=mapping, passivity=passivity)
    master.take()
    x0 = np.zeros(3)
    master.run(rigid(lambda t: x0), 0.3)
    master.wait_for(lambda m: m["type"] == "force" and m["state"] == "engaged", 3.0)
    return master, time.monotonic()


def case_sinusoid(server: ServeProcess, truth: Truth, quick: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    A, f = 0.010, 1.0
    cycles = 3 if quick else 5
    runs = [(axis, name, None) for axis, name in enumerate("xyz")] + [(0, "no_lead_baseline_x", {"lead_s": 0.0})]
    for axis, name, mapping in runs:
        _home(server)
        master, _ = _engaged_master(server, mapping)
        t_engage = time.monotonic()
        e = np.eye(3)[axis]
        ramp = 1.0 / f  # the amplitude grows over the first period (no velocity step at the start)

        def plan(t: float, e=e) -> np.ndarray:
            return A * min(1.0, t / ramp) * math.sin(2 * math.pi * f * t) * e

        t0 = time.monotonic()
        master.run(rigid(plan), ramp + cycles / f)
        master.run(rigid(lambda t: np.zeros(3)), 0.3)
        t_end = time.monotonic()
        out[name] = {"tracking": tracking_figures(master, truth, t_engage, t0 + ramp, t0 + ramp + cycles / f),
                     "rtt": rtt_figures(master, t0, t_end), "link": link_figures(master),
                     "passivity_min_j": min((m["passivity"]["minimum_j"] for _, m in master.forces()), default=None)}
        master.send({"type": "release"})
        master.close()
        log(f"sinusoid {name}: tracking p95 {out[name]['tracking']['aligned_p95_m'] * 1e3:.3f} mm aligned "
            f"(delay {out[name]['tracking']['delay_s'] * 1e3:.0f} ms), {out[name]['tracking']['raw_p95_m'] * 1e3:.3f} mm raw; "
            f"rtt p95 {out[name]['rtt']['p95_s'] * 1e3:.1f} ms")
    out["goals_baseline_x"] = _goals_baseline(server, truth, A, f, cycles)
    return out


def _goals_baseline(server: ServeProcess, truth: Truth, A: float, f: float, cycles: int) -> dict[str, Any]:
    """The sinusoid along x as joint goals (``PUT /api/joints`` at 50 Hz, IK in the client):
    the motion service's goal queue, its approach filter and speed bound."""
    from model import DEFAULT_CONFIG, solve, solve_ik

    _home(server)
    eq = solve(DEFAULT_CONFIG, np.radians(HOME_Q_DEG))
    p0 = np.array(eq.platform_position)
    prev = eq
    watcher = _StateWatcher(server)
    t0 = time.monotonic()
    sent: list[tuple[float, np.ndarray]] = []
    ramp = 1.0 / f
    while time.monotonic() - t0 < ramp + cycles / f:
        t = time.monotonic() - t0
        p = p0 + np.array([A * min(1.0, t / ramp) * math.sin(2 * math.pi * f * t), 0, 0])
        r = solve_ik(DEFAULT_CONFIG, p, initial=prev)
        prev = r
        server.request("PUT", "/api/joints", {"q_rad": [float(v) for v in r.q]})
        sent.append((time.monotonic(), p - p0))
        time.sleep(max(0.0, 0.02 - (time.monotonic() - sent[-1][0])))
    watcher.stop()
    ts = np.array([t for t, _ in watcher.states])
    qs = [np.asarray(s["joints"]["present_rad"]) for _, s in watcher.states]
    p_true = np.array([truth.at(q, np.zeros(3))[0] for q in qs])
    st = np.array([t for t, _ in sent])
    sx = np.array([d for _, d in sent])
    win = (ts >= t0 + ramp) & (ts <= t0 + ramp + cycles / f)
    base = p_true[int(np.searchsorted(ts, t0))]
    lags = np.arange(0.0, 0.3001, 0.002)

    def err(lag):
        return np.linalg.norm((p_true - base) - _interp3(ts - lag, st, sx), axis=1)[win]

    rms = [float(np.sqrt(np.mean(err(L) ** 2))) for L in lags]
    best = float(lags[int(np.argmin(rms))])
    out = {"raw_p95_m": _pct(err(0.0), 95), "delay_s": best, "aligned_p95_m": _pct(err(best), 95),
           "goal_rate_hz": len(sent) / (sent[-1][0] - sent[0][0])}
    log(f"goals baseline x: tracking p95 {out['aligned_p95_m'] * 1e3:.3f} mm aligned (delay {best * 1e3:.0f} ms), "
        f"{out['raw_p95_m'] * 1e3:.3f} mm raw")
    return out


class _StateWatcher:
    """``WS /api/state/ws`` at 100 Hz in a thread: (receipt time, state) pairs."""

    def __init__(self, server: ServeProcess) -> None:
        from websockets.sync.client import connect

        self.ws = connect(f"{server.ws_base}/api/state/ws?rate_hz=100", max_size=2**22, compression=None)
        self.states: list[tuple[float, dict]] = []
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        try:
            for raw in self.ws:
                self.states.append((time.monotonic(), json.loads(raw)))
        except Exception:  # noqa: BLE001
            pass

    def stop(self) -> None:
        try:
            self.ws.close()
        except Exception:  # noqa: BLE001
            pass
        self._t.join(2.0)


def case_steps(server: ServeProcess, truth: Truth, quick: bool) -> dict[str, Any]:
    _home(server)
    master, t_engage = _engaged_master(server)
    steps = [np.array([0.003, 0, 0]), np.zeros(3), np.array([0, 0.003, 0]), np.zeros(3), np.array([0, 0, 0.003])]
    if quick:
        steps = steps[:3]
    hold = 1.0
    t0 = time.monotonic()
    master.run(rigid(lambda t: steps[min(int(t / hold), len(steps) - 1)]), hold * len(steps))
    t_end = time.monotonic()
    forces = master.forces(t_engage - 0.05, t_end)
    ts = np.array([m["t"] for _, m in forces])
    p_true = np.array([truth.at(np.asarray(m["q_rad"]), np.zeros(3))[0] for _, m in forces])
    base = p_true[int(np.searchsorted(ts, t_engage))]
    rises, settled = [], []
    prev = np.zeros(3)
    for k, goal in enumerate(steps):
        ta = t0 + k * hold
        w = (ts >= ta) & (ts < ta + hold)
        d = goal - prev
        n = float(np.linalg.norm(d))
        if n > 0:
            u = d / n
            prog = ((p_true[w] - base) - prev) @ u / n
            tw = ts[w] - ta
            t10 = tw[np.argmax(prog >= 0.1)] if np.any(prog >= 0.1) else math.nan
            t90 = tw[np.argmax(prog >= 0.9)] if np.any(prog >= 0.9) else math.nan
            rises.append(float(t90 - t10))
        last = (ts >= ta + 0.8 * hold) & (ts < ta + hold)
        settled.extend(np.linalg.norm((p_true[last] - base) - goal, axis=1).tolist())
        prev = goal
    out = {"step_m": 0.003, "rise_10_90_s": rises, "settled_error_p95_m": _pct(settled, 95),
           "rtt": rtt_figures(master, t0, t_end), "link": link_figures(master)}
    master.send({"type": "release"})
    master.close()
    log(f"steps: rise {np.round(np.array(rises) * 1e3, 0).tolist()} ms, settled p95 {out['settled_error_p95_m'] * 1e3:.3f} mm")
    return out


def _load_schedule(server: ServeProcess, master: Master, loads: list[float], hold: float) -> list[tuple[float, np.ndarray]]:
    """Hang each load for ``hold`` s while the master holds the handle still; (time, load) pairs."""
    schedule = []
    for fz in loads:
        load = np.array([0.0, 0.0, -fz])
        server.ok("PUT", "/api/simulation/load", {"force_n": load.tolist()})
        schedule.append((time.monotonic() - 0.005, load))
        master.run(rigid(lambda t: np.zeros(3)), hold)
    server.ok("PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, 0.0]})
    schedule.append((time.monotonic() - 0.005, np.zeros(3)))
    return schedule


def _transparency(master: Master, schedule: list[tuple[float, np.ndarray]], force_scale: float, *,
                  skip: float) -> dict[str, Any]:
    """Rendered force (back in the world frame, unscaled) against the true load: over every
    period, over the periods ``skip`` s or more after a change of load (settled), and per load."""
    times = [t for t, _ in schedule]
    all_err, settled_err, info = [], [], []
    per: dict[int, dict[str, list]] = {}
    for t, m in master.forces(times[0], times[-1]):
        k = int(np.searchsorted(times, m["t"], side="right")) - 1
        true = schedule[k][1]
        rendered = np.asarray(m["force_n"]) / force_scale
        e = float(np.linalg.norm(rendered - true))
        all_err.append(e)
        info.append(m["information"]["force"])
        seg = per.setdefault(k, {"err": [], "settled": [], "info": [], "fz": [], "within": None})
        if seg["within"] is None and e <= TARGETS["force_mean_error_n"]:
            seg["within"] = m["t"] - times[k]
        seg["err"].append(e)
        seg["info"].append(m["information"]["force"])
        if m["t"] - times[k] >= skip:
            settled_err.append(e)
            seg["settled"].append(e)
            seg["fz"].append(float(rendered[2]))
    loads = [{"true_n": schedule[k][1].tolist(), "mean_error_n": float(np.mean(v["err"])),
              "mean_error_settled_n": float(np.mean(v["settled"])) if v["settled"] else None,
              "rendered_z_settled_n": float(np.mean(v["fz"])) if v["fz"] else None,
              "first_within_20mn_after_s": v["within"],
              "information_fraction": float(np.mean(v["info"]))} for k, v in sorted(per.items())]
    return {"mean_error_n": float(np.mean(all_err)) if all_err else None,
            "mean_error_settled_n": float(np.mean(settled_err)) if settled_err else None,
            "p95_error_settled_n": _pct(settled_err, 95), "information_fraction": float(np.mean(info)) if info else None,
            "periods": len(all_err), "settle_s": skip, "per_load": loads}


def case_hung_load(server: ServeProcess, truth: Truth, quick: bool) -> dict[str, Any]:
    loads = [0.1, 0.3] if quick else [0.1, 0.3, 0.5]
    hold = 3.0 if quick else 4.0
    out: dict[str, Any] = {}
    _home(server)
    server.ok("PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, 0.0]})
    master, _ = _engaged_master(server)
    # baseline first: no vision, the servos at rest (their currents inside the stiction band)
    sched = _load_schedule(server, master, loads, hold)
    out["without_vision"] = _transparency(master, sched, 1.0, skip=SETTLE_S)
    # the unloaded reference here, then tared force tracking while the loads hang
    ref = server.ok("POST", "/api/estimations", {"kind": "joints", "options": {"set_reference": True}})
    _wait_run(server, ref["id"], master)
    track = server.ok("POST", "/api/estimations", {"kind": "force", "options": {
        "track": True, "tare": True, "duration_s": (len(loads) + 1) * hold + 6.0}})
    t_wait = time.monotonic()
    while time.monotonic() - t_wait < 30:
        master.run(rigid(lambda t: np.zeros(3)), 0.2)
        st = server.state()
        if st["force_sources"] and st["force_sources"]["vision"] is not None:
            break
    master.run(rigid(lambda t: np.zeros(3)), 1.0)
    rate_t0 = time.monotonic()
    sched = _load_schedule(server, master, loads, hold)
    run = server.ok("GET", f"/api/estimations/{track['id']}")
    out["with_vision"] = _transparency(master, sched, 1.0, skip=SETTLE_S)
    out["with_vision"]["tracking_rate_hz"] = run.get("rate_hz")
    out["rtt_with_vision"] = rtt_figures(master, rate_t0, time.monotonic())
    server.request("DELETE", f"/api/estimations/{track['id']}")
    out["loads_n"] = loads
    out["link"] = link_figures(master)
    master.send({"type": "release"})
    master.close()
    log(f"hung load: rendered vs true {out['with_vision']['mean_error_n'] * 1e3:.1f} mN mean with vision "
        f"({out['with_vision']['mean_error_settled_n'] * 1e3:.1f} settled), "
        f"{out['without_vision']['mean_error_n'] * 1e3:.1f} mN without")
    return out


def _wait_run(server: ServeProcess, run_id: str, master: Master, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        master.run(rigid(lambda t: np.zeros(3)), 0.2)
        run = server.ok("GET", f"/api/estimations/{run_id}")
        if run["status"] in ("done", "failed", "cancelled"):
            if run["status"] != "done":
                raise RuntimeError(f"run {run_id} {run['status']}: {run.get('message')}")
            return run
    raise RuntimeError(f"run {run_id} did not finish")


def case_wall(server: ServeProcess, truth: Truth, quick: bool) -> dict[str, Any]:
    from model import DEFAULT_CONFIG, solve
    from model.mechanics.contact import SpringWall

    out: dict[str, Any] = {}
    p_home = np.array(solve(DEFAULT_CONFIG, np.radians(HOME_Q_DEG)).platform_position)
    gap, depth, k_wall, force_scale = 0.003, 0.008, 1000.0, 3.0
    wall_body = {"point_m": (p_home + [gap, 0, 0]).tolist(), "normal": [-1.0, 0.0, 0.0], "stiffness_n_m": k_wall}
    t_in, t_hold = 1.5, (2.0 if quick else 3.0)
    variants = (("passivity_on", True, False), ("passivity_off", False, False),
                ("vision_passivity_on", True, True), ("vision_passivity_off", False, True))
    for key, passivity, vision in variants:
        _home(server)
        if vision and "tare_map" not in out:
            out["tare_map"] = _survey_tare_map(server, quick)
        server.ok("PUT", "/api/simulation/wall", wall_body)
        track = None
        if vision:  # untared force tracking at the present joints, tared by the map
            track = server.ok("POST", "/api/estimations", {"kind": "force", "options": {
                "track": True, "tare": False, "duration_s": 2 * t_in + t_hold + 30.0}})
            t_wait = time.monotonic()
            while time.monotonic() - t_wait < 30:
                st = server.state()
                if st["force_sources"] and st["force_sources"]["vision"] is not None:
                    break
                time.sleep(0.2)
        mapping = {"force_scale": force_scale, "force_limit_n": 5.0, "passivity": passivity}
        master, t_engage = _engaged_master(server, mapping, passivity=passivity)

        def plan(t: float) -> np.ndarray:
            if t < t_in:
                s = 0.5 - 0.5 * math.cos(math.pi * t / t_in)
            elif t < t_in + t_hold:
                s = 1.0
            else:
                s = 0.5 + 0.5 * math.cos(math.pi * min(1.0, (t - t_in - t_hold) / t_in))
            return np.array([depth * s, 0.0, 0.0])

        hand = Hand(plan)
        t0 = time.monotonic()
        master.run(hand, 2 * t_in + t_hold + 0.5)
        t_end = time.monotonic()
        server.ok("DELETE", "/api/simulation/wall")
        rate = None
        if track is not None:
            rate = server.ok("GET", f"/api/estimations/{track['id']}").get("rate_hz")
            server.request("DELETE", f"/api/estimations/{track['id']}")
        wall = SpringWall.make(wall_body["point_m"], wall_body["normal"], k_wall)
        forces = master.forces(t0, t_end)
        energy = np.array([m["passivity"]["energy_j"] for _, m in forces])
        guard = np.array([m["passivity"]["guard"] for _, m in forces])
        threshold = forces[0][1]["passivity"]["threshold_j"] if forces else 0.0
        st = np.array([s[1] for s in master.samples])
        sx = np.array([s[2] for s in master.samples])
        hold = (st >= t0 + t_in + 0.5) & (st <= t0 + t_in + t_hold)
        xh = sx[hold, 0]
        vh = np.diff(xh) / np.maximum(np.diff(st[hold]), 1e-4)
        errs, contact, rendered, informed = [], [], [], []
        for _, m in forces:
            _, f_true = truth.at(np.asarray(m["q_rad"]), np.zeros(3), wall)
            in_hold = t0 + t_in + 0.5 <= m["t"] <= t0 + t_in + t_hold
            if in_hold:
                errs.append(float(np.linalg.norm(np.asarray(m["force_n"]) / force_scale - f_true)))
                contact.append(float(np.linalg.norm(f_true)))
                rendered.append(np.asarray(m["force_n"], float) / force_scale)
                informed.append(bool(m["information"]["force"]))
        out[key] = {
            "vision": vision, "vision_rate_hz": rate,
            "rendered_in_contact_n": np.mean(rendered, axis=0).tolist() if rendered else None,
            "information_fraction_in_contact": float(np.mean(informed)) if informed else None,
            "energy_min_j": float(energy.min()) if energy.size else None, "threshold_j": threshold,
            "master_energy_min_j": master.po.minimum, "master_dissipated_j": master.po.dissipated,
            "periods_below_threshold": int(np.sum(energy < -threshold)),
            "guard_min": float(guard.min()) if guard.size else None,
            "handle_p2p_in_contact_m": float(np.ptp(xh)) if xh.size else None,
            "handle_speed_sd_in_contact_m_s": float(np.std(vh)) if vh.size else None,
            "true_force_in_contact_n": float(np.mean(contact)) if contact else None,
            "rendered_error_mean_n": float(np.mean(errs)) if errs else None,
            "information_fraction": float(np.mean([m["information"]["force"] for _, m in forces])) if forces else None,
            "rtt": rtt_figures(master, t0, t_end), "link": link_figures(master)}
        master.send({"type": "release"})
        master.close()
        r = out[key]
        log(f"wall ({key}): energy min {r['energy_min_j']:.2e} J, handle p2p in contact "
            f"{r['handle_p2p_in_contact_m'] * 1e3:.3f} mm, contact {r['true_force_in_contact_n']:.3f} N, "
            f"rendered error {r['rendered_error_mean_n'] * 1e3:.1f} mN")
    out["wall"] = {"gap_m": gap, "depth_m": depth, "stiffness_n_m": k_wall, "force_scale": force_scale}
    server.request("DELETE", "/api/tare-map")
    return out


def _survey_tare_map(server: ServeProcess, quick: bool) -> dict[str, Any]:
    """``trirod tare-map survey``'s procedure about the home pose (the robot unloaded, no wall):
    3^3 poses over +-6 deg (quick: 2^3), the map then the server's."""
    from app.cli.record import ApiClient
    from app.cli.tare_map import grid_about, survey

    api = ApiClient(server.url, None)
    t0 = time.monotonic()
    points = survey(api, grid_about(api, 6.0, 2 if quick else 3))
    kept = api.call("PUT", "/api/tare-map", json={"points": points, "source": "bench teleop"}).json()
    _home(server)
    return {"poses": len(points), "survey_s": time.monotonic() - t0, "map": kept}


def case_silent(server: ServeProcess, truth: Truth, quick: bool) -> dict[str, Any]:
    _home(server)
    master, _ = _engaged_master(server)

    def plan(t: float) -> np.ndarray:
        return np.array([0.008 * math.sin(2 * math.pi * 0.5 * t), 0.0, 0.0])

    master.run(rigid(plan), 1.5)
    t_last = master.samples[-1][1]
    time.sleep(1.0)  # silent, the socket open
    t_back = time.monotonic()
    master.run(rigid(lambda t: plan(1.5 + t)), 0.5)
    forces = master.forces(t_last - 0.2, t_back)
    ts = np.array([m["t"] for _, m in forces])
    qs = np.array([m["q_rad"] for _, m in forces])
    moved = np.flatnonzero(np.max(np.abs(np.diff(qs, axis=0)), axis=1) > 1e-9)
    t_stop = ts[moved[-1] + 1] if moved.size else t_last
    silent = [m["t"] for _, m in forces if m["state"] == "silent"]
    zero = [m["t"] for _, m in forces if m["state"] == "silent" and max(abs(v) for v in m["force_n"]) == 0.0
            and m["fade"] == 0.0]
    after = master.forces(t_back, time.monotonic())
    targets = [np.asarray(m["target_m"]) for _, m in after if m["target_m"] is not None]
    jump = float(np.max(np.linalg.norm(np.diff(np.array(targets), axis=0), axis=1))) if len(targets) > 1 else None
    out = {"robot_holds_after_s": float(t_stop - t_last), "silent_declared_after_s": (silent[0] - t_last) if silent else None,
           "force_zero_after_s": (zero[0] - t_last) if zero else None,
           "largest_target_step_after_resuming_m": jump, "state_when_back": after[-1][1]["state"] if after else None}
    master.send({"type": "release"})
    master.close()
    log(f"silent: robot holds {out['robot_holds_after_s'] * 1e3:.0f} ms after the last sample, silent declared "
        f"{(out['silent_declared_after_s'] or math.nan) * 1e3:.0f} ms, force zero {(out['force_zero_after_s'] or math.nan) * 1e3:.0f} ms")
    return out


def case_disconnect(server: ServeProcess, truth: Truth, quick: bool) -> dict[str, Any]:
    _home(server)
    master, _ = _engaged_master(server)
    watcher = _StateWatcher(server)

    def plan(t: float) -> np.ndarray:
        return np.array([0.008 * math.sin(2 * math.pi * 0.5 * t), 0.0, 0.0])

    master.run(rigid(plan), 1.5)
    t_last = master.samples[-1][1]
    master.ws.socket.shutdown(socket.SHUT_RDWR)  # the link drops (no close handshake)
    master.close()
    time.sleep(1.0)
    watcher.stop()
    states = [(t, s) for t, s in watcher.states if t >= t_last - 0.2]
    ts = np.array([t for t, _ in states])
    qs = np.array([s["joints"]["setpoint_rad"] for _, s in states])
    moved = np.flatnonzero(np.max(np.abs(np.diff(qs, axis=0)), axis=1) > 1e-9)
    t_stop = ts[moved[-1] + 1] if moved.size else t_last
    released = [t for t, s in states if s.get("teleop") and s["teleop"]["holder"] is None]
    out = {"robot_holds_after_s": float(t_stop - t_last),
           "control_released_after_s": (released[0] - t_last) if released else None}
    log(f"disconnect: setpoint still {out['robot_holds_after_s'] * 1e3:.0f} ms after the last sample, control "
        f"released {(out['control_released_after_s'] or math.nan) * 1e3:.0f} ms")
    return out


def force_stream_baseline(server: ServeProcess, seconds: float) -> dict[str, Any]:
    """``WS /api/force/ws``: servo read to receipt (no inverse kinematics, nothing sent back)."""
    from websockets.sync.client import connect

    lat = []
    with connect(f"{server.ws_base}/api/force/ws", max_size=2**22, compression=None) as ws:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                raw = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            lat.append(time.monotonic() - json.loads(raw)["t"])
    return {"n": len(lat), "p50_s": _pct(lat, 50), "p95_s": _pct(lat, 95)}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _servo_calibration(seed: int, quick: bool, where: Path) -> tuple[Path | None, float]:
    t0 = time.perf_counter()
    path = where / "servos.json"
    cmd = [sys.executable, "-m", "app.cli", "calibrate", "servos", "-o", str(path), "--twin-seed", str(seed)]
    if quick:
        cmd.append("--quick")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    if r.returncode != 0:
        log(f"servo calibration failed ({r.stderr.strip()[-300:]}): the datasheet's constants are used")
        return None, time.perf_counter() - t0
    return path, time.perf_counter() - t0


def run(args) -> dict[str, Any]:
    quick = bool(getattr(args, "quick", False))
    seed = int(getattr(args, "seed", 0))
    cases = tuple(getattr(args, "case", None) or CASES)
    t_start = time.perf_counter()
    result: dict[str, Any] = {"benchmark": "teleop", "quick": quick, "seed": seed, "machine": machine_info(),
                              "load_average_start": _load(), "targets": TARGETS,
                              "note": "the machine is shared: load averages at the start and the end"}
    work = Path(tempfile.mkdtemp(prefix="trirod-bench-teleop-cal-"))
    try:
        cal, cal_s = _servo_calibration(seed, quick, work)
        result["servo_calibration_s"] = cal_s
        log(f"servos calibrated in {cal_s:.0f} s" if cal else "servos not calibrated")
        server = start_server(seed=seed, servo_calibration=cal)
        try:
            truth = Truth(seed)
            result["force_stream_baseline"] = force_stream_baseline(server, 3.0)
            for name in cases:
                log(f"case {name}")
                result[name] = globals()[f"case_{name}"](server, truth, quick)
        finally:
            server.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result["load_average_end"] = _load()
    result["time_s"] = time.perf_counter() - t_start
    result["verdict"] = _verdict(result)
    return result


def _verdict(r: dict[str, Any]) -> dict[str, Any]:
    """Each target against what was measured (None where its case did not run)."""
    v: dict[str, Any] = {}
    if "sinusoid" in r:
        for kind in ("aligned", "raw"):
            p95 = max(r["sinusoid"][a]["tracking"][f"{kind}_p95_m"] for a in "xyz")
            v[f"tracking_p95_{kind}_m"] = {"value": p95, "target": TARGETS["tracking_p95_m"],
                                           "met": p95 <= TARGETS["tracking_p95_m"]}
        rtt = max(r["sinusoid"][a]["rtt"]["p95_s"] for a in "xyz")
        v["rtt_p95_s"] = {"value": rtt, "target": TARGETS["rtt_p95_s"], "met": rtt <= TARGETS["rtt_p95_s"]}
    if "hung_load" in r:
        w = r["hung_load"]["with_vision"]
        e = w["mean_error_settled_n"]
        v["force_mean_error_settled_n"] = {"value": e, "target": TARGETS["force_mean_error_n"],
                                           "met": e is not None and e <= TARGETS["force_mean_error_n"],
                                           "settled_after_s": w["settle_s"]}
        e = w["mean_error_n"]
        v["force_mean_error_every_period_n"] = {"value": e, "target": TARGETS["force_mean_error_n"],
                                                "met": e is not None and e <= TARGETS["force_mean_error_n"]}
    if "wall" in r:
        w = r["wall"]["passivity_on"]
        v["passivity_never_below_threshold"] = {"value": w["energy_min_j"], "target": -w["threshold_j"],
                                                "met": w["periods_below_threshold"] == 0}
        v["wall_handle_p2p_in_contact_m"] = {"value": w["handle_p2p_in_contact_m"],
                                             "without_passivity": r["wall"]["passivity_off"]["handle_p2p_in_contact_m"]}
        wv = r["wall"].get("vision_passivity_on")
        if wv is not None:  # the contact felt: untared vision at the present joints, fused
            v["wall_with_vision"] = {
                "energy_min_j": wv["energy_min_j"], "periods_below_threshold": wv["periods_below_threshold"],
                "met": wv["periods_below_threshold"] == 0,
                "handle_p2p_in_contact_m": wv["handle_p2p_in_contact_m"],
                "true_force_in_contact_n": wv["true_force_in_contact_n"],
                "rendered_in_contact_n": wv["rendered_in_contact_n"],
                "rendered_error_mean_n": wv["rendered_error_mean_n"],
                "information_fraction_in_contact": wv["information_fraction_in_contact"],
                "without_passivity_handle_p2p_m": r["wall"]["vision_passivity_off"]["handle_p2p_in_contact_m"]}
    holds = [r[c]["robot_holds_after_s"] for c in ("silent", "disconnect") if c in r]
    if holds:
        v["hold_s"] = {"value": max(holds), "target": TARGETS["hold_s"], "met": max(holds) <= TARGETS["hold_s"]}
    return v
