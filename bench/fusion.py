"""``trirod bench fusion``: force from the servo currents, from vision, and fused, on the twin.

The simulated robot of :func:`hardware.make_simulated_robot` (the twin's mismatched rods on
realistic servo units, :mod:`model.servo`) runs on a virtual clock at the control rate
(100 Hz) through the real driver stack; the twin's cameras (:func:`model.imaging.twin.twin_images`,
full resolution) take frames at ``CAMERA_HZ`` whose force estimates (``geom-lm``, nominal
model and cameras) reach the filter ``LATENCY_S`` after their capture, some frames dropped.
The servos are calibrated first (``trirod calibrate servos``' procedure on the same robot).

Cases (each source scored at every control tick of the case's window against the true force:
``currents`` the force from that reading's currents alone, ``vision`` the latest reliable
vision estimate that has arrived, ``fused`` the filter's estimate; also ``vision_filtered``,
the same filter without the currents, to show what the currents add):

- ``loads_fz`` / ``loads_3d``: the paper's load protocol (design.md section 8): five
  configurations with joints in [15, 35] deg, the joints estimated on an unloaded frame (the
  tare), then 3 to 6 hanging masses of 9.2 to 64.5 g, each held 1.5 s; scored over the
  last 0.5 s of each hold; vision fz alone (the paper) or 3-D, tared;
- ``trajectory_fz`` / ``trajectory_3d``: the joints move all the time (a 6 deg loop around
  (25, 25, 25) deg); a 50 g mass (fz scored) or an oblique pull (3-D scored) is hung at 2 s
  while moving; vision untared (no unloaded frame exists at a moving pose) and 3-D in both;
- ``occlusion``: ``trajectory_fz`` again with camera 0's rods hidden for 2 s (its estimates
  are flagged unreliable); the fused error in that window against the same window unoccluded.

Stream: the publisher behind a loopback WebSocket at 100 Hz on the simulated robot in real
time, received by ``docs/force_stream_client.py`` in its own process: rate and latency from
the servo read to the message and to the client's receipt.

Case ``dashboard`` (issue 23): ``trirod serve`` as ``make serve`` runs it (simulated robot,
no servo calibration, the twin's cameras) in a subprocess; a seeded random sequence of
moves (the whole joint box, refused goals skipped), rests and load changes goes through the
REST API while an untared force tracking run feeds vision into the filter (stopped for a
while in the middle: no vision), and every message of ``WS /api/force/ws`` is scored
against the load in effect at its reading: the fraction whose 2-sigma band covers the true
force (each component), the fraction that says it measures the force, and what the vision
estimates' own errors were.
"""

from __future__ import annotations

import json
import math
import os
import queue
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.common import machine_info, summary
from hardware.virtual_clock import VirtualClock
from model import DEFAULT_CONFIG
from model.estimation import estimate_force, estimate_joints
from model.fusion import ForcePublisher, FusionOptions
from model.imaging.twin import twin_equilibrium, twin_images

G = 9.81
MASSES_G = (9.2, 15.0, 20.0, 30.0, 40.0, 50.0, 64.5)
CAMERA_HZ = 5.0
LATENCY_S = 0.25
"""Capture to the estimate reaching the filter [s] (the tared 3-D estimate takes ~0.2 s here)."""
DROP_RATE = 0.1
DT = 0.01
HOLD_S = 1.5
"""Each mass hangs this long; the last 0.5 s are scored (a settled estimate, as the paper's)."""
CHI2_3_99 = 11.34
ROOT = Path(__file__).resolve().parents[1]
CASES = ("protocol", "dashboard")
"""``protocol``: the paper's loads, the trajectories, occlusion and the stream (in process, a
virtual clock); ``dashboard``: the fused band against the truth through ``trirod serve``."""


@dataclass
class Variant:
    """One publisher and how its vision estimates are made."""

    name: str
    publisher: ForcePublisher
    z_only: bool
    occluded: bool = False
    pending: list = field(default_factory=list)
    """(arrival time, capture time, ForceEstimate)."""
    vision_latest: Any = None
    rows: list = field(default_factory=list)


class Run:
    """The robot, the twin's cameras and the publishers, advanced tick by tick."""

    def __init__(self, robot, clock: VirtualClock, calibration, variants: dict[str, tuple[bool, bool, bool]], *,
                 seed: int, log) -> None:
        self.robot, self.clock, self.log = robot, clock, log
        self.world = robot.simulator
        self.twin = self.world.twin
        self.cams = list(self.twin.nominal_cameras)
        self.variants = {}
        for name, (z_only, use_currents, occluded) in variants.items():
            pub = ForcePublisher(DEFAULT_CONFIG, calibration, options=FusionOptions(use_currents=use_currents))
            self.variants[name] = Variant(name, pub, z_only, occluded)
        self.rng = np.random.default_rng([seed, 0xF05])
        self.reference = None
        self.est_times: list[float] = []
        self.frames = 0
        self.dropped = 0
        self.occlude_window: tuple[float, float] | None = None
        self.tick()

    @property
    def t(self) -> float:
        return self.clock.t

    def tick(self, goal=None, score: str | None = None) -> None:
        self.clock.t += DT
        if goal is not None:
            self.robot.set_goal(goal)
        for v in self.variants.values():
            while v.pending and v.pending[0][0] <= self.t + 1e-9:
                _, t_cap, est = v.pending.pop(0)
                v.publisher.add_vision(est, t_cap)
                if est.reliable and est.converged:
                    v.vision_latest = est
        st = self.robot.read_state().joints
        self.state = st
        f_true = self.world.force.copy()
        for v in self.variants.values():
            msg = v.publisher.update(st.timestamp, st.q, st.velocity, st.current, st.temperature)
            if score is not None:
                vis = None if v.vision_latest is None else np.asarray(v.vision_latest.force)
                cur = None if msg.currents is None else msg.currents.force
                v.rows.append((score, self.t, f_true, msg.fused.force, msg.fused.covariance, cur, vis))

    def hold(self, seconds: float, score: str | None = None) -> None:
        for _ in range(int(round(seconds / DT))):
            self.tick(score=score)

    def move(self, target, speed: float = math.radians(20.0), score: str | None = None) -> None:
        start = self.state.q.copy()
        n = max(1, int(math.ceil(float(np.max(np.abs(target - start))) / (speed * DT))))
        for k in range(1, n + 1):
            self.tick(start + (target - start) * k / n, score=score)
        self.hold(0.3, score=score)

    def capture(self, *, tare: bool, reference_only: bool = False) -> None:
        """Frames now; each variant's estimate arrives after the latency (some frames dropped)."""
        if not reference_only and self.rng.random() < DROP_RATE:
            self.dropped += 1
            return
        q_true = np.clip(self.world.true_q(), self.twin.config.joint_min, self.twin.config.joint_max)
        f_true = self.world.force.copy()
        eq = twin_equilibrium(self.twin, q_true, f_true)
        images = twin_images(self.twin, q_true, f_true, rng=int(self.rng.integers(1 << 31)), equilibrium=eq)
        self.frames += 1
        q_servo = self.state.q.copy()
        t_cap = self.t
        if reference_only:
            self.reference = estimate_joints(images, self.cams, DEFAULT_CONFIG, q0=q_servo)
            return
        occluded_now = self.occlude_window is not None and self.occlude_window[0] <= t_cap < self.occlude_window[1]
        masked = _occlude(images, self.twin.cameras[0], eq) if occluded_now else None
        cache: dict[tuple[bool, bool], Any] = {}
        for v in self.variants.values():
            ims = masked if (v.occluded and masked is not None) else images
            key = (v.z_only, ims is masked)
            if key not in cache:
                t0 = time.perf_counter()
                ref = self.reference if tare else None
                cache[key] = estimate_force(ims, self.cams, DEFAULT_CONFIG, ref.q if ref is not None else q_servo,
                                            z_only=v.z_only, reference=ref)
                self.est_times.append(time.perf_counter() - t0)
            v.pending.append((t_cap + LATENCY_S, t_cap, cache[key]))


def _occlude(images, camera, eq) -> list[np.ndarray]:
    """Camera 0's image with its three rods hidden (painted over with the background)."""
    img = images[0].copy()
    pts = camera.project(np.asarray(eq.rod_points).reshape(-1, 3)).reshape(3, -1, 2)
    mask = np.zeros(img.shape, np.uint8)
    for r in range(3):
        n = pts.shape[1]
        cv2.polylines(mask, [np.round(pts[r, int(0.05 * n):int(0.95 * n)]).astype(np.int32)], False, 255, thickness=40)
    img[mask > 0] = int(np.median(img))
    return [img, *images[1:]]


def _stats(err: np.ndarray) -> dict[str, float]:
    a = np.abs(np.asarray(err, float))
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"mean_n": math.nan, "max_n": math.nan, "n": 0}
    return {"mean_n": float(a.mean()), "max_n": float(a.max()), "n": int(a.size)}


def _score(v: Variant, label: str, kind: str, window: tuple[float, float] | None = None) -> dict[str, Any]:
    rows = [r for r in v.rows if r[0] == label and (window is None or window[0] <= r[1] < window[1])]
    out: dict[str, Any] = {}
    for src, col in (("currents", 5), ("vision", 6), ("fused", 3)):
        errs = []
        for r in rows:
            est = r[col]
            if est is None:
                continue
            d = np.asarray(est) - r[2]
            errs.append(abs(d[2]) if kind == "fz" else float(np.linalg.norm(d)))
        out[src] = _stats(np.asarray(errs))
    nees = [float((r[3] - r[2]) @ np.linalg.solve(r[4], r[3] - r[2])) for r in rows]
    out["fused_nees_mean"] = float(np.mean(nees)) if nees else math.nan
    out["fused_in_99pct_ellipsoid"] = float(np.mean(np.asarray(nees) < CHI2_3_99)) if nees else math.nan
    return out


def _loads(run: Run, n_cfg: int, rng, log) -> None:
    for ci in range(n_cfg):
        qc = np.radians(rng.uniform(15.0, 35.0, 3))
        run.world.set_load((0.0, 0.0, 0.0))
        run.move(qc)
        run.capture(tare=True, reference_only=True)  # the unloaded frame: the tare
        run.hold(0.2)
        run.capture(tare=True)  # an unloaded estimate (zero force)
        run.hold(0.3)
        n_m = 2 if n_cfg <= 2 else int(rng.integers(3, 7))
        masses = sorted(float(m) for m in rng.choice(MASSES_G, n_m, replace=False))
        for mass in masses:
            run.world.set_load((0.0, 0.0, -mass * 1e-3 * G))
            hold = HOLD_S
            for k in range(int(round(hold / DT))):
                if k % int(round(1 / (CAMERA_HZ * DT))) == 5:
                    run.capture(tare=True)
                run.tick(score="loads" if k * DT >= hold - 0.5 else None)
        log(f"  loads: configuration {ci + 1}/{n_cfg} at {np.degrees(qc).round(1).tolist()} deg, masses {masses} g")
    run.world.set_load((0.0, 0.0, 0.0))


def _trajectory(run: Run, duration: float, load: tuple[float, float, float], label: str, log) -> float:
    """Move along a loop; hang ``load`` at 2 s. Returns the loop's start time."""
    q0 = np.radians([25.0, 25.0, 25.0])
    amp = np.radians(6.0)
    phase = np.array([0.0, 2.1, 4.2])
    run.world.set_load((0.0, 0.0, 0.0))
    run.move(q0 + amp * np.sin(phase))
    t0 = run.t
    if run.occlude_window is not None:  # given relative to the loop's start
        run.occlude_window = (t0 + run.occlude_window[0], t0 + run.occlude_window[1])
    period = int(round(1 / (CAMERA_HZ * DT)))
    for k in range(int(round(duration / DT))):
        s = k * DT
        if abs(s - 2.0) < DT / 2:
            run.world.set_load(load)
        if k % period == 0:
            run.capture(tare=False)
        run.tick(q0 + amp * np.sin(2 * math.pi * s / 3.0 + phase), score=label if s >= 0.5 else None)
    log(f"  {label}: {duration:.0f} s")
    return t0


def _case(run: Run, label: str, kind: str, names: tuple[str, str], window=None) -> dict[str, Any]:
    fused, vision_only = run.variants[names[0]], run.variants[names[1]]
    out = _score(fused, label, kind, window)
    out["vision_filtered"] = _score(vision_only, label, kind, window)["fused"]
    return out


# ------------------------------------------------------------------------------ the stream
def measure_stream(seconds: float, log) -> dict[str, Any]:
    """Publisher at 100 Hz on the simulated robot (real time) behind a loopback WebSocket,
    received by docs/force_stream_client.py in its own process."""
    from websockets.sync.server import serve

    from hardware import make_simulated_robot

    robot = make_simulated_robot(cameras=False, safe_region=None)
    pub = ForcePublisher(DEFAULT_CONFIG)
    clients: list[queue.Queue] = []
    lock = threading.Lock()

    def handler(ws) -> None:
        q: queue.Queue = queue.Queue(maxsize=256)
        with lock:
            clients.append(q)
        try:
            while True:
                text = q.get()
                if text is None:
                    return
                ws.send(text)
        except Exception:  # noqa: BLE001 - the client went away
            return
        finally:
            with lock:
                clients.remove(q)

    server = serve(handler, "127.0.0.1", 0, compression=None)
    port = server.socket.getsockname()[1]
    threading.Thread(target=server.serve_forever, daemon=True).start()
    client = subprocess.Popen([sys.executable, str(ROOT / "docs" / "force_stream_client.py"),
                               f"ws://127.0.0.1:{port}/api/force/ws", "--duration", str(seconds - 1.0),
                               "--quiet", "--json", "--clock", "monotonic"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    build_ms, read_to_msg_ms, periods = [], [], []
    t_end = time.monotonic() + seconds
    t_next = time.monotonic()
    sent = 0
    try:
        while time.monotonic() < t_end:
            t_next += DT
            st = robot.read_state().joints
            t0 = time.perf_counter()
            msg = pub.update(st.timestamp, st.q, st.velocity, st.current, st.temperature,
                             wall_time=time.time() - (time.monotonic() - st.timestamp))
            text = msg.to_json()
            build_ms.append(1e3 * (time.perf_counter() - t0))
            read_to_msg_ms.append(1e3 * (time.monotonic() - st.timestamp))
            with lock:
                for q in clients:
                    try:
                        q.put_nowait(text)
                    except queue.Full:
                        pass
            sent += 1
            periods.append(time.monotonic())
            wait = t_next - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif wait < -5 * DT:  # far behind (the machine stalled): start the schedule again
                t_next = time.monotonic()
        out, err = client.communicate(timeout=15)
    finally:
        if client.poll() is None:
            client.kill()
        with lock:
            for q in clients:
                q.put(None)
        server.shutdown()
        robot.close()
    try:
        received = json.loads(out.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        received = {"error": err.strip()[-500:]}
    rate = (len(periods) - 1) / (periods[-1] - periods[0]) if len(periods) > 1 else 0.0
    res = {"stream_rate_hz": received.get("rate_hz", 0.0), "publish_rate_hz": rate, "messages_sent": sent,
           "client": received, "message_bytes": len(text),
           "latency_read_to_message_ms": _ms(read_to_msg_ms), "publisher_update_ms": _ms(build_ms),
           "latency_read_to_client_ms": received.get("latency_ms")}
    log(f"  stream: {res['stream_rate_hz']:.1f} Hz received, read->message p95 "
        f"{res['latency_read_to_message_ms']['p95']:.2f} ms, read->client p95 "
        f"{(res['latency_read_to_client_ms'] or {}).get('p95', math.nan):.2f} ms")
    return res


def _ms(xs: list[float]) -> dict[str, float]:
    s = summary([x / 1e3 for x in xs])
    return {"median": 1e3 * s["median_s"], "p95": 1e3 * s["p95_s"], "max": 1e3 * s["max_s"], "n": s["n"]}


# ------------------------------------------------------------------------ the dashboard's band
def measure_dashboard(seconds: float, seed: int, log) -> dict[str, Any]:
    """The fused 2-sigma band against the true force through ``trirod serve`` (see the module)."""
    from websockets.sync.client import connect

    from bench.dashboard import start_server

    rng = np.random.default_rng([seed, 23])
    server = start_server(int(os.environ.get("TRIROD_BENCH_PORT", "0")) or None)  # default: any free port
    msgs: list[tuple[float, dict]] = []
    stop = threading.Event()

    def reader() -> None:
        with connect(f"ws://127.0.0.1:{server.port}/api/force/ws?rate_hz=100", compression=None) as ws:
            while not stop.is_set():
                try:
                    text = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                msgs.append((time.time(), json.loads(text)))

    loads: list[tuple[float, float, np.ndarray]] = []  # (request sent, answered, force) [Unix s]
    moves = refused = 0
    try:
        _, sim = server.request("GET", "/api/simulation")
        loads.append((0.0, 0.0, np.asarray(sim["force_n"], float)))
        thread = threading.Thread(target=reader, daemon=True)
        thread.start()

        def track(tare: bool) -> str:
            code, run_ = server.request("POST", "/api/estimations",
                                  {"kind": "force", "options": {"track": True, "tare": tare, "duration_s": 3600}})
            if code != 201:
                raise RuntimeError(f"a force tracking run was refused ({code}): {run_}")
            return run_["id"]

        def set_load(f) -> None:
            t0 = time.time()
            code, body = server.request("PUT", "/api/simulation/load", {"force_n": [float(v) for v in f]})
            if code == 200:
                loads.append((t0, time.time(), np.asarray(body["force_n"], float)))

        def random_load() -> np.ndarray:
            mass = float(rng.choice([0.0, 0.0092, 0.02, 0.03, 0.05, 0.0645]))
            return np.array([rng.normal(0, 0.05), rng.normal(0, 0.05), -G * mass])

        def wait_run(run_id_: str) -> dict:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                _, r = server.request("GET", f"/api/estimations/{run_id_}")
                if r["status"] in ("done", "failed", "cancelled", "interrupted"):
                    return r
                time.sleep(0.2)
            raise RuntimeError(f"run {run_id_} did not finish")

        # phase 1, untared: moves over the whole joint box, rests, loads; no vision for a while
        run_id = track(False)
        t_start = time.monotonic()
        untared_s = 0.7 * seconds
        blind = (0.45 * untared_s, 0.65 * untared_s)  # no tracking run: no vision
        tracking = True
        while time.monotonic() - t_start < untared_s:
            el = time.monotonic() - t_start
            if tracking and blind[0] <= el < blind[1]:
                server.request("DELETE", f"/api/estimations/{run_id}")
                tracking = False
            elif not tracking and el >= blind[1]:
                run_id, tracking = track(False), True
            event = rng.choice(["move", "rest", "load"], p=[0.45, 0.3, 0.25])
            if event == "move":
                for _ in range(5):
                    code, _ = server.request("PUT", "/api/joints",
                                       {"q_deg": [float(v) for v in rng.uniform(0.0, 90.0, 3)]})
                    moves += code == 200
                    refused += code != 200
                    if code == 200:
                        break
            elif event == "load":
                set_load(random_load())
            time.sleep(float(rng.uniform(1.5, 5.0)))
        server.request("DELETE", f"/api/estimations/{run_id}")
        # phase 2, tared (the paper's workflow): unloaded reference at a pose, then loads there
        t_tared = time.time()
        set_load((0.0, 0.0, 0.0))
        server.request("PUT", "/api/joints", {"q_deg": [float(v) for v in rng.uniform(15.0, 35.0, 3)]})
        moves += 1
        code, ref = server.request("POST", "/api/estimations",
                             {"kind": "joints", "options": {"set_reference": True}})
        ref = wait_run(ref["id"]) if code == 201 else ref
        if not (isinstance(ref, dict) and ref.get("status") == "done"):
            raise RuntimeError(f"the unloaded reference failed: {ref}")
        run_id = track(True)
        t_end = time.monotonic() + (seconds - untared_s)
        while time.monotonic() < t_end:  # the first phase's rests and loads (moves would leave the reference)
            time.sleep(float(rng.uniform(1.5, 5.0)))
            if rng.random() < 0.25 / 0.55:
                set_load(random_load())
        server.request("DELETE", f"/api/estimations/{run_id}")
    finally:
        stop.set()
        server.close()
    # score each message against the load in effect at its reading
    rows = []
    for _, m in msgs:
        tw = m["wall_time"]
        if tw is None:
            continue
        k = max(i for i, (a, _, _) in enumerate(loads) if a <= tw)
        if k > 0 and tw <= loads[k][1]:
            continue  # the load changed during this request: which one the reading saw is unknown
        rows.append((loads[k][2], m))
    f_true = np.array([r[0] for r in rows])
    fused = np.array([r[1]["fused"]["force_n"] for r in rows])
    sd = np.array([r[1]["fused"]["sd_n"] for r in rows])
    info = np.array([r[1]["information"]["force"] for r in rows])
    covered = np.all(np.abs(fused - f_true) <= 2.0 * sd, axis=1)
    err = np.linalg.norm(fused - f_true, axis=1)
    tared = np.array([r[1]["wall_time"] >= t_tared for r in rows])

    def phase(sel: np.ndarray) -> dict[str, Any]:
        inf = info & sel
        return {"messages": int(sel.sum()), "fused_2sd_coverage": float(covered[sel].mean()) if sel.any() else math.nan,
                "informative_fraction": float(info[sel].mean()) if sel.any() else math.nan,
                "fused_2sd_coverage_where_informative": float(covered[inf].mean()) if inf.any() else math.nan,
                "fused_error_where_informative_n": _stats(err[inf]) if inf.any() else None,
                "fused_sd_max_where_informative_median_n": float(np.median(sd[inf].max(axis=1))) if inf.any() else None}

    # the vision estimates themselves (each once), against the load at their capture
    seen, verr = set(), []
    for f, m in rows:
        v = m["vision"]
        if v is None or v["t_capture"] in seen:
            continue
        seen.add(v["t_capture"])
        verr.append((np.asarray(v["force_n"]) - f, np.asarray(v["sd_n"]), v["accepted"]))
    out = {
        "seconds": seconds, "messages": len(msgs), "scored": len(rows), "moves": moves, "moves_refused": refused,
        "load_changes": len(loads) - 1, "blind_window_s": list(blind),
        "fused_2sd_coverage": float(covered.mean()) if rows else math.nan,
        "informative_fraction": float(info.mean()) if rows else math.nan,
        "fused_2sd_coverage_where_informative": float(covered[info].mean()) if info.any() else math.nan,
        "fused_error_where_informative_n": _stats(err[info]) if info.any() else None,
        "fused_sd_max_where_informative_median_n": float(np.median(sd[info].max(axis=1))) if info.any() else None,
        "servo_model": rows[-1][1]["servo_model"] if rows else None,
        "untared_phase": phase(~tared), "tared_phase": phase(tared),
        "vision_estimates": len(verr),
        "vision_error_n": _stats([float(np.linalg.norm(e)) for e, _, _ in verr]),
        "vision_within_its_2sd": float(np.mean([np.all(np.abs(e) <= 2 * s_) for e, s_, _ in verr])) if verr else math.nan,
    }
    log(f"  dashboard: {out['scored']} messages scored, 2-sd coverage {out['fused_2sd_coverage']:.3f}, "
        f"informative {out['informative_fraction']:.3f}, {out['vision_estimates']} vision estimates, "
        f"{moves} moves ({refused} refused), {out['load_changes']} load changes")
    return out


# ------------------------------------------------------------------------------- the bench
def run(args) -> dict[str, Any]:
    quick = bool(getattr(args, "quick", False))
    seed = int(getattr(args, "seed", 0))
    cases = tuple(getattr(args, "case", None) or CASES)
    out: dict[str, Any] = {"benchmark": "fusion", "quick": quick, "seed": seed, "machine": machine_info()}
    if "protocol" in cases:
        out.update(run_protocol(args))
    if "dashboard" in cases:
        print("dashboard: the fused band through trirod serve", file=sys.stderr, flush=True)
        out["dashboard"] = measure_dashboard(60.0 if quick else 180.0, seed,
                                             lambda msg: print(msg, file=sys.stderr, flush=True))
    return out


def run_protocol(args) -> dict[str, Any]:
    from hardware import make_simulated_robot
    from hardware.servo_calibration import (
        CalibrationPlan,
        run_servo_calibration,
        simulated_hanger,
    )

    quick = bool(getattr(args, "quick", False))
    seed = int(getattr(args, "seed", 0))

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t_start = time.perf_counter()
    clock = VirtualClock(1000.0)
    robot = make_simulated_robot(DEFAULT_CONFIG, cameras=False, twin_seed=seed, clock=clock, safe_region=None)
    try:
        t0 = time.perf_counter()
        plan = CalibrationPlan(speeds=(math.radians(12.0),)) if quick else CalibrationPlan()
        cal = run_servo_calibration(robot, DEFAULT_CONFIG, plan, hang=simulated_hanger(
            robot, DEFAULT_CONFIG, settle=lambda: clock.sleep(0.2)), source="simulated", clock=clock, sleep=clock.sleep)
        truth = robot.simulator.simulator.servo_params
        cal_report = {"time_s": time.perf_counter() - t0,
                      "torque_constant_error_rel": [s.torque_constant / u.torque_constant - 1 for s, u in zip(cal.servos, truth)],
                      "coulomb_error_rel": [s.coulomb / u.coulomb - 1 for s, u in zip(cal.servos, truth)],
                      "friction_sd_nm": [s.friction_sd for s in cal.servos]}
        log(f"servos calibrated in {cal_report['time_s']:.1f} s: kt errors "
            f"{np.round(100 * np.asarray(cal_report['torque_constant_error_rel']), 1).tolist()} %")
        rng = np.random.default_rng([seed, 505])
        cases: dict[str, Any] = {}
        # --- the paper's load protocol --------------------------------------------------------
        run_l = Run(robot, clock, cal, {"fz": (True, True, False), "3d": (False, True, False),
                                        "fz_vision": (True, False, False), "3d_vision": (False, False, False)},
                    seed=seed, log=log)
        _loads(run_l, 2 if quick else 5, rng, log)
        cases["loads_fz"] = _case(run_l, "loads", "fz", ("fz", "fz_vision"))
        cases["loads_3d"] = _case(run_l, "loads", "3d", ("3d", "3d_vision"))
        # --- moving, with a load hung on the way; occlusion ----------------------------------------
        duration = 5.0 if quick else 7.0
        # untared, vision estimates the 3-D force even when fz is scored: an fz-only fit has
        # nowhere to put the model's static mismatch (its error is several times the 3-D one's)
        run_t = Run(robot, clock, cal, {"fz": (False, True, False), "fz_vision": (False, False, False),
                                        "fz_occ": (False, True, True), "fz_occ_vision": (False, False, True)},
                    seed=seed + 1, log=log)
        occ = (2.8, 4.8)  # s after the loop's start: camera 0's rods hidden
        run_t.occlude_window = occ
        t_loop = _trajectory(run_t, duration, (0.0, 0.0, -0.050 * G), "trajectory_fz", log)
        cases["trajectory_fz"] = _case(run_t, "trajectory_fz", "fz", ("fz", "fz_vision"))
        win = run_t.occlude_window
        occ_all = _case(run_t, "trajectory_fz", "fz", ("fz_occ", "fz_occ_vision"))
        occ_win = _score(run_t.variants["fz_occ"], "trajectory_fz", "fz", win)
        ref_win = _score(run_t.variants["fz"], "trajectory_fz", "fz", win)
        cases["occlusion"] = {
            **occ_all, "window_s": [win[0] - t_loop, win[1] - t_loop],
            "fused_in_window": occ_win["fused"], "fused_in_window_unoccluded": ref_win["fused"],
            "vision_in_window": occ_win["vision"],
            "ratio_mean": occ_win["fused"]["mean_n"] / ref_win["fused"]["mean_n"],
            "ratio_max": occ_win["fused"]["max_n"] / ref_win["fused"]["max_n"],
            "vision_rejected": run_t.variants["fz_occ"].publisher.fusion.counts["vision_rejected"]}
        run_3 = Run(robot, clock, cal, {"3d": (False, True, False), "3d_vision": (False, False, False)},
                    seed=seed + 2, log=log)
        _trajectory(run_3, duration, (0.12, -0.08, -0.25), "trajectory_3d", log)
        cases["trajectory_3d"] = _case(run_3, "trajectory_3d", "3d", ("3d", "3d_vision"))
        est_times = run_l.est_times + run_t.est_times + run_3.est_times
        frames = run_l.frames + run_t.frames + run_3.frames
        dropped = run_l.dropped + run_t.dropped + run_3.dropped
    finally:
        robot.close()
    stream = measure_stream(4.0 if quick else 8.0, log)
    scored = ("loads_fz", "loads_3d", "trajectory_fz", "trajectory_3d")
    per_source = {s: float(np.mean([cases[c][s]["mean_n"] for c in scored])) for s in ("currents", "vision", "fused")}
    best = {c: min(cases[c]["currents"]["mean_n"], cases[c]["vision"]["mean_n"]) for c in scored}
    no_worse = {c: cases[c]["fused"]["mean_n"] <= best[c] for c in scored}
    # at rest the fused estimate is the vision estimates' running mean: a tie with the latest
    # one, to a fraction of a per cent either way
    no_worse_1pct = {c: cases[c]["fused"]["mean_n"] <= 1.01 * best[c] for c in scored}
    summary_ = {
        "mean_of_case_means_n": per_source,
        "fused_no_worse_than_better_source_every_case": all(no_worse.values()),
        "fused_no_worse_per_case": no_worse,
        "fused_minus_better_source_mean_n": {c: cases[c]["fused"]["mean_n"] - best[c] for c in scored},
        "fused_within_1pct_of_better_source_every_case": all(no_worse_1pct.values()),
        "fused_better_than_both_on_average": per_source["fused"] < min(per_source["currents"], per_source["vision"]),
        "occlusion_ratio_mean": cases["occlusion"]["ratio_mean"],
        "occlusion_within_2x": cases["occlusion"]["ratio_mean"] <= 2.0 and cases["occlusion"]["ratio_max"] <= 2.0,
        "stream_rate_hz": stream["stream_rate_hz"],
        "latency_read_to_client_p95_ms": (stream["latency_read_to_client_ms"] or {}).get("p95"),
    }
    log(_table(cases, summary_))
    return {"benchmark": "fusion", "quick": quick, "seed": seed, "machine": machine_info(),
            "setup": {"camera_hz": CAMERA_HZ, "vision_latency_s": LATENCY_S, "frame_drop_rate": DROP_RATE,
                      "control_hz": 1 / DT, "frames_rendered": frames, "frames_dropped": dropped,
                      "vision_estimate_time_median_s": statistics.median(est_times) if est_times else None,
                      "servo_calibration": cal_report},
            "currents": {c: cases[c]["currents"] for c in cases}, "vision": {c: cases[c]["vision"] for c in cases},
            "fused": {c: cases[c]["fused"] for c in cases}, "cases": cases, "summary": summary_,
            "stream_rate_hz": stream["stream_rate_hz"], "stream": stream, "time_s": time.perf_counter() - t_start}


def _table(cases: dict, s: dict) -> str:
    lines = ["", ("case              currents mean/max [mN]   vision mean/max [mN]   fused mean/max [mN]   "
                  "vision-only filter   NEES")]
    for name, c in cases.items():
        def f(d):
            return f"{1e3 * d['mean_n']:7.1f} / {1e3 * d['max_n']:7.1f}"
        lines.append(f"  {name:16s} {f(c['currents'])}      {f(c['vision'])}      {f(c['fused'])}     "
                     f"{1e3 * c['vision_filtered']['mean_n']:7.1f}      {c['fused_nees_mean']:5.2f}")
    lines.append(f"fused no worse than the better source in every case: {s['fused_no_worse_than_better_source_every_case']}; "
                 f"better than both on average: {s['fused_better_than_both_on_average']}; occlusion ratio "
                 f"{s['occlusion_ratio_mean']:.2f}; stream {s['stream_rate_hz']:.1f} Hz, read->client p95 "
                 f"{s['latency_read_to_client_p95_ms']} ms")
    return "\n".join(lines)
