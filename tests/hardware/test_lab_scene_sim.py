"""The simulated robot's cameras in a lab's room (``make_simulated_robot(scene="lab")``, what
``trirod serve --twin-scene lab`` runs): the room is there, a still scene is composited once,
and the light drifts between frames as the clock runs."""

from __future__ import annotations

import numpy as np
import pytest

from hardware import make_simulated_robot
from hardware.virtual_clock import VirtualClock
from model.imaging import lab as lab_module


@pytest.fixture(scope="module")
def lab_robot():
    clock = VirtualClock(0)
    r = make_simulated_robot(twin_seed=3, q0=(0.1, 0.2, 0.05), scene="lab", clock=clock, emulate_timing=False)
    yield r, clock
    r.close()


def test_the_lab_robots_cameras_see_its_room(lab_robot):
    robot, _ = lab_robot
    clean = make_simulated_robot(twin_seed=3, q0=(0.1, 0.2, 0.05))
    try:
        lab_frames = robot.simulator.render()
        clean_frames = clean.simulator.render()
    finally:
        clean.close()
    assert robot.simulator.lab is not None and clean.simulator.lab is None
    for a, b in zip(lab_frames, clean_frames):
        assert a.shape == b.shape and np.median(a) > np.median(b) + 3  # fabric, not black velvet


def test_a_still_lab_scene_is_composited_once_and_its_light_drifts(lab_robot, monkeypatch):
    robot, clock = lab_robot
    world = robot.simulator
    calls = []
    real = lab_module.lab_mean_images
    monkeypatch.setattr(lab_module, "lab_mean_images", lambda *a, **k: calls.append(1) or real(*a, **k))
    world.render()
    world.render()  # the state repeats: its means are kept from here
    n = len(calls)
    means = []
    for t in (0.0, 0.25 * world.LAB_LIGHT_PERIOD_S, 0.5 * world.LAB_LIGHT_PERIOD_S):
        clock.t = t
        means.append(float(np.mean(world.render()[0])))
    assert len(calls) == n  # exposed from the kept means, not composited again
    light0, light1 = world.lab.lights
    assert world.lab_light().gain == pytest.approx(light1.gain)  # half a period: the second light
    # the frames follow the exposure: brighter or darker as the second light is
    assert (means[2] - means[0]) * (light1.gain - light0.gain) > 0
    assert min(means[0], means[2]) < means[1] < max(means[0], means[2])
