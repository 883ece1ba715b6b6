"""The writer thread: bounded queues in, MCAP (and the live Foxglove stream) out.

The services hand over closures that build messages (:mod:`.messages`) from immutable data;
:meth:`RecordingWriter.offer` never blocks: when a queue is full the item is dropped and
counted, so neither the control loop nor the estimator ever waits for the disk or for an
image encoder. Frames have their own small queue (a full-resolution pair is about 10 MB in
memory); everything else shares a larger one. The thread builds, writes to the open file
and to the live sink, and ends the file at its time or size limit.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from .container import McapFile

log = logging.getLogger("trirod.recording")

Message = tuple[str, int, bytes]
"""(topic, log time [ns], data)."""
Build = Callable[[], list[Message]]

QUEUE_LIMIT = 4096
"""Small items (readings, estimates, force messages, events) waiting at most (about 40 s of
servo readings at 100 Hz)."""
FRAME_QUEUE_LIMIT = 6
"""Frame sets waiting at most (each holds the full-resolution images until encoded)."""


class LiveSink(Protocol):
    def advertise(self, topics) -> None:
        """Offer these topics to live clients before their first message."""

    def wants(self, topic: str) -> bool:
        """A live client subscribes to ``topic`` (else nothing is built for it)."""

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None: ...

    def close(self) -> None: ...


@dataclass
class Limits:
    deadline: float
    """``time.monotonic()`` at which the file ends [s]."""
    max_bytes: int


class RecordingWriter:
    """Builds and writes in its own thread (``trirod-recorder``)."""

    def __init__(self, *, live: LiveSink | None = None, queue_limit: int = QUEUE_LIMIT,
                 frame_queue_limit: int = FRAME_QUEUE_LIMIT) -> None:
        self.live = live
        self._cond = threading.Condition()
        self._items: deque[tuple[str, Build]] = deque()
        self._frames: deque[tuple[str, Build]] = deque()
        self._limits = (int(queue_limit), int(frame_queue_limit))
        self._file: McapFile | None = None
        self._file_limits: Limits | None = None
        self._on_finish: Callable[[str], None] | None = None
        self._stop_reason: str | None = None
        self._drain = 0
        """Items still to write into a file that is being finished."""
        self._shutdown = False
        self.offered: Counter = Counter()
        self.dropped: Counter = Counter()
        self.errors = 0
        self.cpu_s = 0.0
        """CPU seconds the thread spent building and writing messages (of the open file)."""
        self._thread = threading.Thread(target=self._loop, name="trirod-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ any thread
    @property
    def recording(self) -> bool:
        """A file is open and not being finished."""
        return self._file is not None and self._stop_reason is None

    @property
    def active(self) -> bool:
        """Something takes messages now (a file is open or a live sink exists)."""
        return not self._shutdown and (self._file is not None or self.live is not None)

    def offer(self, kind: str, build: Build, *, frame: bool = False) -> bool:
        """Queue ``build`` (run in the writer thread); False when dropped (queue full)."""
        with self._cond:
            if self._shutdown:
                return False
            self.offered[kind] += 1
            q = self._frames if frame else self._items
            if len(q) >= self._limits[1 if frame else 0]:
                self.dropped[kind] += 1
                return False
            q.append((kind, build))
            self._cond.notify()
        return True

    def open(self, file: McapFile, limits: Limits, on_finish: Callable[[str], None]) -> None:
        """Write into ``file`` from now on, until ``limits`` or :meth:`finish`."""
        with self._cond:
            if self._file is not None:
                raise RuntimeError("a recording is already being written")
            self.offered.clear()
            self.dropped.clear()
            self.errors = 0
            self.cpu_s = 0.0
            self._file, self._file_limits, self._on_finish, self._stop_reason = file, limits, on_finish, None
            self._cond.notify()

    def finish(self, reason: str) -> None:
        """End the open file once what is queued now is written (the thread closes it)."""
        with self._cond:
            if self._file is not None and self._stop_reason is None:
                self._stop_reason = reason
                self._drain = len(self._items) + len(self._frames)
                self._cond.notify()

    def close(self, timeout: float = 10.0) -> None:
        """Stop the thread (an open file is finished: 'the server shut down')."""
        self.finish("the server shut down")
        with self._cond:
            self._shutdown = True
            self._cond.notify()
        self._thread.join(timeout)
        if self.live is not None:
            self.live.close()

    # ------------------------------------------------------------------ the thread
    def _next(self) -> tuple[str, Build] | None:
        """Small items first (they are cheap), then one frame set."""
        if self._items:
            return self._items.popleft()
        if self._frames:
            return self._frames.popleft()
        return None

    def _loop(self) -> None:
        # no lower scheduling priority for this thread: it holds the GIL between its encodings,
        # and a thread the kernel puts off while holding it would stall the control loop
        while True:
            with self._cond:
                item = self._next()
                while item is None and not self._shutdown and not self._due():
                    self._cond.wait(0.1)
                    item = self._next()
                stopping = self._stop_reason
                if item is None and self._shutdown and self._file is None:
                    return
            if item is not None:
                self._write(item)
            if self._file is not None:
                if stopping is not None:
                    self._drain -= 1
                    if item is None or self._drain < 0:
                        self._end(stopping)
                else:
                    self._check_limits()

    def _due(self) -> bool:
        if self._file is None:
            return False
        return self._stop_reason is not None or time.monotonic() >= self._file_limits.deadline

    def _check_limits(self) -> None:
        f, lim = self._file, self._file_limits
        if f is None or lim is None:
            return
        if f.size_when_closed >= lim.max_bytes:
            self._end("the size limit was reached")
        elif time.monotonic() >= lim.deadline:
            self._end("the duration was reached")

    def _write(self, item: tuple[str, Build]) -> None:
        t0 = time.thread_time()
        try:
            self._build_and_write(item)
        finally:
            self.cpu_s += time.thread_time() - t0

    def _build_and_write(self, item: tuple[str, Build]) -> None:
        kind, build = item
        try:
            messages = build()
        except Exception:  # noqa: BLE001 - one bad item must not end the recording
            self.errors += 1
            if self.errors <= 3:
                log.exception("building a %s message", kind)
            return
        f = self._file
        now = time.time_ns()
        for topic, t_ns, data in messages:
            lim = self._file_limits
            if f is not None and lim is not None and f.size_when_closed + len(data) + 64 > lim.max_bytes:
                self._end("the size limit was reached")  # this message would take the file past it
                f = None
            if f is not None:
                try:
                    f.write(topic, t_ns, data, now)
                except OSError as exc:
                    log.error("writing the recording failed: %s", exc)
                    self._end(f"writing failed: {exc}")
                    f = None
            if self.live is not None:
                try:
                    if self.live.wants(topic):
                        self.live.write(topic, t_ns, data)
                except Exception:  # noqa: BLE001 - the live view is a convenience
                    self.errors += 1
                    if self.errors <= 3:
                        log.exception("live Foxglove stream")

    def _end(self, reason: str) -> None:
        with self._cond:
            f, on_finish = self._file, self._on_finish
            self._file, self._file_limits, self._on_finish, self._stop_reason = None, None, None, None
            # what is still queued belonged to the recording: it is not written
            self._items.clear()
            self._frames.clear()
        if f is None:
            return
        try:
            f.close()
        except OSError as exc:
            log.error("closing the recording failed: %s", exc)
            reason = f"{reason}; closing failed: {exc}"
        if on_finish is not None:
            on_finish(reason)
