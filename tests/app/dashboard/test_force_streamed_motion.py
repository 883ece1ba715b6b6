"""The fused force stays honest while the robot moves as the dashboard and a teleoperation
stream move it (a goal re-planned every period), without vision: the bug of the teleop
benchmark's "without vision" baseline, where the stream said it measured 0.62 N at a 0.1 N
hung load.

The product's path: ``HardwareRobot`` (the adapter the motion service reads through) over the
simulated robot (twin seed 0, its true servo units as the servo calibration, a virtual clock:
the goal sent, the servos read 2 ms later, as the motion service does each 10 ms period), into
``ForceStream`` (the dashboard's publisher). Each goal's profile starts by accelerating (at the
goals' 1200 deg/s^2, the stream's 20000 deg/s^2), so the inertia torque at a reading is not
what the readings' velocities say; the band must say so. Checked: wherever a message says it
measures the force, its 2-sigma band covers the true force; and the band covers it >= 95 % of
the time overall.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from app.dashboard.devices import HardwareRobot
from app.dashboard.force import ForceStream
from hardware import make_simulated_robot
from hardware.virtual_clock import VirtualClock
from model import DEFAULT_CONFIG
from model.servo import ServoCalibration, ServoConstants

DT = 0.01
READ_AFTER = 0.002  # the goal's write, then the read: one bus transaction later


@pytest.fixture(scope="module")
def messages():
    """(phase, true force, message) at every period of: a move home at the dashboard's 60 deg/s,
    a rest, 3 s of a teleoperation stream (a 1 Hz, 3 deg motion of the joints), a hold, and 3 s
    with 0.1 N hung (the teleop benchmark's first load), vision tracking off."""
    clock = VirtualClock(1000)
    robot = make_simulated_robot(DEFAULT_CONFIG, cameras=False, clock=clock, safe_region=None, twin_seed=0)
    units = robot.simulator.simulator.servo_params
    calibration = ServoCalibration(tuple(ServoConstants.from_params(u, current_offset=u.current_offset,
                                                                    friction_sd=0.15 * u.coulomb) for u in units),
                                   source="the twin's units")
    hub = SimpleNamespace(setup=SimpleNamespace(config=DEFAULT_CONFIG), publish=lambda part: None)
    stream = ForceStream(hub, DEFAULT_CONFIG, calibration)
    out: list[tuple[str, np.ndarray, object]] = []
    stream.on_message.append(lambda m: out.append((phase[0], truth[0].copy(), m)))
    driver = HardwareRobot(robot, "simulated")
    phase, truth = ["home"], [np.zeros(3)]

    def period(goal: np.ndarray) -> None:
        driver.send_goal(goal)
        clock.t += READ_AFTER
        stream.on_reading(driver.read())
        clock.t += DT - READ_AFTER

    try:
        home, goal = np.radians([30.0, 30.0, 30.0]), np.zeros(3)
        while np.max(np.abs(home - goal)) > 0:
            goal = goal + np.clip(home - goal, -math.radians(60.0) * DT, math.radians(60.0) * DT)
            period(goal)
        phase[0] = "rest"
        for _ in range(50):
            period(home)
        driver.set_streaming(True)
        phase[0] = "stream"
        axis = np.array([1.0, -0.5, 0.7])
        for k in range(300):
            s = k * DT
            period(home + math.radians(3.0) * min(1.0, s) * math.sin(2 * math.pi * s) * axis)
        phase[0] = "hold"
        for _ in range(30):
            period(home)
        phase[0], truth[0] = "load", np.array([0.0, 0.0, -0.1])
        robot.simulator.set_load(tuple(truth[0]))
        for _ in range(300):
            period(home)
    finally:
        robot.close()
    return out


def _covered(f: np.ndarray, m) -> bool:
    return bool(np.all(np.abs(m.fused.force - f) <= 2.0 * m.fused.sd))


def test_a_message_that_says_it_measures_the_force_covers_it(messages) -> None:
    assert messages[0][2].servo_model.calibrated and len(messages) > 700
    assert sum("currents" in m.sources for _, _, m in messages) > 300  # the currents are fused
    wrong = [(p, np.round(m.fused.force, 3).tolist(), np.round(m.fused.sd, 3).tolist())
             for p, f, m in messages if m.information.force and not _covered(f, m)]
    assert not wrong, f"{len(wrong)} messages claim a force their band does not cover, e.g. {wrong[:3]}"


def test_the_band_covers_the_force_while_streamed_and_at_rest(messages) -> None:
    for name in ("home", "stream", "load"):
        rows = [(f, m) for p, f, m in messages if p == name]
        assert np.mean([_covered(f, m) for f, m in rows]) >= 0.95, name
    # the bug: 0.1 N hung after a streamed motion, no vision: no number is shown (the currents at
    # rest see nothing; what the motion left is a band wider than such a force)
    assert not any(m.information.force for p, _, m in messages if p in ("stream", "hold", "load"))
