"""The XM430-W210-R control table as data (ROBOTIS e-manual, firmware 45+).

Each :class:`ControlItem` gives address, size in bytes, signedness, the size of one
unit in SI (``scale``, multiply a raw value to get SI), the memory area and access,
and the factory default. EEPROM items (below address 64) are writable only with torque off.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import Enum


class Memory(str, Enum):
    EEPROM = "EEPROM"
    RAM = "RAM"


@dataclass(frozen=True)
class ControlItem:
    """One item of the control table."""

    name: str
    address: int
    size: int
    signed: bool = False
    unit: str = ""
    """Unit of one raw count, for people (e.g. ``"0.229 rpm"``)."""
    scale: float = 1.0
    """SI value of one raw count (e.g. rad/s per count); 1 when unitless."""
    memory: Memory = Memory.RAM
    writable: bool = True
    default: int = 0
    minimum: int | None = None
    maximum: int | None = None

    def encode(self, raw: int) -> bytes:
        """Little-endian bytes of a raw value; ``ValueError`` when it does not fit."""
        raw = int(raw)
        return raw.to_bytes(self.size, "little", signed=self.signed)

    def decode(self, data: bytes) -> int:
        """Raw value from the item's bytes."""
        if len(data) != self.size:
            raise ValueError(f"{self.name}: expected {self.size} bytes, got {len(data)}")
        return int.from_bytes(data, "little", signed=self.signed)

    @property
    def struct_code(self) -> str:
        """The item's little-endian layout for :mod:`struct` (e.g. ``"h"``: 2 bytes, signed)."""
        return _STRUCT_CODES[(self.size, self.signed)]

    @property
    def raw_bounds(self) -> tuple[int, int]:
        """(lowest, highest) raw value its bytes hold (wider than the documented range)."""
        bits = 8 * self.size
        return (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if self.signed else (0, (1 << bits) - 1)

    def in_range(self, raw: int) -> bool:
        """Whether a raw value is within the item's documented range."""
        lo = self.minimum if self.minimum is not None else (-(1 << (8 * self.size - 1)) if self.signed else 0)
        hi = self.maximum if self.maximum is not None else ((1 << (8 * self.size - 1)) - 1 if self.signed else (1 << (8 * self.size)) - 1)
        return lo <= raw <= hi


_STRUCT_CODES = {(1, False): "B", (2, False): "H", (4, False): "I", (1, True): "b", (2, True): "h", (4, True): "i"}

TICKS_PER_REV = 4096
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
RPM = 2.0 * math.pi / 60.0  # rad/s per rpm
VELOCITY_SCALE = 0.229 * RPM
"""rad/s per velocity count (0.229 rpm)."""
ACCELERATION_SCALE = 214.577 * 2.0 * math.pi / 3600.0
"""rad/s^2 per profile acceleration count (214.577 rev/min^2)."""
CURRENT_SCALE = 2.69e-3
"""A per current count (2.69 mA)."""
VOLTAGE_SCALE = 0.1
"""V per voltage count."""
MODEL_NUMBER_XM430_W210 = 1030

E, R = Memory.EEPROM, Memory.RAM

_ITEMS = (
    ControlItem("model_number", 0, 2, memory=E, writable=False, default=MODEL_NUMBER_XM430_W210),
    ControlItem("model_information", 2, 4, memory=E, writable=False),
    ControlItem("firmware_version", 6, 1, memory=E, writable=False, default=48),
    ControlItem("id", 7, 1, memory=E, default=1, minimum=0, maximum=252),
    ControlItem("baud_rate", 8, 1, memory=E, default=1, minimum=0, maximum=7),
    ControlItem("return_delay_time", 9, 1, unit="2 us", scale=2e-6, memory=E, default=250, maximum=254),
    ControlItem("drive_mode", 10, 1, memory=E, default=0, maximum=13),
    ControlItem("operating_mode", 11, 1, memory=E, default=3, maximum=16),
    ControlItem("secondary_id", 12, 1, memory=E, default=255),
    ControlItem("protocol_type", 13, 1, memory=E, default=2, minimum=1, maximum=2),
    ControlItem("homing_offset", 20, 4, signed=True, unit="pulse", scale=RAD_PER_TICK, memory=E,
                minimum=-1044479, maximum=1044479),
    ControlItem("moving_threshold", 24, 4, unit="0.229 rpm", scale=VELOCITY_SCALE, memory=E, default=10,
                maximum=1023),
    ControlItem("temperature_limit", 31, 1, unit="degC", memory=E, default=80, maximum=100),
    ControlItem("max_voltage_limit", 32, 2, unit="0.1 V", scale=VOLTAGE_SCALE, memory=E, default=160,
                minimum=95, maximum=160),
    ControlItem("min_voltage_limit", 34, 2, unit="0.1 V", scale=VOLTAGE_SCALE, memory=E, default=95,
                minimum=95, maximum=160),
    ControlItem("pwm_limit", 36, 2, unit="0.113 %", memory=E, default=885, maximum=885),
    ControlItem("current_limit", 38, 2, unit="2.69 mA", scale=CURRENT_SCALE, memory=E, default=1193,
                maximum=1193),
    ControlItem("velocity_limit", 44, 4, unit="0.229 rpm", scale=VELOCITY_SCALE, memory=E, default=200,
                maximum=1023),
    ControlItem("max_position_limit", 48, 4, unit="pulse", scale=RAD_PER_TICK, memory=E, default=4095,
                maximum=4095),
    ControlItem("min_position_limit", 52, 4, unit="pulse", scale=RAD_PER_TICK, memory=E, default=0,
                maximum=4095),
    ControlItem("startup_configuration", 60, 1, memory=E, default=0, maximum=3),
    ControlItem("shutdown", 63, 1, memory=E, default=52),
    ControlItem("torque_enable", 64, 1, default=0, maximum=1),
    ControlItem("led", 65, 1, default=0, maximum=1),
    ControlItem("status_return_level", 68, 1, default=2, maximum=2),
    ControlItem("registered_instruction", 69, 1, writable=False),
    ControlItem("hardware_error_status", 70, 1, writable=False),
    ControlItem("velocity_i_gain", 76, 2, default=1920, maximum=16383),
    ControlItem("velocity_p_gain", 78, 2, default=100, maximum=16383),
    ControlItem("position_d_gain", 80, 2, default=0, maximum=16383),
    ControlItem("position_i_gain", 82, 2, default=0, maximum=16383),
    ControlItem("position_p_gain", 84, 2, default=800, maximum=16383),
    ControlItem("feedforward_2nd_gain", 88, 2, default=0, maximum=16383),
    ControlItem("feedforward_1st_gain", 90, 2, default=0, maximum=16383),
    ControlItem("bus_watchdog", 98, 1, unit="20 ms", scale=0.02, default=0, maximum=127),
    ControlItem("goal_pwm", 100, 2, signed=True, unit="0.113 %", minimum=-885, maximum=885),
    ControlItem("goal_current", 102, 2, signed=True, unit="2.69 mA", scale=CURRENT_SCALE,
                minimum=-1193, maximum=1193),
    ControlItem("goal_velocity", 104, 4, signed=True, unit="0.229 rpm", scale=VELOCITY_SCALE,
                minimum=-1023, maximum=1023),
    ControlItem("profile_acceleration", 108, 4, unit="214.577 rev/min^2", scale=ACCELERATION_SCALE,
                maximum=32767),
    ControlItem("profile_velocity", 112, 4, unit="0.229 rpm", scale=VELOCITY_SCALE, maximum=32767),
    ControlItem("goal_position", 116, 4, signed=True, unit="pulse", scale=RAD_PER_TICK,
                minimum=-1048575, maximum=1048575),
    ControlItem("realtime_tick", 120, 2, unit="ms", scale=1e-3, writable=False),
    ControlItem("moving", 122, 1, writable=False),
    ControlItem("moving_status", 123, 1, writable=False),
    ControlItem("present_pwm", 124, 2, signed=True, unit="0.113 %", writable=False),
    ControlItem("present_current", 126, 2, signed=True, unit="2.69 mA", scale=CURRENT_SCALE, writable=False),
    ControlItem("present_velocity", 128, 4, signed=True, unit="0.229 rpm", scale=VELOCITY_SCALE,
                writable=False),
    ControlItem("present_position", 132, 4, signed=True, unit="pulse", scale=RAD_PER_TICK, writable=False),
    ControlItem("velocity_trajectory", 136, 4, signed=True, unit="0.229 rpm", scale=VELOCITY_SCALE,
                writable=False),
    ControlItem("position_trajectory", 140, 4, signed=True, unit="pulse", scale=RAD_PER_TICK,
                writable=False),
    ControlItem("present_input_voltage", 144, 2, unit="0.1 V", scale=VOLTAGE_SCALE, writable=False),
    ControlItem("present_temperature", 146, 1, unit="degC", writable=False),
    ControlItem("backup_ready", 147, 1, writable=False),
)

XM430_W210: dict[str, ControlItem] = {item.name: item for item in _ITEMS}
"""The control table by item name."""

BY_ADDRESS: dict[int, ControlItem] = {item.address: item for item in _ITEMS}

TABLE_SIZE = 148
"""Bytes of the table the project models (addresses 0..147; the indirect area is not used)."""


class HardwareErrorBit:
    """Bits of Hardware Error Status (address 70)."""

    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


_HW_ERROR_NAMES = {
    HardwareErrorBit.INPUT_VOLTAGE: "input voltage out of range",
    HardwareErrorBit.OVERHEATING: "overheating",
    HardwareErrorBit.MOTOR_ENCODER: "motor encoder error",
    HardwareErrorBit.ELECTRICAL_SHOCK: "electrical shock",
    HardwareErrorBit.OVERLOAD: "overload",
}


def describe_hardware_error(status: int) -> str:
    """Readable list of the bits set in Hardware Error Status."""
    names = [text for bit, text in _HW_ERROR_NAMES.items() if status & bit]
    return ", ".join(names) if names else "no hardware error"


BAUD_RATES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000,
              7: 4_500_000}
"""Baud Rate item value -> bits per second."""


def items_span(first: str, last: str) -> tuple[int, int]:
    """(address, size) of the contiguous block from item ``first`` to item ``last``."""
    a, b = XM430_W210[first], XM430_W210[last]
    return a.address, b.address + b.size - a.address


@dataclass(frozen=True)
class BlockLayout:
    """The items of one contiguous block (a sync read's answer) decoded in one :mod:`struct` call:
    the control loop decodes such a block for every servo at every period."""

    address: int
    size: int
    names: tuple[str, ...]
    layout: struct.Struct

    def decode(self, data: bytes) -> dict[str, int]:
        """Raw value by item name from the block's bytes."""
        if len(data) != self.size:
            raise ValueError(f"block at {self.address}: expected {self.size} bytes, got {len(data)}")
        return dict(zip(self.names, self.layout.unpack(data)))


def block_layout(first: str, last: str) -> BlockLayout:
    """The layout of the block from item ``first`` to item ``last`` (gaps skipped as padding)."""
    address, size = items_span(first, last)
    items = sorted((it for it in _ITEMS if address <= it.address < address + size), key=lambda it: it.address)
    codes, names, at = ["<"], [], address
    for it in items:
        if it.address < at:
            raise ValueError(f"{it.name} overlaps the item before it")
        codes.append("x" * (it.address - at) + it.struct_code)
        names.append(it.name)
        at = it.address + it.size
    codes.append("x" * (address + size - at))
    return BlockLayout(address, size, tuple(names), struct.Struct("".join(codes)))


def default_table(servo_id: int = 1, baud_value: int = 3) -> bytearray:
    """Factory contents of the modelled control table (id and baud rate item set)."""
    table = bytearray(TABLE_SIZE)
    for item in _ITEMS:
        table[item.address : item.address + item.size] = item.encode(item.default)
    table[7] = servo_id
    table[8] = baud_value
    return table
