"""``trirod bench soak``: the server's resident memory over time, idle and with clients.

Starts ``trirod serve`` (simulated robot) in a subprocess and samples its resident set size
(``/proc/PID/status`` VmRSS) every ``period`` seconds: first idle with no client, then with
20 clients reading ``GET /api/state`` and one SSE stream. Reports the growth per minute of
each phase from a least-squares line through the samples after a warm-up (the first
minute: caches, the preview process, numba's first compilations), so a day-long run's
growth can be read off. ``--quick``: 2 minutes per phase; otherwise 15.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any

import numpy as np

from .common import machine_info
from .dashboard import _hammer, start_server

WARMUP_S = 60.0


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


def _phase(pid: int, duration_s: float, period_s: float) -> dict[str, Any]:
    t0 = time.monotonic()
    samples = []
    while (t := time.monotonic() - t0) < duration_s:
        samples.append((t, _rss_mb(pid)))
        time.sleep(period_s)
    samples.append((time.monotonic() - t0, _rss_mb(pid)))
    arr = np.array(samples)
    fit = arr[arr[:, 0] >= min(WARMUP_S, duration_s / 2)]
    slope = float(np.polyfit(fit[:, 0] / 60.0, fit[:, 1], 1)[0]) if len(fit) >= 3 else float("nan")
    return {"duration_s": duration_s, "rss_start_mb": float(arr[0, 1]), "rss_end_mb": float(arr[-1, 1]),
            "rss_max_mb": float(arr[:, 1].max()), "growth_mb_per_min": slope,
            "growth_mb_per_day_extrapolated": slope * 60 * 24, "samples": [[round(a, 1), round(b, 2)] for a, b in samples]}


def run(args) -> dict[str, Any]:
    quick = bool(getattr(args, "quick", False))
    minutes = 2.0 if quick else 15.0
    period = 5.0
    server = start_server()
    pid = server.proc.pid
    out: dict[str, Any] = {"benchmark": "soak", "machine": machine_info(), "phase_minutes": minutes,
                           "warmup_excluded_s": WARMUP_S, "target": "< 1 MB growth over 30 minutes"}
    try:
        out["idle"] = _phase(pid, 60.0 * minutes, period)
        stop = threading.Event()
        counts = {"requests": 0, "failures": 0}

        def clients() -> None:
            while not stop.is_set():
                r = _hammer(server.port, clients=20, duration_s=10.0)
                counts["requests"] += r["requests"]
                counts["failures"] += r["failures"]

        def stream() -> None:
            import http.client

            while not stop.is_set():
                conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
                conn.request("GET", "/api/state/stream?rate_hz=20")
                resp = conn.getresponse()
                t_end = time.monotonic() + 30
                while time.monotonic() < t_end and not stop.is_set():
                    resp.readline()
                conn.close()

        workers = [threading.Thread(target=clients, daemon=True), threading.Thread(target=stream, daemon=True)]
        for w in workers:
            w.start()
        out["with_clients"] = _phase(pid, 60.0 * minutes, period)
        stop.set()
        for w in workers:
            w.join(40)
        out["with_clients"].update(counts)
        status, state = server.request("GET", "/api/state")
        out["server_still_answers"] = status == 200 and state["mode"] == "running"
    finally:
        server.close()
    out["load_average_at_end"] = list(os.getloadavg())
    return out
