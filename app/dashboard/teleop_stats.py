"""A teleoperation session's link figures: what arrived, what was used, how late, how regular.

Written from two threads (the event loop receives samples and sends messages, the control
thread uses samples), read by either: one lock. Intervals and latencies are kept for the
last :data:`WINDOW` events (a minute at 1 kHz is too many to keep; percentiles of the
recent past are what a person watching needs), counts for the whole session.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from app.contracts.teleop import Percentiles, TeleopStats

WINDOW = 4000
"""Recent intervals / latencies kept per figure."""


def percentiles_ms(values_s) -> Percentiles:
    """p50, p95, max of durations [s] as milliseconds (None without data)."""
    if not values_s:
        return Percentiles(p50=None, p95=None, max=None)
    a = np.asarray(values_s, dtype=float) * 1e3
    return Percentiles(p50=round(float(np.percentile(a, 50)), 3), p95=round(float(np.percentile(a, 95)), 3),
                       max=round(float(a.max()), 3))


class LinkStats:
    """Counts and recent timings of one session."""

    def __init__(self, session: str) -> None:
        self.session = session
        self.started = time.monotonic()
        self._lock = threading.Lock()
        self.received = 0
        self.used = 0
        self.lost = 0
        self.sent = 0
        self.dropped = 0
        self.silent_episodes = 0
        self.passivity_minimum = 0.0
        self._last_seq: int | None = None
        self._last_recv: float | None = None
        self._last_sent: float | None = None
        self._intervals: deque = deque(maxlen=WINDOW)
        self._residence: deque = deque(maxlen=WINDOW)
        self._rtt: deque = deque(maxlen=WINDOW)
        self._periods: deque = deque(maxlen=WINDOW)

    def on_sample(self, seq: int, t_recv: float, rtt_s: float | None) -> None:
        """A sample arrived (event loop)."""
        with self._lock:
            self.received += 1
            if self._last_seq is not None and seq > self._last_seq + 1:
                self.lost += seq - self._last_seq - 1
            self._last_seq = seq if self._last_seq is None else max(seq, self._last_seq)
            if self._last_recv is not None:
                self._intervals.append(t_recv - self._last_recv)
            self._last_recv = t_recv
            if rtt_s is not None:
                self._rtt.append(float(rtt_s))

    def on_used(self) -> None:
        """A control period used a new sample (control thread)."""
        with self._lock:
            self.used += 1

    def on_sent(self, t_sent: float, t_recv_used: float | None) -> None:
        """A force message left for this session (event loop); ``t_recv_used``: the receipt
        time of the sample its period used, when it was this session's."""
        with self._lock:
            self.sent += 1
            if self._last_sent is not None:
                self._periods.append(t_sent - self._last_sent)
            self._last_sent = t_sent
            if t_recv_used is not None:
                self._residence.append(t_sent - t_recv_used)

    def on_dropped(self) -> None:
        with self._lock:
            self.dropped += 1

    def on_silent(self) -> None:
        with self._lock:
            self.silent_episodes += 1

    def note_passivity(self, minimum: float) -> None:
        with self._lock:
            self.passivity_minimum = min(self.passivity_minimum, float(minimum))

    def message(self) -> TeleopStats:
        """The figures now (the ``stats`` message)."""
        with self._lock:
            intervals = list(self._intervals)
            jitter = round(float(np.std(intervals)) * 1e3, 3) if len(intervals) > 1 else None
            return TeleopStats(
                session=self.session, duration_s=round(time.monotonic() - self.started, 3),
                samples_received=self.received, samples_used=self.used, samples_lost=self.lost,
                sample_interval_ms=percentiles_ms(intervals), sample_jitter_ms=jitter,
                residence_ms=percentiles_ms(list(self._residence)), rtt_ms=percentiles_ms(list(self._rtt)),
                period_ms=percentiles_ms(list(self._periods)), force_messages_sent=self.sent,
                force_messages_dropped=self.dropped, silent_episodes=self.silent_episodes,
                passivity_minimum_j=round(self.passivity_minimum, 9),
            )
