"""Inverse kinematics of the TriRod: joints that put the platform centre at a target point.

The equilibrium's shooting problem with the joints as three more unknowns and the target
as three more residuals (:mod:`model.mechanics._ik_system`), solved by Newton on the exact
27 x 27 Jacobian, under the given external force and moment. Its solution is a converged
equilibrium at the returned joints: a forward :func:`~model.mechanics.solver.solve` there
reproduces the target to the solver's tolerance.

- *Warm* (``initial=`` the previous :class:`IKResult` or an :class:`Equilibrium`): Broyden
  iterations from the previous inverse Jacobian (the augmented inverse is formed from a
  forward equilibrium's by the Schur complement), then damped Newton.
- *Cold*: a table of the unloaded workspace (q -> p on a joint grid, with each node's
  equilibrium and inverse Jacobian; built once per configuration) gives the nodes nearest
  the target; from each, a continuation in (target, load) with a tangent predictor.
- A target the joint box cannot reach, or only outside the safe region, gets the nearest
  safe point: a bounded least squares in q over the joint box (``scipy.optimize.least_squares``
  on forward solves, with the exact dp/dq), then, if that point is unsafe, SLSQP with the
  stress limit as a constraint. The result says so (``reachable`` False, ``status``,
  ``message``, ``position_error`` the distance to the target).
- ``IKOptions(search_solutions=True)`` starts from seeds spread over the joint box and
  reports every distinct solution in ``solutions``. For the default robot the map q -> p is
  injective over the 0..90 deg box as far as this search sees (one solution everywhere).

The safety rule is the model's (design.md section 4): converged, max bending stress below
``config.safe_stress``, elastically stable; :func:`_safety` is the one place this module
applies it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.optimize import least_squares, minimize

from ..errors import InvalidRequest
from ._ik_system import AugProblem, AugResult, AugSolver, augmented_inverse
from ._shooting import _NewtonResult, _Work
from .config import RobotConfig
from .sensitivity import linearize
from .solver import read_only as _ro, DEFAULT_OPTIONS, Equilibrium, SolverOptions, _package, _vec3, solve
from .safety import assess_safety

_Q_BOX_TOL = 1e-9
"""Joints within this distance of the box [rad] are clipped onto it (as the forward solve does)."""


@dataclass(frozen=True)
class IKOptions:
    """Settings of the inverse-kinematics solve."""

    solver: SolverOptions = DEFAULT_OPTIONS
    """Discretization and tolerance (the scaled residual tolerance applies to all 27 rows)."""
    max_iter: int = 30
    """Newton iterations per attempt (per continuation step)."""
    position_tol: float = 1e-6
    """The target counts as reached when the platform centre is within this distance [m]. Inside
    the workspace Newton puts it within ~1e-13 m; the tolerance matters only for targets on the
    joint box's boundary (the nearest point of the box then is the answer)."""
    table_points: int = 7
    """Joint grid points per axis of the cold-start table of the workspace."""
    cold_seeds: int = 3
    """Table nodes (nearest to the target first) tried before the bounded least squares."""
    check_safety: bool = True
    """Apply the safety rule (stress and stability) to the solution (about 0.7 ms)."""
    check_stability: bool = True
    """With ``check_safety``, assess the stability too (most of its cost; False: convergence and
    stress only, for a step near one whose stability was just assessed)."""
    search_solutions: bool = False
    """Also start from seeds spread over the joint box and report every distinct solution."""
    distinct_q: float = 1e-6
    """Two solutions are distinct when their joints differ by more than this [rad]."""

    def __post_init__(self) -> None:
        if not isinstance(self.solver, SolverOptions):
            raise InvalidRequest("solver: expected SolverOptions")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise InvalidRequest(f"max_iter: must be a positive integer, got {self.max_iter!r}")
        if not (self.position_tol > 0 and math.isfinite(self.position_tol)):
            raise InvalidRequest(f"position_tol: must be a positive number, got {self.position_tol!r}")
        if not (isinstance(self.table_points, int) and 2 <= self.table_points <= 25):
            raise InvalidRequest(f"table_points: expected an integer in [2, 25], got {self.table_points!r}")
        if not (isinstance(self.cold_seeds, int) and self.cold_seeds >= 1):
            raise InvalidRequest(f"cold_seeds: must be a positive integer, got {self.cold_seeds!r}")


DEFAULT_IK_OPTIONS = IKOptions()

STATUS_MESSAGES = {
    "reached": "target reached",
    "outside_workspace": "the target is outside the workspace of the joint box: the nearest safe point is returned",
    "outside_safe_region": "the target is reachable only outside the safe region: the nearest safe point is returned",
    "failed": "no safe equilibrium was found near the target",
}
"""One table of outcomes: ``IKResult.status`` is a key, ``message`` starts with its text."""


@dataclass(frozen=True)
class IKSolution:
    """One solution of the inverse kinematics (several may exist)."""

    q: np.ndarray
    """Joint angles (3,) [rad]."""
    platform_position: np.ndarray
    """Platform centre (3,) [m] of the equilibrium at q."""
    position_error: float
    """Distance from the platform centre to the target [m]."""
    max_bending_stress: float
    """[Pa]."""
    safe: bool
    safety: str
    """'safe' or the reason it is not."""


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of :func:`solve_ik` (SI units, world frame)."""

    success: bool
    """A converged, safe equilibrium is returned (the target itself or the nearest safe point)."""
    status: str
    """A key of :data:`STATUS_MESSAGES`: 'reached', 'outside_workspace', 'outside_safe_region', 'failed'."""
    message: str
    reachable: bool
    """The target itself is reached (within ``IKOptions.position_tol``) at a safe equilibrium."""
    target: np.ndarray
    """The requested platform centre (3,) [m]."""
    q: np.ndarray
    """Joint angles (3,) [rad] to command (nan when ``status`` is 'failed' and nothing converged)."""
    equilibrium: Equilibrium | None
    """The equilibrium at q under the load (None if none converged)."""
    platform_position: np.ndarray
    """Platform centre (3,) [m] at q."""
    position_error: float
    """Distance from the platform centre to the target [m]: ~1e-13 when reached, else how far the
    nearest safe point is."""
    safe: bool
    """The equilibrium satisfies the safety rule."""
    safety: str
    """'safe' or the reason it is not ('not checked' with ``check_safety=False``)."""
    iterations: int
    """Newton iterations of the augmented system (least-squares iterations added when used)."""
    solve_time_s: float
    solutions: tuple[IKSolution, ...]
    """Every distinct solution found at the target, safe or not (``IKSolution.safe``); the returned
    one first when reached. Empty when the target is outside the workspace; with the nearest safe
    point returned, the unsafe solutions at the target."""
    force: np.ndarray
    moment: np.ndarray
    jacobian_inverse: np.ndarray | None = field(default=None, repr=False)
    """Inverse of the 27 x 27 Jacobian near the solution (the next warm start's chord)."""

    @property
    def q_deg(self) -> np.ndarray:
        return np.degrees(self.q)


# --------------------------------------------------------------------------------------
# the safety rule


def _safety(eq: Equilibrium, stability: bool = True) -> tuple[bool, str]:
    """The model's safety rule (:func:`model.mechanics.safety.assess_safety`) as (safe, reason);
    ``stability`` False: convergence and stress only."""
    verdict = assess_safety(eq, check_stability=stability)
    return verdict.safe, verdict.reason or "safe"


# --------------------------------------------------------------------------------------
# cold-start table of the workspace


@dataclass(frozen=True, eq=False)
class WorkspaceTable:
    """Unloaded equilibria on a joint grid: q -> platform centre, with each node's state."""

    q: np.ndarray  # (n, 3) [rad]
    p: np.ndarray  # (n, 3) [m]
    x: np.ndarray  # (n, 24)
    Rc: np.ndarray  # (n, 3, 3)
    Hinv: np.ndarray  # (n, 27, 27) inverse augmented Jacobians
    Jinv: np.ndarray  # (n, 24, 24)
    Jq: np.ndarray  # (n, 24, 3)
    det_dpdq: np.ndarray  # (n,) det(dp/dq) [m^3/rad^3]
    build_time_s: float

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box of the unloaded workspace's grid points (lo, hi) [m]."""
        return self.p.min(axis=0), self.p.max(axis=0)


def workspace_table(config: RobotConfig, options: SolverOptions = DEFAULT_OPTIONS, points: int = 7) -> WorkspaceTable:
    """The cold-start table (cached per configuration, options and grid size).

    Built by warm forward solves along a serpentine through the grid, one exact linearization
    per node; about 0.3 s for 7 x 7 x 7 points.
    """
    return _workspace_table(config, options, int(points))


@lru_cache(maxsize=8)
def _workspace_table(config: RobotConfig, options: SolverOptions, points: int) -> WorkspaceTable:
    t0 = time.perf_counter()
    g = np.linspace(config.joint_min, config.joint_max, points)
    nodes = []
    for i, a in enumerate(g):
        gj = g if i % 2 == 0 else g[::-1]
        for j, b in enumerate(gj):
            gk = g if (i * points + j) % 2 == 0 else g[::-1]
            for c in gk:
                nodes.append((a, b, c))
    qs, ps, xs, Rs, Hs, Js, Jqs, dets = [], [], [], [], [], [], [], []
    prev = None
    for q in nodes:
        eq = solve(config, q, initial=prev, options=options)
        if not eq.converged:
            eq = solve(config, q, options=options)
        if not eq.converged:
            continue
        prev = eq
        lin = linearize(eq)
        Ji = np.linalg.inv(lin.J)
        H = augmented_inverse(Ji, lin.Jq)
        if H is None:
            continue
        dpdq = -(Ji @ lin.Jq)[18:21]
        qs.append(eq.q)
        ps.append(eq.platform_position)
        xs.append(eq.x)
        Rs.append(eq.R_world_platform)
        Hs.append(H)
        Js.append(Ji)
        Jqs.append(np.array(lin.Jq))
        dets.append(float(np.linalg.det(dpdq)))
    arrays = [np.array(a) for a in (qs, ps, xs, Rs, Hs, Js, Jqs, dets)]
    for a in arrays:
        a.flags.writeable = False
    return WorkspaceTable(*arrays, build_time_s=time.perf_counter() - t0)


def workspace_box(config: RobotConfig, options: SolverOptions = DEFAULT_OPTIONS) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding box (lo, hi) [m] of the unloaded workspace's grid points (a
    default target box for Cartesian jogging; the workspace itself is not a box)."""
    return workspace_table(config, options).bounds


# --------------------------------------------------------------------------------------
# the solve


class _Run:
    """Scratch of one :func:`solve_ik` call."""

    def __init__(self, config: RobotConfig, target, F, M, options: IKOptions):
        self.config = config
        self.target = target
        self.F, self.M = F, M
        self.options = options
        self.prob = AugProblem(config, F, M, target)
        self.solver = AugSolver(self.prob, options.solver.n_steps, options.solver.tol)
        self.lo, self.hi = config.joint_min, config.joint_max
        margin = 0.2
        self.q_limits = (self.lo - margin, self.hi + margin)
        self.iterations = 0
        self.t0 = time.perf_counter()

    def in_box(self, q: np.ndarray) -> bool:
        return bool(np.all(q >= self.lo - _Q_BOX_TOL) and np.all(q <= self.hi + _Q_BOX_TOL))

    def newton(self, x, Rc, q, chord=None) -> AugResult:
        self.prob.set_load(self.F, self.M)
        self.prob.target[:] = self.target
        nr = self.solver.solve(x, Rc, q, self.options.max_iter, chord, self.q_limits)
        self.iterations += nr.iterations
        return nr

    def from_node(self, table: WorkspaceTable, k: int) -> AugResult:
        """Continuation from table node k (unloaded, its own position as target) to the goal."""
        p0 = table.p[k]
        z_x, z_R, z_q = np.array(table.x[k]), np.array(table.Rc[k]), np.array(table.q[k])
        chord = (table.Hinv[k], table.Jinv[k], table.Jq[k])
        lam, step = 0.0, 1.0
        last: AugResult | None = None
        while lam < 1.0:
            t = min(1.0, lam + step)
            self.prob.set_load(t * self.F, t * self.M)
            self.prob.target[:] = p0 + t * (self.target - p0)
            nr = self.solver.solve(z_x, z_R, z_q, self.options.max_iter if t >= 1.0 else 12, chord, self.q_limits)
            self.iterations += nr.iterations
            last = nr
            if nr.ok:
                lam = t
                z_x, z_R, z_q = nr.x, nr.Rc, nr.q
                chord = (nr.Jinv_aug, nr.Jinv, nr.Jq)
            else:
                if nr.why == "left the joint box":
                    break
                step *= 0.5
                if step < 1.0 / 64:
                    break
        assert last is not None
        self.prob.set_load(self.F, self.M)
        self.prob.target[:] = self.target
        return last

    def package(self, nr: AugResult) -> Equilibrium:
        """The equilibrium of a converged augmented state (the forward solver's own type)."""
        q = np.clip(nr.q, self.lo, self.hi)
        fnr = _NewtonResult(True, nr.x, nr.Rc, nr.residual_equilibrium, nr.iterations, "converged", nr.Jinv, nr.Jq)
        eq = _package(self.config, self.options.solver, q, self.F, self.M, fnr, nr.iterations, "converged", "",
                      self.solver.work, self.t0)
        self.solver.work = _Work.new(self.options.solver.n_steps)  # the equilibrium keeps views of the old one
        return eq


def _validate(config: RobotConfig, target, force, moment, initial, options) -> tuple:
    if not isinstance(config, RobotConfig):
        raise InvalidRequest("config: expected a RobotConfig")
    p = _vec3("target", target, default_zero=False)
    F = _vec3("force", force)
    M = _vec3("moment", moment)
    if options is None:
        options = DEFAULT_IK_OPTIONS
    if not isinstance(options, IKOptions):
        raise InvalidRequest("options: expected IKOptions or None")
    if initial is not None and not isinstance(initial, (IKResult, Equilibrium)):
        raise InvalidRequest("initial: expected an IKResult, an Equilibrium or None")
    return p, F, M, options


def _warm_state(initial, config: RobotConfig, options: IKOptions):
    """(x, Rc, q, chord) from a previous IK result or equilibrium, or None if unusable."""
    eq = initial.equilibrium if isinstance(initial, IKResult) else initial
    if eq is None or not eq.converged or eq.config != config or eq.options.n_steps != options.solver.n_steps:
        return None
    Ji, Jq = np.asarray(eq.chord_jacobian_inverse), np.asarray(eq.chord_jacobian_q)
    H = initial.jacobian_inverse if isinstance(initial, IKResult) else None
    if H is None:
        H = augmented_inverse(Ji, Jq)
        if H is None:
            return None
    return np.array(eq.x), np.array(eq.R_world_platform), np.array(eq.q), (H, Ji, Jq)


def solve_ik(
    config: RobotConfig,
    target: object,
    force: object = None,
    moment: object = None,
    *,
    initial: IKResult | Equilibrium | None = None,
    options: IKOptions | None = None,
) -> IKResult:
    """Joints q [rad] that put the platform centre at ``target`` [m] (world frame) under an
    external ``force`` [N] and ``moment`` [N m] at the platform centre.

    ``initial``: the previous result along a path, or an equilibrium near the target (warm
    start); without it, a cold start from the workspace table. Raises :class:`InvalidRequest`
    for invalid input before any iteration; every other outcome is in the result (see
    :data:`STATUS_MESSAGES`).
    """
    t0 = time.perf_counter()
    p, F, M, options = _validate(config, target, force, moment, initial, options)
    run = _Run(config, p, F, M, options)
    found: list[tuple[Equilibrium, AugResult]] = []  # converged, in the box, at the target

    def accept(nr: AugResult) -> bool:
        if nr.ok and run.in_box(nr.q):
            found.append((run.package(nr), nr))
            return True
        return False

    warm = _warm_state(initial, config, options) if initial is not None else None
    done = False
    if warm is not None:
        done = accept(run.newton(*warm))
    table = None
    if not done:
        table = workspace_table(config, options.solver, options.table_points)
        order = np.argsort(np.linalg.norm(table.p - p, axis=1))
        for k in order[: options.cold_seeds]:
            if accept(run.from_node(table, int(k))):
                done = True
                break
    if options.search_solutions:
        table = table or workspace_table(config, options.solver, options.table_points)
        for k in _spread_seeds(table, p):
            accept(run.from_node(table, int(k)))
    solutions: list[IKSolution] = []
    chosen: tuple[Equilibrium, AugResult] | None = None
    unsafe_reason = ""
    for eq, nr in found:
        if any(np.max(np.abs(eq.q - s.q)) <= options.distinct_q for s in solutions):
            continue
        safe, why = _safety(eq, options.check_stability) if options.check_safety else (True, "not checked")
        err = float(np.linalg.norm(eq.platform_position - p))
        solutions.append(IKSolution(_ro(eq.q), _ro(eq.platform_position), err, eq.max_bending_stress, safe, why))
        if not safe:
            unsafe_reason = unsafe_reason or why
        elif chosen is None:
            chosen = (eq, nr)
    if chosen is not None:
        eq, nr = chosen
        solutions.sort(key=lambda s: not np.array_equal(s.q, eq.q))  # the returned one first
        return _result(run, "reached", "", eq, "safe" if options.check_safety else "not checked", nr.Jinv_aug,
                       tuple(solutions), t0)
    # nothing safe at the target: the nearest safe point in the joint box
    return _nearest_safe(run, table or workspace_table(config, options.solver, options.table_points),
                         unsafe_reason, tuple(solutions), t0)


def _spread_seeds(table: WorkspaceTable, p: np.ndarray) -> list[int]:
    """Table nodes spread over the joint box: in each octant of the box the node nearest the
    target in position, and the box's corners."""
    q = table.q
    mid = 0.5 * (q.min(axis=0) + q.max(axis=0))
    d = np.linalg.norm(table.p - p, axis=1)
    out = []
    octant = (q > mid) @ np.array([1, 2, 4])
    for o in range(8):
        idx = np.flatnonzero(octant == o)
        if idx.size:
            out.append(int(idx[np.argmin(d[idx])]))
    lo, hi = q.min(axis=0), q.max(axis=0)
    corner = np.all(np.isclose(q, lo) | np.isclose(q, hi), axis=1)
    out.extend(int(k) for k in np.flatnonzero(corner))
    return list(dict.fromkeys(out))


def _result(run: _Run, status: str, detail: str, eq: Equilibrium | None, safety: str, H, solutions, t0) -> IKResult:
    p = run.target
    msg = STATUS_MESSAGES[status] + (f" ({detail})" if detail else "")
    if eq is None:
        nan3 = _ro(np.full(3, np.nan))
        return IKResult(False, status, msg, False, _ro(p), nan3, None, nan3, math.inf, False, safety,
                        run.iterations, time.perf_counter() - t0, (), _ro(run.F), _ro(run.M), None)
    err = float(np.linalg.norm(eq.platform_position - p))
    safe = safety in ("safe", "not checked")
    reached = status == "reached"
    return IKResult(
        success=safe, status=status, message=msg, reachable=reached and safe, target=_ro(p), q=eq.q,
        equilibrium=eq, platform_position=eq.platform_position, position_error=err, safe=safe, safety=safety,
        iterations=run.iterations, solve_time_s=time.perf_counter() - t0, solutions=tuple(solutions),
        force=_ro(run.F), moment=_ro(run.M), jacobian_inverse=None if H is None else _ro(H),
    )


# --------------------------------------------------------------------------------------
# nearest safe point


class _Forward:
    """Forward solves at the load of a run, warm-chained and memoised by q (for scipy)."""

    def __init__(self, run: _Run, start: Equilibrium | None):
        self.run = run
        self.last = start
        self.cache: dict[bytes, Equilibrium] = {}
        self.solves = 0

    def eq(self, q: np.ndarray) -> Equilibrium:
        q = np.clip(np.asarray(q, dtype=float), self.run.lo, self.run.hi)
        key = q.tobytes()
        if key in self.cache:
            return self.cache[key]
        r = self.run
        eq = solve(r.config, q, r.F, r.M, initial=self.last, options=r.options.solver)
        if not eq.converged:
            eq = solve(r.config, q, r.F, r.M, options=r.options.solver)
        self.solves += 1
        if eq.converged:
            self.last = eq
        if len(self.cache) > 64:
            self.cache.clear()
        self.cache[key] = eq
        return eq

    def dpdq(self, q: np.ndarray) -> np.ndarray:
        eq = self.eq(q)
        lin = linearize(eq)
        return -np.linalg.solve(lin.J, lin.Jq)[18:21]


def _nearest_safe(run: _Run, table: WorkspaceTable, unsafe_reason: str, at_target: tuple[IKSolution, ...],
                  t0: float) -> IKResult:
    """``at_target``: the (unsafe) solutions found at the target, reported beside the nearest safe point."""
    cfg, p, L = run.config, run.target, run.config.rod_length
    lo, hi = np.full(3, run.lo), np.full(3, run.hi)
    k0 = int(np.argmin(np.linalg.norm(table.p - p, axis=1)))
    fw = _Forward(run, None)
    q0 = np.clip(table.q[k0], lo + 1e-9, hi - 1e-9)

    def fun(q):
        eq = fw.eq(q)
        if not eq.converged:
            return np.full(3, 1e3)
        return (np.asarray(eq.platform_position) - p) / L

    def jac(q):
        eq = fw.eq(q)
        if not eq.converged:
            return np.eye(3)
        return fw.dpdq(q) / L

    ls = least_squares(fun, q0, jac=jac, bounds=(lo, hi), method="trf", x_scale=np.full(3, 0.1),
                       xtol=1e-12, ftol=1e-14, gtol=1e-14, max_nfev=100)
    run.iterations += int(ls.nfev)
    q_star = np.clip(ls.x, lo, hi)
    eq = fw.eq(q_star)
    if not eq.converged:
        return _result(run, "failed", f"the least squares ended at an unsolved configuration: {eq.message}", None,
                       "not converged", None, (), t0)
    dist = float(np.linalg.norm(eq.platform_position - p))
    tol = run.options.position_tol
    if dist <= 1e-6:
        # the target is (nearly) in the workspace after all (the table's seeds missed it): polish
        warm = _warm_state(eq, cfg, run.options)
        nr = run.newton(np.array(eq.x), np.array(eq.R_world_platform), np.array(eq.q), None if warm is None else warm[3])
        if nr.ok and run.in_box(nr.q):
            eq_p = run.package(nr)
            safe, why = _safety(eq_p) if run.options.check_safety else (True, "not checked")
            if safe:
                sol = IKSolution(eq_p.q, eq_p.platform_position, float(np.linalg.norm(eq_p.platform_position - p)),
                                 eq_p.max_bending_stress, True, why)
                return _result(run, "reached", "", eq_p, why, nr.Jinv_aug, (sol,) + at_target, t0)
            unsafe_reason = unsafe_reason or why
            if not any(np.max(np.abs(eq_p.q - s.q)) <= run.options.distinct_q for s in at_target):
                at_target = at_target + (IKSolution(eq_p.q, eq_p.platform_position,
                                                    float(np.linalg.norm(eq_p.platform_position - p)),
                                                    eq_p.max_bending_stress, False, why),)
    safe, why = _safety(eq) if run.options.check_safety else (True, "not checked")
    if not safe:
        unsafe_reason = unsafe_reason or why
        eq = _constrained(run, fw, eq, table)
        if eq is None:
            return _result(run, "failed", unsafe_reason, None, unsafe_reason, None, (), t0)
        safe, why = True, "safe"
    dist = float(np.linalg.norm(eq.platform_position - p))
    if unsafe_reason:
        status = "outside_safe_region"
    elif dist <= tol:
        status = "reached"  # on the joint box's boundary, within the position tolerance
    else:
        status = "outside_workspace"
    detail = "" if status == "reached" else (
        f"{dist * 1e3:.3f} mm away" + (f"; at the target: {unsafe_reason}" if unsafe_reason else ""))
    sols = at_target
    if status == "reached":
        sols = (IKSolution(eq.q, eq.platform_position, dist, eq.max_bending_stress, safe, why),) + at_target
    warm = _warm_state(eq, cfg, run.options)
    return _result(run, status, detail, eq, why, None if warm is None else warm[3][0], sols, t0)


def _constrained(run: _Run, fw: _Forward, eq_bad: Equilibrium, table: WorkspaceTable) -> Equilibrium | None:
    """Nearest point of the safe region (stress limit as a constraint, SLSQP over the box),
    then, if the rule still fails there (stability), a retreat towards a safe anchor."""
    cfg, p, L = run.config, run.target, run.config.rod_length
    limit = cfg.safe_stress
    lo, hi = np.full(3, run.lo), np.full(3, run.hi)
    h = 1e-6

    def f(q):
        eq = fw.eq(q)
        return 0.5 * float(np.sum(((np.asarray(eq.platform_position) - p) / L) ** 2)) if eq.converged else 1e6

    def df(q):
        eq = fw.eq(q)
        if not eq.converged:
            return np.zeros(3)
        return fw.dpdq(q).T @ ((np.asarray(eq.platform_position) - p) / L**2)

    def g(q):
        eq = fw.eq(q)
        return 1.0 - eq.max_bending_stress / limit - 1e-3 if eq.converged else -1.0

    def dg(q):
        g0 = g(q)
        out = np.empty(3)
        for i in range(3):
            qi = np.array(q, dtype=float)
            qi[i] = qi[i] + h if qi[i] + h <= hi[i] else qi[i] - h
            out[i] = (g(qi) - g0) / (qi[i] - q[i])
        return out

    best: Equilibrium | None = None
    res = minimize(f, np.asarray(eq_bad.q), jac=df, method="SLSQP", bounds=list(zip(lo, hi)),
                   constraints=[{"type": "ineq", "fun": g, "jac": dg}], options={"maxiter": 60, "ftol": 1e-14})
    run.iterations += int(res.nit)
    cand = fw.eq(res.x)
    if cand.converged and _safety(cand)[0]:
        best = cand
    if best is not None:
        return best
    # retreat: from the unsafe optimum towards the nearest safe table node under the load
    anchors = np.argsort(np.linalg.norm(table.p - p, axis=1))
    anchor = None
    for k in anchors[:12]:
        e = fw.eq(table.q[k])
        if e.converged and _safety(e)[0]:
            anchor = e
            break
    if anchor is None:
        return None
    q_bad, q_good = np.asarray(cand.q if cand.converged else eq_bad.q), np.asarray(anchor.q)
    good = anchor
    a, b = 0.0, 1.0  # fraction from q_good towards q_bad: a safe, b unsafe
    for _ in range(20):
        m = 0.5 * (a + b)
        e = fw.eq(q_good + m * (q_bad - q_good))
        if e.converged and _safety(e)[0]:
            a, good = m, e
        else:
            b = m
    return good
