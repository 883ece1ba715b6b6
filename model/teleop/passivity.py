"""Time-domain passivity of the force channel (pure): the observer and controller, one energy.

B. Hannaford and J.-H. Ryu, "Time-domain passivity control of haptic interfaces", IEEE Trans.
Robotics and Automation 18(1), 2002: a *passivity observer* (PO) sums the energy that flows
into a network at a port; the network is passive while it never goes negative. When it would,
a *passivity controller* (PC), a variable damper in series with the force (a port of impedance
causality: velocity in, force out), dissipates exactly the energy the network produced.

**The energy (one definition, :func:`held_work`).** A haptic device holds the force it was
given over its whole period (a zero-order hold) while the handle moves: the work that force
does on the handle over one period is ``F(n-1) . (x(n) - x(n-1))``, exactly, with the positions
the device reports, whatever the motion within the period (J.-H. Ryu, Y. S. Kim and B.
Hannaford, "Sampled- and continuous-time passivity and stability of virtual environments",
IEEE Trans. Robotics 20(4), 2004, on why the same-sample sum ``f(n) v(n) dT`` of the 2002
paper is not the physical energy of a held force). The observer sums it, ``E -= held_work``;
the master computes it, the server sums the master's reports, the benchmark checks the same.

**The controller.** After observing ``E(n)``, the force for the next period is chosen: the
desired force ``f``, minus a damper ``alpha v`` when the next held step would take ``E`` below
zero, the next step predicted as the last one (``d = x(n) - x(n-1)``):
``alpha = -(E(n) - f . d) dT / |d|^2``: the damper's held work over ``d`` is exactly the
deficit. ``alpha`` is at most ``alpha_max``, the device's one-step bound (below ``m / dT`` for
a handle of mass ``m``): a larger damper reverses the handle within one period, the next step
is then opposite to the predicted one and the held damper force does work *on the operator*:
the controller would produce the energy it should dissipate (a handle chattering at the
device's rate; ``tests/model/test_teleop.py``). What the prediction misses shows in the next
``E(n+1)`` and is dissipated in the step after.

The port is the master's handle; the network behind it is everything from the master's link to
the robot's environment, delays included. The controller must act where the handle's motion is
known without delay: in the master's own loop (1 kHz), :func:`passivity_step` each step. A
damper driven by a velocity that arrives a round trip late is itself active, so the server does
not damp: it observes the same energy from the work the master reports (:func:`observe`), and
guards the channel as the energy falls towards ``-threshold`` (a master that does not damp, or
a force its damper cannot cancel: :func:`guard_gain`).

Energy sign: ``E`` is what the operator has put into the channel [J].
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
    """The controller's largest damping [N s/m]: below the device's ``m / dT`` (a 0.15 kg handle
    at 1 kHz: 150 N s/m), beyond which a damper reverses the handle within one held period and
    produces energy instead of dissipating it. A contact needs about ``K (dT_link / 2 + delay)``
    of damping to stay passive (K the contact's stiffness at the handle): stiffer or later
    contacts are beyond the controller and the server's guard fades them out."""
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


def held_work(force_held: np.ndarray, displacement: np.ndarray) -> float:
    """The work [J] a force ``force_held`` [N], held over one of the master's periods, does on
    the handle that moved by ``displacement`` [m] (the positions it reported at the period's two
    ends): ``F . dx``. The channel's one energy: the observer, the controller, the server and
    the benchmark all count this."""
    return float(np.asarray(force_held, dtype=float) @ np.asarray(displacement, dtype=float))


def observe(state: PassivityState, work: float) -> PassivityState:
    """The observer alone: ``work`` [J] done by the rendered force on the handle since the last
    call (:func:`held_work`, summed at the master's rate) leaves the operator's energy."""
    energy = state.energy - float(work)
    return PassivityState(energy, state.alpha, state.dissipated, min(state.minimum, energy))


def passivity_step(state: PassivityState, options: PassivityOptions, *, force_applied: np.ndarray,
                   displacement: np.ndarray, dt: float, force: np.ndarray,
                   enabled: bool = True) -> tuple[np.ndarray, PassivityState]:
    """One step of a master's loop: observe the last period (``force_applied`` [N] held while
    the handle moved by ``displacement`` [m] in ``dt`` [s]: :func:`held_work`), then the force
    to hold over the next period from the desired ``force`` [N], with the series damper added
    when the next held step, predicted as the last, would take the energy below zero
    (``enabled`` False: the observer alone)."""
    d = np.asarray(displacement, dtype=float)
    observed = observe(state, held_work(force_applied, d))
    f = np.asarray(force, dtype=float)
    alpha, dissipated = 0.0, observed.dissipated
    out = f.copy()
    if enabled and dt > 0.0:
        d2 = float(d @ d)
        predicted = observed.energy - held_work(f, d)  # after the next period if it moves as the last
        if predicted < 0.0 and d2 > (options.min_speed * dt) ** 2:
            alpha = min(options.alpha_max, -predicted * dt / d2)  # held work of -alpha d/dt over d: the deficit
            out = f - alpha * d / dt
            dissipated += alpha * d2 / dt
    return out, PassivityState(observed.energy, alpha, dissipated, observed.minimum)


def active(energy: float, options: PassivityOptions) -> bool:
    """The channel has produced more than it was given, beyond the threshold: the server's guard
    fades the force out (the issue's target: the observer's energy never below ``-threshold``)."""
    return float(energy) < -options.threshold


GUARD_FROM = 0.2
"""The server's guard lowers the rendered force once the channel has produced this share of
the threshold (:func:`guard_gain`)..."""
GUARD_TO = 0.7
"""... and holds it at zero from this share on: the rest of the threshold is the margin for the
energy that the link's delay lets through after the gain fell (the force at the handle is a
round trip behind the energy the server sees)."""


def guard_gain(energy: float, options: PassivityOptions) -> float:
    """The server guard's gain on the rendered force from the observer's ``energy`` [J]: 1 while
    the channel has produced less than ``GUARD_FROM`` of the threshold, 0 from ``GUARD_TO`` of it
    on, linear between. The force that produces energy at the handle fades with the energy it
    produced, so the energy settles towards ``-GUARD_TO * threshold`` instead of crossing
    ``-threshold`` before a guard that starts there has faded (a stale force pushing a moving
    handle along: ``tests/model/test_teleop.py``). A master that damps keeps the energy above
    zero, and the gain at 1."""
    th = float(options.threshold)
    if th <= 0.0:
        return 1.0 if energy >= 0.0 else 0.0
    return float(np.clip((float(energy) + GUARD_TO * th) / ((GUARD_TO - GUARD_FROM) * th), 0.0, 1.0))


def generated(recent: Iterable[float], energy: float) -> float:
    """Energy the channel produced lately [J]: how far ``energy`` is below the highest of the
    ``recent`` energies (0 when it is the highest)."""
    return max(0.0, max(recent, default=energy) - float(energy))
