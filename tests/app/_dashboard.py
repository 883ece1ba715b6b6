"""Shared helpers of the dashboard tests: apps on the simulated robot, polling."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from app.contracts.runs import FINAL_STATUSES
from app.dashboard.main import create_app
from app.dashboard.settings import Settings

from .conftest_helpers import wait_for

SAFE_Q_DEG = (10.0, 15.0, 5.0)
"""A small move from standstill (the default robot is safe over the whole unloaded box)."""
UNSAFE_Q_DEG = (90.0, 90.0, 90.0)
"""Stress 2.79 GPa: outside the safe region of :data:`STRICT_ROBOT` (limit 2.4 GPa)."""
STRICT_ROBOT = "[robot]\nsafety_factor = 1.5\n"
"""The default robot with the first revision's safety factor (yield / 1.5 = 2.4 GPa): its
safe region ends inside the joint box, so refusals can be tested."""
BASE_URL = "http://127.0.0.1:8080"
"""Where the test clients send their requests: a name the server serves (the access guard
refuses Starlette's default ``testserver`` as it refuses any name it does not serve)."""
SIM_FORCE = (0.0, 0.0, -0.3)
"""A 30.6 g mass hangs on the simulated sphere."""


def make_settings(tmp: Path, **changes: Any) -> Settings:
    values: dict[str, Any] = {"data_dir": tmp, "enable_scene": False, "sim_force": SIM_FORCE, "camera_rate_hz": 4.0,
                              "preview_process": False, "fit_process": False}
    values.update(changes)
    return Settings(**values)


class DashboardClient(TestClient):
    """A test client that sends its requests and WebSocket handshakes to :data:`BASE_URL`
    (Starlette's WebSocket sessions otherwise always name ``testserver``)."""

    def __init__(self, app, **kwargs: Any) -> None:
        super().__init__(app, base_url=kwargs.pop("base_url", BASE_URL), **kwargs)

    def websocket_connect(self, url: str, *args: Any, **kwargs: Any):  # type: ignore[override]
        if url.startswith("/"):
            url = str(self.base_url).replace("http", "ws", 1).rstrip("/") + url
        return super().websocket_connect(url, *args, **kwargs)


def client_for(settings: Settings) -> Iterator[TestClient]:
    with DashboardClient(create_app(settings)) as client:
        yield client


def present_deg(client: TestClient) -> list[float]:
    return client.get("/api/state").json()["joints"]["present_deg"]


def near(a, b, tol_deg: float = 0.3) -> bool:
    return all(abs(x - y) <= tol_deg for x, y in zip(a, b))


def wait_run(client, run_id: str, timeout: float = 60.0) -> dict:
    """The run once it has ended (any of the contract's final statuses): the caller asserts the
    one it expects. ``client``: a TestClient, or an httpx.Client on a live server."""
    def final():
        run = client.get(f"/api/estimations/{run_id}").json()
        return run if run["status"] in FINAL_STATUSES else None  # the caller asserts which

    return wait_for(final, timeout, 0.1, f"run {run_id} to finish")


def deg(x: float) -> float:
    return math.degrees(x)


# --- a live server on loopback (browser tests) ------------------------------------------
def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_in(ports: range) -> int:
    """A free loopback port of ``ports`` (a suite's own range), else any free one."""
    import socket

    for p in ports:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                continue
            return p
    return free_port()


RECORDING_PORTS = range(8281, 8290)
"""Loopback ports the recording tests' servers use."""


class LiveServer:
    """uvicorn serving ``create_app(settings, setup=setup)`` in a thread, on 127.0.0.1."""

    def __init__(self, settings: Settings, *, setup=None) -> None:
        import threading

        import uvicorn

        self.settings = settings
        self.url = f"http://127.0.0.1:{settings.port}"
        config = uvicorn.Config(
            create_app(settings, setup=setup), host="127.0.0.1", port=settings.port, log_level="warning",
            ws_max_size=64 * 1024 * 1024, ws_per_message_deflate=False, timeout_graceful_shutdown=2,
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="live-uvicorn", daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        wait_for(lambda: self.server.started or not self.thread.is_alive(), 120, 0.05, "uvicorn to start")
        if not self.server.started:
            raise RuntimeError("uvicorn did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(30)
