"""The rod model as the simulated servos' load, and as the default safe region.

Both wrap :func:`model.solve` with a warm start from the previous equilibrium (a
solve then takes well under a millisecond). The model is imported lazily so the
hardware layer loads without it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from model.errors import TriRodError

SafeRegion = Callable[[np.ndarray], tuple[bool, str]]
"""q [rad] (3,) -> (inside the safe region, reason when not)."""


class ModelLoad:
    """``q -> servo_torques`` of the rod model (torque each rod exerts on its arm, N m).

    Out-of-box or unconverged configurations keep the last good answer (the simulated
    servo then reports the last current, as a real one reports a filtered reading).
    """

    def __init__(self, config: Any = None, *, force: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 warm_up: bool = True) -> None:
        from model import DEFAULT_CONFIG, solve

        self._solve = solve
        self.config = config if config is not None else DEFAULT_CONFIG
        self.force = np.asarray(force, dtype=float)
        self._last = None
        self._last_torques = np.zeros(3)
        if warm_up:  # load the compiled kernels now, not during the first answers of a bus
            lo = self.config.joint_min
            for dq in (0.0, 1e-3, 2e-3):
                self(np.full(3, lo + dq))

    def __call__(self, q: np.ndarray) -> np.ndarray:
        q = np.clip(np.asarray(q, dtype=float), self.config.joint_min, self.config.joint_max)
        try:
            eq = self._solve(self.config, q, self.force, initial=self._last)
        except TriRodError:
            return self._last_torques
        if eq.converged:
            self._last = eq
            self._last_torques = np.asarray(eq.servo_torques, dtype=float).copy()
        return self._last_torques


class ModelSafeRegion:
    """Default safe region: the model's safety rule (:func:`model.assess_safety`: converged,
    stress below yield / safety factor, and with ``stability`` elastically stable) at the
    goal, on the unloaded nominal model. An analysis module's safe region (a callable with
    the same signature) can replace this one.

    Convergence and stress are checked at every goal; stability, which changes slowly with the
    joints and costs twice a solve, again once the joints moved more than ``stability_step``
    [rad] (in any joint) from where it was last assessed stable (0: at every goal). A stream of
    setpoints at the control rate then pays for it every few goals, not at each.
    """

    def __init__(self, config: Any = None, *, stability: bool = True, stability_step: float = math.radians(1.0)) -> None:
        from model import DEFAULT_CONFIG, assess_safety, solve

        self._solve = solve
        self._assess = assess_safety
        self.stability = bool(stability)
        self.stability_step = float(stability_step)
        self.config = config if config is not None else DEFAULT_CONFIG
        self.last = None
        """The equilibrium of the latest check (reusable, e.g. by a control loop)."""
        self._stable_at: np.ndarray | None = None

    def __call__(self, q: np.ndarray) -> tuple[bool, str]:
        q = np.asarray(q, dtype=float)
        try:
            eq = self._solve(self.config, q, initial=self.last)
        except TriRodError as exc:
            return False, f"the rod model rejects the joints: {exc}"
        if eq.converged:
            self.last = eq
        near = (self._stable_at is not None and self.stability_step > 0
                and float(np.max(np.abs(q - self._stable_at))) <= self.stability_step)
        verdict = self._assess(eq, check_stability=self.stability and not near)
        if verdict.safe and verdict.stable:
            self._stable_at = q.copy()
        elif not verdict.safe:
            self._stable_at = None
        return verdict.safe, verdict.reason
