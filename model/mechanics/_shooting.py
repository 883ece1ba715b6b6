"""The shooting problem of the TriRod and its Newton solvers (used by :mod:`model.mechanics.solver`).

Unknowns x (24): per rod i, base force n_i(0) at 6i and moment m_i(0) at 6i+3 (world
frame); the platform centre at 18; a platform rotation increment at 21 (body frame, zero at
assembly; the current orientation Rc is carried beside x). Residuals (24): each rod's tip
meets its platform clamp in position and orientation; force and moment balance of the
platform. The compiled kernel (:mod:`model.mechanics._rod_kernel`) assembles them with the exact
Jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import _rod_kernel as kernel
from .config import RobotConfig
from .geometry import base_clamps, clamp_geometry

N_UNKNOWNS = 24


# --------------------------------------------------------------------------------------
# problem data and scaling


@dataclass(frozen=True)
class _Problem:
    """Everything the kernel needs for one (configuration, q, load)."""

    base_pos: np.ndarray
    base_R: np.ndarray
    dbase_pos: np.ndarray
    dbase_R: np.ndarray
    att_pos: np.ndarray
    att_R: np.ndarray
    lengths: np.ndarray
    kse_inv: np.ndarray
    kbt_inv: np.ndarray
    f: np.ndarray
    platform_force: np.ndarray
    moment: np.ndarray


def _material(config: RobotConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    A = config.area
    GA = config.shear_modulus * A * (6.0 / 7.0)  # circular-section shear coefficient
    EA = config.youngs_modulus * A
    EI = config.bending_stiffness
    GJ = config.torsion_stiffness
    kse_inv = np.array([1.0 / GA, 1.0 / GA, 1.0 / EA])
    kbt_inv = np.array([1.0 / EI, 1.0 / EI, 1.0 / GJ])
    f = config.weight_per_length * np.asarray(config.gravity, dtype=float)
    return kse_inv, kbt_inv, f


@dataclass(frozen=True, eq=False)
class _Constants:
    """The q- and load-independent data of one configuration, prepared once (cached)."""

    e_r: np.ndarray
    e_t: np.ndarray
    A: np.ndarray
    base_offsets: np.ndarray
    joint_offsets: np.ndarray
    att_pos: np.ndarray
    att_R: np.ndarray
    lengths: np.ndarray
    kse_inv: np.ndarray
    kbt_inv: np.ndarray
    f: np.ndarray
    weight: np.ndarray
    w_res: np.ndarray
    s_unk: np.ndarray


@lru_cache(maxsize=64)
def _constants(config: RobotConfig) -> _Constants:
    """The constants of ``config`` (one cache lookup per solve instead of several)."""
    geo = clamp_geometry(config)
    kse_inv, kbt_inv, f = _material(config)
    c = _Constants(
        e_r=np.ascontiguousarray(geo.e_r), e_t=np.ascontiguousarray(geo.e_t), A=np.ascontiguousarray(geo.A),
        base_offsets=np.ascontiguousarray(geo.base_offsets),
        joint_offsets=np.asarray(config.joint_offsets, dtype=float),
        att_pos=np.ascontiguousarray(geo.att_pos), att_R=np.ascontiguousarray(geo.att_R),
        lengths=np.ascontiguousarray(geo.lengths), kse_inv=kse_inv, kbt_inv=kbt_inv, f=f,
        weight=config.platform_mass * np.asarray(config.gravity, dtype=float),
        w_res=_residual_scale(config), s_unk=_unknown_scale(config),
    )
    for a in vars(c).values():
        a.flags.writeable = False
    return c


def _problem(
    config: RobotConfig,
    q: np.ndarray,
    force: np.ndarray,
    moment: np.ndarray,
    att_pos: np.ndarray | None = None,
    att_R: np.ndarray | None = None,
) -> _Problem:
    c = _constants(config)
    B, R, dB, dR = base_clamps(config, q)
    return _Problem(
        base_pos=B,
        base_R=R,
        dbase_pos=dB,
        dbase_R=dR,
        att_pos=c.att_pos if att_pos is None else np.ascontiguousarray(att_pos),
        att_R=c.att_R if att_R is None else np.ascontiguousarray(att_R),
        lengths=c.lengths,
        kse_inv=c.kse_inv,
        kbt_inv=c.kbt_inv,
        f=c.f,
        platform_force=force + c.weight,
        moment=moment,
    )


@lru_cache(maxsize=64)
def _residual_scale(config: RobotConfig) -> np.ndarray:
    """Row weights that make the residual dimensionless (positions / L, forces / (EI/L^2))."""
    L = config.rod_length
    EI = config.bending_stiffness
    w = np.empty(N_UNKNOWNS)
    for i in range(3):
        w[6 * i : 6 * i + 3] = 1.0 / L
        w[6 * i + 3 : 6 * i + 6] = 1.0
    w[18:21] = L**2 / EI
    w[21:24] = L / EI
    w.flags.writeable = False
    return w


@lru_cache(maxsize=64)
def _unknown_scale(config: RobotConfig) -> np.ndarray:
    """Typical size of each unknown, to bound Newton steps."""
    L = config.rod_length
    EI = config.bending_stiffness
    s = np.empty(N_UNKNOWNS)
    for i in range(3):
        s[6 * i : 6 * i + 3] = EI / L**2
        s[6 * i + 3 : 6 * i + 6] = EI / L
    s[18:21] = L
    s[21:24] = 1.0
    s.flags.writeable = False
    return s


# --------------------------------------------------------------------------------------
# Newton


@dataclass
class _Work:
    """Scratch arrays for one solve; the returned equilibrium keeps views of them."""

    Y: np.ndarray
    TT: np.ndarray
    TT_none: np.ndarray
    r: np.ndarray
    J: np.ndarray
    Jq: np.ndarray

    @classmethod
    def new(cls, n_steps: int) -> _Work:
        return cls(
            Y=np.empty((3, n_steps + 1, 18)),
            TT=np.empty((3, n_steps + 1, 18, 7)),
            TT_none=np.empty((3, n_steps + 1, 18, 0)),
            r=np.empty(N_UNKNOWNS),
            J=np.empty((N_UNKNOWNS, N_UNKNOWNS)),
            Jq=np.empty((N_UNKNOWNS, 3)),
        )


def _assemble(prob: _Problem, x: np.ndarray, Rc: np.ndarray, work: _Work, jacobian: bool = True) -> None:
    """Fill work.r (and work.J, work.Jq, work.TT when ``jacobian``) at (x, Rc)."""
    kernel.assemble(
        x,
        Rc,
        prob.base_pos,
        prob.base_R,
        prob.dbase_pos,
        prob.dbase_R,
        prob.att_pos,
        prob.att_R,
        prob.lengths,
        prob.kse_inv,
        prob.kbt_inv,
        prob.f,
        prob.platform_force,
        prob.moment,
        work.Y,
        work.TT if jacobian else work.TT_none,
        work.r,
        work.J,
        work.Jq,
    )


def _apply_step(x: np.ndarray, Rc: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x_new = x + dx
    x_new[21:24] = 0.0
    return x_new, Rc @ kernel.so3_exp(dx[21:24])


@dataclass
class _NewtonResult:
    ok: bool
    x: np.ndarray
    Rc: np.ndarray
    residual: float
    iterations: int
    why: str
    Jinv: np.ndarray  # inverse of the Jacobian last used (fresh or chord)
    Jq: np.ndarray


def _chord(
    prob: _Problem, x: np.ndarray, Rc: np.ndarray, Jinv: np.ndarray, w_res: np.ndarray, tol: float,
    max_iter: int, work: _Work,
) -> tuple[int, int, float]:
    """Compiled chord iterations in place on (x, Rc); see kernel.chord_iterations."""
    status, its, res = kernel.chord_iterations(
        x, Rc, Jinv, w_res, tol, max_iter,
        prob.base_pos, prob.base_R, prob.dbase_pos, prob.dbase_R, prob.att_pos, prob.att_R,
        prob.lengths, prob.kse_inv, prob.kbt_inv, prob.f, prob.platform_force, prob.moment,
        work.Y, work.TT_none, work.r, work.J, work.Jq,
    )
    return int(status), int(its), float(res)


def _fresh_jacobian(prob: _Problem, x: np.ndarray, Rc: np.ndarray, work: _Work) -> tuple[np.ndarray, np.ndarray] | None:
    """Inverse Jacobian and dr/dq at (x, Rc), or None if the Jacobian is singular."""
    _assemble(prob, x, Rc, work, jacobian=True)
    try:
        Jinv = np.linalg.inv(work.J)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(Jinv)):
        return None
    return Jinv, work.Jq.copy()


def _newton(
    prob: _Problem,
    x: np.ndarray,
    Rc: np.ndarray,
    w_res: np.ndarray,
    s_unk: np.ndarray,
    tol: float,
    max_iter: int,
    work: _Work,
    chord: tuple[np.ndarray, np.ndarray] | None = None,
) -> _NewtonResult:
    """Chord Newton on a nearby Jacobian while it contracts well, then damped Newton.

    Damped Newton refreshes the Jacobian whenever the residual stops falling fast and
    backtracks on the scaled residual norm. On return work.Y holds the states at the
    returned point.
    """
    x = np.array(x, dtype=float)
    Rc = np.array(Rc, dtype=float)
    its = 0
    if chord is not None:
        Jinv_b = np.array(chord[0])  # updated in place by Broyden steps
        status, its, res = _chord(prob, x, Rc, Jinv_b, w_res, tol, min(max_iter, 12), work)
        if status == 0:
            return _NewtonResult(True, x, Rc, res, its, "converged", Jinv_b, chord[1])
    fresh = _fresh_jacobian(prob, x, Rc, work)
    if fresh is None:
        return _NewtonResult(False, x, Rc, math.inf, its, "singular Jacobian", np.eye(N_UNKNOWNS), work.Jq.copy())
    Jinv, Jq = fresh
    res = float(np.linalg.norm(w_res * work.r))
    is_fresh = True
    for it in range(its + 1, max_iter + 1):
        if not math.isfinite(res):
            return _NewtonResult(False, x, Rc, res, it - 1, "diverged", Jinv, Jq)
        if res < tol:
            return _NewtonResult(True, x, Rc, res, it - 1, "converged", Jinv, Jq)
        dx = -(Jinv @ work.r)
        big = float(np.max(np.abs(dx) / s_unk))
        alpha = 1.0 if big <= 0.5 else 0.5 / big
        accepted = False
        for _ in range(8 if is_fresh else 2):
            x_try, Rc_try = _apply_step(x, Rc, alpha * dx)
            _assemble(prob, x_try, Rc_try, work, jacobian=False)
            res_try = float(np.linalg.norm(w_res * work.r))
            if math.isfinite(res_try) and res_try < res * (1.0 - 1e-4 * alpha):
                accepted = True
                break
            alpha *= 0.5
        if accepted:
            slow = res_try > 0.25 * res
            x, Rc, res = x_try, Rc_try, res_try
            is_fresh = False
        elif is_fresh:
            _assemble(prob, x, Rc, work, jacobian=False)
            return _NewtonResult(False, x, Rc, res, it, "line search failed", Jinv, Jq)
        else:
            slow = True
        if slow and res >= tol:
            fresh = _fresh_jacobian(prob, x, Rc, work)
            if fresh is None:
                return _NewtonResult(False, x, Rc, res, it, "singular Jacobian", Jinv, Jq)
            Jinv, Jq = fresh
            is_fresh = True
    if res < tol:
        return _NewtonResult(True, x, Rc, res, max_iter, "converged", Jinv, Jq)
    return _NewtonResult(False, x, Rc, res, max_iter, "max_iterations", Jinv, Jq)
