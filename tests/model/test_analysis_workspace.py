"""Workspace sweeps: grid paths, the robot's symmetries, slices and volume against exact references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model import DEFAULT_CONFIG as CFG
from model.analysis import (
    JointGrid,
    SweepSpec,
    assemble,
    chunk_paths,
    cut,
    evaluate_path,
    snake_order,
    summarize,
    sweep,
    tetrahedra,
    workspace_volume,
)
from model.errors import InvalidRequest


@pytest.fixture(scope="module")
def free5():
    return sweep(SweepSpec(CFG), JointGrid.for_config(CFG, 5), chunk_size=40)


def test_snake_visits_every_point_once_through_neighbours():
    for shape in [(3, 4, 5), (2, 2, 2), (8, 8, 8)]:
        path = snake_order(shape)
        assert np.array_equal(np.sort(path), np.arange(np.prod(shape)))
        ijk = np.stack(np.unravel_index(path, shape), axis=1)
        assert np.all(np.abs(np.diff(ijk, axis=0)).sum(axis=1) == 1)


def test_chunks_cover_the_path_in_order():
    grid = JointGrid.uniform(5, 0.0, 1.0)
    chunks = chunk_paths(grid, 17)
    assert np.array_equal(np.concatenate(chunks), snake_order(grid.shape))
    assert max(map(len, chunks)) == 17
    with pytest.raises(InvalidRequest, match="chunk_size"):
        chunk_paths(grid, 0)


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_workspace_has_the_three_fold_symmetry(free5):
    """Turning the robot by 120 deg maps q = (a, b, c) to (c, a, b): positions rotate, stress is equal."""
    res, n = free5, 5
    idx = np.arange(n**3).reshape(n, n, n)
    perm = np.transpose(idx, (1, 2, 0)).ravel()  # grid point (c, a, b) for each (a, b, c)
    R = _rz(2 * math.pi / 3)
    assert res.converged.all()
    assert np.abs(res.position[perm] - res.position @ R.T).max() < 1e-8  # m
    assert np.allclose(res.max_stress[perm], res.max_stress, rtol=1e-7)
    K = res.stiffness
    assert np.allclose(res.stiffness[perm], R @ K @ R.T, rtol=1e-5, atol=1e-5 * np.abs(K).max())


def test_workspace_is_mirror_symmetric_about_xz(free5):
    res, n = free5, 5
    perm = np.transpose(np.arange(n**3).reshape(n, n, n), (0, 2, 1)).ravel()  # (a, c, b)
    M = np.diag([1.0, -1.0, 1.0])
    assert np.abs(res.position[perm] - res.position @ M).max() < 1e-8


def test_standstill_and_extents_match_the_design_notes(free5):
    s = summarize(free5)
    assert free5.position[0, 2] == pytest.approx(0.16168, abs=2e-5)  # design.md: 161.68 mm
    assert free5.max_stress[0] == pytest.approx(0.72e9, rel=0.02)  # 0.72 GPa at standstill
    z0, z1 = s["extents_m"]["z"]
    assert z0 < 0.105 and z1 > 0.150  # the paper's slices lie inside
    assert z0 == pytest.approx(0.0867, abs=1e-3) and z1 == pytest.approx(0.16168, abs=1e-4)  # 87 to 162 mm
    assert free5.max_stress.max() < CFG.yield_stress  # "the yield point is never reached"
    assert s["folded_tetrahedra_share"] == 0.0 and s["volume_m3"] > 0
    assert s["unstable"] == 0  # the unloaded joint box is stable


def test_result_does_not_depend_on_chunk_order():
    spec, grid = SweepSpec(CFG, stability=False), JointGrid.uniform(3, 0.0, 1.0)
    chunks = chunk_paths(grid, 9)
    pts = grid.points()
    parts = [(c, evaluate_path(spec, pts[c])) for c in reversed(chunks)]
    a = assemble(spec, grid, 9, parts)
    b = sweep(spec, grid, chunk_size=9)
    for k in a.data:
        assert np.array_equal(a.data[k], b.data[k], equal_nan=True), k
    with pytest.raises(InvalidRequest, match="missing"):
        assemble(spec, grid, 9, parts[:-1])


def _affine_positions(shape, A, b, lo, hi):
    axes = [np.linspace(lo, hi, n) for n in shape]
    Q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return Q @ A.T + b


def test_the_rasterised_union_is_every_pixel_whose_centre_lies_in_a_polygon():
    """The compiled rasteriser against a direct test of every pixel centre, on random convex
    polygons that overlap, touch the grid's border and leave it."""
    from scipy.spatial import ConvexHull

    from model.analysis import Slice, rasterize

    rng = np.random.default_rng(7)
    polys = []
    for _ in range(40):
        pts = rng.uniform(-1.0, 1.0, 2) * 0.012 + rng.normal(0, 0.002, (int(rng.integers(3, 7)), 2))
        hull = ConvexHull(pts)
        polys.append(pts[hull.vertices])  # counter-clockwise
    sl = Slice(axis=2, offset=0.0, polygons=tuple(polys), values=tuple(np.zeros((len(P), 0)) for P in polys))
    lo, hi, h = np.array([-0.01, -0.012]), np.array([0.011, 0.009]), 0.25e-3
    mask, u, v = rasterize(sl, lo, hi, h)
    U, V = np.meshgrid(u, v)
    expected = np.zeros_like(mask)
    for P in polys:
        inside = np.ones(U.shape, dtype=bool)
        for a in range(len(P)):
            p, q = P[a], P[(a + 1) % len(P)]
            inside &= (q[0] - p[0]) * (V - p[1]) - (q[1] - p[1]) * (U - p[0]) >= 0
        expected |= inside
    assert mask.shape == (v.size, u.size) and 0.1 < expected.mean() < 0.9
    assert np.array_equal(mask, expected)


def test_slice_and_volume_are_exact_for_an_affine_map():
    """A linear map sends the joint box to a parallelepiped: volume |det A| and known slices."""
    A = np.array([[0.02, 0.005, 0.0], [-0.004, 0.03, 0.002], [0.001, 0.0, 0.025]])
    b = np.array([0.0, 0.0, 0.1])
    P = _affine_positions((4, 5, 3), A, b, 0.0, 1.0)
    verts, _ = tetrahedra(P, np.ones(P.shape[:3], bool))
    vol, folded = workspace_volume(verts)
    assert vol == pytest.approx(abs(np.linalg.det(A)), rel=1e-12) and folded == 0.0
    # a 20 mm cube cut across: the section is a 20 mm square wherever the plane cuts
    P2 = _affine_positions((3, 3, 3), 0.02 * np.eye(3), b, 0.0, 1.0)
    verts2, vals2 = tetrahedra(P2, np.ones((3, 3, 3), bool), P2[..., :1])
    sl = cut(verts2, vals2, 2, 0.1 + 0.0123)
    assert sl.area == pytest.approx(0.02**2, rel=0.03)  # rasterised at 0.25 mm
    def shoelace(P):
        x, y = P[:, 0], P[:, 1]
        return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))

    poly_area = sum(shoelace(P) for P in sl.polygons)
    assert poly_area == pytest.approx(0.02**2, rel=1e-9)  # polygons tile the section exactly
    for P, v in zip(sl.polygons, sl.values):  # interpolated value = the x coordinate
        assert np.allclose(v[:, 0], P[:, 0])
