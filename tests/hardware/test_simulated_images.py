"""The simulated robot's cameras while the robot stands still: the scene's mean images are
kept and each frame draws only its noise, and the frames are the very images that casting
the twin's scene each time gives (same noise draws), before and after the load changes."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from hardware import make_simulated_robot
from model.imaging import twin as twin_module


@pytest.fixture(scope="module")
def robot():
    r = make_simulated_robot(twin_seed=4, q0=(0.1, 0.2, 0.05))
    yield r
    r.close()


def test_frames_of_a_still_robot_are_the_cast_images_from_kept_means(robot, monkeypatch):
    world = robot.simulator
    twin = world.twin
    computed = []
    real = twin_module.twin_expected_images
    monkeypatch.setattr(twin_module, "twin_expected_images",
                        lambda *a, **k: computed.append(1) or real(*a, **k))

    def frame_and_reference(force):
        rng = copy.deepcopy(world._rng)  # the draws the frame will use
        images = world.render()
        q = np.clip(world.true_q(), twin.config.joint_min, twin.config.joint_max)
        return images, twin_module.twin_images(twin, q, force, rng=rng)

    for load, renders in (((0.0, 0.0, 0.0), 4), ((0.0, 0.05, -0.3), 3)):
        world.set_load(load)
        before = len(computed)
        shown = []
        for _ in range(renders):
            images, reference = frame_and_reference(np.asarray(load))
            for x, y in zip(images, reference):
                np.testing.assert_array_equal(x, y)
            shown.append(images[0])
        assert len(computed) - before == 1  # the means once, on the second frame of a still state
        # (each frame equal to the cast images of *this* load: the kept means follow it)
        assert np.any(shown[-1] != shown[-2])  # every frame its own noise
