"""``trirod serve`` in a subprocess on a loopback port: the one server the live benchmarks
(dashboard, recording, teleop) start, wait for, talk to and stop."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
HOST = "127.0.0.1"


def free_port(preferred: Sequence[int] = ()) -> int:
    """The first of ``preferred`` that is free on loopback, else any free port."""
    for p in preferred:
        with socket.socket() as s:
            try:
                s.bind((HOST, p))
            except OSError:
                continue
            return p
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def request(port: int, method: str, path: str, body: Any = None, timeout: float = 10.0) -> tuple[int, Any]:
    """One JSON request to the server on ``port``: (status, decoded body or None)."""
    conn = http.client.HTTPConnection(HOST, port, timeout=timeout)
    try:
        data = None if body is None else json.dumps(body)
        conn.request(method, path, body=data, headers={"Content-Type": "application/json"})
        r = conn.getresponse()
        raw = r.read()
        return r.status, json.loads(raw) if raw else None
    finally:
        conn.close()


class ServeProcess:
    """``trirod serve`` with ``args`` (beside host, port and data directory), healthy on return.

    ``data_dir``: kept after :meth:`close` (a benchmark that restarts the server on it); None: a
    temporary one, removed. The server leads its own session, so :meth:`cpu_s` counts its child
    processes too and :meth:`kill` takes them all. No token (loopback, the benchmark's own)."""

    def __init__(self, args: Sequence[str] = (), *, data_dir: Path | None = None, port: int | None = None,
                 start_timeout_s: float = 180.0, prefix: str = "trirod-bench-") -> None:
        self.port = port or free_port()
        self.url = f"http://{HOST}:{self.port}"
        self.ws_base = f"ws://{HOST}:{self.port}"
        self._own_dir = data_dir is None
        self.data_dir = Path(tempfile.mkdtemp(prefix=prefix)) if data_dir is None else Path(data_dir)
        self.log = open(self.data_dir / "serve.log", "a+")
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        env.pop("TRIROD_TOKEN", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", HOST, "--port", str(self.port),
             "--data-dir", str(self.data_dir), *args],
            cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + start_timeout_s
        while True:
            if self.proc.poll() is not None:
                self.log.seek(0)
                raise RuntimeError(f"trirod serve exited: {self.log.read()[-2000:]}")
            try:
                if self.request("GET", "/api/health", timeout=2.0)[0] == 200:
                    return
            except OSError:
                pass
            if time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"trirod serve did not start within {start_timeout_s:.0f} s")
            time.sleep(0.25)

    def request(self, method: str, path: str, body: Any = None, timeout: float = 10.0) -> tuple[int, Any]:
        return request(self.port, method, path, body, timeout)

    def ok(self, method: str, path: str, body: Any = None, timeout: float = 30.0) -> Any:
        """The decoded body of a request that must succeed (else RuntimeError with the reply)."""
        status, data = self.request(method, path, body, timeout)
        if status >= 300:
            raise RuntimeError(f"{method} {path}: HTTP {status} {data}")
        return data

    def state(self) -> dict:
        return self.ok("GET", "/api/state")

    def cpu_s(self) -> float:
        """CPU seconds used so far by the server and its child processes (its session)."""
        total = 0
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == self.proc.pid:  # session id (the server leads its own session)
                total += int(fields[11]) + int(fields[12])  # utime, stime
        return total / os.sysconf("SC_CLK_TCK")

    def kill(self) -> None:
        """``kill -9`` of the server and its children (a crash)."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()
        if self._own_dir:
            shutil.rmtree(self.data_dir, ignore_errors=True)
