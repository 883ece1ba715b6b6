"""docs/force_stream_client.py against a small WebSocket server: it counts the messages,
measures the rate and the latency, and passes the token."""

from __future__ import annotations

import importlib.util
import json
import threading
import time
from pathlib import Path

from websockets.sync.server import serve

CLIENT = Path(__file__).resolve().parents[2] / "docs" / "force_stream_client.py"


def _client():
    spec = importlib.util.spec_from_file_location("force_stream_client", CLIENT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_client_measures_rate_and_latency(capsys) -> None:
    seen = {}

    def handler(ws) -> None:
        seen["path"] = ws.request.path
        seen["auth"] = ws.request.headers.get("Authorization")
        band = {"force_n": [0, 0, -0.3], "sd_n": [0.01] * 3, "covariance_n2": [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-4]]}
        for k in range(40):
            t = time.monotonic() - 0.002  # read 2 ms before sending
            ws.send(json.dumps({"type": "force", "seq": k + 1, "t": t, "wall_time": None, "frame": "world",
                                "fused": band, "currents": None, "vision": None, "sources": [],
                                "vision_age_s": None, "q_rad": [0, 0, 0]}))
            time.sleep(0.01)
        time.sleep(0.2)

    with serve(handler, "127.0.0.1", 0) as server:
        port = server.socket.getsockname()[1]
        threading.Thread(target=server.serve_forever, daemon=True).start()
        rc = _client().main([f"ws://127.0.0.1:{port}/api/force/ws", "--token", "s3cret", "--duration", "0.8",
                             "--quiet", "--json", "--clock", "monotonic"])
        server.shutdown()
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["messages"] == 40 and out["sequence_gaps"] == 0
    assert 50 < out["rate_hz"] < 110
    assert 1.9 < out["latency_ms"]["median"] < 50
    assert seen["path"] == "/api/force/ws" and seen["auth"] == "Bearer s3cret"


def test_client_reports_a_refused_connection(capsys) -> None:
    assert _client().main(["ws://127.0.0.1:9/api/force/ws", "--duration", "0.5", "--quiet"]) == 1
    assert "cannot connect" in capsys.readouterr().err
