"""The MCAP file of a recording: the ``mcap`` package's writer, chunked and flushed often.

Messages go into chunks (LZ4: cheap, and JPEG frames do not compress anyway); a chunk is
written out when it holds ``chunk_size`` bytes or is ``flush_period_s`` old, and the file is
flushed to the operating system then. A process killed by SIGKILL therefore leaves a file that
reads back to its last complete chunk (:mod:`.reader`); only a clean :meth:`McapFile.close`
writes the summary (indexes, statistics) that lets readers seek.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from pathlib import Path

from mcap.writer import CompressionType, Writer

from . import topics as T

CHUNK_SIZE = 4 * 1024 * 1024
"""Uncompressed bytes of a chunk before it is written (a few full-resolution JPEG pairs)."""
FLUSH_PERIOD_S = 0.5
"""A chunk is written at least this often [s]: at most this much is lost to a kill -9."""


class _Counting:
    """A file that counts the bytes written to it (the size limit is exact, not a guess)."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "xb")
        self.count = 0

    def write(self, data) -> int:
        n = self._f.write(data)
        self.count += n
        return n

    def tell(self) -> int:
        return self.count

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class McapFile:
    """One recording being written; channels are registered on a topic's first message."""

    def __init__(self, path: str | Path, *, chunk_size: int = CHUNK_SIZE, flush_period_s: float = FLUSH_PERIOD_S,
                 compression: CompressionType = CompressionType.LZ4) -> None:
        self.path = Path(path)
        self._out = _Counting(self.path)
        self._writer = Writer(self._out, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile=T.PROFILE, library="trirod")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._pending = 0
        """Message bytes in the chunk not yet written."""
        self._summary = 512
        self._chunks = 0
        """What closing the file will add: the schemas and channels again, the indexes, the footer."""
        self._chunk_size = int(chunk_size)
        self._flush_period = float(flush_period_s)
        self._last_flush = time.monotonic()
        self.counts: Counter = Counter()
        self._lock = threading.Lock()
        self.closed = False

    @property
    def size(self) -> int:
        """Bytes in the file now plus those of the chunk in progress [bytes]."""
        return self._out.count + self._pending

    @property
    def size_when_closed(self) -> int:
        """:attr:`size` plus what closing adds (the summary), about [bytes]: a size limit holds."""
        # an incompressible chunk grows a little in LZ4's framing: 1 % and a header a chunk
        return self._out.count + self._pending * 101 // 100 + self._summary + 64 * (1 + self._chunks)

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = T.schema_of(topic)
            sid = self._schemas.get(schema.name + schema.encoding)
            if sid is None:
                sid = self._writer.register_schema(schema.name, schema.encoding, schema.data)
                self._summary += len(schema.data) + len(schema.name) + 64
                self._schemas[schema.name + schema.encoding] = sid
            cid = self._channels[topic] = self._writer.register_channel(topic, schema.message_encoding, sid)
            self._summary += 2 * len(topic) + 128  # the channel again, its statistics and index offsets
        return cid

    def write(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        self._writer.add_message(self._channel(topic), int(log_time_ns), data,
                                 int(log_time_ns if publish_time_ns is None else publish_time_ns),
                                 sequence=self.counts[topic])
        with self._lock:
            self.counts[topic] += 1
        self._pending += len(data) + 31 + 16  # the message record and its index entry
        if self._pending > self._chunk_size:
            self._pending = 0  # the writer has just written the chunk out
            self._chunks += 1
        if time.monotonic() - self._last_flush >= self._flush_period:
            self.flush()

    def message_counts(self) -> dict[str, int]:
        """Messages written per topic (any thread)."""
        with self._lock:
            return dict(self.counts)

    def attach(self, name: str, media_type: str, data: bytes, t_ns: int) -> None:
        self._writer.add_attachment(create_time=int(t_ns), log_time=int(t_ns), name=name, media_type=media_type,
                                    data=data)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def flush(self) -> None:
        """Write the chunk in progress and hand everything to the operating system."""
        if self._pending:
            self._chunks += 1
        self._writer.flush()
        self._pending = 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Finish the file (summary and footer) and close it."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._out.close()
