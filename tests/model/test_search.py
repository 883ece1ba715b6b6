"""Joints from no prior anywhere in the box (the global stage, model.estimation.search), the
tracker's recovery, and the failures that must be reported unreliable with their reason.

Noise-free-model twin (truth = nominal) at half resolution (1280 x 960) to stay fast; the
benchmark (``trirod bench estimation --case global|global-matte|failures``) runs the
perturbed twin at full resolution.
"""

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from model import DEFAULT_CONFIG, load_config, solve
from model.estimation import JointTracker, SearchOptions, estimate_force, estimate_joints, table_for
from model.estimation.search import FIRST_NODE, NODE_STRIDE
from model.imaging.camera import default_cameras, with_pose
from model.imaging.twin import make_twin, twin_equilibrium, twin_images

HALF = default_cameras(width=1280, height=960)
G = 9.81


@pytest.fixture(scope="module")
def twin():
    return make_twin(6, perturb=False, nominal_cameras=HALF)


def _error_deg(est, q):
    return float(np.max(np.abs(np.degrees(est.q - q))))


@pytest.mark.parametrize("q_deg", [(30, 30, 30), (10, 25, 40), (2, 3, 87), (88, 86, 4), (89, 1, 88), (1, 89, 45)])
def test_the_global_stage_finds_the_basin_from_no_prior(twin, q_deg):
    q = np.radians(q_deg)
    est = estimate_joints(twin_images(twin, q, rng=7), HALF, DEFAULT_CONFIG)  # no q0: no prior
    assert est.reliable, est.message
    assert est.details["search"]["ran"]
    assert _error_deg(est, q) < 0.5  # the edges' shading bias leaves ~0.3 deg on the nominal twin


def test_the_table_is_built_once_per_configuration_and_cameras_and_matches_direct_solves():
    a = table_for(DEFAULT_CONFIG, HALF)
    b = table_for(DEFAULT_CONFIG, [replace(c) for c in HALF])  # equal cameras, other objects
    assert a is b
    assert not a.pixels[0].flags.writeable and not a.model.q.flags.writeable
    other = table_for(DEFAULT_CONFIG, [c.scaled(0.5) for c in HALF])
    assert other is not a and other.model is a.model  # the solved grid is shared, the projection is not
    n = len(a.model.grid.axes[0])
    assert a.model.q.shape == (n**3, 3) and n == 10 and np.all(a.model.converged)
    assert np.allclose(a.model.grid.axes[0], np.radians(np.arange(0, 91, 10)))
    for i in (0, 517, n**3 - 1):  # independent reference: the grid point solved cold and projected
        eq = solve(DEFAULT_CONFIG, a.model.q[i])
        nodes = np.asarray(eq.rod_points)[:, FIRST_NODE::NODE_STRIDE].reshape(-1, 3)
        assert np.allclose(a.pixels[1][i], HALF[1].project(nodes), atol=0.01)


def test_a_start_on_the_box_bound_does_not_freeze_the_local_fit(twin):
    # the failure: the standstill q = 0 (a bound) as the initial guess
    q = np.radians([30.0, 30.0, 30.0])
    est = estimate_joints(twin_images(twin, q, rng=8), HALF, DEFAULT_CONFIG, q0=(0.0, 0.0, 0.0),
                          search=SearchOptions(fallback=False))
    assert est.reliable and not est.details["search"]["ran"], est.message
    assert _error_deg(est, q) < 0.5


def test_a_hint_is_used_first_and_an_unreliable_hinted_fit_falls_back_to_the_global_stage(twin):
    q = np.radians([60.0, 15.0, 45.0])
    images = twin_images(twin, q, rng=9)
    hinted = estimate_joints(images, HALF, DEFAULT_CONFIG, q0=q + 0.05)
    assert hinted.reliable and not hinted.details["search"]["ran"]
    assert _error_deg(hinted, q) < 0.5
    # a frame no start can fit (a rod hidden in both views): the hinted fit fails, the global
    # stage runs too, and the answer stays unreliable with both reasons
    hidden = _mask_rods(images, HALF, twin_equilibrium(twin, q), 0)
    est = estimate_joints(hidden, HALF, DEFAULT_CONFIG, q0=q + 0.05)
    assert not est.reliable
    assert est.details["search"]["ran"] and est.details["search"]["hinted_fit_unreliable"]
    assert any("rod 1" in r for r in est.reasons) and est.reasons[-1].startswith("global search:")
    only = estimate_joints(hidden, HALF, DEFAULT_CONFIG, q0=q + 0.05, search=SearchOptions(fallback=False))
    assert not only.reliable and not only.details["search"]["ran"]


# --- the tracker -----------------------------------------------------------------------------


def _mask_rods(images, cameras, eq, rod):
    out = []
    for cam, im in zip(cameras, images):
        im = im.copy()
        cv2.polylines(im, [np.round(cam.project(np.asarray(eq.rod_points)[rod][1:])).astype(np.int32)], False,
                      int(np.median(im)), 15)
        out.append(im)
    return out


def test_the_tracker_starts_from_no_prior_and_recovers_after_a_lost_frame(twin):
    tracker = JointTracker(HALF, DEFAULT_CONFIG)  # no q0
    q1, q2 = np.radians([20.0, 30.0, 25.0]), np.radians([23.0, 28.0, 27.0])
    e1 = tracker.update(twin_images(twin, q1, rng=11))
    assert e1.reliable and e1.details["tracking"] == "global" and _error_deg(e1, q1) < 0.5
    e2 = tracker.update(twin_images(twin, q2, rng=12))
    assert e2.reliable and e2.details["tracking"] == "last" and _error_deg(e2, q2) < 0.5
    # lost: a rod hidden in both views; the state does not move
    q3 = np.radians([26.0, 26.0, 29.0])
    lost = tracker.update(_mask_rods(twin_images(twin, q3, rng=13), HALF, twin_equilibrium(twin, q3), 1))
    assert not lost.reliable and "rod 2" in lost.message
    assert tracker.lost == 1 and np.allclose(tracker.q, e2.q) and tracker.velocity is None
    # the robot has moved far meanwhile: the global stage finds it again
    q4 = np.radians([75.0, 10.0, 60.0])
    e4 = tracker.update(twin_images(twin, q4, rng=14))
    assert e4.reliable and e4.details["tracking"] == "global", e4.message
    assert _error_deg(e4, q4) < 0.5
    assert tracker.lost == 0 and tracker.recoveries == 1 and np.allclose(tracker.q, e4.q)
    e5 = tracker.update(twin_images(twin, q4 + np.radians(2.0), rng=15))  # and tracks on
    assert e5.reliable and e5.details["tracking"] == "last"


# --- failures that say so ---------------------------------------------------------------------

Q_FAIL = np.radians([25.0, 35.0, 20.0])


@pytest.fixture(scope="module")
def scene(twin):
    eq = twin_equilibrium(twin, Q_FAIL)
    return eq, twin_images(twin, Q_FAIL, rng=21, equilibrium=eq)


def test_a_calibration_file_of_other_cameras_is_flagged(scene):
    _, images = scene
    turn, _ = cv2.Rodrigues(np.array([0.0, 0.0, math.radians(20.0)]))
    others = []
    for c in HALF:  # another setup: each camera 20 deg further round the robot
        R = c.R_cam_world @ turn.T
        others.append(with_pose(c, R, -R @ (turn @ c.center_world)))
    est = estimate_joints(images, others, DEFAULT_CONFIG)
    assert not est.reliable and est.reasons, est.message


def test_a_rod_hidden_in_one_view_is_a_note_and_the_rest_gives_the_joints(scene):
    """Issue 22: what one camera lost is named (camera, rod, part of it) and the estimate uses
    the rest: the other camera still sees that rod, and the joints come out right."""
    eq, images = scene
    masked = [_mask_rods(images[:1], HALF[:1], eq, 2)[0], images[1]]
    est = estimate_joints(masked, HALF, DEFAULT_CONFIG)
    assert est.reliable, est.message
    assert np.max(np.abs(np.degrees(est.q - Q_FAIL))) < 0.3
    assert any("camera 'left'" in n and "rod 3 hidden from" in n for n in est.notes), est.notes


def test_a_rod_hidden_in_every_view_is_flagged(scene):
    eq, images = scene
    est = estimate_joints(_mask_rods(images, HALF, eq, 2), HALF, DEFAULT_CONFIG)
    assert not est.reliable
    assert any("rod 3 is seen at only" in r for r in est.reasons), est.message


def test_a_hand_across_a_rod_is_a_note_and_the_rest_gives_the_joints(scene):
    eq, images = scene
    im = images[1].copy()
    c = HALF[1].project(np.asarray(eq.rod_points)[0, 16][None])[0]
    s = HALF[1].fx / float(HALF[1].depth(np.asarray(eq.rod_points)[0, 16]))
    cv2.ellipse(im, (int(c[0]), int(c[1])), (int(0.035 * s), int(0.022 * s)), 40.0, 0, 360, 180, -1)  # a hand
    est = estimate_joints([images[0], im], HALF, DEFAULT_CONFIG)
    assert est.reliable, est.message
    assert np.max(np.abs(np.degrees(est.q - Q_FAIL))) < 0.3
    assert any(n.startswith("camera 'right': rod 1 hidden from") for n in est.notes), est.notes


def test_force_at_joints_3_deg_off_is_flagged(twin):
    f = np.array([0.0, 0.0, -0.3])
    loaded = twin_images(twin, Q_FAIL, f, rng=22)
    right = estimate_force(loaded, HALF, DEFAULT_CONFIG, Q_FAIL)
    assert right.reliable, right.message
    off = estimate_force(loaded, HALF, DEFAULT_CONFIG, Q_FAIL + np.radians([0.0, 3.0, 0.0]))
    assert not off.reliable and off.reasons[0].startswith("the images show other joints than q: freed, joint 2"), off.message


def test_a_loaded_image_given_as_the_unloaded_reference_is_flagged(twin):
    f = np.array([0.0, 0.0, -0.05 * G])
    ref = estimate_joints(twin_images(twin, Q_FAIL, f, rng=23), HALF, DEFAULT_CONFIG)
    assert not ref.reliable
    assert any(r.startswith("the rods look loaded") for r in ref.reasons), ref.message
    est = estimate_force(twin_images(twin, Q_FAIL, 1.3 * f, rng=24), HALF, DEFAULT_CONFIG, ref.q, reference=ref)
    assert not est.reliable
    assert any(r.startswith("the unloaded reference is unreliable") for r in est.reasons), est.message


def test_images_of_another_robot_configuration_are_flagged(scene):
    pc = load_config("parallel-clamps")
    other = make_twin(6, perturb=False, nominal_config=pc, nominal_cameras=HALF)
    est = estimate_joints(twin_images(other, Q_FAIL, rng=25), HALF, DEFAULT_CONFIG)
    assert not est.reliable and est.reasons, est.message
    _, images = scene
    est = estimate_joints(images, HALF, pc)  # and the default robot's images with the other file
    assert not est.reliable and est.reasons, est.message
