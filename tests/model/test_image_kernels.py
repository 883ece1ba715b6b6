"""The geometric estimator's compiled image loops against the NumPy they replace, and the
observation's products made on demand against those made at once."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from model import DEFAULT_CONFIG
from model.estimation import geometric as geo
from model.estimation._image_kernels import profile_samples, segment_clearance
from model.estimation.observe import NEAR_RODS_PX, percentiles, prepare, robust_spread, sample_bilinear
from model.imaging.camera import default_cameras
from model.imaging.twin import make_twin, twin_images

HALF = default_cameras(width=1280, height=960)


@pytest.fixture(scope="module")
def scene():
    twin = make_twin(1, perturb=False, nominal_cameras=HALF)
    q = np.radians([20.0, 30.0, 25.0])
    return twin, q, prepare(twin_images(twin, q, rng=1), twin.nominal_cameras)


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_profile_samples_are_the_bilinear_samples_of_the_strip_averaged(dtype):
    rng = np.random.default_rng(3)
    img = (rng.uniform(0, 255, (90, 120))).astype(dtype)
    K = 40
    pix = rng.uniform([-5, -5], [125, 95], (K, 2))  # some beyond the border: clamped as before
    ang = rng.uniform(0, 2 * np.pi, K)
    nrm = np.stack([np.cos(ang), np.sin(ang)], -1)
    s = np.arange(-12, 13) * 0.5
    strip = (-1.0, 0.0, 1.0)
    tang = np.stack([nrm[:, 1], -nrm[:, 0]], -1)
    expected = 0.0
    for o in strip:
        expected = expected + sample_bilinear(img, (pix + o * tang)[:, None, :] + s[None, :, None] * nrm[:, None, :])
    expected = expected / len(strip)
    got = profile_samples(img, pix, nrm, s, strip)
    np.testing.assert_array_equal(got, expected)  # the same arithmetic: the same numbers


def test_segment_clearance_is_the_smallest_distance_to_a_segment_less_its_radius():
    rng = np.random.default_rng(4)
    p = rng.uniform(-10, 10, (50, 2))
    a = rng.uniform(-10, 10, (7, 2))
    b = a + rng.uniform(-4, 4, (7, 2))
    b[0] = a[0]  # a degenerate segment is a point
    r = rng.uniform(0, 1, 7)
    # by dense sampling of each segment (independent of the projection formula)
    t = np.linspace(0, 1, 20001)
    pts = a[:, None] + t[None, :, None] * (b - a)[:, None]  # (S, T, 2)
    d = np.linalg.norm(p[:, None, None] - pts[None], axis=-1).min(axis=2) - r[None]
    np.testing.assert_allclose(segment_clearance(p, a, b, r), d.min(axis=1), atol=1e-3)
    assert np.all(np.isinf(segment_clearance(p, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))))


def test_the_distance_transform_made_on_demand_is_that_of_the_rod_mask(scene):
    _, _, obs = scene
    for view in obs.views:
        mask = view.coarse_mask
        dt = cv2.distanceTransform((1 - mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5) * view.coarse
        np.testing.assert_array_equal(view.coarse_dt, dt.astype(np.float32))
        assert view.coarse_dt is view.coarse_dt  # made once
        assert view.coarse_dt[mask > 0].max() == 0.0
        assert view.coarse_dt_grad.shape == (2,) + mask.shape
    tared = prepare([v.grey for v in obs.views], obs.cameras, coarse=False)
    assert tared.views[0].coarse_dt.size == 0 and tared.views[0].coarse_dt_grad.shape == (2, 0, 0)


def test_the_fits_on_the_rods_test_agrees_with_the_median_distance_it_replaces(scene):
    """A fit starts with the coarse stage unless most nodes lie on the observed rods: the
    fraction within NEAR_RODS_PX (a dilated mask) against the median node's distance
    transform, the test before; the same verdict from starts 0 to 6 deg off."""
    twin, q, obs = scene
    rng = np.random.default_rng(0)
    verdicts = []
    for d in (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0):
        for _ in range(2):
            q0 = q + np.radians(d) * rng.normal(size=3)
            params = geo.Parameters((0, 1, 2), np.concatenate([q0, np.zeros(3)]))
            mv = geo.evaluate(DEFAULT_CONFIG, params, q0, obs, initial=None, jacobian=False)
            assert mv is not None
            median = float(np.median(geo.coarse_residuals(mv, obs, reverse=False)[0]))
            verdicts.append((median > NEAR_RODS_PX, geo.on_rods_fraction(mv, obs) < 0.5))
    assert all(old == new for old, new in verdicts), verdicts
    assert {v for v, _ in verdicts} == {True, False}  # both verdicts were met


def test_percentiles_of_8_bit_levels_are_numpys():
    rng = np.random.default_rng(5)
    qs = [0.0, 10.0, 50.0, 73.3, 99.9, 100.0]
    for n in (1, 2, 7, 1000, 77777):
        v = rng.integers(0, 256, n).astype(np.uint8)
        np.testing.assert_allclose(percentiles(v, qs), np.percentile(v, qs), rtol=0, atol=1e-9)
    skewed = np.concatenate([np.full(5000, 12, np.uint8), rng.integers(200, 256, 7).astype(np.uint8)])
    np.testing.assert_allclose(percentiles(skewed, qs), np.percentile(skewed, qs), rtol=0, atol=1e-9)
    f = rng.normal(size=101).astype(np.float32)  # other types: numpy's own
    np.testing.assert_array_equal(percentiles(f, qs), np.percentile(f, qs))


def test_the_robust_spread_of_8_bit_levels_is_the_median_deviation_even_past_255_half_levels():
    """30 % at 0, 40 % at 130, 30 % at 255: the deviations from the median (130) are 0, 125 and
    130 levels, 260 half levels for the last (past an 8-bit count); the median deviation is 125."""
    v = np.concatenate([np.zeros(30), np.full(40, 130), np.full(30, 255)]).astype(np.uint8)
    assert robust_spread(v) == pytest.approx(1.4826 * 125.0)
    rng = np.random.default_rng(6)
    for _ in range(20):
        w = rng.integers(0, 256, int(rng.integers(1, 500))).astype(np.uint8)
        assert robust_spread(w) == pytest.approx(robust_spread(w.astype(np.float32)), abs=1e-9)
