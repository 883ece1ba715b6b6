"""Force tracking's fits in a child process (app.dashboard.fit_process): the same estimates as
the trackers in the run thread, errors and cancellation carried back, the child ended with
its run."""

from __future__ import annotations

import time
from multiprocessing import shared_memory

import numpy as np
import pytest

from app.contracts.estimates import EstimationOptions
from app.dashboard import estimators
from app.dashboard.fit_process import FitChild, ForceTrackerProcess
from app.dashboard.parts import Reference
from model import DEFAULT_CONFIG
from model.errors import InvalidRequest
from model.estimation import Cancelled, ForceTracker, UntaredForceTracker
from model.imaging.twin import twin_images

from .fakes import half_twin_and_joints

Q = np.radians([20.0, 30.0, 25.0])
F = (0.02, 0.0, -0.3)


@pytest.fixture(scope="module")
def twin_and_reference():
    return half_twin_and_joints(Q)


def test_the_child_gives_the_estimates_the_trackers_give_in_this_process(twin_and_reference):
    twin, ref = twin_and_reference
    frames = [twin_images(twin, Q, F, rng=10 + k) for k in range(3)]
    here = UntaredForceTracker(twin.nominal_cameras, DEFAULT_CONFIG)
    there = ForceTrackerProcess("untared", twin.nominal_cameras, DEFAULT_CONFIG, method="geom-lm", z_only=False)
    tared_here = ForceTracker(twin.nominal_cameras, DEFAULT_CONFIG, ref)
    tared_there = ForceTrackerProcess("tared", twin.nominal_cameras, DEFAULT_CONFIG, method="geom-lm",
                                      z_only=False, reference=ref)
    try:
        for images in frames:
            a, b = here.update(images, Q), there.update(images, Q)
            assert np.array_equal(a.force, b.force) and np.array_equal(a.covariance, b.covariance)
            assert a.reliable == b.reliable and a.reasons == b.reasons
            c, d = tared_here.update(images), tared_there.update(images)
            assert np.array_equal(c.force, d.force) and np.array_equal(c.covariance, d.covariance)
            assert d.reliable and d.tared and d.details["tracking"] == c.details["tracking"]
        assert tared_there.reference is ref  # the caller's object, for its identity checks
        block = there._shm.name  # the frames' shared block
    finally:
        there.close()
        tared_there.close()
    assert not there.alive and not tared_there.alive
    with pytest.raises(FileNotFoundError):  # unlinked with its child
        shared_memory.SharedMemory(name=block)


def test_an_error_in_the_child_is_raised_in_the_caller_and_the_child_goes_on(twin_and_reference):
    twin, _ = twin_and_reference
    there = ForceTrackerProcess("untared", twin.nominal_cameras, DEFAULT_CONFIG, method="geom-lm", z_only=False)
    try:
        with pytest.raises(InvalidRequest):
            there.update([np.zeros((10, 10), np.uint8)], Q)  # one image for two cameras
        est = there.update(twin_images(twin, Q, F, rng=3), Q)
        assert np.all(np.isfinite(est.force))
    finally:
        there.close()


def test_a_cancelled_frame_kills_the_child_and_says_cancelled(twin_and_reference):
    twin, _ = twin_and_reference
    there = ForceTrackerProcess("untared", twin.nominal_cameras, DEFAULT_CONFIG, method="geom-lm", z_only=False)
    images = twin_images(twin, Q, F, rng=4)
    there.update(images, Q)  # started
    asked = time.monotonic()
    with pytest.raises(Cancelled):
        there.update(images, Q, should_stop=lambda: time.monotonic() - asked > 0.01)
    assert time.monotonic() - asked < 3.0
    assert not there.alive
    there.close()  # again: nothing left to do


def test_a_tracking_run_session_fits_in_a_child_and_ends_it(twin_and_reference):
    twin, est = twin_and_reference
    ref = Reference(run_id="ref", captured_at=0.0, q=np.asarray(est.q), q_at_capture=Q, load_warning="", estimate=est)
    spares = [FitChild((twin.nominal_cameras, DEFAULT_CONFIG))]  # warms up on these cameras meanwhile
    session: dict = {estimators.FIT_PROCESS_KEY: True, estimators.FIT_CHILD_KEY: lambda: spares.pop() if spares else None}
    for opts in (EstimationOptions(track=True), EstimationOptions(track=True, tare=False)):
        request = estimators.EstimateRequest("force", "geom-lm", opts, twin_images(twin, Q, F, rng=5),
                                             twin.nominal_cameras, DEFAULT_CONFIG, Q, ref, "run", 0.0)
        out = estimators.estimate(request, lambda _f: None, lambda: False, session)
        assert out.record.force_n[2] == pytest.approx(F[2], abs=0.05 if not opts.tare else 0.01)
    children = [session["force_tracker"], session["untared_tracker"]]
    assert all(isinstance(c, ForceTrackerProcess) and c.alive for c in children)
    assert not spares  # the first tracker took the spare, the second started its own
    estimators.close_session(session)
    assert not any(c.alive for c in children)
    estimators.close_session({estimators.FIT_PROCESS_KEY: True})  # nothing held: nothing to end


def test_a_tracker_kind_without_its_reference_is_refused():
    with pytest.raises(ValueError, match="reference"):
        ForceTrackerProcess("tared", [], DEFAULT_CONFIG, method="geom-lm", z_only=False)
    with pytest.raises(ValueError, match="kind"):
        ForceTrackerProcess("joints", [], DEFAULT_CONFIG, method="geom-lm", z_only=False)
