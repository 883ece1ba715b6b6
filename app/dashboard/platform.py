"""Moves of the sphere rather than the joints: the inverse kinematics and the checked
straight line of :mod:`model.mechanics` turned into a joint path for the motion service.

Pure planning (no state): the caller passes the present joints and gets the waypoints, or a
:class:`~app.dashboard.motion.Refused` naming why the target cannot be had (outside the
workspace or the safe region: the nearest safe point is named).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model import RobotConfig, plan_line, solve, solve_ik

from .motion import Refused

LINE_STEP_M = 0.5e-3
"""Spacing of the checked steps of a straight line [m]."""


@dataclass(frozen=True)
class PlatformPlan:
    waypoints: np.ndarray
    """(n, 3) joint waypoints [rad], the target's joints last."""
    model_position: np.ndarray
    """The model's platform centre at the last waypoint [m]."""


def plan_platform_move(config: RobotConfig, q_present: np.ndarray, target: np.ndarray, *, line: bool,
                       force: np.ndarray | None = None) -> PlatformPlan:
    """Joint waypoints that bring the platform centre to ``target`` [m] from ``q_present`` [rad]."""
    force = np.zeros(3) if force is None else np.asarray(force, dtype=float)
    start = solve(config, q_present, force)
    if not start.converged:
        raise Refused(f"the model has no equilibrium at the present joints ({start.message})")
    if line:
        path = plan_line(config, start, target, force, max_step=LINE_STEP_M)
        if not path.ok:
            ik = solve_ik(config, target, force, initial=start)
            if not ik.reachable:  # the target itself is out of reach: name the nearest point
                raise _out_of_reach(ik, f"the straight line to the target is refused: {path.message}")
            raise Refused(f"the straight line to the target is refused: {path.message}")
        final = path.final
        return PlatformPlan(np.asarray(path.q), np.asarray(final.platform_position))
    result = solve_ik(config, target, force, initial=start)
    if not result.reachable:
        raise _out_of_reach(result, result.message)
    return PlatformPlan(np.asarray(result.q)[None, :], np.asarray(result.platform_position))


def _out_of_reach(ik, reason: str) -> Refused:
    """A refusal naming the nearest point the sphere can reach (when the solver found one)."""
    p = np.asarray(ik.platform_position, dtype=float)
    if ik.success and p.shape == (3,) and np.all(np.isfinite(p)):
        mm = ", ".join(f"{(1e3 * v if abs(v) >= 5e-5 else 0.0):.1f}" for v in p)  # no "-0.0"
        where = ik.message.split(":")[0]  # 'the target is outside the workspace of the joint box' or the safe region
        return Refused(f"{where} (out of reach by {1e3 * ik.position_error:.1f} mm); the nearest point the sphere can "
                       f"reach is ({mm}) mm", nearest_m=p)
    return Refused(reason)
