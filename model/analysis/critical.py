"""Where the workspace becomes unstable: the critical load at each configuration.

Unloaded (and under the default 0.5 N loads) every configuration of the joint box is
stable; the softest mode is the platform's torsion about z. To show where stability is
lost, the load along a direction (default -z, compression) is ramped from the sweep's
load in steps, warm-starting each solve, until the stability test fails or the solver
loses the equilibrium branch; the crossing is then refined by bisection. Losing the
branch is, for this robot, a limit point (fold): the stability margin falls like the
square root of the distance to it along the ramp and the platform sags ever faster, as
at a snap-through. (It could also be a solver failure; the margin just before it tells.) The mode that goes unstable is classified from the eigenvector
of the negative platform-stiffness eigenvalue (scaled as in :mod:`model.mechanics.stability`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..mechanics.sensitivity import linearize, with_exact_chord
from ..mechanics.solver import Equilibrium, SolverOptions, solve
from ..mechanics.stability import assess_stability
from .stiffness import compliance_from

# kinds of instability (the column ``critical_kind``)
NONE, TORSION, TILT, TRANSLATION, ROD, FOLD = range(6)
KIND_NAMES = ("none up to the maximum load", "platform torsion about z", "platform tilt",
              "platform translation", "rod buckling (conjugate point)",
              "limit point (the equilibrium branch folds back; solver finds no nearby equilibrium)")


@dataclass(frozen=True)
class CriticalLoad:
    """Outcome of :func:`critical_load`."""

    load: float
    """Magnitude of the added load along the direction at which stability is lost [N] (nan: none)."""
    kind: int
    """One of NONE, TORSION, TILT, TRANSLATION, ROD, FOLD (see ``KIND_NAMES``)."""
    mode: np.ndarray
    """Unit eigenvector (6,) of the unstable scaled platform mode (position, rotation), zeros if none."""


def _test(eq: Equilibrium) -> tuple[bool, int, np.ndarray, Equilibrium]:
    """(stable, kind, mode, ``eq`` with its exact chord for the ramp's next warm start)."""
    lin = linearize(eq)
    C = compliance_from(eq, lin)
    st = assess_stability(eq, lin, compliance=C)
    if st.stable:
        return True, NONE, np.zeros(6), with_exact_chord(eq, lin)
    if any(s is not None for s in st.conjugate_points):
        return False, ROD, np.zeros(6), eq
    cfg = eq.config
    L, EI = cfg.rod_length, cfg.bending_stiffness
    D = np.diag([L, L, L, 1.0, 1.0, 1.0]) / np.sqrt(EI / L)
    K = D @ np.linalg.inv(C) @ D
    _, v = np.linalg.eigh(0.5 * (K + K.T))
    m = v[:, 0]
    if abs(m[5]) ** 2 > 0.5:
        kind = TORSION
    elif float(m[3] ** 2 + m[4] ** 2) > 0.5:
        kind = TILT
    else:
        kind = TRANSLATION
    return False, kind, m, eq


def critical_load(
    eq: Equilibrium,
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0),
    *,
    step: float = 1.0,
    max_load: float = 30.0,
    bisections: int = 5,
    options: SolverOptions | None = None,
) -> CriticalLoad:
    """Smallest extra load along ``direction`` (unit vector) on top of ``eq``'s load that makes
    the equilibrium unstable, to within ``step / 2**bisections`` [N]."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    f0 = np.asarray(eq.force, dtype=float)
    # each solve starts from a stable equilibrium at most one ramp step away, so Newton from it
    # (the warm start and its damped fallback) follows the branch as far as it goes; past a
    # fold no continuation can succeed and one costs most of the ramp (two thirds of it with
    # 8 steps): none is tried. On the 8^3 grid of the default robot the loads found are those
    # of 8 steps at 9 bisections (to 1e-3 N); at the sweep's 4, 8 of the 512 moved by one
    # bisection step (0.125 N) and the sweep took 7.6 s instead of 14.6 s.
    opts = dataclasses.replace(options or eq.options, max_continuation_steps=0)

    def at(s: float, prev: Equilibrium) -> Equilibrium:
        return solve(eq.config, eq.q, f0 + s * d, eq.moment, initial=prev, options=opts)

    lo, prev = 0.0, eq
    hi, kind, mode = None, NONE, np.zeros(6)
    s = step
    while s <= max_load + 1e-12:
        e = at(s, prev)
        if not e.converged:
            hi, kind = s, FOLD
            break
        ok, kind, mode, e = _test(e)
        if not ok:
            hi = s
            break
        lo, prev = s, e
        s += step
    if hi is None:
        return CriticalLoad(float("nan"), NONE, np.zeros(6))
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        e = at(mid, prev)
        if not e.converged:
            hi, kind = mid, FOLD
            continue
        ok, k, m, e = _test(e)
        if ok:
            lo, prev = mid, e
        else:
            hi, kind, mode = mid, k, m
    return CriticalLoad(0.5 * (lo + hi), kind, mode)
