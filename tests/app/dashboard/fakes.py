"""Fakes of the services' outside world: a robot driver and a camera source, both in memory."""

from __future__ import annotations

import threading
import time

import numpy as np

from app.dashboard.interfaces import ServoReading
from hardware.errors import CommTimeout, SafetyRefusal


class FakeRobot:
    """Three joints that follow their goal at ``speed`` [rad/s]; faults on demand."""

    name = "fake robot"
    replayed = False

    def __init__(self, q0=(0.0, 0.0, 0.0), *, speed: float = 10.0, simulated: bool = True) -> None:
        self.simulated = simulated
        self.q = np.asarray(q0, dtype=float).copy()
        self.goal = self.q.copy()
        self.speed = speed
        self.t = time.monotonic()
        self.lock = threading.Lock()
        self.read_fails = False
        """Every read raises (a lost bus)."""
        self.send_fails = 0
        """The next so many sends raise a timeout (a lost packet)."""
        self.refuse_sends = False
        self.latched = ""
        """Non-empty: the servo layer has stopped on its own with this reason."""
        self.stops: list[str] = []
        self.resets = 0
        self.reset_fails = False
        self.load = np.zeros(3)
        self.sent: list[np.ndarray] = []
        self.streaming = False
        """The servos' stream profile is on (set_streaming)."""
        self.stream_fails = False

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self.t = now - self.t, now
        if self.latched or self.stops:  # torque off: the joints stay
            return
        step = np.clip(self.goal - self.q, -self.speed * dt, self.speed * dt)
        self.q = self.q + step

    def read(self) -> ServoReading:
        with self.lock:
            if self.read_fails:
                raise CommTimeout("no answer from servo 1 (fake)")
            self._advance()
            moving = np.abs(self.goal - self.q) > 1e-12
            return ServoReading(self.q.copy(), np.where(moving, self.speed, 0.0), np.zeros(3), np.full(3, 36.0),
                                time.monotonic(), bool(self.latched), self.latched)

    def send_goal(self, q) -> None:
        with self.lock:
            if self.send_fails > 0:
                self.send_fails -= 1
                raise CommTimeout("lost goal packet (fake)")
            if self.refuse_sends:
                raise SafetyRefusal("goal refused (fake guard)")
            self.goal = np.asarray(q, dtype=float).copy()
            self.sent.append(self.goal.copy())

    def emergency_stop(self, reason: str) -> None:
        self.stops.append(reason)

    def reset(self) -> None:
        if self.reset_fails:
            raise CommTimeout("the bus is still gone (fake)")
        self.resets += 1
        self.latched = ""
        self.stops.clear()

    def set_external_load(self, force) -> None:
        if not self.simulated:
            raise ValueError("not simulated")
        self.load = np.asarray(force, dtype=float)

    def external_load(self):
        return self.load.copy() if self.simulated else None

    def hung_load(self):
        return self.external_load()

    def set_spring_wall(self, wall) -> None:
        self.wall = wall

    def spring_wall(self):
        return getattr(self, "wall", None)

    def set_streaming(self, on: bool) -> None:
        if self.stream_fails:
            raise CommTimeout("no answer while writing the profile (fake)")
        self.streaming = bool(on)

    def close(self) -> None:
        pass


class FakeCameras:
    """Two cameras of ``size`` showing a constant image; counts grabs."""

    def __init__(self, size=(320, 240), count: int = 2) -> None:
        self.size = size
        self.count = count
        self.grabs = 0
        self.fail = False

    def grab(self):
        if self.fail:
            raise RuntimeError("camera unplugged (fake)")
        self.grabs += 1
        w, h = self.size
        return [np.full((h, w), 20 + 10 * i, np.uint8) for i in range(self.count)]

    def preview(self, width: int):
        w, h = self.size
        f = min(1.0, width / w)
        return [np.full((int(h * f), int(w * f)), 20, np.uint8) for _ in range(self.count)]

    def close(self) -> None:
        pass


def make_hub():
    """A hub with the default robot and its nominal cameras (services publish the rest)."""
    from app.dashboard.hub import Hub
    from app.dashboard.parts import SetupPart
    from model import DEFAULT_CONFIG
    from model.imaging.camera import default_cameras

    return Hub(SetupPart(DEFAULT_CONFIG, "defaults", False, tuple(default_cameras(width=320, height=240)),
                         "nominal"), camera_count=2, cameras_unavailable=None)


def started_motion(robot, *, config=None, rate_hz: float = 200.0, max_joint_speed: float = np.radians(90.0)):
    """(hub, motion): a hub (``config`` in its setup, default the default robot's) and a motion
    service on ``robot``, its first part published and its threads started; close it after."""
    from dataclasses import replace

    from app.dashboard.motion import MotionService

    hub = make_hub()
    if config is not None:
        hub.publish(replace(hub.setup, config=config))
    motion = MotionService(hub, robot, rate_hz=rate_hz, max_joint_speed=max_joint_speed)
    hub.publish(motion.initial_part())
    motion.start()
    return hub, motion


def half_twin_and_joints(q: np.ndarray):
    """(twin, its unloaded joints estimate at ``q``): the noise-free-model twin at half
    resolution (1280 x 960), for the estimator tests; the estimate is reliable."""
    from model import DEFAULT_CONFIG
    from model.estimation import estimate_joints
    from model.imaging.camera import default_cameras
    from model.imaging.twin import make_twin, twin_images

    twin = make_twin(1, perturb=False, nominal_cameras=default_cameras(width=1280, height=960))
    est = estimate_joints(twin_images(twin, q, rng=1), twin.nominal_cameras, DEFAULT_CONFIG, q0=q)
    assert est.reliable, est.message
    return twin, est
