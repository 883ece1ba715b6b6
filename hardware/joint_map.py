"""Mapping between joint angles q [rad] and servo ticks, per joint.

``ticks = zero_tick + direction * q * 4096 / (2 pi)``: ``zero_tick`` is the reading
with the arm horizontal outward (q = 0), ``direction`` is +1 when the servo's positive
sense turns the arm downward (growing q). Ticks exist only inside the driver.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from model.errors import ConfigError
from model.servo.params import STALL_CURRENT as STALL_CURRENT  # XM430-W210-R at 12 V [A]
from model.servo.params import STALL_TORQUE as STALL_TORQUE  # [N m]
from model.servo.params import XM430_W210

from .control_table import CURRENT_SCALE, RAD_PER_TICK, TICKS_PER_REV, VELOCITY_SCALE

DEFAULT_IDS = (1, 2, 3)
DEFAULT_BAUD = 1_000_000
DEFAULT_ZERO_TICK = 2048


@dataclass(frozen=True)
class JointMap:
    """One joint: its servo id, zero tick and direction."""

    servo_id: int
    zero_tick: float = DEFAULT_ZERO_TICK
    direction: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.servo_id <= 252:
            raise ConfigError(f"servo_id: must be 0..252, got {self.servo_id}")
        if self.direction not in (1, -1):
            raise ConfigError(f"direction: must be +1 or -1, got {self.direction}")
        if not math.isfinite(self.zero_tick):
            raise ConfigError("zero_tick: must be finite")

    def to_ticks(self, q: float) -> int:
        """Goal ticks for joint angle ``q`` [rad], rounded to the nearest tick."""
        return int(round(self.zero_tick + self.direction * q / RAD_PER_TICK))

    def to_angle(self, ticks: float) -> float:
        """Joint angle [rad] of a position reading in ticks."""
        return self.direction * (ticks - self.zero_tick) * RAD_PER_TICK

    def to_velocity(self, counts: float) -> float:
        """Joint speed [rad/s] of a velocity reading (0.229 rpm counts)."""
        return self.direction * counts * VELOCITY_SCALE

    def to_torque(self, current_counts: float, torque_constant: float) -> float:
        """Motor torque in the sense of growing q [N m] from a current reading."""
        return self.direction * current_counts * CURRENT_SCALE * torque_constant


@dataclass(frozen=True)
class ServoSetup:
    """The servo side of the robot: ids, baud rate, joint maps and motor constant.

    ``joints[i]`` drives joint i of the model (actuator i of design.md).
    """

    joints: tuple[JointMap, JointMap, JointMap] = field(
        default_factory=lambda: tuple(JointMap(i) for i in DEFAULT_IDS)  # type: ignore[return-value]
    )
    baud: int = DEFAULT_BAUD
    torque_constant: float = XM430_W210.torque_constant
    """Motor torque per ampere at the output without friction [N m/A] (ROBOTIS' measured
    1.578; :mod:`model.servo` for the friction and temperature that a torque estimate needs)."""

    def __post_init__(self) -> None:
        if len(self.joints) != 3:
            raise ConfigError(f"joints: expected 3 joint maps, got {len(self.joints)}")
        ids = [j.servo_id for j in self.joints]
        if len(set(ids)) != 3:
            raise ConfigError(f"joints: servo ids must be distinct, got {ids}")
        if self.baud <= 0:
            raise ConfigError(f"baud: must be > 0, got {self.baud}")

    @classmethod
    def make(cls, ids: Sequence[int] = DEFAULT_IDS, *, zero_ticks: Sequence[float] | None = None,
             directions: Sequence[int] | None = None, baud: int = DEFAULT_BAUD) -> ServoSetup:
        """Build from plain lists (CLI, config files)."""
        ids = list(ids)
        if len(ids) != 3:
            raise ConfigError(f"ids: expected 3 servo ids, got {len(ids)}")
        zero_ticks = list(zero_ticks) if zero_ticks is not None else [DEFAULT_ZERO_TICK] * 3
        directions = list(directions) if directions is not None else [1] * 3
        joints = tuple(JointMap(int(i), float(z), int(d)) for i, z, d in zip(ids, zero_ticks, directions))
        return cls(joints=joints, baud=baud)  # type: ignore[arg-type]

    @property
    def ids(self) -> tuple[int, int, int]:
        return tuple(j.servo_id for j in self.joints)  # type: ignore[return-value]

    def to_ticks(self, q: np.ndarray) -> list[int]:
        """Goal ticks of the three joints."""
        return [j.to_ticks(float(x)) for j, x in zip(self.joints, q)]

    def to_angles(self, ticks: Sequence[float]) -> np.ndarray:
        """Joint angles [rad] of three position readings."""
        return np.array([j.to_angle(t) for j, t in zip(self.joints, ticks)])

    def command_lattice(self) -> tuple[float, np.ndarray]:
        """(step [rad], origin (3,) [rad]): the joint angles a goal reaches exactly are
        origin + k step (whole ticks); any other goal is rounded to the nearest of them."""
        origin = np.array([j.to_angle(0.0) for j in self.joints])
        return RAD_PER_TICK, np.mod(origin, RAD_PER_TICK)

    def tick_limits(self, q_min: float, q_max: float) -> list[tuple[int, int]]:
        """(min, max) position limit ticks per joint for the joint box [q_min, q_max]."""
        out = []
        for j in self.joints:
            a, b = j.to_ticks(q_min), j.to_ticks(q_max)
            lo, hi = min(a, b), max(a, b)
            if lo < 0 or hi > TICKS_PER_REV - 1:
                raise ConfigError(
                    f"servo {j.servo_id}: joint range maps to ticks {lo}..{hi}, outside 0..4095 "
                    "(adjust zero_tick)")
            out.append((lo, hi))
        return out
