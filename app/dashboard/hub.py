"""The hub: the latest immutable part of each service, composed into a snapshot on read.

Services publish their own part (:meth:`Hub.publish`); nobody reaches into a service's
attributes. A :class:`Snapshot` is the parts at one instant; its public form (the state
contract) and its JSON are made once per snapshot, however many readers there are.
Publishing swaps one reference under a condition variable; readers never wait for a service.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from functools import cached_property

from app.contracts.state import StatePublic

from .parts import FramesPart, FusionPart, MotionPart, RunsPart, SetupPart, TeleopPart


@dataclass(frozen=True, eq=False)
class Snapshot:
    """The dashboard at one instant."""

    seq: int
    """Grows with every publication of any part."""
    time: float
    setup: SetupPart
    motion: MotionPart
    frames: FramesPart | None
    runs: RunsPart
    fusion: FusionPart | None
    cameras_unavailable: str | None
    camera_count: int
    teleop: TeleopPart | None = None

    @cached_property
    def public(self) -> StatePublic:
        from .state import public_state

        return public_state(self)

    @cached_property
    def json_bytes(self) -> bytes:
        """The public state as JSON, encoded once (many readers share it); its
        ``joints.read_age_s`` is as of the snapshot (see :meth:`json_at`)."""
        return self.public.model_dump_json().encode()

    @cached_property
    def _age_split(self) -> tuple[bytes, bytes] | None:
        raw = self.json_bytes
        key = b'"read_age_s":'
        i = raw.find(key)
        if i < 0:
            return None
        j = i + len(key)
        k = j
        while k < len(raw) and raw[k:k + 1] not in (b",", b"}"):
            k += 1
        return raw[:j], raw[k:]

    def json_at(self, read_age_s: float) -> bytes:
        """:attr:`json_bytes` with ``joints.read_age_s`` set to ``read_age_s`` [s]: a snapshot
        lasts as long as nothing changes (a robot at rest), the servos are read all the while,
        and the age is the reading's at the moment of sending."""
        split = self._age_split
        if split is None:
            return self.json_bytes
        return split[0] + repr(round(max(0.0, float(read_age_s)), 4)).encode() + split[1]


class Hub:
    """Holds the parts; thread-safe; :meth:`wait` blocks a non-web thread until news."""

    def __init__(self, setup: SetupPart, *, camera_count: int, cameras_unavailable: str | None) -> None:
        """The motion and runs services publish their first parts before anyone reads."""
        self._cond = threading.Condition()
        self._parts: dict = {"setup": setup, "motion": None, "frames": None, "runs": None, "fusion": None,
                             "teleop": None}
        self._seq = 0
        self._snapshot: Snapshot | None = None
        self._camera_count = int(camera_count)
        self._cameras_unavailable = cameras_unavailable
        self._closed = False
        self._listeners: list = []

    def subscribe(self, listener) -> None:
        """Call ``listener(part)`` with every part published from now on, in the publishing
        thread, after the swap (a recorder: it must be quick and must not raise)."""
        self._listeners = [*self._listeners, listener]
        self._reading_monotonic = time.monotonic()

    # ---------------------------------------------------------------- writers
    def publish(self, part: SetupPart | MotionPart | FramesPart | RunsPart | FusionPart | TeleopPart) -> None:
        key = {SetupPart: "setup", MotionPart: "motion", FramesPart: "frames", RunsPart: "runs",
               FusionPart: "fusion", TeleopPart: "teleop"}[type(part)]
        with self._cond:
            self._parts[key] = part
            self._seq += 1
            self._snapshot = None
            self._cond.notify_all()
        for listener in self._listeners:
            listener(part)

    def note_reading(self, monotonic: float) -> None:
        """The servos answered with a reading taken at ``monotonic`` (``time.monotonic()``):
        its age is the state's ``read_age_s`` (the motion service calls this every good read;
        no new snapshot, as a reading at rest changes nothing else)."""
        self._reading_monotonic = float(monotonic)

    def read_age_s(self) -> float:
        """Age of the latest good servo reading [s] (it grows through a bus outage)."""
        return max(0.0, time.monotonic() - self._reading_monotonic)

    def state_json(self) -> tuple[Snapshot, bytes]:
        """The latest snapshot and its JSON with the servo reading's age as of now."""
        snap = self.snapshot()
        return snap, snap.json_at(self.read_age_s())

    def set_cameras_unavailable(self, reason: str | None) -> None:
        with self._cond:
            if reason != self._cameras_unavailable:
                self._cameras_unavailable = reason
                self._seq += 1
                self._snapshot = None
                self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    # ---------------------------------------------------------------- readers
    @property
    def setup(self) -> SetupPart:
        return self._parts["setup"]  # type: ignore[return-value]

    @property
    def motion(self) -> MotionPart:
        return self._parts["motion"]  # type: ignore[return-value]

    @property
    def frames(self) -> FramesPart | None:
        return self._parts["frames"]  # type: ignore[return-value]

    @property
    def runs(self) -> RunsPart:
        return self._parts["runs"]  # type: ignore[return-value]

    @property
    def seq(self) -> int:
        return self._seq

    def snapshot(self) -> Snapshot:
        snap = self._snapshot
        if snap is not None:
            return snap
        with self._cond:
            if self._snapshot is None:
                p = self._parts
                self._snapshot = Snapshot(self._seq, time.time(), p["setup"], p["motion"], p["frames"], p["runs"],
                                          p["fusion"], self._cameras_unavailable, self._camera_count, p["teleop"])
            return self._snapshot

    def wait(self, after_seq: int, timeout: float) -> Snapshot:
        """The snapshot once something newer than ``after_seq`` was published (or at timeout)."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq > after_seq or self._closed, timeout)
        return self.snapshot()
