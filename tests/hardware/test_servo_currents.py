"""Round trip through the simulated servo: Present Current -> the inverse servo model -> the
shaft's load torque, within the friction band the inverse model states."""

from __future__ import annotations

import math

import numpy as np

from hardware.control_table import CURRENT_SCALE, VELOCITY_SCALE
from hardware.sim_servo import SimulatedServo
from hardware.virtual_clock import VirtualClock
from model.servo import MotionMemory, ServoCalibration, ServoConstants, shaft_torques
from model.servo.params import XM430_W210, draw_unit


def _run(unit, loads, goals, dt=0.01):
    """Drive one servo through goal ticks and load torques; yield (true load, reading)."""
    clock = VirtualClock(0)
    servo = SimulatedServo(1, clock=clock, params=unit, seed=3)
    servo.write(64, bytes([1]))  # torque on
    servo.write(112, (60).to_bytes(4, "little"))  # profile velocity 60 x 0.229 rpm (1.4 rad/s)
    servo.write(108, (20).to_bytes(4, "little"))  # profile acceleration
    for load, goal in zip(loads, goals):
        clock.t += dt
        servo.load_torque = load
        servo.write(116, int(goal).to_bytes(4, "little"))
        servo.update()
        yield load, (clock.t, servo.get("present_velocity") * VELOCITY_SCALE,
                     servo.get("present_current") * CURRENT_SCALE, float(servo.get("present_temperature")))


def test_estimated_shaft_torque_is_within_the_friction_band() -> None:
    unit = draw_unit(XM430_W210, np.random.default_rng(7))
    const = ServoConstants.from_params(unit, current_offset=unit.current_offset, friction_sd=0.12 * unit.coulomb)
    cal = ServoCalibration((const, const, const))
    n = 600
    t = np.arange(n) * 0.01
    # sweeps up and down with dwells, while the load ramps and steps (the rods' push changing)
    goals = 2048 + np.round(60 * np.sin(2 * math.pi * t / 3.0) * (np.sin(2 * math.pi * t / 1.7) > -0.3))
    loads = -0.10 + 0.03 * np.sin(2 * math.pi * t / 2.3) + np.where(t > 3.0, -0.04, 0.0)
    mem = MotionMemory.initial()
    z = []
    moving = []
    for load, (time_s, v, i, temp) in _run(unit, loads, goals):
        vec = np.full(3, v), np.full(3, i), np.full(3, temp)
        out, mem = shaft_torques(cal, mem, time=time_s, velocity=vec[0], current=vec[1], temperature=vec[2],
                                 load_torque=np.full(3, load))
        z.append((out.torque[0] - load) / math.sqrt(out.variance[0]))
        moving.append(bool(out.moving[0]))
    z = np.abs(np.asarray(z))
    moving = np.asarray(moving)
    assert 100 < moving.sum() < n - 100  # both sliding and resting readings
    assert np.all(z[moving] < 4.0) and np.mean(z[moving] < 2.0) > 0.9
    assert np.all(z[~moving] < 3.0)  # at rest the band (uniform) bounds the error
