"""A recording served as the dashboard (``trirod replay FILE``): the robot and cameras of then.

:class:`Replay` loads the file (:mod:`app.recording.reader`: the servo readings as arrays, the
frames still encoded) and keeps a clock that can play, pause, seek and change speed.
:class:`ReplayRobot` and :class:`ReplayCameras` are the services' :class:`RobotDriver` and
:class:`CameraSource` over it: the motion service reads the servos as they were at the
clock's time, the previews and the estimation runs get the frames of that time. Nothing can
command a robot: a goal is refused by the driver, and the motion routes answer 409 before
that (:data:`REPLAY_REFUSAL`).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np

from app.contracts.recordings import ReplayPublic
from app.recording import reader as R
from app.recording import topics as T
from app.recording.messages import decode_image
from hardware.errors import SafetyRefusal
from hardware.safety import SafetyLimits
from model.errors import InvalidRequest

from .interfaces import ServoReading

REPLAY_REFUSAL = "a replay cannot command a robot"
REPLAY_PROFILE_ACCELERATION = SafetyLimits().stream_acceleration
"""A recording does not say which profile its servos followed: the fastest the servo layer
sets (the stream's), so that the replayed currents' inertia term is never trusted beyond it."""
MAX_SPEED = 10.0


class Replay:
    """A recording in memory and its clock (thread-safe)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.info = R.Scan()
        servos: list[tuple[int, dict]] = []
        frames: list[tuple[int, dict[str, bytes]]] = []
        decode = R.Decoder()
        pending: dict[int, dict[str, bytes]] = {}
        for m in R.scan(self.path, info=self.info):
            if m.topic == T.SERVOS:
                servos.append((m.log_time, m.json()))
            elif m.topic.startswith("/cameras/") and m.topic.endswith("/image"):
                pending.setdefault(m.log_time, {})[m.topic[len("/cameras/"):-len("/image")]] = bytes(decode(m).data)
        self.config, self.cameras, self.calibration_extra = R.recording_setup(self.info)
        names = [c.name for c in self.cameras]
        frames = sorted((t, f) for t, f in pending.items() if all(n in f for n in names))
        if not servos:
            raise InvalidRequest(f"{self.path}: no servo readings ({T.SERVOS}): nothing to replay")
        servos.sort(key=lambda x: x[0])
        self.servo_t = np.array([t for t, _ in servos], dtype=np.int64)
        col = lambda key: np.array([d[key] for _, d in servos], dtype=float)  # noqa: E731
        self.q, self.velocity, self.current, self.temperature = (col("positions_rad"), col("velocities_rad_s"),
                                                                 col("currents_a"), col("temperatures_c"))
        self.frame_t = np.array([t for t, _ in frames], dtype=np.int64)
        self.frames = [f for _, f in frames]
        self.camera_names = names
        starts = [int(self.servo_t[0])] + ([int(self.frame_t[0])] if len(frames) else [])
        ends = [int(self.servo_t[-1])] + ([int(self.frame_t[-1])] if len(frames) else [])
        self.t0 = min(starts)
        self.duration_s = (max(ends) - self.t0) * 1e-9
        self._lock = threading.Lock()
        self._playing = True
        self._speed = 1.0
        self._position = 0.0
        self._since = time.monotonic()

    # ------------------------------------------------------------------ the clock
    def position(self) -> float:
        """Seconds since the recording's start at this instant (stops at its end)."""
        with self._lock:
            p = self._position + (self._speed * (time.monotonic() - self._since) if self._playing else 0.0)
        return min(max(p, 0.0), self.duration_s)

    def control(self, *, playing: bool | None = None, speed: float | None = None,
                position_s: float | None = None) -> ReplayPublic:
        with self._lock:
            now = time.monotonic()
            if self._playing:
                self._position += self._speed * (now - self._since)
            self._since = now
            self._position = min(max(self._position, 0.0), self.duration_s)
            if position_s is not None:
                if not (0.0 <= position_s <= self.duration_s + 1e-9):
                    raise InvalidRequest(f"position_s: expected 0 to {self.duration_s:.3f} s, got {position_s}")
                self._position = float(position_s)
            if speed is not None:
                if not (0.0 < speed <= MAX_SPEED):
                    raise InvalidRequest(f"speed: expected more than 0 and at most {MAX_SPEED:g}, got {speed}")
                self._speed = float(speed)
            if playing is not None:
                if playing and self._position >= self.duration_s:
                    self._position = 0.0  # play at the end: from the start again
                self._playing = bool(playing)
        return self.status()

    def status(self) -> ReplayPublic:
        p = self.position()
        with self._lock:
            playing = self._playing and p < self.duration_s
            speed = self._speed
        return ReplayPublic(file=self.path.name, duration_s=self.duration_s, position_s=p, playing=playing, speed=speed,
                            started_at=self.t0 * 1e-9, frames=len(self.frames), servo_readings=len(self.servo_t))

    # ------------------------------------------------------------------ what was then
    def _now_ns(self) -> int:
        return self.t0 + int(self.position() * 1e9)

    def servo_index(self) -> int:
        return max(0, int(np.searchsorted(self.servo_t, self._now_ns(), side="right")) - 1)

    def frame_index(self) -> int | None:
        if not len(self.frame_t):
            return None
        return max(0, int(np.searchsorted(self.frame_t, self._now_ns(), side="right")) - 1)

    def frame_set(self, index: int) -> list[np.ndarray]:
        f = self.frames[index]
        return [decode_image(f[n]) for n in self.camera_names]

    def watch(self, on_new_frames, stop: threading.Event, period: float = 0.05) -> None:
        """Call ``on_new_frames()`` whenever the clock reaches another frame set (a thread)."""
        last = None
        while not stop.wait(period):
            k = self.frame_index()
            if k != last:
                last = k
                on_new_frames()


class ReplayRobot:
    """:class:`~app.dashboard.interfaces.RobotDriver` over a replay: the servos as recorded."""

    simulated = False
    replayed = True

    def __init__(self, replay: Replay) -> None:
        self.replay = replay
        self.name = f"replay of {replay.path.name}"

    def read(self) -> ServoReading:
        r, k = self.replay, self.replay.servo_index()
        return ServoReading(q=r.q[k].copy(), velocity=r.velocity[k].copy(), current=r.current[k].copy(),
                            temperature=r.temperature[k].copy(), timestamp=time.monotonic(), stopped=False,
                            stop_reason="", profile_acceleration=REPLAY_PROFILE_ACCELERATION)

    def send_goal(self, q: np.ndarray) -> None:
        raise SafetyRefusal(REPLAY_REFUSAL)

    def emergency_stop(self, reason: str) -> None:
        """Nothing to stop: the replay's servos are a file."""

    def reset(self) -> None:
        """Nothing to reset."""

    def set_external_load(self, force: np.ndarray) -> None:
        raise ValueError(REPLAY_REFUSAL)

    def external_load(self) -> np.ndarray | None:
        return None

    def close(self) -> None:
        """Nothing to release."""

    def command_lattice(self) -> tuple[float, np.ndarray] | None:
        return None


class ReplayCameras:
    """:class:`~app.dashboard.interfaces.CameraSource` over a replay: the frames of the clock's time."""

    def __init__(self, replay: Replay) -> None:
        if not replay.frames:
            raise InvalidRequest(f"{replay.path}: no camera frames")
        self.replay = replay
        self.count = len(replay.camera_names)
        first = replay.frame_set(0)[0]
        self.size = (int(first.shape[1]), int(first.shape[0]))

    def grab(self) -> list[np.ndarray]:
        k = self.replay.frame_index()
        return self.replay.frame_set(0 if k is None else k)

    def preview(self, width: int) -> list[np.ndarray]:
        k = self.replay.frame_index() or 0
        reduce = 1
        while reduce < 8 and self.size[0] // (2 * reduce) >= width:
            reduce *= 2
        out = []
        for n in self.replay.camera_names:
            img = decode_image(self.replay.frames[k][n], reduce=reduce)
            h, w = img.shape[:2]
            if w > width:
                img = cv2.resize(img, (int(width), int(round(h * width / w))), interpolation=cv2.INTER_AREA)
            out.append(img)
        return out

    def close(self) -> None:
        """Nothing to release."""


def build_replay_setup(path: str | Path):
    """The :class:`~app.dashboard.setup.Setup` of a replay: the recording's configuration and
    calibration (its attachments), its servos and its frames."""
    from .interfaces import Unavailable
    from .setup import Setup, estimators_unavailable

    replay = Replay(path)
    cameras = ReplayCameras(replay) if replay.frames else Unavailable("cameras", "the recording has no frames")
    entry = replay.calibration_extra.get("calibration")
    return Setup(
        config=replay.config, config_source=f"{replay.path.name} ({T.ATTACH_CONFIG})", robot=ReplayRobot(replay),
        cameras=cameras, calibration=list(replay.cameras),
        calibration_source=f"{replay.path.name} ({T.ATTACH_CALIBRATION})",
        estimators_unavailable=estimators_unavailable(),
        description=f"replay of {replay.path.name} ({replay.duration_s:.1f} s, {len(replay.frames)} frame sets)",
        calibration_entry=entry if isinstance(entry, dict) else None, replay=replay,
    )
