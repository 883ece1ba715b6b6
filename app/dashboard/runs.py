"""The runs service: the estimation queue, tracking, the unloaded reference.

One thread (``trirod-runs``) takes the queued runs one at a time. A single estimate goes
through named phases: *settle* (until the motion service reports the robot at its goal
and still; detected, not waited out), *capture* (full frames from the previews service)
and *fit*. A tracking run repeats capture and fit at camera rate, taking the next frames
while it fits the last ones, until cancelled or ``duration_s``. Each estimate is published
on the hub (the arrow, the ghost, the plot) and the run is persisted in the store,
partial results included, so a run cut short keeps what it found.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from app.contracts.commands import PositionCreate
from app.contracts.common import finite_or_none, vec
from app.contracts.estimates import EstimationCreate, EstimationOptions
from app.contracts.runs import PositionOutcome, PositionRequest, PositionStep, Run, RunProgress, RunTimings
from model import solve
from model.errors import InvalidRequest, NotConverged, TriRodError
from model.estimation import (JointEstimate, estimation_config, measure_sphere, position_with_feedback, table_for,
                              warm_reference)
from model.mechanics.solver import validate_joints

from . import estimators
from .fit_process import FitChild
from .force import ForceStream
from .hub import Hub
from .interfaces import Capture
from .motion import MotionService, Refused
from .parts import FORCE_HISTORY, GOAL_TOLERANCE, EstimateView, Reference, RunsPart, SphereView, ro
from .path_check import fmt_deg
from .previews import PreviewService
from .store import INTERRUPTED_MESSAGE, RunStore

log = logging.getLogger("trirod.runs")

MAX_QUEUED = 16
"""Runs waiting at once; more are answered 429."""
SETTLE_TIMEOUT_S = 10.0
"""A single estimate fails if the robot has not settled within this [s]."""
AT_GOAL_WAIT_S = 0.5
"""A positioning move waits this long [s] for the joints at the goal to the servos' resolution."""
TRACK_DEFAULT_S = 3600.0
PROGRESS_PERIOD_S = 0.05
STORE_PERIOD_S = 0.5
LOADED_REFERENCE_N = 0.005
"""A known load above this [N] when the reference is taken gets a warning."""


@dataclass
class _Job:
    run: Run
    cancel: threading.Event = field(default_factory=threading.Event)
    cancel_reason: str = "cancelled"


class _Cancelled(Exception):
    pass


class RunService:
    """Owns the queue, the tracking sessions and the reference; publishes :class:`RunsPart`."""

    def __init__(self, hub: Hub, store: RunStore, previews: PreviewService, *,
                 motion: MotionService | None = None, force: ForceStream | None = None,
                 estimators_unavailable: str | None = None, estimate=estimators.estimate,
                 warm_up: bool = True, fit_process: bool = False) -> None:
        """``estimate``: the estimator call (:func:`app.dashboard.estimators.estimate`; tests pass a fake);
        ``motion``: the motion service positioning runs move the robot with; ``warm_up``: build the
        estimators' caches ahead (the global stage's table at start, a new reference's tare; a
        fake estimator has none); ``fit_process``: force tracking runs fit in a child process
        (:mod:`app.dashboard.fit_process`: out of the interpreter lock the control loop and a
        teleoperation master share)."""
        self.hub = hub
        self._fit_process = bool(fit_process)
        self._spare: FitChild | None = None
        """A started, warmed fit process the next force tracking run takes (``fit_process``)."""
        self.motion = motion
        self.force = force
        self._estimator = estimate
        self._warm = bool(warm_up)
        self.store = store
        self.previews = previews
        self.estimators_unavailable = estimators_unavailable
        self._jobs: queue.Queue = queue.Queue()
        self._live: dict[str, _Job] = {}
        self._lock = threading.Lock()
        self._shutdown = threading.Event()
        self._thread: threading.Thread | None = None
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="trirod-capture")
        self._keeper = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="trirod-keep-reference")
        self._part = RunsPart(0, None, None, None, None, None, (), "", 0.0, estimators_unavailable)
        self._history: deque = deque(maxlen=FORCE_HISTORY)
        self._last_progress = 0.0

    def initial_part(self) -> RunsPart:
        return self._part

    def methods(self, kind: str) -> tuple[str, ...]:
        return () if self.estimators_unavailable else estimators.methods(kind)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="trirod-runs", daemon=True)
        self._thread.start()
        self._restock()

    def _restock(self) -> None:
        """Start a spare fit process (warming up on the setup's cameras) if there is none."""
        if self._fit_process and not self._shutdown.is_set() and (self._spare is None or not self._spare.alive):
            setup = self.hub.setup
            self._spare = FitChild((list(setup.cameras), setup.config))

    def _take_spare(self) -> FitChild | None:
        spare, self._spare = self._spare, None
        return spare

    def close(self) -> None:
        """Stop the thread; runs still queued or running are marked interrupted."""
        self._shutdown.set()
        self.cancel_all(INTERRUPTED_MESSAGE)
        self._jobs.put(None)
        if self._thread is not None:
            self._thread.join(10.0)
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._keeper.shutdown(wait=True)  # a reference being written to the store is written whole
        spare = self._take_spare()
        if spare is not None:
            spare.close(kill=True)
        self.store.mark_interrupted()

    # ------------------------------------------------------------------ commands (any thread)
    def submit(self, body: EstimationCreate) -> Run:
        """Queue a run; :class:`Refused` when it cannot run (503, 409, 429)."""
        if self.estimators_unavailable:
            raise Refused(self.estimators_unavailable, kind="unavailable")
        if self.previews.source is None:
            raise Refused(self.previews.unavailable or "cameras not available", kind="unavailable")
        hint = body.options.joints_rad()
        if hint is not None:
            try:
                validate_joints(self.hub.setup.config, hint)
            except InvalidRequest as exc:
                raise Refused(f"options.q_rad: {exc}") from None
        if body.kind == "force" and body.options.tare:
            self._check_reference()
        with self._lock:
            if sum(1 for j in self._live.values() if j.run.status == "queued") >= MAX_QUEUED:
                raise Refused(f"{MAX_QUEUED} runs are already waiting; cancel one or wait", kind="busy")
            tracking = next((j.run for j in self._live.values() if j.run.options.track and not j.cancel.is_set()), None)
            if body.options.track and tracking is not None:  # it would wait behind an endless run, and start on Cancel
                raise Refused(f"a tracking run ({tracking.kind}, {tracking.id}) is already {tracking.status}: "
                              "cancel it first")
            run = Run(id=self.store.new_id(), kind=body.kind, method=body.method or self.methods(body.kind)[0],
                      options=body.options, status="queued", created_at=time.time())
            self.store.put(run)
            self._live[run.id] = _Job(run)
        self._jobs.put(run.id)
        return run

    def submit_position(self, body: PositionCreate) -> Run:
        """Queue a vision-corrected positioning of the sphere; :class:`Refused` when it cannot run."""
        if self.motion is None:
            raise Refused("positioning runs need the motion service", kind="unavailable")
        if self.previews.source is None:
            raise Refused(self.previews.unavailable or "cameras not available", kind="unavailable")
        request = PositionRequest(target_m=list(body.target_m), tolerance_m=body.tolerance_m,
                                  max_corrections=body.max_corrections, force_n=body.force_n)
        with self._lock:
            if sum(1 for j in self._live.values() if j.run.status == "queued") >= MAX_QUEUED:
                raise Refused(f"{MAX_QUEUED} runs are already waiting; cancel one or wait", kind="busy")
            run = Run(id=self.store.new_id(), kind="position", method="sphere-silhouette", options=EstimationOptions(),
                      status="queued", created_at=time.time(), position=request)
            self.store.put(run)
            self._live[run.id] = _Job(run)
        self._jobs.put(run.id)
        return run

    def _check_reference(self) -> None:
        ref = self._part.reference
        if ref is None:
            raise Refused("no unloaded reference yet: a tared force is measured against one. Set it first "
                          "(the page's 'Set unloaded reference', or POST /api/estimations with "
                          '{"kind": "joints", "options": {"set_reference": true}}), then hang the load')
        if ref.setup_version != self.hub.setup.version:
            raise Refused("the calibration changed since the unloaded reference was taken: set a new reference")
        q = np.asarray(self.hub.motion.q_present)
        if np.max(np.abs(q - ref.q_at_capture)) > GOAL_TOLERANCE:
            raise Refused(f"the robot moved since the unloaded reference was taken at {fmt_deg(ref.q_at_capture)}: "
                          "go back there or set a new reference here")

    def cancel(self, run_id: str, reason: str = "cancelled") -> Run | None:
        """Ask a queued or running run to stop; the run as stored (None if unknown)."""
        with self._lock:
            job = self._live.get(run_id)
            if job is not None:
                job.cancel_reason = reason
                job.cancel.set()
                if job.run.status == "queued":
                    job.run = job.run.model_copy(update={"status": "cancelled", "phase": "finished",
                                                         "message": "cancelled before it started",
                                                         "finished_at": time.time()})
                    self.store.put(job.run)
        return self.store.get(run_id)

    def cancel_all(self, reason: str) -> None:
        with self._lock:
            ids = list(self._live)
        for run_id in ids:
            self.cancel(run_id, reason)

    # ------------------------------------------------------------------ thread
    def _loop(self) -> None:
        try:  # leave a core to the control loop and the web server (numba's setting is per thread)
            import os

            import numba

            numba.set_num_threads(max(1, min(numba.config.NUMBA_NUM_THREADS, (os.cpu_count() or 2) - 1)))
        except (ImportError, ValueError):
            pass
        self._warm_up()
        self._restore_reference()
        while not self._shutdown.is_set():
            run_id = self._jobs.get()
            if run_id is None:
                break
            with self._lock:
                job = self._live.get(run_id)
            if job is None:
                continue
            try:
                if job.run.status == "queued" and not job.cancel.is_set():
                    self._run(job)
            finally:
                with self._lock:
                    self._live.pop(run_id, None)
                self._set_active(None)

    def _warm_up(self) -> None:
        """The global stage's table of the model over the joint box, for the calibration in use
        (0.5 to 2 s, once): the first joints estimate does not pay for it."""
        if not self._warm or self.estimators_unavailable or self.previews.source is None:
            return
        setup = self.hub.setup
        try:
            table_for(setup.config, setup.cameras)
        except TriRodError as exc:
            log.warning("silhouette table: %s", exc)

    def _save(self, job: _Job, **changes) -> None:
        job.run = job.run.model_copy(update=changes)
        self.store.put(job.run)

    def _set_active(self, job: _Job | None, *, force: bool = True) -> None:
        now = time.monotonic()
        if not force and now - self._last_progress < PROGRESS_PERIOD_S:
            return
        self._last_progress = now
        active = None
        if job is not None:
            r = job.run
            active = RunProgress(id=r.id, kind=r.kind, method=r.method, status=r.status, phase=r.phase,
                                 progress=round(r.progress, 4), message=r.message, track=r.options.track,
                                 iterations=r.iterations, rate_hz=r.rate_hz)
        self._publish(active=active)

    def _publish(self, **changes) -> None:
        if "message" in changes:
            changes["message_time"] = time.time()
        self._part = replace(self._part, seq=self._part.seq + 1, **changes)
        self.hub.publish(self._part)

    def _run(self, job: _Job) -> None:
        started = time.time()
        timings = {"queued_s": started - job.run.created_at, "settle_s": 0.0, "capture_s": 0.0, "fit_s": 0.0}
        self._save(job, status="running", phase="settle", started_at=started)
        self._set_active(job)
        try:
            if job.run.kind == "position":
                self._position(job, timings, started)
            else:
                self._estimation(job, timings, started)
        except _Cancelled:
            timings["total_s"] = time.time() - started
            status = "failed" if self._shutdown.is_set() else "cancelled"
            self._save(job, status=status, phase="finished", message=job.cancel_reason,
                       timings=RunTimings(**timings), finished_at=time.time())
        except Exception as exc:  # noqa: BLE001 - any estimator failure fails the run, with its reason
            expected = isinstance(exc, (TriRodError, ValueError, Refused))
            if not expected:
                log.exception("estimation run %s", job.run.id)
            timings["total_s"] = time.time() - started
            message = (exc.reason if isinstance(exc, Refused) else str(exc)) if expected \
                else f"{type(exc).__name__}: {exc}"
            self._save(job, status="failed", phase="finished", message=message, timings=RunTimings(**timings),
                       finished_at=time.time())
        self._publish(message=_finished_message(job.run))

    def _estimation(self, job: _Job, timings: dict, started: float) -> None:
        """A single estimate (settle, capture, fit) or a tracking run (capture and fit repeated)."""
        opts = job.run.options
        track = opts.track
        duration = opts.duration_s or (TRACK_DEFAULT_S if track else 0.0)
        taken: list[FitChild] = []

        def take_spare() -> FitChild | None:
            child = self._take_spare()
            if child is not None:
                taken.append(child)
            return child

        session: dict = {estimators.FIT_PROCESS_KEY: self._fit_process, estimators.FIT_CHILD_KEY: take_spare}
        stamps: deque = deque(maxlen=10)
        last_store = 0.0
        pending: cf.Future | None = None
        outcome = None
        try:
            if not track:
                t0 = time.monotonic()
                self._wait_settled(job)
                timings["settle_s"] = time.monotonic() - t0
            while True:
                self._check(job)
                self._save_progress(job, "capture", 0.1 if not track else job.run.progress)
                t0 = time.monotonic()
                capture, q_at = (pending.result() if pending is not None else self._capture())
                timings["capture_s"] += time.monotonic() - t0
                pending = self._pool.submit(self._capture) if track else None  # the next frames meanwhile
                if track:
                    self.previews.offer(capture, q_at)
                self._save_progress(job, "fit", 0.3 if not track else job.run.progress)
                t0 = time.monotonic()
                outcome = self._estimate(job, capture, q_at, session)
                timings["fit_s"] += time.monotonic() - t0
                stamps.append(time.monotonic())
                rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else None
                self._show(job, outcome, q_at)
                progress = min(1.0, (time.time() - started) / duration) if track else 1.0
                job.run = job.run.model_copy(update={"result": outcome.record, "iterations": job.run.iterations + 1,
                                                     "rate_hz": rate, "progress": progress})
                if not track:
                    break
                if time.monotonic() - last_store > STORE_PERIOD_S:  # partial results survive a crash
                    last_store = time.monotonic()
                    self.store.put(job.run)
                self._set_active(job, force=False)
                if time.time() - started >= duration:
                    break
            timings["total_s"] = time.time() - started
            result = job.run.result
            ok = result is not None and result.converged
            why = "" if ok else ("no estimate" if result is None else
                                 result.message if result.message not in ("", "ok") else "the estimator did not converge")
            # the reference is in place before the run says it is done (a client that polls the
            # run and then starts a tared force finds it)
            final = {"status": "done" if ok else "failed", "message": why}
            reference = self._after(job, outcome, capture, final) if ok else None
            self._save(job, phase="finished", timings=RunTimings(**timings), finished_at=time.time(), **final)
            if reference is not None:
                self._warm_reference(job, reference)
        finally:
            if pending is not None:
                pending.cancel()
            estimators.close_session(session)
            for child in taken:  # ended with its tracker, or taken and never used
                child.close(kill=True)
            self._restock()  # a spare taken (or lost) is replaced once the run is over, not during it

    def _position(self, job: _Job, timings: dict, started: float) -> None:
        """Vision-corrected positioning (:func:`model.estimation.position_with_feedback`): each move
        goes through the motion service (its path check), each measurement is the sphere's centre
        in freshly captured frames once the robot has settled."""
        req = job.run.position
        assert req is not None and self.motion is not None
        config, cameras = self.hub.setup.config, self.hub.setup.cameras
        force = np.zeros(3) if req.force_n is None else np.asarray(req.force_n, dtype=float)
        done_steps = [0]

        lattice = self.motion.command_lattice()  # goals to whole servo ticks, the best corner
        # a correction of a tick or two is inside the goal tolerance that ends `moving`: the
        # measurement waits for the joints at the goal to the servos' resolution
        at_goal = GOAL_TOLERANCE if lattice is None else 0.6 * lattice[0]

        def move_to(q: np.ndarray) -> None:
            self._check(job)
            self._save_progress(job, "move", min(0.95, done_steps[0] / (req.max_corrections + 1)))
            self.motion.move_joints(q).result(10)  # Refused: the run fails with the motion's reason
            t0 = time.monotonic()
            self._wait_settled(job, at=np.asarray(q, dtype=float), within=at_goal)
            timings["settle_s"] += time.monotonic() - t0

        def observe() -> np.ndarray:
            self._save_progress(job, "capture", job.run.progress)
            t0 = time.monotonic()
            capture, q_at = self._capture()
            timings["capture_s"] += time.monotonic() - t0
            self._save_progress(job, "fit", job.run.progress)
            t0 = time.monotonic()
            at = solve(config, np.asarray(self.hub.motion.q_goal), force)
            est = measure_sphere(capture.images, cameras, at)
            timings["fit_s"] += time.monotonic() - t0
            done_steps[0] += 1
            if not est.reliable:
                raise NotConverged(f"the sphere was not found reliably in the images ({est.message})")
            self._publish(sphere=SphereView(ro(est.position), capture.time, job.run.id, ro(q_at),
                                            ro(req.target_m), self.hub.setup.version))
            return np.asarray(est.position, dtype=float)

        start = solve(config, np.asarray(self.hub.motion.q_present), force)
        res = position_with_feedback(config, np.asarray(req.target_m), move_to, observe, force=force,
                                     tolerance=req.tolerance_m, max_corrections=req.max_corrections,
                                     initial=start if start.converged else None,
                                     joint_step=None if lattice is None else lattice[0],
                                     joint_origin=None if lattice is None else lattice[1])
        model_m = self._model_here() if res.steps else None
        outcome = PositionOutcome(
            success=res.success, message=res.message, target_m=vec(res.target),
            measured_m=vec(res.measured) if np.all(np.isfinite(res.measured)) else None,
            error_m=finite_or_none(res.error),
            model_m=vec(model_m), model_error_m=None if model_m is None else
            float(np.linalg.norm(model_m - np.asarray(res.target))),
            open_loop_error_m=finite_or_none(res.open_loop_error),
            corrections=res.corrections,
            steps=[PositionStep(goal_m=vec(st.goal), q_rad=vec(st.q), measured_m=vec(st.measured), error_m=st.error)
                   for st in res.steps])
        timings["total_s"] = time.time() - started
        self._save(job, status="done" if res.success else "failed", phase="finished", position_outcome=outcome,
                   iterations=len(res.steps), progress=1.0, message="" if res.success else res.message,
                   timings=RunTimings(**timings), finished_at=time.time())

    def _model_here(self) -> np.ndarray | None:
        """The sphere's centre as the model puts it at the present joints, unloaded [m] (the
        state's ``platform.position_m``, solved here so the outcome does not wait for the motion
        service's next part); None if the model does not solve there."""
        try:
            eq = solve(self.hub.setup.config, np.asarray(self.hub.motion.q_present, dtype=float))
        except TriRodError:
            return None
        return np.asarray(eq.platform_position, dtype=float) if eq.converged else None

    def _check(self, job: _Job) -> None:
        if job.cancel.is_set():
            raise _Cancelled()

    def _save_progress(self, job: _Job, phase: str, progress: float) -> None:
        job.run = job.run.model_copy(update={"phase": phase, "progress": float(progress)})
        if not job.run.options.track:
            self.store.put(job.run)
        self._set_active(job, force=not job.run.options.track)

    def _capture(self) -> tuple[Capture, np.ndarray]:
        cap = self.previews.capture()
        return cap, np.array(cap.q_measured)

    def _wait_settled(self, job: _Job, *, at: np.ndarray | None = None, within: float = GOAL_TOLERANCE) -> None:
        """Until the motion service reports the robot at its goal and still (or the timeout);
        with ``at``: and the joints within ``within`` [rad] of ``at``, or still AT_GOAL_WAIT_S
        after the call (a servo that holds a tick or two off its goal
        under load: the cameras then measure where it is)."""
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        seq = self.hub.seq
        since = time.monotonic()
        while True:
            self._check(job)
            motion = self.hub.motion
            if motion.stopped:
                raise Refused(f"the robot is stopped ({motion.stop_reason})")
            there = at is None or float(np.max(np.abs(np.asarray(motion.q_present) - at))) <= within \
                or time.monotonic() - since >= AT_GOAL_WAIT_S
            if motion.settled and there:
                return
            if time.monotonic() > deadline:
                raise Refused(f"the robot did not settle within {SETTLE_TIMEOUT_S:g} s")
            snap = self.hub.wait(seq, 0.05)
            seq = snap.seq

    def _estimate(self, job: _Job, capture: Capture, q_at: np.ndarray, session: dict) -> estimators.EstimateOutcome:
        run = job.run
        setup = self.hub.setup
        opts = run.options
        hint = opts.joints_rad()
        if hint is None:
            if run.kind == "force" and opts.joints_from == "estimate" and self._part.joints is not None:
                hint = self._part.joints.record.q()
            else:
                hint = np.asarray(q_at, dtype=float)
        ref = self._part.reference if (run.kind == "force" and opts.tare) else None
        if ref is not None and np.max(np.abs(q_at - ref.q_at_capture)) > GOAL_TOLERANCE:
            raise Refused(f"the robot moved away from the unloaded reference's joints {fmt_deg(ref.q_at_capture)}")

        def progress(fraction: float) -> None:
            self._check(job)
            if not opts.track:
                job.run = job.run.model_copy(update={"progress": 0.3 + 0.69 * float(np.clip(fraction, 0, 1))})
                self._set_active(job, force=False)

        request = estimators.EstimateRequest(run.kind, run.method, opts, capture.images, setup.cameras, setup.config,
                                             hint, ref, run.id, capture.time, setup.model_uncertainty,
                                             q_measured=np.asarray(q_at, dtype=float))
        try:
            outcome = self._estimator(request, progress, job.cancel.is_set, session)
        except estimators.Cancelled:
            raise _Cancelled() from None
        if self.force is not None and run.kind == "force" and outcome.model_estimate is not None:
            self.force.add_vision(outcome.model_estimate, capture.monotonic)  # fused at its capture time
        return outcome

    def _show(self, job: _Job, outcome: estimators.EstimateOutcome, q_at: np.ndarray) -> None:
        """Publish the estimate: the latest of its kind, the ghost, the force history."""
        record = outcome.record
        rods = None
        eq = getattr(outcome.model_estimate, "equilibrium", None)  # the estimate's own model state
        try:
            if eq is None or not eq.converged:
                eq = solve(estimation_config(self.hub.setup.config), outcome.q,
                           outcome.force if outcome.force is not None else (0, 0, 0))
            rods = ro(eq.rod_points) if eq.converged else None
        except TriRodError:
            rods = None
        view = EstimateView(record, rods, ro(q_at))
        changes: dict = {record.kind: view, "latest": record.kind}
        if record.kind == "force" and record.reliable and record.force_n is not None:
            std = record.force_std_n or [math.nan] * 3
            self._history.append((record.captured_at or time.time(), *record.force_n, *std))
            changes["force_history"] = tuple(self._history)
        self._publish(**changes)
        if not job.run.options.track:  # a tracking run's next capture is the next preview (with this estimate)
            self.previews.refresh()

    def _after(self, job: _Job, outcome: estimators.EstimateOutcome | None, capture: Capture | None,
               final: dict) -> Reference | None:
        """A finished run's consequences, before it is saved as finished: a joints run asked for
        may become the reference (returned); ``final`` (its status and message) says what came of it."""
        run = job.run
        if run.kind != "joints" or not run.options.set_reference or outcome is None:
            return None
        view = self._part.joints
        if view is None or view.record.run_id != run.id:
            return None
        load = self.hub.motion.sim_force
        known = float(np.linalg.norm(load)) if load is not None else 0.0
        hung = (f"a load of {known:.3f} N hung on the simulated sphere when this reference was taken"
                if known > LOADED_REFERENCE_N else "")
        if not view.record.reliable:
            final.update(status="failed", message="not set as the unloaded reference: the estimate is unreliable "
                         f"({view.record.message})" + (f"; {hung}" if hung else "; is a load hanging?"))
            return None
        model_est = outcome.model_estimate
        warning = f"{hung}: tared forces are measured from a loaded shape" if hung else ""
        ref = Reference(run.id, view.record.captured_at or time.time(), ro(view.record.q()), view.q_at_capture,
                        warning, model_est, self.hub.setup.version, capture=capture, method=run.method)
        self._publish(reference=ref)
        if warning:
            final["message"] = f"reference set, but: {warning}"
        if capture is not None:  # kept for a restart, off this thread (compressing its frames takes a while)
            self._keeper.submit(self._keep_reference, ref, run.method, capture, setup_fingerprint(self.hub.setup))
        return ref

    def _warm_reference(self, job: _Job, ref: Reference) -> None:
        """The new reference's precomputations, once its run is finished."""
        run, setup, model_est = job.run, self.hub.setup, ref.estimate
        if self._warm and isinstance(model_est, JointEstimate):  # the first tared force then costs what the next ones do
            try:
                warm_reference(model_est, setup.cameras, setup.config,
                               options=estimators.EstimateRequest.options_for(run.method, setup.model_uncertainty))
            except TriRodError as exc:
                log.info("warming the reference %s failed (%s): its first tared force pays for it", run.id, exc)


    # ------------------------------------------------------------------ the reference, kept
    def _keep_reference(self, ref: Reference, method: str, capture: Capture, fingerprint: str) -> None:
        """The reference and its frames into the run store: a restarted server takes it up."""
        record = {"run_id": ref.run_id, "captured_at": ref.captured_at, "q_rad": vec(ref.q),
                  "q_at_capture_rad": vec(ref.q_at_capture), "load_warning": ref.load_warning, "method": method,
                  "setup": fingerprint}
        try:
            self.store.put_reference(record, capture.images)
        except Exception as exc:  # noqa: BLE001 - the reference works without being kept
            log.warning("the unloaded reference %s is not kept for a restart: %s", ref.run_id, exc)

    def _restore_reference(self) -> None:
        """The kept reference, estimated again from its frames (the tare needs the estimator's
        own state, which is not stored), when the setup is the one it was taken with."""
        if self.estimators_unavailable:
            return
        kept = self.store.reference()
        if kept is None:
            return
        record, frames = kept
        setup = self.hub.setup
        if record.get("setup") != setup_fingerprint(setup):
            self._publish(message=f"the unloaded reference {record.get('run_id')} was taken with another robot "
                                  "model or camera calibration: set a new one")
            return
        try:
            est = estimation_joints(frames, setup, record)
        except (TriRodError, ValueError) as exc:
            log.warning("the kept unloaded reference %s could not be estimated again: %s", record.get("run_id"), exc)
            return
        if not (est.converged and est.reliable):
            log.warning("the kept unloaded reference %s is unreliable now (%s)", record.get("run_id"), est.message)
            return
        ref = Reference(str(record["run_id"]), float(record["captured_at"]), ro(est.q),
                        ro(record["q_at_capture_rad"]), str(record.get("load_warning", "")), est, setup.version)
        self._publish(reference=ref, message=f"unloaded reference {ref.run_id} taken up again (kept in the run store)")
        if self._warm:
            try:
                warm_reference(est, setup.cameras, setup.config,
                               options=estimators.EstimateRequest.options_for(est.method, setup.model_uncertainty))
            except TriRodError as exc:
                log.info("warming the kept reference failed (%s)", exc)


def setup_fingerprint(setup) -> str:
    """What a reference depends on: the robot model and the cameras in use (a hash)."""
    import hashlib
    import json

    from model.imaging.camera import camera_to_dict
    from model.mechanics.config import to_dict

    blob = json.dumps({"config": to_dict(setup.config), "cameras": [camera_to_dict(c) for c in setup.cameras]},
                      sort_keys=True, default=float)
    return hashlib.sha256(blob.encode()).hexdigest()


def estimation_joints(frames, setup, record) -> JointEstimate:
    """The reference's joints estimate from its kept frames (as the run that set it made it)."""
    from model.estimation import estimate_joints

    return estimate_joints(list(frames), setup.cameras, setup.config, q0=np.asarray(record["q_at_capture_rad"]),
                           method=str(record["method"]),
                           options=estimators.EstimateRequest.options_for(str(record["method"]),
                                                                          setup.model_uncertainty))


def _finished_message(run: Run) -> str:
    if run.kind == "position" and run.position_outcome is not None:
        o = run.position_outcome
        err = "" if o.error_m is None else f"; the cameras measure the sphere {o.error_m * 1e3:.3f} mm from the target"
        model = "" if o.model_error_m is None or o.error_m is None else \
            f", the model at the present joints puts it {o.model_error_m * 1e3:.2f} mm away (the model's mismatch)"
        return f"positioning run {run.id} {run.status}: {o.message}{err}{model}"
    if run.status == "done":
        r = run.result
        what = "" if r is None else (f"|F| = {r.force_norm_n:.3f} N" if r.force_n is not None
                                     else f"q = {', '.join(f'{v:.2f}' for v in r.q_deg)} deg")
        return f"{run.kind} run {run.id} done: {what}" + ("" if r is None or r.reliable else " (unreliable)")
    return f"{run.kind} run {run.id} {run.status}: {run.message}"
