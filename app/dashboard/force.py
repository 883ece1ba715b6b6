"""The force stream: the fused force on the sphere at the control rate.

The motion service hands every servo reading to :meth:`ForceStream.on_reading` (in its
control thread, where the :class:`model.fusion.ForcePublisher` lives: it is not
thread-safe); the runs service hands its vision estimates to :meth:`add_vision` from its own
thread (queued, fused by the control thread before the next reading). Each reading gives
one :class:`model.fusion.messages.ForceMessage`: it goes at once to every WebSocket
subscriber (``/api/force/ws``, a haptic master) and, a few times a second, onto the hub for
the state, the page and the scene.

A subscriber is paced by readings, not by the clock: at the control rate it gets every
reading, at a lower ``rate_hz`` every n-th (n = control rate / rate, rounded). A loaded
machine that reads late (periods of 11 to 15 ms) still sends each reading it made.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from model import RobotConfig
from model.fusion import ForcePublisher
from model.servo.calibration import ServoCalibration

from .hub import Hub
from .interfaces import ServoReading
from .parts import FusionPart

log = logging.getLogger("trirod.force")

HUB_PERIOD_S = 0.1
"""The fused force goes onto the hub (state, page, scene) at most this often [s]."""
CHANGE_N = 1e-4
"""A fused (or currents') force or sd that moved less than this [N] is not published again."""
SUBSCRIBER_QUEUE = 64
"""Messages a slow subscriber may fall behind by before the oldest are dropped."""


@dataclass(eq=False)
class _Subscriber:
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue
    every: int
    """Readings per message (1: every reading)."""
    count: int = field(default=0)
    """Readings since the last message sent (the first reading is always sent)."""


class ForceStream:
    """Readings and vision estimates in, force messages out (to subscribers and the hub)."""

    def __init__(self, hub: Hub, config: RobotConfig, calibration: ServoCalibration | None = None, *,
                 control_rate_hz: float = 100.0) -> None:
        self.hub = hub
        self.control_rate_hz = float(control_rate_hz)
        self._calibration = calibration
        self._tare_map = None
        self._publisher = ForcePublisher(config, calibration)
        self._config = config
        self._vision: queue.Queue = queue.Queue()
        self._subscribers: list[_Subscriber] = []
        self._lock = threading.Lock()
        self._seq = 0
        self._last_hub = 0.0
        self._published = None
        self._failing = ""
        self.on_message: list = []
        """Callables ``f(message)`` run in the control thread with every message (a recorder,
        the teleoperation's force channel); they must be quick and must not raise."""

    @property
    def tare_map(self):
        """The :class:`model.estimation.tare_map.TareMap` untared vision is tared by (None: none)."""
        return self._tare_map

    def set_tare_map(self, tare_map) -> None:
        """Use ``tare_map`` (or none) for the vision estimates from now on (any thread: the control
        thread reads the publisher's attribute once per estimate)."""
        self._tare_map = tare_map
        self._publisher.tare_map = tare_map

    # ------------------------------------------------------------------ the control thread
    def on_reading(self, reading: ServoReading, _part=None) -> None:
        """One servo reading (called by the motion service each period, after a good read)."""
        config = self.hub.setup.config
        if config is not self._config:  # a model calibration was applied: its model from now on
            self._config = config
            self._publisher = ForcePublisher(config, self._calibration, tare_map=self._tare_map)
        try:
            while True:
                estimate, t_capture = self._vision.get_nowait()
                self._publisher.add_vision(estimate, t_capture)
        except queue.Empty:
            pass
        try:
            msg = self._publisher.update(reading.timestamp, reading.q, reading.velocity, reading.current,
                                         reading.temperature,
                                         wall_time=time.time() - (time.monotonic() - reading.timestamp),
                                         profile_acceleration=reading.profile_acceleration)
        except Exception as exc:  # noqa: BLE001 - the force stream must not stop the control loop
            if str(exc) != self._failing:
                log.exception("force stream")
                self._failing = str(exc)
            return
        self._failing = ""
        for fn in self.on_message:
            fn(msg)
        now = time.monotonic()
        with self._lock:
            due = []
            for sub in self._subscribers:
                sub.count -= 1
                if sub.count <= 0:
                    sub.count = sub.every
                    due.append(sub)
        text = msg.to_json() if due else ""  # encoded once, and only for a subscriber due a message
        for sub in due:
            sub.loop.call_soon_threadsafe(_offer, sub.queue, text)
        if now - self._last_hub >= HUB_PERIOD_S and self._changed(msg):
            self._last_hub = now
            self._seq += 1
            self._published = msg
            self.hub.publish(FusionPart(self._seq, msg))

    def _changed(self, msg) -> bool:
        """Worth a new state: the fused or vision estimate, the sources or the verdict moved (a
        robot at rest with nothing new measured publishes nothing)."""
        old = self._published
        if old is None or old.sources != msg.sources or old.information != msg.information:
            return True
        if (old.vision is None) != (msg.vision is None) or (msg.vision is not None and
                                                              old.vision.t_capture != msg.vision.t_capture):
            return True
        if (old.currents is None) != (msg.currents is None):
            return True
        bands = [(old.fused, msg.fused)] + ([(old.currents, msg.currents)] if msg.currents is not None else [])
        return any(float(np.max(np.abs(a.force - b.force))) > CHANGE_N or float(np.max(np.abs(a.sd - b.sd))) > CHANGE_N
                   for a, b in bands)

    # ------------------------------------------------------------------ any thread
    def add_vision(self, estimate, capture_monotonic: float) -> None:
        """A vision force estimate (``model.estimation.ForceEstimate``) of frames taken at
        ``capture_monotonic`` (``time.monotonic()``), fused at that time."""
        self._vision.put((estimate, float(capture_monotonic)))

    def subscribe(self, loop: asyncio.AbstractEventLoop, rate_hz: float) -> tuple[asyncio.Queue, object]:
        """A queue of message texts, fed in ``loop``: every reading at ``rate_hz`` at or above the
        control rate, else every n-th (n = control rate / ``rate_hz``, rounded); pass the token
        to :meth:`unsubscribe` when done."""
        every = max(1, round(self.control_rate_hz / float(rate_hz)))
        sub = _Subscriber(loop, asyncio.Queue(maxsize=SUBSCRIBER_QUEUE), every)
        with self._lock:
            self._subscribers.append(sub)
        return sub.queue, sub

    def has_subscribers(self) -> bool:
        """Someone wants every reading (the motion service then reads at the control rate at rest)."""
        return bool(self._subscribers)

    def unsubscribe(self, token: object) -> None:
        with self._lock:
            self._subscribers = [s for s in self._subscribers if s is not token]


def _offer(q: asyncio.Queue, text: str) -> None:
    if q.full():  # a slow client: it gets the newest, not a backlog
        q.get_nowait()
    q.put_nowait(text)

