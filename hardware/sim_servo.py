"""A simulated XM430-W210-R: its control table, its motion and its protections.

:class:`SimulatedServo` keeps the control table as bytes, moves along the trapezoidal
profile of Profile Velocity / Profile Acceleration towards the Goal Position, reports a
Present Current through the servo model of :mod:`model.servo` (gear friction with a
stiction band and its hysteresis, reflected inertia, the torque constant's drift with the
winding temperature, a sensor offset, noise and the 2.69 mA quantisation), heats with that
current, and sets Hardware Error Status (overload, overheating, input voltage) with the
alert bit and the torque shutdown the Shutdown item asks for. Writes are checked like the real servo's:
read-only items and EEPROM with torque on give an access error, values outside an item's
range a data range error, goals beyond the position limits a data limit error.
Torque off leaves the shaft where it is (the simulation has no back-drive).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import numpy as np

from model.servo.params import XM430_W210 as NOMINAL_SERVO
from model.servo.params import ServoParams
from model.servo.physics import ShaftState, advance_shaft, advance_temperature, motor_current, released

from .control_table import (
    ACCELERATION_SCALE,
    CURRENT_SCALE,
    TABLE_SIZE,
    VELOCITY_SCALE,
    XM430_W210,
    HardwareErrorBit,
    Memory,
    block_layout,
    default_table,
)
from .sim_motion import Profile, plan, rest

T = XM430_W210
RAD_S_TO_TICKS_S = 4096 / (2 * math.pi)
NO_LOAD_SPEED = 77 * 2 * math.pi / 60 * RAD_S_TO_TICKS_S
"""XM430-W210 no-load speed at 12 V, in ticks/s: the speed with Profile Velocity 0."""
UNLIMITED_ACCEL = 1e7
"""Ticks/s^2 used for Profile Acceleration 0 ("infinite")."""
OVERLOAD_DELAY = 0.5
"""Seconds above the current limit before the overload error [s]."""

# status error numbers
RESULT_FAIL, INSTRUCTION_ERROR, CRC_ERROR, DATA_RANGE, DATA_LENGTH, DATA_LIMIT, ACCESS = range(1, 8)

_SLOTS: dict[str, tuple[int, struct.Struct, int, int]] = {
    name: (it.address, struct.Struct("<" + it.struct_code), *it.raw_bounds) for name, it in T.items()}
"""Each item's address, byte layout and raw range: the simulated bus reads and writes its
table at every control period, three servos at a time."""

_PRESENT = block_layout("realtime_tick", "present_temperature")
"""The present-value items every update writes, packed in one call."""
_PRESENT_BOUNDS = tuple(T[name].raw_bounds for name in _PRESENT.names)

_TABLE_BYTES = 662
"""Addressable bytes (0..661, the indirect data area included)."""


def _last_direction(profile: Profile) -> int:
    """Sign of the velocity at the end of a profile's last motion (0 if it has none)."""
    for seg in reversed(profile.segments):
        if seg.duration > 0:
            if seg.a != 0:
                return -1 if seg.a > 0 else 1  # the final segment brakes against the motion
            return 1 if seg.v0 > 0 else (-1 if seg.v0 < 0 else 0)
    return 0


class SimulatedServo:
    """One servo. ``clock()`` gives seconds; every method takes ``now`` from it.

    ``params`` are this unit's true parameters (:class:`model.servo.ServoParams`, e.g. one
    draw of :func:`model.servo.params.draw_unit`); ``seed`` the current noise's.
    """

    def __init__(self, servo_id: int, *, position: float = 2048.0, clock: Callable[[], float],
                 params: ServoParams = NOMINAL_SERVO, ambient: float = 30.0, supply_voltage: float = 12.0,
                 baud_value: int = 3, seed: int = 0) -> None:
        self.table = bytearray(_TABLE_BYTES)
        self.table[:TABLE_SIZE] = default_table(servo_id, baud_value)
        self.clock = clock
        self.params = params
        self.ambient = ambient
        self.supply_voltage = supply_voltage
        self.heat_offset = 0.0
        """Extra degrees C (fault injection: overheating)."""
        self._load_torque = 0.0
        self.profile: Profile = rest(clock(), float(position))
        self._over_since: float | None = None
        self._registered: tuple[int, bytes] | None = None
        self._t_boot = clock()
        self.shaft = ShaftState(temperature=params.ambient_rest_temperature(ambient))
        """The shaft's friction state and the winding temperature (:mod:`model.servo.physics`)."""
        self.true_current = 0.0
        """Motor current now, before the sensor's offset, noise and quantisation [A]."""
        self._rng = np.random.default_rng([seed, servo_id, 0x5EA0])
        self._t_last = self._t_boot
        self._t_temp = self._t_boot
        self._v_last = 0.0
        self._accel = 0.0
        self.update()

    # ---------------------------------------------------------------- table access
    def get(self, name: str) -> int:
        address, layout, _, _ = _SLOTS[name]
        return layout.unpack_from(self.table, address)[0]

    def _set(self, name: str, raw: int) -> None:
        """Write a raw value, held to what the item's bytes hold."""
        address, layout, lo, hi = _SLOTS[name]
        layout.pack_into(self.table, address, min(hi, max(lo, int(raw))))

    @property
    def load_torque(self) -> float:
        """Torque the load puts on the shaft in the servo's positive sense [N m]."""
        return self._load_torque

    @load_torque.setter
    def load_torque(self, value: float) -> None:
        self._load_torque = float(value)
        self.update()  # the overload timer starts when the load does

    @property
    def id(self) -> int:
        return self.table[T["id"].address]

    @property
    def torque_on(self) -> bool:
        return bool(self.table[T["torque_enable"].address])

    @property
    def hardware_error(self) -> int:
        return self.table[T["hardware_error_status"].address]

    # ------------------------------------------------------------------- dynamics
    def _limits(self) -> tuple[float, float]:
        pv = self.get("profile_velocity")
        pa = self.get("profile_acceleration")
        v_max = pv * VELOCITY_SCALE * RAD_S_TO_TICKS_S if pv else NO_LOAD_SPEED
        v_max = min(v_max, NO_LOAD_SPEED)
        a_max = pa * ACCELERATION_SCALE * RAD_S_TO_TICKS_S if pa else UNLIMITED_ACCEL
        return v_max, a_max

    def state(self, now: float | None = None) -> tuple[float, float]:
        """(position [ticks], velocity [ticks/s]) now."""
        p, v, _ = self.profile.state(self.clock() if now is None else now)
        return p, v

    def _advance_shaft(self, now: float) -> float:
        """Bring the shaft and winding state up to ``now``; return the motor current [A].

        The inertia sees the shaft's mean acceleration since the previous update (at least
        1 ms earlier), not the profile's instantaneous one: the position loop's finite
        bandwidth smooths the steps of a re-planned profile (a goal stream at 100 Hz
        re-plans every 10 ms and each plan starts by accelerating).
        """
        p, v, _ = self.profile.state(now)
        dt = max(0.0, now - self._t_last)
        if dt >= 1e-3:
            self._accel = 0.0 if dt > 0.1 else (v - self._v_last) / dt
            self._v_last = v
        a = self._accel
        temperature = advance_temperature(self.params, self.shaft.temperature, self.true_current,
                                          max(0.0, now - self._t_temp), self.ambient)
        self._t_temp = max(self._t_temp, now)
        shaft = ShaftState(self.shaft.motor_torque, self.shaft.stuck, self.shaft.direction, temperature)
        if not self.torque_on:
            shaft = released(shaft)
        else:
            stopped = 0
            prof = self.profile
            if v == 0 and prof.segments and prof.t0 < now and prof.t0 + prof.duration > self._t_last:
                stopped = _last_direction(prof)  # a motion began and ended since the last update
            shaft = advance_shaft(self.params, shaft, velocity=v / RAD_S_TO_TICKS_S,
                                  acceleration=a / RAD_S_TO_TICKS_S, load=self._load_torque,
                                  angle=p / RAD_S_TO_TICKS_S, stopped_direction=stopped if shaft.stuck else 0)
        self.shaft = shaft
        if dt >= 1e-3:
            self._t_last = now
        return motor_current(self.params, shaft)

    def _stop_here(self, now: float) -> None:
        p, _ = self.state(now)
        self.profile = rest(now, p)

    def update(self, now: float | None = None) -> None:
        """Bring the present-value items and the protections up to time ``now``."""
        now = self.clock() if now is None else now
        p, v = self.state(now)
        required = self._advance_shaft(now)  # current that holds the load against friction [A]
        limit = self.get("current_limit") * CURRENT_SCALE
        error = self.hardware_error
        if self.torque_on:
            if abs(required) > limit:
                self._over_since = now if self._over_since is None else self._over_since
                if now - self._over_since >= OVERLOAD_DELAY:
                    error |= HardwareErrorBit.OVERLOAD
            else:
                self._over_since = None
            current = max(-limit, min(limit, required))
        else:
            self._over_since = None
            current = 0.0
        temperature = self.shaft.temperature + self.heat_offset
        if temperature > self.get("temperature_limit"):
            error |= HardwareErrorBit.OVERHEATING
        volts10 = round(self.supply_voltage * 10)
        if not self.get("min_voltage_limit") <= volts10 <= self.get("max_voltage_limit"):
            error |= HardwareErrorBit.INPUT_VOLTAGE
        self.table[T["hardware_error_status"].address] = error
        if error & self.get("shutdown") and self.torque_on:
            self._stop_here(now)
            self.table[T["torque_enable"].address] = 0
            self.shaft = released(self.shaft)
            current = 0.0
        self.true_current = current
        counts_v = v / (VELOCITY_SCALE * RAD_S_TO_TICKS_S)
        sd = self.params.current_noise_moving if v != 0 else self.params.current_noise_rest
        sensed = current + self.params.current_offset + sd * float(self._rng.standard_normal())
        moving = abs(counts_v) > self.get("moving_threshold")
        in_position = abs(self.get("goal_position") - p) < 1.0
        profiling = now < self.profile.t0 + self.profile.duration
        present = {
            "realtime_tick": int((now - self._t_boot) * 1000) % 32768,
            "moving": int(moving),
            "moving_status": (0x30 if self.torque_on else 0) | (2 if profiling else 0) | int(in_position),
            "present_pwm": round(885 * current / max(limit, 1e-9)),
            "present_current": round(sensed / CURRENT_SCALE),
            "present_velocity": round(counts_v),
            "present_position": round(p),
            "velocity_trajectory": round(counts_v),
            "position_trajectory": round(p),
            "present_input_voltage": volts10,
            "present_temperature": round(temperature),
        }
        _PRESENT.layout.pack_into(self.table, _PRESENT.address, *(
            min(hi, max(lo, int(present[name]))) for name, (lo, hi) in zip(_PRESENT.names, _PRESENT_BOUNDS)))

    # ------------------------------------------------------------------ commands
    def read(self, address: int, size: int) -> tuple[int, bytes]:
        """(error number, data) of a Read."""
        if address + size > _TABLE_BYTES or size == 0:
            return DATA_RANGE, b""
        self.update()
        return 0, bytes(self.table[address : address + size])

    def check_write(self, address: int, data: bytes) -> int:
        """Error number a Write of ``data`` at ``address`` would get (0: accepted)."""
        end = address + len(data)
        if end > _TABLE_BYTES or not data:
            return DATA_RANGE
        for item in T.values():
            a, b = item.address, item.address + item.size
            if b <= address or a >= end:
                continue
            if a < address or b > end:
                return DATA_LENGTH
            if not item.writable:
                return ACCESS
            if item.memory is Memory.EEPROM and self.torque_on:
                return ACCESS
            raw = item.decode(bytes(data[a - address : b - address]))
            if not item.in_range(raw):
                return DATA_RANGE
            if item.name == "goal_position" and self.get("operating_mode") == 3:
                if not self.get("min_position_limit") <= raw <= self.get("max_position_limit"):
                    return DATA_LIMIT
            if item.name == "torque_enable" and raw == 1 and self.hardware_error & self.get("shutdown"):
                return RESULT_FAIL
        return 0

    def write(self, address: int, data: bytes) -> int:
        """Apply a Write; return its error number (nothing changes on error)."""
        now = self.clock()
        self.update(now)
        code = self.check_write(address, data)
        if code:
            return code
        was_on = self.torque_on
        old_goal = self.get("goal_position")
        self.table[address : address + len(data)] = data
        ta = T["torque_enable"].address
        if address <= ta < address + len(data):
            if self.torque_on and not was_on:
                p, _ = self.state(now)
                self._set("goal_position", round(p))  # torque on holds the present position
                self.profile = rest(now, float(round(p)))
            elif was_on and not self.torque_on:
                self._stop_here(now)
        ga = T["goal_position"].address
        if self.torque_on and address <= ga < address + len(data):
            goal = self.get("goal_position")
            if goal != old_goal or self.profile.goal != goal:
                p, v = self.state(now)
                v_max, a_max = self._limits()
                self.profile = plan(now, p, v, float(goal), v_max, a_max)
        self.update(now)
        return 0

    def reg_write(self, address: int, data: bytes) -> int:
        code = self.check_write(address, data)
        if code == 0:
            self._registered = (address, bytes(data))
            self.table[T["registered_instruction"].address] = 1
        return code

    def action(self) -> int:
        if self._registered is None:
            return INSTRUCTION_ERROR
        address, data = self._registered
        self._registered = None
        self.table[T["registered_instruction"].address] = 0
        return self.write(address, data)

    def reboot(self) -> None:
        """Restart: RAM back to defaults, errors cleared, torque off, shaft where it is."""
        now = self.clock()
        p, _ = self.state(now)
        eeprom = bytes(self.table[:64])
        self.table[:TABLE_SIZE] = default_table(self.id, self.table[8])
        self.table[:64] = eeprom
        self.table[TABLE_SIZE:] = bytes(len(self.table) - TABLE_SIZE)
        self.heat_offset = 0.0
        self._over_since = None
        self._registered = None
        self._t_boot = now
        self.profile = rest(now, p)
        self.update(now)

    def factory_reset(self, option: int) -> None:
        """Factory Reset: 0xFF everything, 0x01 all but id, 0x02 all but id and baud rate."""
        servo_id, baud = self.id, self.table[8]
        self.table[:TABLE_SIZE] = default_table(1 if option == 0xFF else servo_id,
                                                baud if option == 0x02 else 1)
        self.reboot()

    # ---------------------------------------------------------- fault injection
    def inject_overload(self) -> None:
        """Set the overload error as if the load had exceeded the current limit."""
        self.table[T["hardware_error_status"].address] |= HardwareErrorBit.OVERLOAD
        self.update()

    def inject_overheating(self, degrees: float = 60.0) -> None:
        """Raise the temperature by ``degrees`` (above the limit by default: overheating)."""
        self.heat_offset += degrees
        self.update()

    def set_supply_voltage(self, volts: float) -> None:
        """Change the supply (outside 9.5..16 V gives an input voltage error)."""
        self.supply_voltage = volts
        self.update()

    @property
    def status_return_level(self) -> int:
        return self.get("status_return_level")

    @property
    def return_delay(self) -> float:
        """Seconds between the end of an instruction and the answer."""
        return self.get("return_delay_time") * 2e-6
