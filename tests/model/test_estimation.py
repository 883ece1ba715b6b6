"""Shape-based estimation of joints and force on twin images (model.estimation).

Most cases use the noise-free-model twin (truth = nominal) at half resolution (1280 x 960,
0.2 mm/px) to stay fast; one perturbed twin at full resolution checks the benchmark's
targets on a small case after calibration.
"""

import math

import cv2
import numpy as np
import pytest

from model import DEFAULT_CONFIG, solve
from model.imaging.camera import default_cameras
from model.errors import InvalidRequest
from model.estimation import (
    Cancelled,
    ForceTracker,
    JointTracker,
    MIOptions,
    calibrate_model,
    calibrate_offsets,
    calibrate_stiffness,
    estimate_force,
    estimate_joints,
    prepare_images,
)
from model.estimation import geometric as geo
from model.imaging.twin import make_twin, twin_images

Q = np.radians([20.0, 30.0, 25.0])
F = np.array([0.05, -0.1, -0.4])
HALF = default_cameras(width=1280, height=960)


@pytest.fixture(scope="module")
def nominal():
    twin = make_twin(1, perturb=False, nominal_cameras=HALF)
    unloaded = twin_images(twin, Q, rng=1)
    loaded = twin_images(twin, Q, F, rng=2)
    hanging = twin_images(twin, Q, (0.0, 0.0, F[2]), rng=3)
    return twin, unloaded, loaded, hanging


@pytest.fixture(scope="module")
def reference(nominal):
    twin, unloaded, *_ = nominal
    return estimate_joints(unloaded, twin.nominal_cameras, DEFAULT_CONFIG, q0=Q + np.radians([3.0, -2.0, 2.0]))


def test_joints_round_trip_on_the_nominal_twin(reference):
    est = reference
    assert est.converged and est.reliable, est.message
    # the remaining error is the edges' shading bias (lamp beside the camera, ~0.3 px)
    assert np.max(np.abs(np.degrees(est.q - Q))) < 0.4
    assert est.covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(est.covariance) > 0)
    assert est.n_solves > 0 and est.time_s > 0 and est.rms_px < 1.0


def test_force_round_trip_tared_3d_and_z_only(nominal, reference):
    twin, _, loaded, hanging = nominal
    full = estimate_force(loaded, twin.nominal_cameras, DEFAULT_CONFIG, reference.q, reference=reference)
    assert full.reliable and full.tared, full.message
    assert np.all(np.abs(full.force - F) < 0.004 + 0.015 * np.abs(F)), full.force
    assert full.covariance.shape == (3, 3) and np.all(full.std > 0)
    z = estimate_force(hanging, twin.nominal_cameras, DEFAULT_CONFIG, reference.q, reference=reference, z_only=True)
    assert z.force[0] == 0.0 and z.force[1] == 0.0 and z.std[0] == 0.0
    assert abs(z.force[2] - F[2]) < 0.004 + 0.015 * abs(F[2])


def test_joints_and_force_together(nominal, reference):
    twin, _, loaded, hanging = nominal
    est = estimate_force(loaded, twin.nominal_cameras, DEFAULT_CONFIG, reference.q, reference=reference,
                         free_joints=True)
    assert est.reliable, est.message
    assert np.max(np.abs(np.degrees(est.q - Q))) < 0.4
    assert np.all(np.abs(est.force - F) < 0.02)


def test_sensitivity_chain_matches_finite_differences(nominal):
    """d(pixel)/d(q, f) of the residual nodes (sensitivities x projection Jacobian)."""
    twin, unloaded, *_ = nominal
    obs = prepare_images(unloaded, twin.nominal_cameras)
    params = geo.Parameters((0, 1, 2, 3, 4, 5), np.concatenate([Q, [0.0, 0.0, -0.2]]))
    x = params.initial()
    eq = solve(DEFAULT_CONFIG, Q, (0.0, 0.0, -0.2))
    mv = geo.evaluate(DEFAULT_CONFIG, params, x, obs, initial=eq, jacobian=True, sampling=geo.FORCE_SAMPLING)
    steps = np.array([1e-6] * 3 + [1e-4] * 3)
    for k in range(6):
        dx = np.zeros(6)
        dx[k] = steps[k]
        up = geo.evaluate(DEFAULT_CONFIG, params, x + dx, obs, initial=eq, jacobian=False, sampling=geo.FORCE_SAMPLING)
        dn = geo.evaluate(DEFAULT_CONFIG, params, x - dx, obs, initial=eq, jacobian=False, sampling=geo.FORCE_SAMPLING)
        for ci in range(len(obs.views)):
            fd = (up.pix[ci] - dn.pix[ci]) / (2 * steps[k])
            an = mv.dpix[ci][..., k]
            scale = np.max(np.abs(fd))
            # exact at the solver's nodes; interpolated sensitivities between them
            assert np.max(np.abs(fd[:, ::6] - an[:, ::6])) < 1e-4 * scale
            assert np.max(np.abs(fd - an)) < 0.02 * scale


def test_anchored_residuals_have_the_analytic_jacobian(nominal, reference):
    """The fine residuals n . (p(x) - o) on fixed lines: J = n . dp/dx, against differences
    of the re-measured residuals (the edge search itself moves with the model)."""
    twin, unloaded, *_ = nominal
    obs = prepare_images(unloaded, twin.nominal_cameras)
    params = geo.Parameters((0, 1, 2), np.concatenate([reference.q, np.zeros(3)]))
    x = params.initial()
    mv = geo.evaluate(DEFAULT_CONFIG, params, x, obs, initial=reference.equilibrium, jacobian=True)
    sel = geo.select_nodes(mv, obs, window=10.0)
    # the cheap edges (the fit's anchors): the precise profile fit re-measured at a moved model
    # moves by a few hundredths of a pixel more than the model (its own test below)
    base = geo.fine_residuals(mv, obs, sel, window=10.0, precise=False)
    for k in range(3):
        # central differences over 0.1 deg: the re-measured edges carry ~0.01 px of search noise,
        # which smaller steps amplify
        dx = np.zeros(3)
        dx[k] = math.radians(0.1)
        ends = []
        for sign in (1.0, -1.0):
            mv2 = geo.evaluate(DEFAULT_CONFIG, params, x + sign * dx, obs, initial=mv.eq, jacobian=False)
            ends.append(geo.fine_residuals(mv2, obs, sel, window=10.0, precise=False))
        ok = base.ok & ends[0].ok & ends[1].ok
        fd = (ends[0].r - ends[1].r)[ok] / (2 * dx[k])
        an = base.J[ok, k]
        assert np.median(np.abs(fd - an)) < 0.1 * np.median(np.abs(an))


def test_bad_images_are_refused(nominal):
    twin, unloaded, *_ = nominal
    cams = twin.nominal_cameras
    with pytest.raises(InvalidRequest, match="no bright rods"):
        estimate_joints([np.zeros_like(unloaded[0]), unloaded[1]], cams, DEFAULT_CONFIG)
    with pytest.raises(InvalidRequest, match="does not match camera"):
        estimate_joints([unloaded[0][:480], unloaded[1]], cams, DEFAULT_CONFIG)
    with pytest.raises(InvalidRequest, match="NaN"):
        bad = unloaded[0].astype(np.float32)
        bad[5, 5] = np.nan
        estimate_joints([bad, unloaded[1]], cams, DEFAULT_CONFIG)
    with pytest.raises(InvalidRequest, match="one per camera"):
        estimate_joints([unloaded[0]], cams, DEFAULT_CONFIG)
    with pytest.raises(InvalidRequest, match="method"):
        estimate_joints(unloaded, cams, DEFAULT_CONFIG, method="magic")
    # colour input is converted
    colour = [cv2.cvtColor(im, cv2.COLOR_GRAY2BGR) for im in unloaded]
    assert estimate_joints(colour, cams, DEFAULT_CONFIG, q0=Q).reliable


def test_an_occluded_rod_is_flagged(nominal, reference):
    twin, unloaded, *_ = nominal
    eq = reference.equilibrium
    masked = []
    for cam, im in zip(twin.nominal_cameras, unloaded):
        pix = cam.project(np.asarray(eq.rod_points)[1])
        im = im.copy()
        cv2.polylines(im, [np.round(pix[3:30]).astype(np.int32)], False, 0, 25)
        masked.append(im)
    est = estimate_joints(masked, twin.nominal_cameras, DEFAULT_CONFIG, q0=Q)
    assert not est.reliable
    assert "rod 2 is seen at only" in est.message


def test_a_joint_just_outside_the_box_is_estimated_where_it_is_not_clamped():
    """At q = 0 an assembly offset (or an uncalibrated model's mismatch) can put a real arm
    above the box's end: the fit may leave the box by ESTIMATION_JOINT_MARGIN, so it finds the
    arm instead of a clamped joint and a misfit."""
    from model.estimation import ESTIMATION_JOINT_MARGIN, estimation_config

    offset = np.radians([0.0, -1.5, 0.0])  # arm 2 sits 1.5 deg above horizontal at q = 0
    truth = DEFAULT_CONFIG.replace(joint_offsets=tuple(offset))
    twin = make_twin(2, perturb=False, nominal_config=truth, nominal_cameras=HALF)
    images = twin_images(twin, np.zeros(3), rng=5)
    for q0 in (np.zeros(3), None):  # the commanded joints as a hint, and no prior
        est = estimate_joints(images, twin.nominal_cameras, DEFAULT_CONFIG, q0=q0)
        assert est.reliable, est.message
        assert np.degrees(est.q[1]) == pytest.approx(-1.5, abs=0.3)
        assert np.max(np.abs(np.degrees(est.q[[0, 2]]))) < 0.3
    # the tared force works at that reference (its joints are outside the commanded box)
    f = estimate_force(twin_images(twin, np.zeros(3), (0.0, 0.0, -0.3), rng=6), twin.nominal_cameras,
                       DEFAULT_CONFIG, est.q, reference=est)
    assert f.reliable and f.force[2] == pytest.approx(-0.3, abs=0.01)
    wide = estimation_config(DEFAULT_CONFIG)
    assert wide.joint_min == pytest.approx(DEFAULT_CONFIG.joint_min - ESTIMATION_JOINT_MARGIN)
    assert estimation_config(wide) is wide  # idempotent


def test_far_from_the_guess_never_gives_a_silent_wrong_answer():
    twin = make_twin(4, perturb=False, nominal_cameras=HALF)
    q_true = np.radians([60.0, 15.0, 45.0])
    images = twin_images(twin, q_true, rng=3)
    est = estimate_joints(images, twin.nominal_cameras, DEFAULT_CONFIG, q0=(0.0, 0.0, 0.0))
    err = np.max(np.abs(np.degrees(est.q - q_true)))
    assert (est.reliable and err < 1.0) or not est.reliable


def test_the_tracker_follows_a_trajectory(nominal):
    twin = nominal[0]
    q_final = np.radians([30.0, 12.0, 24.0])
    tracker = JointTracker(twin.nominal_cameras, DEFAULT_CONFIG)
    for k in range(1, 4):
        q = q_final * k / 3
        est = tracker.update(twin_images(twin, q, rng=10 + k))
        assert est.reliable, est.message
        assert np.max(np.abs(np.degrees(est.q - q))) < 0.4
    assert tracker.frames == 3 and tracker.velocity is not None


def test_a_forked_tracker_estimates_a_frame_and_leaves_the_tracker_as_it_was(nominal):
    """What a recording's offline re-estimation does with a frame the live run skipped: the fork
    estimates it from the run's state, and the run's next frame is estimated exactly as if the
    skipped frame had never been seen."""
    twin = nominal[0]
    path = [Q + np.radians([0.5, -0.4, 0.3]) * k for k in range(4)]
    frames = [twin_images(twin, q, rng=80 + k) for k, q in enumerate(path)]
    plain = JointTracker(twin.nominal_cameras, DEFAULT_CONFIG, q0=Q)
    forked = JointTracker(twin.nominal_cameras, DEFAULT_CONFIG, q0=Q)
    for images in frames[:2]:
        plain.update(images)
        forked.update(images)
    side = forked.fork()
    skipped = side.update(frames[2])
    assert skipped.reliable and np.max(np.abs(np.degrees(skipped.q - path[2]))) < 0.4
    assert side.frames == 3 and forked.frames == 2 and len(forked._blurs) == 2
    a, b = plain.update(frames[3]), forked.update(frames[3])
    assert np.array_equal(a.q, b.q) and np.array_equal(a.std, b.std)


def test_a_tracker_given_the_servos_joints_starts_from_them_plus_the_last_offset(nominal):
    """The servos' readings (whole ticks, off by their zero offsets) tell how far the joints
    moved: each frame after the first starts from them plus the offset vision found, and fits
    to the same joints as from a constant-velocity prediction, with fewer solves when the
    speed changes (an accelerating move)."""
    twin = nominal[0]
    tick = 2.0 * np.pi / 4096
    zero_offset = np.radians([0.3, -0.2, 0.25])
    q_final = np.radians([36.0, 12.0, 24.0])
    path = [q_final * (k / 6) ** 2 for k in range(1, 7)]
    frames = [twin_images(twin, q, rng=60 + k) for k, q in enumerate(path)]
    by = {}
    for use in (False, True):
        tracker = JointTracker(twin.nominal_cameras, DEFAULT_CONFIG, q0=np.zeros(3))
        out = []
        for q, images in zip(path, frames):
            reading = np.round((q + zero_offset) / tick) * tick if use else None
            est = tracker.update(images, measured=reading)
            assert est.reliable, est.message
            assert np.max(np.abs(np.degrees(est.q - q))) < 0.4
            out.append(est)
        by[use] = out
    assert [e.details["tracking"] for e in by[True][1:]] == ["measured"] * (len(path) - 1)
    for a, b in zip(by[True], by[False]):
        # the same joints from either start, to the precise measurement's repeatability (its
        # profile fits move by a few hundredths of a pixel with where the fit started)
        assert np.max(np.abs(np.degrees(a.q - b.q))) < 0.08  # (0.15 of their sd: the estimates sd 0.5 deg)
    assert sum(e.n_solves for e in by[True][1:]) < sum(e.n_solves for e in by[False][1:])
    with pytest.raises(InvalidRequest, match="measured"):
        JointTracker(twin.nominal_cameras, DEFAULT_CONFIG, q0=np.zeros(3)).update(frames[0], measured=[0.0, np.nan, 0.0])


def test_the_force_tracker_refines_from_the_last_estimate_as_the_full_estimate_would(nominal, reference):
    """Tracked frames (the photometric refinement alone, from the last estimate) give the full
    estimate's force and covariance, through a load change; every ``full_every`` frames and
    the first one are full estimates."""
    twin = nominal[0]
    cams = twin.nominal_cameras
    tracker = ForceTracker(cams, DEFAULT_CONFIG, reference, full_every=4)
    loads = [F] * 6 + [F + np.array([0.03, 0.0, 0.02])] * 3
    kinds = []
    for k, f in enumerate(loads):
        images = twin_images(twin, Q, f, rng=40 + k)
        est = tracker.update(images)
        full = estimate_force(images, cams, DEFAULT_CONFIG, reference.q, reference=reference)
        kinds.append(est.details["tracking"])
        assert est.reliable and est.tared, est.message
        assert np.max(np.abs(est.force - full.force)) < 0.05 * float(np.min(full.std)), (k, est.force, full.force)
        assert np.allclose(est.std, full.std, rtol=0.05)
        assert np.all(np.abs(est.force - f) < 0.004 + 0.015 * np.abs(f)), (k, est.force)
    assert kinds == ["full", "photometric", "photometric", "photometric", "photometric", "full",
                     "photometric", "photometric", "photometric"]
    assert tracker.frames == 9 and tracker.photometric_frames == 7


def test_a_hidden_rod_sends_the_force_tracker_back_to_the_full_estimate(nominal, reference):
    twin = nominal[0]
    cams = twin.nominal_cameras
    tracker = ForceTracker(cams, DEFAULT_CONFIG, reference)
    for k in range(2):
        tracker.update(twin_images(twin, Q, F, rng=60 + k))
    assert tracker.photometric_frames == 1
    images = twin_images(twin, Q, F, rng=70)
    pix = cams[0].project(np.asarray(reference.equilibrium.rod_points)[1])
    hidden = images[0].copy()
    cv2.polylines(hidden, [np.round(pix[3:30]).astype(np.int32)], False, 0, 25)
    est = tracker.update([hidden, images[1]])
    full = estimate_force([hidden, images[1]], cams, DEFAULT_CONFIG, reference.q, reference=reference)
    assert est.details["tracking"] == "full" and tracker.photometric_frames == 1
    assert est.reliable == full.reliable and np.allclose(est.force, full.force)


def test_the_force_tracker_needs_a_reference_and_a_full_estimate_now_and_then(nominal, reference):
    cams = nominal[0].nominal_cameras
    with pytest.raises(InvalidRequest, match="reference"):
        ForceTracker(cams, DEFAULT_CONFIG, None)
    with pytest.raises(InvalidRequest, match="full_every"):
        ForceTracker(cams, DEFAULT_CONFIG, reference, full_every=0)


def test_a_warmed_reference_gives_the_same_tared_force(nominal):
    """warm_reference fills the reference's caches from its own images; the tared force on it
    is then the one a cold reference gives."""
    from model.estimation import warm_reference

    twin, unloaded, loaded, _ = nominal
    cams = twin.nominal_cameras
    cold = estimate_joints(unloaded, cams, DEFAULT_CONFIG, q0=Q)
    warm = estimate_joints(unloaded, cams, DEFAULT_CONFIG, q0=Q)
    assert not warm.tare["cache"]
    warm_reference(warm, cams, DEFAULT_CONFIG)
    assert warm.tare["cache"]  # the tare selection, the derivatives and the band are kept
    a = estimate_force(loaded, cams, DEFAULT_CONFIG, cold.q, reference=cold)
    b = estimate_force(loaded, cams, DEFAULT_CONFIG, warm.q, reference=warm)
    np.testing.assert_allclose(b.force, a.force, atol=1e-9)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-6, atol=1e-12)


def test_cancellation(nominal):
    twin, unloaded, *_ = nominal
    with pytest.raises(Cancelled):
        estimate_joints(unloaded, twin.nominal_cameras, DEFAULT_CONFIG, q0=Q, should_stop=lambda: True)


def test_the_papers_method_mi_nm(nominal):
    twin, unloaded, loaded, hanging = nominal
    opts = MIOptions(scale=1.0, max_evals=150)  # the images are half resolution already
    est = estimate_joints(unloaded, twin.nominal_cameras, DEFAULT_CONFIG, q0=Q + np.radians([2.0, -2.0, 1.0]),
                          method="mi-nm", options=opts)
    assert est.converged and est.method == "mi-nm" and est.covariance is None
    assert np.max(np.abs(np.degrees(est.q - Q))) < 0.6
    z = estimate_force(hanging, twin.nominal_cameras, DEFAULT_CONFIG, est.q, method="mi-nm", z_only=True,
                       reference=est, options=opts)
    assert z.tared and abs(z.force[2] - F[2]) < 0.03
    with pytest.raises(InvalidRequest):
        estimate_force(loaded, twin.nominal_cameras, DEFAULT_CONFIG, est.q, method="mi-nm", free_joints=True)


def test_calibration_recovers_offsets_and_stiffness():
    offsets = tuple(np.radians([0.4, -0.3, 0.25]))
    truth = DEFAULT_CONFIG.replace(joint_offsets=offsets)
    twin = make_twin(2, perturb=False, nominal_config=truth, nominal_cameras=HALF)
    qs = [np.radians(q) for q in ((0, 0, 0), (25, 5, 15), (10, 30, 20))]
    frames = [(twin_images(twin, q, rng=20 + i), q) for i, q in enumerate(qs)]
    raw, _, _ = calibrate_offsets(frames, twin.nominal_cameras, DEFAULT_CONFIG, refine_cameras=False)
    cfg, cams, info = calibrate_offsets(frames, twin.nominal_cameras, DEFAULT_CONFIG)
    err_raw = np.abs(np.degrees(np.asarray(raw.joint_offsets) - offsets))
    err = np.abs(np.degrees(np.asarray(cfg.joint_offsets) - offsets))
    print("offset errors [deg], offsets only:", err_raw, "with camera poses:", err, info)
    assert np.max(err_raw) < 0.35 and np.max(err) < 0.35 and info["rms_px"] < 1.0
    # what matters: joints at another configuration
    q_test = np.radians([35.0, 20.0, 10.0])
    est = estimate_joints(twin_images(twin, q_test, rng=25), cams, cfg, q0=q_test + 0.03)
    print("joint errors after calibration [deg]:", np.degrees(est.q - q_test))
    assert est.reliable and np.max(np.abs(np.degrees(est.q - q_test))) < 0.15
    f = np.array([0.0, 0.0, -0.4])
    pairs = [(twin_images(twin, q, rng=30 + i), twin_images(twin, q, f, rng=40 + i), q, f) for i, q in enumerate(qs[1:])]
    cfg2, sinfo = calibrate_stiffness(pairs, cams, cfg.replace(stiffness_scale=1.06))
    assert cfg2.stiffness_scale == pytest.approx(1.0, abs=0.015)


@pytest.mark.slow
def test_perturbed_twin_meets_the_benchmark_targets_on_a_small_case():
    twin = make_twin(0)  # mismatched robot and cameras, full resolution
    frames = [(twin_images(twin, np.radians(q), rng=100 + i), np.radians(q))
              for i, q in enumerate(((0, 0, 0), (25, 5, 15), (10, 30, 20)))]
    fc = np.array([0.0, 0.0, -0.05 * 9.81])
    qp = np.radians([25.0, 5.0, 15.0])
    pairs = [(twin_images(twin, qp, rng=200), twin_images(twin, qp, fc, rng=201), qp, fc)]
    cal = calibrate_model(frames, pairs, twin.nominal_cameras, DEFAULT_CONFIG)
    cfg, cams = cal.config, cal.cameras
    tracker = JointTracker(cams, cfg)
    errors = []
    q_final = np.radians([40.0, 20.0, 30.0])
    for k in range(1, 4):
        q = q_final * k / 3
        est = tracker.update(twin_images(twin, q, rng=300 + k))
        assert est.reliable, est.message
        errors.extend(np.abs(np.degrees(est.q - q)))
    assert np.mean(errors) < 0.3 and np.max(errors) < 1.0
    qc = np.radians([22.0, 28.0, 18.0])
    ref = estimate_joints(twin_images(twin, qc, rng=400), cams, cfg, q0=qc)
    f = np.array([0.0, 0.0, -0.0345 * 9.81])
    est = estimate_force(twin_images(twin, qc, f, rng=401), cams, cfg, ref.q, reference=ref, z_only=True)
    assert abs(est.force[2] - f[2]) < 0.010


def test_the_model_covariance_widens_the_image_noise_one(nominal, reference):
    from model.estimation import GeomOptions

    twin, unloaded, *_ = nominal
    narrow = estimate_joints(unloaded, twin.nominal_cameras, DEFAULT_CONFIG, q0=reference.q,
                             options=GeomOptions(model_covariance=False))
    assert narrow.details["covariance_model"] is None
    # by default: the design spread of an uncalibrated model (joint offsets +-0.5 deg among them)
    assert np.all(reference.std > narrow.std)
    assert np.all(np.degrees(reference.std) > 0.25) and np.all(np.degrees(reference.std) < 1.0)


def test_calibration_refines_the_rod_geometry_over_the_whole_box():
    # a robot whose rods differ in length and clamp points by one draw of the tolerances
    # (design.md s. 8: the twin of seed 0), seen by exact cameras
    drawn = make_twin(0).config
    truth = DEFAULT_CONFIG.replace(rod_length_offsets=drawn.rod_length_offsets, base_offsets=drawn.base_offsets,
                                   attachment_offsets=drawn.attachment_offsets)
    twin = make_twin(8, perturb=False, nominal_config=truth, nominal_cameras=HALF)
    qs = [np.radians(q) for q in ((0, 0, 0), (25, 5, 15), (10, 30, 20), (60, 45, 75), (80, 70, 30), (45, 85, 60))]
    frames = [(twin_images(twin, q, rng=50 + i), q) for i, q in enumerate(qs)]
    rng = np.random.default_rng(3)
    tests = [np.radians(rng.uniform(0.0, 90.0, 3)) for _ in range(4)]  # held out, across the box
    images = [twin_images(twin, q, rng=60 + i) for i, q in enumerate(tests)]
    errors, rms = {}, {}
    for geometry in (False, True):
        cfg, cams, info = calibrate_offsets(frames, twin.nominal_cameras, DEFAULT_CONFIG, refine_geometry=geometry)
        errors[geometry] = float(np.mean([np.abs(np.degrees(estimate_joints(im, cams, cfg, q0=q).q - q))
                                          for im, q in zip(images, tests)]))
        rms[geometry] = info["rms_px"]
    print("held-out mean joint error [deg], offsets and cameras only / with the geometry:", errors, rms)
    # (the RMS keeps a floor of about 0.2 px: the rods' profile fits, not the geometry)
    assert errors[True] < 0.5 * errors[False] and rms[True] < 0.75 * rms[False]
    assert set(info["geometry_mm"]) == {"rod_length_offsets", "base_offsets", "attachment_offsets"}
    # the refined lengths move towards the true ones
    lengths = np.asarray(cfg.rod_length_offsets)
    assert np.sum(np.abs(lengths - truth.rod_length_offsets)) < 0.6 * np.sum(np.abs(truth.rod_length_offsets))
