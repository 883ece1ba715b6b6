"""What every estimation method returns: one result type per kind, and the cancellation error.

Both methods (``geom-lm`` in :mod:`.geom_lm`, ``mi-nm`` in :mod:`.mi`) build these, so
callers (the CLI, the dashboard, the benchmarks) read one shape whatever the method.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import TriRodError
from ..mechanics.solver import Equilibrium


class Cancelled(TriRodError):
    """The caller's ``should_stop()`` turned true during an estimate."""



@dataclass(frozen=True, eq=False)
class JointEstimate:
    """Joint angles recovered from images of the unloaded robot."""

    q: np.ndarray
    """Joint angles (3,) [rad] (as commanded to the servos: the config's offsets apply)."""
    converged: bool
    reliable: bool
    """False when a check failed (see ``reasons``): do not trust ``q``."""
    message: str
    """``"; ".join(reasons)``, or "ok"."""
    covariance: np.ndarray | None
    """(3, 3) [rad^2] from the Gauss-Newton Hessian (geom-lm) or None."""
    method: str
    n_solves: int
    time_s: float
    rms_px: float = math.nan
    n_nodes: int = 0
    equilibrium: Equilibrium | None = field(default=None, repr=False)
    tare: object = field(default=None, repr=False)
    """geom-lm: the fine residuals and node selection at the solution (a force tare)."""
    details: dict = field(default_factory=dict, repr=False)
    reasons: tuple[str, ...] = ()
    """Why the estimate is unreliable, one sentence per failed check (empty: reliable)."""
    notes: tuple[str, ...] = ()
    """What the images lacked that the estimate did without, one sentence each (a part of a rod
    hidden in one camera, a bright object beside the rods): the estimate uses the rest, and
    ``reliable`` says whether that was enough."""

    @property
    def q_deg(self) -> np.ndarray:
        return np.degrees(self.q)

    @property
    def std(self) -> np.ndarray | None:
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance))


@dataclass(frozen=True, eq=False)
class ForceEstimate:
    """External force on the platform at fixed joints, from images of the loaded robot."""

    force: np.ndarray
    """(3,) [N] world frame (fx, fy fixed at 0 with ``z_only``)."""
    converged: bool
    reliable: bool
    message: str
    covariance: np.ndarray | None
    """(3, 3) [N^2]; zero rows/columns for components held fixed."""
    method: str
    n_solves: int
    time_s: float
    q: np.ndarray
    """Joint angles used (3,) [rad] (estimated too with ``free_joints``)."""
    tared: bool = False
    rms_px: float = math.nan
    equilibrium: Equilibrium | None = field(default=None, repr=False)
    details: dict = field(default_factory=dict, repr=False)
    reasons: tuple[str, ...] = ()
    """Why the estimate is unreliable, one sentence per failed check (empty: reliable)."""
    notes: tuple[str, ...] = ()
    """What the images lacked that the estimate did without, one sentence each (a part of a rod
    hidden in one camera, a bright object beside the rods): the estimate uses the rest, and
    ``reliable`` says whether that was enough."""

    @property
    def std(self) -> np.ndarray | None:
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance))
