"""Vision-corrected positioning: move the real sphere onto a target despite the model's mismatch.

The model's mismatch with the robot (joint offsets, EI, rod lengths, attachment points) puts
the real sphere some tenths of a millimetre off the point the inverse kinematics aims at.
With a measurement of where the sphere really is (:func:`measure_sphere`: its silhouette in
the cameras), the loop corrects the *goal* given to the inverse kinematics, not the joints:

    g_0 = p*,   q_k = IK(g_k),   move to q_k,   m_k = measured sphere,
    g_{k+1} = g_k + gain (p* - m_k)

until |p* - m_k| <= tolerance. The map from goal to real position is the identity up to the
model's relative error (a few per cent of the offset, whose bulk is a near-constant shift), so
the fixed-point iteration contracts by that factor per step: one or two corrections reach the
measurement's own accuracy. What it cannot remove is the measurement's bias: the cameras'
extrinsic calibration error moves the measured sphere, and the loop puts the real sphere off
by that much (``trirod bench ik`` gives the figures on the twin).

:func:`position_with_feedback` runs the whole loop against two callables, so the benchmark
(the twin) and the dashboard (the robot and its cameras) share it: ``move_to(q)`` commands
joints [rad] and returns when the robot has settled (raising if the move is refused);
``observe()`` returns the measured sphere centre (3,) [m] (raising
:class:`~model.errors.NotConverged` when it cannot measure). Pure: no I/O of its own.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidRequest
from ..imaging.camera import Camera
from ..mechanics.config import RobotConfig
from ..mechanics.ik import IKOptions, IKResult, solve_ik
from ..mechanics.solver import Equilibrium, _vec3, solve
from .sphere import SphereEstimate, SphereOptions, locate_sphere

DEFAULT_TOLERANCE = 0.05e-3
"""Stop when the measured sphere is this close to the target [m] (half the paper's 0.1 mm)."""
DEFAULT_MAX_CORRECTION = 3e-3
"""Largest total correction of the goal [m]: more means a measurement or model gone wrong."""


@dataclass(frozen=True)
class PositioningStep:
    """One move of the loop."""

    goal: np.ndarray
    """Point given to the inverse kinematics (3,) [m]."""
    q: np.ndarray
    """Joints commanded (3,) [rad]."""
    measured: np.ndarray
    """Sphere centre measured after the move (3,) [m]."""
    error: float
    """|target - measured| [m]."""


@dataclass(frozen=True, eq=False)
class PositioningResult:
    """Outcome of :func:`position_with_feedback` (SI units, world frame)."""

    success: bool
    """The measured sphere ended within the tolerance of the target."""
    message: str
    target: np.ndarray
    q: np.ndarray
    """Joints of the last move (3,) [rad] (nan if no move was made)."""
    measured: np.ndarray
    """Last measured sphere centre (3,) [m]."""
    error: float
    """Last |target - measured| [m]."""
    corrections: int
    """Corrective moves after the first (open-loop) one."""
    steps: tuple[PositioningStep, ...]
    ik: IKResult | None
    """Inverse kinematics of the last move (a warm start for the next)."""
    time_s: float

    @property
    def open_loop_error(self) -> float:
        """|target - measured| after the first move [m] (nan if none)."""
        return self.steps[0].error if self.steps else math.nan


def corrected_goal(goal: object, target: object, measured: object, *, gain: float = 1.0) -> np.ndarray:
    """The next goal [m]: ``goal + gain (target - measured)``."""
    g = _vec3("goal", goal, default_zero=False)
    p = _vec3("target", target, default_zero=False)
    m = _vec3("measured", measured, default_zero=False)
    return g + gain * (p - m)


def position_with_feedback(
    config: RobotConfig,
    target: object,
    move_to: Callable[[np.ndarray], object],
    observe: Callable[[], np.ndarray],
    *,
    force: object = None,
    moment: object = None,
    tolerance: float = DEFAULT_TOLERANCE,
    max_corrections: int = 3,
    gain: float = 1.0,
    max_correction: float = DEFAULT_MAX_CORRECTION,
    initial: IKResult | Equilibrium | None = None,
    ik_options: IKOptions | None = None,
    joint_step: float | None = None,
    joint_origin: object = None,
) -> PositioningResult:
    """Put the real sphere at ``target`` [m]: an open-loop move by the model's inverse kinematics
    (under ``force`` [N], ``moment`` [N m]), then up to ``max_corrections`` moves with the goal
    corrected by the measured error. Every goal goes through :func:`solve_ik`: one that leaves the
    workspace or the safe region stops the loop (the robot stays at the last safe move).

    ``joint_step`` [rad]: the servos' command resolution (an XM430: 2 pi / 4096, 0.088 deg, which
    moves the sphere 0.06 to 0.1 mm), with ``joint_origin`` (3,) [rad] an angle each joint
    reaches exactly (default 0). Each move is then to the corner of the joint lattice cell
    around the IK solution that the model puts nearest the goal (:func:`nearest_lattice_joints`),
    not to the servos' own rounding of each joint."""
    t0 = time.perf_counter()
    p = _vec3("target", target, default_zero=False)
    F = _vec3("force", force)
    M = _vec3("moment", moment)
    if not (isinstance(tolerance, (int, float)) and tolerance > 0 and math.isfinite(tolerance)):
        raise InvalidRequest(f"tolerance: must be a positive number of metres, got {tolerance!r}")
    if isinstance(max_corrections, bool) or not isinstance(max_corrections, int) or max_corrections < 0:
        raise InvalidRequest(f"max_corrections: must be a non-negative integer, got {max_corrections!r}")
    if not (isinstance(gain, (int, float)) and 0 < gain <= 1.5):
        raise InvalidRequest(f"gain: must be in (0, 1.5], got {gain!r}")
    if not (isinstance(max_correction, (int, float)) and max_correction > 0):
        raise InvalidRequest(f"max_correction: must be a positive number of metres, got {max_correction!r}")
    if joint_step is not None and not (isinstance(joint_step, (int, float)) and 0 < joint_step < 0.1
                                       and math.isfinite(joint_step)):
        raise InvalidRequest(f"joint_step: must be a positive number of radians below 0.1, got {joint_step!r}")
    origin = _vec3("joint_origin", joint_origin)
    steps: list[PositioningStep] = []
    goal = p.copy()
    prev = initial
    ik: IKResult | None = None

    def result(success: bool, message: str) -> PositioningResult:
        last = steps[-1] if steps else None
        nan3 = np.full(3, np.nan)
        return PositioningResult(
            success=success, message=message, target=p, q=last.q if last else nan3,
            measured=last.measured if last else nan3, error=last.error if last else math.nan,
            corrections=max(0, len(steps) - 1), steps=tuple(steps), ik=ik, time_s=time.perf_counter() - t0)

    for k in range(max_corrections + 1):
        r = solve_ik(config, goal, F, M, initial=prev, options=ik_options)
        if not r.reachable:
            what = "the target" if k == 0 else f"the corrected goal {np.round(goal * 1e3, 3).tolist()} mm"
            return result(False, f"{what} cannot be reached: {r.message}")
        ik, prev = r, r
        if joint_step is None:
            q, predicted = np.array(r.q), np.asarray(r.platform_position, dtype=float)
        else:
            q, predicted = nearest_lattice_joints(config, r, goal, joint_step, origin, force=F, moment=M)
            if steps and np.array_equal(q, steps[-1].q):  # no whole tick brings the sphere nearer
                return result(False, f"{steps[-1].error * 1e3:.4f} mm off at the nearest point the servos' "
                                     f"{math.degrees(joint_step):.3f} deg steps reach (tolerance "
                                     f"{tolerance * 1e3:.3f} mm)")
        move_to(q)
        m = np.asarray(observe(), dtype=float)
        if m.shape != (3,) or not np.all(np.isfinite(m)):
            raise InvalidRequest(f"observe: expected a finite position (3,) [m], got {m!r}")
        err = float(np.linalg.norm(p - m))
        steps.append(PositioningStep(goal=goal.copy(), q=q, measured=m, error=err))
        if err <= tolerance:
            n = len(steps) - 1
            return result(True, f"within {tolerance * 1e3:.3f} mm after {n} correction{'s' if n != 1 else ''}")
        if k == max_corrections:
            break
        # corrected from where the model puts the joints commanded (the goal itself without
        # servo ticks): the sphere's offset from the model, not the last goal's rounding, carries over
        nxt = corrected_goal(predicted, p, m, gain=gain)
        if float(np.linalg.norm(nxt - p)) > max_correction:
            return result(False, f"the correction {np.linalg.norm(nxt - p) * 1e3:.3f} mm exceeds max_correction "
                                 f"{max_correction * 1e3:.3f} mm: the measurement or the model is off")
        goal = nxt
    return result(False, f"still {steps[-1].error * 1e3:.4f} mm off after {max_corrections} corrections")


def nearest_lattice_joints(config: RobotConfig, ik: IKResult, goal: np.ndarray, step: float, origin: np.ndarray,
                           *, force: np.ndarray, moment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Of the 8 joint vectors ``origin + k step`` around the IK solution (each joint rounded down
    or up), the one whose model equilibrium puts the platform centre nearest ``goal`` [m], and
    that centre; only converged ones inside the joint box count (the IK's own joints rounded
    to the nearest step if none does). Hand-written: a 3-D integer search of 8 forward solves,
    2 ms."""
    q = np.asarray(ik.q, dtype=float)
    k = (q - origin) / step
    lo, hi = np.floor(k), np.ceil(k)
    best, best_d, best_p = None, math.inf, None
    for corner in range(8):
        pick = np.array([(corner >> j) & 1 for j in range(3)], dtype=bool)
        qc = origin + np.where(pick, hi, lo) * step
        if np.any(qc < config.joint_min - 1e-12) or np.any(qc > config.joint_max + 1e-12):
            continue
        eq = solve(config, qc, force, moment, initial=ik.equilibrium)
        if not eq.converged:
            continue
        d = float(np.linalg.norm(np.asarray(eq.platform_position) - goal))
        if d < best_d:
            best, best_d, best_p = qc, d, np.asarray(eq.platform_position, dtype=float)
    if best is None:
        best = origin + np.round(k) * step
        best_p = np.asarray(solve(config, best, force, moment, initial=ik.equilibrium).platform_position, dtype=float)
    return best, best_p


def measure_sphere(
    images: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    equilibrium: Equilibrium,
    *,
    options: SphereOptions | None = None,
) -> SphereEstimate:
    """The sphere's centre [m] in one image per camera, around the model's ``equilibrium`` at the
    commanded joints (its platform centre is the guess, its rods the mask)."""
    if not isinstance(equilibrium, Equilibrium) or not equilibrium.converged:
        raise InvalidRequest("equilibrium: expected a converged Equilibrium (the model at the commanded joints)")
    cfg = equilibrium.config
    return locate_sphere(images, cameras, cfg.platform_radius, np.asarray(equilibrium.platform_position),
                         rods=np.asarray(equilibrium.rod_points), rod_diameter=cfg.rod_diameter, options=options)
