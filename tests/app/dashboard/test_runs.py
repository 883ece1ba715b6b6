"""The runs service on its own: phases, tracking, cancellation, the reference, limits, persistence.

The motion service drives a fake robot; the previews service a fake camera; the estimator is
a fake that answers with the joints it is shown (so every outcome is known in advance)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from app.contracts.estimates import Estimate, EstimationCreate
from app.dashboard.estimators import EstimateOutcome
from app.dashboard.motion import MotionService, Refused
from app.dashboard.previews import PreviewService
from app.dashboard.runs import MAX_QUEUED, RunService
from app.dashboard.store import INTERRUPTED_MESSAGE, RunStore

from ..conftest_helpers import wait_for
from .fakes import FakeCameras, FakeRobot, make_hub

D = math.radians


class FakeEstimator:
    """Answers with the hinted joints (joints) or a fixed force (force), after ``delay`` seconds."""

    def __init__(self, delay: float = 0.02, force=(0.0, 0.0, -0.3)) -> None:
        self.delay = delay
        self.force = np.asarray(force, dtype=float)
        self.requests = []
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, request, progress, cancelled, session):
        self.requests.append(request)
        for k in range(4):
            self.gate.wait()
            progress(k / 4)
            time.sleep(self.delay / 4)
        q = np.asarray(request.q_hint, dtype=float)
        common = dict(method=request.method, converged=True, reliable=True, message="ok",
                      q_rad=q.tolist(), q_deg=np.degrees(q).tolist(), time_s=self.delay, run_id=request.run_id,
                      captured_at=request.captured_at)
        if request.kind == "joints":
            record = Estimate(kind="joints", q_std_rad=[1e-3] * 3, **common)
            return EstimateOutcome(record, q, None, {"joints": q})
        tared = request.reference is not None
        record = Estimate(kind="force", force_n=self.force.tolist(), force_norm_n=float(np.linalg.norm(self.force)),
                          force_std_n=[0.002] * 3, tared=tared,
                          reference_run_id=None if not tared else request.reference.run_id, **common)
        return EstimateOutcome(record, q, self.force, None)


@pytest.fixture()
def world(tmp_path):
    hub = make_hub()
    robot = FakeRobot(speed=D(60))
    motion = MotionService(hub, robot, rate_hz=200.0)
    hub.publish(motion.initial_part())
    cams = FakeCameras()
    previews = PreviewService(hub, cams, rate_hz=20.0, preview_width=160)
    store = RunStore(tmp_path / "runs.sqlite3")
    est = FakeEstimator()
    runs = RunService(hub, store, previews, estimate=est, warm_up=False)  # a fake estimator: no caches to build
    hub.publish(runs.initial_part())
    for s in (motion, previews, runs):
        s.start()
    yield hub, robot, motion, runs, store, est, cams
    runs.close()
    previews.close()
    motion.close()
    store.close()


def _submit(runs, kind, **options):
    return runs.submit(EstimationCreate.model_validate({"kind": kind, "options": options}))


def _finished(store, run_id, timeout=10.0):
    return wait_for(lambda: (r := store.get(run_id)) is not None and r.final and r, timeout, what=f"run {run_id}")


def test_a_single_estimate_settles_then_captures_then_fits(world):
    hub, robot, motion, runs, store, est, cams = world
    goal = np.radians([20.0, 10.0, 5.0])
    motion.move_joints(goal).result(2)
    published = []
    publish = hub.publish

    def recording(part):  # every part the runs service publishes, in order
        if type(part).__name__ == "RunsPart" and part.active is not None:
            published.append(part.active.phase)
        publish(part)

    hub.publish = recording
    run = _submit(runs, "joints")  # while the robot still moves
    done = _finished(store, run.id)
    phases = [p for i, p in enumerate(published) if i == 0 or published[i - 1] != p]
    assert phases == ["settle", "capture", "fit"]
    assert done.status == "done" and done.phase == "finished" and done.progress == 1.0 and done.iterations == 1
    assert done.timings.settle_s > 0.05 and done.timings.capture_s >= 0 and done.timings.fit_s > 0
    # the frames were taken once the robot had settled at the goal: the hint is the goal
    assert np.allclose(est.requests[-1].q_hint, goal, atol=D(0.2))
    view = hub.runs.joints
    assert view is not None and view.record.run_id == run.id and hub.runs.latest == "joints"


def test_a_tracking_run_estimates_at_camera_rate_until_cancelled_and_keeps_its_results(world):
    hub, robot, motion, runs, store, est, cams = world
    run = _submit(runs, "joints", track=True)
    wait_for(lambda: (a := hub.runs.active) is not None and a.iterations >= 20 and a, 10, what="20 estimates")
    active = hub.runs.active
    assert active.track and active.rate_hz is not None and active.rate_hz > 10.0
    stored = store.get(run.id)
    assert stored.status == "running" and stored.result is not None and stored.iterations > 0  # partial, persisted
    runs.cancel(run.id)
    done = _finished(store, run.id)
    assert done.status == "cancelled" and done.message == "cancelled" and done.iterations >= 20
    assert done.result is not None


def test_a_tared_force_needs_the_reference_and_uses_it(world):
    hub, robot, motion, runs, store, est, cams = world
    with pytest.raises(Refused, match="no unloaded reference"):
        _submit(runs, "force")
    ref_run = _submit(runs, "joints", set_reference=True)
    assert _finished(store, ref_run.id).status == "done"
    ref = hub.runs.reference
    assert ref is not None and ref.run_id == ref_run.id and ref.load_warning == ""
    force = _finished(store, _submit(runs, "force").id)
    assert force.status == "done" and force.result.tared and force.result.reference_run_id == ref_run.id
    assert est.requests[-1].reference is ref
    motion.move_joints(np.radians([3.0, 0.0, 0.0])).result(2)
    wait_for(lambda: hub.motion.settled and np.max(np.abs(hub.motion.q_present - ref.q_at_capture)) > D(1), 5)
    with pytest.raises(Refused, match="moved since the unloaded reference"):
        _submit(runs, "force")


def test_a_reference_taken_with_a_known_load_warns(world):
    hub, robot, motion, runs, store, est, cams = world
    motion.set_sim_load([0.0, 0.0, -0.2]).result(2)
    run = _finished(store, _submit(runs, "joints", set_reference=True).id)
    assert run.status == "done" and "0.200 N hung" in run.message
    assert "0.200 N" in hub.runs.reference.load_warning


def test_the_queue_is_bounded(world):
    hub, robot, motion, runs, store, est, cams = world
    est.gate.clear()  # the first run blocks in its fit
    first = _submit(runs, "joints")
    wait_for(lambda: (a := hub.runs.active) is not None and a.phase == "fit" and a, 5)
    queued = [_submit(runs, "joints") for _ in range(MAX_QUEUED)]
    with pytest.raises(Refused) as info:
        _submit(runs, "joints")
    assert info.value.kind == "busy"
    for r in queued:
        assert runs.cancel(r.id).status == "cancelled"
    est.gate.set()
    assert _finished(store, first.id).status == "done"


def test_an_emergency_stop_cancels_and_a_shutdown_interrupts_keeping_partial_results(world, tmp_path):
    hub, robot, motion, runs, store, est, cams = world
    run = _submit(runs, "joints", track=True)
    wait_for(lambda: (a := hub.runs.active) is not None and a.iterations >= 3, 10)
    runs.cancel_all("cancelled by the emergency stop (test)")
    assert _finished(store, run.id).message == "cancelled by the emergency stop (test)"
    live = _submit(runs, "joints", track=True)
    wait_for(lambda: (a := hub.runs.active) is not None and a.id == live.id and a.iterations >= 3, 10)
    runs.close()
    cut = store.get(live.id)
    assert cut.status == "failed" and cut.message == INTERRUPTED_MESSAGE and cut.result is not None


def test_a_run_fails_with_the_reason_when_the_robot_does_not_settle(world, monkeypatch):
    hub, robot, motion, runs, store, est, cams = world
    import app.dashboard.runs as runs_module

    monkeypatch.setattr(runs_module, "SETTLE_TIMEOUT_S", 0.3)
    robot.speed = D(1.0)  # a long way at 1 deg/s
    motion.move_joints(np.radians([30.0, 0.0, 0.0])).result(2)
    run = _finished(store, _submit(runs, "joints").id)
    assert run.status == "failed" and "did not settle within 0.3 s" in run.message


def test_with_fit_processes_the_service_keeps_one_spare_and_offers_it_to_one_run(tmp_path):
    """``fit_process``: a spare fit process is started with the service, a run's session hands it
    out once (a second ask within the run gets none), the run's end ends it (used or not) and
    starts the next spare, and the service's close ends that one."""
    from app.dashboard import estimators

    hub = make_hub()
    motion = MotionService(hub, FakeRobot(speed=D(60)), rate_hz=200.0)
    hub.publish(motion.initial_part())
    previews = PreviewService(hub, FakeCameras(), rate_hz=20.0, preview_width=160)
    store = RunStore(tmp_path / "runs.sqlite3")
    taken = []

    def estimate(request, progress, cancelled, session):
        take = session[estimators.FIT_CHILD_KEY]
        taken.append((session[estimators.FIT_PROCESS_KEY], take(), take()))
        return FakeEstimator(delay=0.0)(request, progress, cancelled, session)

    runs = RunService(hub, store, previews, motion=motion, estimate=estimate, warm_up=False, fit_process=True)
    hub.publish(runs.initial_part())
    for service in (motion, previews, runs):
        service.start()
    try:
        spare = runs._spare
        assert spare is not None and spare.alive
        run = _submit(runs, "joints")
        _finished(store, run.id)
        assert taken and taken[0][0] is True and taken[0][1] is spare and taken[0][2] is None
        wait_for(lambda: not spare.alive and runs._spare is not None, 10.0)
        restocked = runs._spare
        assert restocked is not spare and restocked.alive
    finally:
        runs.close()
        previews.close()
        motion.close()
        store.close()
    assert not restocked.alive and runs._spare is None
