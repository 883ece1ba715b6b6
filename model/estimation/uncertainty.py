"""What the model does not know about the robot and its cameras, and what that does to an estimate.

The estimators fit joints or a force with the model's parameters held at their values; the
real robot's differ (design.md section 8). An estimate ``x`` minimising ``sum w r(x; p)^2``
moves, to first order, by ``dx = G dp`` with the *model gain*
``G = (J^T W J)^-1 J^T W dr/dp`` when the parameters are off by ``dp`` (truth minus model):
the residuals' derivatives with respect to the model's parameters ``dr/dp`` (finite differences of warm solves of the model with one
parameter stepped, and of the cameras' projections) mapped through the fit's own normal
equations. With ``dp`` of covariance ``Sigma`` (a :class:`ModelUncertainty`) the estimate's
covariance from the model is ``G Sigma G^T``, added to the one from the image noise.

``Sigma``:

- for a model that was not calibrated, the design spread (:data:`model.tolerances.DESIGN_SPREAD`,
  uniform: one standard deviation is the half range / sqrt 3) of every parameter;
- after a calibration (:func:`after_calibration`), what that calibration leaves: the fitted
  parameters (joint offsets, camera poses, the rods' geometry if refined, the EI scale) took
  up part of the errors of all the others at the calibration poses, so the error left is
  ``(I - E K) dp`` with ``K`` the calibration's own linear response to ``dp`` (a consider
  analysis: its fitted parameters and the ones it holds fixed stay correlated).

A tared force's gain takes in its reference's: the load's displacement is the model's at the
reference's estimated joints, which follow the same parameter errors (a joint offset moves
them both), so ``G = G_p - G_q G_ref`` (:func:`model.estimation.geom_lm`). The noise part
beside ``G Sigma G^T`` is the pixel noise's own (Gauss-Newton) covariance: the estimators'
cluster-robust one, used without this model, stands for the misfit that ``Sigma`` (its edge
biases included) now describes. What no parameter explains in a tared force is
:data:`TARED_FORCE_BIAS_SD`. ``trirod bench estimation --case coverage`` measures how often
the 95 % intervals cover the twin's truth.

Pure functions; the parameter derivatives cost one warm solve (~0.4 ms) per robot parameter.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..errors import InvalidRequest, NotConverged
from ..imaging.camera import Camera, with_pose
from ..imaging.render import hermite_upsample
from ..mechanics.config import RobotConfig
from ..mechanics.sensitivity import sensitivities
from ..mechanics.solver import Equilibrium, solve
from ..tolerances import DESIGN_SPREAD
from . import geometric as geo

EDGE_BIAS_SD = (0.5, 0.9)
"""Standard deviations of the sub-pixel edges' bias per rod and camera [px]: the offset of the
observed centreline (the edges' midpoint) along the image normal, constant, and its change
from the rod's base to its tip. Shading moves the edges (the lamp beside the camera, the
specular stripe, the blur): on the twin at the exact model (truth = nominal, seeds 100 to
102, 15 poses over the box) the residuals at the true state are such a pattern, 0.54 px and
0.86 px RMS (0.28 and 0.90 px with the second image formation), steady from pose to pose
(0.07 and 0.3 px), 0.17 px left around it. Not a parameter of the robot: a calibration's
camera poses take it up at its poses, and an absolute estimate's joints or force follow it."""

TARED_FORCE_BIAS_SD = (0.002, 0.001)
"""Standard deviations of a tared 3-D force's error that no parameter explains, relative to
|f|: along the force and across it (per component). Set first on what the tared estimate left
at the exact model on the twin (0.35 % RMS along the force, 0.1 % across), most of which was
the warp's misplaced feet (:func:`.photometric._loaded_feet`): with them fixed, the clean
twin's pairs of the lab benchmark leave 0.12 % RMS along the force on the paper's cameras
(0.08 % across). Kept for what a lab's images leave beyond the pixel model: the light's
change between the reference and the measurement, the shading of a bent rod, the clutter
under the band (the lab scenes: 0.50 % RMS along, 0.21 % across on the paper's cameras;
their fz bands hold 97 % with it). On clean images the bands over-cover (``trirod bench
estimation --case coverage``: rms z 0.70)."""
TARED_FZ_BIAS_SD = 0.004
"""The same for fz estimated alone, relative to |fz|: 0.35 % RMS at the exact model, and an
EI calibration (from 3-D estimates) takes up the 3-D estimate's mean, not this one's (after
the paper case's calibration on the twin, fz alone is +0.3 % off on average)."""


BIAS_ROD_WIDTH_PX = 7.9
"""The rods' width in the images :data:`TARED_FORCE_BIAS_SD` was measured on [px] (the paper's
2560 x 1920 cameras at the robot's middle)."""


def tared_force_bias(force: np.ndarray, *, z_only: bool = False, rod_width_px: float | None = None) -> np.ndarray:
    """Covariance (3, 3) [N^2] of :data:`TARED_FORCE_BIAS_SD` at the force ``force`` [N]:
    ``|f|^2 (s_along^2 u u^T + s_across^2 (I - u u^T))``, ``u = f / |f|``; ``z_only``: fz
    alone, ``(TARED_FZ_BIAS_SD fz)^2`` in the last entry.

    ``rod_width_px``: the rods' width in these cameras' images. The image formation moves a
    rod's image by a fraction of a pixel, and the load's displacement in pixels shrinks with
    the cameras' resolution, so the relative floor grows as ``BIAS_ROD_WIDTH_PX /
    rod_width_px`` on coarser cameras (never below the measured one). On the lab benchmark's
    scenes (the webcams' rods 2.6 to 4.4 px wide) the tared forces' error along the force is
    0.82 % RMS on the webcams, against 0.50 % with the paper's cameras (their clean pairs:
    0.52 % and 0.12 %)."""
    f = np.asarray(force, float)
    scale = 1.0 if rod_width_px is None else max(1.0, BIAS_ROD_WIDTH_PX / max(float(rod_width_px), 1e-3))
    if z_only:
        out = np.zeros((3, 3))
        out[2, 2] = (scale * TARED_FZ_BIAS_SD * f[2]) ** 2
        return out
    n = float(np.linalg.norm(f))
    if n == 0.0:
        return np.zeros((3, 3))
    uu = np.outer(f, f) / n**2
    along, across = TARED_FORCE_BIAS_SD
    return (scale * n) ** 2 * (along**2 * uu + across**2 * (np.eye(3) - uu))


CAMERA_ROTATION, CAMERA_TRANSLATION, CAMERA_FOCAL = 0, 1, 2
"""Kinds of camera parameters: a small rotation of the camera frame about the optical
centre (``X_cam -> dR X_cam``) [rad], a translation of the camera frame (``X_cam -> X_cam +
dt``) [m], the focal length (fx and fy together, relative). The same parametrisation as the
calibration's refinement of the camera poses (:func:`model.estimation.calibrate_offsets`)."""


@dataclass(frozen=True)
class Parameter:
    """One parameter of the model (robot or camera) that an estimate depends on."""

    name: str
    """E.g. ``"joint_offsets[0]"``, ``"base_offsets[1][2]"``, ``"camera[0].rotation[1]"``."""
    field: str
    """The :class:`~model.RobotConfig` field, ``"camera"`` or ``"edge"`` (:data:`EDGE_BIAS_SD`)."""
    index: tuple[int, ...]
    """Into the field's tuple (empty for a scalar); camera: (camera, kind, axis); edge:
    (camera, rod, 0 constant | 1 base-to-tip change)."""
    relative: bool
    """A step multiplies the value by (1 + step) (moduli, diameter, masses, EI scale, focal)."""
    design_sd: float
    """One standard deviation of the design spread (half range / sqrt 3) [m, rad or relative];
    0 for the EI scale (a calibrated factor, not a manufactured quantity)."""
    step: float
    """Finite-difference step [the parameter's unit]."""


def model_parameters(n_cameras: int) -> tuple[Parameter, ...]:
    """The robot's 28 and each camera's 7 parameters, then each camera's 6 edge biases, in a
    fixed order."""
    s, r3 = DESIGN_SPREAD, math.sqrt(3.0)
    out: list[Parameter] = []

    def add(name, field, index, relative, sd, step=None):
        out.append(Parameter(name, field, index, relative, sd, sd if step is None else step))

    for i in range(3):
        add(f"joint_offsets[{i}]", "joint_offsets", (i,), False, s["joint_offset_rad"] / r3)
    add("youngs_modulus", "youngs_modulus", (), True, s["youngs_modulus_rel"] / r3)
    add("rod_diameter", "rod_diameter", (), True, s["rod_diameter_rel"] / r3)
    add("stiffness_scale", "stiffness_scale", (), True, 0.0, 0.01)
    add("platform_mass", "platform_mass", (), True, s["platform_mass_rel"] / r3)
    for i in range(3):
        add(f"rod_length_offsets[{i}]", "rod_length_offsets", (i,), False, s["rod_length_m"] / r3)
    for name in ("base_offsets", "attachment_offsets"):
        for i in range(3):
            for j in range(3):
                add(f"{name}[{i}][{j}]", name, (i, j), False, s["attachment_m"] / r3)
    for c in range(n_cameras):
        for a in range(3):
            add(f"camera[{c}].rotation[{a}]", "camera", (c, CAMERA_ROTATION, a), False, s["camera_rotation_rad"] / r3)
        for a in range(3):
            add(f"camera[{c}].translation[{a}]", "camera", (c, CAMERA_TRANSLATION, a), False,
                s["camera_position_m"] / r3)
        add(f"camera[{c}].focal", "camera", (c, CAMERA_FOCAL, 0), True, s["focal_rel"] / r3)
    for c in range(n_cameras):
        for i in range(3):
            add(f"camera[{c}].edge[{i}]", "edge", (c, i, 0), False, EDGE_BIAS_SD[0], 1.0)
            add(f"camera[{c}].edge_slope[{i}]", "edge", (c, i, 1), False, EDGE_BIAS_SD[1], 1.0)
    return tuple(out)


@dataclass(frozen=True, eq=False)
class ModelUncertainty:
    """Covariance of the model's parameter errors (truth minus model) in :func:`model_parameters`."""

    parameters: tuple[Parameter, ...]
    covariance: np.ndarray
    """(P, P) [units of the parameters: m, rad, relative], read-only."""
    source: str
    """Where it comes from (design spread, or the calibration that left it)."""

    def __post_init__(self) -> None:
        c = np.array(self.covariance, dtype=float)
        if c.shape != (len(self.parameters),) * 2 or not np.all(np.isfinite(c)):
            raise InvalidRequest(f"covariance: expected a finite ({len(self.parameters)}, {len(self.parameters)}) "
                                 f"matrix, got shape {c.shape}")
        c = 0.5 * (c + c.T)
        c.flags.writeable = False
        object.__setattr__(self, "covariance", c)

    @property
    def n_cameras(self) -> int:
        return sum(1 for p in self.parameters if p.field == "camera") // 7

    @property
    def sd(self) -> np.ndarray:
        """Marginal standard deviations (P,)."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    def table(self) -> dict[str, float]:
        """Marginal standard deviation per parameter name."""
        return {p.name: float(s) for p, s in zip(self.parameters, self.sd)}


def uncertainty_to_dict(u: ModelUncertainty) -> dict:
    """A JSON-ready form: ``{"parameters": [names], "covariance": [[...]], "source": str}``
    (SI units of each parameter; the order of :func:`model_parameters`)."""
    return {"parameters": [p.name for p in u.parameters], "covariance": np.asarray(u.covariance).tolist(),
            "source": u.source}


def uncertainty_from_dict(data: object, n_cameras: int) -> ModelUncertainty:
    """The inverse of :func:`uncertainty_to_dict`, checked: the parameters must be those of
    ``n_cameras`` cameras in order, the covariance symmetric positive semi-definite."""
    if not isinstance(data, dict) or not {"parameters", "covariance", "source"} <= set(data):
        raise InvalidRequest("model uncertainty: expected an object with parameters, covariance and source")
    params = model_parameters(int(n_cameras))
    names = [p.name for p in params]
    if list(data["parameters"]) != names:
        raise InvalidRequest(f"model uncertainty: its parameters are not those of {n_cameras} cameras "
                             f"({len(data['parameters'])} given, {len(names)} expected)")
    try:
        c = np.asarray(data["covariance"], dtype=float)
    except (TypeError, ValueError):
        raise InvalidRequest("model uncertainty: covariance is not a matrix of numbers") from None
    if c.shape != (len(names),) * 2 or not np.all(np.isfinite(c)) or not np.allclose(c, c.T, atol=1e-18, rtol=1e-9):
        raise InvalidRequest(f"model uncertainty: covariance must be a finite symmetric {len(names)} x {len(names)} matrix")
    if np.min(np.linalg.eigvalsh(0.5 * (c + c.T))) < -1e-12 * max(float(np.max(np.abs(np.diag(c)))), 1e-30):
        raise InvalidRequest("model uncertainty: covariance is not positive semi-definite")
    return ModelUncertainty(params, c, str(data["source"]))


def design_uncertainty(n_cameras: int) -> ModelUncertainty:
    """The design spread of every parameter, independent (a model that was not calibrated)."""
    params = model_parameters(n_cameras)
    return ModelUncertainty(params, np.diag([p.design_sd**2 for p in params]),
                            "design spread (design.md section 8): the model is not calibrated")


def perturbed_config(config: RobotConfig, parameter: Parameter, delta: float) -> RobotConfig:
    """``config`` with one robot parameter stepped by ``delta``."""
    base = getattr(config, parameter.field)
    if not parameter.index:
        return config.replace(**{parameter.field: base * (1.0 + delta) if parameter.relative else base + delta})
    a = np.array(base, dtype=float)
    a[parameter.index] = a[parameter.index] * (1.0 + delta) if parameter.relative else a[parameter.index] + delta
    return config.replace(**{parameter.field: tuple(map(tuple, a)) if a.ndim == 2 else tuple(a)})


def perturbed_camera(camera: Camera, parameter: Parameter, delta: float) -> Camera:
    """``camera`` with one of its parameters stepped by ``delta`` (see :data:`CAMERA_ROTATION`)."""
    _, kind, axis = parameter.index
    if kind == CAMERA_FOCAL:
        K = camera.K.copy()
        K[0, 0] *= 1.0 + delta
        K[1, 1] *= 1.0 + delta
        return replace(camera, K=K)
    v = np.zeros(3)
    v[axis] = delta
    if kind == CAMERA_ROTATION:
        dR, _ = cv2.Rodrigues(v)
        return with_pose(camera, dR @ camera.R_cam_world, dR @ camera.tvec)
    return with_pose(camera, camera.R_cam_world, camera.tvec + v)


def _points(eq: Equilibrium, subdivide: int) -> np.ndarray:
    if subdivide <= 1:
        return np.asarray(eq.rod_points)
    return hermite_upsample(np.asarray(eq.rod_points), np.asarray(eq.rod_frames)[..., :, 2],
                            np.asarray(eq.arc_length), subdivide)


def _upsample_linear(a: np.ndarray, k: int) -> np.ndarray:
    """Linear interpolation along axis 1 (solver nodes), k points per interval."""
    if k <= 1:
        return a
    u = (np.arange(k) / k).reshape((1, 1, k) + (1,) * (a.ndim - 2))
    seg = (1 - u) * a[:, :-1, None] + u * a[:, 1:, None]
    return np.concatenate([seg.reshape((a.shape[0], -1) + a.shape[2:]), a[:, -1:]], axis=1)


@functools.lru_cache(maxsize=512)
def _stepped_config(config: RobotConfig, parameter: Parameter) -> RobotConfig:
    return perturbed_config(config, parameter, parameter.step)


def _solve_stepped(config: RobotConfig, parameter: Parameter, eq: Equilibrium) -> Equilibrium:
    cfg = _stepped_config(config, parameter)
    e = solve(cfg, eq.q, eq.force, eq.moment, initial=eq)
    if not e.converged:
        raise NotConverged(f"the model with {parameter.name} stepped has no equilibrium ({e.message})")
    return e


def node_derivatives(config: RobotConfig, cameras: Sequence[Camera], eq: Equilibrium, subdivide: int,
                     parameters: Sequence[Parameter]) -> list[np.ndarray]:
    """d(projected rod node)/d(parameter) per camera, (3, M, 2, P) [px per unit], at ``eq``
    (its joints and wrench held), nodes Hermite-interpolated ``subdivide`` per solver interval
    as :func:`model.estimation.geometric.evaluate` makes them."""
    cams = list(cameras)
    P0 = _points(eq, subdivide)
    pix0 = [c.project(P0) for c in cams]
    out = [np.zeros(p.shape + (len(parameters),)) for p in pix0]
    for k, par in enumerate(parameters):
        if par.field == "edge":
            c, rod, order = par.index
            if c < len(cams):
                M = pix0[c].shape[1]
                w = np.ones(M) if order == 0 else np.linspace(-0.5, 0.5, M)
                out[c][rod, :, :, k] = geo._normals(pix0[c])[rod] * w[:, None]
            continue
        if par.field == "camera":
            c = par.index[0]
            if c < len(cams):
                out[c][..., k] = (perturbed_camera(cams[c], par, par.step).project(P0) - pix0[c]) / par.step
            continue
        Pk = _points(_solve_stepped(config, par, eq), subdivide)
        for c, cam in enumerate(cams):
            out[c][..., k] = (cam.project(Pk) - pix0[c]) / par.step
    return out


def _force_response(eq: Equilibrium, cameras: Sequence[Camera], subdivide: int,
                    dP: np.ndarray | None = None) -> list[np.ndarray]:
    """d(projected rod nodes)/d(force) per camera (3, M, 2, 3) [px/N] at ``eq``; ``dP``: the
    nodes' own (3, M, 3, 3) [m/N] if already had (:func:`_node_force_response`)."""
    if dP is None:
        dP = _node_force_response(eq, subdivide)
    P = _points(eq, subdivide)
    return [np.einsum("rmij,rmjk->rmik", cam.project_with_jacobian(P)[1], dP) for cam in cameras]


def _node_force_response(eq: Equilibrium, subdivide: int) -> np.ndarray:
    return _upsample_linear(np.asarray(sensitivities(eq).drods_dforce), subdivide)  # (3, M, 3, 3)


def displacement_derivatives(config: RobotConfig, cameras: Sequence[Camera], eq: Equilibrium, subdivide: int,
                             parameters: Sequence[Parameter]) -> list[np.ndarray]:
    """d/d(parameter) of the projected rod nodes' response to the external force, per camera
    (3, M, 2, 3, P) [px/N per unit], at the unloaded ``eq``: what a tared estimate depends on.
    A force ``f`` moves the nodes by ``D f`` in the model; a parameter off by ``dp`` changes
    that by ``(T dp) f`` with this ``T``."""
    cams = list(cameras)
    dP = _node_force_response(eq, subdivide)
    base = _force_response(eq, cams, subdivide, dP)
    out = [np.zeros(b.shape + (len(parameters),)) for b in base]
    for k, par in enumerate(parameters):
        if par.field == "edge":
            continue  # a bias of the edges cancels in a tared estimate
        if par.field == "camera":
            c = par.index[0]
            if c < len(cams):  # the same nodes' response, seen by the stepped camera
                stepped = perturbed_camera(cams[c], par, par.step)
                out[c][..., k] = (_force_response(eq, [stepped], subdivide, dP)[0] - base[c]) / par.step
            continue
        for c, r in enumerate(_force_response(_solve_stepped(config, par, eq), cams, subdivide)):
            out[c][..., k] = (r - base[c]) / par.step
    return out


def joint_displacement_derivatives(config: RobotConfig, cameras: Sequence[Camera], eq: Equilibrium, subdivide: int,
                                   step: float = 1e-3) -> list[np.ndarray]:
    """As :func:`displacement_derivatives` for the joints (3, M, 2, 3, 3) [px/N per rad]: a
    tared estimate uses the model at its reference's estimated joints."""
    cams = list(cameras)
    base = _force_response(eq, cams, subdivide)
    out = [np.zeros(b.shape + (3,)) for b in base]
    for j in range(3):
        q = np.array(eq.q, float)
        h = step if q[j] + step <= config.joint_max else -step
        q[j] += h
        e = solve(config, q, eq.force, eq.moment, initial=eq)
        if not e.converged:
            raise NotConverged(f"the model with joint {j + 1} stepped has no equilibrium ({e.message})")
        for c, r in enumerate(_force_response(e, cams, subdivide)):
            out[c][..., j] = (r - base[c]) / h
    return out


def model_gain(J: np.ndarray, w: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``G = (J^T W J)^-1 J^T W S`` (n, P): how a weighted least-squares estimate with
    Jacobian ``J`` (N, n) and weights ``w`` (N,) moves per unit error of the model's
    parameters (truth minus model), ``S`` (N, P) being the residuals' derivatives with respect
    to the model's parameters (r ~ J dx + S (p_model - p_true)). Raises
    :class:`numpy.linalg.LinAlgError` if ``J^T W J`` is singular."""
    Jw = J * w[:, None]
    return np.linalg.solve(Jw.T @ J, Jw.T @ S)


def propagate(gain: np.ndarray, uncertainty: ModelUncertainty) -> np.ndarray:
    """Covariance ``G Sigma G^T`` of an estimate from the model's parameter errors."""
    return gain @ uncertainty.covariance @ gain.T


# --- what a calibration leaves -----------------------------------------------------------------


def after_calibration(prior: ModelUncertainty, blocks: Sequence[tuple[np.ndarray, np.ndarray]],
                      fitted: Sequence[int], prior_sd: np.ndarray, source: str) -> ModelUncertainty:
    """The uncertainty left by a (linearised) least-squares calibration.

    ``blocks``: per calibration image set, ``(S, w)``: the residuals' derivatives (N, P) with
    respect to every parameter and their robust weights (N,). ``fitted``: the indices of the
    parameters the calibration fits (the others are held at their values), with the fit's
    prior standard deviations ``prior_sd`` (its regularisation; inf: none). The calibration
    answers an error ``dp`` with ``dc = K dp``, ``K = (sum S_c^T W S_c + diag(1/prior_sd^2))^-1
    sum S_c^T W S``; what is left is ``(I - E K) dp``, of covariance ``(I - E K) Sigma (I - E K)^T``.
    """
    fitted = list(fitted)
    P = len(prior.parameters)
    H = np.diag(1.0 / np.asarray(prior_sd, float) ** 2)
    B = np.zeros((len(fitted), P))
    for S, w in blocks:
        Sc = S[:, fitted] * w[:, None]
        H += Sc.T @ S[:, fitted]
        B += Sc.T @ S
    K = np.linalg.solve(H, B)
    M = np.eye(P)
    M[fitted] -= K
    return ModelUncertainty(prior.parameters, M @ prior.covariance @ M.T, source)


def after_stiffness(prior: ModelUncertainty, loads: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                    source: str) -> ModelUncertainty:
    """The uncertainty left by the EI calibration from known loads (``calibrate_stiffness``).

    ``loads``: per calibration load, ``(f, G, C)``: the known force (3,) [N], the tared 3-D
    estimate's model gain (3, P) and its noise covariance (3, 3). The calibration scales EI by
    the least-squares ratio of the known to the estimated forces: to first order it changes
    the EI scale by ``a dp + n`` with ``a = -sum f^T G / sum |f|^2`` and the noise term ``n`` of
    variance ``sum f^T C f / (sum |f|^2)^2``; the error of the EI scale left is ``dp_s - (a dp + n)``.
    """
    names = [p.name for p in prior.parameters]
    s = names.index("stiffness_scale")
    P = len(names)
    norm = sum(float(f @ f) for f, _, _ in loads)
    if norm <= 0:
        return prior
    a = -sum(np.asarray(f) @ np.asarray(G) for f, G, _ in loads) / norm
    var_n = sum(float(np.asarray(f) @ np.asarray(C) @ np.asarray(f)) for f, _, C in loads) / norm**2
    M = np.eye(P)
    M[s] -= a
    cov = M @ prior.covariance @ M.T
    cov[s, s] += var_n
    return ModelUncertainty(prior.parameters, cov, source)


def default_uncertainty(config: RobotConfig, cameras: Sequence[Camera]) -> ModelUncertainty:
    """The uncertainty an estimate assumes when it is given none."""
    return design_uncertainty(len(cameras))


def parameter_errors(true_config: RobotConfig, true_cameras: Sequence[Camera], config: RobotConfig,
                     cameras: Sequence[Camera]) -> np.ndarray:
    """The errors (truth minus model) of a model's parameters (:func:`model_parameters`) when
    the truth is known (the twin's): what ``G dp`` turns into an estimate's error. The edges'
    biases are not the robot's: 0."""
    out = []
    for par in model_parameters(len(cameras)):
        if par.field == "edge":
            out.append(0.0)  # not the robot's: unknown, counted as none
            continue
        if par.field == "camera":
            c, kind, axis = par.index
            t, m = true_cameras[c], cameras[c]
            if kind == CAMERA_FOCAL:
                out.append(t.fx / m.fx - 1.0)
                continue
            dR = t.R_cam_world @ m.R_cam_world.T  # X_cam_true = dR X_cam_model + dt
            if kind == CAMERA_ROTATION:
                out.append(float(cv2.Rodrigues(dR)[0].ravel()[axis]))
            else:
                out.append(float((t.tvec - dR @ m.tvec)[axis]))
            continue
        a, b = np.asarray(getattr(true_config, par.field), float), np.asarray(getattr(config, par.field), float)
        if par.index:
            a, b = a[par.index], b[par.index]
        out.append(float(a / b - 1.0) if par.relative else float(a - b))
    return np.array(out)
