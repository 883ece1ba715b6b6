"""Issue 22: the lab scene for the twin, and the estimators on its images.

The lab scene draws what real cameras see beside the robot (fabric, servos, screws, cables,
objects, a drifting light, occluders, motion blur, JPEG); the estimators must separate the
rods from all of it, stay right, say what they lost, and tell a knocked camera."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from model import DEFAULT_CONFIG
from model.estimation import GeomOptions, estimate_force, estimate_joints, prepare_images
from model.estimation.camera_motion import image_shift, moved_cameras
from model.imaging.camera import default_cameras, webcam_cameras
from model.imaging.lab import (LabLight, bumped_camera, draw_lab_scene, knocked_layer, lab_images, lab_layers,
                               lab_mean_images, mix_lights, occluder_for)
from model.imaging.twin import make_twin, twin_equilibrium, twin_images

HALF = default_cameras(width=1280, height=960)
Q = np.radians([24.0, 38.0, 16.0])
F = np.array([0.03, -0.02, -0.35])
CALIBRATED = GeomOptions(calibrated=True)  # the twin's robot and cameras are the model's exactly


@pytest.fixture(scope="module")
def lab():
    twin = make_twin(5, perturb=False, nominal_cameras=HALF)
    scene = replace(draw_lab_scene(5, twin.config, artefacts=False), jpeg_quality=85)
    layers = lab_layers(twin, scene)
    eq0 = twin_equilibrium(twin, Q)
    eqf = twin_equilibrium(twin, Q, F)
    unloaded = lab_images(twin, scene, Q, rng=1, layers=layers, equilibrium=eq0, light=0)
    loaded = lab_images(twin, scene, Q, F, rng=2, layers=layers, equilibrium=eqf, light=1)
    return twin, scene, layers, eq0, eqf, unloaded, loaded


def test_a_lab_scene_is_one_draw_per_seed(lab):
    twin, scene, layers, eq0, *_ = lab
    again = draw_lab_scene(5, twin.config, artefacts=False)
    assert again.background_level == scene.background_level and again.lights == scene.lights
    a = lab_images(twin, scene, Q, rng=7, layers=layers, equilibrium=eq0)
    b = lab_images(twin, scene, Q, rng=7, layers=layers, equilibrium=eq0)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert draw_lab_scene(6, twin.config).background_level != scene.background_level


def test_the_room_is_not_black_and_the_light_changes_it(lab):
    twin, scene, layers, eq0, _, unloaded, _ = lab
    clean = twin_images(twin, Q, rng=1, equilibrium=eq0)
    for lab_im, clean_im in zip(unloaded, clean):
        # the fabric, the servos and the table's objects: the median pixel well above black velvet's
        assert np.median(lab_im) > np.median(clean_im) + 3
    means = lab_mean_images(twin, scene, Q, layers=layers, equilibrium=eq0)
    dark = LabLight(gain=0.5)
    bright = LabLight(gain=1.0)
    from model.imaging.lab import expose_lab

    lo, hi = expose_lab(twin, scene, means, dark, None), expose_lab(twin, scene, means, bright, None)
    ratio = np.mean(lo[0].astype(float) - 3.0) / np.mean(hi[0].astype(float) - 3.0)  # (black level 3 DN)
    assert ratio == pytest.approx(0.5, abs=0.05)
    half = mix_lights(scene.lights[0], scene.lights[1], 0.5)
    assert half.gain == pytest.approx(0.5 * (scene.lights[0].gain + scene.lights[1].gain))


def test_joints_from_no_prior_on_a_lab_pair(lab):
    twin, *_, unloaded, _ = lab
    est = estimate_joints(unloaded, list(twin.nominal_cameras), DEFAULT_CONFIG, options=CALIBRATED)
    assert est.reliable, est.message
    assert np.max(np.abs(np.degrees(est.q - Q))) < 0.3


def test_a_tared_force_with_the_light_changed_in_between(lab):
    twin, *_, unloaded, loaded = lab
    cams = list(twin.nominal_cameras)
    ref = estimate_joints(unloaded, cams, DEFAULT_CONFIG, options=CALIBRATED)
    f = estimate_force(loaded, cams, DEFAULT_CONFIG, ref.q, reference=ref, options=CALIBRATED)
    assert f.reliable, f.message
    assert np.max(np.abs(f.force - F)) < 0.005


def test_a_finger_in_front_of_a_rod_is_named_and_the_rest_gives_the_joints(lab):
    twin, scene, layers, eq0, *_ = lab
    rng = np.random.default_rng(3)
    finger = occluder_for(eq0, twin.cameras[1], rng)
    while finger.kind != "finger":
        finger = occluder_for(eq0, twin.cameras[1], rng)
    occluded = replace(scene, occluders=(finger,))
    images = lab_images(twin, occluded, Q, rng=4, layers=layers, equilibrium=eq0)
    est = estimate_joints(images, list(twin.nominal_cameras), DEFAULT_CONFIG, options=CALIBRATED)
    assert est.reliable, est.message
    assert np.max(np.abs(np.degrees(est.q - Q))) < 0.3
    assert any("hidden from" in n for n in est.notes), est.notes


def test_a_knocked_camera_is_said_for_the_joints_and_for_a_tared_force(lab):
    twin, scene, layers, eq0, eqf, unloaded, _ = lab
    cams = list(twin.nominal_cameras)
    rng = np.random.default_rng(11)
    knocked = list(twin.cameras)
    knocked[1] = bumped_camera(knocked[1], math.radians(0.3), rng)
    kl = [layers[0], knocked_layer(layers[1], knocked[1], scene, 1, twin.optics[1].light_dir)]
    moved_unloaded = lab_images(twin, scene, Q, rng=5, layers=kl, cameras=knocked, equilibrium=eq0)
    est = estimate_joints(moved_unloaded, cams, DEFAULT_CONFIG, options=CALIBRATED)
    assert not est.reliable
    assert est.reasons[0].startswith(f"camera {cams[1].name!r} moved after its calibration"), est.message
    ref = estimate_joints(unloaded, cams, DEFAULT_CONFIG, options=CALIBRATED)
    moved_loaded = lab_images(twin, scene, Q, F, rng=6, layers=kl, cameras=knocked, equilibrium=eqf, light=1)
    f = estimate_force(moved_loaded, cams, DEFAULT_CONFIG, ref.q, reference=ref, options=CALIBRATED)
    assert not f.reliable
    assert any(r.startswith(f"camera {cams[1].name!r} moved since the unloaded reference") for r in f.reasons), f.message


def test_the_rooms_shift_between_two_images_is_measured_away_from_the_rods(lab):
    twin, scene, layers, eq0, _, unloaded, _ = lab
    cam = twin.cameras[0]
    angle = math.radians(0.2)
    knocked = [bumped_camera(cam, angle, np.random.default_rng(2)), twin.cameras[1]]
    kl = [knocked_layer(layers[0], knocked[0], scene, 0, twin.optics[0].light_dir), layers[1]]
    moved = lab_images(twin, scene, Q, rng=9, layers=kl, cameras=knocked, equilibrium=eq0, light=1)
    obs0 = prepare_images(unloaded, twin.nominal_cameras)
    obs1 = prepare_images(moved, twin.nominal_cameras)
    rods = np.stack([cam.project(r) for r in np.asarray(eq0.rod_points)])
    du, dv, roll = image_shift(obs0.views[0], obs1.views[0], rods, 20.0)
    # the room's motion at the image centre: the knock's rotation seen through the lens
    centre = np.array([[cam.K[0, 2], cam.K[1, 2]]])
    ray = cam.rays(centre)[0]
    expect = knocked[0].project((cam.center_world + 2.0 * ray)[None])[0] - centre[0]
    assert math.hypot(du - expect[0], dv - expect[1]) < 0.5, (du, dv, expect)
    still = image_shift(obs0.views[1], obs1.views[1], np.stack([twin.cameras[1].project(r)
                                                                for r in np.asarray(eq0.rod_points)]), 20.0)
    assert math.hypot(still[0], still[1]) < 0.2


def test_webcam_class_cameras_see_the_whole_robot_over_the_box():
    from model.imaging.views import robot_view_problems

    for w, h in ((1280, 720), (1920, 1080)):
        cams = webcam_cameras(width=w, height=h)
        assert not robot_view_problems(cams, DEFAULT_CONFIG)
        for q in (np.zeros(3), np.full(3, math.pi / 2)):
            eq = twin_equilibrium(make_twin(0, perturb=False, nominal_cameras=cams), q)
            for cam in cams:
                px = cam.project(np.asarray(eq.rod_points).reshape(-1, 3))
                assert px[:, 0].min() > 0 and px[:, 0].max() < w and px[:, 1].min() > 0 and px[:, 1].max() < h


def test_shaded_rods_are_located_without_the_shadings_bias():
    """A polished rod under a lamp beside the camera is brighter on one side; its centre is
    where the cylinder's image puts it, not where the edges' gradients lean (0.1 to 0.25 deg
    in the joints before; a flat-shaded rod: 0.002 deg)."""
    twin = make_twin(1, perturb=False, nominal_cameras=HALF)
    errors = []
    for k, q in enumerate((Q, np.radians([10.0, 55.0, 35.0]))):
        est = estimate_joints(twin_images(twin, q, rng=None), HALF, DEFAULT_CONFIG, q0=q)
        errors.append(np.abs(np.degrees(est.q - q)))
    assert np.mean(errors) < 0.1 and np.max(errors) < 0.2, errors


def test_a_knock_is_said_beside_a_larger_motion_within_the_models_errors():
    """The rule picks the largest motion the evidence bears: a webcam's apparent roll of 0.26 deg
    at 1 sd of its calibrated pose does not hide the other camera's 0.11 deg at 12 sd."""
    still = {"camera": "right", "angle_rad": math.radians(0.26), "sigmas": 3.6, "sigmas_with_model": 1.1}
    knocked = {"camera": "left", "angle_rad": math.radians(0.11), "sigmas": 31.0, "sigmas_with_model": 11.9}
    assert [m["camera"] for m in moved_cameras([still, knocked])] == ["left"]
    assert moved_cameras([still, {**knocked, "sigmas_with_model": 3.0}]) == []  # within the errors: nothing
    both = [{**still, "sigmas_with_model": 9.0}, knocked]  # the larger one borne too: it alone (0.11 < 0.7 x 0.26)
    assert [m["camera"] for m in moved_cameras(both)] == ["right"]
