"""A single Cosserat rod: integration from a clamp, the cantilever problem, conjugate points.

The same compiled kernel as the TriRod solver. Used by the tests against classical
references (large-deflection elastica, Euler buckling) and by the stability analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _rod_kernel as kernel
from .config import RobotConfig
from ..errors import InvalidRequest, NotConverged
from ._shooting import _material


@dataclass(frozen=True)
class RodSolution:
    """States along one rod: arc length (N+1,), Y (N+1, 18), tangent (N+1, 18, 6) w.r.t. (n0, m0)."""

    s: np.ndarray
    Y: np.ndarray
    tangent: np.ndarray

    @property
    def points(self) -> np.ndarray:
        return self.Y[:, 0:3]

    @property
    def frames(self) -> np.ndarray:
        return self.Y[:, 3:12].reshape(-1, 3, 3)

    @property
    def forces(self) -> np.ndarray:
        return self.Y[:, 12:15]

    @property
    def moments(self) -> np.ndarray:
        return self.Y[:, 15:18]


def integrate_rod(
    config: RobotConfig,
    n0: np.ndarray,
    m0: np.ndarray,
    *,
    length: float | None = None,
    base_position: np.ndarray | None = None,
    R_world_base: np.ndarray | None = None,
    n_steps: int = 64,
    gravity: bool = True,
) -> RodSolution:
    """Integrate one rod of ``config``'s material from its base clamp with base force/moment."""
    L = config.rod_length if length is None else float(length)
    if not (L > 0 and math.isfinite(L)):
        raise InvalidRequest(f"length: must be positive, got {length!r}")
    kse_inv, kbt_inv, f = _material(config)
    if not gravity:
        f = np.zeros(3)
    y0 = np.empty(18)
    y0[0:3] = np.zeros(3) if base_position is None else base_position
    y0[3:12] = (np.eye(3) if R_world_base is None else np.asarray(R_world_base, dtype=float)).ravel()
    y0[12:15] = n0
    y0[15:18] = m0
    T0 = np.zeros((18, 6))
    T0[12:18, :] = np.eye(6)
    Y = np.empty((n_steps + 1, 18))
    TT = np.empty((n_steps + 1, 18, 6))
    kernel.integrate(y0, T0, L, kse_inv, kbt_inv, f, Y, TT)
    return RodSolution(s=np.linspace(0.0, L, n_steps + 1), Y=Y, tangent=TT)


def solve_cantilever(
    config: RobotConfig,
    tip_force: np.ndarray,
    tip_moment: np.ndarray | None = None,
    *,
    length: float | None = None,
    R_world_base: np.ndarray | None = None,
    n_steps: int = 64,
    gravity: bool = False,
    load_steps: int = 8,
    tol: float = 1e-12,
) -> RodSolution:
    """Rod clamped at the origin, free at the tip under a dead tip force and moment.

    Shooting on (n0, m0) so that n(L) = tip_force and m(L) = tip_moment, with the load
    ramped in ``load_steps`` continuation steps.
    """
    F = np.asarray(tip_force, dtype=float)
    M = np.zeros(3) if tip_moment is None else np.asarray(tip_moment, dtype=float)
    L = config.rod_length if length is None else float(length)
    x = np.zeros(6)
    scale = np.r_[np.full(3, L**2 / config.bending_stiffness), np.full(3, L / config.bending_stiffness)]
    sol = None
    for k in range(1, load_steps + 1):
        target = np.r_[F * k / load_steps, M * k / load_steps]
        for _ in range(50):
            sol = integrate_rod(
                config, x[:3], x[3:], length=L, R_world_base=R_world_base, n_steps=n_steps, gravity=gravity
            )
            r = np.r_[sol.forces[-1], sol.moments[-1]] - target
            if np.linalg.norm(scale * r) < tol:
                break
            Jr = sol.tangent[-1, 12:18, :]
            x = x - np.linalg.solve(Jr, r)
        else:
            raise NotConverged("cantilever shooting did not converge")
    assert sol is not None
    return sol


def rotation_tangent(sol_frames: np.ndarray, tangent_R: np.ndarray) -> np.ndarray:
    """Body-frame small rotations vee(R^T dR) from frame tangents.

    sol_frames (..., 3, 3); tangent_R (..., 9, k) row-major dR columns -> (..., 3, k).
    """
    k = tangent_R.shape[-1]
    dR = np.moveaxis(tangent_R.reshape(tangent_R.shape[:-2] + (3, 3, k)), -1, -3)  # (..., k, 3, 3)
    W = np.einsum("...ba,...kbc->...kac", sol_frames, dR)
    w = np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], axis=-1) / 2
    return np.moveaxis(w, -2, -1)


def first_conjugate_point(
    s: np.ndarray, frames: np.ndarray, tangent: np.ndarray, *, components: tuple[int, ...] | None = None
) -> float | None:
    """Arc length of the first conjugate point of a rod clamped at s = 0, or None.

    ``tangent`` (N+1, 18, 6): derivatives of the state with respect to (n0, m0). A
    conjugate point s* is where some base-load perturbation leaves position and
    orientation unchanged: det d(p, theta)(s*)/d(n0, m0) = 0 (Jacobi's condition for the
    clamped-clamped rod; Till & Rucker 2017). The determinant's sign is tracked from the
    first node, where the rod is certainly stable, and the crossing located linearly.
    ``components`` restricts the test to a subset of (p, theta) rows and (n0, m0) columns,
    e.g. (0, 4) for bending in the xz plane: an isotropic straight rod has double roots
    (two bending planes) that do not change the full determinant's sign.
    """
    idx = np.arange(6) if components is None else np.asarray(components, dtype=np.int64)
    out = kernel.conjugate_point(np.asarray(s, dtype=float), frames, tangent, idx)
    return None if out < 0 else float(out)


def tip_stiffness(sol: RodSolution) -> np.ndarray:
    """6x6 stiffness of the free tip of a cantilever: d(tip wrench)/d(tip position, rotation).

    From the tangents: d(p, theta)(L)/d(n0, m0) times the inverse of d(n, m)(L)/d(n0, m0).
    """
    T = sol.tangent[-1]
    dp = T[0:3, :]
    dth = rotation_tangent(sol.frames[-1], T[3:12, :])
    dw = T[12:18, :]
    # world-frame rotations for consistency with the world-frame wrench
    dth_world = sol.frames[-1] @ dth
    Dpose = np.concatenate([dp, dth_world], axis=0)
    return dw @ np.linalg.inv(Dpose)
