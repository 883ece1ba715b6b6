"""Model calibration from the dashboard (the paper's IV-A step; issue 12).

A run moves the robot through a few poses (each move checked by the motion service like any
joint command; settling detected from the servo state, as the runs service does), captures
each unloaded, and at the poses marked ``load`` hangs the known mass (simulated robot: the
motion service's simulated load) or asks a person to hang it (a real robot, or ``hang =
"ask"``: ``POST /api/calibration/model/mass``), captures again and has it removed. Then it
fits the joint offsets, the rods' EI scale and the camera poses
(:func:`model.estimation.calibrate_model`, the library behind ``trirod calibrate model``) and
estimates the joints at every pose, and at a held-out pose the fit never saw, with the model
in use and with the calibrated one: the residuals before and after.

Nothing changes until the result is applied: then the calibrated configuration and cameras
are saved in the data directory (``robot.toml``, ``calibration.json``), the motion service
takes the configuration (its path checks and the model it solves), and the hub's
:class:`~app.dashboard.parts.SetupPart` carries both to the estimators, the overlays and the
page (``robot.calibrated``). Discarding a run (or cancelling it) changes nothing.

One run at a time, in its own thread (``trirod-modelcal``); it is cancelled at its next step
(the fit itself, about 10 to 20 s at full resolution, runs to its end and its result is dropped).
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.contracts.calibration import (
    MassHung,
    MassRemoved,
    ModelCalibrationCreate,
    ModelCalibrationPublic,
)
from app.contracts.commands import CameraCalibration
from app.contracts.common import deg, vec
from model.errors import InvalidRequest, TriRodError
from model.imaging.camera import camera_to_dict, cameras_to_dict
from model.mechanics.solver import validate_joints

from .calibration import CalibrationService, check_against_cameras
from .camera_session import NotFound
from .hub import Hub
from .motion import MotionService, Refused
from .parts import GOAL_TOLERANCE
from .path_check import fmt_deg
from .previews import PreviewService

log = logging.getLogger("trirod.model-calibration")

MOVE_TIMEOUT_S = 20.0
"""A pose must be reached and settled within this [s]."""
COMMAND_TIMEOUT_S = 5.0
"""The motion service answers a command within this [s]."""
SWING_PAUSE_S = 1.0
"""Pause after a person hung or removed the mass, for the rods to stop swinging [s]."""
CAPTURE_TRIES = 3
"""Captures taken again when the joints moved during one."""


class _Cancelled(Exception):
    pass


@dataclass
class _Sample:
    pose: int
    q: np.ndarray
    loaded: bool
    mass_g: float | None
    captured_at: float
    images: tuple[np.ndarray, ...] = field(repr=False)


@dataclass
class _Run:
    id: str
    spec: ModelCalibrationCreate
    created_at: float
    simulated: bool
    ask: bool
    setup_version: int
    config: Any
    cameras: tuple
    status: str = "running"
    phase: str = "move"
    progress: float = 0.0
    step: int = 0
    steps: int = 1
    samples: list[_Sample] = field(default_factory=list)
    waiting: dict | None = None
    confirmed: Any = None
    wake: threading.Event = field(default_factory=threading.Event)
    cancel: threading.Event = field(default_factory=threading.Event)
    result: dict | None = None
    calibration: Any = None
    error: str = ""
    message: str = ""
    thread: threading.Thread | None = None
    load_before: np.ndarray | None = None
    refine_cameras: bool = True
    """The spec's choice, or (null) whether the cameras in use are not registered."""
    calibration_entry: dict | None = None
    """The camera file's entry at the start: kept with the cameras when they are not refined."""


RECORD_KEYS = ("joint_offsets_deg", "stiffness_scale", "stiffness_calibrated", "force_model_error", "fit_rms_px",
               "joint_error_rms_deg_before", "joint_error_rms_deg_after", "held_out_error_max_deg_before",
               "held_out_error_max_deg_after", "rms_px_before", "rms_px_after", "refined_cameras")
"""What the saved record keeps of a run's result (the residuals it reached)."""


def model_record(run: _Run, made_at: float) -> dict:
    """The record saved beside the calibrated configuration: when it was applied, by which run,
    with what mass and poses, and the residuals it reached (the calibration card shows it after
    a restart or a reload)."""
    result = run.result or {}
    return {"made_at": float(made_at), "run_id": run.id, "mass_g": float(run.spec.mass_g),
            "poses": len(run.spec.poses), **{k: result.get(k) for k in RECORD_KEYS}}


def camera_entry(run: _Run, record: dict) -> dict | None:
    """The camera file's ``calibration`` entry after the run: cameras kept as registered keep theirs
    (the fixture that placed them); poses refined on the rods say so, with what their intrinsics
    came from (the fixture dropped: they are no longer the robot frame's own)."""
    if not run.refine_cameras:
        return run.calibration_entry
    before = {k: v for k, v in (run.calibration_entry or {}).items() if k != "fixture"}
    return {"refined_on_rods": {"made_at": record["made_at"], "run_id": run.id, "fit_rms_px": record["fit_rms_px"]},
            **({"intrinsics_from": before} if before else {})}


class ModelCalibrationService:
    """One model calibration run at a time; its result waits for apply or discard."""

    def __init__(self, hub: Hub, motion: MotionService, previews: PreviewService, calibration: CalibrationService,
                 *, config_path: Path, estimators_unavailable: str | None = None,
                 busy_elsewhere: Callable[[], str] = lambda: "", calibrate=None, estimate_joints=None) -> None:
        """``calibrate`` / ``estimate_joints``: the library calls (default
        :func:`model.estimation.calibrate_model` / :func:`model.estimation.estimate_joints`)."""
        self.hub = hub
        self.motion = motion
        self.previews = previews
        self.calibration = calibration
        self.config_path = Path(config_path)
        self.estimators_unavailable = estimators_unavailable
        self.busy_elsewhere = busy_elsewhere
        self._calibrate = calibrate
        self._estimate_joints = estimate_joints
        self._lock = threading.Lock()
        self._apply_lock = threading.Lock()
        self._run: _Run | None = None
        self._threads: list[threading.Thread] = []

    def close(self) -> None:
        with self._lock:
            run = self._run
        if run is not None:
            run.cancel.set()
            run.wake.set()
        for t in self._threads:
            t.join(2.0)  # a fit under way ends on its own (daemon thread); its result is dropped

    def busy(self) -> str:
        """Why other calibration work must wait ('' if it need not)."""
        run = self._run
        if run is not None and run.status in ("running", "waiting"):
            return f"a model calibration run ({run.id}) is under way: wait or cancel it"
        if any(t.is_alive() for t in self._threads):
            return "the last model calibration run is finishing its fit; try again in a few seconds"
        return ""

    # ------------------------------------------------------------------ commands (any thread)
    def start(self, spec: ModelCalibrationCreate) -> ModelCalibrationPublic:
        if self.estimators_unavailable:
            raise Refused(self.estimators_unavailable, kind="unavailable")
        if self.previews.source is None:
            raise Refused(self.previews.unavailable or "cameras not available", kind="unavailable")
        setup, motion = self.hub.setup, self.hub.motion
        targets = [p.q_rad for p in spec.poses] + ([spec.held_out_rad] if spec.held_out_rad is not None else [])
        for k, q in enumerate(targets):
            where = f"poses[{k}].q_rad" if k < len(spec.poses) else "held_out_rad"
            try:
                validate_joints(setup.config, np.asarray(q, float))
            except InvalidRequest as exc:
                raise Refused(f"{where}: {exc}") from None
        if motion.stopped:
            raise Refused(f"the robot is stopped ({motion.stop_reason}); release the stop first")
        simulated = motion.sim_force is not None
        ask = spec.hang == "ask" or not simulated
        if simulated and ask and float(np.linalg.norm(motion.sim_force)) > 0.0:
            raise Refused("a load hangs on the simulated sphere: the unloaded captures need none (remove it with "
                          "PUT /api/simulation/load)")
        with self._lock:
            reason = self.busy() or self.busy_elsewhere()
            if reason:
                raise Refused(reason)
            self._threads = [t for t in self._threads if t.is_alive()]
            n_load = sum(1 for p in spec.poses if p.load)
            run = _Run(uuid.uuid4().hex[:12], spec, time.time(), simulated, ask, setup.version, setup.config,
                       tuple(setup.cameras), steps=len(targets) + 2 * n_load + 2,
                       refine_cameras=(not setup.cameras_registered) if spec.refine_cameras is None
                       else spec.refine_cameras, calibration_entry=setup.calibration_entry)
            run.message = "starting"
            self._run = run
            t = threading.Thread(target=self._work, args=(run,), name="trirod-modelcal", daemon=True)
            run.thread = t
            self._threads.append(t)
            t.start()
            log.info("model calibration run %s started (%d poses)", run.id, len(spec.poses))
            return self._public(run)

    def current(self) -> ModelCalibrationPublic:
        with self._lock:
            return self._public(self._current())

    def confirm(self, body: MassHung | MassRemoved) -> ModelCalibrationPublic:
        """A person says the mass hangs (how many grams) or was removed."""
        with self._lock:
            run = self._current()
            want = None if run.waiting is None else run.waiting["action"]
            given = "hang" if isinstance(body, MassHung) else "remove"
            if want is None:
                raise Refused("the run is not waiting for a mass" + (
                    "" if run.ask else " (this run hangs the simulated mass itself)"))
            if want != given:
                raise Refused(f"the run waits for the mass to be {'hung' if want == 'hang' else 'removed'}")
            run.confirmed = body
            run.waiting = None
            run.status = "running"
            run.wake.set()
            return self._public(run)

    def apply(self) -> ModelCalibrationPublic:
        """Save and use the calibrated configuration and cameras (only a fitted run's)."""
        with self._apply_lock:  # one apply at a time: the second finds the run gone
            return self._apply()

    def _apply(self) -> ModelCalibrationPublic:
        with self._lock:
            run = self._current()
            if run.status != "fitted":
                raise Refused(f"the run is {run.status}: only a fitted run's result can be applied")
            if self.hub.setup.version != run.setup_version:
                raise Refused("the calibration in use changed since this run started; run the model calibration "
                              "again")
            cal = run.calibration
        made_at = time.time()
        record = model_record(run, made_at)
        entry = camera_entry(run, record)
        data = cameras_to_dict(list(cal.cameras), **({"calibration": entry} if entry is not None else {}))
        check_against_cameras(data["cameras"], self.previews.count, self.previews.frame_size)
        old = self.hub.setup.config
        self._wait(self.motion.set_config(cal.config))
        try:
            self.calibration.set_model(cal.config, data, self.config_path, uncertainty=cal.uncertainty,
                                       record=record)
        except BaseException:
            self._wait(self.motion.set_config(old))
            raise
        with self._lock:
            run.status, run.phase = "applied", "finished"
            run.message = "applied: the calibrated model and cameras are in use and saved"
            if self._run is run:
                self._run = None
            log.info("model calibration run %s applied", run.id)
            return self._public(run)

    def discard(self) -> ModelCalibrationPublic:
        """Cancel a run under way or drop a fitted result; nothing changes."""
        with self._lock:
            run = self._current()
            if run.status in ("running", "waiting"):
                run.status, run.message = "cancelled", "cancelled: nothing changed"
            elif run.status == "fitted":
                run.status, run.message = "cancelled", "discarded: nothing changed"
            run.cancel.set()
            run.wake.set()
            self._run = None
            public = self._public(run)
        if run.thread is not None and run.phase != "fit":
            run.thread.join(2.0)  # a run between steps stops at once (a fit runs to its end)
        return public

    # ------------------------------------------------------------------ the run (its thread)
    def _work(self, run: _Run) -> None:
        spec = run.spec
        try:
            if run.simulated and not run.ask:
                run.load_before = np.array(self.hub.motion.sim_force)
                self._wait(self.motion.set_sim_load([0.0, 0.0, 0.0]))
            targets = [(k, np.asarray(p.q_rad, float), p.load) for k, p in enumerate(spec.poses)]
            if spec.held_out_rad is not None:
                targets.append((-1, np.asarray(spec.held_out_rad, float), False))
            for k, q, load in targets:
                name = "the held-out pose" if k < 0 else f"pose {k + 1} of {len(spec.poses)}"
                self._set(run, "move", f"moving to {name}, q = {fmt_deg(q)}")
                self._move(run, q)
                self._set(run, "capture", f"capturing {name} unloaded")
                run.samples.append(self._capture(run, k, q, None))
                self._advance(run)
                if load:
                    mass = self._hang(run, k, q)
                    self._set(run, "capture", f"capturing {name} with {mass:g} g hanging")
                    run.samples.append(self._capture(run, k, q, mass))
                    self._advance(run)
                    self._unhang(run, k, q, mass)
                    self._advance(run)
            self._set(run, "fit", "fitting joint offsets, EI scale and camera poses (10 to 30 s)")
            cal = self._fit(run)
            self._advance(run)
            self._check(run)
            self._set(run, "evaluate", "estimating the joints at every pose, before and after")
            result = self._evaluate(run, cal)
            self._check(run)
            with self._lock:
                if run.status == "running":
                    run.calibration, run.result = cal, result
                    run.status, run.phase, run.progress = "fitted", "finished", 1.0
                    run.message = "fitted: check the residuals before and after, then apply or discard"
            log.info("model calibration run %s fitted", run.id)
        except _Cancelled:
            pass
        except Exception as exc:  # the run fails with its reason, nothing changes
            expected = isinstance(exc, (Refused, TriRodError, ValueError))
            if not expected:
                log.exception("model calibration run %s", run.id)
            why = exc.reason if isinstance(exc, Refused) else (
                str(exc) if expected else f"{type(exc).__name__}: {exc}")
            with self._lock:
                if run.status in ("running", "waiting"):
                    run.status, run.phase, run.error = "failed", "finished", why
                    run.waiting = None
                    run.message = f"failed: {why}"
        finally:
            for s in run.samples:  # the images are not needed any more
                s.images = ()
            if run.load_before is not None:
                try:
                    self._wait(self.motion.set_sim_load(run.load_before))
                except Exception as exc:  # noqa: BLE001 - a closed motion service at shutdown
                    log.warning("the simulated load was not restored: %s", exc)

    def _check(self, run: _Run) -> None:
        if run.cancel.is_set():
            raise _Cancelled()

    def _set(self, run: _Run, phase: str, message: str) -> None:
        self._check(run)
        with self._lock:
            run.phase, run.message = phase, message

    def _advance(self, run: _Run) -> None:
        with self._lock:
            run.step += 1
            run.progress = min(0.99, run.step / run.steps)

    def _wait(self, fut: cf.Future) -> Any:
        try:
            return fut.result(COMMAND_TIMEOUT_S)
        except cf.TimeoutError:
            raise Refused("the robot's control loop did not answer in time") from None

    def _move(self, run: _Run, q: np.ndarray) -> None:
        try:
            self._wait(self.motion.move_joints(q))
        except Refused as exc:
            raise Refused(f"the move to q = {fmt_deg(q)} was refused: {exc.reason}") from None
        self._set(run, "settle", run.message)
        self._settle(run, q)

    def _settle(self, run: _Run, q: np.ndarray) -> None:
        """Until the motion service reports the robot at ``q`` and still (the runs service's rule)."""
        deadline = time.monotonic() + MOVE_TIMEOUT_S
        seq = self.hub.seq
        while True:
            self._check(run)
            m = self.hub.motion
            if m.stopped:
                raise Refused(f"the robot stopped ({m.stop_reason})")
            if np.max(np.abs(np.asarray(m.q_goal) - q)) > 1e-9:
                raise Refused(f"the robot was moved during the calibration (goal {fmt_deg(m.q_goal)}, the run's "
                              f"{fmt_deg(q)})")
            if m.settled and np.max(np.abs(np.asarray(m.q_present) - q)) <= GOAL_TOLERANCE:
                return
            if time.monotonic() > deadline:
                raise Refused(f"the robot did not settle at q = {fmt_deg(q)} within {MOVE_TIMEOUT_S:g} s")
            seq = self.hub.wait(seq, 0.05).seq

    def _capture(self, run: _Run, pose: int, q: np.ndarray, mass: float | None) -> _Sample:
        for _ in range(CAPTURE_TRIES):
            self._check(run)
            before = np.array(self.hub.motion.q_present)
            cap = self.previews.capture()
            after = np.array(self.hub.motion.q_present)
            if np.max(np.abs(after - before)) <= GOAL_TOLERANCE:
                self.previews.offer(cap, after)
                return _Sample(pose, 0.5 * (before + after), mass is not None, mass, cap.time, cap.images)
            self._settle(run, q)
        raise Refused(f"the joints kept moving during the captures at q = {fmt_deg(q)}")

    def _force(self, run: _Run, mass_g: float) -> np.ndarray:
        return 1e-3 * float(mass_g) * np.asarray(run.config.gravity, float)

    def _hang(self, run: _Run, pose: int, q: np.ndarray) -> float:
        mass = float(run.spec.mass_g)
        if not run.ask:
            self._set(run, "hang", f"hanging {mass:g} g on the simulated sphere")
            self._wait(self.motion.set_sim_load(self._force(run, mass)))
            self._settle(run, q)
            return mass
        body = self._ask(run, "hang", mass, pose, q, f"waiting: hang {mass:g} g on the sphere, then confirm "
                                                     "the mass hung (grams)")
        time.sleep(SWING_PAUSE_S)
        self._settle(run, q)
        return float(body.mass_g)

    def _unhang(self, run: _Run, pose: int, q: np.ndarray, mass: float) -> None:
        if not run.ask:
            self._set(run, "unhang", "removing the simulated mass")
            self._wait(self.motion.set_sim_load([0.0, 0.0, 0.0]))
        else:
            self._ask(run, "remove", mass, pose, q, f"waiting: remove the {mass:g} g mass, then confirm")
            time.sleep(SWING_PAUSE_S)
        self._settle(run, q)

    def _ask(self, run: _Run, action: str, mass: float, pose: int, q: np.ndarray, message: str):
        self._check(run)
        with self._lock:
            run.phase = "hang" if action == "hang" else "unhang"
            run.status, run.message, run.confirmed = "waiting", message, None
            run.waiting = {"action": action, "mass_g": mass, "pose": pose, "q_deg": deg(q)}
            run.wake.clear()
        while True:
            run.wake.wait(0.5)
            self._check(run)
            with self._lock:
                if run.confirmed is not None:
                    body, run.confirmed = run.confirmed, None
                    run.message = "confirmed"
                    return body

    def _fit(self, run: _Run):
        if self._calibrate is None:
            from model.estimation import calibrate_model

            self._calibrate = calibrate_model
        unloaded = {s.pose: s for s in run.samples if not s.loaded and s.pose >= 0}
        frames = [(list(s.images), s.q) for s in unloaded.values()]
        pairs = [(list(unloaded[s.pose].images), list(s.images), unloaded[s.pose].q, self._force(run, s.mass_g))
                 for s in run.samples if s.loaded]
        return self._calibrate(frames, pairs, list(run.cameras), run.config, refine_cameras=run.refine_cameras)

    def _evaluate(self, run: _Run, cal) -> dict:
        if self._estimate_joints is None:
            from model.estimation import estimate_joints

            self._estimate_joints = estimate_joints
        residuals = []
        for s in run.samples:
            if s.loaded:
                continue
            self._check(run)
            errs, rms = [], []
            for cams, cfg in ((run.cameras, run.config), (cal.cameras, cal.config)):
                est = self._estimate_joints(list(s.images), list(cams), cfg, q0=s.q)
                errs.append(np.asarray(est.q, float) - s.q)
                rms.append(float(est.rms_px) if math.isfinite(est.rms_px) else None)
            residuals.append({"pose": s.pose, "held_out": s.pose < 0, "q_deg": deg(s.q),
                              "error_before_deg": deg(errs[0]), "error_after_deg": deg(errs[1]),
                              "rms_px_before": rms[0], "rms_px_after": rms[1]})
        fitted = [r for r in residuals if not r["held_out"]]
        held = [r for r in residuals if r["held_out"]]

        def rms_deg(key):
            return float(np.sqrt(np.mean(np.square([r[key] for r in fitted])))) if fitted else 0.0

        def mean(key):
            vals = [r[key] for r in residuals if r[key] is not None]
            return float(np.mean(vals)) if vals else None

        details = cal.details.get("stiffness") or {}
        n_loaded = sum(1 for s in run.samples if s.loaded)
        return {
            "joint_offsets_rad": vec(cal.config.joint_offsets), "joint_offsets_deg": vec(cal.joint_offsets_deg),
            "stiffness_scale": float(cal.stiffness_scale), "stiffness_calibrated": n_loaded > 0,
            "force_model_error": float(cal.force_model_error), "fit_rms_px": float(cal.rms_px),
            "camera_rotation_deg": [vec(r) for r in np.asarray(cal.camera_rotation_deg).reshape(-1, 3)],
            "camera_translation_mm": [vec(t) for t in np.asarray(cal.camera_translation_mm).reshape(-1, 3)],
            "force_errors_n": [vec(e) for e in details.get("force_errors_n", [])],
            "residuals": residuals,
            "joint_error_rms_deg_before": rms_deg("error_before_deg"),
            "joint_error_rms_deg_after": rms_deg("error_after_deg"),
            "held_out_error_max_deg_before": max(abs(x) for x in held[0]["error_before_deg"]) if held else None,
            "held_out_error_max_deg_after": max(abs(x) for x in held[0]["error_after_deg"]) if held else None,
            "rms_px_before": mean("rms_px_before"), "rms_px_after": mean("rms_px_after"),
            "fit_time_s": float(cal.time_s), "refined_cameras": run.refine_cameras,
            "cameras": [CameraCalibration.model_validate(camera_to_dict(c), strict=False) for c in cal.cameras],
        }

    # ------------------------------------------------------------------ helpers (with the lock)
    def _current(self) -> _Run:
        if self._run is None:
            raise NotFound("no model calibration run: start one with POST /api/calibration/model")
        return self._run

    def _public(self, run: _Run) -> ModelCalibrationPublic:
        spec = run.spec
        samples = [{"pose": s.pose, "q_rad": vec(s.q), "q_deg": deg(s.q), "loaded": s.loaded, "mass_g": s.mass_g,
                    "captured_at": s.captured_at} for s in run.samples]
        return ModelCalibrationPublic.model_validate({
            "id": run.id, "status": run.status, "phase": run.phase, "progress": round(run.progress, 4),
            "created_at": run.created_at, "simulated": run.simulated, "hang": "ask" if run.ask else "auto",
            "mass_g": float(spec.mass_g), "poses": [p.model_dump() for p in spec.poses],
            "held_out_rad": spec.held_out_rad, "samples": samples, "waiting_for": run.waiting,
            "result": run.result, "error": run.error, "message": run.message})
