"""The simulated world's spring wall, and the servos' stream profile."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware import make_simulated_robot
from hardware.control_table import ACCELERATION_SCALE
from model import solve
from model.mechanics.contact import SpringWall, wall_contact

Q0 = np.radians([30.0, 30.0, 30.0])


@pytest.fixture(scope="module")
def robot():
    r = make_simulated_robot(cameras=False, q0=Q0, emulate_timing=False)
    yield r
    r.close()


def test_a_wall_in_reach_pushes_the_true_sphere_and_its_servos_feel_it(robot):
    world = robot.simulator
    q = world.true_q()
    free = solve(world.twin.config, q)
    p = np.asarray(free.platform_position)
    torques_free = np.asarray(world.load_model()(q))
    wall = SpringWall.make(p - [0.002, 0.0, 0.0], [-1.0, 0.0, 0.0], 800.0)  # the sphere 2 mm into it
    world.set_wall(wall)
    try:
        force = world.external_force()
        expected = wall_contact(world.twin.config, q, wall).force
        assert np.allclose(force, expected, atol=1e-6) and force[0] < -0.1
        torques = np.asarray(world.load_model()(q))
        assert np.allclose(torques, solve(world.twin.config, q, force).servo_torques, atol=1e-6)
        assert np.max(np.abs(torques - torques_free)) > 1e-3
        world.set_load((0.0, 0.0, -0.2))  # a hung load adds to the wall's push
        both = world.external_force()
        assert both[2] == pytest.approx(-0.2) and both[0] < -0.1
    finally:
        world.set_wall(None)
        world.set_load((0.0, 0.0, 0.0))
    assert np.array_equal(world.external_force(), np.zeros(3))


def test_the_servos_take_the_stream_profile_and_a_start_restores_the_goals_one(robot):
    servos = robot.servos

    def profile() -> list[int]:
        return [servos.bus.read_item(j.servo_id, "profile_acceleration") for j in servos.setup.joints]

    goals = math.ceil(servos.limits.max_acceleration / ACCELERATION_SCALE)
    stream = math.ceil(servos.limits.stream_acceleration / ACCELERATION_SCALE)
    assert profile() == [goals] * 3
    robot.set_streaming(True)
    assert profile() == [stream] * 3 and servos.streaming
    robot.set_streaming(False)
    assert profile() == [goals] * 3
    robot.set_streaming(True)
    servos.start()  # a reset after a stop starts again with the goals' profile
    assert profile() == [goals] * 3 and not servos.streaming
