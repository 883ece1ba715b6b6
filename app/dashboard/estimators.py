"""``model.estimation`` behind one call for the runs service: images in, an :class:`Estimate` out.

The joints of a single estimate start from a hint (the present joints or the run's
``q_rad``); a tracking run keeps a :class:`model.estimation.JointTracker` in its session.
A force estimate is tared on the unloaded reference (at its joints) unless the run asks
for an absolute one, which is then marked unreliable: it carries the model's whole static
mismatch. A force tracking run's trackers work in a child process when the session says so
(:data:`FIT_PROCESS_KEY`, :mod:`.fit_process`). Only the runs thread calls this module.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.contracts.estimates import Estimate, EstimationOptions
from model import RobotConfig
from model import estimation
from model.imaging.camera import Camera

from .fit_process import ForceTrackerProcess
from .parts import Reference


class Cancelled(Exception):
    """The run was cancelled while the estimator worked."""


@dataclass(frozen=True)
class EstimateRequest:
    kind: str
    method: str
    options: EstimationOptions
    images: Sequence[np.ndarray]
    cameras: Sequence[Camera]
    config: RobotConfig
    q_hint: np.ndarray
    """Starting guess (joints) or joints to assume (untared force) [rad]."""
    reference: Reference | None
    run_id: str
    captured_at: float
    model_uncertainty: Any = None
    """What the model calibration in use left of the model's errors (None: the design spread)."""
    q_measured: np.ndarray | None = None
    """The joints the servos read while the images were taken [rad] (a tracked frame's start)."""

    def estimator_options(self) -> Any:
        """The method's options: geom-lm's model covariance from the calibration in use."""
        return self.options_for(self.method, self.model_uncertainty)

    @staticmethod
    def options_for(method: str, model_uncertainty: Any) -> Any:
        if method == "geom-lm" and model_uncertainty is not None:
            return estimation.GeomOptions(model_uncertainty=model_uncertainty)
        return None


@dataclass(frozen=True)
class EstimateOutcome:
    record: Estimate
    q: np.ndarray
    force: np.ndarray | None
    model_estimate: Any
    """The estimator's own result (a joints estimate can become the reference)."""


FIT_PROCESS_KEY = "fit_process"
"""A run's session key: True puts force tracking's fits in a child process (:mod:`.fit_process`)."""
FIT_CHILD_KEY = "fit_child"
"""A run's session key: a call that gives a started fit process (a spare) or None."""


def _close(tracker: Any) -> None:
    if isinstance(tracker, ForceTrackerProcess):
        tracker.close()


def _new_tracker(kind: str, request: EstimateRequest, session: dict[str, Any], reference, old: Any):
    """A force tracker of ``kind`` ("tared" on ``reference``, or "untared") for the run, in a
    child process when the session says so (taking its spare, if any); ``old`` is ended."""
    _close(old)
    kwargs = dict(method=request.method, z_only=request.options.z_only, options=request.estimator_options())
    if session.get(FIT_PROCESS_KEY):
        take = session.get(FIT_CHILD_KEY)
        return ForceTrackerProcess(kind, request.cameras, request.config, reference=reference,
                                   child=take() if callable(take) else None, **kwargs)
    if kind == "tared":
        return estimation.ForceTracker(list(request.cameras), request.config, reference, **kwargs)
    return estimation.UntaredForceTracker(list(request.cameras), request.config, **kwargs)


def close_session(session: dict[str, Any]) -> None:
    """End what a run's session holds (its fit processes): the run is over."""
    for value in session.values():
        _close(value)


def methods(kind: str) -> tuple[str, ...]:
    """Method names for ``kind``, the default first."""
    names = list(estimation.METHODS)
    names.sort(key=lambda m: m != estimation.DEFAULT_METHOD)
    return tuple(names)


def estimate(request: EstimateRequest, progress: Callable[[float], None], cancelled: Callable[[], bool],
             session: dict[str, Any]) -> EstimateOutcome:
    """One estimate; ``progress(fraction)`` now and then; :class:`Cancelled` once ``cancelled()``."""

    def report(_stage: str, fraction: float) -> None:
        if cancelled():
            raise Cancelled()
        progress(fraction)

    context = {"run_id": request.run_id, "captured_at": request.captured_at}
    try:
        if request.kind == "joints":
            return _joints(request, report, cancelled, session, context)
        return _force(request, report, cancelled, session, context)
    except estimation.Cancelled:
        raise Cancelled() from None


def _joints(request: EstimateRequest, report, cancelled, session, context) -> EstimateOutcome:
    if request.options.track:
        tracker = session.get("tracker")
        if tracker is None:
            tracker = session["tracker"] = estimation.JointTracker(
                list(request.cameras), request.config, q0=request.q_hint, method=request.method,
                options=request.estimator_options())
        est = tracker.update(request.images, measured=request.q_measured, progress=report, should_stop=cancelled)
    else:
        est = estimation.estimate_joints(request.images, request.cameras, request.config, q0=request.q_hint,
                                         method=request.method, options=request.estimator_options(),
                                         progress=report, should_stop=cancelled)
    return EstimateOutcome(Estimate.from_joints(est, **context), np.asarray(est.q, float), None, est)


def _force(request: EstimateRequest, report, cancelled, session, context) -> EstimateOutcome:
    opts = request.options
    ref = request.reference if opts.tare else None
    q = request.q_hint if ref is None else np.asarray(ref.q, dtype=float)
    if opts.track and ref is not None and not opts.free_joints:
        # frame by frame from the last estimate (about half the cost of a full one)
        tracker = session.get("force_tracker")
        if tracker is None or tracker.reference is not ref.estimate or tracker.config is not request.config:
            tracker = session["force_tracker"] = _new_tracker("tared", request, session, ref.estimate, tracker)
        est = tracker.update(request.images, progress=report, should_stop=cancelled)
    elif opts.track and ref is None and not opts.free_joints:
        # untared frame by frame at the present joints (a master moving the robot): each from the last
        tracker = session.get("untared_tracker")
        if tracker is None or tracker.config is not request.config or tracker.z_only != opts.z_only:
            tracker = session["untared_tracker"] = _new_tracker("untared", request, session, None, tracker)
        est = tracker.update(request.images, q, progress=report, should_stop=cancelled)
    else:
        est = estimation.estimate_force(
            request.images, request.cameras, request.config, q, method=request.method, z_only=opts.z_only,
            free_joints=opts.free_joints, reference=None if ref is None else ref.estimate,
            options=request.estimator_options(), progress=report, should_stop=cancelled,
        )
    record = Estimate.from_force(est, z_only=opts.z_only, reference_run_id=None if ref is None else ref.run_id,
                                 **context)
    return EstimateOutcome(record, np.asarray(est.q, float), np.asarray(est.force, float), est)
