"""Recordings: an experiment kept as one MCAP file (docs/recording.md).

- :mod:`.topics`: the format, written once: topic names, their schemas, attachments, metadata;
- :mod:`.messages`: what goes on each topic, built from the services' data (pure functions);
- :mod:`.container`: the MCAP file itself (the ``mcap`` package's writer, chunked, flushed);
- :mod:`.writer`: the writer thread fed by bounded queues (drop and count, never block);
- :mod:`.reader`: reading a recording back, a file cut by ``kill -9`` included;
- :mod:`.live`: the same messages live to Foxglove (foxglove-sdk's WebSocket server);
- :mod:`.dataset`: twin datasets and lab recordings as one kind of thing.
"""
