"""Safety limits and the goal check (design.md section 4), as pure functions of the data.

Before any goal reaches a servo it must be finite, inside the joint box, within a step
of the present position, within the speed bound since the previous goal, and inside
the model's safe region (a pluggable callable). A refusal raises
:class:`~hardware.errors.SafetyRefusal` naming the joint and the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.errors import ConfigError

from .errors import SafetyRefusal
from .loads import SafeRegion


@dataclass(frozen=True)
class SafetyLimits:
    """Bounds the servo layer enforces (SI units, radians)."""

    joint_min: float = 0.0
    """Lower end of the joint box [rad] (the model's ``joint_min``)."""
    joint_max: float = math.pi / 2
    """Upper end of the joint box [rad]."""
    max_step: float = math.radians(10.0)
    """Largest |goal - present position| per goal and joint [rad]."""
    max_speed: float = math.radians(90.0)
    """Largest commanded speed between successive goals [rad/s]; also the Profile Velocity."""
    max_acceleration: float = math.radians(1200.0)
    """Profile Acceleration [rad/s^2]."""
    stream_acceleration: float = math.radians(20000.0)
    """Profile Acceleration while the servos follow a stream of setpoints [rad/s^2] (a master's
    hand at the control rate): each goal is reached within a period or two (with the goal
    profile's 1200 deg/s^2 a 1 Hz sinusoid of 10 mm lags by 2 deg); the stream's own speed
    bound and the step and speed checks below still hold."""
    current_limit: float = 1.5
    """Current Limit written to the servos [A] (XM430-W210 maximum 3.2 A)."""
    temperature_max: float = 70.0
    """Torque off above this temperature [degC] (the servo's own limit is 80)."""
    voltage_min: float = 10.0
    """Torque off below this supply voltage [V]."""
    voltage_max: float = 14.8
    """Torque off above this supply voltage [V]."""
    max_comm_failures: int = 5
    """Torque off after this many failed bus transactions in a row."""

    def __post_init__(self) -> None:
        values = {k: getattr(self, k) for k in ("joint_min", "joint_max", "max_step", "max_speed",
                                               "max_acceleration", "stream_acceleration", "current_limit",
                                               "temperature_max",
                                               "voltage_min", "voltage_max")}
        for name, v in values.items():
            if not math.isfinite(v):
                raise ConfigError(f"{name}: must be finite, got {v!r}")
        if self.joint_max <= self.joint_min:
            raise ConfigError("joint_max: must be greater than joint_min")
        for name in ("max_step", "max_speed", "max_acceleration", "stream_acceleration", "current_limit"):
            if values[name] <= 0:
                raise ConfigError(f"{name}: must be > 0, got {values[name]!r}")
        if self.voltage_max <= self.voltage_min:
            raise ConfigError("voltage_max: must be greater than voltage_min")
        if self.max_comm_failures < 1:
            raise ConfigError("max_comm_failures: must be >= 1")

    @classmethod
    def from_config(cls, config: object, **changes: float) -> SafetyLimits:
        """Limits whose joint box is the robot configuration's (``joint_min``, ``joint_max``)."""
        return cls(joint_min=float(config.joint_min), joint_max=float(config.joint_max), **changes)  # type: ignore[attr-defined]


def as_joint_vector(q: object) -> np.ndarray:
    """``q`` as a float array of shape (3,); :class:`SafetyRefusal` if it is not three finite numbers."""
    try:
        arr = np.asarray(q, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise SafetyRefusal(f"goal refused: joints must be three numbers, got {q!r}") from None
    if arr.shape != (3,):
        raise SafetyRefusal(f"goal refused: expected 3 joint angles, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        bad = [i + 1 for i in range(3) if not math.isfinite(arr[i])]
        raise SafetyRefusal(f"goal refused: joint {bad[0]} is not a finite number")
    return arr


def check_goal(limits: SafetyLimits, q_goal: object, q_present: np.ndarray, *,
               q_previous: np.ndarray | None = None, dt: float | None = None,
               safe_region: SafeRegion | None = None) -> np.ndarray:
    """The checked goal [rad] (3,), or :class:`SafetyRefusal` with the first reason.

    ``q_previous`` is the previous goal, sent ``dt`` seconds ago (speed bound);
    ``safe_region`` the model's judgement of the goal.
    """
    q = as_joint_vector(q_goal)
    tol = 1e-9
    for i, x in enumerate(q):
        if x < limits.joint_min - tol or x > limits.joint_max + tol:
            raise SafetyRefusal(
                f"goal refused: joint {i + 1} at {math.degrees(x):.2f} deg is outside the joint box "
                f"{math.degrees(limits.joint_min):.1f}..{math.degrees(limits.joint_max):.1f} deg")
    present = np.asarray(q_present, dtype=float)
    if np.all(np.isfinite(present)):
        step = np.abs(q - present)
        i = int(np.argmax(step))
        if step[i] > limits.max_step + tol:
            raise SafetyRefusal(
                f"goal refused: joint {i + 1} would step {math.degrees(step[i]):.2f} deg from its present "
                f"position, more than the {math.degrees(limits.max_step):.1f} deg allowed per goal")
    if q_previous is not None and dt is not None and dt > 0:
        speed = np.abs(q - np.asarray(q_previous, dtype=float)) / dt
        i = int(np.argmax(speed))
        if speed[i] > limits.max_speed * (1 + 1e-6) + tol:
            raise SafetyRefusal(
                f"goal refused: joint {i + 1} would be commanded at {math.degrees(speed[i]):.1f} deg/s, "
                f"more than the {math.degrees(limits.max_speed):.1f} deg/s allowed")
    if safe_region is not None:
        ok, reason = safe_region(q)
        if not ok:
            raise SafetyRefusal(f"goal refused: outside the safe region: {reason}")
    return q


def check_readings(limits: SafetyLimits, temperature: np.ndarray, voltage: np.ndarray) -> str:
    """Empty string when temperatures and voltages are in range, else the first problem."""
    for i, (t, v) in enumerate(zip(temperature, voltage)):
        if t > limits.temperature_max:
            return f"joint {i + 1}: temperature {t:.0f} degC above the {limits.temperature_max:.0f} degC limit"
        if not limits.voltage_min <= v <= limits.voltage_max:
            return (f"joint {i + 1}: supply {v:.1f} V outside {limits.voltage_min:.1f}.."
                    f"{limits.voltage_max:.1f} V")
    return ""
