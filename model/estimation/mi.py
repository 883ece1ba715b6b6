"""The paper's estimator (Sec. III-C, III-D): mutual information between each preprocessed
camera image and the model's distance map, summed over the cameras, minimised (negated)
by the Nelder-Mead simplex.

Preprocessing: the grey image in a fixed region of interest (the bounding box of the
observed rods plus a margin, chosen once per estimate so every evaluation compares the
same pixels), optionally at reduced resolution (``scale``); intensities in ``n_bins`` bins
between the background and the rods' 99.5th percentile. The model image is the exact
distance map of the projected rods (:func:`model.imaging.render.tube_distance_map`, sub-pixel,
capped at ``cap_px``), binned the same way; the joint histogram uses soft (linear) binning so
the criterion moves continuously with the model.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from ..mechanics.config import RobotConfig
from .nelder_mead import nelder_mead
from ..imaging.render import scene_from_equilibrium, tube_distance_map
from ..imaging.similarity import bin_coordinates, mutual_information_from_table, normalized_from_table
from ..mechanics.solver import solve
from .observe import Observation
from .results import Cancelled, ForceEstimate, JointEstimate


@dataclass(frozen=True)
class MIOptions:
    """Settings of the MI / Nelder-Mead estimator."""

    scale: float = 0.5
    """Image resolution used for the joints (0.5: half resolution)."""
    force_scale: float = 1.0
    """Image resolution used for the force (sub-pixel deflections: full resolution)."""
    n_bins: int = 32
    cap_px: float = 40.0
    """Distance-map cap [px at the working resolution]."""
    margin_px: float = 60.0
    normalized: bool = False
    """Use the symmetric normalised MI instead of MI."""
    joint_step: float = math.radians(3.0)
    joint_xatol: float = math.radians(0.02)
    force_step: float = 0.1
    force_xatol: float = 5e-4
    max_evals: int = 300
    implementation: str = "paper"
    """'paper' (model.estimation.nelder_mead, Fig. 8) or 'scipy'."""


class _Criterion:
    """-sum_c MI(image_c, distance map_c(model)) over fixed regions of interest."""

    def __init__(self, obs: Observation, config: RobotConfig, opts: MIOptions, scale: float,
                 progress=None, should_stop=None):
        self.config, self.opts = config, opts
        self.progress, self.should_stop = progress, should_stop
        self.items = []
        for v in obs.views:
            ys, xs = np.nonzero(v.coarse_mask)
            COARSE = v.coarse
            x0 = max(0, int(COARSE * xs.min() - opts.margin_px))
            y0 = max(0, int(COARSE * ys.min() - opts.margin_px))
            x1 = min(v.camera.width, int(COARSE * (xs.max() + 1) + opts.margin_px))
            y1 = min(v.camera.height, int(COARSE * (ys.max() + 1) + opts.margin_px))
            cam = v.camera.scaled(scale) if scale != 1.0 else v.camera
            if scale != 1.0:
                grey = cv2.resize(v.grey, cam.size, interpolation=cv2.INTER_AREA)
            else:
                grey = v.grey
            rx0, ry0 = int(x0 * scale), int(y0 * scale)
            rx1, ry1 = min(cam.width, int(math.ceil(x1 * scale))), min(cam.height, int(math.ceil(y1 * scale)))
            crop = grey[ry0:ry1, rx0:rx1]
            hi = float(np.percentile(crop, 99.5))
            ib = bin_coordinates(crop, v.background, max(hi, v.background + 1.0), opts.n_bins)
            # the image's bins are fixed: nearest bin; the model's axis is split linearly
            base = (np.rint(ib).astype(np.int64) * opts.n_bins).ravel()
            self.items.append((cam, (rx0, ry0, rx1, ry1), base))
        self.n_solves = 0
        self.last_eq = None

    def value(self, q, force) -> float:
        if self.should_stop is not None and self.should_stop():
            raise Cancelled("estimation stopped on request")
        self.n_solves += 1
        if self.progress is not None and self.n_solves % 10 == 0:
            self.progress("simplex", min(0.95, self.n_solves / self.opts.max_evals))
        eq = solve(self.config, np.clip(q, self.config.joint_min, self.config.joint_max), force,
                   initial=self.last_eq)
        if not eq.converged or np.any(q < self.config.joint_min - 1e-9) or np.any(q > self.config.joint_max + 1e-9):
            return 1e3
        self.last_eq = eq
        scene = scene_from_equilibrium(eq, arms=False, sphere=False, base=False, subdivide=2)
        total = 0.0
        nb = self.opts.n_bins
        for cam, roi, base in self.items:
            dm = tube_distance_map(cam, scene, roi=roi, max_distance=self.opts.cap_px).ravel()
            mb = dm * np.float32((nb - 1) / self.opts.cap_px)
            i0 = np.minimum(mb.astype(np.int64), nb - 2)
            f = mb - i0
            idx = base + i0
            h = np.bincount(idx, weights=1.0 - f, minlength=nb * nb)
            h[1:] += np.bincount(idx, weights=f, minlength=nb * nb)[:-1]
            p = (h / h.sum()).reshape(nb, nb)
            total += normalized_from_table(p) if self.opts.normalized else mutual_information_from_table(p)
        return -total


def _minimise(f, x0, step, xatol, opts, should_stop):
    if opts.implementation == "scipy":
        from scipy.optimize import minimize

        simplex = np.vstack([x0] + [x0 + step * e for e in np.eye(len(x0))])
        r = minimize(f, x0, method="Nelder-Mead",
                     options={"initial_simplex": simplex, "xatol": xatol, "fatol": 1e-7, "maxfev": opts.max_evals})
        return r.x, bool(r.success), str(r.message), int(r.nfev)
    r = nelder_mead(f, x0, step=step, xatol=xatol, fatol=1e-7, max_evals=opts.max_evals, should_stop=should_stop)
    if r.message == "stopped on request":
        raise Cancelled("estimation stopped on request")
    return r.x, r.success, r.message, r.nfev


def estimate_joints_mi(obs: Observation, config: RobotConfig, *, q0: np.ndarray, initial=None, options=None,
                       progress=None, should_stop=None, tolerance=None) -> JointEstimate:
    """mi-nm joints from ``q0``; ``initial`` and ``tolerance`` are geom-lm's warm state (unused)."""
    opts = options if isinstance(options, MIOptions) else MIOptions()
    t0 = time.perf_counter()
    crit = _Criterion(obs, config, opts, opts.scale, progress, should_stop)
    x, ok, msg, nfev = _minimise(lambda q: crit.value(q, np.zeros(3)), np.asarray(q0, float), opts.joint_step,
                                 opts.joint_xatol, opts, should_stop)
    q = np.clip(x, config.joint_min, config.joint_max)
    eq = solve(config, q, initial=crit.last_eq)
    mi = -crit.value(q, np.zeros(3))
    reasons = [] if ok else [f"the simplex did not converge ({msg})"]
    if not eq.converged:
        reasons.append(f"the model has no equilibrium at the estimate ({eq.message})")
    return JointEstimate(q=q, converged=ok, reliable=not reasons, message="; ".join(reasons) or "ok",
                         reasons=tuple(reasons),
                         covariance=None, method="mi-nm", n_solves=crit.n_solves, time_s=time.perf_counter() - t0,
                         equilibrium=eq if eq.converged else None, tare={"obs": obs, "f0": {}, "cache": {}},
                         details={"mutual_information": mi, "nfev": nfev})


def _force_fit(obs, config, q, z_only, opts, should_stop, initial=None, progress=None):
    crit = _Criterion(obs, config, opts, opts.force_scale, progress, should_stop)
    crit.last_eq = initial
    if z_only:
        f = lambda x: crit.value(q, np.array([0.0, 0.0, x[0]]))  # noqa: E731
        x, ok, msg, nfev = _minimise(f, np.zeros(1), opts.force_step, opts.force_xatol, opts, should_stop)
        force = np.array([0.0, 0.0, x[0]])
    else:
        f = lambda x: crit.value(q, x)  # noqa: E731
        x, ok, msg, nfev = _minimise(f, np.zeros(3), opts.force_step, opts.force_xatol, opts, should_stop)
        force = np.asarray(x, float)
    return force, ok, msg, crit.n_solves, crit.last_eq


def estimate_force_mi(obs: Observation, config: RobotConfig, q: np.ndarray, *, z_only: bool, reference=None,
                      free_joints: bool = False, options=None, progress=None, should_stop=None,
                      start=None) -> ForceEstimate:
    """mi-nm force at joints ``q`` (``free_joints`` is refused by the front end; ``start`` is
    not used: its search starts from its own grid)."""
    opts = options if isinstance(options, MIOptions) else MIOptions()
    t0 = time.perf_counter()
    init = reference.equilibrium if reference is not None else None
    force, ok, msg, n, eq = _force_fit(obs, config, q, z_only, opts, should_stop, init, progress)
    tared = False
    raw = force.copy()
    if reference is not None and isinstance(reference.tare, dict):
        key = (bool(z_only), tuple(np.round(q, 12)))
        if key not in reference.tare["f0"]:
            reference.tare["f0"][key] = _force_fit(reference.tare["obs"], config, q, z_only, opts, should_stop, init)[:4]
        f0, ok0, _, n0 = reference.tare["f0"][key]
        force = force - f0
        tared = True
    reasons = [] if ok else [f"the simplex did not converge ({msg})"]
    return ForceEstimate(force=force, converged=ok, reliable=not reasons, message="; ".join(reasons) or "ok",
                         reasons=tuple(reasons),
                         covariance=None, method="mi-nm", n_solves=n, time_s=time.perf_counter() - t0, q=np.asarray(q),
                         tared=tared, equilibrium=eq, details={"untared_force": raw.tolist()})


__all__ = ["MIOptions", "estimate_force_mi", "estimate_joints_mi"]
