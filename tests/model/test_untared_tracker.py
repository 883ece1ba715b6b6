"""UntaredForceTracker: untared forces frame by frame, each from the last, the joints' check and
the model's gain every few frames or when the joints move; the same estimates and bands as a
full one within the frames' own scatter, at a fraction of the cost."""

from __future__ import annotations

import numpy as np
import pytest

from model import DEFAULT_CONFIG
from model.errors import InvalidRequest
from model.estimation import UntaredForceTracker, estimate_force
from model.imaging.twin import make_twin, twin_images


@pytest.fixture(scope="module")
def frames():
    twin = make_twin(0, perturb=True)
    q0 = np.radians([30.0, 30.0, 30.0])
    out = []
    for k in range(7):
        q = q0 + np.radians([0.05 * k, -0.03 * k, 0.02 * k])
        out.append((q, twin_images(twin, q, force=(-0.9, 0.02, -0.05), rng=k)))
    return list(twin.nominal_cameras), out


def test_tracked_untared_forces_are_the_full_estimates_within_their_scatter(frames) -> None:
    cams, seq = frames
    tr = UntaredForceTracker(cams, DEFAULT_CONFIG, check_every=3)
    tracked, full, checked = [], [], []
    for q, images in seq:
        a = tr.update(images, q)
        b = estimate_force(images, cams, DEFAULT_CONFIG, q)
        assert a.reliable and b.reliable
        # the frames between checks take the model's gain of the frame before: the same band to 5 %
        assert np.allclose(np.sqrt(np.diag(a.covariance)), np.sqrt(np.diag(b.covariance)), rtol=0.05)
        tracked.append(a.force)
        full.append(b.force)
        checked.append(a.details.get("joint_shift_deg") is not None)
    tracked, full = np.array(tracked), np.array(full)
    # the frames' own scatter about their mean (image noise): a tracked frame lands within it
    scatter = np.maximum(full.std(axis=0), 0.002)
    assert np.all(np.abs(tracked - full) <= 3 * scatter + 0.002), (tracked - full, scatter)
    assert checked == [True, False, False, True, False, False, True]  # the first, then every third
    assert tr.warm_frames == 4


def test_a_joint_move_beyond_the_recheck_angle_checks_the_joints_again(frames) -> None:
    cams, seq = frames
    tr = UntaredForceTracker(cams, DEFAULT_CONFIG, check_every=10, recheck_deg=0.1)
    (q0, im0), (_, im1) = seq[0], seq[1]
    assert tr.update(im0, q0).details.get("joint_shift_deg") is not None
    assert tr.update(im1, q0).details.get("joint_shift_deg") is None  # same joints: no check
    moved = q0 + np.radians([0.3, 0.0, 0.0])
    est = tr.update(im1, moved)  # the joints said to have moved by 0.3 deg: checked again
    assert est.details.get("joint_shift_deg") is not None


def test_an_unreliable_frame_restarts_the_tracker(frames) -> None:
    cams, seq = frames
    tr = UntaredForceTracker(cams, DEFAULT_CONFIG)
    q, images = seq[0]
    assert tr.update(images, q).reliable and tr.last is not None
    est = tr.update(images, q + np.radians([4.0, 0.0, 0.0]))  # joints the images contradict: checked, refused
    assert not est.reliable and "other joints" in est.message and tr.last is None
    assert tr.update(images, q).reliable and tr.last is not None
    with pytest.raises(InvalidRequest):  # nothing of the robot in the images
        tr.update([np.zeros_like(im) for im in images], q)
    assert tr.last is None
