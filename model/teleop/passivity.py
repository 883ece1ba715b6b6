"""Time-domain passivity of the force channel (pure): Hannaford & Ryu's observer and controller.

B. Hannaford and J.-H. Ryu, "Time-domain passivity control of haptic interfaces", IEEE Trans.
Robotics and Automation 18(1), 2002: a *passivity observer* (PO) sums the energy that flows
into a network at a port, ``E(n) = sum_k f(k) v(k) dT``; the network is passive while it never
goes negative. When it would, a *passivity controller* (PC), a variable damper ``alpha(n) =
-E(n) / (dT v(n)^2)``, dissipates exactly the energy the network produced. For a port of
impedance causality (velocity in, force out: a haptic handle rendering a force while it moves)
the damper is in series with the force: ``f_out = f - alpha v``. Its force ``alpha |v|`` is
bounded by ``max(alpha_max |v|, |f|)``: the damper may cancel the desired force's push, never
push by itself.

The port is the master's handle; the network behind it is everything from the master's link to
the robot's environment, delays included. The controller must act where the handle's velocity
is known without delay: in the master's own loop (1 kHz), :func:`passivity_step` each step. A
damper driven by a velocity that arrives a round trip late is itself active (it destabilises the
contact it should calm), so the server does not damp: it observes the same energy from the work
the master reports (:func:`observe`), and when the channel keeps producing energy (the master
does not damp, or not enough) it fades the force out (:func:`generated`).

Energy sign: ``E`` is what the operator has put into the channel [J]; the work the handle's
rendered force ``F`` does on the handle over a motion ``dx`` is ``F . dx``, so ``E -= F . dx``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidRequest


@dataclass(frozen=True)
class PassivityOptions:
    """Settings of the observer and controller (SI units)."""

    threshold: float = 1e-3
    """Energy the channel may produce before it counts as active [J]: a master's damper falls
    behind by a fraction of this when the handle hits a contact (1 N over 1 mm is 1 mJ)."""
    alpha_max: float = 100.0
    """Damping the controller may always add [N s/m] (at 1 kHz a 0.15 kg handle stays well
    inside the explicit damper's stability bound, 2 m / dT = 300 N s/m). Beyond it, only as much
    as cancels the desired force's own push along the handle's motion (the damper's force then
    is at most the force's: no push of its own), so a slow handle against a large force stays
    passive too (a fixed cap lets the energy fall by up to ``|F|^2 / (4 alpha_max)`` a second)."""
    min_speed: float = 1e-4
    """Below this handle speed no damping is added [m/s] (the damper needs motion to act on)."""
    window_s: float = 0.5
    """The server counts the energy produced over this much of the recent past [s]."""

    def __post_init__(self) -> None:
        for name in ("threshold", "alpha_max", "min_speed", "window_s"):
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
    """Energy the controller has taken out so far [J]."""
    minimum: float = 0.0
    """Lowest observed energy so far [J]."""

    @property
    def active(self) -> bool:
        """The controller damps the handle now."""
        return self.alpha > 0.0


def observe(state: PassivityState, work: float) -> PassivityState:
    """The observer alone: ``work`` [J] done by the rendered force on the handle since the last
    call (``F . dx``, summed at the master's rate) leaves the operator's energy."""
    energy = state.energy - float(work)
    return PassivityState(energy, state.alpha, state.dissipated, min(state.minimum, energy))


def passivity_step(state: PassivityState, options: PassivityOptions, *, force_applied: np.ndarray,
                   displacement: np.ndarray, dt: float, force: np.ndarray,
                   enabled: bool = True) -> tuple[np.ndarray, PassivityState]:
    """One step of a master's loop: observe the last step (``force_applied`` [N] while the
    handle moved by ``displacement`` [m] in ``dt`` [s]), then the force to render for this step
    from the desired ``force`` [N], with the series damper added when the energy would go
    negative at the handle's present velocity (``enabled`` False: the observer alone)."""
    observed = observe(state, float(np.asarray(force_applied, dtype=float) @ np.asarray(displacement, dtype=float)))
    f = np.asarray(force, dtype=float)
    alpha, dissipated = 0.0, observed.dissipated
    out = f.copy()
    if enabled and dt > 0.0:
        v = np.asarray(displacement, dtype=float) / dt
        speed2 = float(v @ v)
        predicted = observed.energy - float(f @ v) * dt  # after this step if the handle keeps its velocity
        if predicted < 0.0 and speed2 > options.min_speed ** 2:
            bound = max(options.alpha_max, float(np.linalg.norm(f)) / math.sqrt(speed2))
            alpha = min(bound, -predicted / (dt * speed2))
            out = f - alpha * v
            dissipated += alpha * speed2 * dt
    return out, PassivityState(observed.energy, alpha, dissipated, observed.minimum)


def generated(recent: Iterable[float], energy: float) -> float:
    """Energy the channel produced lately [J]: how far ``energy`` is below the highest of the
    ``recent`` energies (0 when it is the highest)."""
    return max(0.0, max(recent, default=energy) - float(energy))
