"""Static equilibrium of the TriRod: three Cosserat rods clamped to the arms and the platform.

Shooting formulation (24 unknowns: each rod's base force and moment, the platform pose;
24 residuals: each rod tip meets its platform clamp, the platform is in equilibrium; see
:mod:`model.mechanics._shooting`), solved by quasi-Newton and damped Newton on the exact Jacobian
from the compiled kernel (:mod:`model.mechanics._rod_kernel`).

Warm start: pass the previous :class:`Equilibrium` as ``initial``. Cold start: a
reference equilibrium at horizontal arms is built once per configuration by a homotopy
from straight rods, then continued in joint angles and load with adaptive steps and a
tangent predictor. A solve that does not converge says so (``converged`` False and a
``message``); it never returns a silent wrong answer.

Shear and extension are kept (they cost nothing in shooting); for 1 mm steel rods under
1 N they move the platform by about a micrometre.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from . import _rod_kernel as kernel
from ._shooting import (
    N_UNKNOWNS,
    _apply_step,
    _assemble,
    _newton,
    _NewtonResult,
    _problem,
    _Problem,
    _residual_scale,
    _unknown_scale,
    _Work,
    _constants,
)
from .config import RobotConfig
from ..errors import InvalidRequest, NotConverged
from .geometry import clamp_geometry


@dataclass(frozen=True)
class SolverOptions:
    """Numerical settings of the equilibrium solve."""

    n_steps: int = 32
    """RK4 steps per rod (nodes = n_steps + 1)."""
    tol: float = 1e-12
    """Convergence tolerance on the scaled residual norm (dimensionless); 1e-12 keeps the
    platform position within nanometres, which finite-difference and force estimation need."""
    max_iter: int = 25
    """Newton iterations allowed per solve (per continuation step on a cold start)."""
    max_joint_step: float = 0.25
    """Largest initial continuation step in joint angle [rad]."""
    max_load_step: float = 0.5
    """Largest initial continuation step in load, relative to EI/L^2."""
    max_continuation_steps: int = 400
    """Give up a cold start after this many continuation steps."""

    def __post_init__(self) -> None:
        if not (isinstance(self.n_steps, int) and 2 <= self.n_steps <= 4096):
            raise InvalidRequest(f"n_steps: expected an integer in [2, 4096], got {self.n_steps!r}")
        if not (self.tol > 0 and math.isfinite(self.tol)):
            raise InvalidRequest(f"tol: must be a positive number, got {self.tol!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise InvalidRequest(f"max_iter: must be a positive integer, got {self.max_iter!r}")


DEFAULT_OPTIONS = SolverOptions()


def read_only(a) -> np.ndarray:
    """A read-only float copy (the arrays of the model's frozen results)."""
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


_ro = read_only


def _freeze(a: np.ndarray) -> np.ndarray:
    """Make an array this solve owns read-only, without a copy."""
    a.flags.writeable = False
    return a


@lru_cache(maxsize=64)
def _arc_lengths(config: RobotConfig, n_steps: int) -> np.ndarray:
    """Arc length of every node (3, n_steps + 1) [m], read-only (shared by the solves)."""
    return read_only(clamp_geometry(config).lengths[:, None] * (np.arange(n_steps + 1) / n_steps)[None, :])


@dataclass(frozen=True, eq=False)
class Equilibrium:
    """A solved (or failed) TriRod equilibrium. Arrays are read-only, SI units, world frame."""

    converged: bool
    """True when the scaled residual norm is below the tolerance."""
    status: str
    """'converged', 'max_iterations', 'diverged' or 'continuation_failed'."""
    message: str
    """Human-readable reason, especially when not converged."""
    residual: float
    """Scaled residual norm at the returned state (dimensionless)."""
    iterations: int
    """Newton iterations spent (all continuation steps of a cold start included)."""
    solve_time_s: float
    """Wall time of the solve [s]."""
    config: RobotConfig
    options: SolverOptions
    q: np.ndarray
    """Joint angles (3,) [rad]."""
    force: np.ndarray
    """External force on the platform centre (3,) [N]."""
    moment: np.ndarray
    """External moment on the platform (3,) [N m]."""
    platform_position: np.ndarray
    """Platform centre C (3,) [m]."""
    R_world_platform: np.ndarray
    """Platform orientation (3, 3)."""
    arc_length: np.ndarray
    """Arc length of each rod's nodes (3, N+1) [m]."""
    rod_points: np.ndarray
    """Centrelines, base to tip (3, N+1, 3) [m]."""
    rod_frames: np.ndarray
    """Material frames R_world_material (3, N+1, 3, 3), columns d1, d2, d3."""
    rod_forces: np.ndarray
    """Internal force n(s) (3, N+1, 3) [N], exerted by the distal on the proximal part."""
    rod_moments: np.ndarray
    """Internal moment m(s) (3, N+1, 3) [N m]."""
    rod_stress: np.ndarray
    """Bending stress E kappa d/2 at each node (3, N+1) [Pa]."""
    max_bending_stress: float
    """Largest bending stress over the three rods [Pa]."""
    max_stress_location: tuple[int, float]
    """(rod index, arc length [m]) where the largest bending stress occurs."""
    servo_torques: np.ndarray
    """Torque the rod exerts on each arm about its servo axis e_t (3,) [N m]."""
    base_wrenches: np.ndarray
    """Force and moment (about B_i) each rod exerts on its arm (3, 6) [N, N m]."""
    # solver internals kept for warm starts (sensitivities re-assemble at x: exact)
    x: np.ndarray = field(repr=False)
    """The 24 unknowns (base forces and moments, platform centre, zero rotation increment)."""
    chord_jacobian_inverse: np.ndarray = field(repr=False)
    """Inverse Jacobian from the last assembly near this state (a warm start's predictor and chord)."""
    chord_jacobian_q: np.ndarray = field(repr=False)

    @property
    def platform_rotation_vector(self) -> np.ndarray:
        """Platform orientation as a rotation vector (3,) [rad]."""
        return _so3_log(self.R_world_platform)

    def require_converged(self) -> Equilibrium:
        """Return self, or raise :class:`NotConverged` with the reason."""
        if not self.converged:
            raise NotConverged(self.message)
        return self


def _so3_log(R: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = math.acos(cos)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-8:
        return 0.5 * w
    if th > math.pi - 1e-6:
        # near pi: use the symmetric part
        M = (R + np.eye(3)) / 2.0
        axis = M[:, int(np.argmax(np.diag(M)))]
        axis = axis / np.linalg.norm(axis)
        return th * axis
    return th / (2.0 * math.sin(th)) * w


# --------------------------------------------------------------------------------------
# validation


def _vec3(name: str, value: object, *, default_zero: bool = True) -> np.ndarray:
    if value is None and default_zero:
        return np.zeros(3)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidRequest(f"{name}: expected 3 numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise InvalidRequest(f"{name}: expected 3 numbers, got shape {arr.shape}")
    a, b, c = arr.tolist()
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        raise InvalidRequest(f"{name}: must be finite, got {arr.tolist()}")
    return arr


def validate_joints(config: RobotConfig, q: object, *, tolerance: float = 1e-9) -> np.ndarray:
    """Joint vector (3,) checked to be finite and inside the joint box, else InvalidRequest."""
    arr = _vec3("q", q, default_zero=False)
    lo, hi = config.joint_min, config.joint_max
    for i, v in enumerate(arr.tolist()):
        if v < lo - tolerance or v > hi + tolerance:
            raise InvalidRequest(
                f"q[{i}] = {math.degrees(v):.3f} deg is outside the joint box "
                f"[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg"
            )
        if v < lo or v > hi:
            arr[i] = min(max(v, lo), hi)
    return arr


# --------------------------------------------------------------------------------------
# reference equilibrium (cold-start seed)


@dataclass(frozen=True)
class _Seed:
    q: np.ndarray  # joints the seed is solved at (q = 0: arm angles = the offsets)
    x: np.ndarray
    Rc: np.ndarray
    chord: tuple[np.ndarray, np.ndarray] | None = None  # (J^-1, dr/dq) there, for the tangent predictor


def _straight_guess(config: RobotConfig, prob: _Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Straight rods along their base tangents; the matching platform clamps and unknowns."""
    tips = prob.base_pos + prob.lengths[:, None] * prob.base_R[:, :, 2]
    c0 = tips.mean(axis=0)
    att_pos0 = tips - c0
    att_R0 = prob.base_R.copy()
    x = np.zeros(N_UNKNOWNS)
    for i in range(3):
        # base force: carry a third of the platform load plus this rod's weight
        x[6 * i : 6 * i + 3] = prob.platform_force / 3.0 - prob.f * prob.lengths[i]
    x[18:21] = c0
    return x, np.eye(3), att_pos0, att_R0


def _interp_frames(R0: np.ndarray, R1: np.ndarray, lam: float) -> np.ndarray:
    out = np.empty_like(R0)
    for i in range(3):
        w = _so3_log(R0[i].T @ R1[i])
        out[i] = R0[i] @ kernel.so3_exp(lam * w)
    return out


@lru_cache(maxsize=16)
def _reference_seed(config: RobotConfig, options: SolverOptions) -> _Seed:
    """Unloaded equilibrium at q = 0 by homotopy from straight rods (cached per config)."""
    q0 = np.zeros(3)
    zero = np.zeros(3)
    geo = clamp_geometry(config)
    prob = _problem(config, q0, zero, zero)
    x, Rc, att_pos0, att_R0 = _straight_guess(config, prob)
    w_res, s_unk = _residual_scale(config), _unknown_scale(config)
    work = _Work.new(options.n_steps)
    lam, step = 0.0, 0.125
    chord = None
    while lam < 1.0:
        target = min(1.0, lam + step)
        att_pos = (1 - target) * att_pos0 + target * geo.att_pos
        att_R = _interp_frames(att_R0, np.asarray(geo.att_R), target)
        p = _problem(config, q0, zero, zero, att_pos, att_R)
        nr = _newton(p, x, Rc, w_res, s_unk, options.tol, options.max_iter, work, chord)
        if nr.ok:
            x, Rc, lam, chord = nr.x, nr.Rc, target, (nr.Jinv, nr.Jq)
            step = min(step * 1.5, 0.25)
        else:
            step *= 0.5
            chord = None
            if step < 1e-4:
                raise NotConverged("could not build the reference equilibrium at q = 0")
    x.flags.writeable = False
    Rc.flags.writeable = False
    return _Seed(q=q0, x=x, Rc=Rc)


SEED_LEVELS = 3
"""Unloaded seeds per joint across the joint box (3: its ends and middle, 27 in all)."""


def _seed_node(config: RobotConfig, q: np.ndarray) -> tuple[int, int, int]:
    """The lattice node nearest to ``q``."""
    span = config.joint_max - config.joint_min
    k = np.rint((np.asarray(q) - config.joint_min) / span * (SEED_LEVELS - 1))
    return tuple(int(v) for v in np.clip(k, 0, SEED_LEVELS - 1))  # type: ignore[return-value]


@lru_cache(maxsize=16 * SEED_LEVELS**3)
def _lattice_seed(config: RobotConfig, options: SolverOptions, node: tuple[int, int, int]) -> _Seed:
    """The unloaded equilibrium at a node of the seed lattice (cached per configuration).

    Built lazily by continuation from a fixed parent (the node with its largest index
    lowered by one; the parent of the origin node is the reference at q = 0), so a seed,
    and every cold solve that starts from it, is the same whichever solves ran before and
    in whichever process: cold results depend on (config, q, load) alone.
    """
    span = config.joint_max - config.joint_min
    q = config.joint_min + span * np.asarray(node, dtype=float) / (SEED_LEVELS - 1)
    if max(node) == 0:
        parent = _reference_seed(config, options)
    else:
        j = int(np.argmax(node))
        up = list(node)
        up[j] -= 1
        parent = _lattice_seed(config, options, tuple(up))  # type: ignore[arg-type]
    if np.allclose(parent.q, q, atol=0.0, rtol=0.0) and parent.chord is not None:
        return parent
    work = _Work.new(options.n_steps)
    zero = np.zeros(3)
    nr = _continue(config, options, (parent.q, zero, zero), (q, zero, zero), np.array(parent.x), np.array(parent.Rc),
                   work, parent.chord)
    if not nr.ok:
        raise NotConverged(f"could not build the seed equilibrium at q = {np.degrees(q).round(2).tolist()} deg")
    arrays = (q, nr.x, nr.Rc, nr.Jinv, nr.Jq)
    for a in arrays:
        a.flags.writeable = False
    return _Seed(q=q, x=nr.x, Rc=nr.Rc, chord=(nr.Jinv, nr.Jq))


# --------------------------------------------------------------------------------------
# public solve


def solve(
    config: RobotConfig,
    q: object,
    force: object = None,
    moment: object = None,
    *,
    initial: Equilibrium | None = None,
    options: SolverOptions | None = None,
) -> Equilibrium:
    """Equilibrium of the TriRod at joints ``q`` [rad] under an external force [N] and
    moment [N m] at the platform centre.

    ``initial``: a previous equilibrium (same discretization) to warm start from: a
    first-order predictor from its Jacobian, then quasi-Newton. When that fails, a
    continuation from it is tried. An equilibrium of another configuration serves as the
    first guess of a damped Newton solve. Without it, a cold start continues from the
    cached reference equilibrium.
    Raises :class:`InvalidRequest` for invalid input before any iteration; returns an
    equilibrium with ``converged=False`` and a reason when the solve fails.
    """
    t0 = time.perf_counter()
    options = options or DEFAULT_OPTIONS
    q_arr = validate_joints(config, q)
    F = _vec3("force", force)
    M = _vec3("moment", moment)
    if initial is not None and not isinstance(initial, Equilibrium):
        raise InvalidRequest("initial: expected an Equilibrium or None")
    w_res, s_unk = _residual_scale(config), _unknown_scale(config)
    work = _Work.new(options.n_steps)
    usable = initial is not None and initial.converged and initial.options.n_steps == options.n_steps
    iterations = 0
    if usable and initial is not None and initial.config is not config and initial.config != config:
        # another configuration (e.g. a calibration changing the stiffness): its state is
        # still a good guess for damped Newton; else fall through to a cold start
        prob = _problem(config, q_arr, F, M)
        nr = _newton(prob, np.array(initial.x), np.array(initial.R_world_platform), w_res, s_unk,
                     options.tol, options.max_iter, work)
        iterations += nr.iterations
        if nr.ok:
            return _package(config, options, q_arr, F, M, nr, iterations, "converged", "", work, t0)
        usable = False
    if usable:
        assert initial is not None
        J0, Jq0 = initial.chord_jacobian_inverse, initial.chord_jacobian_q
        nr = _warm(config, options, q_arr, F, M, initial, work)
        iterations += nr.iterations
        if nr.ok:
            return _package(config, options, q_arr, F, M, nr, iterations, "converged", "", work, t0)
        start = (initial.q, initial.force, initial.moment)
        start_x, start_R, chord = np.array(initial.x), np.array(initial.R_world_platform), (J0, Jq0)
    else:
        try:
            seed = _lattice_seed(config, options, _seed_node(config, q_arr))
        except NotConverged:
            seed = _reference_seed(config, options)
        start = (seed.q, np.zeros(3), np.zeros(3))
        start_x, start_R, chord = np.array(seed.x), np.array(seed.Rc), seed.chord
    nr = _continue(config, options, start, (q_arr, F, M), start_x, start_R, work, chord)
    iterations += nr.iterations
    status = "converged" if nr.ok else "continuation_failed"
    msg = "" if nr.ok else (
        f"no equilibrium found from q = {np.degrees(start[0]).round(2).tolist()} deg to "
        f"q = {np.degrees(q_arr).round(2).tolist()} deg with force {F.tolist()} N and moment "
        f"{M.tolist()} N m ({nr.why})"
    )
    return _package(config, options, q_arr, F, M, nr, iterations, status, msg, work, t0)


def _warm(
    config: RobotConfig, options: SolverOptions, q: np.ndarray, F: np.ndarray, M: np.ndarray,
    initial: Equilibrium, work: _Work,
) -> _NewtonResult:
    """Warm start from ``initial``: predictor and quasi-Newton in one compiled call
    (:func:`kernel.warm_solve`); if that stalls, damped Newton from where it stopped."""
    c = _constants(config)
    theta = config.joint_direction * q + c.joint_offsets
    x = np.array(initial.x)
    Rc = np.array(initial.R_world_platform)
    Jinv = np.array(initial.chord_jacobian_inverse)  # updated in place by Broyden steps
    Jq = initial.chord_jacobian_q
    B, R, dB, dR = np.empty((3, 3)), np.empty((3, 3, 3)), np.empty((3, 3)), np.empty((3, 3, 3))
    platform_force = F + c.weight
    status, its, res = kernel.warm_solve(
        theta, q - initial.q, F - initial.force, M - initial.moment, x, Rc, Jinv, Jq, c.w_res, options.tol,
        min(options.max_iter, 12),
        c.e_r, c.e_t, c.A, config.base_clamp_angle, config.arm_length, c.base_offsets, config.joint_direction,
        B, R, dB, dR, c.att_pos, c.att_R, c.lengths, c.kse_inv, c.kbt_inv, c.f, platform_force, M,
        work.Y, work.TT_none, work.r, work.J, work.Jq,
    )
    if status == 0:
        return _NewtonResult(True, x, Rc, float(res), int(its), "converged", Jinv, Jq)
    prob = _Problem(B, R, dB, dR, c.att_pos, c.att_R, c.lengths, c.kse_inv, c.kbt_inv, c.f, platform_force, M)
    nr = _newton(prob, x, Rc, c.w_res, c.s_unk, options.tol, max(1, options.max_iter - int(its)), work)
    nr.iterations += int(its)
    return nr


def _continue(
    config: RobotConfig,
    options: SolverOptions,
    start: tuple[np.ndarray, np.ndarray, np.ndarray],
    goal: tuple[np.ndarray, np.ndarray, np.ndarray],
    x: np.ndarray,
    Rc: np.ndarray,
    work: _Work,
    chord: tuple[np.ndarray, np.ndarray] | None,
) -> _NewtonResult:
    """Follow the straight path from ``start`` to ``goal`` in (q, force, moment) with
    adaptive steps and a tangent (else secant) predictor. The result's state is the last
    one reached."""
    w_res, s_unk = _residual_scale(config), _unknown_scale(config)
    EI, L = config.bending_stiffness, config.rod_length
    q0, F0, M0 = (np.asarray(v, dtype=float) for v in start)
    q1, F1, M1 = goal
    dq = float(np.max(np.abs(q1 - q0)))
    dload = max(float(np.max(np.abs(F1 - F0))) * L**2 / EI, float(np.max(np.abs(M1 - M0))) * L / EI)
    n_min = max(1, math.ceil(dq / options.max_joint_step), math.ceil(dload / options.max_load_step))
    if n_min > options.max_continuation_steps:
        # steps are at most 1 / n_min long: the path cannot be finished, so say so at once
        # (a load ramp's large step past a fold would otherwise spend all its steps first)
        return _NewtonResult(False, x, Rc, math.inf, 0,
                             f"continuation reached 0% of the path: it needs at least {n_min} steps, more than "
                             f"the {options.max_continuation_steps} allowed", np.eye(N_UNKNOWNS), np.zeros((N_UNKNOWNS, 3)))
    max_step = 1.0 / n_min
    step = max_step
    lam, lam_prev = 0.0, 0.0
    x_prev: np.ndarray | None = None
    total_its = 0
    last = _NewtonResult(False, x, Rc, math.inf, 0, "not started", np.eye(N_UNKNOWNS), np.zeros((N_UNKNOWNS, 3)))
    for _ in range(options.max_continuation_steps):
        if lam >= 1.0:
            break
        target = min(1.0, lam + step)
        prob = _problem(config, q0 + target * (q1 - q0), F0 + target * (F1 - F0), M0 + target * (M1 - M0))
        guess, R_guess = x, Rc
        if chord is not None:
            # tangent predictor: dx/dlam = -J^-1 dr/dlam, dr/dlam = Jq dq - (dF, dM)
            dr = chord[1] @ (q1 - q0)
            dr[18:21] -= F1 - F0
            dr[21:24] -= M1 - M0
            guess, R_guess = _apply_step(x, Rc, -(target - lam) * (chord[0] @ dr))
        elif x_prev is not None and lam > lam_prev:
            guess = x + (x - x_prev) * ((target - lam) / (lam - lam_prev))
            guess[21:24] = 0.0
        nr = _newton(prob, guess, R_guess, w_res, s_unk, options.tol, 12, work, chord)
        total_its += nr.iterations
        if nr.ok:
            x_prev, lam_prev = x, lam
            x, Rc, lam, chord = nr.x, nr.Rc, target, (nr.Jinv, nr.Jq)
            last = nr
            step = min(step * (1.6 if nr.iterations <= 4 else 1.0), max_step)
        else:
            last = nr
            step *= 0.4
            x_prev, chord = None, None
            if step < 1e-5:
                break
    if lam >= 1.0:
        last.iterations = total_its
        return last
    why = (
        f"continuation reached {lam:.1%} of the path"
        + (f"; the last step failed: {last.why}" if not last.ok else f" within {options.max_continuation_steps} steps")
    )
    return _NewtonResult(False, x, Rc, math.inf, total_its, why, last.Jinv, last.Jq)


def _package(
    config: RobotConfig,
    options: SolverOptions,
    q: np.ndarray,
    F: np.ndarray,
    M: np.ndarray,
    nr: _NewtonResult,
    iterations: int,
    status: str,
    message: str,
    work: _Work,
    t0: float,
) -> Equilibrium:
    converged = status == "converged"
    x, Rc, res = nr.x, nr.Rc, nr.residual
    if not converged:
        # make the arrays describe the returned state at the requested q and load
        _assemble(_problem(config, q, F, M), x, Rc, work, jacobian=False)
        res = float(np.linalg.norm(_residual_scale(config) * work.r))
    Y = work.Y
    N = Y.shape[1] - 1
    c = _constants(config)
    arc = _arc_lengths(config, N)
    stress = np.empty((3, N + 1))
    torques = np.empty(3)
    imax = int(kernel.outputs_max(Y, c.A, c.e_t, c.kbt_inv[0], config.youngs_modulus, config.rod_diameter / 2.0,
                                  stress, torques))
    rod, node = divmod(imax, N + 1)
    n0 = Y[:, 0, 12:15]
    m0 = Y[:, 0, 15:18]
    Y.flags.writeable = False
    return Equilibrium(
        converged=converged,
        status=status,
        message=message,
        residual=res,
        iterations=iterations,
        solve_time_s=time.perf_counter() - t0,
        config=config,
        options=options,
        q=_freeze(q),
        force=_freeze(F),
        moment=_freeze(M),
        platform_position=_ro(x[18:21]),
        R_world_platform=_ro(Rc),
        arc_length=arc,
        rod_points=Y[:, :, 0:3],
        rod_frames=Y[:, :, 3:12].reshape(3, N + 1, 3, 3),
        rod_forces=Y[:, :, 12:15],
        rod_moments=Y[:, :, 15:18],
        rod_stress=_freeze(stress),
        max_bending_stress=float(stress.flat[imax]),
        max_stress_location=(rod, float(arc[rod, node])),
        servo_torques=_freeze(torques),
        base_wrenches=_ro(np.concatenate([n0, m0], axis=1)),
        x=_ro(x),
        chord_jacobian_inverse=_freeze(nr.Jinv),
        chord_jacobian_q=nr.Jq if not nr.Jq.flags.writeable else _ro(nr.Jq),
    )
