"""The force stream's pacing: every reading goes to a subscriber at the control rate, however
irregular the readings' times (a loaded machine reads late), and every n-th at a lower rate."""

from __future__ import annotations

import asyncio
import json
from types import SimpleNamespace

import numpy as np

from app.dashboard.force import ForceStream
from app.dashboard.interfaces import ServoReading
from model import DEFAULT_CONFIG


def _reading(t: float) -> ServoReading:
    return ServoReading(np.radians([10.0, 15.0, 5.0]), np.zeros(3), np.zeros(3), np.full(3, 30.0), t, False, "")


def test_every_reading_is_sent_whatever_the_periods_between_them() -> None:
    hub = SimpleNamespace(setup=SimpleNamespace(config=DEFAULT_CONFIG), publish=lambda part: None)
    stream = ForceStream(hub, DEFAULT_CONFIG, control_rate_hz=100.0)
    loop = asyncio.new_event_loop()
    try:
        full, _ = stream.subscribe(loop, 100.0)
        page, _ = stream.subscribe(loop, 10.0)
        rng = np.random.default_rng(1)
        t = 1000.0
        for _ in range(50):  # periods of 2 to 15 ms: a wall-clock pacer at 100 Hz drops the short ones
            t += float(rng.uniform(0.002, 0.015))
            stream.on_reading(_reading(t))
        loop.run_until_complete(asyncio.sleep(0))  # deliver the call_soon_threadsafe offers
        seqs = [json.loads(full.get_nowait())["seq"] for _ in range(full.qsize())]
        assert seqs == list(range(seqs[0], seqs[0] + 50))  # all 50, no gap
        page_seqs = [json.loads(page.get_nowait())["seq"] for _ in range(page.qsize())]
        assert len(page_seqs) == 5 and np.all(np.diff(page_seqs) == 10)
    finally:
        loop.close()
