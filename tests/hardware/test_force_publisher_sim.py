"""The force publisher on the simulated robot: a message per reading, valid against the
schema, vision fused at its capture time, the sources it states; without a servo
calibration the currents are not fused (unless asked, as here for a second publisher)."""

from __future__ import annotations

import json
import math

import jsonschema
import numpy as np

from hardware import make_simulated_robot
from hardware.virtual_clock import VirtualClock
from model import DEFAULT_CONFIG
from model.estimation.results import ForceEstimate
from model.fusion import FORCE_MESSAGE_SCHEMA, ForcePublisher


def test_publisher_on_the_simulated_robot() -> None:
    clock = VirtualClock(20)
    robot = make_simulated_robot(cameras=False, clock=clock, safe_region=None)
    pub = ForcePublisher(DEFAULT_CONFIG)
    pub_currents = ForcePublisher(DEFAULT_CONFIG, fuse_uncalibrated=True)
    f_true = np.array([0.0, 0.0, -0.3])
    robot.simulator.set_load(tuple(f_true))
    msgs, with_currents, captured = [], [], None
    try:
        for k in range(160):
            clock.t += 0.01
            robot.set_goal(np.radians([20.0, 25.0, 15.0]) * min(1.0, k / 80))
            j = robot.read_state().joints
            if k == 120:
                captured = j.timestamp  # frames taken now, their estimate ready 0.25 s later
            if k == 145:
                est = ForceEstimate(f_true + 0.002, True, True, "ok", 1e-5 * np.eye(3), "geom-lm", 1, 0.1,
                                    j.q, tared=True)
                assert pub.add_vision(est, captured)
            msgs.append(pub.update(j.timestamp, j.q, j.velocity, j.current, j.temperature, wall_time=1.7e9 + k))
            with_currents.append(pub_currents.update(j.timestamp, j.q, j.velocity, j.current, j.temperature))
    finally:
        robot.close()
    for m in msgs[::20] + msgs[-3:]:
        jsonschema.validate(json.loads(m.to_json()), FORCE_MESSAGE_SCHEMA)
    assert [m.seq for m in msgs] == list(range(1, 161))
    moving = [m for m in with_currents[10:75] if any(m.currents_moving)]
    assert moving and all("currents" in m.sources and m.currents_informative for m in moving)
    assert not msgs[0].servo_model.calibrated
    assert all("currents" not in m.sources and not m.currents_informative for m in msgs)
    after = msgs[145]  # the reading right after the estimate came
    assert "vision" in after.sources and after.vision.accepted and math.isclose(after.vision_age_s, after.t - captured)
    # fused at its capture time: the force is the vision's, to well inside its band
    assert np.all(np.abs(msgs[-1].fused.force - f_true) < 0.01)
    assert np.all(msgs[-1].fused.sd < 0.02)  # the estimate's 3 mN, the floor, then 0.4 s of random walk
