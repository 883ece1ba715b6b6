"""The model's parameter uncertainty in the estimates (model.estimation.uncertainty).

Checked against independent references: a Monte Carlo over draws of the robot's parameters
through the estimators themselves (twin images of each drawn robot, the same pixel noise)
against the first-order ``G Sigma G^T``; a Monte Carlo of a linear least-squares calibration
against the consider analysis of :func:`after_calibration`.
"""

import dataclasses

import numpy as np
import pytest

from model import DEFAULT_CONFIG
from model.estimation import GeomOptions, estimate_force, estimate_joints
from model.estimation import uncertainty as unc
from model.imaging.camera import default_cameras
from model.imaging.twin import make_twin, twin_images

HALF = default_cameras(width=1280, height=960)
Q = np.radians([22.0, 30.0, 18.0])
F = np.array([0.0, 0.0, -0.3])
N_DRAWS = 12


def _robot_indices(params) -> list[int]:
    """The robot's manufactured parameters (not the cameras, edges or the EI scale)."""
    return [k for k, p in enumerate(params) if p.field not in ("camera", "edge") and p.design_sd > 0]


@pytest.fixture(scope="module")
def draws():
    """Per draw of the robot's parameters (Gaussian, the design spread's sd): its errors and
    the joints and tared 3-D force estimated on its images, next to the undrawn robot's."""
    base = make_twin(4, perturb=False, nominal_cameras=HALF)
    params = unc.model_parameters(len(HALF))
    idx = _robot_indices(params)
    sd = np.array([params[k].design_sd for k in idx])
    rng = np.random.default_rng(12)
    quick = GeomOptions(model_covariance=False)

    def run(twin, opts):
        ref = estimate_joints(twin_images(twin, Q, rng=5), HALF, DEFAULT_CONFIG, q0=Q, options=opts)
        f = estimate_force(twin_images(twin, Q, F, rng=6), HALF, DEFAULT_CONFIG, ref.q, reference=ref, options=opts)
        assert ref.reliable and f.reliable, (ref.message, f.message)
        return ref, f

    ref0, f0 = run(base, GeomOptions())
    out = []
    for _ in range(N_DRAWS):
        dp = np.zeros(len(params))
        dp[idx] = rng.standard_normal(len(idx)) * sd
        truth = base.config
        for k in idx:
            truth = unc.perturbed_config(truth, params[k], dp[k])
        ref, f = run(dataclasses.replace(base, config=truth), quick)
        out.append((dp, ref.q - ref0.q, f.force - f0.force))
    return params, idx, ref0, f0, out


def _check_against_monte_carlo(G, Sigma, deltas, dps, what, floor):
    """``floor``: what the estimator's response may differ from the first order's by, per draw,
    regardless of its size (the fits' own convergence, the pixels' response) [rad or N]."""
    pred = dps @ G.T
    # each draw: the estimator's response is the first-order one (linearity, the gain's columns)
    spread = np.sqrt(np.mean(pred**2, axis=0))
    miss = np.sqrt(np.mean((deltas - pred) ** 2, axis=0))
    print(what, "first-order spread", spread, "misfit", miss)
    assert np.all(miss < 0.25 * spread + floor), (what, miss, spread)
    # the draws' sample variance against G Sigma G^T (+ the floor): chi^2 with N_DRAWS dof,
    # 99.8 % bounds
    ratio = np.mean(deltas**2, axis=0) / (np.diag(G @ Sigma @ G.T) + floor**2)
    print(what, "sample variance / G Sigma G^T", ratio)
    assert np.all((ratio > 0.25) & (ratio < 2.6)), (what, ratio)


def _design_sigma(params, idx):
    """The design spread's covariance of the drawn parameters ``idx`` (the others held)."""
    return np.diag([params[k].design_sd ** 2 if k in idx else 0.0 for k in range(len(params))])


def test_joint_covariance_from_the_model_matches_a_monte_carlo(draws):
    params, idx, ref0, _, out = draws
    G = ref0.details["model_gain"]
    assert G.shape == (3, len(params))
    Sigma = _design_sigma(params, idx)
    dps = np.array([d[0] for d in out])
    _check_against_monte_carlo(G, Sigma, np.array([d[1] for d in out]), dps, "joints [rad]", 2e-4)


def test_tared_force_covariance_from_the_model_matches_a_monte_carlo(draws):
    # the tared force's gain includes how the reference's joints follow the same errors
    params, idx, _, f0, out = draws
    G = f0.details["model_gain"]
    assert G.shape == (3, len(params))
    Sigma = _design_sigma(params, idx)
    dps = np.array([d[0] for d in out])
    _check_against_monte_carlo(G, Sigma, np.array([d[2] for d in out]), dps, "tared force [N]", 2e-4)


def test_after_calibration_matches_a_monte_carlo_of_the_linear_fit():
    rng = np.random.default_rng(3)
    prior = unc.design_uncertainty(2)
    P = len(prior.parameters)
    fitted = [0, 1, 2, 30, 31, 32]
    prior_sd = np.array([np.inf, np.inf, np.inf, 1e-3, 1e-3, 1e-3])
    blocks = [(rng.standard_normal((60, P)) * (1.0 / np.maximum(prior.sd, 1e-9)), rng.uniform(0.3, 1.0, 60))
              for _ in range(3)]
    left = unc.after_calibration(prior, blocks, fitted, prior_sd, "test")
    # the calibration itself: weighted least squares of the fitted parameters on the residuals
    # the drawn errors cause, with its prior as extra rows
    S = np.concatenate([b[0] for b in blocks])
    w = np.concatenate([b[1] for b in blocks])
    A = np.concatenate([S[:, fitted] * np.sqrt(w)[:, None], np.diag(1.0 / prior_sd)])
    n = 4000
    dp = rng.standard_normal((n, P)) * prior.sd
    y = np.concatenate([(dp @ S.T) * np.sqrt(w), np.zeros((n, len(fitted)))], axis=1)
    c = np.linalg.lstsq(A, y.T, rcond=None)[0].T
    rest = dp.copy()
    rest[:, fitted] -= c
    mc = np.cov(rest.T)
    sd_mc, sd = np.sqrt(np.diag(mc)), left.sd
    assert np.allclose(sd_mc, sd, rtol=0.06, atol=1e-12)
    # what the calibration fits shrinks; what it holds stays
    assert np.all(sd[fitted] < 0.9 * prior.sd[fitted])
    held = [k for k in range(P) if k not in fitted]
    assert np.allclose(sd[held], prior.sd[held])


def test_a_calibration_shrinks_an_estimates_model_covariance():
    offsets = tuple(np.radians([0.4, -0.3, 0.25]))
    from model.estimation import calibrate_offsets

    twin = make_twin(2, perturb=False, nominal_config=DEFAULT_CONFIG.replace(joint_offsets=offsets),
                     nominal_cameras=HALF)
    qs = [np.radians(q) for q in ((0, 0, 0), (25, 5, 15), (10, 30, 20))]
    frames = [(twin_images(twin, q, rng=20 + i), q) for i, q in enumerate(qs)]
    cfg, cams, info = calibrate_offsets(frames, twin.nominal_cameras, DEFAULT_CONFIG)
    left, design = info["uncertainty"], unc.design_uncertainty(len(cams))
    names = [p.name for p in left.parameters]
    for i in range(3):
        k = names.index(f"joint_offsets[{i}]")
        assert left.sd[k] < 0.9 * design.sd[k]
    q = np.radians([35.0, 20.0, 10.0])
    ims = twin_images(twin, q, rng=25)
    before = estimate_joints(ims, cams, cfg, q0=q, options=GeomOptions())
    after = estimate_joints(ims, cams, cfg, q0=q, options=GeomOptions(model_uncertainty=left))
    print("joints' sd from the model [deg], design spread / after the calibration:",
          np.degrees(np.sqrt(np.diag(before.details["covariance_model"]))),
          np.degrees(np.sqrt(np.diag(after.details["covariance_model"]))))
    assert np.all(np.diag(after.details["covariance_model"]) < 0.5 * np.diag(before.details["covariance_model"]))
    assert np.all(np.abs(after.q - q) < 1.96 * after.std)


def test_a_model_uncertainty_round_trips_through_its_json_form_and_bad_ones_are_refused():
    import json

    from model.errors import InvalidRequest
    from model.estimation.uncertainty import design_uncertainty, uncertainty_from_dict, uncertainty_to_dict

    u = design_uncertainty(2)
    back = uncertainty_from_dict(json.loads(json.dumps(uncertainty_to_dict(u))), 2)
    assert [p.name for p in back.parameters] == [p.name for p in u.parameters] and back.source == u.source
    np.testing.assert_array_equal(back.covariance, u.covariance)
    d = uncertainty_to_dict(u)
    with pytest.raises(InvalidRequest, match="not those of 3 cameras"):
        uncertainty_from_dict(d, 3)
    bad = dict(d, covariance=(-np.asarray(d["covariance"])).tolist())
    with pytest.raises(InvalidRequest, match="positive semi-definite"):
        uncertainty_from_dict(bad, 2)
    with pytest.raises(InvalidRequest, match="expected an object"):
        uncertainty_from_dict([], 2)


def test_the_pixel_noise_covariance_leaves_out_a_misfit_smooth_along_the_rods():
    """Residuals = a misfit smooth along each rod (0.5 px, as an absolute fit's on the twin) +
    white noise of 0.09 px: the pixel-noise covariance is the noise's own (to 10 %), the
    AR(1)-inflated one is tens of times larger."""
    from model.estimation.geometric import pixel_noise_covariance, robust_covariance

    rng = np.random.default_rng(3)
    C, R, M, n = 2, 3, 200, 3
    J = rng.normal(size=(C * R * M, n))
    t = np.linspace(0.0, 1.0, M)
    smooth = np.concatenate([0.5 * np.sin(2 * np.pi * (t + rng.uniform())) for _ in range(C * R)])
    sigma = 0.09
    r = smooth + rng.normal(0.0, sigma, C * R * M)
    ok = np.ones(C * R * M, bool)
    ok[::17] = False
    hinv = np.linalg.inv(J[ok].T @ J[ok])
    pix = pixel_noise_covariance(J, r, ok, 2.0, (C, R, M))
    assert np.allclose(pix, sigma**2 * hinv, rtol=0.1)
    gn, _ = robust_covariance(J, r, ok, 2.0, (C, R, M), clustered=False)
    assert np.trace(gn) > 20 * np.trace(pix)
    # white noise alone: both agree
    r_white = rng.normal(0.0, sigma, C * R * M)
    assert np.allclose(pixel_noise_covariance(J, r_white, ok, 2.0, (C, R, M)),
                       robust_covariance(J, r_white, ok, 2.0, (C, R, M), clustered=False)[0], rtol=0.15)


def test_the_tared_floor_grows_as_the_rods_thin_in_the_image_and_never_falls_below_the_measured():
    f = np.array([0.05, -0.02, -0.4])
    base = unc.tared_force_bias(f)
    np.testing.assert_allclose(unc.tared_force_bias(f, rod_width_px=unc.BIAS_ROD_WIDTH_PX), base)
    np.testing.assert_allclose(unc.tared_force_bias(f, rod_width_px=3 * unc.BIAS_ROD_WIDTH_PX), base)
    half = unc.BIAS_ROD_WIDTH_PX / 2
    np.testing.assert_allclose(unc.tared_force_bias(f, rod_width_px=half), 4 * base)
    np.testing.assert_allclose(unc.tared_force_bias(f, z_only=True, rod_width_px=half),
                               4 * unc.tared_force_bias(f, z_only=True))
    # along the force: the measured fraction of |f|, times the resolution's factor
    u = f / np.linalg.norm(f)
    along = np.sqrt(u @ unc.tared_force_bias(f, rod_width_px=half) @ u) / np.linalg.norm(f)
    assert along == pytest.approx(2 * unc.TARED_FORCE_BIAS_SD[0])


def test_a_webcams_tared_force_carries_the_wider_floor():
    from model.estimation.geom_lm import image_rod_width_px
    from model.imaging.camera import webcam_cameras

    q = np.radians([20.0, 25.0, 30.0])
    webcam = webcam_cameras(width=1280, height=720, hfov_deg=65.0)
    twin = make_twin(2, perturb=False, nominal_cameras=webcam)
    ref = estimate_joints(twin_images(twin, q, rng=0), webcam, DEFAULT_CONFIG, q0=q)
    est = estimate_force(twin_images(twin, q, (0.0, 0.0, -0.4), rng=1), webcam, DEFAULT_CONFIG, ref.q, reference=ref)
    width = image_rod_width_px(ref.tare["obs"], ref.equilibrium, DEFAULT_CONFIG)
    assert 2.0 < width < 3.5  # a 1280 x 720 webcam's rods
    assert est.reliable
    # the model's part holds at least the floor at this resolution
    floor = unc.tared_force_bias(est.force, rod_width_px=width)
    model_part = np.asarray(est.details["covariance_model"])
    assert np.all(np.linalg.eigvalsh(model_part - floor) > -1e-12)
    assert floor[2, 2] > 2.0 * unc.tared_force_bias(est.force)[2, 2]
    assert abs(est.force[2] + 0.4) < 0.02
