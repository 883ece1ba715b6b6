"""The XM430-W210 control table as data, the joint mapping and the motion profile."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.control_table import (
    XM430_W210,
    HardwareErrorBit,
    Memory,
    block_layout,
    default_table,
    describe_hardware_error,
    items_span,
)
from hardware.joint_map import JointMap, ServoSetup
from hardware.sim_motion import plan
from model.errors import ConfigError


@pytest.mark.parametrize(("name", "address", "size", "signed", "memory"), [
    ("model_number", 0, 2, False, Memory.EEPROM),
    ("return_delay_time", 9, 1, False, Memory.EEPROM),
    ("operating_mode", 11, 1, False, Memory.EEPROM),
    ("current_limit", 38, 2, False, Memory.EEPROM),
    ("velocity_limit", 44, 4, False, Memory.EEPROM),
    ("max_position_limit", 48, 4, False, Memory.EEPROM),
    ("min_position_limit", 52, 4, False, Memory.EEPROM),
    ("torque_enable", 64, 1, False, Memory.RAM),
    ("hardware_error_status", 70, 1, False, Memory.RAM),
    ("profile_acceleration", 108, 4, False, Memory.RAM),
    ("profile_velocity", 112, 4, False, Memory.RAM),
    ("goal_position", 116, 4, True, Memory.RAM),
    ("present_current", 126, 2, True, Memory.RAM),
    ("present_velocity", 128, 4, True, Memory.RAM),
    ("present_position", 132, 4, True, Memory.RAM),
    ("present_input_voltage", 144, 2, False, Memory.RAM),
    ("present_temperature", 146, 1, False, Memory.RAM),
])
def test_items(name: str, address: int, size: int, signed: bool, memory: Memory) -> None:
    it = XM430_W210[name]
    assert (it.address, it.size, it.signed, it.memory) == (address, size, signed, memory)


def test_table_is_consistent() -> None:
    items = sorted(XM430_W210.values(), key=lambda i: i.address)
    for a, b in zip(items, items[1:]):
        assert a.address + a.size <= b.address, (a.name, b.name)
    for it in items:
        assert (it.memory is Memory.EEPROM) == (it.address < 64), it.name
        assert it.in_range(it.default), it.name
    table = default_table(7)
    assert XM430_W210["model_number"].decode(bytes(table[0:2])) == 1030
    assert table[7] == 7 and table[8] == 3  # id, 1 Mbaud


def test_units() -> None:
    assert XM430_W210["present_current"].scale == pytest.approx(2.69e-3)
    assert XM430_W210["present_velocity"].scale == pytest.approx(0.229 * 2 * math.pi / 60)
    assert XM430_W210["present_position"].scale == pytest.approx(2 * math.pi / 4096)
    it = XM430_W210["present_current"]
    assert it.decode(it.encode(-5)) == -5 and it.encode(-1) == b"\xff\xff"


def test_items_span_and_errors() -> None:
    assert items_span("present_current", "present_position") == (126, 10)
    text = describe_hardware_error(HardwareErrorBit.OVERLOAD | HardwareErrorBit.OVERHEATING)
    assert "overload" in text and "overheating" in text


def test_a_block_layout_decodes_as_each_item_does() -> None:
    """One struct call for a sync read's block gives what each item's own decode gives, gaps
    between items skipped (Hardware Error Status to Goal PWM has reserved bytes after the status)."""
    rng = np.random.default_rng(0)
    for first, last in (("moving", "present_temperature"), ("hardware_error_status", "goal_pwm"),
                        ("realtime_tick", "present_temperature")):
        block = block_layout(first, last)
        assert (block.address, block.size) == items_span(first, last)
        for _ in range(50):
            data = rng.integers(0, 256, block.size, dtype=np.uint8).tobytes()
            values = block.decode(data)
            assert values.keys() == {it.name for it in XM430_W210.values()
                                     if block.address <= it.address < block.address + block.size}
            for name, raw in values.items():
                it = XM430_W210[name]
                at = it.address - block.address
                assert raw == it.decode(data[at: at + it.size]), name
    with pytest.raises(ValueError, match="expected 25 bytes"):
        block_layout("moving", "present_temperature").decode(b"\0" * 24)


def test_raw_bounds_are_what_the_bytes_hold() -> None:
    for it in XM430_W210.values():
        lo, hi = it.raw_bounds
        assert it.decode(it.encode(lo)) == lo and it.decode(it.encode(hi)) == hi
        with pytest.raises(OverflowError):
            it.encode(hi + 1)
        with pytest.raises(OverflowError):
            it.encode(lo - 1)


def test_joint_map() -> None:
    j = JointMap(1, zero_tick=1000, direction=-1)
    assert j.to_ticks(0.0) == 1000
    assert j.to_ticks(math.pi / 2) == 1000 - 1024
    assert j.to_angle(1000 - 512) == pytest.approx(math.pi / 4)
    for q in np.linspace(0, 1.5, 7):
        assert abs(j.to_angle(j.to_ticks(q)) - q) <= math.pi / 4096
    assert j.to_velocity(10) == pytest.approx(-10 * 0.229 * 2 * math.pi / 60)
    with pytest.raises(ConfigError):
        JointMap(1, direction=2)


def test_servo_setup() -> None:
    s = ServoSetup.make([4, 5, 6], zero_ticks=[2048, 1024, 3000], directions=[1, 1, -1])
    assert s.ids == (4, 5, 6)
    assert s.tick_limits(0.0, math.pi / 2) == [(2048, 3072), (1024, 2048), (1976, 3000)]
    with pytest.raises(ConfigError, match="outside 0..4095"):
        ServoSetup.make([1, 2, 3], zero_ticks=[3500, 2048, 2048]).tick_limits(0.0, math.pi / 2)
    with pytest.raises(ConfigError, match="distinct"):
        ServoSetup.make([1, 1, 2])


@pytest.mark.parametrize(("p0", "v0", "goal"), [
    (0.0, 0.0, 1000.0),  # trapezoid
    (0.0, 0.0, 20.0),  # triangle
    (0.0, 300.0, 10.0),  # too fast to stop: overshoot and come back
    (0.0, -200.0, 500.0),  # moving away first
    (0.0, 900.0, 2000.0),  # faster than v_max
    (100.0, 0.0, -400.0),
])
def test_profile_limits_and_arrival(p0: float, v0: float, goal: float) -> None:
    v_max, a_max = 500.0, 2000.0
    prof = plan(0.0, p0, v0, goal, v_max, a_max)
    t = np.linspace(0.0, prof.duration + 0.1, 4001)
    states = np.array([prof.state(x) for x in t])
    p, v = states[:, 0], states[:, 1]
    dt = t[1] - t[0]
    assert p[0] == pytest.approx(p0) and v[0] == pytest.approx(v0)
    assert p[-1] == pytest.approx(goal) and v[-1] == 0.0
    assert np.all(np.abs(np.diff(v)) <= a_max * dt * 1.01 + 1e-9)  # bounded acceleration
    assert np.all(np.abs(v[t > (max(abs(v0) - v_max, 0) / a_max)]) <= v_max * 1.0001)
    assert np.all(np.abs(np.diff(p)) <= (max(v_max, abs(v0)) * dt) * 1.01 + 1e-9)  # continuous position
    # the end state is reached continuously
    end = prof.state(prof.t0 + prof.duration - 1e-9)
    assert end[0] == pytest.approx(goal, abs=1e-3)


def test_profile_time_optimal_trapezoid() -> None:
    prof = plan(0.0, 0.0, 0.0, 1000.0, 500.0, 2000.0)
    # accelerate 0.25 s (62.5), cruise 875 at 500 (1.75 s), brake 0.25 s
    assert prof.duration == pytest.approx(0.25 + 1.75 + 0.25)
    tri = plan(0.0, 0.0, 0.0, 20.0, 500.0, 2000.0)
    assert tri.duration == pytest.approx(2 * math.sqrt(20.0 / 2000.0))
