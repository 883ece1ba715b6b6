"""Time-domain passivity on the force channel (pure): Hannaford & Ryu's observer and controller.

B. Hannaford and J.-H. Ryu, "Time-domain passivity control of haptic interfaces", IEEE Trans.
Robotics and Automation 18(1), 2002: a *passivity observer* (PO) sums the energy that flows
into a network at a port, ``E(n) = sum_k f(k) v(k) dT``; the network is passive while it never
goes negative. When it would, a *passivity controller* (PC), a variable damper ``alpha(n) =
-E(n) / (dT v(n)^2)``, dissipates exactly the energy the network produced. For a port of
impedance causality (velocity in, force out: a haptic master rendering a force while its
handle moves) the damper is in series: ``f_out = f - alpha v``.

Here the port is the master's handle and the network is everything behind it (the server, the
robot, its environment, the delays between them). Per control period ``n``:

- observe: ``E(n) = E(n-1) - F_applied(n-1) . dx(n)``, the work the operator did on the handle
  while the force sent in the previous period was applied (``dx`` the handle's motion since
  then, master frame);
- control: the force to render now, ``F(n)``, would give ``W = -F(n) . v(n) dT`` over the next
  period if the handle kept its velocity; when ``E(n) + W < 0`` the damper
  ``alpha = -(E(n) + W) / (dT |v|^2)`` (at most ``alpha_max``) is added: ``F_out = F(n) - alpha v``.

The force is computed a period before it is applied (the prediction is the price of a 100 Hz
channel; the observer sees what really happened and the next period corrects it). The stored
energy is capped at ``reserve_max``: a long passive stretch would otherwise bank enough energy
to mask an active episode much later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidRequest


@dataclass(frozen=True)
class PassivityOptions:
    """Settings of the observer and controller (SI units)."""

    threshold: float = 2e-4
    """The observed energy may dip this far below zero before the channel counts as active [J]
    (a period's misprediction: 1 N over 0.2 mm)."""
    alpha_max: float = 40.0
    """Largest damping the controller adds [N s/m]."""
    min_speed: float = 1e-3
    """Below this handle speed no damping is added [m/s] (the damper needs motion to act on)."""
    reserve_max: float = 0.02
    """The observed energy is capped at this [J]."""

    def __post_init__(self) -> None:
        for name in ("threshold", "alpha_max", "min_speed", "reserve_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InvalidRequest(f"{name}: expected a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class PassivityState:
    """The observer's energy and the controller's last action."""

    energy: float = 0.0
    """Observed energy the operator put into the channel [J] (>= 0: passive so far)."""
    alpha: float = 0.0
    """Damping in the latest output [N s/m] (0: the controller is idle)."""
    dissipated: float = 0.0
    """Energy the controller has taken out so far (as predicted) [J]."""
    minimum: float = 0.0
    """Lowest observed energy so far [J]."""

    @property
    def active(self) -> bool:
        """The controller damps the handle now."""
        return self.alpha > 0.0


def passivity_step(state: PassivityState, options: PassivityOptions, *, force_applied: np.ndarray,
                   displacement: np.ndarray, dt: float, force: np.ndarray,
                   enabled: bool = True) -> tuple[np.ndarray, PassivityState]:
    """One control period: observe the last period's energy (``force_applied`` [N] while the
    handle moved by ``displacement`` [m] in ``dt`` [s]), then the force to render now from the
    desired ``force`` [N] (master frame), damped when the energy would go negative (unless
    ``enabled`` is False: the observer alone, for a comparison)."""
    f_prev = np.asarray(force_applied, dtype=float)
    dx = np.asarray(displacement, dtype=float)
    f = np.asarray(force, dtype=float)
    energy = min(state.energy - float(f_prev @ dx), options.reserve_max)
    minimum = min(state.minimum, energy)
    alpha, dissipated = 0.0, state.dissipated
    out = f.copy()
    if enabled and dt > 0.0:
        v = dx / dt
        speed2 = float(v @ v)
        predicted = energy - float(f @ v) * dt
        if predicted < 0.0 and speed2 > options.min_speed ** 2:
            alpha = min(options.alpha_max, -predicted / (dt * speed2))
            out = f - alpha * v
            dissipated += alpha * speed2 * dt
    return out, PassivityState(energy, alpha, dissipated, minimum)
