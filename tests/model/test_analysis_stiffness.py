"""Stiffness: the paper's K = |f|/delta from solves against the linearized compliance."""

from __future__ import annotations

import numpy as np
import pytest

from model import DEFAULT_CONFIG as CFG
from model import solve
from model.analysis import (
    compliance_from,
    principal_stiffness,
    probe_stiffness,
    translational_stiffness,
)
from model.mechanics.sensitivity import linearize, sensitivities

QS = [np.zeros(3), np.radians([60.0, 20.0, 35.0]), np.radians([85.0, 85.0, 10.0])]


@pytest.fixture(scope="module", params=range(len(QS)))
def eq(request):
    e = solve(CFG, QS[request.param])
    assert e.converged
    return e


def test_compliance_matches_central_differences_of_solves(eq):
    h = 1e-3  # N
    C = compliance_from(eq, linearize(eq))
    for i in range(3):
        f = np.zeros(3)
        f[i] = h
        p_plus = solve(CFG, eq.q, f, initial=eq).platform_position
        p_minus = solve(CFG, eq.q, -f, initial=eq).platform_position
        fd = (p_plus - p_minus) / (2 * h)
        assert np.allclose(C[:3, i], fd, rtol=1e-4, atol=1e-4 * np.abs(C[:3, :3]).max())


def test_compliance_equals_the_model_sensitivities(eq):
    lin = linearize(eq)
    C, S = compliance_from(eq, lin), sensitivities(eq, lin).compliance
    # entries that are zero by symmetry come out as rounding residue (1e-14 of entries of
    # 1e-2 to 2) and differ between the two paths' sums: compared to the matrix's scale
    assert np.allclose(C, S, rtol=1e-12, atol=1e-13 * np.abs(S).max())


def test_probe_stiffness_agrees_with_the_linearization(eq):
    """0.1 N moves the platform micrometres: eq. (1) is the linear |f| / |C f| to within 1 %."""
    K, disp, ok = probe_stiffness(eq, 0.1)
    assert ok
    C = compliance_from(eq, linearize(eq))[:3, :3]
    for i in range(3):
        lin = 0.1 / np.linalg.norm(C[:, i] * 0.1)
        assert K[i] == pytest.approx(lin, rel=1e-2)
        assert np.allclose(disp[i], C[:, i] * 0.1, rtol=0.02, atol=0.02 * np.abs(disp[i]).max())


def test_stiffness_is_symmetric_and_principal_axes_diagonalise_it(eq):
    K = translational_stiffness(compliance_from(eq, linearize(eq)))
    assert np.abs(K - K.T).max() < 2e-5 * np.abs(K).max()  # conservative, dead loads
    vals, dirs = principal_stiffness(K)
    assert np.all(vals > 0) and np.all(np.diff(vals) >= 0)
    assert np.allclose(dirs.T @ dirs, np.eye(3), atol=1e-12)
    assert np.allclose(dirs @ np.diag(vals) @ dirs.T, 0.5 * (K + K.T), rtol=1e-10, atol=1e-8 * vals.max())
    # the softest direction is the one a probe force moves the most per newton
    u = dirs[:, 0]
    assert u @ np.linalg.solve(K, u) == pytest.approx(1.0 / vals[0], rel=1e-8)


def test_standstill_is_stiffest_vertically():
    e = solve(CFG, np.zeros(3))
    K, _, _ = probe_stiffness(e, 0.1)
    assert K[2] > 5 * K[0] and K[0] == pytest.approx(K[1], rel=1e-2)  # tripod: Kz >> Kx ~ Ky
    Klin = translational_stiffness(compliance_from(e, linearize(e)))
    assert Klin[0, 0] == pytest.approx(Klin[1, 1], rel=1e-8)  # 3-fold symmetry: isotropic in xy
