"""Reading a recording back: topics, counts, the JSON records, the frames, the attachments.

One linear pass over the file (:func:`scan`) with the ``mcap`` package's stream reader: it
needs no summary, so a file cut by ``kill -9`` reads back to its last complete chunk (the
partial record at its end is where the pass stops, and :attr:`Scan.cut` says so). Foxglove's
protobuf messages are decoded by ``mcap-protobuf-support`` from the schema in the file.
"""

from __future__ import annotations

import json
import struct
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from model.errors import InvalidRequest

from . import topics as T


@dataclass(frozen=True, eq=False)
class Recorded:
    """One message of a recording."""

    topic: str
    log_time: int
    """[ns] Unix time."""
    publish_time: int
    data: bytes
    schema: Schema | None

    @property
    def t(self) -> float:
        """The log time [s], Unix."""
        return self.log_time * 1e-9

    def json(self) -> Any:
        return json.loads(self.data)


@dataclass
class Scan:
    """What one pass found besides the messages."""

    counts: Counter = field(default_factory=Counter)
    first_ns: dict[str, int] = field(default_factory=dict)
    last_ns: dict[str, int] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    """topic -> schema name."""
    complete: bool = False
    """The file ends with its footer (closed cleanly)."""
    cut: bool = False
    """The pass stopped at a partial record: the file was cut (a crash, ``kill -9``)."""


def _open(path: str | Path):
    p = Path(path)
    if not p.is_file():
        raise InvalidRequest(f"recording not found: {p}")
    return open(p, "rb")


def scan(path: str | Path, topics: Iterable[str] | None = None, info: Scan | None = None) -> Iterator[Recorded]:
    """The messages of ``path`` (of ``topics`` only, if given) in file order; ``info`` is
    filled as the pass goes (counts, attachments, metadata, complete or cut)."""
    wanted = None if topics is None else set(topics)
    info = info if info is not None else Scan()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with _open(path) as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        continue
                    topic = ch.topic
                    info.counts[topic] += 1
                    info.first_ns.setdefault(topic, record.log_time)
                    info.last_ns[topic] = max(info.last_ns.get(topic, 0), record.log_time)
                    if wanted is None or topic in wanted:
                        yield Recorded(topic, record.log_time, record.publish_time, record.data,
                                       schemas.get(ch.schema_id))
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    if record.schema_id in schemas:
                        info.schemas[record.topic] = schemas[record.schema_id].name
                elif isinstance(record, Attachment):
                    info.attachments[record.name] = bytes(record.data)
                elif isinstance(record, Metadata):
                    info.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    info.complete = True
        except InvalidMagic:
            if not info.counts and not schemas:
                raise InvalidRequest(f"{path}: not an MCAP file") from None
            info.cut = True  # the closing magic is missing: cut just before the end
        except (EndOfFile, McapError, struct.error, EOFError, ValueError):
            info.cut = True


def summarize(path: str | Path) -> Scan:
    """Counts per topic, times, attachments and metadata (one pass, nothing kept)."""
    info = Scan()
    for _ in scan(path, topics=(), info=info):
        pass
    return info


class Decoder:
    """Foxglove's protobuf messages decoded from the schema carried in the file."""

    def __init__(self) -> None:
        from mcap_protobuf.decoder import DecoderFactory

        self._factory = DecoderFactory()
        self._cache: dict[int, Any] = {}

    def __call__(self, message: Recorded) -> Any:
        schema = message.schema
        if schema is None:
            raise InvalidRequest(f"{message.topic}: a message without a schema")
        fn = self._cache.get(id(schema))
        if fn is None:
            fn = self._factory.decoder_for("protobuf", schema)
            if fn is None:
                raise InvalidRequest(f"{message.topic}: not a protobuf message ({schema.encoding})")
            self._cache[id(schema)] = fn
        return fn(message.data)


@dataclass(frozen=True, eq=False)
class FrameSet:
    """One capture: its record (``/captures``) and each camera's encoded frame."""

    log_time: int
    record: dict[str, Any]
    frames: dict[str, bytes]
    """camera name -> JPEG or PNG bytes."""
    truth: dict[str, Any] | None = None

    @property
    def time(self) -> float:
        """Unix time of the frames [s]."""
        return float(self.record["time"]) if "time" in self.record else self.log_time * 1e-9

    def images(self, cameras: Iterable[str]) -> list:
        """The decoded 8-bit frames in the order of ``cameras`` (the calibration's)."""
        from .messages import decode_image

        missing = [c for c in cameras if c not in self.frames]
        if missing:
            raise InvalidRequest(f"capture {self.record['capture']}: no frame of camera {missing[0]!r}")
        return [decode_image(self.frames[c]) for c in cameras]


def frame_sets(path: str | Path, *, info: Scan | None = None, reference: bool = False) -> Iterator[FrameSet]:
    """The captures of a recording in order, each with its frames (and the twin's truth, when
    the recording has it; a twin's truth is written before its frames). ``reference``: the
    unloaded references' frames instead, each set's record then a ``/reference`` record."""
    decode = Decoder()
    head = T.REFERENCE if reference else T.CAPTURES
    prefix = "/reference/" if reference else "/cameras/"
    records: dict[int, dict] = {}
    frames: dict[int, dict[str, bytes]] = defaultdict(dict)
    truths: dict[int, dict] = {}
    for m in scan(path, info=info):
        if m.topic == head:
            records[m.log_time] = m.json()
        elif m.topic.startswith(prefix) and m.topic.endswith("/image"):
            img = decode(m)
            frames[m.log_time][m.topic[len(prefix):-len("/image")]] = bytes(img.data)
        elif m.topic == T.TRUTH and not reference:
            doc = m.json()
            truths[int(doc["capture"])] = doc
        else:
            continue
        rec = records.get(m.log_time)
        if rec is None:
            continue
        got = frames.get(m.log_time, {})
        if all(n in got for n in rec["cameras"]):
            del records[m.log_time]
            truth = None if reference else truths.get(int(rec["capture"]))
            yield FrameSet(m.log_time, rec, frames.pop(m.log_time), truth)


def read_json(path: str | Path, topics: Iterable[str]) -> dict[str, list[tuple[int, Any]]]:
    """Every JSON record of ``topics`` as (log time [ns], document), per topic, in file order."""
    out: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    for m in scan(path, topics=out.keys()):
        out[m.topic].append((m.log_time, m.json()))
    return out


def recording_setup(info: Scan, *, calib: str | Path | None = None, config: str | Path | None = None):
    """The robot configuration and cameras a recording was made with (its attachments), each
    replaced by a file when given (a better calibration): (config, cameras, cameras' extra)."""
    import tempfile

    from model import load_config
    from model.imaging.camera import cameras_from_dict, load_camera_file

    if config is not None:
        cfg = load_config(config)
    elif T.ATTACH_CONFIG in info.attachments:
        with tempfile.NamedTemporaryFile("wb", suffix=".toml", delete=False) as fh:
            fh.write(info.attachments[T.ATTACH_CONFIG])
        try:
            cfg = load_config(fh.name)
        finally:
            Path(fh.name).unlink(missing_ok=True)
    else:
        cfg = load_config(None)
    if calib is not None:
        cams, extra = load_camera_file(calib)
    elif T.ATTACH_CALIBRATION in info.attachments:
        data = json.loads(info.attachments[T.ATTACH_CALIBRATION])
        cams, extra = cameras_from_dict(data), {k: v for k, v in data.items() if k != "cameras"}
    else:
        raise InvalidRequest("the recording holds no camera calibration: pass --calib CAMS.json")
    return cfg, cams, extra
