"""Teleoperation's pure core: the mapping and its clutch, the force back, the fade, and the
passivity observer and controller on a delayed contact (deterministic simulations, and random
operator motions through hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from model.errors import InvalidRequest
from model.teleop import (
    FADE_S,
    PassivityOptions,
    PassivityState,
    TeleopMapping,
    fade,
    force_to_master,
    handle_velocity,
    led,
    active,
    generated,
    held_work,
    observe,
    offset_for,
    passivity_step,
    target_of,
    toward,
    workspace_corners,
)

ROT = (0.0, 0.0, math.pi / 2)  # the master's x is the world's y


def test_a_target_is_the_offset_plus_the_scaled_and_turned_handle():
    m = TeleopMapping.make(scale=0.5, rotation_vector=ROT)
    offset = np.array([0.01, -0.02, 0.13])
    p = target_of(m, offset, np.array([0.01, 0.0, 0.002]))
    assert np.allclose(p, offset + [0.0, 0.005, 0.001])


def test_engaging_and_clutching_never_move_the_target():
    m = TeleopMapping.make(scale=0.3, rotation_vector=(0.1, -0.2, 0.3))
    p_robot = np.array([0.004, 0.002, 0.12])
    x1 = np.array([0.02, -0.01, 0.03])
    offset = offset_for(m, x1, p_robot)  # engage: the handle anywhere maps onto where the robot is
    assert np.allclose(target_of(m, offset, x1), p_robot)
    x2 = x1 + [0.01, 0.0, 0.0]
    p2 = target_of(m, offset, x2)
    assert np.allclose(p2 - p_robot, 0.3 * (m.R_world_master @ [0.01, 0.0, 0.0]))
    # clutch: the hand moves back 40 mm with the robot still, and re-centres on release
    x3 = x2 - [0.04, 0.0, 0.0]
    offset = offset_for(m, x3, p2)
    assert np.allclose(target_of(m, offset, x3), p2)
    assert np.allclose(target_of(m, offset, x3 + [0.01, 0, 0]) - p2, 0.3 * (m.R_world_master @ [0.01, 0.0, 0.0]))


def test_the_force_comes_back_turned_scaled_and_saturated_with_its_covariance():
    m = TeleopMapping.make(force_scale=4.0, force_limit=1.0, rotation_vector=ROT)
    C = np.diag([1e-4, 4e-4, 9e-4])
    F, C_m, cut = force_to_master(m, np.array([0.0, 0.1, -0.05]), C)
    assert not cut and np.allclose(F, [0.4, 0.0, -0.2])  # world y is the master's x
    assert np.allclose(np.diag(C_m), 16 * np.array([4e-4, 1e-4, 9e-4]))
    F, _, cut = force_to_master(m, np.array([0.0, 1.0, 0.0]), C)
    assert cut and np.isclose(np.linalg.norm(F), 1.0) and np.allclose(F / np.linalg.norm(F), [1.0, 0.0, 0.0])


def test_a_round_trip_through_the_rotation_is_exact():
    m = TeleopMapping.make(rotation_vector=(0.3, 0.2, -0.1))
    R = Rotation.from_rotvec((0.3, 0.2, -0.1)).as_matrix()
    assert np.allclose(m.R_world_master, R) and np.allclose(m.rotation_vector, (0.3, 0.2, -0.1))


def test_the_target_moves_at_the_speed_bound():
    a, b = np.zeros(3), np.array([0.003, 0.004, 0.0])
    assert np.allclose(toward(a, b, 0.001), [0.0006, 0.0008, 0.0])
    assert np.allclose(toward(a, b, 0.01), b)


def test_the_masters_box_maps_into_the_world():
    m = TeleopMapping.make(scale=0.1, workspace_lo=(-0.05, -0.05, -0.05), workspace_hi=(0.05, 0.05, 0.05))
    c = workspace_corners(m, np.array([0.0, 0.0, 0.13]))
    assert c.shape == (8, 3)
    assert np.allclose(c.min(axis=0), [-0.005, -0.005, 0.125]) and np.allclose(c.max(axis=0), [0.005, 0.005, 0.135])


@pytest.mark.parametrize("field, kwargs, text", [
    ("scale", {"scale": 0.0}, "scale: expected a number in (0, 10]"),
    ("scale", {"scale": True}, "scale: expected a number"),
    ("force_limit", {"force_limit": 50.0}, "force_limit"),
    ("rotation_vector", {"rotation_vector": (0.0, math.nan, 0.0)}, "rotation_vector"),
    ("workspace_hi", {"workspace_hi": (-0.1, 0.05, 0.05)}, "workspace_hi: every component"),
    ("lead_s", {"lead_s": -0.01}, "lead_s: expected a number in [0, 0.1]"),
    ("lead_s", {"lead_s": 0.5}, "lead_s"),
])
def test_a_bad_mapping_is_refused_naming_its_field(field, kwargs, text):
    with pytest.raises(InvalidRequest, match=field) as info:
        TeleopMapping.make(**kwargs)
    assert text in str(info.value)


def test_the_fade_takes_its_time_both_ways():
    level, steps = 1.0, 0
    while level > 0.0:
        level = fade(level, 0.01, on=False)
        steps += 1
    assert steps == round(FADE_S / 0.01)
    assert fade(0.0, 0.05, on=True) == pytest.approx(0.05 / FADE_S)
    assert fade(0.9, 1.0, on=True) == 1.0


# --- passivity ----------------------------------------------------------------------------------
def test_the_observer_sums_the_operators_work():
    s = PassivityState()
    s = observe(s, -0.002)  # the operator pushed against the force: energy in
    s = observe(s, 0.0005)  # the force pushed the hand back: energy out
    assert s.energy == pytest.approx(0.0015) and s.minimum == 0.0
    s = observe(s, 0.003)
    assert s.energy == pytest.approx(-0.0015) and s.minimum == pytest.approx(-0.0015)
    assert generated([0.0, 0.0015, 0.001], s.energy) == pytest.approx(0.003)
    assert generated([], 0.2) == 0.0


def test_the_controller_damps_exactly_the_deficit_and_no_more():
    opts = PassivityOptions()
    dt, v = 0.001, np.array([0.01, 0.0, 0.0])
    f = np.array([0.5, 0.0, 0.0])  # pushing along the motion: it would take 5e-6 J out this step
    out, s = passivity_step(PassivityState(energy=2e-6), opts, force_applied=np.zeros(3), displacement=v * dt,
                            dt=dt, force=f)
    assert s.alpha > 0.0 and s.active
    after = s.energy - float(out @ v) * dt
    assert after == pytest.approx(0.0, abs=1e-15)  # exactly the missing energy dissipated
    out, s = passivity_step(PassivityState(energy=1.0), opts, force_applied=np.zeros(3), displacement=v * dt,
                            dt=dt, force=f)
    assert s.alpha == 0.0 and np.array_equal(out, f)  # enough energy stored: the force as it is
    out, s = passivity_step(PassivityState(energy=-1.0), opts, force_applied=np.zeros(3), displacement=v * dt,
                            dt=dt, force=f, enabled=False)
    assert s.alpha == 0.0 and np.array_equal(out, f)  # the observer alone


def test_the_energy_is_the_work_of_the_force_held_over_the_period():
    # a force held over a period does F . dx on the handle whatever the motion inside the period
    assert held_work(np.array([1.0, -2.0, 0.5]), np.array([1e-3, 1e-3, 2e-3])) == pytest.approx(0.0)
    assert held_work([0.0, 0.0, 2.0], [0.0, 0.0, -1e-3]) == pytest.approx(-2e-3)
    # the same-sample sum of Hannaford & Ryu 2002 (f(n) v(n) dT) is not it when the force steps:
    # a force switched on at the sample the handle arrives counts the whole step, the held one none
    f, x = np.array([[0.0], [1.0]]), np.array([[0.0], [1e-3]])
    same_sample = float(f[1] @ (x[1] - x[0]))
    held = held_work(f[0], x[1] - x[0])
    assert same_sample == pytest.approx(1e-3) and held == 0.0
    opts = PassivityOptions()
    assert not active(-opts.threshold, opts) and active(-opts.threshold - 1e-9, opts)


def _delayed_contact(passivity: bool, *, wall: float = 660.0, delay_periods: int = 2, seconds: float = 3.0,
                     plan=None, options: PassivityOptions | None = None, k_hand: float = 400.0):
    """A hand (``k_hand`` N/m, 4 N s/m, 0.15 kg) moves a handle along its ``plan`` (default:
    8 mm towards a wall 3 mm away over 1.5 s, then held); the wall's force is computed at 100 Hz
    from a position ``delay_periods // 2`` periods late and reaches the handle the rest of the
    delay later (a 100 Hz link); the master runs the observer and controller at 1 kHz, the force
    held over each of its 1 ms periods (the hand's physics sees the held force, the observer
    counts its held work). Returns the handle's positions and the final state."""
    m, b_hand, dt, period = 0.15, 4.0, 0.001, 0.01
    opts = options or PassivityOptions()
    if plan is None:
        def plan(t: float) -> float:
            return 0.008 * (0.5 - 0.5 * math.cos(math.pi * min(1.0, t / 1.5)))
    x = v = 0.0
    state, applied, desired, x_prev = PassivityState(), np.zeros(3), 0.0, 0.0
    up: list[tuple[float, float]] = []
    down: list[tuple[float, float]] = []
    seen = 0.0
    xs = []
    for k in range(int(seconds / dt)):
        t = k * dt
        up.append((t + (delay_periods // 2) * period, x))
        while up and up[0][0] <= t:
            seen = up.pop(0)[1]
        if k % 10 == 0:
            down.append((t + (delay_periods - delay_periods // 2) * period, -wall * max(0.0, seen - 0.003)))
        while down and down[0][0] <= t:
            desired = down.pop(0)[1]
        f, state = passivity_step(state, opts, force_applied=applied, displacement=np.array([x - x_prev, 0, 0]), dt=dt,
                                  force=np.array([desired, 0.0, 0.0]), enabled=passivity)
        applied, x_prev = f, x
        v += (k_hand * (plan(t) - x) - b_hand * v + f[0]) / m * dt
        x += v * dt
        xs.append(x)
        if abs(x) > 1.0:  # ran away: the verdict is in
            break
    return np.array(xs), state, opts


def test_a_delayed_stiff_wall_oscillates_without_the_controller_and_holds_with_it():
    xs_off, s_off, _ = _delayed_contact(False)
    xs_on, s_on, opts = _delayed_contact(True)
    last = slice(-1000, None)  # the last second: the hand holds still against the wall
    assert np.ptp(xs_off[last]) > 0.01  # grows into a violent oscillation (tens of mm and more)
    assert s_off.minimum < -1.0  # the channel produced joules
    assert np.ptp(xs_on[last]) < 0.3e-3  # with the controller: rests against the wall
    balance = (400.0 * 0.008 + 660.0 * 0.003) / (400.0 + 660.0)  # hand and wall in equilibrium: 4.89 mm
    assert abs(xs_on[-1] - balance) < 0.1e-3
    assert s_on.minimum >= -opts.threshold  # the energy never fell below the threshold
    assert s_on.dissipated > 0.0


def test_a_damper_beyond_the_devices_one_step_bound_produces_the_energy_it_should_dissipate():
    # 2000 N s/m on a 0.15 kg handle at 1 kHz (m / dT = 150): the damper reverses the handle
    # within a period, the held damper force then works on the operator, the energy falls
    _, s_big, opts = _delayed_contact(True, wall=3000.0, seconds=4.0, options=PassivityOptions(alpha_max=2000.0))
    assert s_big.minimum < -5 * opts.threshold
    _, s_ok, opts = _delayed_contact(True, wall=3000.0, seconds=4.0)
    assert s_ok.minimum >= -opts.threshold


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(depth=st.floats(0.004, 0.010), t_in=st.floats(1.0, 2.0), wobble=st.floats(0.0, 0.0005),
       freq=st.floats(0.2, 2.0), wall=st.floats(200.0, 1000.0), delay_periods=st.integers(1, 3),
       k_hand=st.floats(200.0, 800.0))
def test_the_energy_never_falls_below_the_threshold_for_random_operator_motions(
        depth, t_in, wobble, freq, wall, delay_periods, k_hand):
    # the operator pushes into a delayed stiff wall (at most 1000 N/m, 30 ms) at up to 16 mm/s and
    # holds there with a wobble; the damper (100 N s/m) keeps the held-force energy above the
    # threshold. Beyond this (faster impacts, a pull-out of a contact whose stored energy the
    # delay has spent) it cannot: docs/teleop.md, "Passivity"
    def plan(t: float) -> float:
        return depth * (0.5 - 0.5 * math.cos(math.pi * min(1.0, t / t_in))) + wobble * math.sin(2 * math.pi * freq * t)

    xs, s_on, opts = _delayed_contact(True, wall=wall, delay_periods=delay_periods, seconds=3.5, plan=plan,
                                      k_hand=k_hand)
    assert s_on.minimum >= -opts.threshold
    assert np.all(np.abs(xs) < 0.05)  # no runaway


def _stale_force_push(guard, *, force_n: float, speed: float, delay_s: float, duration_s: float = 1.5) -> float:
    """A master that does not damp, its handle moving at ``speed`` [m/s] along a force of
    ``force_n`` [N] that pushes it (a stale estimate): the lowest energy [J] when the server's
    ``guard(energy, gain, dt) -> gain``, run every 10 ms on the energy the master reported
    ``delay_s`` ago, sets the gain whose force reaches the handle ``delay_s`` later."""
    dt_m, period = 1e-3, 0.01
    lag = int(round(delay_s / dt_m))
    energy, lowest, gain = 0.0, 0.0, 1.0
    energies: list[float] = []
    sent: list[float] = [1.0] * (lag + 1)  # the gain on the wire, one per master step
    for n in range(int(duration_s / dt_m)):
        energy -= held_work(np.array([force_n * sent[0], 0, 0]), np.array([speed * dt_m, 0, 0]))
        lowest = min(lowest, energy)
        energies.append(energy)
        if n % int(period / dt_m) == 0:
            seen = energies[max(0, len(energies) - 1 - lag)]
            gain = guard(seen, gain, period)
        sent = sent[1:] + [gain]
    return lowest


def test_the_guard_keeps_a_stale_force_on_a_moving_handle_above_the_threshold():
    """The server's guard lowers the force as the channel produces energy: a 1 N force pushing a
    handle along at 10 mm/s (10 mW), through 5 ms each way, leaves the energy above -1 mJ. A
    guard that starts only at the threshold lets it pass (what the benchmark's wall saw after
    the hung load: -1.2 mJ)."""
    from model.teleop import GUARD_TO, guard_gain

    opts = PassivityOptions()

    def following(energy, gain, dt):
        return min(guard_gain(energy, opts), fade(gain, dt, on=True))

    def at_threshold(energy, gain, dt):
        return fade(gain, dt, on=not active(energy, opts))

    for force_n, speed in ((1.0, 0.01), (0.5, 0.02), (3.0, 0.003)):
        lowest = _stale_force_push(following, force_n=force_n, speed=speed, delay_s=0.005)
        assert -opts.threshold < lowest <= -0.9 * GUARD_TO * opts.threshold, (force_n, speed, lowest)
    assert _stale_force_push(at_threshold, force_n=1.0, speed=0.01, delay_s=0.005) < -opts.threshold


def test_the_guards_gain_follows_the_energy_produced():
    from model.teleop import GUARD_FROM, GUARD_TO, guard_gain

    opts = PassivityOptions()
    th = opts.threshold
    assert guard_gain(0.01, opts) == 1.0 and guard_gain(-GUARD_FROM * th, opts) == 1.0
    assert guard_gain(-GUARD_TO * th, opts) == 0.0 and guard_gain(-5 * th, opts) == 0.0
    mid = -0.5 * (GUARD_FROM + GUARD_TO) * th
    assert guard_gain(mid, opts) == pytest.approx(0.5)
    e = np.linspace(-th, 0.0, 101)
    g = [guard_gain(x, opts) for x in e]
    assert all(a <= b for a, b in zip(g, g[1:]))  # more energy produced, never more force


def test_the_handles_velocity_is_the_slope_of_its_last_samples():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.0008, 0.0012, 60))  # a 1 kHz master's jittered clock
    v = np.array([0.03, -0.01, 0.02])
    x = np.array([0.01, 0.0, -0.02]) + np.outer(t, v)
    assert np.allclose(handle_velocity(t, x), v, atol=1e-12)  # exact on a straight line
    # only the window counts: a hand that turned 25 ms ago has its new velocity
    x_turn = np.where((t < t[-1] - 0.025)[:, None], x, x[t < t[-1] - 0.025][-1] + np.outer(t - (t[-1] - 0.025), -v))
    assert np.allclose(handle_velocity(t, x_turn), -v, atol=1e-12)
    # a quantised position's noise (1 um) averages out over 20 samples: within a few mm/s
    noisy = np.round(x / 1e-6) * 1e-6
    assert np.allclose(handle_velocity(t, noisy), v, atol=3e-3)


def test_a_handle_with_too_few_recent_samples_has_no_velocity():
    assert np.array_equal(handle_velocity([], np.zeros((0, 3))), np.zeros(3))
    assert np.array_equal(handle_velocity([1.0, 1.001], [[0, 0, 0], [0.001, 0, 0]]), np.zeros(3))
    # a master that resumes after a silence: its samples before it are out of the window
    t = [0.0, 0.001, 0.002, 0.5, 0.501]
    x = [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0.01, 0, 0], [0.0101, 0, 0]]
    assert np.array_equal(handle_velocity(t, x), np.zeros(3))


def test_a_slower_masters_last_three_samples_give_its_velocity():
    t = np.arange(6) * 0.01  # 100 Hz: two samples in a 20 ms window, three span 20 ms
    v = np.array([0.02, 0.0, -0.01])
    assert np.allclose(handle_velocity(t, np.outer(t, v)), v, atol=1e-12)
    slow = np.arange(4) * 0.04  # 25 Hz: three span 80 ms, too old to lead by
    assert np.array_equal(handle_velocity(slow, np.outer(slow, v)), np.zeros(3))


def test_the_lead_carries_the_handle_ahead_by_its_velocity_and_no_further_than_its_bound():
    x, v = np.array([0.01, 0.02, 0.0]), np.array([0.05, 0.0, 0.0])
    assert np.allclose(led(x, v, 0.02), [0.011, 0.02, 0.0])
    assert np.array_equal(led(x, v, 0.0), x)
    fast = np.array([0.3, 0.4, 0.0])  # 0.5 m/s for 20 ms: 10 mm, held at the bound (2 mm)
    assert np.allclose(led(x, fast, 0.02), x + [0.0012, 0.0016, 0.0])
    # the sample's age adds to the lead, up to 20 ms: a silent master is not dead-reckoned
    assert np.allclose(led(x, v, 0.02, 0.005), [0.01125, 0.02, 0.0])
    assert np.allclose(led(x, v, 0.02, 0.5), led(x, v, 0.02, 0.02))
