"""The spring wall: the contact's fixed point against the rods' own compliance."""

from __future__ import annotations

import numpy as np
import pytest

from model import DEFAULT_CONFIG, solve
from model.errors import InvalidRequest
from model.mechanics.contact import SpringWall, wall_contact

Q = np.radians([30.0, 30.0, 30.0])


@pytest.fixture(scope="module")
def free():
    return solve(DEFAULT_CONFIG, Q)


def test_a_wall_the_sphere_does_not_reach_pushes_nothing(free):
    p = np.asarray(free.platform_position)
    wall = SpringWall.make(p + [0.002, 0.0, 0.0], [-1.0, 0.0, 0.0], 1000.0)
    c = wall_contact(DEFAULT_CONFIG, Q, wall, initial=free)
    assert np.array_equal(c.wall_force, np.zeros(3)) and c.penetration == pytest.approx(-0.002)


def test_in_contact_the_wall_pushes_by_its_law_where_the_sphere_comes_to_rest(free):
    p = np.asarray(free.platform_position)
    wall = SpringWall.make(p - [0.002, 0.0, 0.0], [-2.0, 0.0, 0.0], 1000.0)  # the normal is normalised
    c = wall_contact(DEFAULT_CONFIG, Q, wall, initial=free)
    assert c.penetration > 0
    assert np.allclose(c.wall_force, wall.force_at(c.equilibrium.platform_position), atol=1e-6)
    # the rods give way: the sphere stops short of the joints' free position, less than 2 mm in
    assert 0.0 < c.penetration < 0.002
    # series springs: the rods' lateral stiffness (about 0.2 to 0.3 kN/m) and the wall's
    k_rods = np.linalg.norm(c.wall_force) / (0.002 - c.penetration)
    assert 150.0 < k_rods < 400.0
    deeper = wall_contact(DEFAULT_CONFIG, Q, SpringWall.make(p - [0.004, 0, 0], [-1, 0, 0], 1000.0), initial=free)
    assert np.linalg.norm(deeper.wall_force) > np.linalg.norm(c.wall_force)  # monotone in how far it is commanded


def test_a_warm_contact_is_the_same_contact(free):
    p = np.asarray(free.platform_position)
    wall = SpringWall.make(p - [0.0, 0.0, 0.001], [0.0, 0.0, -1.0], 5000.0)  # a ceiling, 1 mm below the sphere
    cold = wall_contact(DEFAULT_CONFIG, Q, wall)
    warm = wall_contact(DEFAULT_CONFIG, Q, wall, initial=cold.equilibrium, guess=float(np.linalg.norm(cold.wall_force)))
    assert np.allclose(cold.wall_force, warm.wall_force, atol=1e-6) and warm.solves <= cold.solves


def test_the_wall_gives_way_at_its_largest_force(free):
    p = np.asarray(free.platform_position)
    wall = SpringWall.make(p - [0.05, 0.0, 0.0], [-1.0, 0.0, 0.0], 20000.0, max_force=0.5)
    c = wall_contact(DEFAULT_CONFIG, Q, wall, initial=free)
    assert np.linalg.norm(c.wall_force) == pytest.approx(0.5)


@pytest.mark.parametrize("kwargs, text", [({"normal": (0, 0, 0)}, "normal"), ({"stiffness": 0.0}, "stiffness"),
                                          ({"stiffness": 1e6}, "stiffness"), ({"max_force": 50.0}, "max_force")])
def test_a_bad_wall_is_refused(kwargs, text):
    args = {"point": (0.0, 0.0, 0.1), "normal": (1.0, 0.0, 0.0), "stiffness": 1000.0, **kwargs}
    with pytest.raises(InvalidRequest, match=text):
        SpringWall.make(**args)
