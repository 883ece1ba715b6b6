"""What a control loop calls each period: servo reading in, force message out (pure).

:class:`ForcePublisher` keeps a warm-started equilibrium of the model at the present joints
and the fused force, its torque-to-force map (re-linearised when the joints or the force have
moved), the inverse servo model's memory and the :class:`~model.fusion.kalman.ForceFusion`
filter. It reads no clock: the caller passes the reading's time (and, for clients on other
machines, the same instant as Unix time), and calls it from one thread.

Each message carries the verdict (:func:`~model.fusion.messages.force_verdict`): whether the
fused band measures the force, and why not. Through an uncalibrated servo model (the
datasheet's constants) the currents are not fused at all: the units' own friction, torque
constant and offset differ from the datasheet's by more than the paper's loads cause, so
the force would be the model's error with too narrow a band.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..errors import TriRodError
from ..estimation.currents import TorqueForceMap, force_from_torques, torque_force_map
from ..mechanics.config import RobotConfig
from ..mechanics.solver import Equilibrium, solve
from ..servo.calibration import ServoCalibration, nominal_calibration
from ..servo.inverse import MotionMemory, shaft_torques
from .kalman import (
    CurrentsMeasurement,
    ForceFusion,
    FusionOptions,
    VisionMeasurement,
    vision_measurement,
)
from .messages import ForceBand, ForceMessage, ServoModel, VisionReport, force_verdict

RELINEARISE_Q = math.radians(0.25)
"""Joint motion [rad] after which the torque-to-force map is recomputed."""


class ForcePublisher:
    """Servo readings (and vision estimates) in, :class:`ForceMessage` out.

    ``config``: the robot model (nominal or calibrated); ``calibration``: the servos' (from
    ``trirod calibrate servos``; default: the datasheet's nominal constants, and then the
    currents are not fused unless ``fuse_uncalibrated``, for comparisons).
    """

    def __init__(self, config: RobotConfig, calibration: ServoCalibration | None = None, *,
                 options: FusionOptions | None = None, fuse_uncalibrated: bool = False, tare_map=None) -> None:
        self.config = config
        self.tare_map = tare_map
        """A :class:`model.estimation.tare_map.TareMap`: untared vision estimates at joints it covers
        are tared by it (None: they carry the model's mismatch, the filter's bias state)."""
        self.calibration = calibration or nominal_calibration()
        self.servo_model = ServoModel(self.calibration.calibrated, self.calibration.source)
        options = options or FusionOptions()
        self.currents_fused = options.use_currents and (self.servo_model.calibrated or fuse_uncalibrated)
        if options.use_currents and not self.currents_fused:
            options = replace(options, use_currents=False)
        self.options = options
        self.fusion = ForceFusion(self.options)
        self._memory = MotionMemory.initial()
        self._eq: Equilibrium | None = None
        self._map: TorqueForceMap | None = None
        self._vision: VisionReport | None = None
        self._seq = 0
        self.solves = 0
        self.linearisations = 0

    def _equilibrium(self, q: np.ndarray) -> Equilibrium | None:
        """The unloaded equilibrium at ``q`` (warm-started; reused while the joints stand still)."""
        eq = self._eq
        if eq is not None and np.max(np.abs(eq.q - q)) < 1e-9:
            return eq
        for initial in (eq, None):
            try:
                new = solve(self.config, q, initial=initial)
            except TriRodError:
                continue
            self.solves += 1
            if new.converged:
                self._eq = new
                return new
        return eq

    def update(self, time: float, q, velocity, current, temperature, *, wall_time: float | None = None,
               profile_acceleration: float | None = None) -> ForceMessage:
        """One servo reading: joints [rad], speeds [rad/s], currents [A] (sense of growing q, as
        ``hardware.JointState``), temperatures [degC], its time [s] (monotonic).

        ``profile_acceleration`` [rad/s^2]: the servos' Profile Acceleration when their goal is
        re-planned every period (a stream of setpoints, as the dashboard's motion service and a
        teleoperation master send): the inertia term is then unknown within it
        (:func:`~model.servo.inverse.shaft_torques`). None: one goal followed to its end."""
        q = np.clip(np.asarray(q, dtype=float).reshape(3), self.config.joint_min, self.config.joint_max)
        eq = self._equilibrium(q)
        if eq is None:  # the model has no equilibrium here: report what the filter has
            return self._message(time, wall_time, q, None, None, self.fusion.estimate())
        m = self._map
        if m is None or np.max(np.abs(m.q - eq.q)) > RELINEARISE_Q:
            m = self._map = torque_force_map(eq)
            self.linearisations += 1
        else:  # same slopes, this equilibrium's torques
            m = m.moved_to(eq)
        torques, self._memory = shaft_torques(self.calibration, self._memory, time=time, velocity=velocity,
                                              current=current, temperature=temperature, load_torque=eq.servo_torques,
                                              profile_acceleration=profile_acceleration)
        cur = force_from_torques(m, torques)
        meas = CurrentsMeasurement(float(time), m.measurement(torques.torque), m.J, torques.white_var,
                                   torques.friction_var, torques.bias_var, torques.moving, torques.reset,
                                   np.abs(np.asarray(velocity, dtype=float).reshape(3)))
        fused = self.fusion.update_currents(meas)
        band = ForceBand(cur.force, cur.covariance) if cur.reliable else None
        return self._message(time, wall_time, q, band, tuple(bool(b) for b in torques.moving), fused,
                             self._currents_reason(torques.moving))

    def _currents_reason(self, moving) -> str:
        """Why this reading's currents carry no force information ('' when they do)."""
        if not self.currents_fused:
            if not self.servo_model.calibrated:
                return ("the servo model is not calibrated (datasheet constants): the currents are not used; "
                        "run trirod calibrate servos")
            return "the currents are not used"
        if not np.any(moving):
            return "the servos are at rest: their currents sit inside the stiction band, whatever the load"
        return ""

    def add_vision(self, estimate, capture_time: float) -> bool:
        """A vision force estimate (``model.estimation.ForceEstimate``) of frames captured at
        ``capture_time`` (same clock as the readings); True if the filter fused it."""
        v: VisionMeasurement = vision_measurement(estimate, capture_time, self.options, tare_map=self.tare_map)
        ok = self.fusion.add_vision(v)
        # as a measurement of the force: an untared estimate's band includes the model's mismatch (the filter's b)
        cov = v.covariance if v.tared else v.covariance + self.options.vision_floor_untared**2 * np.eye(3)
        self._vision = VisionReport(ForceBand(v.force, cov), float(capture_time), v.components,
                                    bool(v.tared), ok, "" if ok else self.fusion.estimate().vision_rejected, v.tare)
        return ok

    def _message(self, time, wall_time, q, band, moving, fused, currents_reason: str = "") -> ForceMessage:
        self._seq += 1
        age = None if fused.vision_time is None else float(time) - fused.vision_time
        if band is None and not currents_reason:
            currents_reason = "no torque-to-force map here (the model has no equilibrium, or a singular pose)"
        fused_band = ForceBand(fused.force, fused.covariance)
        missing = []
        if age is None:
            missing.append("no vision estimate fused yet")
        elif age > self.options.unobserved_after_s:
            missing.append(f"the latest vision estimate fused is {age:.1f} s old")
        if currents_reason:
            missing.append(currents_reason)
        return ForceMessage(self._seq, float(time), wall_time, fused_band, band, moving, self._vision, fused.sources,
                            age, q, force_verdict(fused_band, "; ".join(missing)), self.servo_model,
                            not currents_reason, currents_reason)
