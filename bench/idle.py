"""``trirod bench idle``: what an idle ``trirod serve`` costs (issue 23: at most 0.05 core).

``trirod serve`` (simulated robot, the twin's cameras, the 3-D view) in a subprocess, no
client connected, the robot at rest: after it has settled, the CPU time of the server and
its child processes (from ``/proc/PID/stat``, utime + stime) over a window, in cores. Then
the same with one force stream client (every servo reading sent: the control loop back at
its full rate) for comparison. Linux only.
"""

from __future__ import annotations

import os
import time
from typing import Any

from bench.common import machine_info

TARGET_CORES = 0.05


def _tree(pid: int) -> list[int]:
    out = [pid]
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as fh:
                for child in fh.read().split():
                    out += _tree(int(child))
    except FileNotFoundError:
        pass
    return out


def _cpu_s(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cores(pid: int, seconds: float) -> dict[str, Any]:
    """Cores used by ``pid`` and its children over ``seconds``."""
    pids = _tree(pid)
    before = {p: _cpu_s(p) for p in pids}
    t0 = time.monotonic()
    time.sleep(seconds)
    dt = time.monotonic() - t0
    per = {p: (_cpu_s(p) - before[p]) / dt for p in pids}
    return {"cores": sum(per.values()), "server_cores": per[pid], "children_cores": sum(per.values()) - per[pid],
            "window_s": dt, "load_average": os.getloadavg()}


def run(args) -> dict[str, Any]:
    import json
    import threading

    from websockets.sync.client import connect

    from bench.dashboard import start_server

    quick = bool(getattr(args, "quick", False))
    window = 10.0 if quick else 30.0
    server = start_server(int(os.environ.get("TRIROD_BENCH_PORT", "0")) or None)
    try:
        time.sleep(10.0 if quick else 20.0)  # start-up work (tables, first previews) done
        idle = cores(server.proc.pid, window)
        stop = threading.Event()
        received = [0]

        def reader() -> None:
            with connect(f"ws://127.0.0.1:{server.port}/api/force/ws", compression=None) as ws:
                while not stop.is_set():
                    json.loads(ws.recv(timeout=2.0))
                    received[0] += 1

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        time.sleep(2.0)
        n0 = received[0]
        streaming = cores(server.proc.pid, window / 2)
        streaming["messages_per_s"] = (received[0] - n0) / streaming["window_s"]
        stop.set()
        t.join(5)
    finally:
        server.close()
    return {"benchmark": "idle", "machine": machine_info(), "target_cores": TARGET_CORES, "idle": idle,
            "idle_within_target": idle["cores"] <= TARGET_CORES, "with_a_force_stream_client": streaming}
