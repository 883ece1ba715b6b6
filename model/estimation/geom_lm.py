"""The ``geom-lm`` method behind the estimation front end (:mod:`.api`): geometric
residuals (sub-pixel rod edges) fitted by robust Levenberg-Marquardt on the model's analytic
sensitivities, with a covariance; tared force fits refined photometrically.

Both functions have the signature every method has (see :data:`.api.METHODS`): an
:class:`~.observe.Observation`, the nominal configuration, the joints, keyword options.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..imaging.camera import Camera
from ..mechanics.geometry import arm_geometry
from ..mechanics.config import RobotConfig
from ..errors import InvalidRequest, NotConverged
from ..mechanics.solver import Equilibrium, solve
from . import geometric as geo
from ._image_kernels import segment_clearance
from .camera_motion import MOVED_SHIFT_PX, apparent_motion_note, camera_motion_test, image_shift, moved_cameras
from .observe import Observation
from .results import Cancelled, ForceEstimate, JointEstimate
from . import uncertainty as unc
from .uncertainty import ModelUncertainty


@dataclass(frozen=True)
class GeomOptions:
    """Settings of the geometric estimator."""

    huber_px: float = 1.5
    """Huber scale of the absolute fits (joints) [px]."""
    tare_huber_px: float = 0.25
    """Huber scale of tared force fits (residual noise ~0.05 px) [px]."""
    photometric: bool = True
    """Tared force: refine the geometric estimate on all rod pixels (photometric, near the CRB)."""
    tare_window_px: float = 5.0
    """Edge search reach beyond the rod's half width in force fits [px] (the model is close)."""
    max_nfev: int = 30
    max_rms_px: float = 2.5
    """An absolute fit with a larger RMS residual is flagged unreliable [px]."""
    min_explained: float = 0.7
    """Fraction of the observed rod pixels within 12 px of the fitted model."""
    model_covariance: bool = True
    """Add the covariance from the model's parameter errors to every estimate's (``G Sigma G^T``,
    :mod:`.uncertainty`): what the images cannot tell (an uncalibrated model's joint offsets,
    camera poses and rod geometry; after a calibration, what it left), to the pixel noise's
    (Gauss-Newton) covariance; a tared force adds :data:`.uncertainty.TARED_FORCE_BIAS_SD`.
    False: the images' covariance only (cluster-robust for absolute fits). Costs ~30 warm
    solves per estimate (the tracker reuses a joint estimate's within 2 deg; a tared force's
    derivatives are cached with its reference)."""
    model_uncertainty: ModelUncertainty | None = None
    """``Sigma``: the covariance of the model's parameter errors (``ModelCalibration.uncertainty``
    after :func:`~model.estimation.calibrate_model`); None: :func:`.uncertainty.default_uncertainty`
    of the configuration and cameras."""
    min_nodes_per_rod: int = 4
    min_rod_fraction: float = 0.5
    """A camera sees a rod well when its edges are found at this fraction of the nodes the camera
    expects (at least ``min_nodes_per_rod``); an absolute fit needs each rod seen well in one
    camera at least (the parts a camera lost are notes)."""
    min_rod_fraction_all: float = 0.3
    """Each rod's edges must be found at this fraction of its expected nodes over all cameras
    together (less: the estimate is unreliable)."""
    max_load_rms_ratio: float = 0.45
    """Joints (the unloaded robot): flagged as loaded when a force freed at the solution lowers
    the RMS residual below this fraction of the zero-force fit's (and is at least
    ``min_load_n``): e.g. a loaded image given as the unloaded reference. On the twin an
    unloaded robot gives ratios of 0.55 to 1 (uncalibrated model) or 0.84 to 1 (calibrated),
    a 20 g load 0.1 to 0.37 with a model that fits (calibrated, or exact); an uncalibrated
    model's own misfit hides loads up to about 50 g. 0 disables the test."""
    min_load_n: float = 0.05
    """Smallest freed force [N] the load test reports."""
    max_joint_shift_deg: float = 1.5
    """Absolute force at given joints: flagged when freeing the joints moves one by more
    than this [deg] (the joints given are not those of the images)."""
    check_joint_shift: bool = True
    """Absolute force: make that check (a second fit, about half an estimate's cost); a tracker
    of untared forces makes it on its first frame and then every few, or when the joints move."""
    reuse_start_gain: bool = False
    """Absolute force from a ``start``: take the model's gain (the model uncertainty's part of the
    covariance, a fifth of a tracked frame's cost) from that estimate instead of anew; the
    untared tracker does on the frames it does not check."""
    max_foreign_area: float = 1.0
    """Absolute fits: bright area near the rods (beyond the first ``foreign_skip`` of their
    length, where servos, horns or a base plate the model does not draw may shine) that the
    model (rods, arms, sphere, base, ``foreign_margin_m`` around them) does not explain, as a
    fraction of the rods' own projected area, above which a camera's view is flagged (a
    foreign object; a hand-sized one across the rods gives 2 to 4 on the twin, clean images 0)."""
    foreign_skip: float = 0.2
    """Fraction of each rod's length from its base left out of the foreign-object band."""
    foreign_margin_m: float = 0.003
    """Margin around the model's parts for the foreign-object test [m at the robot]."""
    foreign_band_m: float = 0.015
    """The foreign-object test looks within this distance of the model's rods [m]."""
    blur_sigmas: tuple | None = None
    """Per camera, the optics' blur sigma [px] the precise measurement holds (None: measured in
    each fit, :func:`.geometric.blur_sigmas`); a tracker passes the last frame's."""
    precise_first: bool = False
    """Measure with the rods' profiles from the first anchor (a start within a few tenths of
    a pixel, as a tracked frame's), not only once the cheap edges have converged."""
    precise_reanchor_px: float = geo.PRECISE_REANCHOR_PX
    """The model's motion [px] after which the rods are measured precisely again at the new
    solution (a tracker passes :data:`.geometric.TRACKED_REANCHOR_PX`)."""
    calibrated: bool | None = None
    """Whether the model and the cameras were calibrated together (its errors then small):
    a camera's motion of 0.07 deg is a knock; uncalibrated, only beyond 0.35 deg (the design
    spread looks like 0.3 deg). None: when ``model_uncertainty`` is given or the configuration
    has calibrated offsets."""
    check_camera_motion: bool = True
    """Flag a camera moved after its calibration (joints: :func:`.camera_motion.camera_motion_test`)
    or since the unloaded reference (a tared force: :func:`.camera_motion.image_shift`)."""


def _near_parts(eq: Equilibrium, cam: Camera, pixels: np.ndarray, margin: float = 6.0) -> np.ndarray:
    """Which image points (K, 2) lie on the model's arms or sphere (plus ``margin`` px)."""
    A, B = arm_geometry(eq.config, eq.q)
    pa, pb = cam.project(A), cam.project(B)
    arm_r = geo.ARM_RADIUS * cam.fx / np.maximum(cam.depth(0.5 * (A + B)), 1e-3)
    near = segment_clearance(pixels, pa, pb, arm_r) < margin
    c = np.asarray(eq.platform_position)
    sph_r = eq.config.platform_radius * cam.fx / max(float(cam.depth(c)), 1e-3)
    near |= np.linalg.norm(pixels - cam.project(c[None])[0], axis=1) < sph_r + margin
    return near


def lost_spans(ok: np.ndarray, expected: np.ndarray, *, min_fraction: float = 0.05) -> list[tuple[float, float]]:
    """The runs of a rod's nodes that were expected (``expected``, (M,) bool) but whose edges
    were not found (``ok``), as (start, end) fractions of the rod's length from its base;
    runs shorter than ``min_fraction`` of the rod (9 mm) are left out (single nodes come and go)."""
    M = ok.size
    missing = expected & ~ok
    spans, k = [], 0
    while k < M:
        if not missing[k]:
            k += 1
            continue
        j = k
        while j + 1 < M and (missing[j + 1] or not expected[j + 1]) and not ok[j + 1]:
            j += 1
        if (j - k + 1) / max(M - 1, 1) >= min_fraction:
            spans.append((k / (M - 1), j / (M - 1)))
        k = j + 1
    return spans


def _reliability(fit: geo.FitResult, obs: Observation, opts: GeomOptions, *, absolute: bool,
                 chamfer: bool = True) -> tuple[list[str], list[str]]:
    """Reasons to distrust a geometric fit (empty: reliable), and notes on what the images
    lacked that the fit did without.

    A rod hidden in one camera (a finger, a cable, out of view) is a note naming the camera,
    the rod and the part of it; the estimate uses the rest. It is a reason only when a rod is
    seen at too few of its nodes over all cameras together, or in too few cameras to be placed
    in 3-D (an absolute fit needs each rod in two views; a tared fit, at its reference's nodes)."""
    reasons: list[str] = []
    notes: list[str] = []
    if fit.eq is None:
        return [fit.message], notes
    if not fit.success:
        reasons.append(f"the fit did not converge ({fit.message})")
    if absolute and fit.rms_px > opts.max_rms_px:
        reasons.append(f"RMS residual {fit.rms_px:.2f} px > {opts.max_rms_px} px (model and image disagree)")
    if fit.residuals is not None and fit.selection is not None:
        n_cam = len(obs.views)
        ok = fit.residuals.ok.reshape(n_cam, 3, -1)
        sel = np.stack(fit.selection.use)
        for i in range(3):
            n_i, e_i = int(ok[:, i].sum()), int(sel[:, i].sum())
            seen_in = 0
            for ci, view in enumerate(obs.views):
                n_c, e_c = int(ok[ci, i].sum()), int(sel[ci, i].sum())
                if e_c >= opts.min_nodes_per_rod and n_c >= opts.min_rod_fraction * e_c:
                    seen_in += 1
                for a, b in lost_spans(ok[ci, i], sel[ci, i]):
                    notes.append(f"camera {view.camera.name!r}: rod {i + 1} hidden from {100 * a:.0f} to "
                                 f"{100 * b:.0f} % of its length (an object in front, or out of view)")
            if n_i < opts.min_nodes_per_rod or n_i < opts.min_rod_fraction_all * max(e_i, 1):
                reasons.append(f"rod {i + 1} is seen at only {n_i} of {e_i} nodes over all cameras "
                               "(occluded or out of view)")
            elif absolute and seen_in == 0:
                reasons.append(f"rod {i + 1} is seen well in no camera (at most {opts.min_rod_fraction:.0%} of "
                               "its nodes in each): too little to place it")
    if not chamfer:
        return reasons, notes
    # the reverse chamfer at the solution: observed rods the model does not explain (a fit in a
    # wrong basin); pixels on the model's arms and sphere (their highlights) left out
    mv = geo.evaluate(fit.eq.config, geo.Parameters((0, 1, 2), np.concatenate([fit.eq.q, fit.eq.force])),
                      np.asarray(fit.eq.q), obs, initial=fit.eq, jacobian=False)
    if mv is not None:
        r, _ = geo.coarse_residuals(mv, obs, reverse_weight=1.0, forward=False)
        start = 0
        for ci, view in enumerate(obs.views):
            rev = r[start:start + len(view.rod_pixels)]
            start += len(view.rod_pixels)
            rev = rev[~_near_parts(fit.eq, view.camera, view.rod_pixels)]
            if rev.size and np.mean(rev < 12.0) < opts.min_explained:
                reasons.append(f"camera {view.camera.name!r}: {100 * np.mean(rev >= 12.0):.0f} % of the observed "
                               "rod pixels are far from the model (wrong configuration or unknown object)")
    for view in obs.views:
        share = _foreign_share(fit.eq, view, opts)
        if share > opts.max_foreign_area:
            notes.append(f"camera {view.camera.name!r}: a bright object near the rods that the model does not "
                         f"explain ({100 * share:.0f} % of the rods' area)")
    return reasons, notes


def _foreign_share(eq: Equilibrium, view, opts: GeomOptions) -> float:
    """Bright area within ``foreign_band_m`` of the model's rods that none of the model's parts
    (plus ``foreign_margin_m``) explains, over the rods' projected area (coarse pixels).

    The model's parts are drawn thickened with OpenCV's polylines, lines and circles at the
    coarse resolution (a few draws instead of silhouettes and distance transforms: the test
    runs on every tracked frame)."""
    from ..imaging.render import Scene, _base_outline

    bright = view.coarse_bright
    if bright.size == 0:
        return 0.0
    h, w = bright.shape
    cam = view.camera
    sx, sy = w / cam.width, h / cam.height
    rods = np.asarray(eq.rod_points)
    z = float(np.median(cam.depth(rods.reshape(-1, 3))))
    s = cam.fx * sx / z  # coarse px per metre at the robot
    margin = opts.foreign_margin_m * s
    shift = 4  # sub-pixel vertices (1/16 coarse px)

    def px(points):
        p = cam.project(np.asarray(points).reshape(-1, 3)).reshape(-1, 2)
        return np.round(((p + 0.5) * (sx, sy) - 0.5) * (1 << shift)).astype(np.int32)

    rods_px = [px(r) for r in rods]
    first = int(round(opts.foreign_skip * (rods.shape[1] - 1)))
    band = np.zeros((h, w), np.uint8)
    cv2.polylines(band, [p[first:] for p in rods_px], False, 1, max(1, int(round(2 * opts.foreign_band_m * s))),
                  cv2.LINE_8, shift)
    known = np.zeros((h, w), np.uint8)
    cv2.polylines(known, rods_px, False, 1, max(1, int(round(eq.config.rod_diameter * s + 2 * margin))),
                  cv2.LINE_8, shift)
    A, B = arm_geometry(eq.config, eq.q)
    arm_w = max(1, int(round(2 * geo.ARM_RADIUS * s + 2 * margin)))
    for a, b in zip(px(A), px(B)):
        cv2.line(known, tuple(int(v) for v in a), tuple(int(v) for v in b), 1, arm_w, cv2.LINE_8, shift)
    c = px(eq.platform_position)[0]
    cv2.circle(known, (int(c[0]), int(c[1])), int(round((eq.config.platform_radius * s + margin) * (1 << shift))),
               1, -1, cv2.LINE_8, shift)
    base = _base_outline(cam, eq.config.actuator_radius, Scene.base_height)  # as the scenes draw it
    base = np.round(((base + 0.5) * (sx, sy) - 0.5) * (1 << shift)).astype(np.int32)
    cv2.fillConvexPoly(known, base, 1, cv2.LINE_8, shift)
    cv2.polylines(known, [base], True, 1, max(1, int(round(2 * margin))), cv2.LINE_8, shift)
    foreign = cv2.countNonZero(bright & band & (1 - known))
    seg = np.linalg.norm(np.diff(np.stack(rods_px).astype(float) / (1 << shift), axis=1), axis=-1).sum()
    return float(foreign) / max(float(seg) * eq.config.rod_diameter * s, 1.0)


def _load_test(fit: geo.FitResult, obs: Observation, config: RobotConfig, opts: GeomOptions) -> dict | None:
    """Whether the rods look loaded: from the zero-force solution, one robust Gauss-Newton
    step over the joints and the force on the anchored residuals (nearly linear in the
    parameters: the step is the joints-and-force fit to a fraction of a pixel). A load
    leaves a residual that only a force explains; the model's own misfit (an uncalibrated
    model, the edges' shading bias) is hardly reduced by one. None when it cannot be computed."""
    fr = fit.residuals
    if fit.eq is None or fr is None or not opts.max_load_rms_ratio > 0:
        return None
    params = geo.Parameters((0, 1, 2, 3, 4, 5), np.concatenate([np.asarray(fit.eq.q, float), np.zeros(3)]))
    mv = geo.evaluate(config, params, params.initial(), obs, initial=fit.eq, jacobian=True)
    if mv is None:
        return None
    J = np.concatenate([np.einsum("rmi,rmik->rmk", geo._normals(p), dp).reshape(-1, 6)
                        for p, dp in zip(mv.pix, mv.dpix)])
    ok, r = fr.ok, fr.r
    if int(ok.sum()) < 12:
        return None
    w = np.minimum(1.0, opts.huber_px / np.maximum(np.abs(r[ok]), 1e-12))
    Jk = J[ok]
    try:
        step = -np.linalg.solve((Jk * w[:, None]).T @ Jk, (Jk * w[:, None]).T @ r[ok])
    except np.linalg.LinAlgError:
        return None
    rms0 = float(np.sqrt(np.mean(r[ok] ** 2)))
    rms1 = float(np.sqrt(np.mean((r[ok] + Jk @ step) ** 2)))
    return {"force_n": step[3:].tolist(), "rms_px": rms1, "rms_ratio": rms1 / max(rms0, 1e-12)}


def estimate_joints_geom(obs: Observation, config: RobotConfig, *, q0: np.ndarray, initial: Equilibrium | None,
                         options, progress, should_stop, tolerance) -> JointEstimate:
    """geom-lm joints from ``q0`` (validated by the front end)."""
    t0 = time.perf_counter()
    method = "geom-lm"
    opts = options or GeomOptions()
    if initial is None or initial.config != config or np.any(initial.force != 0) or np.any(initial.moment != 0):
        initial = solve(config, q0)
    elif not np.allclose(initial.q, q0):
        initial = solve(config, q0, initial=initial)  # warm: continuation from the given state
    if not initial.converged:
        raise InvalidRequest(f"q0: the model has no equilibrium there ({initial.message})")
    params = geo.Parameters((0, 1, 2), np.concatenate([q0, np.zeros(3)]))
    try:
        fit = geo.fit(config, obs, params, initial=initial, huber_px=opts.huber_px, max_nfev=opts.max_nfev,
                      should_stop=should_stop, progress=progress, blur=opts.blur_sigmas,
                      precise_first=opts.precise_first, precise_reanchor_px=opts.precise_reanchor_px)
    except geo.Stopped:
        raise Cancelled("joint estimation stopped on request") from None
    reasons, notes = _reliability(fit, obs, opts, absolute=True)
    q = np.asarray(fit.x, float)
    cov_noise = fit.covariance
    cov, tol, gain, motion_model = cov_noise, None, None, None
    u = uncertainty(config, obs.cameras, opts) if opts.model_covariance else None
    S = None
    if u is not None and cov_noise is not None and fit.residuals is not None:
        if tolerance is not None and np.max(np.abs(tolerance[0] - q)) < math.radians(2.0):
            # the tracker's, from a nearby configuration
            tol, gain = tolerance[1], tolerance[2]
            motion_model = tolerance[3] if len(tolerance) > 3 else None
        else:
            gain, S = _model_gain(config, obs, fit, opts.huber_px, len(u.parameters), geo.JOINT_SAMPLING,
                                  with_shifts=True)
            tol = None if gain is None else unc.propagate(gain, u)
        if tol is not None:
            # the pixel noise's own covariance: the misfit (smooth along the rods: edge biases,
            # the model's mismatch) is what the model's covariance carries for the joints. With
            # the misfit's AR(1)-inflated covariance added too, the calibrated joints' 95 %
            # intervals covered 0.98 to 0.99 on the twin (sd 1.4x the error); with the pixel
            # noise alone, 0.97. (An untared force keeps the misfit's: without it 0.90.)
            if fit.covariance_pixel is not None:
                cov_noise = fit.covariance_pixel
            elif fit.covariance_noise is not None:
                cov_noise = fit.covariance_noise
            cov = cov_noise + tol
    motion = None
    if opts.check_camera_motion:
        motion = camera_motion_test(fit, obs, config, opts.huber_px, shifts=S, uncertainty=u,
                                    model_covariance=motion_model)
        if motion is not None and motion_model is None and all("model_covariance" in m for m in motion):
            motion_model = [m["model_covariance"] for m in motion]
    calibrated = opts.calibrated if opts.calibrated is not None else (
        opts.model_uncertainty is not None or config.calibrated)
    for m in moved_cameras(motion, calibrated=calibrated):
        reasons.insert(0, f"camera {m['camera']!r} moved after its calibration (its image by about "
                          f"{math.degrees(m['angle_rad']):.2f} deg): register it again")
    note = apparent_motion_note(motion, calibrated=calibrated)
    if note is not None:
        notes.append(note)
    load = _load_test(fit, obs, config, opts) if not reasons else None
    if load is not None and load["rms_ratio"] < opts.max_load_rms_ratio \
            and np.linalg.norm(load["force_n"]) >= opts.min_load_n:
        f = np.asarray(load["force_n"])
        reasons.append(f"the rods look loaded: a force of {np.round(f, 3).tolist()} N (|f| {np.linalg.norm(f):.2f} N) "
                       f"explains them (RMS {fit.rms_px:.2f} -> {load['rms_px']:.2f} px); joints are estimated "
                       "on the unloaded robot")
    return JointEstimate(
        q=q, converged=fit.success, reliable=not reasons, message="; ".join(reasons) or "ok", reasons=tuple(reasons),
        notes=tuple(notes),
        covariance=cov, method=method, n_solves=fit.n_solves, time_s=time.perf_counter() - t0,
        rms_px=fit.rms_px, n_nodes=fit.n_used, equilibrium=fit.eq,
        tare={"obs": obs, "cache": {}},
        details={"stages": fit.stages, "nodes": fit.selection.counts if fit.selection else {},
                 "inflation": fit.inflation, "coverage": fit.coverage,
                 "tolerance": None if tol is None else (q, tol, gain, motion_model), "load_test": load,
                 "camera_motion": motion,
                 "blur_sigmas": fit.residuals.sigmas if fit.residuals is not None else None,
                 "covariance_noise": cov_noise, "covariance_model": tol, "model_gain": gain},
    )


def uncertainty(config: RobotConfig, cameras, opts: GeomOptions) -> ModelUncertainty:
    """The model's parameter uncertainty an estimate uses (the options', else the default)."""
    u = opts.model_uncertainty if opts.model_uncertainty is not None else unc.default_uncertainty(config, cameras)
    if u.parameters != unc.model_parameters(len(cameras)):
        raise InvalidRequest(f"options.model_uncertainty: made for {u.n_cameras} cameras (model_parameters), the "
                             f"estimate has {len(cameras)}")
    return u


def _huber_weights(r: np.ndarray, huber_px: float) -> np.ndarray:
    return np.minimum(1.0, huber_px / np.maximum(np.abs(r), 1e-12))


def _model_gain(config: RobotConfig, obs: Observation, fit: geo.FitResult, huber_px: float, n_params: int,
                sampling: geo.Sampling, shifts: list[np.ndarray] | None = None, *,
                with_shifts: bool = False):
    """The model gain (n_free, n_params) of a geometric fit (:func:`.uncertainty.model_gain`):
    how its estimate follows errors of the model's parameters; None if it cannot be had.

    ``shifts``: per camera, the nodes' derivatives (3, M, 2, n_params) with respect to the
    parameters (a tared fit: those of the load's displacement); default: those of the absolute
    shape at the solution (:func:`.uncertainty.node_derivatives` of :func:`uncertainty`'s)."""
    fr = fit.residuals
    if fit.eq is None or fr is None or fr.J is None or int(fr.ok.sum()) <= fr.J.shape[1]:
        return None
    eq = fit.eq
    try:
        if shifts is None:
            shifts = unc.node_derivatives(config, obs.cameras, eq, sampling.subdivide,
                                          unc.model_parameters(len(obs.views)))
    except NotConverged:
        return None
    P = geo._upsample_points(eq, sampling.subdivide)
    S = np.concatenate([np.einsum("rmi,rmik->rmk", geo._normals(v.camera.project(P)), d).reshape(-1, n_params)
                        for v, d in zip(obs.views, shifts)])
    ok = fr.ok
    try:
        gain = unc.model_gain(fr.J[ok], _huber_weights(fr.r[ok], huber_px), S[ok])
    except np.linalg.LinAlgError:
        gain = None
    return (gain, S) if with_shifts else gain


def estimate_force_geom(obs: Observation, config: RobotConfig, q: np.ndarray, *, z_only: bool,
                        reference: JointEstimate | None, free_joints: bool, options, progress,
                        should_stop, start: ForceEstimate | None = None) -> ForceEstimate:
    """geom-lm force at joints ``q`` (validated by the front end); ``start``: an untared
    estimate of a frame before, its equilibrium and force the fit's starting point."""
    t0 = time.perf_counter()
    method = "geom-lm"
    opts = options or GeomOptions()
    free = (5,) if z_only else (3, 4, 5)
    if free_joints:
        free = (0, 1, 2) + free
    f0 = np.zeros(3)
    if reference is not None and reference.equilibrium is not None:
        initial = reference.equilibrium
    elif reference is None and start is not None and start.equilibrium is not None and start.equilibrium.converged:
        initial = start.equilibrium  # a warm start: the solver moves it to q and the force
        f0 = np.where(np.isin([3, 4, 5], free), np.asarray(start.force, dtype=float), 0.0)
    else:
        initial = solve(config, q)
    if not initial.converged:
        raise InvalidRequest(f"q: the model has no equilibrium there ({initial.message})")
    params = geo.Parameters(free, np.concatenate([q, f0]))
    sampling = geo.FORCE_SAMPLING
    hw = 0.5 * config.rod_diameter * obs.views[0].camera.fx / float(
        np.median(obs.views[0].camera.depth(np.asarray(initial.rod_points).reshape(-1, 3))))
    window = hw + opts.tare_window_px
    rod_px = image_rod_width_px(obs, initial, config)
    sel = ref = None
    if reference is not None:
        if not np.allclose(reference.q, q, atol=1e-6):
            raise InvalidRequest("reference: estimated at other joints than q (pass q = reference.q)")
        sel, ref = _tare(reference, config, sampling, window)
    try:
        fit = geo.fit(config, obs, params, initial=initial, coarse=False, reference=ref, selection=sel,
                      sampling=sampling, window=window,
                      huber_px=opts.tare_huber_px if ref is not None else opts.huber_px,
                      max_nfev=10 if (ref is not None and opts.photometric) else opts.max_nfev, should_stop=should_stop, progress=progress)
    except geo.Stopped:
        raise Cancelled("force estimation stopped on request") from None
    reasons, notes = _reliability(fit, obs, opts, absolute=ref is None, chamfer=ref is None)
    details = {}
    if ref is not None and opts.check_camera_motion:
        shifts_px = _moved_since_reference(reference, obs, config)
        details["camera_shift_px"] = shifts_px
        for view in obs.views:
            if shifts_px[view.camera.name] is None:
                continue  # too little texture in the room to tell
            du, dv, roll = shifts_px[view.camera.name]
            # the roll's largest displacement: at the image's corner
            moved = max(math.hypot(du, dv), abs(roll) * 0.5 * math.hypot(view.camera.width, view.camera.height))
            if moved > MOVED_SHIFT_PX:
                reasons.insert(0, f"camera {view.camera.name!r} moved since the unloaded reference (its image by "
                                  f"{moved:.1f} px): set the reference again, and register the camera")
    if ref is None and not free_joints and fit.eq is not None and opts.check_joint_shift:  # (also when other checks failed)
        shift = _joint_shift(fit, obs, config, params, opts, sampling, window, should_stop)
        details["joint_shift_deg"] = None if shift is None else shift.tolist()
        if shift is not None and np.max(np.abs(shift)) > opts.max_joint_shift_deg:
            j = int(np.argmax(np.abs(shift)))
            reasons.insert(0, f"the images show other joints than q: freed, joint {j + 1} moves by {shift[j]:+.1f} "
                              f"deg (more than {opts.max_joint_shift_deg} deg)")  # first: the likely cause
    x, cov, n_solves = fit.x, fit.covariance, fit.n_solves
    converged = fit.success
    u = uncertainty(config, obs.cameras, opts) if opts.model_covariance else None
    n_p = 0 if u is None else len(u.parameters)
    shifts = T = None
    if u is not None and ref is not None and fit.eq is not None:
        # tared: the parameters (and the reference's joints) change the load's displacement, (T dp) f
        T = _displacement_derivatives(reference, config, sampling)
        f_fit = params.full(fit.x)[3:]
        shifts = None if T is None else [np.einsum("rmijp,j->rmip", t, f_fit) for t in T]
    gain = None
    photometric = ref is not None and opts.photometric and fit.eq is not None
    reused = (ref is None and start is not None and opts.reuse_start_gain and u is not None
              and isinstance(start.details, dict) and start.details.get("model_gain") is not None
              and np.shape(start.details["model_gain"]) == (3, n_p))
    if reused:  # the last frame's, at nearly the same joints and force
        gain = np.asarray(start.details["model_gain"], dtype=float)[[i - 3 for i in free]]
    elif u is not None and (ref is None or shifts is not None) and not photometric:
        gain = _model_gain(config, obs, fit, opts.tare_huber_px if ref is not None else opts.huber_px,
                           n_p + (3 if ref is not None else 0), sampling, shifts=shifts)
    if photometric:
        from .photometric import refine_force

        ph = refine_force(obs, reference.tare["obs"], config, params, fit.x, reference.equilibrium, sel,
                          sampling=sampling, cache=reference.tare["cache"], shifts=_unit_shifts(T))
        if ph is None:
            reasons.append("the photometric refinement failed (no rod pixels)")
        else:
            # the geometric stage only starts the refinement: its convergence does not matter
            reasons = [r for r in reasons if not r.startswith("the fit did not converge")]
            converged = ph.converged
            if not converged:
                reasons.append(f"the photometric refinement did not settle in {ph.iterations} iterations")
            details["geometric_force"] = params.full(fit.x)[3:].tolist()
            details["photometric"] = {"n_pixels": ph.n_pixels, "rms_dn": ph.rms_dn, "iterations": ph.iterations,
                                      "camera_split": ph.camera_split}
            x, cov, n_solves = ph.x, ph.covariance, n_solves + ph.n_solves
            gain = _at_force(ph.model_gain, params.full(ph.x)[3:])
            details["unit_model_gain"] = ph.model_gain  # per newton: a tracker's next frames reuse it
        if gain is None and u is not None and shifts is not None:  # the geometric stage's, then
            gain = _model_gain(config, obs, fit, opts.tare_huber_px, n_p + 3, sampling, shifts=shifts)
    cov_model = None
    v = params.full(x)
    idx = np.array(free)
    if gain is not None and ref is not None:
        gain, cov_model = _tared_model_covariance(gain, reference, u, v[3:], idx, z_only=z_only, rod_width_px=rod_px)
    elif gain is not None:
        cov_model = unc.propagate(gain, u)
        if fit.covariance_noise is not None:
            cov = fit.covariance_noise  # (as for the joints: the misfit is in the model's part)

    if photometric and ph is not None:
        cov = cov + cameras_misfit(ph, v[3:], free, z_only=z_only, floor=cov_model is not None, rod_width_px=rod_px)

    def embed(c):
        out = np.zeros((6, 6))
        if c is not None:
            out[np.ix_(idx, idx)] = c
        return out

    cov6 = embed(cov) + embed(cov_model)
    if gain is not None:
        details["model_gain"] = np.zeros((6, gain.shape[1]))
        details["model_gain"][idx] = gain
        details["model_gain"] = details["model_gain"][3:]
        details["model_uncertainty"] = u.source
    return ForceEstimate(
        force=v[3:], converged=converged, reliable=not reasons, message="; ".join(reasons) or "ok", reasons=tuple(reasons),
        notes=tuple(notes), covariance=cov6[3:, 3:] if cov is not None else None, method=method,
        n_solves=n_solves, time_s=time.perf_counter() - t0, q=v[:3], tared=ref is not None,
        rms_px=fit.rms_px, equilibrium=fit.eq,
        details={"stages": fit.stages, "inflation": fit.inflation, "coverage": fit.coverage,
                 "covariance_6": cov6 if free_joints else None,
                 "covariance_noise": embed(cov)[3:, 3:] if cov is not None else None,
                 "covariance_model": embed(cov_model)[3:, 3:] if cov_model is not None else None, **details},
    )


TRACK_RMS_GROWTH = 1.25
"""A tracked frame whose photometric RMS exceeds this factor times the last full estimate's
(a hand, a masked rod, a glare the full checks would catch) takes the full estimate instead."""


def track_tared_force(obs: Observation, config: RobotConfig, reference: JointEstimate, last: ForceEstimate, *,
                      z_only: bool, baseline_rms_dn: float, options=None) -> ForceEstimate | None:
    """Tracking at camera rate: the next frame's tared force by the photometric refinement
    alone, started from the last estimate (``last``, tared on ``reference``).

    The full estimate's geometric stage only starts the photometric refinement (its edges set
    the start, its checks the reliability); between consecutive frames the last estimate is
    a better start. So a frame costs the image preparation and one to three Gauss-Newton
    steps on the rod pixels. The frame is accepted only if the refinement settles, its RMS
    intensity residual stays within :data:`TRACK_RMS_GROWTH` of ``baseline_rms_dn`` (the last
    cleanest full estimate's so far: the band of rod
    pixels is fixed by the reference, so the RMS rises where the rods are hidden or something
    else enters) and it moves no more than a rod's width; else None: take the full estimate.
    ``details["tracking"]`` is ``"photometric"``."""
    from .photometric import refine_force

    t0 = time.perf_counter()
    opts = options or GeomOptions()
    ph_last = last.details.get("photometric")
    if not opts.photometric or reference.equilibrium is None or not last.reliable or ph_last is None:
        return None
    free = (5,) if z_only else (3, 4, 5)
    q = np.asarray(reference.q, float)
    params = geo.Parameters(free, np.concatenate([q, np.zeros(3)]))
    sampling = geo.FORCE_SAMPLING
    hw = 0.5 * config.rod_diameter * obs.views[0].camera.fx / float(
        np.median(obs.views[0].camera.depth(np.asarray(reference.equilibrium.rod_points).reshape(-1, 3))))
    sel, _ = _tare(reference, config, sampling, hw + opts.tare_window_px)
    x0 = np.asarray(last.force, float)[[i - 3 for i in free]]
    u = uncertainty(config, obs.cameras, opts) if opts.model_covariance else None
    # the gain per newton varies slowly from frame to frame (the platform moves less than a
    # rod's width between them): the last frame's serves (13 ms a frame saved); a full frame
    # (every ``full_every``) takes it anew
    unit = last.details.get("unit_model_gain") if u is not None else None
    T = _displacement_derivatives(reference, config, sampling) if u is not None and unit is None else None
    ph = refine_force(obs, reference.tare["obs"], config, params, x0, reference.equilibrium, sel,
                      sampling=sampling, cache=reference.tare["cache"], shifts=_unit_shifts(T))
    if ph is not None and unit is not None:
        ph = replace(ph, model_gain=unit)
    if ph is None or not ph.converged or ph.rms_dn > TRACK_RMS_GROWTH * float(baseline_rms_dn):
        return None
    # within the refinement's reach: the platform moved less than a rod's width
    moved = np.asarray(ph.eq.platform_position) - np.asarray(last.equilibrium.platform_position) \
        if last.equilibrium is not None else np.full(3, np.inf)
    if not np.all(np.isfinite(moved)) or float(np.linalg.norm(moved)) > config.rod_diameter:
        return None
    v = params.full(ph.x)
    cov6 = np.zeros((6, 6))
    idx = np.array(free)
    rod_px = image_rod_width_px(obs, reference.equilibrium, config)
    cov6[np.ix_(idx, idx)] = ph.covariance + cameras_misfit(ph, v[3:], free, z_only=z_only,
                                                            floor=ph.model_gain is not None, rod_width_px=rod_px)
    noise, model, gain = cov6[3:, 3:].copy(), None, None
    if ph.model_gain is not None:  # the model's part, as the full estimate has it
        gain, c = _tared_model_covariance(_at_force(ph.model_gain, v[3:]), reference, u, v[3:], idx, z_only=z_only,
                                          rod_width_px=rod_px)
        m6 = np.zeros((6, 6))
        m6[np.ix_(idx, idx)] = c
        model = m6[3:, 3:]
        cov6[3:, 3:] += model
        g6 = np.zeros((6, gain.shape[1]))
        g6[idx] = gain
        gain = g6[3:]
    return ForceEstimate(
        force=v[3:], converged=True, reliable=True, message="ok", reasons=(), covariance=cov6[3:, 3:],
        method="geom-lm", n_solves=ph.n_solves, time_s=time.perf_counter() - t0, q=v[:3], tared=True,
        rms_px=last.rms_px, equilibrium=ph.eq,
        details={"tracking": "photometric", "coverage": last.details.get("coverage"),
                 "photometric": {"n_pixels": ph.n_pixels, "rms_dn": ph.rms_dn, "iterations": ph.iterations,
                                 "camera_split": ph.camera_split},
                 "covariance_6": None, "covariance_noise": noise, "covariance_model": model, "model_gain": gain,
                 "unit_model_gain": ph.model_gain},
    )


def image_rod_width_px(obs: Observation, eq, config: RobotConfig) -> float:
    """The rods' width in the observation's images [px], the mean over the cameras of each
    one's at the median depth of the rods' points of ``eq`` (the tared floor's resolution,
    :func:`.uncertainty.tared_force_bias`)."""
    pts = np.asarray(eq.rod_points).reshape(-1, 3)
    return float(np.mean([config.rod_diameter * v.camera.fx / float(np.median(v.camera.depth(pts)))
                          for v in obs.views]))


def cameras_misfit(ph, force: np.ndarray, free, *, z_only: bool, floor: bool,
                   rod_width_px: float | None = None) -> np.ndarray:
    """What the two cameras' disagreement adds to a photometric estimate's covariance
    (n_free, n_free): the pixel part's excess over the pixel model, ``(scale - 1) C_pix``
    (:func:`.photometric.camera_split`), beyond the floor for what no parameter explains
    (:func:`.uncertainty.tared_force_bias`, in the model's part when ``floor``). The floor
    and the excess describe one misfit (the warp of the reference is not quite the loaded
    image), the floor as measured on the exact-model twin, the excess as this estimate's
    cameras show it: the larger counts, not the sum (the difference's positive part)."""
    n = len(free)
    split = ph.camera_split
    if split is None or split["scale"] <= 1.0:
        return np.zeros((n, n))
    excess = (split["scale"] - 1.0) * np.asarray(ph.covariance, float)
    if floor:
        free = np.asarray(free)
        k = np.flatnonzero(free >= 3)
        f_idx = free[k] - 3
        excess[np.ix_(k, k)] -= unc.tared_force_bias(force, z_only=z_only,
                                                     rod_width_px=rod_width_px)[np.ix_(f_idx, f_idx)]
    lam, V = np.linalg.eigh(0.5 * (excess + excess.T))
    return (V * np.maximum(lam, 0.0)) @ V.T


def _unit_shifts(T: list[np.ndarray] | None) -> list[np.ndarray] | None:
    """The photometric refinement's ``shifts`` from :func:`_displacement_derivatives`: per
    camera (nodes, 2, 3 (P + 3)), per newton of each force component then per parameter."""
    return None if T is None else [t.reshape(t.shape[0] * t.shape[1], 2, -1) for t in T]


def _at_force(unit_gain: np.ndarray | None, force: np.ndarray) -> np.ndarray | None:
    """A tared gain (n, P + 3) at ``force`` [N] from its per-newton parts (n, 3 (P + 3))
    (:func:`_unit_shifts`): the load's displacement, hence the gain, is linear in the force."""
    if unit_gain is None:
        return None
    return np.einsum("njp,j->np", unit_gain.reshape(unit_gain.shape[0], 3, -1), np.asarray(force, float))


def _displacement_derivatives(reference: JointEstimate, config: RobotConfig,
                              sampling: geo.Sampling) -> list[np.ndarray] | None:
    """Per camera, the derivatives (3, M, 2, 3, P + 3) of the load's node displacement per
    newton with respect to the model's parameters and then the joints, at the unloaded
    reference (cached with it)."""
    key = ("displacement_derivatives", sampling.subdivide, config)
    cache = reference.tare["cache"]
    if key not in cache:
        cams = reference.tare["obs"].cameras
        try:
            T = unc.displacement_derivatives(config, cams, reference.equilibrium, sampling.subdivide,
                                             unc.model_parameters(len(cams)))
            Tq = unc.joint_displacement_derivatives(config, cams, reference.equilibrium, sampling.subdivide)
            cache[key] = [np.concatenate([t, tq], axis=-1) for t, tq in zip(T, Tq)]
        except NotConverged:
            cache[key] = None
    return cache[key]


def _tared_model_covariance(gain: np.ndarray, reference: JointEstimate, u: ModelUncertainty, force: np.ndarray,
                            free: np.ndarray, *, z_only: bool, rod_width_px: float | None = None
                            ) -> tuple[np.ndarray, np.ndarray]:
    """A tared force's gain on the model's parameters and its covariance from them, from the
    reference's joints and from what no parameter explains (:func:`.uncertainty.tared_force_bias`
    at ``force`` [N]), over the ``free`` components (indices into joints then force).

    ``gain`` (n, P + 3): on the parameters, then on the joints: the load's displacement is the
    model's at the reference's estimated joints, whose error (estimate minus truth) is the
    reference's own ``G_ref dp + n_ref`` (its model gain and its noise). The force's error is
    then ``(G_p - G_q G_ref) dp - G_q n_ref``: a joint offset, say, moves the reference's
    joints with it and the tared displacement hardly changes. Covariance
    ``G Sigma G^T + G_q C_ref,noise G_q^T`` with ``G = G_p - G_q G_ref``, ``C_ref,noise`` the
    reference's pixel-noise covariance. A reference without
    a model gain (estimated without the model's covariance) counts as independent:
    ``G_p Sigma G_p^T + G_q C_ref G_q^T`` (an upper bound when the two partly cancel)."""
    P = len(u.parameters)
    Gp, Gq = gain[:, :P], gain[:, P:]
    g_ref = reference.details.get("model_gain")
    c_noise = reference.details.get("covariance_noise")
    if g_ref is not None and c_noise is not None and np.shape(g_ref) == (3, P):
        G = Gp - Gq @ np.asarray(g_ref)
        cov = unc.propagate(G, u) + Gq @ np.asarray(c_noise) @ Gq.T
    else:
        c_ref = reference.covariance if reference.covariance is not None else np.zeros((3, 3))
        G, cov = Gp, unc.propagate(Gp, u) + Gq @ np.asarray(c_ref) @ Gq.T
    free = np.asarray(free)
    k = np.flatnonzero(free >= 3)
    f_idx = free[k] - 3
    cov[np.ix_(k, k)] += unc.tared_force_bias(force, z_only=z_only, rod_width_px=rod_width_px)[np.ix_(f_idx, f_idx)]
    return G, cov


def _joint_shift(fit: geo.FitResult, obs: Observation, config: RobotConfig, params: geo.Parameters,
                 opts: GeomOptions, sampling, window: float, should_stop) -> np.ndarray | None:
    """Absolute force fit at given joints: how far the joints move [deg] (3,) when they are
    freed too (joints and force fitted together from the solution); None if that fails."""
    free = geo.Parameters((0, 1, 2, 3, 4, 5), params.full(fit.x))
    try:
        both = geo.fit(config, obs, free, initial=fit.eq, coarse=False, sampling=sampling, window=window,
                       huber_px=opts.huber_px, max_nfev=opts.max_nfev, should_stop=should_stop)
    except geo.Stopped:
        raise Cancelled("force estimation stopped on request") from None
    if both.eq is None:
        return None
    return np.degrees(np.asarray(both.x[:3]) - params.full(fit.x)[:3])


def _moved_since_reference(reference: JointEstimate, obs: Observation, config: RobotConfig) -> dict:
    """Per camera, the room's motion (du, dv [px], roll [rad]) between the reference's images and
    ``obs`` (:func:`.camera_motion.image_shift`, the rods' band left out)."""
    ref_obs = reference.tare["obs"]
    eq = reference.equilibrium
    out = {}
    for vr, v in zip(ref_obs.views, obs.views):
        cam = vr.camera
        rods = np.stack([cam.project(np.asarray(r)) for r in np.asarray(eq.rod_points)])
        reach = 0.02 * cam.fx / max(float(np.median(cam.depth(np.asarray(eq.rod_points).reshape(-1, 3)))), 1e-3)
        out[cam.name] = image_shift(vr, v, rods, reach)
    return out


def _tare(reference: JointEstimate, config: RobotConfig, sampling, window: float):
    """Node selection and fine residuals of the unloaded reference at its joints (cached)."""
    tare = reference.tare
    if not isinstance(tare, dict) or "cache" not in tare or reference.equilibrium is None:
        raise InvalidRequest("reference: not a geom-lm joint estimate with its images")
    key = (sampling, round(window, 6), config)
    if key not in tare["cache"]:
        obs = tare["obs"]
        q = np.asarray(reference.q, float)
        mv = geo.evaluate(config, geo.Parameters((0, 1, 2), np.concatenate([q, np.zeros(3)])), q, obs,
                          initial=reference.equilibrium, jacobian=False, sampling=sampling)
        if mv is None:
            raise InvalidRequest("reference: the model has no equilibrium at the reference joints")
        sel = geo.select_nodes(mv, obs, window=window)
        # the cheap edges, as the tared measurement's: their shading bias is the same in both
        tare["cache"][key] = (sel, geo.fine_residuals(mv, obs, sel, window=window, precise=False))
    return tare["cache"][key]
