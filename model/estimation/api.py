"""Library API of the estimators: joints without load, force at fixed joints, tracking.

A thin front end, as ``scipy.optimize.minimize`` is: it validates the request, prepares the
images once and dispatches to the method's functions, which share one signature per kind
(:data:`METHODS`): ``"geom-lm"`` (default; :mod:`.geom_lm`) and ``"mi-nm"`` (the paper;
:mod:`.mi`). Without a prior (``q0=None``), or when the fit from a hint is unreliable, the
global stage (:mod:`.search`) supplies the starting points of the method's local fit.
All functions are pure (arrays in, frozen dataclasses out); long calls accept
``progress(stage, fraction)`` and ``should_stop()`` callbacks (a worker thread can cancel:
:class:`Cancelled` is raised).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..imaging.camera import Camera
from ..mechanics.config import RobotConfig
from ..errors import InvalidRequest
from ..mechanics.solver import Equilibrium, validate_joints
from .geometric import TRACKED_REANCHOR_PX
from .geom_lm import GeomOptions, estimate_force_geom, estimate_joints_geom, track_tared_force
from .mi import estimate_force_mi, estimate_joints_mi
from .observe import Observation, prepare
from .results import Cancelled, ForceEstimate, JointEstimate
from .search import SearchOptions, candidates, fit_chamfer, table_for


@dataclass(frozen=True)
class Method:
    """One estimation method: its two entry points (one signature per kind)."""

    joints: Callable[..., JointEstimate]
    force: Callable[..., ForceEstimate]
    estimates_joints_with_force: bool
    """Whether ``free_joints`` (joints and force together) is supported."""


METHODS: dict[str, Method] = {
    "geom-lm": Method(estimate_joints_geom, estimate_force_geom, True),
    "mi-nm": Method(estimate_joints_mi, estimate_force_mi, False),
}
DEFAULT_METHOD = "geom-lm"


def _method(name: str) -> Method:
    if name not in METHODS:
        raise InvalidRequest(f"method: expected one of {', '.join(METHODS)}, got {name!r}")
    return METHODS[name]


ESTIMATION_JOINT_MARGIN = math.radians(3.0)
"""How far past the commanded joint box [rad] an estimate may put the joints: the real arms
sit off their commanded angles by the assembly offsets (design spread +-0.5 deg) and, for a
model not yet calibrated, by what its mismatch maps onto the joints (1 to 2 deg on the
twin). Held to the box, a robot at q = 0 would be fitted with a clamped joint and a misfit."""

_ESTIMATION_CONFIGS: dict[RobotConfig, RobotConfig] = {}


def estimation_config(config: RobotConfig) -> RobotConfig:
    """``config`` with its joint box widened by :data:`ESTIMATION_JOINT_MARGIN` on each side:
    the model the estimators fit (idempotent; the motion and its safety keep the box)."""
    if config in _ESTIMATION_CONFIGS.values():
        return config
    wide = _ESTIMATION_CONFIGS.get(config)
    if wide is None:
        wide = config.replace(joint_min=config.joint_min - ESTIMATION_JOINT_MARGIN,
                              joint_max=config.joint_max + ESTIMATION_JOINT_MARGIN)
        if len(_ESTIMATION_CONFIGS) > 64:  # a few configurations per process (calibrations)
            _ESTIMATION_CONFIGS.clear()
        _ESTIMATION_CONFIGS[config] = wide
    return wide


def _observation(images, cameras, *, coarse: bool = True) -> Observation:
    if isinstance(images, Observation):
        return images
    return prepare(images, cameras, coarse=coarse)


def estimate_joints(
    images,
    cameras: Sequence[Camera],
    config: RobotConfig,
    *,
    q0=None,
    method: str = DEFAULT_METHOD,
    initial: Equilibrium | None = None,
    options: Any = None,
    search: SearchOptions | None = None,
    progress: Callable[[str, float], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    tolerance: tuple | None = None,
) -> JointEstimate:
    """Joint angles of the unloaded robot from one image per camera.

    ``q0``: a hint [rad] (e.g. the commanded joints) or None (no prior). Without a hint the
    global stage (:mod:`.search`) finds the basin anywhere in the joint box and the method's
    local fit refines its best candidates; with one, the local fit starts there and the
    global stage runs only when that fit is unreliable (``search.fallback``).
    ``initial``: a solved equilibrium near q0 (warm start, e.g. the previous frame's).
    ``tolerance``: (q, covariance) of a previous estimate's tolerance term, reused within 2 deg.
    ``details["search"]`` says whether and how the global stage ran.
    """
    m = _method(method)
    s = search if search is not None else SearchOptions()
    if not isinstance(s, SearchOptions):
        raise InvalidRequest(f"search: expected SearchOptions or None, got {type(search).__name__}")
    obs = _observation(images, cameras)
    t0 = time.perf_counter()
    tried: list[JointEstimate] = []
    fit_config = estimation_config(config)
    if q0 is not None:
        q0 = validate_joints(fit_config, q0)
        est = m.joints(obs, fit_config, q0=q0, initial=initial, options=options, progress=progress,
                       should_stop=should_stop, tolerance=tolerance)
        if est.reliable or not s.fallback:
            return replace(est, details={**est.details, "search": {"ran": False}})
        tried.append(est)
    return _global(obs, config, m, s, options, progress, should_stop, tried, t0)


def _global(obs: Observation, config: RobotConfig, m: Method, s: SearchOptions, options, progress, should_stop,
            tried: list[JointEstimate], t0: float) -> JointEstimate:
    """The global stage (its table over ``config``'s joint box) and the local fit of its
    candidates (in :func:`estimation_config`), first reliable one kept."""
    fit_config = estimation_config(config)
    t = time.perf_counter()
    table = table_for(config, obs.cameras, s.step_deg)
    table_s = time.perf_counter() - t
    cand = candidates(table, obs, s)
    starts = cand.q or (np.full(3, 0.5 * (config.joint_min + config.joint_max)),)  # (no table entry solved)
    hinted = len(tried)
    for k, q in enumerate(starts):
        if should_stop is not None and should_stop():
            raise Cancelled("joint estimation stopped on request")
        sub = None if progress is None else (lambda st, f, k=k: progress(st, (k + f) / len(starts)))
        est = m.joints(obs, fit_config, q0=q, initial=None, options=options, progress=sub, should_stop=should_stop,
                       tolerance=None)
        tried.append(est)
        if est.reliable:
            break
    fits = [(not e.reliable, fit_chamfer(obs, e.equilibrium, s.cap_px) if not e.reliable else 0.0) for e in tried]
    best_i = min(range(len(tried)), key=lambda i: fits[i])
    best = tried[best_i]
    info = {
        "ran": True, "hinted_fit_unreliable": bool(hinted), "table_build_s": table.time_s,
        "table_s": table_s, "score_s": cand.time_s, "table_size": int(table.model.q.shape[0]),
        "candidates_deg": [np.degrees(q).tolist() for q in cand.q], "candidate_scores_px": list(cand.scores),
        "refined": len(tried) - hinted, "chosen": "hint" if best_i < hinted else int(best_i - hinted),
    }
    reasons = tuple(best.reasons)
    if not best.reliable:
        reasons += (f"global search: {len(tried) - hinted} of {len(starts)} starting points refined, "
                    "none fitted reliably",)
    return replace(best, reasons=reasons, message="; ".join(reasons) or "ok", n_solves=sum(e.n_solves for e in tried),
                   time_s=time.perf_counter() - t0, details={**best.details, "search": info})


def estimate_force(
    images,
    cameras: Sequence[Camera],
    config: RobotConfig,
    q,
    *,
    method: str = DEFAULT_METHOD,
    z_only: bool = False,
    reference: JointEstimate | None = None,
    free_joints: bool = False,
    options: Any = None,
    progress: Callable[[str, float], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    start: ForceEstimate | None = None,
) -> ForceEstimate:
    """External force [N] on the platform at joints ``q`` [rad] from one image per camera.

    ``reference``: the joint estimate of the same robot unloaded at these joints (from
    :func:`estimate_joints` on its images, same method): the force is then *tared*, i.e.
    measured relative to that unloaded shape, which cancels the model's static mismatch.
    ``z_only``: estimate fz alone (the paper). ``free_joints``: estimate the joints too.
    An unreliable ``reference`` makes the force unreliable too (its reasons are given).
    ``start``: an untared estimate of an earlier frame to start from (:class:`UntaredForceTracker`;
    no coarse stage then).
    """
    m = _method(method)
    config = estimation_config(config)
    q = validate_joints(config, q)
    if reference is not None and reference.method != method:
        raise InvalidRequest(f"reference: estimated with {reference.method!r}, not {method!r}")
    if free_joints and not m.estimates_joints_with_force:
        raise InvalidRequest(f"free_joints: the {method} method does not estimate joints and force together")
    # a tared geometric fit needs no coarse stage (nor its reverse check)
    warm = start is not None and reference is None and not free_joints
    obs = _observation(images, cameras, coarse=not (method == "geom-lm" and (reference is not None or warm)))
    est = m.force(obs, config, q, z_only=z_only, reference=reference, free_joints=free_joints, options=options,
                  progress=progress, should_stop=should_stop, start=start if warm else None)
    if reference is not None and not reference.reliable:  # a tare on an unreliable reference is no better
        reasons = tuple(est.reasons) + (f"the unloaded reference is unreliable ({reference.message})",)
        est = replace(est, reliable=False, reasons=reasons, message="; ".join(reasons))
    return est


class UntaredForceTracker:
    """Untared forces frame by frame at the joints each frame gives (a master moving the robot;
    the tare map then tares them, :mod:`.tare_map`). Each frame starts from the last reliable
    estimate (its equilibrium and force, no coarse stage); the check that the joints given are
    those of the images (a second fit, half an estimate's cost) and the model's gain (its
    uncertainty's part of the covariance) are made on the first frame, every ``check_every``
    frames, and whenever the joints moved more than ``recheck_deg`` since the last check; the
    frames between take the gain of the frame before. An unreliable frame (or one that raises) restarts from nothing. geom-lm only (another method: every frame
    in full)."""

    def __init__(self, cameras: Sequence[Camera], config: RobotConfig, *, method: str = DEFAULT_METHOD,
                 z_only: bool = False, options=None, check_every: int = 5, recheck_deg: float = 0.5) -> None:
        _method(method)
        self.cameras = list(cameras)
        self.config = config
        self.method = method
        self.z_only = bool(z_only)
        self.options = options
        self.check_every = max(1, int(check_every))
        self.recheck = math.radians(float(recheck_deg))
        self.last: ForceEstimate | None = None
        self._checked_q: np.ndarray | None = None
        self._since_check = 0
        self.warm_frames = 0
        """Frames estimated from the last estimate without the joints' check."""

    def update(self, images, q, *, progress=None, should_stop=None) -> ForceEstimate:
        """The untared force of one frame set at joints ``q`` [rad]."""
        q = np.asarray(q, dtype=float).reshape(3)
        geom = self.method == "geom-lm"
        warm = geom and self.last is not None and self._checked_q is not None
        check = not (warm and self._since_check < self.check_every - 1
                     and float(np.max(np.abs(q - self._checked_q))) <= self.recheck)
        options = self.options
        if geom and not check:  # nor the model's gain: the last frame's, at nearly the same joints
            options = replace(options or GeomOptions(), check_joint_shift=False, reuse_start_gain=True)
        try:
            est = estimate_force(images, self.cameras, self.config, q, method=self.method, z_only=self.z_only,
                                 options=options, progress=progress, should_stop=should_stop,
                                 start=self.last if warm else None)
        except Exception:  # bad images, a stop: the next frame starts afresh
            self.last, self._checked_q, self._since_check = None, None, 0
            raise
        if not est.reliable:
            self.last, self._checked_q, self._since_check = None, None, 0
            return est
        self.last = est
        if check:
            self._checked_q, self._since_check = q.copy(), 0
        else:
            self._since_check += 1
            self.warm_frames += 1
        return est


class JointTracker:
    """Follows the unloaded robot frame by frame (paper Fig. 11), warm-starting each frame
    from the previous estimate (its equilibrium included) or, with ``predict``, from a
    constant-velocity prediction; an unreliable estimate does not move the state.

    Without a starting point (``q0=None``) the first frame is found by the global stage.
    With ``recover`` (default), when a frame fits neither from the prediction nor from the
    last estimate, and on every frame after an unreliable one (the robot was lost: a jump,
    an occlusion, a frame without the robot; the last state is stale), the global stage
    searches the whole box. Frames passed with the servos' ``measured`` joints start first from
    those plus the last offset between vision and the servos. ``est.details["tracking"]`` says
    which start gave the estimate ("measured", "predicted", "last", "hint", "global");
    ``lost`` counts the unreliable frames since the last reliable one, ``recoveries`` the
    reliable global estimates after a lost frame.
    """

    def __init__(self, cameras: Sequence[Camera], config: RobotConfig, *, q0=None,
                 method: str = DEFAULT_METHOD, options=None, predict: bool = True, recover: bool = True,
                 search: SearchOptions | None = None):
        self.cameras = list(cameras)
        self.config = config
        _method(method)
        self.method = method
        self.options = options
        self.q = None if q0 is None else validate_joints(config, q0)
        """The last reliable joints [rad] (or the starting point; None: unknown)."""
        self.last: JointEstimate | None = None
        self.predict = predict
        """Start each frame from a constant-velocity prediction (then from the last estimate)."""
        self.recover = recover
        """Search the whole box (global stage) when a frame fits from neither start, and on the
        frames after an unreliable one."""
        self.search = search if search is not None else SearchOptions()
        self.velocity: np.ndarray | None = None
        self.frames = 0
        self.lost = 0
        """Consecutive unreliable frames (0 while tracking)."""
        self.recoveries = 0
        """Reliable estimates found by the global stage after the robot was lost."""
        self._servo_offset: np.ndarray | None = None
        """Vision's joints minus the servos' at the last reliable frame that had both [rad]."""
        self._blurs: list[tuple] = []
        """The cameras' blur measured in the last reliable frames (geom-lm), newest last."""

    BLUR_FRAMES = 8
    """The first reliable frames measure the cameras' blur; their median is held after (a
    camera's blur is one number; one frame measures it to 1 or 2 %, and 5 % moved a shaded
    rod's joints by 0.05 deg: the median makes a tracker's estimates the same, to a
    hundredth of a degree, whichever frames it saw first)."""

    def _blur(self) -> tuple | None:
        """Per camera, the median blur of the first :data:`BLUR_FRAMES` reliable frames."""
        rows = [b for b in self._blurs if b is not None and all(v is not None for v in b)]
        if not rows:
            return None
        return tuple(float(v) for v in np.median(np.asarray(rows, float), axis=0))

    def fork(self) -> JointTracker:
        """A copy that updates on its own: this tracker's state stays as it is (a frame
        estimated from the tracker's state without becoming part of its history)."""
        other = copy.copy(self)
        other._blurs = list(self._blurs)
        return other

    def update(self, images, *, measured=None, progress=None, should_stop=None) -> JointEstimate:
        """Estimate the joints in a new frame; the state advances only on a reliable estimate.

        ``measured``: the joints the servos read when this frame was taken [rad] (their
        encoders). The frame then starts from them plus the offset between vision and the
        servos at the last reliable frame that had them: the encoders say how far the joints
        moved since, vision where they are (a moving robot's frames start within a tick or two
        of their fit, where a constant-velocity prediction lags behind a changing speed)."""
        obs = _observation(images, self.cameras)
        box = estimation_config(self.config)
        if measured is not None:  # a reading may sit a tick outside the joint box: only finite
            measured = np.asarray(measured, dtype=float)
            if measured.shape != (3,) or not np.all(np.isfinite(measured)):
                raise InvalidRequest(f"measured: expected 3 finite joint angles [rad], got {measured!r}")
        local = replace(self.search, fallback=False)
        initial = self.last.equilibrium if self.last is not None else None
        tol = self.last.details.get("tolerance") if (self.last is not None and self.method == "geom-lm") else None
        options = self.options
        if self.method == "geom-lm" and self.last is not None and self.lost == 0:
            # a tracked frame starts within a few tenths of a pixel: measured precisely at once,
            # with the cameras' blur of the last frame (they do not change between frames)
            base = options if options is not None else GeomOptions()
            # the blur: measured in the first frames, then their median held
            blur = self._blur() if len(self._blurs) >= self.BLUR_FRAMES else None
            options = replace(base, precise_first=True, blur_sigmas=blur,
                              precise_reanchor_px=max(base.precise_reanchor_px, TRACKED_REANCHOR_PX))
        kw = dict(method=self.method, options=options, progress=progress, should_stop=should_stop,
                  tolerance=tol, search=local)
        starts = []
        if self.q is not None and (self.lost == 0 or not self.recover):
            if measured is not None and self._servo_offset is not None:  # the encoders' motion
                starts.append(("measured", np.clip(measured + self._servo_offset, box.joint_min, box.joint_max)))
            if self.predict and self.velocity is not None:  # constant-velocity prediction
                starts.append(("predicted", np.clip(self.q + self.velocity, box.joint_min, box.joint_max)))
            starts.append(("last" if self.last is not None else "hint", self.q))
        est, how = None, None
        for how, q0 in starts:
            est = estimate_joints(obs, self.cameras, self.config, q0=q0, initial=initial, **kw)
            if est.reliable:
                break
        if (est is None or not est.reliable) and (self.recover or self.q is None):
            how = "global"
            est = estimate_joints(obs, self.cameras, self.config, q0=None, search=self.search, method=self.method,
                                  options=self.options, progress=progress, should_stop=should_stop)
            if est.reliable and self.lost > 0:
                self.recoveries += 1
        est = replace(est, details={**est.details, "tracking": how})
        if est.reliable:
            q = np.clip(est.q, box.joint_min, box.joint_max)
            self.velocity = q - self.q if (self.last is not None and how != "global") else None
            self.q = q
            self.last = est
            self.lost = 0
            if measured is not None:
                self._servo_offset = q - measured
            if est.details.get("blur_sigmas") is not None and len(self._blurs) < self.BLUR_FRAMES:
                self._blurs.append(tuple(est.details["blur_sigmas"]))
        else:
            self.velocity = None
            self.lost += 1
        self.frames += 1
        return est


class ForceTracker:
    """A tared force frame by frame at camera rate (a tracking run with a hanging or changing load).

    Each frame is refined photometrically from the last estimate
    (:func:`.geom_lm.track_tared_force`, about half the cost of a full estimate) while that
    stays trustworthy: the refinement settles, its RMS intensity residual stays near the
    cleanest full estimate's, the platform moves less than a rod's width between frames. Otherwise, and
    every ``full_every`` frames in any case, the frame gets the full estimate
    (:func:`estimate_force`: geometric stage, every reliability check, then the photometric
    refinement), which also restarts the photometric path. ``details["tracking"]`` says
    which gave the estimate ("photometric" or "full"). Methods other than geom-lm always
    take the full estimate.
    """

    def __init__(self, cameras: Sequence[Camera], config: RobotConfig, reference: JointEstimate, *,
                 method: str = DEFAULT_METHOD, z_only: bool = False, options=None, full_every: int = 10):
        if reference is None:
            raise InvalidRequest("reference: a tracked force is tared on an unloaded reference")
        if int(full_every) < 1:
            raise InvalidRequest(f"full_every: must be at least 1, got {full_every!r}")
        _method(method)
        self.cameras = list(cameras)
        self.config = config
        self.reference = reference
        self.method = method
        self.z_only = bool(z_only)
        self.options = options
        self.full_every = int(full_every)
        self.last: ForceEstimate | None = None
        """The last reliable estimate (the next frame's start); None after an unreliable one."""
        self._baseline_rms_dn = math.inf
        """The smallest photometric RMS of the reliable full estimates [DN]."""
        self._since_full = 0
        self.frames = 0
        self.photometric_frames = 0
        """Frames estimated by the photometric path alone."""

    def fork(self) -> ForceTracker:
        """A copy that updates on its own: this tracker's state stays as it is."""
        return copy.copy(self)

    def update(self, images, *, progress=None, should_stop=None) -> ForceEstimate:
        """The tared force in a new frame."""
        fast = self.method == "geom-lm"
        obs = _observation(images, self.cameras, coarse=False) if fast else images
        self.frames += 1
        if fast and self.last is not None and self._since_full < self.full_every:
            est = track_tared_force(obs, estimation_config(self.config), self.reference, self.last, z_only=self.z_only,
                                    baseline_rms_dn=self._baseline_rms_dn, options=self.options)
            if est is not None:
                self._since_full += 1
                self.photometric_frames += 1
                self.last = est
                return est
        est = estimate_force(obs, self.cameras, self.config, self.reference.q, method=self.method, z_only=self.z_only,
                             reference=self.reference, options=self.options, progress=progress,
                             should_stop=should_stop)
        est = replace(est, details={**est.details, "tracking": "full"})
        self._since_full = 0
        photometric = est.details.get("photometric")
        self.last = est if est.reliable and photometric is not None else None
        if self.last is not None:  # the cleanest full frame so far (a glare or a hand only raises it)
            self._baseline_rms_dn = min(self._baseline_rms_dn, float(photometric["rms_dn"]))
        return est


def warm_reference(reference: JointEstimate, cameras: Sequence[Camera], config: RobotConfig, *,
                   options: Any = None) -> None:
    """Fill an unloaded reference's caches (its node selection and tare residuals, the model's
    displacement derivatives, the photometric band) with a tared estimate of its own images,
    so that the first tared force on it costs what the next ones do (about 0.3 s moved to
    when the reference is set). geom-lm references only; others are left as they are."""
    if reference.method != "geom-lm" or not isinstance(reference.tare, dict) or "obs" not in reference.tare:
        return
    estimate_force(reference.tare["obs"], cameras, config, reference.q, method=reference.method, reference=reference,
                   options=options)
