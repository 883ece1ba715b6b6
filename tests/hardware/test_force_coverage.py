"""The fused force on the dashboard's simulated robot is honest: over a random sequence of
moves (at the dashboard's joint speed, to large angles too), rests, load changes and a
stretch without vision (untared vision, biased by the model's mismatch at each pose), its 2-sigma band covers the true force at least 95 % of the time,
and where the band is wider than the force the message says "no force information".

The publisher is the dashboard's (``ForceStream``'s: the datasheet's servo constants, no
servo calibration); vision estimates arrive at 3 Hz, 0.3 s after their capture, drawn about
the true force with the covariance they state (the real estimator's honesty is the
benchmark's, ``trirod bench fusion``: case ``dashboard``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware import make_simulated_robot
from hardware.virtual_clock import VirtualClock
from model import DEFAULT_CONFIG
from model.estimation.results import ForceEstimate
from model.fusion import ForcePublisher

DT = 0.01
SPEED = math.radians(60.0)  # the dashboard's setpoint speed
VISION_PERIOD = 33  # ticks: 3 Hz
LATENCY = 30  # ticks: 0.3 s


def _mismatch(q: np.ndarray) -> np.ndarray:
    """An untared estimate's bias: the model's static mismatch, smooth in the joints (0.2 N)."""
    return 0.2 * np.sin(np.array([[2.0, -1.0, 0.5], [0.7, 1.9, -1.2], [-1.1, 0.4, 2.2]]) @ q + [0.3, 1.7, 4.0])


def _vision(rng, f_true: np.ndarray, q: np.ndarray, sd: float) -> ForceEstimate:
    """An untared estimate: the true force, the pose's mismatch, and image noise of ``sd``."""
    cov = sd**2 * np.eye(3)
    return ForceEstimate(force=f_true + _mismatch(q) + rng.normal(0.0, sd, 3), converged=True, reliable=True,
                         message="", covariance=cov, method="synthetic", n_solves=0, time_s=0.0, q=q, tared=False)


@pytest.fixture(scope="module")
def sequence():
    """(true force, message) at every tick of one seeded sequence, and which ticks had vision."""
    rng = np.random.default_rng(23)
    clock = VirtualClock(1000)
    robot = make_simulated_robot(DEFAULT_CONFIG, cameras=False, clock=clock, safe_region=None)
    world = robot.simulator
    pub = ForcePublisher(DEFAULT_CONFIG)  # what the dashboard runs without --servo-calibration
    rows, pending = [], []
    goal = np.zeros(3)
    target = np.zeros(3)
    vision_on = True
    try:
        events = ["move", "rest", "load", "move", "load", "rest", "move", "blind", "load", "move", "sight", "rest",
                  "load", "move", "move", "load", "rest"]
        for event in events:
            if event == "move":
                target = np.radians(rng.uniform(0.0, 90.0, 3))
            elif event == "load":
                mass = float(rng.choice([0.0, 0.0092, 0.02, 0.03, 0.05]))
                world.set_load((float(rng.normal(0, 0.05)), float(rng.normal(0, 0.05)), -9.81 * mass))
            elif event in ("blind", "sight"):
                vision_on = event == "sight"
            for _ in range(int(rng.integers(150, 300))):
                clock.t += DT
                step = np.clip(target - goal, -SPEED * DT, SPEED * DT)
                goal = goal + step
                robot.set_goal(goal)
                k = len(rows)
                while pending and pending[0][0] <= k:
                    _, t_cap, est = pending.pop(0)
                    pub.add_vision(est, t_cap)
                st = robot.read_state().joints
                f_true = np.array(world.force)
                if vision_on and k % VISION_PERIOD == 0:
                    pending.append((k + LATENCY, st.timestamp, _vision(rng, f_true, world.true_q(), 0.02)))
                msg = pub.update(st.timestamp, st.q, st.velocity, st.current, st.temperature)
                rows.append((f_true, msg, vision_on))
    finally:
        robot.close()
    return rows


def test_the_two_sigma_band_covers_the_true_force_95_percent_of_the_time(sequence) -> None:
    covered = [bool(np.all(np.abs(m.fused.force - f) <= 2.0 * m.fused.sd)) for f, m, _ in sequence]
    assert len(covered) > 3000
    assert np.mean(covered) >= 0.95, np.mean(covered)


def test_the_uncalibrated_servo_model_is_said_and_its_currents_are_not_fused(sequence) -> None:
    assert all(not m.servo_model.calibrated and m.servo_model.source == "nominal" for _, m, _ in sequence)
    assert all("currents" not in m.sources for _, m, _ in sequence)
    cur = [m for _, m, _ in sequence if m.currents is not None]
    assert cur and all(not m.currents_informative and "not calibrated" in m.currents_reason for m in cur)


def test_where_the_band_is_wider_than_the_force_the_message_says_no_force_information(sequence) -> None:
    seen = {True: 0, False: 0}
    for _, m, _ in sequence:
        wide = 2.0 * float(np.max(m.fused.sd)) >= float(np.linalg.norm(m.fused.force))
        assert m.information.force is (not wide)
        if wide:
            assert m.information.reason.startswith("no force information")
        seen[m.information.force] += 1
    assert seen[True] > 500 and seen[False] > 100  # both verdicts occur in the sequence
    # without vision for more than a second, nothing measures the force: the band opens to the prior
    blind = [m for _, m, vis in sequence if not vis]
    late = blind[len(blind) // 2:]
    assert late and all(not m.information.force for m in late)
    assert all(np.min(m.fused.sd) > 1.0 for m in late)
    assert "vision estimate fused is" in late[-1].information.reason
