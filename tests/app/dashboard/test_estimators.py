"""The runs service's estimator call: a tracking run's tared force goes frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from app.contracts.estimates import EstimationOptions
from app.dashboard import estimators
from app.dashboard.parts import Reference
from model import DEFAULT_CONFIG
from model.estimation import estimate_joints
from model.imaging.twin import twin_images

from .fakes import half_twin_and_joints

Q = np.radians([20.0, 30.0, 25.0])
F = (0.0, 0.0, -0.3)


@pytest.fixture(scope="module")
def twin_and_reference():
    twin, est = half_twin_and_joints(Q)
    ref = Reference(run_id="ref", captured_at=0.0, q=np.asarray(est.q), q_at_capture=Q, load_warning="", estimate=est)
    return twin, ref


def _request(twin, ref, options, seed):
    return estimators.EstimateRequest("force", "geom-lm", options, twin_images(twin, Q, F, rng=seed),
                                      twin.nominal_cameras, DEFAULT_CONFIG, Q, ref, "run", 0.0)


def _estimate(request, session):
    return estimators.estimate(request, lambda _fraction: None, lambda: False, session)


def test_a_tracking_run_refines_its_tared_force_from_the_last_frame(twin_and_reference):
    twin, ref = twin_and_reference
    track = EstimationOptions(track=True)
    session: dict = {}
    kinds = [_estimate(_request(twin, ref, track, 10 + k), session).record.tracking for k in range(3)]
    assert kinds == ["full", "photometric", "photometric"]
    last = _estimate(_request(twin, ref, track, 20), session).record
    assert last.reliable and last.tared and last.reference_run_id == "ref"
    assert last.force_n[2] == pytest.approx(-0.3, abs=0.01)


def test_a_new_reference_restarts_the_tracked_force_and_single_estimates_are_full(twin_and_reference):
    twin, ref = twin_and_reference
    track = EstimationOptions(track=True)
    session: dict = {}
    for k in range(2):
        _estimate(_request(twin, ref, track, 30 + k), session)
    again = estimate_joints(twin_images(twin, Q, rng=2), twin.nominal_cameras, DEFAULT_CONFIG, q0=Q)
    other = Reference(run_id="ref2", captured_at=1.0, q=np.asarray(again.q), q_at_capture=Q, load_warning="",
                      estimate=again)
    assert _estimate(_request(twin, other, track, 40), session).record.tracking == "full"
    single = _estimate(_request(twin, ref, EstimationOptions(), 41), {}).record
    assert single.tracking is None and single.reliable
