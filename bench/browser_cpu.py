"""Where headless Chromium's CPU goes while the dashboard tracks a force (issue 12).

Starts ``trirod serve`` (simulated robot, as ``trirod bench dashboard`` does), opens the page in
headless Chromium with touch events (1180 x 820), taps "track" and "Estimate force", and over a
window of tracking reads every Chromium thread's CPU time from ``/proc/<pid>/task/<tid>/stat``.
Threads are grouped by name (the renderer's main thread runs the page *and* the same-origin
3-D view's JavaScript; the GPU process's threads run SwiftShader; a ``DedicatedWorker`` is the
previews worker or viser's message decoder), and the 3-D view's animation frames are counted
in the iframe (those in which WebGL drew, :file:`bench/browser_probe.js`). Gives the page's tracking rate too.

Run: ``trirod bench browser_cpu``, or ``python -m bench.browser_cpu [--window 8] [--init-js FILE]``; ``--init-js`` adds a script
to every frame before the page's own (e.g. to set ``window.__trirodRender`` options of
:file:`static/viser_render.js`). Prints JSON. Linux only (reads /proc).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from .dashboard import _WATCH_JS, PROBE_JS, launch_tablet, start_server

_TICK = os.sysconf("SC_CLK_TCK")


def _descendants(root: int) -> list[int]:
    """``root`` and every process below it (from /proc's parent links)."""
    children: dict[int, list[int]] = defaultdict(list)
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children[ppid].append(int(d))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def _kind(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    m = re.search(rb"--type=(\S+)", b" ".join(cmd))  # a child rewrites its argv as one string
    return m.group(1).decode() if m else "browser"


def _threads(pids: list[int]) -> dict[tuple[int, int], tuple[str, str, float]]:
    """(pid, tid) -> (process kind, thread name, CPU seconds so far)."""
    out = {}
    for pid in pids:
        kind = _kind(pid)
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
            except OSError:
                continue
            name = stat[stat.index("(") + 1:stat.rindex(")")]
            fields = stat.rsplit(")", 1)[1].split()
            out[(pid, int(tid))] = (kind, re.sub(r"\d+$", "", name), (int(fields[11]) + int(fields[12])) / _TICK)
    return out


def _cpu_between(before: dict, after: dict, seconds: float) -> dict[str, float]:
    """Cores used per 'process kind/thread name' between two snapshots (new threads count from 0)."""
    use: dict[str, float] = defaultdict(float)
    for key, (kind, name, t1) in after.items():
        t0 = before.get(key, (kind, name, 0.0))[2]
        use[f"{kind}/{name}"] += (t1 - t0) / seconds
    return {k: round(v, 3) for k, v in sorted(use.items(), key=lambda kv: -kv[1]) if v >= 0.005}


def measure(window_s: float = 8.0, init_js: str | None = None) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    server = start_server()
    profile = tempfile.mkdtemp(prefix="trirod-cpu-chromium-")
    out: dict[str, Any] = {"window_s": window_s, "init_js": init_js}
    try:
        with sync_playwright() as p:
            ctx = launch_tablet(p, profile)
            try:
                if init_js:
                    ctx.add_init_script(path=init_js)
                ctx.add_init_script(path=str(PROBE_JS))
                page = ctx.new_page()
                page.goto(server.url + "/")
                page.frame_locator("#viser").locator("canvas[data-engine]").wait_for(timeout=60_000)
                frame = page.frame(url=lambda u: "/viser" in u)
                page.wait_for_timeout(3000)
                page.evaluate(_WATCH_JS)
                root = next(pid for pid in _descendants(os.getpid()) if _kind(pid) == "browser"
                            and b"chromium" in Path(f"/proc/{pid}/cmdline").read_bytes())

                def window(label: str) -> None:
                    pids = _descendants(root)
                    f0, n0 = frame.evaluate("window.__trirodProbe.drawn"), page.evaluate("window.__watch.force.length")
                    b0 = frame.evaluate("window.__trirodProbe.batches")
                    s0, t0 = _threads(pids), time.monotonic()
                    time.sleep(window_s)
                    s1, t1 = _threads(_descendants(root)), time.monotonic()
                    f1, n1 = frame.evaluate("window.__trirodProbe.drawn"), page.evaluate("window.__watch.force.length")
                    b1 = frame.evaluate("window.__trirodProbe.batches")
                    rs = frame.evaluate("window.__trirodRenderState ? (({renderer, software, capFps, contexts}) => "
                                        "({renderer, software, capFps, contexts: contexts.map(({canvas, ...c}) => c)}))"
                                        "(window.__trirodRenderState) : null")
                    cpu = _cpu_between(s0, s1, t1 - t0)
                    by_kind: dict[str, float] = defaultdict(float)
                    for k, v in cpu.items():
                        by_kind[k.split("/")[0]] += v
                    out[label] = {"cores_total": round(sum(cpu.values()), 3),
                                  "cores_by_process": {k: round(v, 3) for k, v in by_kind.items()},
                                  "cores_by_thread": cpu, "drawn_frames_per_s": (f1 - f0) / (t1 - t0), "render": rs,
                                  "scene_batches_per_s": (b1 - b0) / (t1 - t0),
                                  "estimates_per_s": (n1 - n0) / (t1 - t0)}

                window("idle")
                server.request("PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, 0.0]})
                page.locator("#btn-set-ref").tap()
                deadline = time.monotonic() + 30
                while server.request("GET", "/api/state")[1]["reference"] is None:
                    if time.monotonic() > deadline:
                        raise RuntimeError("no reference within 30 s")
                    time.sleep(0.2)
                while server.request("GET", "/api/state")[1]["active_run"] is not None:
                    time.sleep(0.2)
                server.request("PUT", "/api/simulation/load", {"force_n": [0.0, 0.0, -0.3]})
                page.locator("#track").check()
                page.locator("#btn-est-force").tap()
                page.wait_for_timeout(2500)
                window("tracking")
                run = server.request("GET", "/api/state")[1]["active_run"]
                out["tracking"]["server_rate_hz"] = None if run is None else run["rate_hz"]
                if run is not None:
                    server.request("DELETE", f"/api/estimations/{run['id']}")
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)
        server.close()
    return out


def run(args) -> dict[str, Any]:
    """``trirod bench browser_cpu``: one window of 8 s (``--quick``: 4 s)."""
    return measure(4.0 if getattr(args, "quick", False) else 8.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--window", type=float, default=8.0, help="seconds per measuring window")
    ap.add_argument("--init-js", default=None, help="a script added to every frame before the page's own")
    a = ap.parse_args()
    print(json.dumps(measure(a.window, a.init_js), indent=1))


if __name__ == "__main__":
    main()
