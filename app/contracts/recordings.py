"""A recording (``/api/recordings``): what may be asked for, and what is told about one."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BeforeValidator, Field
from pydantic import Strict as StrictTypes

from .common import Public, Strict, integral

ImageEncoding = Literal["jpeg", "png"]
RecordingStatus = Literal["recording", "done", "interrupted", "removed"]
RECORDING_MAX_S = 3600.0
DEFAULT_MAX_BYTES = 4 * 1024**3
MIN_BYTES = 1024 * 1024
DEFAULT_JPEG_QUALITY = 95
"""Frames as JPEG at 95: a frame's compression moves an offline estimate of it by at most
about 0.06 sigma from the live one, 0.08 where the recording starts inside a tracking run
(quality 90: 0.08 to 0.10, the target's limit; PNG: none, bit for bit), for about 320 kB and 9 ms a full-resolution twin frame (quality 90: 120 kB and
7 ms; the sensor noise is what the extra bytes keep)."""


class RecordingCreate(Strict):
    """``POST /api/recordings``: one MCAP file in the data directory (docs/recording.md)."""

    duration_s: float = Field(60.0, gt=0, le=RECORDING_MAX_S, description="the recording ends after this [s]")
    max_bytes: Annotated[int, BeforeValidator(integral), StrictTypes()] = Field(
        DEFAULT_MAX_BYTES, ge=MIN_BYTES, le=1024**4, description="the recording ends before the file grows past this "
                                                                 "[bytes]")
    image_encoding: ImageEncoding = Field("jpeg", description="camera frames as JPEG (about 9 ms and 320 kB a "
                                                               "full-resolution frame at quality 95) or lossless PNG (about "
                                                               "170 ms and 1.6 MB: frames drop at camera rate)")
    jpeg_quality: Annotated[int, BeforeValidator(integral), StrictTypes()] = Field(
        DEFAULT_JPEG_QUALITY, ge=50, le=100, description="JPEG quality (image_encoding jpeg)")
    frame_rate_hz: float = Field(3.0, ge=0, le=30, description="full-resolution frames are taken at least this "
                                                               "often while nothing else takes them (a tracking run "
                                                               "takes them at camera rate); 0: only those")


class RecordingPublic(Public):
    """One recording: its file, where it stands, what it holds."""

    id: str
    status: RecordingStatus
    file: str
    """The file's name in the data directory's ``recordings/`` folder."""
    download_url: str
    started_at: float
    """Unix time [s]."""
    finished_at: float | None = None
    elapsed_s: float
    duration_s: float
    max_bytes: int
    bytes: int
    image_encoding: ImageEncoding
    frame_rate_hz: float = 0.0
    messages: dict[str, int] = Field(default_factory=dict)
    """Messages written per topic."""
    dropped: dict[str, int] = Field(default_factory=dict)
    """Items dropped per kind because the writer fell behind (never the control loop's wait)."""
    writer_cpu_s: float = 0.0
    """CPU seconds the writer thread spent on this recording (encoding images, messages, writing)."""
    stop_reason: str = ""


class RecordingsPublic(Public):
    data: list[RecordingPublic]
    count: int


__all__ = ["ImageEncoding", "RecordingCreate", "RecordingPublic", "RecordingStatus", "RecordingsPublic",
           "ReplayControl", "ReplayPublic"]


class ReplayControl(Strict):
    """``PUT /api/replay``: any of play/pause, speed, position."""

    playing: bool | None = None
    speed: float | None = Field(None, gt=0, le=10.0, description="times the recorded pace")
    position_s: float | None = Field(None, ge=0, description="seconds from the recording's start")


class ReplayPublic(Public):
    """A replayed recording and its clock."""

    file: str
    duration_s: float
    position_s: float
    playing: bool
    speed: float
    started_at: float
    """Unix time of the recording's start [s]."""
    frames: int
    servo_readings: int
