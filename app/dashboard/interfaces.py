"""What the services drive, as small protocols: the robot and the cameras.

Implementations live where their domain lives (``hardware/`` for the robot and real
cameras, ``model.imaging.twin`` for simulated images); :mod:`.devices` adapts them and
:mod:`.setup` composes them. All quantities are SI (radians, newtons, metres, seconds).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, eq=False)
class ServoReading:
    """One reading of the three servos."""

    q: np.ndarray
    """Present joint angles (3,) [rad]."""
    velocity: np.ndarray
    """Joint speeds (3,) [rad/s]."""
    current: np.ndarray
    """Motor currents in the sense of growing q (3,) [A]."""
    temperature: np.ndarray
    """Servo temperatures (3,) [degC]."""
    timestamp: float
    """``time.monotonic()`` of the reading [s]."""
    stopped: bool
    """The servo layer has latched a stop (alert, overload, comm failures, emergency stop)."""
    stop_reason: str
    profile_acceleration: float | None = None
    """The servos' Profile Acceleration at this reading [rad/s^2] (the goals' or the stream's):
    the motion service re-plans their goal every period, so the shaft's acceleration at a
    reading is known only within it (the force stream's inverse servo model uses it). A replay
    gives the stream's (the fastest); None: one goal followed to its end (the readings' own
    acceleration is then trusted)."""


@runtime_checkable
class RobotDriver(Protocol):
    """Three position-controlled joints."""

    name: str
    """Short description shown in the UI (e.g. 'simulated XM430 x3')."""
    simulated: bool
    """True when the robot is the simulator (its load can be set: :meth:`set_external_load`)."""
    replayed: bool
    """True when the joints come from a recording (``trirod replay``): nothing is commanded, the
    goal and the setpoint follow the recorded joints."""

    def read(self) -> ServoReading:
        """A fresh reading. Raises a ``TriRodError`` when the bus does not answer."""

    def send_goal(self, q: np.ndarray) -> None:
        """Send one setpoint (3,) [rad], already checked and a small step from present.

        Raises ``SafetyRefusal`` (the servo layer's guard said no) or another ``TriRodError``
        (a failed transaction: the setpoint may be sent again)."""

    def emergency_stop(self, reason: str) -> None:
        """Stop at once (torque off on a real robot). Never raises."""

    def reset(self) -> None:
        """Leave the stopped state and hold the present position (reconnects a lost bus)."""

    def set_external_load(self, force: np.ndarray) -> None:
        """The force on a simulated robot's sphere [N]; ``ValueError`` on a real robot."""

    def external_load(self) -> np.ndarray | None:
        """The force on a simulated robot's sphere [N]; None on a real robot."""

    def set_spring_wall(self, wall) -> None:
        """A spring wall (:class:`model.mechanics.contact.SpringWall`) in a simulated robot's
        world, or None; ``ValueError`` on a real robot."""

    def spring_wall(self):
        """The simulated world's spring wall (None: none, or a real robot)."""

    def hung_load(self) -> np.ndarray | None:
        """The load set by :meth:`set_external_load` alone [N] (:meth:`external_load` adds a wall's push)."""

    def set_streaming(self, on: bool) -> None:
        """The servos follow a stream of setpoints (``on``) or goals (their profiles differ).
        Raises a ``TriRodError`` when the bus does not answer."""

    def close(self) -> None:
        """Release the hardware (torque off)."""

    def command_lattice(self) -> tuple[float, np.ndarray] | None:
        """(step [rad], origin (3,) [rad]) of the joint angles a goal reaches exactly (servo
        ticks); None: any angle (the vision-corrected positioning then leaves the rounding to it)."""


@dataclass(frozen=True, eq=False)
class Capture:
    """Full-resolution frames of every camera, taken together, and when."""

    images: tuple[np.ndarray, ...] = field(repr=False)
    """8-bit grayscale images (H, W), in calibration order (read-only)."""
    time: float
    """Unix time of the exposure [s]."""
    monotonic: float
    """``time.monotonic()`` of the exposure [s]."""
    q_measured: np.ndarray | None = None
    """The joints the servos read during the exposure (the mean of the readings before and
    after it) [rad]: a tracked frame's fit starts there."""


@runtime_checkable
class CameraSource(Protocol):
    """Images of the robot, one per camera, in calibration order."""

    count: int
    """Number of cameras."""
    size: tuple[int, int]
    """(width, height) of the full frames [px]."""

    def grab(self) -> list[np.ndarray]:
        """Full-resolution 8-bit grayscale images (H, W), for the estimators (thread-safe)."""

    def preview(self, width: int) -> list[np.ndarray]:
        """Images about ``width`` px wide, cheaply, for the live panels (thread-safe)."""

    def close(self) -> None: ...


@dataclass(frozen=True)
class Unavailable:
    """Why a part of the dashboard is missing (the API answers 503 with this)."""

    what: str
    reason: str

    def __str__(self) -> str:
        return f"{self.what} not available: {self.reason}"
