"""Scores of one design: workspace, stress and the safe region, stiffness, stability, force
resolution and servo torque (docs/design.md says what each means).

:func:`evaluate_design` is pure and deterministic (a design's scores depend on the spec and
the design alone, not on the process or what it solved before), so a local run and a Dask run
give the same numbers. All scores are SI floats (NaN where undefined).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..analysis.critical import critical_load
from ..analysis.grid import JointGrid
from ..analysis.summary import summarize
from ..analysis.workspace import SweepResult, SweepSpec, sweep
from ..errors import ConfigError, InvalidRequest, NotConverged
from ..imaging.camera import ring_cameras
from ..mechanics.config import RobotConfig
from ..mechanics.sensitivity import linearize, sensitivities, with_exact_chord
from ..mechanics.solver import Equilibrium, solve
from ..mechanics.stability import assess_stability
from ..servo.params import STALL_TORQUE
from .resolution import tared_force_covariance
from .spec import Design, DesignSpec

SCORING_VERSION = 1
"""Bumped when a change alters the scores (part of a stored design's key)."""

SCORE_NAMES = (
    "free_volume", "lateral_reach", "x_min", "x_max", "y_min", "y_max", "z_min", "z_max",
    "free_converged_share", "safe_fraction", "max_stress", "stress_ratio",
    "loaded_volume", "loaded_lateral_reach", "loaded_safe_fraction",
    "stiffness_min", "stiffness_max", "stability_margin", "critical_load",
    "force_resolution", "force_resolution_z", "servo_torque_max", "servo_margin", "rod_mass",
)
"""Every score, in file order (units: docs/design.md)."""

POSE_FRACTIONS = ((0.0, 0.0, 0.0), (0.5, 0.5, 0.5), (1.0, 1.0, 1.0), (1.0, 0.0, 0.5), (0.0, 0.5, 1.0))
"""The poses scored for stiffness, critical load and resolution, as fractions of the joint box
(standstill, the middle, the lowest, two lopsided ones), visited in this order."""


@dataclass(frozen=True)
class DesignScores:
    """The outcome of one design."""

    index: int
    values: tuple[tuple[str, object], ...]
    valid: bool
    reason: str
    """Why the design is not a valid robot or could not be scored ('' when valid)."""
    scores: tuple[tuple[str, float], ...]
    seconds: float
    """Wall time of the evaluation [s] (not part of the result's identity)."""

    def score(self, name: str) -> float:
        return dict(self.scores)[name]


def _lateral(pos: np.ndarray) -> float:
    r = np.hypot(pos[:, 0], pos[:, 1])
    r = r[np.isfinite(r)]
    return float(r.max()) if r.size else math.nan


def _free(spec: DesignSpec, config: RobotConfig) -> tuple[SweepResult, dict[str, float]]:
    grid = JointGrid.for_config(config, spec.resolution)
    res = sweep(SweepSpec(config, stability=True), grid, chunk_size=grid.size)
    summ = summarize(res)
    ok = res.data["converged"]
    pos = res.data["position"][ok]
    ext = summ["extents_m"]
    out = {"free_volume": float(summ["volume_m3"]), "lateral_reach": _lateral(pos),
           "free_converged_share": float(ok.mean()), "safe_fraction": float(res.safe.mean())}
    for ax in "xyz":
        lo_hi = ext[ax] or [math.nan, math.nan]
        out[f"{ax}_min"], out[f"{ax}_max"] = float(lo_hi[0]), float(lo_hi[1])
    return res, out


def _loaded(spec: DesignSpec, config: RobotConfig) -> list[SweepResult]:
    if spec.loaded_resolution < 2 or spec.load <= 0:
        return []
    grid = JointGrid.for_config(config, spec.loaded_resolution)
    loads = [s * spec.load * np.eye(3)[i] for i in range(3) for s in (1.0, -1.0)]
    return [sweep(SweepSpec(config, force=tuple(f), stability=True), grid, chunk_size=grid.size) for f in loads]


def _pose_path(config: RobotConfig, n: int) -> list[np.ndarray]:
    lo, span = config.joint_min, config.joint_max - config.joint_min
    return [lo + span * np.asarray(f) for f in POSE_FRACTIONS[:n]]


def _poses(spec: DesignSpec, config: RobotConfig) -> dict[str, float]:
    cams = ring_cameras(spec.cameras.azimuths, tuple(f"cam{i}" for i in range(len(spec.cameras.azimuths))),
                        distance=spec.cameras.distance, elevation=spec.cameras.elevation,
                        focal_px=spec.cameras.focal_px, width=spec.cameras.width, height=spec.cameras.height)
    kmin, kmax, margin, crit, res, res_z = [], [], [], [], [], []
    prev: Equilibrium | None = None
    for q in _pose_path(config, spec.poses):
        eq = solve(config, q, initial=prev)
        if not eq.converged and prev is not None:
            eq = solve(config, q)
        if not eq.converged:
            for v in (kmin, kmax, margin, crit, res, res_z):
                v.append(math.nan)
            continue
        lin = linearize(eq)
        nxt = with_exact_chord(eq, lin)
        sens = sensitivities(eq, lin)
        K = np.linalg.inv(sens.compliance[:3, :3])
        vals = np.linalg.eigvalsh(0.5 * (K + K.T))
        kmin.append(float(vals[0]))
        kmax.append(float(vals[-1]))
        st = assess_stability(eq, lin, compliance=sens.compliance)
        margin.append(float(st.margin))
        cl = critical_load(nxt, (0.0, 0.0, -1.0), step=spec.critical_step, max_load=spec.critical_max, bisections=4)
        crit.append(float(cl.load) if math.isfinite(cl.load) else spec.critical_max)
        cov = tared_force_covariance(eq, cams, spec.cameras.edge_noise_px, sens)
        res.append(float(np.sqrt(np.max(np.linalg.eigvalsh(0.5 * (cov + cov.T))))) if np.all(np.isfinite(cov)) else math.inf)
        res_z.append(float(np.sqrt(cov[2, 2])) if np.isfinite(cov[2, 2]) else math.inf)
        prev = nxt

    def worst(v: list[float], fn) -> float:
        a = np.asarray(v, float)
        return math.nan if np.isnan(a).any() else float(fn(a))

    return {"stiffness_min": worst(kmin, np.min), "stiffness_max": worst(kmax, np.max),
            "stability_margin": worst(margin, np.min), "critical_load": worst(crit, np.min),
            "force_resolution": worst(res, np.max), "force_resolution_z": worst(res_z, np.max)}


def score_config(spec: DesignSpec, config: RobotConfig) -> dict[str, float]:
    """Every score of :data:`SCORE_NAMES` for one configuration under ``spec``."""
    free, out = _free(spec, config)
    loaded = _loaded(spec, config)
    sweeps = [free, *loaded]
    stress = np.concatenate([r.data["max_stress"][r.data["converged"]] for r in sweeps])
    torque = np.concatenate([np.abs(r.data["servo_torques"][r.data["converged"]]).ravel() for r in sweeps])
    out["max_stress"] = float(stress.max()) if stress.size else math.nan
    out["stress_ratio"] = out["max_stress"] / config.safe_stress
    if loaded:
        vols = [summarize(r)["volume_m3"] for r in loaded]
        out["loaded_volume"] = float(min(vols))
        out["loaded_lateral_reach"] = float(min(_lateral(r.data["position"][r.data["converged"]]) for r in loaded))
        out["loaded_safe_fraction"] = float(min(r.safe.mean() for r in loaded))
    else:
        out["loaded_volume"] = out["loaded_lateral_reach"] = out["loaded_safe_fraction"] = math.nan
    out.update(_poses(spec, config))
    out["servo_torque_max"] = float(torque.max()) if torque.size else math.nan
    out["servo_margin"] = STALL_TORQUE / out["servo_torque_max"] if out["servo_torque_max"] > 0 else math.inf
    out["rod_mass"] = float(3 * config.rod_density * config.area * config.rod_length)
    return {k: float(out[k]) for k in SCORE_NAMES}


def evaluate_design(spec: DesignSpec, design: Design) -> DesignScores:
    """Score one design (an invalid robot, or one the model cannot solve, says why)."""
    t0 = time.perf_counter()
    nan = tuple((k, math.nan) for k in SCORE_NAMES)
    try:
        config = design.config(spec.base)
    except (ConfigError, InvalidRequest) as exc:
        return DesignScores(design.index, design.values, False, str(exc), nan, time.perf_counter() - t0)
    try:
        scores = score_config(spec, config)
    except NotConverged as exc:
        return DesignScores(design.index, design.values, False, f"not solvable: {exc}", nan, time.perf_counter() - t0)
    except np.linalg.LinAlgError as exc:  # a singular stiffness: the design has a mechanism
        return DesignScores(design.index, design.values, False, f"singular: {exc}", nan, time.perf_counter() - t0)
    return DesignScores(design.index, design.values, True, "", tuple(scores.items()), time.perf_counter() - t0)
