"""Cartesian moves of the platform: straight-line paths checked against the safe region, jogs.

A straight line from the platform's present position to a goal is cut into steps of at most
``max_step``; each step is a warm inverse-kinematics solve from the previous one
(:func:`~model.mechanics.ik.solve_ik`) and must reach its point at an equilibrium that passes
the safety rule, with a bounded joint change from the step before. The path is refused as a
whole when one step fails: the caller sends the joints of every step or none (the robot stays
where it is, design.md section 4). Between two steps the servos interpolate the joints; with
steps of 0.5 mm (about 0.3 deg of joint motion) the platform stays within micrometres of the
line and the stress varies by far less than the margin the rule keeps.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from ..errors import InvalidRequest
from .config import RobotConfig
from .ik import IKOptions, IKResult, solve_ik
from .solver import read_only as _ro, Equilibrium, _vec3

DEFAULT_MAX_STEP = 0.5e-3
"""Longest Cartesian step of a path [m]."""
DEFAULT_MAX_JOINT_STEP = math.radians(3.0)
"""Largest joint change allowed between two steps [rad] (a larger one means a jump of branch)."""

_AXES = {"x": 0, "y": 1, "z": 2}
MAX_STEPS = 2000
"""A straight line of more steps is refused before any work (1 m at 0.5 mm)."""


@dataclass(frozen=True, eq=False)
class CartesianPath:
    """A checked straight-line path of the platform centre (SI units, world frame)."""

    ok: bool
    """Every step reached its point at a safe equilibrium: send ``q`` in order."""
    message: str
    """'path checked' or the reason the path is refused (which step and why)."""
    start: np.ndarray
    """Platform centre at the start (3,) [m]."""
    goal: np.ndarray
    """Requested end point (3,) [m]."""
    points: np.ndarray
    """Targets of the steps (n, 3) [m], the goal last."""
    q: np.ndarray
    """Joints of the steps reached and safe (k, 3) [rad]; k = n when ``ok``."""
    steps: tuple[IKResult, ...]
    """The inverse-kinematics result of every step tried (the failed one last when not ok)."""
    failed_step: int | None
    """Index into ``points`` of the first step refused, None when ok."""
    solve_time_s: float

    @property
    def final(self) -> IKResult | None:
        """The last step's result (the warm start of the next move), None if no step was tried."""
        return self.steps[-1] if self.steps else None


def plan_line(
    config: RobotConfig,
    start: IKResult | Equilibrium,
    goal: object,
    force: object = None,
    moment: object = None,
    *,
    max_step: float = DEFAULT_MAX_STEP,
    max_joint_step: float = DEFAULT_MAX_JOINT_STEP,
    options: IKOptions | None = None,
    stability_every: int = 1,
) -> CartesianPath:
    """Straight line of the platform centre from ``start`` (the present state: an IK result or
    the equilibrium the robot is in) to ``goal`` [m] under ``force`` [N] and ``moment`` [N m],
    every step inside the safe region. ``stability_every``: the stability (the costly part of
    the rule, slow to change) is assessed at every such step and at the last one, convergence
    and stress at every step; with ``options.check_stability`` False at none (a caller that
    assessed it a moment ago nearby). Raises :class:`InvalidRequest` for invalid input."""
    t0 = time.perf_counter()
    p1 = _vec3("goal", goal, default_zero=False)
    F = _vec3("force", force)
    M = _vec3("moment", moment)
    if not (isinstance(max_step, (int, float)) and max_step > 0 and math.isfinite(max_step)):
        raise InvalidRequest(f"max_step: must be a positive number of metres, got {max_step!r}")
    if not (isinstance(max_joint_step, (int, float)) and max_joint_step > 0):
        raise InvalidRequest(f"max_joint_step: must be a positive angle [rad], got {max_joint_step!r}")
    eq0 = start.equilibrium if isinstance(start, IKResult) else start
    if not isinstance(eq0, Equilibrium) or not eq0.converged:
        raise InvalidRequest("start: expected a converged Equilibrium or a successful IKResult")
    if options is not None and not options.check_safety:
        raise InvalidRequest("options: a checked path needs check_safety=True")
    if isinstance(stability_every, bool) or not isinstance(stability_every, int) or stability_every < 1:
        raise InvalidRequest(f"stability_every: expected a positive integer, got {stability_every!r}")
    full = options if options is not None else IKOptions()
    fast = replace(full, check_stability=False)
    p0 = np.array(eq0.platform_position)
    n = max(1, math.ceil(float(np.linalg.norm(p1 - p0)) / max_step))
    if n > MAX_STEPS:
        raise InvalidRequest(f"goal: {float(np.linalg.norm(p1 - p0)) * 1e3:.1f} mm away, more than {MAX_STEPS} steps "
                             f"of {max_step * 1e3:g} mm (the workspace is a few centimetres across)")
    points = p0 + (np.arange(1, n + 1) / n)[:, None] * (p1 - p0)
    points[-1] = p1
    steps: list[IKResult] = []
    qs: list[np.ndarray] = []
    prev: IKResult | Equilibrium = start
    q_prev = np.asarray(eq0.q)
    for k, pk in enumerate(points):
        stability = full.check_stability and ((k + 1) % stability_every == 0 or k == n - 1)
        r = solve_ik(config, pk, F, M, initial=prev, options=full if stability else fast)
        steps.append(r)
        why = None
        if not r.reachable:
            why = r.message
        elif float(np.max(np.abs(r.q - q_prev))) > max_joint_step:
            why = (f"the joints jump by {math.degrees(float(np.max(np.abs(r.q - q_prev)))):.2f} deg "
                   f"(more than {math.degrees(max_joint_step):.2f} deg)")
        if why is not None:
            msg = f"step {k + 1} of {n} at {np.round(pk * 1e3, 3).tolist()} mm refused: {why}"
            return CartesianPath(False, msg, _ro(p0), _ro(p1), _ro(points), _ro(np.array(qs).reshape(-1, 3)),
                                 tuple(steps), k, time.perf_counter() - t0)
        qs.append(np.array(r.q))
        q_prev = r.q
        prev = r
    return CartesianPath(True, "path checked", _ro(p0), _ro(p1), _ro(points), _ro(np.array(qs)), tuple(steps), None,
                         time.perf_counter() - t0)


def jog_target(position: object, axis: int | str, step: float, box: tuple[object, object] | None = None) -> np.ndarray:
    """The point ``step`` [m] (signed) from ``position`` [m] along world axis ``axis`` (0/1/2 or
    'x'/'y'/'z'), clipped into ``box`` = (lo, hi) [m] when given (e.g. :func:`workspace_box`)."""
    p = _vec3("position", position, default_zero=False)
    if isinstance(axis, str):
        if axis.lower() not in _AXES:
            raise InvalidRequest(f"axis: expected 'x', 'y', 'z' or 0, 1, 2, got {axis!r}")
        axis = _AXES[axis.lower()]
    if isinstance(axis, bool) or axis not in (0, 1, 2):
        raise InvalidRequest(f"axis: expected 'x', 'y', 'z' or 0, 1, 2, got {axis!r}")
    if not (isinstance(step, (int, float)) and math.isfinite(step)):
        raise InvalidRequest(f"step: must be a finite number of metres, got {step!r}")
    out = p.copy()
    out[axis] += float(step)
    if box is not None:
        lo = _vec3("box[0]", box[0], default_zero=False)
        hi = _vec3("box[1]", box[1], default_zero=False)
        if np.any(lo > hi):
            raise InvalidRequest("box: each lower bound must not exceed the upper one")
        out = np.clip(out, lo, hi)
    return out


