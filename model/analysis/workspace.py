"""Sweeps of the joint grid: equilibrium, stress, stability and stiffness at every point.

Pure functions: :func:`evaluate_path` walks one chunk of the snake path (a cold solve at
its first point, then warm starts from the neighbour); :func:`sweep` runs all chunks in
turn. The app runs the same chunks in processes or on a Dask cluster and joins them with
:func:`assemble`; the result is the same in every case (see ``grid.chunk_paths``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from ..mechanics.config import RobotConfig
from ..errors import InvalidRequest
from ..mechanics.safety import is_safe
from ..mechanics.sensitivity import linearize, with_exact_chord
from ..mechanics.solver import Equilibrium, SolverOptions, solve
from ..mechanics.stability import assess_stability
from .critical import critical_load
from .grid import JointGrid, chunk_paths
from .stiffness import (
    compliance_from,
    principal_stiffness,
    probe_stiffness,
    translational_stiffness,
)

RESULT_VERSION = 3
"""Bumped whenever a change of this package changes the numbers a sweep produces (it is part
of the checkpoint key, so a resumed sweep never mixes results of two versions)."""


@dataclass(frozen=True)
class SweepSpec:
    """What to compute at every grid point (hashable, picklable: it travels to workers)."""

    config: RobotConfig
    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant external force on the platform centre [N] (zero: unconstrained workspace)."""
    moment: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant external moment on the platform [N m]."""
    stability: bool = True
    """Run the elastic stability test (conjugate points and platform stiffness)."""
    probe_force: float | None = None
    """If set, the paper's directional stiffness with this probe force [N] (3 extra solves)."""
    critical_direction: tuple[float, float, float] | None = None
    """If set, ramp an extra load along this direction to find where stability is lost [-]."""
    critical_max: float = 30.0
    """Largest extra load of that ramp [N]."""
    critical_step: float = 2.0
    """Ramp step [N]; the crossing is refined to step / 16."""
    options: SolverOptions = field(default_factory=SolverOptions)

    def __post_init__(self) -> None:
        for name in ("force", "moment"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not np.all(np.isfinite(v)):
                raise InvalidRequest(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if self.probe_force is not None and not (self.probe_force > 0 and np.isfinite(self.probe_force)):
            raise InvalidRequest(f"probe_force: must be a positive number of newtons, got {self.probe_force!r}")
        if self.critical_direction is not None:
            d = tuple(float(x) for x in self.critical_direction)
            if len(d) != 3 or not np.all(np.isfinite(d)) or not np.any(d):
                raise InvalidRequest(f"critical_direction: expected a non-zero 3-vector, got {self.critical_direction!r}")
            object.__setattr__(self, "critical_direction", d)
            if not (self.critical_max > 0 and self.critical_step > 0):
                raise InvalidRequest("critical_max, critical_step: must be positive newtons")


# per-point columns: name -> (trailing shape, dtype, fill value for a failed point)
COLUMNS: dict[str, tuple[tuple[int, ...], type, object]] = {
    "q": ((3,), float, np.nan),
    "converged": ((), bool, False),
    "position": ((3,), float, np.nan),
    "rotation_vector": ((3,), float, np.nan),
    "max_stress": ((), float, np.nan),
    "stress_rod": ((), np.int64, -1),
    "stress_arc": ((), float, np.nan),
    "stable": ((), bool, False),
    "stability_margin": ((), float, np.nan),
    "conjugate_points": ((3,), float, np.nan),
    "compliance": ((6, 6), float, np.nan),
    "stiffness": ((3, 3), float, np.nan),
    "probe_stiffness": ((3,), float, np.nan),
    "probe_displacement": ((3, 3), float, np.nan),
    "servo_torques": ((3,), float, np.nan),
    "iterations": ((), np.int64, 0),
    "critical_load": ((), float, np.nan),
    "critical_kind": ((), np.int64, -1),
    "critical_mode": ((6,), float, np.nan),
}


def _empty(m: int) -> dict[str, np.ndarray]:
    return {k: np.full((m, *shape), fill, dtype=dt) for k, (shape, dt, fill) in COLUMNS.items()}


def _record(out: dict[str, np.ndarray], j: int, eq: Equilibrium, spec: SweepSpec) -> Equilibrium:
    """Fill row j from ``eq``; returns ``eq`` with the exact chord for the next warm start."""
    out["converged"][j] = True
    out["position"][j] = eq.platform_position
    out["rotation_vector"][j] = eq.platform_rotation_vector
    out["max_stress"][j] = eq.max_bending_stress
    out["stress_rod"][j], out["stress_arc"][j] = eq.max_stress_location
    out["servo_torques"][j] = eq.servo_torques
    lin = linearize(eq)
    nxt = with_exact_chord(eq, lin)
    C = compliance_from(eq, lin)
    out["compliance"][j] = C
    out["stiffness"][j] = translational_stiffness(C)
    if spec.stability:
        st = assess_stability(eq, lin, compliance=C)
        out["stable"][j] = st.stable
        out["stability_margin"][j] = st.margin
        out["conjugate_points"][j] = [np.nan if s is None else s for s in st.conjugate_points]
    if spec.probe_force is not None:
        K, disp, _ = probe_stiffness(nxt, spec.probe_force, options=spec.options)
        out["probe_stiffness"][j] = K
        out["probe_displacement"][j] = disp
    if spec.critical_direction is not None:
        cl = critical_load(nxt, spec.critical_direction, step=spec.critical_step, max_load=spec.critical_max,
                           bisections=4, options=spec.options)
        out["critical_load"][j], out["critical_kind"][j], out["critical_mode"][j] = cl.load, cl.kind, cl.mode
    return nxt


def evaluate_path(spec: SweepSpec, q_path: np.ndarray) -> dict[str, np.ndarray]:
    """Evaluate consecutive joint vectors ``q_path`` (m, 3) [rad], warm-starting each solve
    from the previous converged equilibrium; a failed warm solve is retried cold.

    Returns the columns of :data:`COLUMNS` for the m points (failed points keep fills).
    """
    q_path = np.asarray(q_path, dtype=float).reshape(-1, 3)
    out = _empty(len(q_path))
    out["q"][:] = q_path
    prev: Equilibrium | None = None
    for j, q in enumerate(q_path):
        eq = solve(spec.config, q, spec.force, spec.moment, initial=prev, options=spec.options)
        its = eq.iterations
        if not eq.converged and prev is not None:
            eq = solve(spec.config, q, spec.force, spec.moment, options=spec.options)
            its += eq.iterations
        out["iterations"][j] = its
        if eq.converged:
            prev = _record(out, j, eq, spec)
    return out


@dataclass(frozen=True, eq=False)
class SweepResult:
    """Every grid point of one sweep; arrays indexed by the grid's flat C-order index."""

    spec: SweepSpec
    grid: JointGrid
    chunk_size: int
    data: dict[str, np.ndarray]
    """The columns of :data:`COLUMNS`, each of shape (grid.size, ...)."""

    def __getattr__(self, name: str) -> np.ndarray:
        data = object.__getattribute__(self, "data")
        if name in data:
            return data[name]
        raise AttributeError(name)

    @property
    def safe_stress(self) -> float:
        return self.spec.config.safe_stress

    @property
    def safe(self) -> np.ndarray:
        """The safety rule (:func:`model.mechanics.safety.is_safe`) at every point (size,);
        without a stability test the points count as stable."""
        stable = self.data["stable"] if self.spec.stability else np.ones(self.grid.size, bool)
        return is_safe(self.spec.config, self.data["converged"], self.data["max_stress"], stable)

    @property
    def principal_stiffness(self) -> tuple[np.ndarray, np.ndarray]:
        """Principal translational stiffness values (size, 3) [N/m] ascending, directions (size, 3, 3)."""
        K = np.nan_to_num(self.data["stiffness"])
        vals, vecs = principal_stiffness(K)
        bad = ~self.data["converged"]
        vals[bad], vecs[bad] = np.nan, np.nan
        return vals, vecs

    def as_grid(self, name: str) -> np.ndarray:
        """A column reshaped to the grid: (n1, n2, n3, ...)."""
        a = self.data[name]
        return a.reshape(self.grid.shape + a.shape[1:])


def assemble(
    spec: SweepSpec, grid: JointGrid, chunk_size: int, parts: Iterable[tuple[np.ndarray, dict[str, np.ndarray]]]
) -> SweepResult:
    """Join chunk results ``(flat indices, columns)`` into a :class:`SweepResult`.

    Raises :class:`InvalidRequest` when some grid point is missing.
    """
    data = _empty(grid.size)
    seen = np.zeros(grid.size, dtype=bool)
    for index, cols in parts:
        for k in COLUMNS:
            data[k][index] = cols[k]
        seen[index] = True
    if not seen.all():
        raise InvalidRequest(f"sweep incomplete: {int((~seen).sum())} of {grid.size} grid points missing")
    return SweepResult(spec=spec, grid=grid, chunk_size=chunk_size, data=data)


def sweep(spec: SweepSpec, grid: JointGrid, *, chunk_size: int = 128) -> SweepResult:
    """The whole grid in this process, chunk by chunk (the reference for parallel runs)."""
    points = grid.points()
    parts = [(idx, evaluate_path(spec, points[idx])) for idx in chunk_paths(grid, chunk_size)]
    return assemble(spec, grid, chunk_size, parts)


def column_names() -> tuple[str, ...]:
    """Names of the per-point columns, in file order."""
    return tuple(COLUMNS)


__all__ = ["COLUMNS", "SweepResult", "SweepSpec", "assemble", "column_names", "evaluate_path", "sweep"]
