"""The tare map: Gaussian-process regression of the model's mismatch over the joints."""

from __future__ import annotations

import numpy as np
import pytest

from model.errors import InvalidRequest
from model.estimation.tare_map import TareMap, fit_tare_map, survey_joints

LO, HI = np.radians([10.0, 10.0, 10.0]), np.radians([80.0, 80.0, 80.0])


def _mismatch(q: np.ndarray) -> np.ndarray:
    """A smooth stand-in for b(q) [N], of the twin's size (tens of mN about a mean of 0.1 N)."""
    q = np.atleast_2d(q)
    return np.stack([0.07 + 0.03 * np.sin(2 * q[:, 0]) * np.cos(q[:, 1]),
                     -0.15 + 0.04 * np.cos(1.5 * q[:, 1] + q[:, 2]),
                     -0.02 + 0.05 * np.sin(q[:, 0] + q[:, 2]) - 0.03 * q[:, 1]], axis=1)


def _survey(noise: float, seed: int = 0, per_axis: int = 4):
    rng = np.random.default_rng(seed)
    q = survey_joints(LO, HI, per_axis)
    return q, _mismatch(q) + noise * rng.standard_normal(q.shape)


def test_the_map_predicts_a_smooth_mismatch_between_the_surveyed_joints() -> None:
    q, b = _survey(noise=0.002)
    m = fit_tare_map(q, b)
    rng = np.random.default_rng(1)
    inside = rng.uniform(np.radians(15), np.radians(75), (40, 3))
    pred = np.array([m.predict(x)[0] for x in inside])
    sd = np.array([np.sqrt(m.predict(x)[1] + m.noise_sd**2) for x in inside])
    err = pred - _mismatch(inside)
    assert np.max(np.abs(err)) < 0.006  # from a spread of 30 to 50 mN
    assert np.mean(np.abs(err) < 2 * sd) >= 0.9  # its band holds the truth
    assert all(m.covers(x) for x in inside)


def test_far_from_the_survey_the_map_knows_only_its_prior() -> None:
    q, b = _survey(noise=0.002)
    m = fit_tare_map(q, b)
    mean, var = m.predict(HI + 8.0)
    assert np.allclose(mean, b.mean(axis=0), atol=1e-6)
    assert np.allclose(np.sqrt(var), m.signal_sd, rtol=1e-3)
    assert not m.covers(HI + 8.0)


def test_the_noise_is_the_surveys_own() -> None:
    """The marginal likelihood picks the survey's noise level, not a fixed one."""
    quiet = fit_tare_map(*_survey(noise=0.001, seed=2))
    noisy = fit_tare_map(*_survey(noise=0.02, seed=2))
    assert np.all(quiet.noise_sd <= 0.005)
    assert np.all(noisy.noise_sd >= 0.01) and np.all(noisy.noise_sd <= 0.05)


def test_a_map_round_trips_through_its_dict() -> None:
    m = fit_tare_map(*_survey(noise=0.003, per_axis=3))
    back = TareMap.from_dict(m.to_dict())
    x = np.radians([33.0, 47.0, 21.0])
    assert np.array_equal(back.predict(x)[0], m.predict(x)[0])
    assert np.array_equal(back.predict(x)[1], m.predict(x)[1])


@pytest.mark.parametrize("bad", [
    {"format": "something-else"},
    {"format": "trirod-tare-map", "version": 99},
    {"format": "trirod-tare-map", "version": 1, "points": [{"q_rad": [0, 0, 0]}]},
])
def test_what_is_not_a_map_is_refused(bad) -> None:
    with pytest.raises(InvalidRequest):
        TareMap.from_dict(bad)


def test_bad_surveys_are_refused() -> None:
    q, b = _survey(noise=0.002, per_axis=2)
    with pytest.raises(InvalidRequest, match="n >= 2"):
        fit_tare_map(q[:1], b[:1])
    b_nan = b.copy()
    b_nan[3, 1] = np.nan
    with pytest.raises(InvalidRequest, match="finite"):
        fit_tare_map(q, b_nan)
    with pytest.raises(InvalidRequest):
        fit_tare_map(q, b[:, :2])
    m = fit_tare_map(q, b)
    with pytest.raises(InvalidRequest, match="finite"):
        m.predict([0.1, np.nan, 0.2])


def test_the_survey_grid_moves_one_joint_at_a_time() -> None:
    q = survey_joints(LO, HI, 3)
    assert q.shape == (27, 3) and len({tuple(np.round(r, 9)) for r in q}) == 27
    assert np.all(q >= LO - 1e-12) and np.all(q <= HI + 1e-12)
    moved = np.count_nonzero(np.abs(np.diff(q, axis=0)) > 1e-12, axis=1)
    assert np.all(moved == 1)
    with pytest.raises(InvalidRequest):
        survey_joints(LO, HI, 1)
    with pytest.raises(InvalidRequest):
        survey_joints(HI, LO, 3)
