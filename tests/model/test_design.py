"""Design studies: the spec, the materials, the force-resolution bound, scoring and the front."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model import DEFAULT_CONFIG, solve
from model.design import (
    MATERIALS,
    SCORE_NAMES,
    DesignScores,
    Task,
    best_for_task,
    designs,
    evaluate_design,
    force_information,
    pareto_front,
    score_config,
    spec_from_dict,
    tared_force_covariance,
    task_failures,
    with_material,
)
from model.errors import InvalidRequest
from model.imaging.camera import default_cameras, ring_cameras

SMALL = {"design": {"samples": 3, "seed": 2, "resolution": 3, "loaded_resolution": 2, "poses": 2},
         "parameters": {"rod_diameter": [0.0009, 0.0011], "material": ["spring-steel", "niti"]}}


def test_materials_set_the_rods_moduli_density_and_limit():
    cfg = with_material(DEFAULT_CONFIG, MATERIALS["niti"])
    assert (cfg.youngs_modulus, cfg.shear_modulus, cfg.rod_density, cfg.yield_stress) == (75e9, 28.8e9, 6450.0, 0.55e9)
    assert with_material(DEFAULT_CONFIG, MATERIALS["spring-steel"]) == DEFAULT_CONFIG


def test_a_sample_is_fixed_by_its_seed_and_stays_in_its_ranges():
    spec = spec_from_dict(SMALL, DEFAULT_CONFIG)
    a, b = designs(spec), designs(spec)
    assert a == b and len(a) == 3
    for d in a:
        v = dict(d.values)
        assert 0.0009 <= v["rod_diameter"] <= 0.0011 and v["material"] in ("spring-steel", "niti")
    grid = spec_from_dict({"parameters": {"arm_length": [0.04, 0.06], "material": ["cfrp", "stainless"]},
                           "design": {"levels": 3}}, DEFAULT_CONFIG)
    assert len(designs(grid)) == 6


@pytest.mark.parametrize("data, words", [
    ({"parameters": {}}, "at least one parameter"),
    ({"parameters": {"rod_diameter": [0.002, 0.001]}}, "parameters.rod_diameter"),
    ({"parameters": {"wheel_size": [1, 2]}}, "parameters.wheel_size"),
    ({"parameters": {"material": ["gold"]}}, "gold"),
    ({"parameters": {"rod_length": 0.2}, "design": {"resolutoin": 8}}, "design.resolutoin"),
    ({"parameters": {"rod_length": 0.2}, "task": {"prefer": "+beauty"}}, "task.prefer"),
    ({"parameters": {"rod_length": 0.2}, "design": {"poses": 9}}, "design"),
])
def test_a_bad_spec_names_the_key(data, words):
    with pytest.raises(InvalidRequest, match=words.replace(".", r"\.")):
        spec_from_dict(data, DEFAULT_CONFIG)


def test_force_resolution_bound_scales_with_the_edge_noise_and_the_cameras():
    eq = solve(DEFAULT_CONFIG, np.radians([20.0, 30.0, 40.0]))
    cams = default_cameras()
    info = force_information(eq, cams, 0.2)
    assert np.allclose(info, info.T) and np.all(np.linalg.eigvalsh(info) > 0)
    c1 = tared_force_covariance(eq, cams, 0.1)
    c2 = tared_force_covariance(eq, cams, 0.2)
    assert np.allclose(c2, 4.0 * c1)  # variance grows with the square of the pixel noise
    # information adds over cameras: one camera alone knows less than both
    left = force_information(eq, cams[:1], 0.2)
    right = force_information(eq, cams[1:], 0.2)
    assert np.allclose(left + right, info)
    assert np.all(np.linalg.eigvalsh(info - left) >= -1e-9 * np.abs(info).max())
    # a third camera on the ring tightens the bound
    three = ring_cameras((-math.pi / 4, math.pi / 4, math.pi), ("a", "b", "c"))
    assert np.trace(tared_force_covariance(eq, three, 0.2)) < np.trace(c2)


def test_scores_of_the_default_robot_on_a_coarse_grid():
    spec = spec_from_dict(SMALL, DEFAULT_CONFIG)
    s = score_config(spec, DEFAULT_CONFIG)
    assert set(s) == set(SCORE_NAMES)
    assert s["free_volume"] > 0 and s["free_converged_share"] == 1.0
    assert s["z_min"] < s["z_max"] < DEFAULT_CONFIG.rod_length
    assert s["lateral_reach"] >= max(s["x_max"], s["y_max"]) - 1e-12
    assert 0 < s["stiffness_min"] < s["stiffness_max"]
    assert s["servo_margin"] == pytest.approx(3.0 / s["servo_torque_max"])
    assert s["stress_ratio"] == pytest.approx(s["max_stress"] / DEFAULT_CONFIG.safe_stress)
    assert 0 < s["force_resolution_z"] <= s["force_resolution"] < 0.01
    assert 5.0 < s["critical_load"] < 30.0


def test_an_invalid_robot_is_reported_not_scored():
    spec = spec_from_dict({"parameters": {"rod_diameter": [0.02, 0.03]}, "design": {"samples": 1}}, DEFAULT_CONFIG)
    r = evaluate_design(spec, designs(spec)[0])
    assert not r.valid and "rod_diameter" in r.reason and all(math.isnan(v) for _, v in r.scores)


def _row(i: int, **scores: float) -> DesignScores:
    full = {k: 1.0 for k in SCORE_NAMES} | scores
    return DesignScores(i, (), True, "", tuple(full.items()), 0.0)


def test_pareto_front_keeps_exactly_the_non_dominated_designs():
    rows = [_row(0, lateral_reach=0.06, force_resolution=0.002),
            _row(1, lateral_reach=0.07, force_resolution=0.003),
            _row(2, lateral_reach=0.05, force_resolution=0.003),  # dominated by 0
            _row(3, lateral_reach=0.07, force_resolution=0.004)]  # dominated by 1
    assert pareto_front(rows, ("+lateral_reach", "-force_resolution")) == [0, 1]


def test_the_best_design_fulfils_every_requirement():
    task = Task(min_lateral_reach=0.06, min_load=1.0, max_force_resolution=0.005, prefer="-force_resolution")
    good = dict(lateral_reach=0.065, force_resolution=0.004, safe_fraction=1.0, loaded_safe_fraction=0.95,
                servo_margin=5.0, critical_load=8.0)
    rows = [_row(0, **(good | {"lateral_reach": 0.05})), _row(1, **good), _row(2, **(good | {"force_resolution": 0.003,
                                                                                             "critical_load": 0.5}))]
    assert "lateral reach" in task_failures(rows[0], task, 1.0)[0]
    assert task_failures(rows[1], task, 1.0) == []
    assert "critical load" in task_failures(rows[2], task, 1.0)[0]
    assert best_for_task(rows, task, 1.0) == 1
    assert "smaller than the task" in task_failures(rows[1], task, 0.5)[0]
