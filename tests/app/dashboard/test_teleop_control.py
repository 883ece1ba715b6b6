"""The teleoperation controller on its own (no threads, no server): periods driven by hand.

Engagement anchors the mapping where the robot is (no jump), the clutch re-centres, a released
deadman or a silent master holds and fades the force, the stream's step bound holds, a target
beyond the workspace stops at the last safe step, and the force channel follows its rules."""

from __future__ import annotations

import math
import numpy as np
import pytest

from app.dashboard.teleop import Session
from app.dashboard.teleop_control import SILENT_AFTER_S, Sample, SessionMapping, TeleopController
from model import DEFAULT_CONFIG, solve
from model.fusion.messages import ForceBand, ForceMessage, force_verdict
from model.teleop import FADE_S, PassivityOptions, TeleopMapping

HOME = np.radians([30.0, 30.0, 30.0])
PERIOD = 0.01
MAX_STEP = math.radians(80.0) * PERIOD


class Rig:
    """A controller, its session and a robot that reaches every setpoint within the period."""

    def __init__(self, q0=HOME, mapping: TeleopMapping | None = None) -> None:
        self.session = Session("t1", "127.0.0.1:5000", None)  # type: ignore[arg-type]
        if mapping is not None:
            self.session.mapping = SessionMapping(mapping)
        self.states: list[tuple[str, str]] = []
        self.ctl = TeleopController(self.session, lambda: DEFAULT_CONFIG, options=PassivityOptions(),
                                    on_state=lambda s, r: self.states.append((s, r)))
        self.q = np.array(q0, dtype=float)
        self.now = 1000.0
        self.seq = 0
        self.sent: list[np.ndarray] = []
        self._hand: tuple | None = None
        self.silent = False
        """The master stops sending (its last sample ages)."""

    def hand(self, x, *, enable: bool = True, clutch: bool = False, v=(0.0, 0.0, 0.0)) -> None:
        """Where the handle is from now on (a sample every period, as a master streams them),
        moving at ``v`` [m/s] if given (each period's sample then ``v`` further on)."""
        self._hand = (np.asarray(x, dtype=float), enable, clutch, np.asarray(v, dtype=float), self.now)
        self._sample()

    def _sample(self) -> None:
        self.seq += 1
        x, enable, clutch, v, t0 = self._hand
        self.session.latest = Sample(self.seq, self.now, x + v * (self.now - t0), enable, clutch, self.now, v)

    def period(self, fused=None):
        """One control period: the setpoint (sent and reached), then the force message."""
        self.now += PERIOD
        if self._hand is not None and not self.silent:
            self._sample()
        q = self.ctl.step(self.q, MAX_STEP) if self.ctl.plan(self.now, self.q, self.q) else None
        if q is not None:
            assert np.max(np.abs(q - self.q)) <= MAX_STEP * (1 + 1e-9)
            self.q = q
            self.sent.append(q)
        band = fused or ForceBand(np.zeros(3), np.eye(3) * 4.0)
        msg = ForceMessage(self.seq, self.now, None, band, None, None, None, (), None, self.q,
                           information=force_verdict(band))
        import app.dashboard.teleop_control as tc

        real = tc.time.monotonic
        tc.time.monotonic = lambda: self.now  # the force channel reads the clock: ours
        try:
            out, _ = self.ctl.on_force(msg)
        finally:
            tc.time.monotonic = real
        return q, out

    def sphere(self) -> np.ndarray:
        return np.asarray(solve(DEFAULT_CONFIG, self.q).platform_position)


def test_engaging_anywhere_does_not_move_the_robot():
    rig = Rig()
    p0 = rig.sphere()
    rig.hand([0.03, -0.02, 0.01])  # the handle far from its origin
    q, out = rig.period()
    assert q is None and rig.sent == []
    assert out.state == "engaged" and np.allclose(out.target_m, p0, atol=1e-9)


def test_the_sphere_follows_the_handle_within_the_step_bound():
    rig = Rig()
    p0 = rig.sphere()
    rig.hand([0.0, 0.0, 0.0])
    rig.period()
    rig.hand([0.002, 0.0, -0.001])
    for _ in range(30):
        rig.period()
    assert np.allclose(rig.sphere() - p0, [0.002, 0.0, -0.001], atol=1e-6)
    steps = np.abs(np.diff(np.array(rig.sent), axis=0)).max(axis=1)
    assert steps.max() <= MAX_STEP * (1 + 1e-9)


@pytest.mark.parametrize("lead_s", [0.0, 0.015, 0.04])
def test_a_moving_handle_is_led_by_its_velocity_over_the_lead(lead_s):
    """The target is where the handle will be when the servos get there: its velocity times
    the mapping's lead (plus the sample's age, none here) ahead of the handle."""
    rig = Rig(mapping=TeleopMapping.make(lead_s=lead_s))
    p0 = rig.sphere()
    rig.hand([0.0, 0.0, 0.0])
    rig.period()  # engaged at rest: the robot does not move
    v = np.array([0.02, -0.01, 0.0])
    rig.hand([0.0, 0.0, 0.0], v=v)
    for _ in range(30):
        _, out = rig.period()
    x_now = v * (PERIOD * 30)
    assert np.allclose(np.asarray(out.target_m) - p0, x_now + v * lead_s, atol=1e-9)


def test_the_clutch_recentres_the_handle_without_moving_the_robot():
    rig = Rig(mapping=TeleopMapping.make(scale=0.5))
    rig.hand([0.0, 0.0, 0.0])
    rig.period()
    rig.hand([0.002, 0.0, 0.0])
    for _ in range(20):
        rig.period()
    p1 = rig.sphere()
    rig.hand([-0.03, 0.0, 0.0], clutch=True)  # the hand goes back with the clutch held
    q, out = rig.period()
    assert q is None and out.state == "clutched"
    rig.hand([-0.03, 0.0, 0.0])  # released: re-anchored where the robot is
    q, out = rig.period()
    assert q is None and np.allclose(rig.sphere(), p1, atol=1e-9)
    rig.hand([-0.028, 0.0, 0.0])  # 2 mm of hand, scale 0.5: 1 mm of sphere
    for _ in range(20):
        rig.period()
    assert np.allclose(rig.sphere() - p1, [0.001, 0.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("how, state", [("deadman", "disabled"), ("silence", "silent")])
def test_a_released_deadman_or_a_silent_master_holds_and_fades_the_force_out(how, state):
    rig = Rig()
    load = ForceBand(np.array([0.0, 0.0, -0.3]), np.eye(3) * 1e-4)
    rig.hand([0.0, 0.0, 0.0])
    for _ in range(int(FADE_S / PERIOD) + 2):  # the force fades in
        _, out = rig.period(load)
    assert out.fade == 1.0 and np.allclose(out.force_n, [0.0, 0.0, -0.3])
    rig.hand([0.005, 0.0, 0.0])
    rig.period(load)  # on its way: a few waypoints queued
    if how == "deadman":
        rig.hand([0.005, 0.0, 0.0], enable=False)
    else:
        rig.silent = True
        for _ in range(int(SILENT_AFTER_S / PERIOD) + 1):  # still moving on what it had for 0.1 s
            rig.period(load)
    n_sent = len(rig.sent)
    forces = []
    for _ in range(int(FADE_S / PERIOD) + 2):
        q, out = rig.period(load)
        assert q is None  # holds: the queue is dropped
        forces.append(out.force_n[2])
    assert len(rig.sent) == n_sent
    assert out.state == state and out.fade == 0.0 and out.force_n == [0.0, 0.0, 0.0]
    assert all(b >= a for a, b in zip(forces, forces[1:]))  # fades, never jumps back
    assert forces[0] < -0.25  # a fade, not a cut
    assert rig.states[-1][0] == state


def test_a_target_beyond_the_workspace_stops_at_the_last_safe_step():
    rig = Rig(q0=np.zeros(3))  # standstill: the top of the workspace
    p0 = rig.sphere()
    rig.hand([0.0, 0.0, 0.0])
    rig.period()
    rig.hand([0.0, 0.0, 0.01])  # 10 mm up: out of reach
    for _ in range(10):
        _, out = rig.period()
    assert "refused" in out.limited
    assert np.all(rig.q >= DEFAULT_CONFIG.joint_min) and rig.sphere()[2] <= p0[2] + 1e-6


def test_a_force_without_information_is_rendered_as_zero_and_said():
    rig = Rig()
    rig.hand([0.0, 0.0, 0.0])
    wide = ForceBand(np.array([0.0, 0.0, -0.3]), np.eye(3) * 0.25)  # sd 0.5 N > |F| 0.3 N
    for _ in range(int(FADE_S / PERIOD) + 2):
        _, out = rig.period(wide)
    assert not out.information.force and "no force information" in out.information.reason
    assert out.force_n == [0.0, 0.0, 0.0]


def test_the_force_comes_back_scaled_in_the_masters_frame_with_its_band():
    rig = Rig(mapping=TeleopMapping.make(force_scale=2.0, rotation_vector=(0.0, 0.0, math.pi / 2)))
    rig.hand([0.0, 0.0, 0.0])
    band = ForceBand(np.array([0.0, 0.1, -0.2]), np.diag([1e-4, 4e-4, 9e-4]))
    for _ in range(int(FADE_S / PERIOD) + 2):
        _, out = rig.period(band)
    assert np.allclose(out.force_n, [0.2, 0.0, -0.4]) and np.allclose(out.sd_n, [0.04, 0.02, 0.06])


def test_the_server_guard_lowers_the_force_with_the_energy_the_channel_produced():
    from model.teleop import GUARD_FROM, GUARD_TO

    rig = Rig()
    load = ForceBand(np.array([0.3, 0.0, 0.0]), np.eye(3) * 1e-4)
    rig.hand([0.0, 0.0, 0.0])
    for _ in range(int(FADE_S / PERIOD) + 2):
        _, out = rig.period(load)
    assert out.passivity.guard == 1.0 and not out.passivity.active
    th = out.passivity.threshold_j
    rig.session.work_reported = True
    rig.session.work_total += GUARD_FROM * th  # produced a fifth of the threshold: the force as it is
    _, out = rig.period(load)
    assert out.passivity.guard == 1.0 and out.force_n[0] == pytest.approx(0.3)
    rig.session.work_total += 0.5 * (GUARD_TO - GUARD_FROM) * th  # half way: half the force, at once
    _, out = rig.period(load)
    assert out.passivity.guard == pytest.approx(0.5) and out.force_n[0] == pytest.approx(0.15)
    assert not out.passivity.active  # "active" is the target's own rule: below -threshold
    for _ in range(8):  # the master reports that the force pushes its handle along: energy out
        rig.session.work_total += 0.0005
        _, out = rig.period(load)
    produced = (GUARD_FROM + 0.5 * (GUARD_TO - GUARD_FROM)) * th + 0.004
    assert out.passivity.active and out.passivity.energy_j == pytest.approx(-produced)
    assert out.passivity.generated_j > out.passivity.threshold_j
    assert out.passivity.guard == 0.0 and out.force_n[0] == 0.0
    rig.session.work_total -= produced + 0.0005  # the operator puts energy back: the force returns at the fade's pace
    _, out = rig.period(load)
    assert 0.0 < out.passivity.guard <= PERIOD / FADE_S + 1e-9
    for _ in range(int(FADE_S / PERIOD) + 1):
        _, out = rig.period(load)
    assert out.passivity.guard == 1.0 and out.force_n[0] == pytest.approx(0.3)


def test_a_sessions_samples_give_the_handles_velocity_and_a_restarted_clock_starts_again():
    session = Session("t2", "127.0.0.1:5001", None)  # type: ignore[arg-type]
    v = np.array([0.01, 0.0, -0.02])
    for k in range(300):  # 1 kHz, past the history's length (it keeps its newer half when full)
        out = session.velocity_after(5.0 + 0.001 * k, 0.001 * k * v)
        if k >= 2:
            assert np.allclose(out, v, atol=1e-9)
    # the master restarted: its clock is back at 0, the old samples are not its motion
    assert np.array_equal(session.velocity_after(0.0, np.zeros(3)), np.zeros(3))
    assert np.array_equal(session.velocity_after(0.001, np.array([0.5, 0.0, 0.0])), np.zeros(3))
