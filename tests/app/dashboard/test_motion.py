"""The motion service on its own, with a fake robot: goals, refusals, stops and faults."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest

from app.dashboard.motion import STREAM_MAX_DT_S, MotionService, Refused
from app.dashboard.parts import GOAL_TOLERANCE
from model import DEFAULT_CONFIG

from ..conftest_helpers import wait_for
from .fakes import FakeRobot, make_hub, started_motion

D = math.radians


@pytest.fixture()
def service():
    robot = FakeRobot(speed=D(200))
    hub, motion = started_motion(robot)
    yield hub, robot, motion
    motion.close()


def _strict_service(robot):
    return started_motion(robot, config=DEFAULT_CONFIG.replace(safety_factor=1.8))  # limit 2.0 GPa


def test_an_accepted_goal_is_reached_and_moving_lasts_until_the_tolerance(service):
    hub, robot, motion = service
    goal = np.radians([12.0, 5.0, 30.0])
    assert np.allclose(motion.move_joints(goal).result(2), goal)
    m = wait_for(lambda: (m := hub.motion).moving is False and m, 5, what="the goal")
    assert np.max(np.abs(m.q_present - goal)) <= GOAL_TOLERANCE
    assert np.array_equal(m.q_setpoint, m.q_goal)  # moving turned false only once the setpoint was there
    assert m.settled and m.model.converged and m.model.safety.safe


def test_a_refused_goal_names_the_limit_and_leaves_the_robot_where_it_is():
    robot = FakeRobot(speed=D(200))
    hub, motion = _strict_service(robot)
    try:
        with pytest.raises(Refused) as info:
            motion.move_joints(np.radians([90.0, 0.0, 0.0])).result(10)
        reason = info.value.reason
        assert "exceeds the safe limit 2.00 GPa" in reason
        assert "q1 can reach 0.0 to" in reason and "deg here" in reason
        hi = float(reason.split("q1 can reach 0.0 to ")[1].split(" deg")[0])
        assert 20.0 < hi < 90.0
        assert np.allclose(robot.q, 0.0) and not robot.sent
        assert hub.motion.message.startswith("refused")
    finally:
        motion.close()


def test_the_safe_band_covers_the_whole_box_on_the_default_robot(service):
    hub, _, _ = service
    m = wait_for(lambda: (m := hub.motion).safe_band is not None and m, 5)
    assert np.allclose(m.safe_band, [[0.0, math.pi / 2]] * 3)


def test_a_band_ends_where_the_path_check_refuses():
    hub, motion = _strict_service(FakeRobot())
    try:
        band = wait_for(lambda: (b := hub.motion.safe_band)[0, 1] < math.pi / 2 - 1e-9 and b, 30, what="a band")
        hi = float(band[0, 1])
        motion.move_joints([hi - D(0.2), 0.0, 0.0]).result(10)  # just inside: accepted
        with pytest.raises(Refused):
            motion.move_joints([hi + D(1.0), 0.0, 0.0]).result(10)
    finally:
        motion.close()


def test_emergency_stop_latches_refuses_goals_and_release_clears_it(service):
    hub, robot, motion = service
    assert motion.stop("test stop").result(2) is True
    m = hub.motion
    assert m.stopped and m.stop_reason == "test stop" and m.stop_source == "user" and robot.stops == ["test stop"]
    with pytest.raises(Refused, match="stopped"):
        motion.move_joints([0.1, 0.1, 0.1]).result(2)
    assert motion.release().result(2) is False
    assert not hub.motion.stopped and robot.resets == 1
    motion.move_joints([0.05, 0.05, 0.05]).result(2)


def test_a_stop_of_the_servo_layer_shows_with_its_source(service):
    hub, robot, motion = service
    robot.latched = "servo 2 reports overload"
    m = wait_for(lambda: (m := hub.motion).stopped and m, 1, what="the servo stop in the state")
    assert m.stop_source == "servo" and m.stop_reason == "servo 2 reports overload"
    with pytest.raises(Refused, match="overload"):
        motion.move_joints([0.1, 0.1, 0.1]).result(2)


def test_the_joints_are_stale_from_the_first_failed_reading(service):
    """The first failed reading names the fault and marks the joints stale in the same part
    (the stop is latched later, after BUS_LOST_AFTER_S: one lost packet is not a stop)."""
    hub, robot, _motion = service
    robot.read_fails = True
    m = wait_for(lambda: (lambda m: m if m.fault else None)(hub.motion), 2, what="the bus fault in the state")
    assert m.stale and not m.stopped
    robot.read_fails = False
    m = wait_for(lambda: (lambda m: m if m.connected and not m.fault else None)(hub.motion), 2, what="the bus back")
    assert not m.stale


def test_a_lost_bus_latches_a_stop_marks_the_joints_stale_logs_once_and_recovers(service, caplog):
    hub, robot, motion = service
    caplog.set_level(logging.INFO, logger="trirod.motion")
    robot.read_fails = True
    m = wait_for(lambda: (m := hub.motion).stopped and m.stale and m, 2, what="the lost bus in the state")
    assert m.stop_source == "bus" and "lost" in m.stop_reason and not m.connected and m.fault
    assert robot.stops and "lost" in robot.stops[-1]  # torque off was asked for
    import time

    time.sleep(0.5)  # 100 periods of failing reads
    lines = [r for r in caplog.records if r.name == "trirod.motion"]
    assert len(lines) <= 4, [r.getMessage() for r in lines]  # one per change of state, not per period
    assert motion.stop("pressed while the bus is gone").result(2) is True  # a stop is never refused
    robot.reset_fails = True
    with pytest.raises(Refused, match="cannot release"):
        motion.release().result(2)
    robot.read_fails = False
    robot.reset_fails = False
    wait_for(lambda: hub.motion.connected, 2, what="the bus back")
    assert hub.motion.stopped  # still latched until released
    assert motion.release().result(2) is False
    m = hub.motion
    assert not m.stopped and not m.stale and m.connected and not m.fault
    motion.move_joints([0.05, 0.0, 0.0]).result(2)


def test_a_lost_goal_packet_does_not_drop_the_goal(service):
    hub, robot, motion = service
    robot.send_fails = 3
    goal = np.radians([6.0, 6.0, 6.0])
    motion.move_joints(goal).result(2)
    m = wait_for(lambda: (m := hub.motion).settled and m, 5, what="the goal despite lost packets")
    assert np.allclose(m.q_goal, goal) and np.max(np.abs(m.q_present - goal)) <= GOAL_TOLERANCE


def test_a_refused_setpoint_stops_the_motion_and_says_why(service):
    hub, robot, motion = service
    robot.refuse_sends = True
    motion.move_joints(np.radians([5.0, 0.0, 0.0])).result(2)
    m = wait_for(lambda: (m := hub.motion).message.startswith("the servo layer refused") and m, 2)
    assert not m.moving and np.allclose(m.q_goal, m.q_present)


def test_bad_joints_are_invalid_and_out_of_the_box_a_conflict_before_the_loop(service):
    _, robot, motion = service
    for q in ([math.nan, 0, 0], [0, 0], "abc"):
        with pytest.raises(Refused) as info:
            motion.move_joints(q).result(1)
        assert info.value.kind == "invalid"
    with pytest.raises(Refused, match="outside the joint box") as info:
        motion.move_joints([D(100), 0, 0]).result(1)
    assert info.value.kind == "conflict" and not robot.sent


def test_the_simulated_load_and_a_real_robot_that_has_none():
    hub = make_hub()
    motion = MotionService(hub, FakeRobot(simulated=False))
    with pytest.raises(Refused, match="not simulated"):
        motion.set_sim_load([0, 0, -0.1]).result(1)


# --- the streaming-setpoint input ----------------------------------------------------------------
class _Source:
    """A stream that walks towards ``goal`` at the step it is allowed (or asks for more)."""

    name = "test master"

    def __init__(self, goal, *, greedy: bool = False, plan_s: float = 0.0) -> None:
        self.goal = np.asarray(goal, dtype=float)
        self.greedy = greedy
        self.plan_s = plan_s
        self.hold = False
        self.plans = 0
        self.steps: list[float] = []
        self.ended: list[str] = []

    def plan(self, now, q_present, q_setpoint):
        self.plans += 1
        if self.plan_s:
            time.sleep(self.plan_s)  # a plan as slow as a line check on a busy machine
        return not self.hold

    def step(self, q_setpoint, max_step):
        self.steps.append(max_step)
        if self.greedy:
            return self.goal
        return q_setpoint + np.clip(self.goal - q_setpoint, -max_step, max_step)

    def stream_ended(self, reason: str) -> None:
        self.ended.append(reason)


def test_a_stream_moves_the_robot_within_its_step_bound_and_refuses_goals_meanwhile(service):
    hub, robot, motion = service
    goal = np.radians([10.0, 4.0, 7.0])
    source = _Source(goal)
    assert motion.open_stream(source).result(2) is True
    assert robot.streaming  # the servos follow a stream now (their profile)
    with pytest.raises(Refused, match="teleoperation master .test master. holds the robot"):
        motion.move_joints(np.radians([1.0, 1.0, 1.0])).result(2)
    wait_for(lambda: np.allclose(hub.motion.q_setpoint, goal), 5, what="the stream's goal")
    steps = np.abs(np.diff(np.array(robot.sent), axis=0)).max(axis=1)
    bound = motion.stream_joint_speed * STREAM_MAX_DT_S  # the longest period a step may cover
    assert steps.max() <= bound * (1 + 1e-6)
    source.hold = True  # no setpoint: the robot holds
    n, plans = len(robot.sent), source.plans
    wait_for(lambda: source.plans > plans + 20, 5)
    assert len(robot.sent) == n
    assert motion.close_stream(source).result(2) is True and not robot.streaming
    assert source.ended == []  # closed by its owner: not told
    assert np.allclose(motion.move_joints(np.zeros(3)).result(2), 0.0)  # goals again


def test_a_slow_plan_does_not_slow_the_stream():
    # each period's plan takes most of the period: the step bound still counts from send to send,
    # so the joints move at the stream's speed (counted from the period's start, it gave 40 %)
    robot = FakeRobot(speed=D(400))
    hub, motion = started_motion(robot, rate_hz=100.0)
    try:
        source = _Source(np.radians([60.0, 0.0, 0.0]), plan_s=0.006)
        assert motion.open_stream(source).result(2) is True
        t0 = time.monotonic()
        wait_for(lambda: hub.motion.q_setpoint[0] >= D(40.0), 5, what="40 deg of the stream")
        speed = D(40.0) / (time.monotonic() - t0)
        assert speed >= 0.8 * motion.stream_joint_speed, f"{math.degrees(speed):.1f} deg/s"
        steps = np.abs(np.diff(np.array(robot.sent), axis=0)).max(axis=1)
        assert steps.max() <= motion.stream_joint_speed * STREAM_MAX_DT_S * (1 + 1e-6)
    finally:
        motion.close()


def test_a_stop_ends_the_stream_and_says_why(service):
    hub, robot, motion = service
    source = _Source(np.radians([20.0, 0.0, 0.0]))
    motion.open_stream(source).result(2)
    wait_for(lambda: len(robot.sent) > 3, 5)
    motion.stop("test stop").result(2)
    wait_for(lambda: source.ended, 5, what="the stream's end")
    assert source.ended == ["stopped: test stop"]
    with pytest.raises(Refused, match="stopped"):
        motion.open_stream(_Source(np.zeros(3))).result(2)


def test_a_setpoint_beyond_the_step_bound_ends_the_stream_and_sends_nothing(service):
    hub, robot, motion = service
    source = _Source(np.radians([30.0, 0.0, 0.0]), greedy=True)
    motion.open_stream(source).result(2)
    wait_for(lambda: source.ended, 5, what="the stream's end")
    assert "more than the" in source.ended[0] and "deg of this period" in source.ended[0]
    assert robot.sent == []
    assert np.allclose(motion.move_joints(np.radians([1.0, 0.0, 0.0])).result(2), np.radians([1.0, 0.0, 0.0]))


def test_only_one_stream_at_a_time(service):
    _, _, motion = service
    first = _Source(np.zeros(3))
    motion.open_stream(first).result(2)
    with pytest.raises(Refused, match="test master streams setpoints"):
        motion.open_stream(_Source(np.zeros(3))).result(2)
    assert motion.open_stream(first).result(2) is True  # the same source again: nothing changes
