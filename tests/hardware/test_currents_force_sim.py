"""Force from the currents on the simulated robot (the twin's mismatched rods, realistic
servos) with a known load: the estimate lies within its covariance, moving and at rest."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware import make_simulated_robot
from hardware.virtual_clock import VirtualClock
from model import DEFAULT_CONFIG, solve
from model.estimation.currents import force_from_torques, torque_force_map
from model.servo import (
    MotionMemory,
    ServoCalibration,
    ServoConstants,
    nominal_calibration,
    shaft_torques,
)

CHI2_3_999 = 16.27
"""99.9 % quantile of chi-square with 3 degrees of freedom."""


@pytest.fixture(scope="module")
def run():
    clock = VirtualClock(50)
    robot = make_simulated_robot(cameras=False, clock=clock, safe_region=None, twin_seed=2)
    force = np.array([0.0, 0.0, -0.4])
    robot.simulator.set_load(tuple(force))
    units = robot.simulator.simulator.servo_params
    known = ServoCalibration(tuple(ServoConstants.from_params(u, current_offset=u.current_offset,
                                                              friction_sd=0.15 * u.coulomb) for u in units))
    cals = {"known": known, "nominal": nominal_calibration()}
    mems = {k: MotionMemory.initial() for k in cals}
    out = {k: [] for k in cals}
    q_center = np.radians([20.0, 25.0, 15.0])
    eq = None
    try:
        for k in range(700):
            clock.t += 0.01
            s = k * 0.01
            goal = q_center * min(1.0, s / 1.5) + (np.radians(4.0) * np.sin(2 * math.pi * (s - 1.5) / 2.0)
                                                   * np.array([1.0, -1.0, 0.5]) if 1.5 < s < 5.5 else 0.0)
            robot.set_goal(goal)
            st = robot.read_state()
            eq = solve(DEFAULT_CONFIG, st.q, initial=eq)
            fmap = torque_force_map(eq)
            for name, cal in cals.items():
                torques, mems[name] = shaft_torques(cal, mems[name], time=st.joints.timestamp,
                                                    velocity=st.joints.velocity, current=st.current,
                                                    temperature=st.joints.temperature, load_torque=eq.servo_torques)
                est = force_from_torques(fmap, torques)
                e = est.force - force
                out[name].append((float(e @ np.linalg.solve(est.covariance, e)), bool(torques.moving.all()),
                                  np.abs(e), est.std))
    finally:
        robot.close()
    return out


@pytest.mark.parametrize("name", ["known", "nominal"])
def test_force_from_currents_is_within_its_covariance(run, name) -> None:
    rows = run[name][200:]  # after the first motion
    nis = np.array([r[0] for r in rows])
    moving = np.array([r[1] for r in rows])
    assert moving.sum() > 100 and (~moving).sum() > 100
    assert np.mean(nis < CHI2_3_999) > 0.99
    assert np.mean(nis) < 6.0  # not wildly pessimistic either (3 for an exact covariance)


def test_moving_the_friction_is_known_and_the_estimate_is_sharper(run) -> None:
    rows = run["known"][200:]
    sd_moving = np.median([r[3][2] for r in rows if r[1]])
    sd_rest = np.median([r[3][2] for r in rows if not r[1]])
    assert sd_moving < 0.5 * sd_rest  # the stiction band at rest, the sliding friction's scatter moving
    err_moving = np.median([r[2][2] for r in rows if r[1]])
    assert err_moving < 0.3  # N: a 0.4 N load is seen while sliding
