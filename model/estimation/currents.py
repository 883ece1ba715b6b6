"""Force on the platform from the servos' currents (pure).

The inverse servo model (:func:`model.servo.shaft_torques`) turns Present Current into the
torque each rod exerts on its arm; the rod model maps force to those torques. At an
equilibrium ``eq`` (joints q, force f_eq) the servo torques are, to first order,

    tau(q, f) = tau(q, f_eq) + J (f - f_eq),    J = d(servo torques)/d(force)

(``Sensitivities.dservo_torques_dwrench[:, :3]``, implicit-function theorem on the exact
Jacobian of the shooting problem; the external moment is held at ``eq.moment``). Three
torques, three force components: ``f = f_eq + J^-1 (tau_meas - tau(q, f_eq))``; with
``f_eq = 0`` the subtracted torque is the unloaded rods' (their weight and bending at the
present joints). The covariance is ``J^-1 S J^-T`` with ``S`` the torques' (noise,
quantisation, offset, torque constant and the friction band).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..mechanics.sensitivity import Sensitivities, sensitivities
from ..mechanics.solver import Equilibrium
from ..servo.inverse import ShaftTorques

MAX_CONDITION = 1e3
"""A torque-to-force map worse conditioned than this gives no force (a singular pose)."""


@dataclass(frozen=True, eq=False)
class TorqueForceMap:
    """``tau = tau_eq + J (f - f_eq)`` at one equilibrium (SI units, world frame)."""

    q: np.ndarray
    """Joints of the equilibrium (3,) [rad]."""
    force_eq: np.ndarray
    """Force of the equilibrium (3,) [N]."""
    tau_eq: np.ndarray
    """Servo torques of the equilibrium (3,) [N m] (``Equilibrium.servo_torques``)."""
    J: np.ndarray
    """d(servo torques) / d(force) (3, 3) [m]."""

    @cached_property
    def condition(self) -> float:
        """Condition number of ``J`` (a singular pose gives no force)."""
        return float(np.linalg.cond(self.J))

    @cached_property
    def J_inverse(self) -> np.ndarray:
        """``J``'s inverse (3, 3) [1/m]."""
        return np.linalg.inv(self.J)

    def moved_to(self, eq: Equilibrium) -> TorqueForceMap:
        """The same slopes at ``eq``'s joints, force and torques (a reading near this map's
        equilibrium): ``J``'s condition and inverse are not worked out again."""
        moved = TorqueForceMap(np.array(eq.q, dtype=float), np.array(eq.force, dtype=float),
                               np.array(eq.servo_torques, dtype=float), self.J)
        for name in ("condition", "J_inverse"):
            if name in self.__dict__:
                moved.__dict__[name] = self.__dict__[name]
        return moved

    def torques(self, force) -> np.ndarray:
        """Servo torques the linear map predicts under ``force`` [N]."""
        return self.tau_eq + self.J @ (np.asarray(force, dtype=float) - self.force_eq)

    def measurement(self, tau) -> np.ndarray:
        """``tau - tau_eq + J f_eq``: what ``J f`` equals for measured torques ``tau`` [N m]."""
        return np.asarray(tau, dtype=float) - self.tau_eq + self.J @ self.force_eq


def torque_force_map(eq: Equilibrium, sens: Sensitivities | None = None) -> TorqueForceMap:
    """The map at a converged equilibrium (``sens``: its sensitivities, if already computed)."""
    sens = sens if sens is not None else sensitivities(eq)
    return TorqueForceMap(q=np.array(eq.q, dtype=float), force_eq=np.array(eq.force, dtype=float),
                          tau_eq=np.array(eq.servo_torques, dtype=float),
                          J=np.array(sens.dservo_torques_dwrench[:, :3], dtype=float))


@dataclass(frozen=True, eq=False)
class CurrentsForceEstimate:
    """The platform force from one reading of the servos' currents."""

    time: float
    """Time of the servo reading [s]."""
    force: np.ndarray
    """(3,) [N], world frame."""
    covariance: np.ndarray
    """(3, 3) [N^2]: from the torques' variances (the friction band included)."""
    torques: ShaftTorques
    """The shaft torques it came from."""
    q: np.ndarray
    reliable: bool
    """False when the torque-to-force map is near singular (then ``force`` is NaN)."""

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))


def force_from_torques(fmap: TorqueForceMap, torques: ShaftTorques) -> CurrentsForceEstimate:
    """Invert the map for one set of shaft torques, with the propagated covariance."""
    if not fmap.condition < MAX_CONDITION:
        nan = np.full(3, np.nan)
        return CurrentsForceEstimate(torques.time, nan, np.full((3, 3), np.nan), torques, fmap.q, False)
    Jinv = fmap.J_inverse
    force = Jinv @ fmap.measurement(torques.torque)
    cov = Jinv @ np.diag(torques.variance) @ Jinv.T
    return CurrentsForceEstimate(torques.time, force, 0.5 * (cov + cov.T), torques, fmap.q, True)
