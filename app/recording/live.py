"""The recording's messages live to Foxglove: foxglove-sdk's WebSocket server on loopback.

Channels are advertised as their first message comes (same topics and schemas as the file,
:mod:`.topics`); a message is built only for a topic a Foxglove client subscribes to (the
writer asks :meth:`FoxgloveLive.wants` first), so the live view costs nothing while nobody
watches. The server listens on 127.0.0.1 only: like viser's port it checks no token, so it is
a view with no control that reaches the robot.
"""

from __future__ import annotations

import threading

from . import topics as T


class FoxgloveLive:
    """A live sink for :class:`~.writer.RecordingWriter` (``trirod serve --foxglove-port N``)."""

    def __init__(self, port: int, *, host: str = "127.0.0.1") -> None:
        import foxglove

        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name="trirod", host=host, port=int(port), context=self._context)
        self.port = int(self._server.port)
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()

    def _channel(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            with self._lock:
                ch = self._channels.get(topic)
                if ch is None:
                    s = T.schema_of(topic)
                    schema = self._foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data)
                    ch = self._foxglove.Channel(topic, schema=schema, message_encoding=s.message_encoding,
                                                context=self._context)
                    self._channels[topic] = ch
        return ch

    def advertise(self, topics) -> None:
        """Offer these topics to Foxglove clients now (before their first message)."""
        for topic in topics:
            self._channel(topic)

    def wants(self, topic: str) -> bool:
        return self._channel(topic).has_sinks()

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self._channel(topic).log(data, log_time=int(log_time_ns))

    def close(self) -> None:
        self._server.stop()
