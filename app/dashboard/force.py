"""The force stream: the fused force on the sphere at the control rate.

The motion service hands every servo reading to :meth:`ForceStream.on_reading` (in its
control thread, where the :class:`model.fusion.ForcePublisher` lives: it is not
thread-safe); the runs service hands its vision estimates to :meth:`add_vision` from its own
thread (queued, fused by the control thread before the next reading). Each reading gives
one :class:`model.fusion.messages.ForceMessage`: it goes at once to every WebSocket
subscriber (``/api/force/ws``, a haptic master) and, a few times a second, onto the hub for
the state, the page and the scene.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

from model import RobotConfig
from model.fusion import ForcePublisher
from model.servo.calibration import ServoCalibration

from .hub import Hub
from .interfaces import ServoReading
from .parts import FusionPart

log = logging.getLogger("trirod.force")

HUB_PERIOD_S = 0.1
"""The fused force goes onto the hub (state, page, scene) at most this often [s]."""
SUBSCRIBER_QUEUE = 64
"""Messages a slow subscriber may fall behind by before the oldest are dropped."""


@dataclass(eq=False)
class _Subscriber:
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue
    period: float
    last: float = field(default=-1e9)


class ForceStream:
    """Readings and vision estimates in, force messages out (to subscribers and the hub)."""

    def __init__(self, hub: Hub, config: RobotConfig, calibration: ServoCalibration | None = None) -> None:
        self.hub = hub
        self._calibration = calibration
        self._publisher = ForcePublisher(config, calibration)
        self._config = config
        self._vision: queue.Queue = queue.Queue()
        self._subscribers: list[_Subscriber] = []
        self._lock = threading.Lock()
        self._seq = 0
        self._last_hub = 0.0
        self._failing = ""
        self.listeners: list = []
        """Callables ``f(message, reading)`` run in the control thread with every force message
        (the teleoperation's force channel); they must be quick and must not raise."""

    # ------------------------------------------------------------------ the control thread
    def on_reading(self, reading: ServoReading, _part=None) -> None:
        """One servo reading (called by the motion service each period, after a good read)."""
        config = self.hub.setup.config
        if config is not self._config:  # a model calibration was applied: its model from now on
            self._config = config
            self._publisher = ForcePublisher(config, self._calibration)
        try:
            while True:
                estimate, t_capture = self._vision.get_nowait()
                self._publisher.add_vision(estimate, t_capture)
        except queue.Empty:
            pass
        try:
            msg = self._publisher.update(reading.timestamp, reading.q, reading.velocity, reading.current,
                                         reading.temperature,
                                         wall_time=time.time() - (time.monotonic() - reading.timestamp))
        except Exception as exc:  # noqa: BLE001 - the force stream must not stop the control loop
            if str(exc) != self._failing:
                log.exception("force stream")
                self._failing = str(exc)
            return
        self._failing = ""
        for fn in self.listeners:
            fn(msg, reading)
        now = time.monotonic()
        with self._lock:
            due = [sub for sub in self._subscribers if now - sub.last >= sub.period]
        text = msg.to_json() if due else ""  # encoded once, and only for a subscriber due a message
        for sub in due:
            sub.last = now
            sub.loop.call_soon_threadsafe(_offer, sub.queue, text)
        if now - self._last_hub >= HUB_PERIOD_S:
            self._last_hub = now
            self._seq += 1
            self.hub.publish(FusionPart(self._seq, msg))

    # ------------------------------------------------------------------ any thread
    def add_vision(self, estimate, capture_monotonic: float) -> None:
        """A vision force estimate (``model.estimation.ForceEstimate``) of frames taken at
        ``capture_monotonic`` (``time.monotonic()``), fused at that time."""
        self._vision.put((estimate, float(capture_monotonic)))

    def subscribe(self, loop: asyncio.AbstractEventLoop, rate_hz: float) -> tuple[asyncio.Queue, object]:
        """A queue of message texts at ``rate_hz`` at most, fed in ``loop``; pass the token to
        :meth:`unsubscribe` when done."""
        sub = _Subscriber(loop, asyncio.Queue(maxsize=SUBSCRIBER_QUEUE), 1.0 / float(rate_hz) - 1e-4)
        with self._lock:
            self._subscribers.append(sub)
        return sub.queue, sub

    def unsubscribe(self, token: object) -> None:
        with self._lock:
            self._subscribers = [s for s in self._subscribers if s is not token]


def _offer(q: asyncio.Queue, text: str) -> None:
    if q.full():  # a slow client: it gets the newest, not a backlog
        q.get_nowait()
    q.put_nowait(text)

