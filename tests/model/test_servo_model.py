"""The servo model: friction hysteresis, thermal node, calibration file; its inverse."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from model.errors import ConfigError, InvalidRequest
from model.servo import (
    MotionMemory,
    ServoCalibration,
    ServoConstants,
    nominal_calibration,
    shaft_torques,
)
from model.servo.calibration import load_servo_calibration, save_servo_calibration
from model.servo.inverse import REST_AFTER_S
from model.servo.params import (
    CURRENT_LSB,
    STALL_CURRENT,
    STALL_TORQUE,
    XM430_W210,
    ServoParams,
)
from model.servo.physics import (
    ShaftState,
    advance_shaft,
    advance_temperature,
    kinetic_level,
    sliding_friction,
    stiction_band,
)

P = XM430_W210.replace(friction_ripple=0.0)  # no gear-mesh ripple: levels are constants


def test_datasheet_stall_point_is_the_friction_free_constant_less_the_load_friction() -> None:
    # at stall the output gives kt I minus the load-dependent friction of what it transmits
    kt = XM430_W210.torque_constant
    out = kt * STALL_CURRENT * (1 - XM430_W210.load_friction)
    assert out == pytest.approx(STALL_TORQUE, rel=1e-9)
    assert kt == pytest.approx(1.578, abs=1e-3)


def test_sliding_motor_torque_balances_load_friction_and_inertia() -> None:
    load, v, a = -0.1, 0.4, 2.0
    s = advance_shaft(P, ShaftState(), velocity=v, acceleration=a, load=load, angle=0.0)
    friction = P.coulomb + (P.stiction - P.coulomb) * math.exp(-((v / P.stribeck_velocity) ** 2)) \
        + P.load_friction * abs(load) + P.viscous * v
    assert s.motor_torque == pytest.approx(P.rotor_inertia * a - load + friction)
    assert not s.stuck and s.direction == 1


def test_stopping_sticks_at_the_kinetic_level_of_the_last_motion() -> None:
    moving = advance_shaft(P, ShaftState(), velocity=-0.2, acceleration=0.0, load=-0.1, angle=0.0)
    held = advance_shaft(P, moving, velocity=0.0, acceleration=0.0, load=-0.1, angle=0.0)
    assert held.stuck and held.direction == -1
    assert held.motor_torque == pytest.approx(0.1 - (P.coulomb + P.load_friction * 0.1))


def test_stiction_holds_load_changes_inside_the_band_and_slips_beyond() -> None:
    """Hysteresis: after a motion towards +, a load change towards + slips once it exceeds
    B - C; towards - it is absorbed until it exceeds B + C."""
    load = -0.1
    held = advance_shaft(P, advance_shaft(P, ShaftState(), velocity=0.3, acceleration=0, load=load, angle=0),
                         velocity=0, acceleration=0, load=load, angle=0)
    tm = held.motor_torque
    margin_plus = stiction_band(P, load, 0) - kinetic_level(P, load, 0)
    for dl, slips in ((0.5 * margin_plus, False), (-0.09, False), (-0.2, True), (2.0 * margin_plus, True)):
        new = advance_shaft(P, held, velocity=0, acceleration=0, load=load + dl, angle=0)
        if not slips:
            assert new.motor_torque == tm, dl
        else:
            d = 1 if dl > 0 else -1
            assert new.direction == d
            assert new.motor_torque == pytest.approx(-(load + dl) + d * kinetic_level(P, load + dl, 0))
            # after the slip the gears hold the new load at the edge the slip leaned to
            assert abs(new.motor_torque + load + dl) <= stiction_band(P, load + dl, 0)


def test_friction_is_continuous_in_speed_and_reaches_stiction_at_rest() -> None:
    f0 = sliding_friction(P, 1e-9, 0.0, 0.0)
    assert f0 == pytest.approx(P.stiction, rel=1e-6)
    assert sliding_friction(P, 10.0, 0.0, 0.0) == pytest.approx(P.coulomb + 10.0 * P.viscous)


def test_thermal_node_reaches_its_analytic_steady_state_and_kt_drifts() -> None:
    p = XM430_W210
    i = 1.0
    t = 30.0
    for _ in range(200):
        t = advance_temperature(p, t, i, 30.0, ambient=30.0)
    # steady state: T = Ta + Rth (I^2 R0 (1 + alpha (T - 25)) + P0), solved for T
    r0, a, rth = p.winding_resistance, p.resistance_tempco, p.thermal_resistance
    expected = (30.0 + rth * (i * i * r0 * (1 - 25 * a) + p.standby_power)) / (1 - rth * i * i * r0 * a)
    assert t == pytest.approx(expected, abs=0.05)
    # one time constant from ambient covers 1 - 1/e of the way (power held at the start value)
    t1 = advance_temperature(p, 30.0, 0.0, p.thermal_time_constant, ambient=30.0)
    assert t1 - 30.0 == pytest.approx((1 - math.exp(-1)) * p.thermal_resistance * p.standby_power)
    assert p.kt(65.0) / p.kt(25.0) == pytest.approx(1 + 40 * p.torque_constant_tempco)


def test_inverse_model_recovers_the_sliding_load_torque() -> None:
    """Forward model -> current -> inverse model (same constants) gives the load back."""
    cal = ServoCalibration(tuple(ServoConstants.from_params(P) for _ in range(3)))
    load = np.array([-0.12, -0.05, 0.03])
    v = np.array([0.3, -0.5, 0.2])
    temp = np.array([40.0, 30.0, 50.0])
    currents = []
    for k in range(3):
        s = advance_shaft(P, ShaftState(temperature=temp[k]), velocity=v[k], acceleration=0.0, load=load[k], angle=0.0)
        currents.append(s.motor_torque / P.kt(temp[k]))
    mem = MotionMemory(np.sign(v).astype(int), np.ones(3, bool), v.copy(), 0.0)
    out, mem2 = shaft_torques(cal, mem, time=0.01, velocity=v, current=currents, temperature=temp, load_torque=load)
    assert np.allclose(out.torque, load, atol=1e-12)
    assert np.all(out.moving) and not np.any(out.reset)
    # at rest after the motion: the kinetic level is compensated
    held = [advance_shaft(P, advance_shaft(P, ShaftState(temperature=temp[k]), velocity=v[k], acceleration=0.0,
                                           load=load[k], angle=0.0), velocity=0.0, acceleration=0.0, load=load[k],
                          angle=0.0) for k in range(3)]
    cur = [h.motor_torque / P.kt(temp[k]) for k, h in enumerate(held)]
    pause, mem3 = shaft_torques(cal, mem2, time=0.02, velocity=np.zeros(3), current=cur, temperature=temp,
                                load_torque=load)
    assert np.allclose(pause.torque, load, atol=1e-12) and np.all(pause.moving)  # a short stop: still in motion
    rest, _ = shaft_torques(cal, mem3, time=0.02 + REST_AFTER_S, velocity=np.zeros(3), current=cur, temperature=temp,
                            load_torque=load)
    assert np.allclose(rest.torque, load, atol=1e-12) and not np.any(rest.moving)
    # ...and its uncertainty is the stiction band, far wider than while sliding
    assert np.all(np.sqrt(rest.friction_var) > 0.03) and np.all(np.sqrt(out.friction_var) < 0.02)


def test_a_reversal_restarts_the_friction() -> None:
    cal = nominal_calibration()
    mem = MotionMemory(np.array([1, 1, -1]), np.array([True, False, True]), np.zeros(3), 0.0)
    out, _ = shaft_torques(cal, mem, time=0.01, velocity=[-0.2, 0.2, -0.2], current=np.zeros(3),
                           temperature=np.full(3, 30.0), load_torque=np.zeros(3))
    assert out.reset.tolist() == [True, True, False]  # reversed, started, continued


def test_calibration_file_round_trip_and_errors(tmp_path) -> None:
    cal = ServoCalibration((ServoConstants(current_offset=0.004), ServoConstants(), ServoConstants(coulomb=0.02)),
                           source="simulated", created="2024-01-01T00:00:00Z", fit={"rms_nm": [0.001] * 3})
    path = tmp_path / "servos.json"
    save_servo_calibration(cal, path)
    back = load_servo_calibration(path)
    assert back == cal and back.fit == cal.fit
    data = json.loads(path.read_text())
    assert data["servos"][0]["current_offset_a"] == 0.004
    data["servos"][1]["coulomb_nm"] = -1
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"servos\[1\].*coulomb"):
        load_servo_calibration(path)
    data["servos"][1] = {"speed": 1}
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="unknown key"):
        load_servo_calibration(path)
    with pytest.raises(ConfigError, match="no such file"):
        load_servo_calibration(tmp_path / "missing.json")


def test_params_validate_their_fields() -> None:
    with pytest.raises(ConfigError, match="stiction"):
        ServoParams(coulomb=0.05, stiction=0.04)
    with pytest.raises(ConfigError, match="torque_constant"):
        ServoParams(torque_constant=0.0)
    assert CURRENT_LSB == 2.69e-3


def test_a_replanned_profile_leaves_the_inertia_term_unknown_within_its_acceleration() -> None:
    """Goals re-planned every period: the acceleration at a reading is anywhere within the
    Profile Acceleration, whatever the readings' velocities say; the inertia term's sd is then
    ``rotor_inertia * a`` in both the white and the friction part, for moving servos only (a
    servo read still inside a motion may be at the end of a deceleration), and the friction
    residual restarts when a moving servo starts or stops turning."""
    cal = nominal_calibration()
    J = cal.vector("rotor_inertia")
    a = math.radians(1200.0)
    # servo 1 turns on, servo 2 starts turning (it was read still inside its motion), servo 3 rests
    mem = MotionMemory(np.array([1, 1, 1]), np.array([True, True, False]), np.array([0.3, 0.0, 0.0]), 0.0,
                       np.full(3, np.nan), np.array([0.0, -0.05, -1.0]))
    kw = dict(time=0.01, velocity=np.array([0.3, 0.3, 0.0]), current=np.full(3, 0.05), temperature=np.full(3, 30.0),
              load_torque=np.zeros(3))
    known, mem_known = shaft_torques(cal, mem, **kw)
    burst, mem_burst = shaft_torques(cal, mem, profile_acceleration=a, **kw)
    extra = np.array([1.0, 1.0, 0.0]) * (J * a) ** 2
    assert np.allclose(burst.white_var - known.white_var, extra, rtol=1e-12, atol=0)
    assert np.allclose(burst.friction_var - known.friction_var, extra, rtol=1e-12, atol=0)
    assert np.array_equal(burst.torque, known.torque)  # the estimate itself is the same
    assert known.reset.tolist() == [False, False, False] and burst.reset.tolist() == [False, True, False]
    # the next reading: servo 1 read still (its motion goes on for REST_AFTER_S): burst, and a restart
    kw2 = {**kw, "time": 0.02, "velocity": np.array([0.0, 0.3, 0.0])}
    still_known, _ = shaft_torques(cal, mem_known, **kw2)
    still, _ = shaft_torques(cal, mem_burst, profile_acceleration=a, **kw2)
    assert still.moving.tolist() == [True, True, False]
    assert np.allclose(still.white_var - still_known.white_var, extra, rtol=1e-12, atol=0)
    assert not still_known.reset[0] and still.reset.tolist() == [True, False, False]
    with pytest.raises(InvalidRequest, match="profile_acceleration"):
        shaft_torques(cal, mem, profile_acceleration=-1.0, **kw)
