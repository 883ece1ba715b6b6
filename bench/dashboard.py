"""``trirod bench dashboard``: latency and rates of the live dashboard, measured for real.

Starts ``trirod serve`` (simulated robot) as a subprocess on a free loopback port, then:

1. joint command to updated rods in the browser: headless Chromium (Debian's, through
   Playwright) shows the dashboard; for each sample the page sends ``PUT /api/joints``
   and :file:`bench/browser_probe.js` times, on the browser's clock, the arrival of the
   first rod update in the 3-D view and the animation frame that draws it (target p95
   <= 100 ms);
2. scene update rate while jogging: the page sends a new goal every 40 ms for a few
   seconds, sweeping q1 between 2 and 14 deg and back each second (a finger on a slider),
   counting rod updates per second in the 3-D view (target >= 30 Hz);
3. ``GET /api/state`` throughput: 20 client threads with keep-alive connections for a few
   seconds while a tracking run (joint estimation repeated on live frames) is live
   (target >= 500 requests/s);
4. as a tablet user meets them, on the page with touch events: vertical swipes that start on
   the joint sliders (the robot must not move: 0 moves), the button-to-result time of
   "Set unloaded reference" and of a tared "Estimate force" (target <= 1 s), tracking
   estimates per second shown by the page with "track" on, tared 3-D forces and joints
   (target >= 10 each), and how old the camera previews are when the page shows them while
   jogging (target <= 0.3 s).

Also, for the reader: the command -> rods path without the browser (a loopback WebSocket
client of the proxy). The rods follow the servos' *measured* joints, so every figure
includes the (simulated) servo's response, about 13 ms to its first encoder count.

``TRIROD_BENCH_RENDER`` (JSON, e.g. ``{"capFps": 0, "tailFps": 0}``) sets the options of the 3-D
view's rendering levers (``window.__trirodRender``, :file:`static/viser_render.js`) to measure
them one by one; ``TRIROD_BENCH_SERVE_ARGS`` adds arguments to ``trirod serve``.

Bounded: at most 40 latency samples, a few seconds per rate, a 3-minute start-up limit.
Loopback addresses only.
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from .common import machine_info, summary
from .serve import HOST, ServeProcess
from .serve import request as _request

PROBE_JS = Path(__file__).resolve().parent / "browser_probe.js"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
TARGETS = {"command_to_rods_p95_s": 0.100, "scene_rate_hz": 30.0, "state_requests_per_s": 500.0,
           "scroll_swipe_moves": 0, "button_to_result_s": 1.0, "tracking_estimates_per_s": 10.0,
           "preview_age_p95_s": 0.300}


def start_server(port: int | None = None) -> ServeProcess:
    """The dashboard benchmarks' server: the simulated robot with 0.3 N hanging, plus
    ``TRIROD_BENCH_SERVE_ARGS``."""
    return ServeProcess(["--sim-force", "0", "0", "-0.3", *os.environ.get("TRIROD_BENCH_SERVE_ARGS", "").split()],
                        port=port)


# --- in the browser -------------------------------------------------------------------------
_LATENCY_JS = """
async ([q, timeoutMs]) => {
  const p = window.__trirodProbe;
  const now = () => performance.timeOrigin + performance.now();
  const t0 = now();
  const r = await fetch('/api/joints', {method: 'PUT', headers: {'Content-Type': 'application/json'},
                                        body: JSON.stringify({q_deg: q})});
  const tReply = now();
  if (!r.ok) return {error: (await r.text())};
  while (now() - t0 < timeoutMs) {
    const rec = p.rods.find((x) => x.t_msg > t0);
    if (rec && rec.t_frame !== null) return {msg: rec.t_msg - t0, frame: rec.t_frame - t0, reply: tReply - t0};
    await new Promise((res) => setTimeout(res, 1));
  }
  return {error: 'no rod update within ' + timeoutMs + ' ms'};
}
"""

_IDLE_JS = """
async (quietMs) => {
  const p = window.__trirodProbe;
  const now = () => performance.timeOrigin + performance.now();
  const t0 = now();
  while (now() - t0 < 10000) {
    const last = p.rods.length ? p.rods[p.rods.length - 1].t_msg : 0;
    if (now() - last > quietMs) return true;
    await new Promise((res) => setTimeout(res, 20));
  }
  return false;
}
"""

_JOG_JS = """
async ([durationMs, periodMs, lo, hi]) => {
  const p = window.__trirodProbe;
  const now = () => performance.timeOrigin + performance.now();
  const t0 = now();
  const f0 = p.frames, d0 = p.drawn;
  let k = 0, refused = 0;
  while (now() - t0 < durationMs) {
    const phase = ((now() - t0) / 1000) % 1;                   // a 1 s back-and-forth sweep (a finger)
    const q1 = lo + (hi - lo) * (phase < 0.5 ? 2 * phase : 2 - 2 * phase);
    const r = await fetch('/api/joints', {method: 'PUT', headers: {'Content-Type': 'application/json'},
                                          body: JSON.stringify({q_deg: [q1, 5, 5]})});
    if (!r.ok) refused += 1;
    k += 1;
    const wait = t0 + k * periodMs - now();
    if (wait > 0) await new Promise((res) => setTimeout(res, wait));
  }
  const t1 = now();
  const inWindow = p.rods.filter((x) => x.t_msg >= t0 + 300 && x.t_msg <= t1).map((x) => x.t_msg);
  const gaps = [];
  for (let i = 1; i < inWindow.length; i++) gaps.push(inWindow[i] - inWindow[i - 1]);
  return {commands: k, refused, updates: inWindow.length, window_ms: t1 - t0 - 300,
          frames: p.frames - f0, drawn: p.drawn - d0, duration_ms: t1 - t0, gaps};
}
"""


def launch_tablet(playwright, profile: str):
    """The bench's tablet: Debian's Chromium, headless, touch events, a 1180 x 820 landscape
    viewport, in the persistent profile folder ``profile``."""
    return playwright.chromium.launch_persistent_context(
        profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS, has_touch=True,
        viewport={"width": 1180, "height": 820},
    )


def _browser_measurements(url: str, port: int, *, samples: int, jog_s: float) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="trirod-bench-chromium-")
    out: dict[str, Any] = {}
    try:
        with sync_playwright() as p:
            ctx = launch_tablet(p, profile)
            try:
                render = os.environ.get("TRIROD_BENCH_RENDER")
                if render:
                    ctx.add_init_script(f"window.__trirodRender = {json.dumps(json.loads(render))};")
                    out["render_options"] = json.loads(render)
                ctx.add_init_script(path=str(PROBE_JS))
                page = ctx.new_page()
                page.goto(url + "/")
                page.frame_locator("#viser").locator("canvas[data-engine]").wait_for(timeout=60_000)
                frame = page.frame(url=lambda u: "/viser" in u)
                assert frame is not None
                page.wait_for_timeout(1500)
                out["render"] = frame.evaluate("(s => s && {renderer: s.renderer, software: s.software, capFps: s.capFps, "
                                               "tailFps: s.tailFps, contexts: s.contexts.map(({canvas, ...c}) => c)})"
                                               "(window.__trirodRenderState)")
                # 1. command -> rods in the browser
                msg, drawn, reply, errors = [], [], [], []
                for k in range(samples):
                    frame.evaluate(_IDLE_JS, 250)
                    q = [5.0 + (k % 2), 5.0, 5.0]
                    r = frame.evaluate(_LATENCY_JS, [q, 3000])
                    if "error" in r:
                        errors.append(r["error"])
                        continue
                    msg.append(r["msg"] / 1000.0)
                    drawn.append(r["frame"] / 1000.0)
                    reply.append(r["reply"] / 1000.0)
                out["command_to_rods"] = {
                    "path": "PUT /api/joints from the page -> first rod update in the 3-D view -> next animation frame",
                    "to_message": summary(msg) if msg else None,
                    "to_frame": summary(drawn) if drawn else None,
                    "http_reply": summary(reply) if reply else None,
                    "samples_to_frame_ms": [round(1000 * x, 1) for x in drawn],
                    "errors": errors[:5],
                }
                # 2. scene updates while jogging
                frame.evaluate(_IDLE_JS, 250)
                jog = frame.evaluate(_JOG_JS, [jog_s * 1000.0, 40.0, 2.0, 14.0])
                window_s = jog["window_ms"] / 1000.0
                gaps = sorted(jog.pop("gaps"))
                ages = [a for a in page.evaluate("window.__previewAges.slice()")]
                out["jogging"] = {
                    "scene_update_rate_hz": jog["updates"] / window_s if window_s > 0 else 0.0,
                    "render_rate_hz": jog["frames"] / (jog["duration_ms"] / 1000.0),
                    "drawn_rate_hz": jog["drawn"] / (jog["duration_ms"] / 1000.0),
                    "max_gap_s": (gaps[-1] / 1000.0) if gaps else None,
                    "median_gap_s": (statistics.median(gaps) / 1000.0) if gaps else None,
                    **jog,
                }
                recent = ages[-int(4 * jog_s * 10):]  # the previews shown while jogging (about 10 per s)
                out["preview_age_while_jogging"] = summary(recent) if recent else None
                out.update(_tablet_measurements(page, url, port))
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    return out


# --- as a tablet user ----------------------------------------------------------------------
_WATCH_JS = """
() => {  // record, on the page's clock, every new estimate and reference the page renders
  if (window.__watch) return;
  const w = window.__watch = { force: [], joints: [], reference: [] };
  const seen = { force: null, joints: null, reference: null };
  const orig = render;
  render = (s) => {
    orig(s);
    const t = performance.now();
    const f = s.estimates.force, j = s.estimates.joints, r = s.reference;
    if (f && f.captured_at !== seen.force) { seen.force = f.captured_at; w.force.push([t, f.captured_at, f.tared]); }
    if (j && j.captured_at !== seen.joints) { seen.joints = j.captured_at; w.joints.push([t, j.captured_at]); }
    if (r && r.run_id !== seen.reference) { seen.reference = r.run_id; w.reference.push([t, r.run_id]); }
  };
}
"""


def _swipe(page, x0, y0, x1, y1, steps=10) -> None:
    cdp = page.context.new_cdp_session(page)
    send = lambda kind, pts: cdp.send("Input.dispatchTouchEvent",  # noqa: E731
                                      {"type": kind, "touchPoints": [{"x": x, "y": y} for x, y in pts]})
    send("touchStart", [(x0, y0)])
    for k in range(1, steps + 1):
        page.wait_for_timeout(25)
        send("touchMove", [(x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps)])
    send("touchEnd", [])
    cdp.detach()


def _tap_and_time(page, selector: str, kind: str, timeout_s: float = 30.0) -> float | None:
    """Seconds from a tap on ``selector`` to the page rendering a new ``kind`` (force, joints, reference)."""
    before = page.evaluate(f"window.__watch.{kind}.length")
    t0 = page.evaluate("performance.now()")
    page.locator(selector).tap()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = page.evaluate(f"window.__watch.{kind}.slice({before})")
        if got:
            return (got[0][0] - t0) / 1000.0
        page.wait_for_timeout(10)
    return None


def _chromium_cpu() -> tuple[float, float] | None:
    """(CPU seconds so far of every Chromium process below this one, monotonic time), or None
    off Linux (reads /proc). A process that ends between two readings drops out."""
    try:
        from .browser_cpu import _TICK, _descendants, _kind
        total = 0.0
        for pid in _descendants(os.getpid()):
            if _kind(pid) == "browser" and b"chromium" not in Path(f"/proc/{pid}/cmdline").read_bytes():
                continue  # this process, Playwright's driver, trirod serve
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / _TICK
        return total, time.monotonic()
    except OSError:
        return None


def _tablet_measurements(page, url: str, port: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    page.evaluate(_WATCH_JS)
    _request(port, "PUT", "/api/joints", {"q_deg": [10.0, 15.0, 5.0]})
    time.sleep(1.5)
    # vertical swipes that start on the sliders: they scroll, the robot stays
    goal0 = _request(port, "GET", "/api/state")[1]["joints"]["commanded_deg"]
    moves = 0
    for k in range(10):
        box = page.locator(f"#q{k % 3} .thumb" if k % 2 else f"#q{k % 3}").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        _swipe(page, x, y, x + 8, y + (-1) ** k * 200)
        page.wait_for_timeout(150)
        goal = _request(port, "GET", "/api/state")[1]["joints"]["commanded_deg"]
        moves += goal != goal0
        goal0 = goal
    out["scroll_swipes"] = {"swipes": 10, "moves": moves}
    page.evaluate("window.scrollTo(0, 0); document.getElementById('layout').scrollTop = 0")
    # button to result: the unloaded reference, then a tared force with a 30.6 g mass hanging
    _request(port, "PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, 0.0]})
    time.sleep(0.3)
    ref_s = [_tap_and_time(page, "#btn-set-ref", "reference") for _ in range(2)]
    _request(port, "PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, -0.3]})
    time.sleep(0.3)
    force_s = []
    for _ in range(5):
        force_s.append(_tap_and_time(page, "#btn-est-force", "force"))
        page.wait_for_timeout(200)
    ok = [x for x in force_s if x is not None]
    out["button_to_result"] = {"set_reference_s": ref_s, "force_s": force_s,
                               "force": summary(ok) if ok else None}
    # tracking from the page: tared 3-D force estimates at camera rate, then joints
    page.locator("#track").check()
    out["tracking_from_the_page"] = _track_from_the_page(page, port, "#btn-est-force", "force", window_ms=6000)
    out["tracking_from_the_page"]["kind"] = "force, tared, 3-D"
    _request(port, "PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, 0.0]})
    time.sleep(0.3)
    out["tracking_joints_from_the_page"] = _track_from_the_page(page, port, "#btn-est-joints", "joints", window_ms=4000)
    out["tracking_joints_from_the_page"]["kind"] = "joints"
    page.locator("#track").uncheck()
    return out


def _track_from_the_page(page, port: int, button: str, kind: str, *, window_ms: int) -> dict[str, Any]:
    """With "track" checked: tap ``button``, let the run start and its pipeline fill (2 s), then
    count the estimates of ``kind`` the page renders over ``window_ms``; the run is cancelled after."""
    n0 = page.evaluate(f"window.__watch.{kind}.length")
    t0 = page.evaluate("performance.now()")
    page.locator(button).tap()
    page.wait_for_timeout(2000)
    view = page.frame(url=lambda u: "/viser" in u)
    drawn = "window.__trirodProbe.drawn"
    n1, t1, d1 = page.evaluate(f"window.__watch.{kind}.length"), page.evaluate("performance.now()"), view.evaluate(drawn)
    cpu0 = _chromium_cpu()
    page.wait_for_timeout(window_ms)
    cpu1 = _chromium_cpu()
    n2, t2, d2 = page.evaluate(f"window.__watch.{kind}.length"), page.evaluate("performance.now()"), view.evaluate(drawn)
    run = _request(port, "GET", "/api/state")[1]["active_run"]
    if run is not None:
        _request(port, "DELETE", f"/api/estimations/{run['id']}")
        deadline = time.monotonic() + 10.0
        while _request(port, "GET", "/api/state")[1]["active_run"] is not None and time.monotonic() < deadline:
            time.sleep(0.05)
    return {
        "estimates_per_s": (n2 - n1) / ((t2 - t1) / 1000.0),
        "server_rate_hz": None if run is None else run["rate_hz"], "estimates": n2 - n0,
        "since_tap_s": (t2 - t0) / 1000.0,
        "view_drawn_frames_per_s": (d2 - d1) / ((t2 - t1) / 1000.0),
        "chromium_cores": None if cpu0 is None else (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1]),
    }


# --- GET /api/state under load ------------------------------------------------------------
def _hammer(port: int, *, clients: int, duration_s: float) -> dict[str, Any]:
    latencies: list[list[float]] = [[] for _ in range(clients)]
    failures = [0] * clients
    start = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def client(i: int) -> None:
        conn = http.client.HTTPConnection(HOST, port, timeout=10)
        start.wait()
        lat = latencies[i]
        while True:
            t0 = time.perf_counter()
            if t0 >= stop_at[0]:
                break
            try:
                conn.request("GET", "/api/state")
                r = conn.getresponse()
                r.read()
                if r.status == 200:
                    lat.append(time.perf_counter() - t0)
                else:
                    failures[i] += 1
            except OSError:
                failures[i] += 1
                conn.close()
                conn = http.client.HTTPConnection(HOST, port, timeout=10)
        conn.close()

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    t_begin = time.perf_counter()
    stop_at[0] = t_begin + duration_s
    start.wait()
    for t in threads:
        t.join(duration_s + 15)
    elapsed = time.perf_counter() - t_begin
    ok = sum(len(x) for x in latencies)
    flat = [v for x in latencies for v in x]
    return {
        "clients": clients,
        "duration_s": elapsed,
        "requests": ok,
        "failures": sum(failures),
        "requests_per_s": ok / elapsed,
        "latency": summary(flat) if flat else None,
    }


def _tracking_throughput(port: int, *, duration_s: float) -> dict[str, Any]:
    status, body = _request(port, "POST", "/api/estimations",
                            {"kind": "joints", "options": {"track": True, "duration_s": 600}})
    if status != 201:
        return {"error": f"tracking run not started: {status} {body}"}
    run_id = body["id"]
    deadline = time.monotonic() + 60
    while _request(port, "GET", f"/api/estimations/{run_id}")[1]["status"] == "queued":
        if time.monotonic() > deadline:
            return {"error": "tracking run did not start"}
        time.sleep(0.1)
    before = _request(port, "GET", "/api/state")[1]["active_run"]
    load = _hammer(port, clients=20, duration_s=duration_s)
    after = _request(port, "GET", "/api/state")[1]["active_run"]
    run = _request(port, "GET", f"/api/estimations/{run_id}")[1]
    _request(port, "DELETE", f"/api/estimations/{run_id}")
    load["tracking_run"] = {
        "id": run_id,
        "status_during_load": run["status"],
        "estimates_before": None if before is None else before["iterations"],
        "estimates_after": None if after is None else after["iterations"],
    }
    return load


def _server_side_latency(port: int, *, samples: int) -> dict[str, Any]:
    """The same command -> rods path without a browser: a loopback WebSocket client of the 3-D
    view's proxy times the first rod update after each ``PUT /api/joints`` (server, servo
    response and proxy only)."""
    import asyncio

    import httpx
    import websockets

    async def measure() -> dict[str, Any]:
        url = f"ws://{HOST}:{port}/viser"
        async with websockets.connect(url, subprotocols=["viser-v1.1.1"], max_size=None, compression=None) as ws, \
                httpx.AsyncClient(base_url=f"http://{HOST}:{port}", timeout=10) as client:
            async def drain(quiet: float) -> None:
                while True:
                    try:
                        await asyncio.wait_for(ws.recv(), quiet)
                    except asyncio.TimeoutError:
                        return

            await drain(1.0)
            lat, reply = [], []
            for k in range(samples):
                await drain(0.25)
                t0 = time.perf_counter()
                put = asyncio.create_task(client.put("/api/joints", json={"q_deg": [5.0 + (k % 2), 5.0, 5.0]}))
                deadline = t0 + 3.0
                while time.perf_counter() < deadline:
                    try:
                        m = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.perf_counter()))
                    except asyncio.TimeoutError:
                        break
                    if isinstance(m, bytes) and b"/robot/rods" in m:
                        lat.append(time.perf_counter() - t0)
                        break
                r = await put
                reply.append(r.elapsed.total_seconds())
            return {"path": "PUT /api/joints -> first rod update out of the /viser/ proxy (no browser)",
                    "to_message": summary(lat) if lat else None, "http_reply": summary(reply)}

    return asyncio.run(measure())


def run(args) -> dict[str, Any]:
    quick = bool(getattr(args, "quick", False))
    samples = 12 if quick else 40
    jog_s = 2.5 if quick else 5.0
    load_s = 3.0 if quick else 8.0
    result: dict[str, Any] = {"benchmark": "dashboard", "machine": machine_info(), "targets": TARGETS,
                              "quick": quick, "load_average_at_start": list(os.getloadavg()),
                              "note": "server, load clients and headless Chromium (SwiftShader software "
                                      "WebGL) share this machine's cores"}
    t0 = time.perf_counter()
    server = start_server()
    result["server_start_s"] = time.perf_counter() - t0
    try:
        if os.path.exists(CHROMIUM):
            result.update(_browser_measurements(server.url, server.port, samples=samples, jog_s=jog_s))
        else:
            result["browser"] = f"skipped: Chromium not installed at {CHROMIUM}"
        result["command_to_rods_server_side"] = _server_side_latency(server.port, samples=samples)
        result["state_under_load"] = _tracking_throughput(server.port, duration_s=load_s)
    finally:
        server.close()
    result["total_s"] = time.perf_counter() - t0
    result["load_average_at_end"] = list(os.getloadavg())
    ok = {}
    c2r = result.get("command_to_rods", {}).get("to_frame")
    if c2r:
        ok["command_to_rods_p95"] = c2r["p95_s"] <= TARGETS["command_to_rods_p95_s"]
    jog = result.get("jogging")
    if jog:
        ok["scene_rate"] = jog["scene_update_rate_hz"] >= TARGETS["scene_rate_hz"]
    load = result["state_under_load"]
    if "requests_per_s" in load:
        ok["state_throughput"] = load["requests_per_s"] >= TARGETS["state_requests_per_s"]
    if "scroll_swipes" in result:
        ok["scroll_swipe_moves"] = result["scroll_swipes"]["moves"] == TARGETS["scroll_swipe_moves"]
    b2r = result.get("button_to_result", {}).get("force")
    if b2r:
        ok["button_to_result"] = b2r["median_s"] <= TARGETS["button_to_result_s"]
    trk = result.get("tracking_from_the_page")
    if trk:
        ok["tracking_rate"] = trk["estimates_per_s"] >= TARGETS["tracking_estimates_per_s"]
    trj = result.get("tracking_joints_from_the_page")
    if trj:
        ok["tracking_joints_rate"] = trj["estimates_per_s"] >= TARGETS["tracking_estimates_per_s"]
    age = result.get("preview_age_while_jogging")
    if age:
        ok["preview_age"] = age["p95_s"] <= TARGETS["preview_age_p95_s"]
    result["meets_targets"] = ok
    return result
