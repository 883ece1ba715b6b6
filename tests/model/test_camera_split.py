"""The tared force's two cameras held against each other (model.estimation.photometric.camera_split).

The split's chi-square is checked against its distribution on a linear least-squares problem
with independent pixel noise (the premise it tests), then against a misfit correlated along
one camera's pixels, which the pixel model does not know; and on twin images, that the
tared force carries it.
"""

import numpy as np
from scipy import stats

from model.estimation.photometric import camera_split

K = 400  # pixels a camera
N = 3  # free parameters


def _normal(J: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return J.T @ J, J.T @ e


def _cameras(rng):
    """Two cameras' Jacobians of unlike conditioning (one sees a direction poorly), smooth
    along the pixels as an image's are along a rod, with a pixel-scale part."""
    s = np.linspace(-1, 1, K)[:, None]
    smooth = np.hstack([1 + 0.5 * s, np.cos(np.pi * s), np.sin(2 * np.pi * s)])
    J1 = (smooth + 0.5 * rng.normal(size=(K, N))) * [1.0, 1.0, 0.3]
    J2 = (smooth[:, [1, 2, 0]] + 0.5 * rng.normal(size=(K, N))) * [0.4, 1.0, 1.0]
    return J1, J2


def test_with_independent_pixel_noise_the_chi2_follows_the_chi_square_distribution():
    rng = np.random.default_rng(3)
    J1, J2 = _cameras(rng)
    sigma = 2.0
    chi2 = []
    for _ in range(2000):
        e1, e2 = rng.normal(0, sigma, K), rng.normal(0, sigma, K)
        s2 = (np.sum(e1**2) + np.sum(e2**2)) / (2 * K - N)
        split = camera_split([_normal(J1, e1), _normal(J2, e2)], s2, [0, 1])
        assert split["dof"] == N
        chi2.append(split["chi2"])
    chi2 = np.array(chi2)
    assert abs(chi2.mean() - N) < 0.1 * N
    # the distribution, not only its mean: a Kolmogorov-Smirnov test against chi-square(3)
    assert stats.kstest(chi2, stats.chi2(N).cdf).pvalue > 0.01
    # the scale factor widens only where the cameras disagree beyond the noise
    scales = np.array([max(1.0, c / N) for c in chi2])
    assert abs(np.mean(scales > 1.0) - stats.chi2(N).sf(N)) < 0.03


def test_a_misfit_along_one_cameras_rod_is_found_and_covered_by_the_scale():
    """A smooth error in one camera's residuals (a light's curvature the reference does not
    share) biases the joint estimate far beyond the pixel model's sd; the split finds the
    disagreement and its scale factor widens the covariance over most of the error (a
    chi-square of 3 degrees of freedom measures the scale roughly: 86 % here, not 95 %)."""
    rng = np.random.default_rng(4)
    J1, J2 = _cameras(rng)
    sigma = 2.0
    along = np.linspace(-1, 1, K)
    z_plain, z_scaled = [], []
    for _ in range(300):
        e1 = rng.normal(0, sigma, K) + 1.5 * sigma * np.cos(np.pi * along * rng.uniform(0.5, 1.5))
        e2 = rng.normal(0, sigma, K)
        n1, n2 = _normal(J1, e1), _normal(J2, e2)
        H = n1[0] + n2[0]
        x = -np.linalg.solve(H, n1[1] + n2[1])  # the estimate's error (the truth is 0)
        r = np.concatenate([e1 + J1 @ x, e2 + J2 @ x])
        s2 = float(r @ r) / (2 * K - N)
        split = camera_split([n1, n2], s2, [0, 1])
        cov = s2 * np.linalg.inv(H)
        z_plain.append(np.abs(x) / np.sqrt(np.diag(cov)))
        z_scaled.append(np.abs(x) / np.sqrt(np.diag(cov * split["scale"])))
    z_plain, z_scaled = np.array(z_plain), np.array(z_scaled)
    assert np.mean(z_plain < 1.96) < 0.5  # the pixel model's 95 % bands miss most
    assert np.mean(z_scaled < 1.96) > 0.8


def test_identical_cameras_agree_and_one_camera_has_no_split():
    rng = np.random.default_rng(5)
    J = rng.normal(size=(K, N))
    e = rng.normal(size=K)
    split = camera_split([_normal(J, e), _normal(J, e)], 1.0, [0, 1])
    assert split["chi2"] == 0.0 and split["scale"] == 1.0
    assert camera_split([_normal(J, e)], 1.0, [0]) is None


def test_a_tared_force_on_twin_images_carries_its_cameras_split():
    from model import DEFAULT_CONFIG
    from model.estimation import estimate_force, estimate_joints
    from model.imaging.camera import default_cameras
    from model.imaging.twin import make_twin, twin_images

    q = np.radians([20.0, 30.0, 25.0])
    twin = make_twin(1, perturb=False, nominal_cameras=default_cameras(width=1280, height=960))
    ref = estimate_joints(twin_images(twin, q, rng=1), twin.nominal_cameras, DEFAULT_CONFIG, q0=q)
    f = np.array([0.05, -0.1, -0.4])
    est = estimate_force(twin_images(twin, q, f, rng=2), twin.nominal_cameras, DEFAULT_CONFIG, ref.q,
                         reference=ref)
    assert est.reliable, est.message
    split = est.details["photometric"]["camera_split"]
    assert split["dof"] == 3 and split["cameras"] == [0, 1] and split["scale"] >= 1.0
    # the cameras' own estimates agree with each other within a few of their sd (mN-scale)
    assert np.all(np.abs(split["difference"]) < 0.01)
    assert np.all(np.abs(est.force - f) < 0.004 + 0.015 * np.abs(f))


def test_the_cameras_excess_counts_beyond_the_floor_for_the_same_misfit_not_on_top_of_it():
    from types import SimpleNamespace

    from model.estimation.geom_lm import cameras_misfit
    from model.estimation.uncertainty import tared_force_bias

    force = np.array([0.05, -0.02, -0.4])
    floor = tared_force_bias(force)
    free = (3, 4, 5)
    # an excess inside the floor adds nothing; the pixel model alone (scale 1) adds nothing
    small = SimpleNamespace(covariance=0.1 * floor, camera_split={"scale": 3.0})
    assert np.allclose(cameras_misfit(small, force, free, z_only=False, floor=True), 0.0)
    assert np.allclose(cameras_misfit(SimpleNamespace(covariance=floor, camera_split={"scale": 1.0}),
                                      force, free, z_only=False, floor=True), 0.0)
    # an excess beyond it adds the difference (here isotropic, so the difference is exact)
    c_pix = np.eye(3) * 1e-6
    big = SimpleNamespace(covariance=c_pix, camera_split={"scale": 50.0})
    added = cameras_misfit(big, force, free, z_only=False, floor=True)
    assert np.allclose(added, 49.0 * c_pix - floor, atol=1e-15)
    # without the model's part (no floor in it) the whole excess counts
    assert np.allclose(cameras_misfit(big, force, free, z_only=False, floor=False), 49.0 * c_pix)
    # never negative, whatever the floor's shape against the excess
    skew = SimpleNamespace(covariance=np.diag([1e-9, 1e-9, 1e-5]), camera_split={"scale": 10.0})
    assert np.all(np.linalg.eigvalsh(cameras_misfit(skew, force, free, z_only=False, floor=True)) >= -1e-18)
