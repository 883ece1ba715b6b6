"""A spring wall the platform can touch: a position-dependent external force, solved exactly.

A :class:`SpringWall` is a plane with an outward normal ``n`` (pointing to the free side) and
a stiffness ``k``: a platform centre ``p`` beyond the plane by ``d = (point - p) . n > 0``
feels ``min(k d, f_max) n`` (the wall gives way at ``f_max``, so a target deep inside it does
not load the rods beyond what the model solves). The force moves the platform, so the contact
is a fixed point: the wall's force ``f n`` (``f >= 0``) must equal the law at ``p(q, F0 + f n)``.
The residual ``g(f) = f - min(k max(0, d(f)), f_max)`` grows strictly with ``f`` (the rods'
compliance is positive definite), so the root is unique and bracketed by ``[0, g's bound]``:
secant steps from the caller's guess, bisection (scipy's ``brentq``) when they stray. Each evaluation is a warm
solve (0.2 ms); a warm contact takes two to four.

This is the twin's world (what a real wall would do to the real robot), not a controller:
the simulated robot uses it for its servo loads, images and true force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from ..errors import InvalidRequest, NotConverged
from .config import RobotConfig
from .solver import Equilibrium, _vec3, solve

MAX_WALL_STIFFNESS = 20_000.0
"""Stiffest wall accepted [N/m] (70 times the platform's lateral stiffness)."""
DEFAULT_MAX_FORCE = 3.0
"""A wall gives way at this force by default [N] (a third of the rods' first buckling load)."""
FORCE_TOL = 1e-7
"""The wall's force is solved to this [N] (1e-10 m of penetration at 1 kN/m)."""


@dataclass(frozen=True, eq=False)
class SpringWall:
    """A plane the platform centre may not cross without a spring force (world frame, SI)."""

    point: np.ndarray
    """A point of the wall's surface (3,) [m]."""
    normal: np.ndarray
    """Unit normal (3,) pointing out of the wall, towards the free side."""
    stiffness: float
    """[N/m]."""
    max_force: float = DEFAULT_MAX_FORCE
    """The wall gives way at this force [N]."""

    @classmethod
    def make(cls, point: object, normal: object, stiffness: float, max_force: float = DEFAULT_MAX_FORCE) -> SpringWall:
        """A checked wall (``normal`` is normalised); :class:`InvalidRequest` naming the field."""
        p = _vec3("point", point, default_zero=False)
        n = _vec3("normal", normal, default_zero=False)
        big = float(np.max(np.abs(n)))
        if big == 0.0:
            raise InvalidRequest("normal: must not be the zero vector")
        n = n / big  # any non-zero direction, however small its numbers
        norm = float(np.linalg.norm(n))
        if not (isinstance(stiffness, (int, float)) and math.isfinite(stiffness)
                and 0.0 < stiffness <= MAX_WALL_STIFFNESS):
            raise InvalidRequest(f"stiffness: expected a number in (0, {MAX_WALL_STIFFNESS:g}] N/m, got {stiffness!r}")
        if not (isinstance(max_force, (int, float)) and math.isfinite(max_force) and 0.0 < max_force <= 10.0):
            raise InvalidRequest(f"max_force: expected a number in (0, 10] N, got {max_force!r}")
        return cls(p, n / norm, float(stiffness), float(max_force))

    def penetration(self, p: np.ndarray) -> float:
        """How far ``p`` [m] is beyond the wall's surface (negative: on the free side) [m]."""
        return float(np.dot(self.point - np.asarray(p, dtype=float), self.normal))

    def magnitude_at(self, p: np.ndarray) -> float:
        """The wall's force's magnitude on a platform centre at ``p`` [N] (zero on the free side)."""
        return min(self.stiffness * max(0.0, self.penetration(p)), self.max_force)

    def force_at(self, p: np.ndarray) -> np.ndarray:
        """The wall's force on a platform centre at ``p`` [N] (zero on the free side)."""
        return self.magnitude_at(p) * self.normal


@dataclass(frozen=True, eq=False)
class Contact:
    """The platform's equilibrium against a wall."""

    equilibrium: Equilibrium
    """Under the total force ``force``."""
    wall_force: np.ndarray
    """The wall's part of the external force (3,) [N]."""
    force: np.ndarray
    """The total external force on the platform: the other load plus the wall's [N]."""
    penetration: float
    """Of the platform centre into the wall at equilibrium [m] (0 or less: no contact)."""
    solves: int


def wall_contact(config: RobotConfig, q: object, wall: SpringWall, force: object = None, moment: object = None, *,
                 initial: Equilibrium | None = None, guess: float = 0.0) -> Contact:
    """The equilibrium at joints ``q`` [rad] under ``force`` [N], ``moment`` [N m] and the wall.

    ``initial``: a nearby equilibrium (warm start); ``guess``: the wall force's magnitude [N]
    expected (the last contact's). Raises :class:`NotConverged` when the model has no
    equilibrium on the way."""
    F0 = _vec3("force", force)
    M = _vec3("moment", moment)
    n = wall.normal
    solves = 0
    cache: dict[float, Equilibrium] = {}
    warm = [initial]

    def eq_at(f: float) -> Equilibrium:
        nonlocal solves
        if f in cache:
            return cache[f]
        eq = solve(config, q, F0 + f * n, M, initial=warm[0])
        solves += 1
        if not eq.converged:
            eq = solve(config, q, F0 + f * n, M)
            solves += 1
        if not eq.converged:
            raise NotConverged(f"no equilibrium against the wall at a wall force of {f:.4g} N: {eq.message}")
        warm[0] = eq
        cache[f] = eq
        return eq

    def g(f: float) -> float:
        return f - wall.magnitude_at(eq_at(f).platform_position)

    g0 = g(0.0)
    if g0 >= 0.0:  # free of the wall without its force
        return Contact(cache[0.0], np.zeros(3), F0.copy(), wall.penetration(cache[0.0].platform_position), solves)
    hi = -g0  # the law at f = 0: g(hi) >= 0 since the penetration only shrinks as f grows
    f = _secant(g, min(max(guess, 0.0), hi), hi)
    if f is None:
        f = float(brentq(g, 0.0, hi, xtol=FORCE_TOL, rtol=1e-12, maxiter=100))
    eq = eq_at(f)
    return Contact(eq, f * n, F0 + f * n, wall.penetration(eq.platform_position), solves)


def _secant(g, x0: float, hi: float, *, iterations: int = 8) -> float | None:
    """Secant steps on ``g`` from ``x0`` within ``[0, hi]``; None when they do not settle."""
    x1 = x0 + max(1e-3 * hi, 1e-6) if x0 < hi else x0 - max(1e-3 * hi, 1e-6)
    g0, g1 = g(x0), g(x1)
    for _ in range(iterations):
        if abs(g1) <= FORCE_TOL:
            return x1
        if g1 == g0:
            return None
        x2 = x1 - g1 * (x1 - x0) / (g1 - g0)
        if not (0.0 <= x2 <= hi):
            return None
        x0, g0, x1 = x1, g1, x2
        g1 = g(x1)
    return x1 if abs(g1) <= FORCE_TOL else None
