"""The twin's fast image path against its reference (the first implementation, kept as
``reference=True``): the same radiance and the same blurred, vignetted image before noise
to 1e-3 of full scale, over the corners of the joint box and under load, with other
materials and optics, at partial tiles and image borders; after noise the law of
:func:`expose` (mean and variance per grey level against the Poisson-Gaussian prediction),
reproducible by seed and the same whether formed in one thread or split over several."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.special import ndtr

from model.errors import InvalidRequest
from model.imaging import _twin_fast as fast
from model.imaging import twin as twin_module
from model.imaging.camera import look_at
from model.imaging.render import Scene, scene_from_equilibrium
from model.imaging.twin import (
    BACKGROUND,
    MATERIALS,
    Material,
    Optics,
    expected_image,
    expose_expected,
    make_twin,
    ray_grid,
    render_image,
    render_radiance,
    static_layer,
    twin_equilibrium,
    twin_expected_images,
    twin_images,
    vignetting_map,
)

TOL = 1e-3  # of full scale (radiance 1 = 255 DN)


@pytest.fixture(scope="module")
def twin():
    return make_twin(5)


def _reference_mean(camera, scene, optics, vignette, **kw):
    """Reference radiance and its vignetted, blurred image, formed as expose() does."""
    rad = render_radiance(camera, scene, optics, grid=ray_grid(camera), reference=True, **kw)
    mean = cv2.GaussianBlur(rad * vignette, (0, 0), optics.blur_sigma, borderType=cv2.BORDER_REFLECT)
    return rad, mean


CORNERS = [tuple(90.0 * np.array(c)) for c in np.ndindex(2, 2, 2)]


@pytest.mark.parametrize(
    "q_deg, force",
    [(c, (0.0, 0.0, 0.0)) for c in CORNERS] + [((30.0, 55.0, 10.0), (0.4, -0.3, -0.6))],
    ids=[f"q{int(c[0])}-{int(c[1])}-{int(c[2])}" for c in CORNERS] + ["loaded"],
)
def test_fast_radiance_and_mean_image_match_the_reference(twin, q_deg, force):
    eq = twin_equilibrium(twin, np.radians(q_deg), force)
    scene = scene_from_equilibrium(eq)
    for cam, opt, g, v, bv, st in zip(twin.cameras, twin.optics, twin.ray_grids, twin.vignettes,
                                      twin.blurred_vignettes, twin.static_layers):
        assert st.fits(scene, MATERIALS, BACKGROUND, opt)
        rad_ref, mean_ref = _reference_mean(cam, scene, opt, v)
        rad = render_radiance(cam, scene, opt, grid=g)
        mean = expected_image(cam, scene, opt, grid=g, vignette=v, blurred_vignette=bv)  # the base cast too
        layered = expected_image(cam, scene, opt, grid=g, vignette=v, blurred_vignette=bv, static=st)
        assert rad.shape == mean.shape == (cam.height, cam.width) and mean.dtype == np.float32
        assert np.abs(rad - rad_ref).max() < TOL
        assert np.abs(mean - mean_ref).max() < TOL
        assert np.abs(layered - mean_ref).max() < TOL
        # the parts are there (not a background-only agreement)
        assert (np.abs(rad_ref - rad_ref[0, 0]) > 0.05).sum() > 50_000


def test_fast_path_honours_materials_optics_and_background_at_partial_tiles(twin):
    """A flat-shaded sphere, rods without highlight, another lamp, a wider blur (kernel
    radius over one tile), weak vignetting, a brighter background, a 589 x 442 image."""
    cam = twin.cameras[1].scaled(0.23)
    assert cam.width % fast.TILE and cam.height % fast.TILE
    eq = twin_equilibrium(twin, np.radians([20.0, 70.0, 45.0]))
    scene = scene_from_equilibrium(eq)
    optics = Optics(blur_sigma=2.6, vignetting=0.3, full_well=9000.0, read_noise=3.0, black_level=1.0,
                    light_dir=(0.3, -0.8, 0.5))
    materials = {"sphere": Material(0.6, 0.0, 1.0, 1.0), "rod": Material(0.8, 0.0, 30.0, 0.3)}
    v = vignetting_map(cam, optics.vignetting)
    rad_ref, mean_ref = _reference_mean(cam, scene, optics, v, materials=materials, background=0.05)
    rad = render_radiance(cam, scene, optics, materials=materials, background=0.05)
    mean = expected_image(cam, scene, optics, vignette=v, materials=materials, background=0.05)
    assert np.abs(rad - rad_ref).max() < TOL
    assert np.abs(mean - mean_ref).max() < TOL
    # a static layer made for other settings does not fit, and is not used
    other = static_layer(cam, Optics(), scene.base_radius, scene.base_height)
    assert not other.fits(scene, {**MATERIALS, **materials}, 0.05, optics)
    again = expected_image(cam, scene, optics, vignette=v, materials=materials, background=0.05, static=other)
    np.testing.assert_array_equal(again, mean)
    # the flat sphere is flat: its fully covered pixels all read its albedo
    c = cam.project(scene.sphere_center)
    r_px = cam.fx * scene.sphere_radius / cam.depth(scene.sphere_center)
    yy, xx = np.mgrid[: cam.height, : cam.width]
    core = np.hypot(xx - c[0], yy - c[1]) < 0.5 * r_px
    assert np.ptp(rad[core]) < 1e-6 and abs(rad[core].mean() - 0.6) < 1e-6


def test_fast_path_at_the_image_borders():
    """Rods through the top and bottom borders, a sphere cut by the right border: the
    reflected borders of the blur and the partial tiles."""
    cam = look_at("front", (0.0, -0.3, 0.0), (0.0, 0.0, 0.0), focal_px=3000.0, width=403, height=301,
                  dist=(-0.05, 0.08, 0, 0, 0))
    z = np.linspace(-0.05, 0.05, 81)
    rods = np.stack([np.column_stack([np.full(81, x0), np.zeros(81), z]) for x0 in (-0.012, 0.0, 0.0021)])
    scene = Scene(rods=rods, rod_diameter=0.001, sphere_center=np.array([0.019, 0.01, 0.0]), sphere_radius=0.004)
    for sigma in (0.7, 1.5):
        optics = Optics(blur_sigma=sigma)
        v = vignetting_map(cam, optics.vignetting)
        rad_ref, mean_ref = _reference_mean(cam, scene, optics, v)
        assert min(rad_ref[0].max(), rad_ref[-1].max(), rad_ref[:, -1].max()) > 0.1  # parts at three borders
        assert np.abs(render_radiance(cam, scene, optics) - rad_ref).max() < TOL
        assert np.abs(expected_image(cam, scene, optics) - mean_ref).max() < TOL


def test_the_normal_table_is_the_standard_normal():
    t = fast.NORMAL_TABLE.astype(np.float64)
    assert t.size == 65536 and np.all(np.diff(t) > 0)
    assert abs(t.mean()) < 1e-7 and abs(np.mean(t * t) - 1.0) < 1e-6
    np.testing.assert_allclose(t, -t[::-1], atol=1e-6)  # symmetric
    # a draw is an entry with probability 1/65536: its CDF is the normal one (KS distance)
    ks = np.max(np.abs(np.arange(1, t.size + 1) / t.size - ndtr(t)))
    assert ks < 2.0 / t.size
    assert t.min() < -4.0 and t.max() > 4.0  # tails kept


def test_noise_has_the_poisson_gaussian_law_of_expose(twin):
    eq = twin_equilibrium(twin, np.radians([20.0, 30.0, 40.0]))
    scene = scene_from_equilibrium(eq)
    cam, opt, g, v = twin.cameras[0], twin.optics[0], twin.ray_grids[0], twin.vignettes[0]
    bv = twin.blurred_vignettes[0]
    mean = expected_image(cam, scene, opt, grid=g, vignette=v, blurred_vignette=bv).astype(np.float64)
    dn = np.maximum(mean, 0.0) * 255.0 + opt.black_level
    images = {
        "fast": render_image(cam, scene, opt, np.random.default_rng(1), grid=g, vignette=v, blurred_vignette=bv),
        "reference": render_image(cam, scene, opt, np.random.default_rng(1), grid=g, vignette=v, reference=True),
    }
    var = {}
    for name, img in images.items():
        r = img.astype(np.float64) - dn
        for lo, hi in ((0, 10), (10, 50), (50, 256)):
            sel = (dn >= lo) & (dn < hi)
            e = np.maximum(mean[sel], 0.0) * opt.full_well
            predicted = np.mean((e + opt.read_noise**2) * (255.0 / opt.full_well) ** 2) + 1.0 / 12.0
            n = sel.sum()
            assert n > 20_000
            assert abs(r[sel].mean()) < 0.05  # unbiased (rounding to nearest)
            assert abs(r[sel].var() / predicted - 1.0) < 0.04
            var[name, lo] = r[sel].var()
    for lo in (0, 10, 50):  # the two paths draw the same law
        assert abs(var["fast", lo] / var["reference", lo] - 1.0) < 0.04


def test_noise_free_images_agree_and_noisy_ones_are_reproducible(twin, monkeypatch):
    q = np.radians([60.0, 15.0, 80.0])
    eq = twin_equilibrium(twin, q)
    fast_imgs = twin_images(twin, q, equilibrium=eq, rng=None)
    ref_imgs = twin_images(twin, q, equilibrium=eq, rng=None, reference=True)
    for a, b in zip(fast_imgs, ref_imgs):
        assert a.dtype == np.uint8 and a.shape == b.shape
        d = np.abs(a.astype(int) - b)
        assert d.max() <= 1 and (d > 0).mean() < 1e-4  # a grey level where a value sits on .5
    a = twin_images(twin, q, equilibrium=eq, rng=3)
    b = twin_images(twin, q, equilibrium=eq, rng=3)
    c = twin_images(twin, q, equilibrium=eq, rng=4)
    for x, y, w in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        assert np.any(x != w)
    assert np.any(a[0] != a[1])  # each camera its own draw
    split = twin_images(twin, q, equilibrium=eq, rng=3, parallel=True)  # bands over the threads
    # uneven bands of tile rows (their halos), whatever the number of threads
    monkeypatch.setattr(twin_module, "_bands", lambda mask, start, parallel: np.array([0, 7, 61, 130, mask.shape[0]]))
    banded = twin_images(twin, q, equilibrium=eq, rng=3)
    for x, y, w in zip(a, split, banded):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, w)


def test_a_still_scene_exposed_from_its_kept_means_gives_the_same_images(twin):
    """Mean images kept and exposed again: bit for bit the images of casting the scene each
    time, noisy (same generator state, same images; the next state, the next images) and
    noise-free; each frame its own noise."""
    q, force = np.radians([25.0, 40.0, 10.0]), (0.1, -0.05, -0.3)
    eq = twin_equilibrium(twin, q, force)
    means = twin_expected_images(twin, q, force, equilibrium=eq)
    assert [m.shape for m in means] == [(c.height, c.width) for c in twin.cameras]
    assert all(m.dtype == np.float32 and not m.flags.writeable for m in means)
    cast, kept = np.random.default_rng(11), np.random.default_rng(11)
    frames = []
    for _ in range(3):
        a = twin_images(twin, q, force, equilibrium=eq, rng=cast)
        b = expose_expected(twin, means, kept)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        frames.append(b)
    assert np.any(frames[0][0] != frames[1][0])  # a new frame, new noise
    for x, y in zip(twin_images(twin, q, force, equilibrium=eq, rng=None), expose_expected(twin, means, None)):
        np.testing.assert_array_equal(x, y)


def test_kept_means_of_another_shape_are_refused(twin):
    means = twin_expected_images(twin, np.zeros(3))
    with pytest.raises(InvalidRequest, match="one per camera"):
        expose_expected(twin, means[:1], 0)
    with pytest.raises(InvalidRequest, match="float32"):
        expose_expected(twin, [m[::2, ::2] for m in means], 0)


def test_maps_of_another_camera_are_refused(twin):
    eq = twin_equilibrium(twin, np.zeros(3))
    scene = scene_from_equilibrium(eq)
    cam, opt = twin.cameras[0], twin.optics[0]
    small = cam.scaled(0.5)
    with pytest.raises(InvalidRequest, match="vignette"):
        render_image(small, scene, opt, None, vignette=twin.vignettes[0])
    with pytest.raises(InvalidRequest, match="grid"):
        render_radiance(small, scene, opt, grid=twin.ray_grids[0])
    assert math.isfinite(float(expected_image(small, scene, opt).mean()))


def test_tile_masks_dilate_as_a_box():
    """The fast path's tile dilation against scipy's binary dilation by a box."""
    from scipy.ndimage import binary_dilation

    rng = np.random.default_rng(0)
    for _ in range(100):
        m = np.zeros((int(rng.integers(1, 30)), int(rng.integers(1, 40))), np.uint8)
        for _ in range(int(rng.integers(0, 6))):
            m[rng.integers(0, m.shape[0]), rng.integers(0, m.shape[1])] = 1
        rx, ry = int(rng.integers(0, 4)), int(rng.integers(0, 4))
        want = binary_dilation(m.astype(bool), np.ones((2 * ry + 1, 2 * rx + 1), bool)) & m.any()
        np.testing.assert_array_equal(fast.dilate_tiles(m, rx, ry).astype(bool), want)
