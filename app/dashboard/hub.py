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
        """The public state as JSON, encoded once (many readers share it)."""
        return self.public.model_dump_json().encode()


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

    # ---------------------------------------------------------------- writers
    def publish(self, part: SetupPart | MotionPart | FramesPart | RunsPart | FusionPart | TeleopPart) -> None:
        key = {SetupPart: "setup", MotionPart: "motion", FramesPart: "frames", RunsPart: "runs",
               FusionPart: "fusion", TeleopPart: "teleop"}[type(part)]
        with self._cond:
            self._parts[key] = part
            self._seq += 1
            self._snapshot = None
            self._cond.notify_all()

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
