"""The inverse servo model: Present Current readings -> the load torque on each shaft.

From the shaft balance of :mod:`model.servo.physics` (sense of growing q), the load torque
the rod puts on the arm is

    sliding in direction s:  tau = J a - kt(T) (I - I0) + s F(|v|, |tau|)
    at rest after motion s:  tau = -kt(T) (I - I0) + s C(|tau|)          (s = 0 before any motion)

with the calibrated constants of :class:`~model.servo.calibration.ServoConstants`. Each
torque comes with three variances: ``white_var`` (reading noise, quantisation, the inertia
term's error), ``bias_var`` (the offset's and torque constant's uncertainty and the unloaded
model's mismatch: constant from reading to reading) and ``friction_var`` (the
friction about its compensation: the calibrated scatter while sliding; at rest the whole
stiction band ``B``, ``B^2 / 3 + (s C)^2``, since load changes at rest move the friction
anywhere in the band without a change of current). The friction state per servo (moving,
last direction) is carried in :class:`MotionMemory`; :func:`shaft_torques` returns the new
one (pure).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InvalidRequest
from .calibration import ServoCalibration
from .params import CURRENT_LSB, VELOCITY_LSB

MOVING_THRESHOLD = 0.5 * VELOCITY_LSB
"""|Present Velocity| at or above which a servo counts as moving [rad/s] (a non-zero count)."""
MAX_ACCEL_DT = 0.05
"""Readings further apart than this [s] give no acceleration estimate (taken as zero)."""
SLIP_THRESHOLD_SD = 4.0
"""A resting servo whose motor torque leaves its resting value by this many reading sds has
slipped through its stiction band (the friction now leans the way the load pushed)."""
SLIP_SMOOTHING = 0.1
"""Weight of a new reading in a resting servo's running motor torque."""
REST_AFTER_S = 0.1
"""A servo counts as at rest only after this long without a turning reading [s]: a goal stream
moves the shaft in steps (the profile re-planned at every goal), and its short stops between
steps hold the friction where the motion left it."""


@dataclass(frozen=True, eq=False)
class MotionMemory:
    """What the inverse model remembers between readings."""

    direction: np.ndarray
    """(3,) int: sign of each servo's last sliding motion, 0 before any."""
    moving: np.ndarray
    """(3,) bool at the previous reading."""
    velocity: np.ndarray | None = None
    """(3,) previous velocity reading [rad/s]."""
    time: float | None = None
    """Time of the previous reading [s]."""
    rest_motor: np.ndarray | None = None
    """(3,) running motor torque of each resting servo [N m] (NaN while moving)."""
    last_turning: np.ndarray | None = None
    """(3,) time of each servo's last turning reading [s] (-inf: none)."""

    @classmethod
    def initial(cls) -> MotionMemory:
        return cls(np.zeros(3, int), np.zeros(3, bool))


@dataclass(frozen=True, eq=False)
class ShaftTorques:
    """Load torques on the three shafts from one reading (sense of growing q)."""

    time: float
    torque: np.ndarray
    """(3,) torque each rod exerts on its arm about the servo axis [N m] (as ``Equilibrium.servo_torques``)."""
    white_var: np.ndarray
    """(3,) [N^2 m^2]: reading noise, quantisation and the inertia term's error (independent per reading)."""
    bias_var: np.ndarray
    """(3,) [N^2 m^2]: what stays from reading to reading: the offset's and the torque constant's
    uncertainty and the unloaded model's torque mismatch (``model_torque_sd``)."""
    friction_var: np.ndarray
    """(3,) [N^2 m^2]: friction about its compensation (sliding scatter, or the stiction band at rest)."""
    moving: np.ndarray
    """(3,) bool: in motion (turning now, or within :data:`REST_AFTER_S` of turning)."""
    direction: np.ndarray
    """(3,) int: direction of the present or last motion."""
    reset: np.ndarray
    """(3,) bool: a motion started or reversed, or a resting servo slipped, at this reading (the
    friction starts afresh)."""
    acceleration: np.ndarray
    """(3,) the acceleration used [rad/s^2]."""

    @property
    def variance(self) -> np.ndarray:
        return self.white_var + self.bias_var + self.friction_var

    @property
    def covariance(self) -> np.ndarray:
        return np.diag(self.variance)


def shaft_torques(cal: ServoCalibration, memory: MotionMemory, *, time: float, velocity, current, temperature,
                  load_torque, profile_acceleration: float | None = None) -> tuple[ShaftTorques, MotionMemory]:
    """Load torques from one reading of the three servos, and the updated memory.

    ``velocity`` [rad/s], ``current`` [A] (both in the sense of growing q, as
    ``hardware.JointState``), ``temperature`` [degC], ``load_torque`` a guess of the load
    torques (3,) [N m] for the load-dependent friction (e.g. the model's at the present
    equilibrium).

    ``profile_acceleration`` [rad/s^2]: the servos' Profile Acceleration while their goal is
    re-planned at every reading (a stream of setpoints: the dashboard's motion, a teleoperation
    master). Each new goal starts a profile that accelerates at up to this in bursts shorter
    than the reading period, so the acceleration at the instant of a reading is anywhere in
    +-``profile_acceleration`` whatever the readings' velocity difference says: the inertia
    term's error of a moving servo (turning, or read still inside a motion: a short stop, the end
    of a deceleration below one velocity count) then has the sd ``rotor_inertia *
    profile_acceleration``, in ``white_var``
    (it changes from reading to reading) and in ``friction_var`` (along a steady motion it
    keeps its sign: each goal's profile starts by accelerating) (at the stream's
    20000 deg/s^2 about 1 N m, ten times the rods' torques: the currents of a streamed motion
    carry no force information). None: the acceleration is the readings' (one goal followed to
    its end, as in the calibration's sweeps).
    """
    v = np.asarray(velocity, dtype=float).reshape(3)
    i_meas = np.asarray(current, dtype=float).reshape(3)
    temp = np.asarray(temperature, dtype=float).reshape(3)
    load = np.abs(np.asarray(load_torque, dtype=float).reshape(3))
    kt = np.array([s.kt(t) for s, t in zip(cal.servos, temp)], dtype=float)
    i0 = cal.vector("current_offset")
    inertia = cal.vector("rotor_inertia")
    coulomb, stiction = cal.vector("coulomb"), cal.vector("stiction")
    mu, viscous, vs = cal.vector("load_friction"), cal.vector("viscous"), cal.vector("stribeck_velocity")
    turning = np.abs(v) >= MOVING_THRESHOLD
    last = np.full(3, -np.inf) if memory.last_turning is None else memory.last_turning.copy()
    last[turning] = time
    moving = turning | (time - last < REST_AFTER_S)
    sign_v = np.where(v > 0, 1, -1)
    direction = np.where(turning, sign_v, memory.direction).astype(int)
    reset = moving & (~memory.moving | (turning & (sign_v != memory.direction)))
    motor = kt * (i_meas - i0)
    noise = cal.vector("current_noise")
    reading_sd = kt * np.sqrt(noise**2 + CURRENT_LSB**2 / 12.0)
    rest = np.full(3, np.nan) if memory.rest_motor is None else memory.rest_motor.copy()
    for k in range(3):
        if moving[k]:
            rest[k] = np.nan
        elif memory.moving[k] or not np.isfinite(rest[k]):
            rest[k] = motor[k]  # came to rest (or first reading): the torque it holds
        elif abs(motor[k] - rest[k]) > SLIP_THRESHOLD_SD * reading_sd[k]:
            direction[k] = 1 if rest[k] > motor[k] else -1  # slipped the way the load pushed
            reset[k] = True
            rest[k] = motor[k]
        else:
            rest[k] += SLIP_SMOOTHING * (motor[k] - rest[k])
    accel = np.zeros(3)
    accel_var = np.zeros(3)
    if memory.velocity is not None and memory.time is not None and 0 < time - memory.time <= MAX_ACCEL_DT:
        dt = time - memory.time
        accel = (v - memory.velocity) / dt
        accel_var = 2.0 * VELOCITY_LSB**2 / 12.0 / dt**2 + (0.5 * accel) ** 2
    burst = np.zeros(3)
    if profile_acceleration is not None:
        if not (np.isfinite(profile_acceleration) and profile_acceleration >= 0):
            raise InvalidRequest(f"profile_acceleration: must be a finite number >= 0 rad/s^2, got {profile_acceleration!r}")
        # where in a burst the reading fell; a moving servo read still (a short stop, the last
        # milliseconds of a deceleration below one velocity count) may be in one too
        burst = np.where(moving, (inertia * float(profile_acceleration)) ** 2, 0.0)
        # the burst's part of the friction residual comes with the turning and goes with it: the
        # residual starts afresh whenever a moving servo starts or stops turning
        was_turning = (np.zeros(3, bool) if memory.last_turning is None or memory.time is None
                       else memory.last_turning == memory.time)
        reset = reset | (moving & (turning != was_turning))
    sliding_f = (coulomb + (stiction - coulomb) * np.exp(-((v / vs) ** 2)) + mu * load + viscous * np.abs(v))
    kinetic = coulomb + mu * load
    band = stiction + mu * load + 2.0 * cal.vector("friction_sd")
    comp = np.where(turning, sign_v * sliding_f, direction * kinetic)
    torque = np.where(turning, inertia * accel, 0.0) - motor + comp
    noise_now = np.where(turning, cal.vector("current_noise_moving"), noise)
    white = kt**2 * (noise_now**2 + CURRENT_LSB**2 / 12.0) + np.where(turning, inertia**2 * accel_var, 0.0)
    bias = ((kt * cal.vector("current_offset_sd")) ** 2 + (cal.vector("torque_constant_sd_rel") * motor) ** 2
            + cal.vector("model_torque_sd") ** 2)
    friction = np.where(moving, cal.vector("friction_sd") ** 2, band**2 / 3.0 + comp**2)
    # a burst's inertia torque: it changes from reading to reading (white) and keeps its sign
    # along a steady streamed motion (each goal's profile starts by accelerating; the friction
    # residual's prior, which restarts with the motion): both, so that averaging never hides it
    white, friction = white + burst, friction + burst
    out = ShaftTorques(time=float(time), torque=torque, white_var=white, bias_var=bias, friction_var=friction, moving=moving,
                       direction=direction, reset=reset, acceleration=np.where(turning, accel, 0.0))
    return out, MotionMemory(direction, moving, v.copy(), float(time), rest, last)
