"""Sensitivities of a converged equilibrium, by the implicit-function theorem.

At a solution r(x, q, w) = 0 of the shooting problem, dx/dq = -J^-1 dr/dq and
dx/dw = J^-1 P (w = external force and moment; dr/dw = -P). One exact assembly of the
kernel at the solution gives J, dr/dq and the rods' tangents: no re-solve.
Rotations are reported as world-frame small-angle vectors.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import NotConverged
from .geometry import base_clamps, clamp_geometry
from ._shooting import _assemble, _problem, _Work
from .solver import Equilibrium


@dataclass(frozen=True)
class Linearization:
    """The exact Jacobians of the discretized problem at an equilibrium."""

    J: np.ndarray  # (24, 24) dr/dx
    Jq: np.ndarray  # (24, 3) dr/dq
    tangents: np.ndarray  # (3, N+1, 18, 7) d(rod state)/d(n0, m0, q_i) along each rod


@dataclass(frozen=True)
class Sensitivities:
    """Derivatives of an equilibrium with respect to joints and external wrench (SI units)."""

    dpose_dq: np.ndarray
    """d(platform position [m], rotation [rad, world]) / dq, shape (6, 3)."""
    compliance: np.ndarray
    """d(platform position, rotation) / d(force [N], moment [N m]), shape (6, 6)."""
    drods_dq: np.ndarray
    """d(rod centreline points) / dq, shape (3, N+1, 3, 3): rod, node, xyz, joint."""
    drods_dwrench: np.ndarray
    """d(rod centreline points) / d(force, moment), shape (3, N+1, 3, 6)."""
    dservo_torques_dq: np.ndarray
    """d(servo torques) / dq, shape (3, 3)."""
    dservo_torques_dwrench: np.ndarray
    """d(servo torques) / d(force, moment), shape (3, 6)."""

    @property
    def translational_stiffness(self) -> np.ndarray:
        """3x3 stiffness [N/m]: inverse of the force-to-position block of the compliance."""
        return np.linalg.inv(self.compliance[:3, :3])

    @property
    def drods_dforce(self) -> np.ndarray:
        """d(rod centreline points) / d(force), shape (3, N+1, 3, 3)."""
        return self.drods_dwrench[..., :3]


def linearize(eq: Equilibrium) -> Linearization:
    """Assemble the exact Jacobians at a converged equilibrium."""
    if not eq.converged:
        raise NotConverged(f"sensitivities need a converged equilibrium: {eq.message}")
    work = _Work.new(eq.options.n_steps)
    prob = _problem(eq.config, np.asarray(eq.q), np.asarray(eq.force), np.asarray(eq.moment))
    _assemble(prob, np.array(eq.x), np.array(eq.R_world_platform), work, jacobian=True)
    return Linearization(J=work.J, Jq=work.Jq, tangents=work.TT)


def with_exact_chord(eq: Equilibrium, lin: Linearization) -> Equilibrium:
    """``eq`` carrying the exact inverse Jacobian and dr/dq of ``lin`` for its next warm start.

    A sweep that linearizes every point anyway (stiffness, stability) hands this to the next
    solve: its predictor is then the exact tangent and its quasi-Newton starts from the exact
    Jacobian, so large steps (a grid step, a load ramp) still converge without a fresh
    Jacobian. The state is unchanged; only the solver's starting data differ.
    """
    try:
        Jinv = np.linalg.inv(lin.J)
    except np.linalg.LinAlgError:
        return eq
    if not np.all(np.isfinite(Jinv)):
        return eq
    Jinv.flags.writeable = False
    Jq = np.array(lin.Jq)
    Jq.flags.writeable = False
    return dataclasses.replace(eq, chord_jacobian_inverse=Jinv, chord_jacobian_q=Jq)


def _platform_rows(dx: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Platform position and world-frame rotation rows of dx (24, k) -> (6, k)."""
    return np.concatenate([dx[18:21], R @ dx[21:24]], axis=0)


_WRENCH_ROWS = np.zeros((24, 6))
_WRENCH_ROWS[18:24, :] = np.eye(6)
_WRENCH_ROWS.flags.writeable = False


def platform_compliance(eq: Equilibrium, lin: Linearization | None = None) -> np.ndarray:
    """6x6 compliance d(position [m], world rotation [rad]) / d(force [N], moment [N m]).

    The platform rows of J^-1 P alone: what :func:`sensitivities` gives as ``compliance``,
    without the rods' sensitivities (several times cheaper).
    """
    lin = lin or linearize(eq)
    return _platform_rows(np.linalg.solve(lin.J, _WRENCH_ROWS), np.asarray(eq.R_world_platform))


def sensitivities(eq: Equilibrium, lin: Linearization | None = None) -> Sensitivities:
    """All first-order sensitivities of ``eq`` (one assembly and one LU factorization)."""
    lin = lin or linearize(eq)
    rhs = np.concatenate([-lin.Jq, _WRENCH_ROWS], axis=1)
    dx = np.linalg.solve(lin.J, rhs)  # (24, 9): first 3 columns dq, then the wrench
    dx_dq, dx_dw = dx[:, :3], dx[:, 3:]
    R = np.asarray(eq.R_world_platform)
    T = lin.tangents
    N1 = T.shape[1]
    drods_dq = np.zeros((3, N1, 3, 3))
    drods_dw = np.zeros((3, N1, 3, 6))
    dtau_dq = np.zeros((3, 3))
    dtau_dw = np.zeros((3, 6))
    geo = clamp_geometry(eq.config)
    B, _, dB, _ = base_clamps(eq.config, np.asarray(eq.q))
    lever = B - geo.A
    n0 = np.asarray(eq.rod_forces)[:, 0, :]
    for i in range(3):
        Tp = T[i, :, 0:3, :]  # (N+1, 3, 7)
        drods_dq[i] = np.einsum("nak,kj->naj", Tp[:, :, :6], dx_dq[6 * i : 6 * i + 6])
        drods_dq[i, :, :, i] += Tp[:, :, 6]
        drods_dw[i] = np.einsum("nak,kj->naj", Tp[:, :, :6], dx_dw[6 * i : 6 * i + 6])
        # servo torque tau_i = e_t . (m0 + lever x n0); n0, m0 are unknowns, lever moves with q_i
        et = geo.e_t[i]
        dn0_dq, dm0_dq = dx_dq[6 * i : 6 * i + 3], dx_dq[6 * i + 3 : 6 * i + 6]
        dn0_dw, dm0_dw = dx_dw[6 * i : 6 * i + 3], dx_dw[6 * i + 3 : 6 * i + 6]
        lever_x = np.cross(et, lever[i])  # e_t . (lever x v) = (e_t x lever) . v
        dtau_dq[i] = et @ dm0_dq + lever_x @ dn0_dq
        dtau_dq[i, i] += np.cross(dB[i], n0[i]) @ et
        dtau_dw[i] = et @ dm0_dw + lever_x @ dn0_dw
    return Sensitivities(
        dpose_dq=_platform_rows(dx_dq, R),
        compliance=_platform_rows(dx_dw, R),
        drods_dq=drods_dq,
        drods_dwrench=drods_dw,
        dservo_torques_dq=dtau_dq,
        dservo_torques_dwrench=dtau_dw,
    )

