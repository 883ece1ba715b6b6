"""Force from servo torques: d(servo torques)/d(wrench) against finite differences, and the
linear torque-to-force map against the nonlinear model."""

from __future__ import annotations

import numpy as np
import pytest

from model import DEFAULT_CONFIG, sensitivities, solve
from model.estimation.currents import force_from_torques, torque_force_map
from model.servo.inverse import ShaftTorques

Q = np.radians([20.0, 30.0, 15.0])


@pytest.fixture(scope="module")
def unloaded():
    eq = solve(DEFAULT_CONFIG, Q)
    return eq, sensitivities(eq)


@pytest.mark.parametrize("j", range(6))
def test_servo_torque_wrench_sensitivity_matches_finite_differences(unloaded, j) -> None:
    eq, S = unloaded
    h = 1e-3 if j < 3 else 1e-5
    dw = np.eye(6)[j]
    up = solve(DEFAULT_CONFIG, Q, h * dw[:3], h * dw[3:], initial=eq)
    dn = solve(DEFAULT_CONFIG, Q, -h * dw[:3], -h * dw[3:], initial=eq)
    fd = (up.servo_torques - dn.servo_torques) / (2 * h)
    assert np.allclose(S.dservo_torques_dwrench[:, j], fd, rtol=1e-5, atol=1e-9)


def test_a_downward_pull_turns_every_arm_down() -> None:
    """Physics: a hanging mass pulls the platform down, the rods pull the arm tips down:
    every servo torque grows in the sense of growing q (arm down)."""
    S = sensitivities(solve(DEFAULT_CONFIG, Q))
    assert np.all(S.dservo_torques_dwrench[:, 2] < 0)  # d tau / d fz < 0: fz < 0 raises tau


def _torques(t: float, tau: np.ndarray, var: float) -> ShaftTorques:
    z = np.zeros(3)
    return ShaftTorques(t, tau, np.full(3, var), z, z, np.zeros(3, bool), np.zeros(3, int), np.zeros(3, bool), z)


@pytest.mark.parametrize("force", [(0.0, 0.0, -0.09), (0.0, 0.0, -0.633), (0.12, -0.08, -0.25)])
def test_linear_map_inverts_the_model_within_a_few_percent(unloaded, force) -> None:
    eq, S = unloaded
    fmap = torque_force_map(eq, S)
    f = np.asarray(force)
    tau = solve(DEFAULT_CONFIG, Q, f, initial=eq).servo_torques  # the nonlinear model under load
    est = force_from_torques(fmap, _torques(0.0, tau, 1e-8))
    assert est.reliable
    assert np.linalg.norm(est.force - f) <= 0.03 * np.linalg.norm(f) + 1e-4
    # the covariance is J^-1 S J^-T
    Jinv = np.linalg.inv(S.dservo_torques_dwrench[:, :3])
    assert np.allclose(est.covariance, Jinv @ (1e-8 * np.eye(3)) @ Jinv.T)


def test_linearised_at_a_loaded_equilibrium_it_is_exact_there(unloaded) -> None:
    eq0, _ = unloaded
    f = np.array([0.05, 0.02, -0.4])
    eq = solve(DEFAULT_CONFIG, Q, f, initial=eq0)
    fmap = torque_force_map(eq)
    est = force_from_torques(fmap, _torques(0.0, np.array(eq.servo_torques), 1e-8))
    assert np.allclose(est.force, f, atol=1e-9)


def test_a_map_moved_to_a_nearby_equilibrium_keeps_its_slopes_and_inverts_as_a_fresh_one(unloaded) -> None:
    eq0, S = unloaded
    fmap = torque_force_map(eq0, S)
    _ = fmap.condition, fmap.J_inverse  # worked out once, here
    eq = solve(DEFAULT_CONFIG, Q + np.radians([0.2, -0.1, 0.1]), np.array([0.0, 0.0, -0.2]), initial=eq0)
    moved = fmap.moved_to(eq)
    assert moved.J is fmap.J and moved.J_inverse is fmap.J_inverse and moved.condition == fmap.condition
    assert np.array_equal(moved.q, eq.q) and np.array_equal(moved.tau_eq, eq.servo_torques)
    fresh = type(fmap)(np.array(eq.q), np.array(eq.force), np.array(eq.servo_torques), np.array(fmap.J))
    tau = np.array(eq.servo_torques) + np.array([1e-3, -2e-3, 5e-4])
    a, b = force_from_torques(moved, _torques(0.0, tau, 1e-8)), force_from_torques(fresh, _torques(0.0, tau, 1e-8))
    assert np.allclose(a.force, b.force, rtol=1e-12, atol=1e-15) and np.allclose(a.covariance, b.covariance, rtol=1e-12)
