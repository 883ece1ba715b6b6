"""Where is the rod along a profile across it? A fit of the rod's image, not of its edges alone.

A rod's image across its axis is a cylinder's: its silhouette (the projected width w), shaded
by the light on the curved surface (bright on the lamp's side, a specular stripe), blurred by
the optics, over a background that is not flat in a lab (a fold, a light gradient). Locating
the two edges by their gradient extrema (the first version) is biased by the shading: the
shading changes fastest right at the silhouette (the surface turns away from the camera), and
its slope moves the edges' gradient centroids towards the bright side (0.1 to 0.3 px on the
twin, 0.1 to 0.25 deg in the joints; a flat-shaded rod gives 0.002 deg). A polynomial shading
in the image coordinate does not remove it (the shading is not smooth in it at the edges).

Here each profile is fitted with the image of a cylinder: across the rod, a point at normal
angle theta (u = (w / 2) sin theta from the axis) under distant lights has the radiance
``a0 + a1 cos theta + a2 sin theta + a3 cos 2 theta + a4 sin 2 theta`` (Lambert's law of any
distant light is exactly the first three wherever it is lit; the last two take up a broad
highlight and the unlit side's clamp), blurred by a Gaussian of sigma, plus a linear
background ``b0 + b1 s``:

    I(s) = sum_p a_p B_p((s - c) / (w / 2), sigma / (w / 2)) + b0 + b1 s

The blurred basis ``B_p(xi, rho)`` is tabulated once (a fine grid in xi, 56 blurs), so a fit is
table look-ups: variable projection (Kaufman's Jacobian) and Levenberg-Marquardt over (c, w,
sigma), profile by profile in a Numba kernel (7 x 7 Cholesky, 3 x 3 steps), with Huber weights on the samples so a
sharp specular stripe, or a bright neighbour inside the window (a screw head, another
structure), weighs less. The model's gain and offset make the centre insensitive to the
light's level and the background's ramp.

Hand-written: no library fits batched variable-projection models of this form (scipy's
least_squares fits one problem at a time: thousands of calls per image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from scipy.ndimage import gaussian_filter1d

_HARMONICS = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1))
"""The shading terms as (k, 0) cos k theta and (k, 1) sin k theta."""
N_SHADING = len(_HARMONICS)
_XI_STEP = 0.01
_XI_MAX = 8.0
_RHO = np.geomspace(0.03, 1.5, 56)
WIDTH_FREEDOM = 0.05
"""How far the fitted width may leave the model's [relative]: the model knows the rod's
diameter (1 %) and its distance; free, the width traded against the shading's odd terms
(which brighten one edge and darken the other, as a shift does) and the centre jittered by
hundredths of a pixel with the samples' phase."""
"""Blurs of the table, as sigma over the rod's half width."""


@lru_cache(maxsize=1)
def _tables() -> np.ndarray:
    """The blurred basis, its d/dxi and d/drho: (len(_RHO), n_xi, 3 N_SHADING), in that order."""
    xi = np.arange(-_XI_MAX, _XI_MAX + _XI_STEP / 2, _XI_STEP)
    inside = np.abs(xi) < 1.0
    st = np.clip(xi, -1.0, 1.0)
    ct = np.sqrt(np.maximum(0.0, 1.0 - st * st))
    th = np.arcsin(st)
    base = np.stack([np.cos(k * th) if j == 0 else np.sin(k * th) for k, j in _HARMONICS]) * inside
    # the box's ends at sub-step positions: half weight at the step that holds xi = +-1
    edge = np.isclose(np.abs(xi), 1.0, atol=_XI_STEP / 2)
    th_e = np.sign(xi[edge]) * np.pi / 2
    base[:, edge] = 0.5 * np.stack([np.cos(k * th_e) if j == 0 else np.sin(k * th_e) for k, j in _HARMONICS])
    val = np.stack([np.stack([gaussian_filter1d(b, rho / _XI_STEP, mode="constant", truncate=6.0) for rho in _RHO])
                    for b in base])
    d_xi = np.gradient(val, _XI_STEP, axis=2)
    d_rho = np.gradient(val, _RHO, axis=1)
    # one row of 3 x N_SHADING values per (rho, xi): a look-up reads four short contiguous rows
    packed = np.concatenate([val, d_xi, d_rho], axis=0)  # (3 nb, n_rho, n_xi)
    return np.ascontiguousarray(np.transpose(packed, (1, 2, 0)))


@dataclass(frozen=True, eq=False)
class ProfileFit:
    """Per profile (K,): the rod's fitted centre and width [the profile's position units], its
    blur sigma, its contrast (mean radiance over the rod above the background, in the samples'
    units), the residual RMS, and whether the fit is to be trusted."""

    centre: np.ndarray
    width: np.ndarray
    sigma: np.ndarray
    contrast: np.ndarray
    rms: np.ndarray
    ok: np.ndarray


@njit(cache=True, nogil=True, fastmath=False)
def _model_at(g, pos, W, c, w, sig, tab, A, V, out_beta, L, dB, rhs, y):  # pragma: no cover - numba
    """Design (S, P) at (c, w, sigma) into A and its three derivatives times the linear fit into
    V (3, S) (Kaufman's Jacobian columns before projection); the weighted linear fit beta and
    the Cholesky factor L of A^T W A. Returns the weighted cost, or -1 if singular."""
    S = pos.size
    P = A.shape[1]
    nb = P - 2
    n_xi = tab.shape[1]
    half = 0.5 * w
    rho = sig / half
    lr = math.log(min(max(rho, _RHO_LO), _RHO_HI))
    fr = (lr - _LOG_RHO_LO) / _LOG_RHO_STEP
    ir = min(int(fr), tab.shape[0] - 2)
    tr = fr - ir
    for k in range(S):
        xi = (pos[k] - c) / half
        fx = (min(max(xi, -_XI_MAX), _XI_MAX - 1e-9) + _XI_MAX) / _XI_STEP
        ix = min(int(fx), n_xi - 2)
        tx = fx - ix
        w00 = (1 - tx) * (1 - tr)
        w01 = tx * (1 - tr)
        w10 = (1 - tx) * tr
        w11 = tx * tr
        r00 = tab[ir, ix]
        r01 = tab[ir, ix + 1]
        r10 = tab[ir + 1, ix]
        r11 = tab[ir + 1, ix + 1]
        for p in range(nb):
            v0 = w00 * r00[p] + w01 * r01[p] + w10 * r10[p] + w11 * r11[p]
            x0 = w00 * r00[nb + p] + w01 * r01[nb + p] + w10 * r10[nb + p] + w11 * r11[nb + p]
            q = 2 * nb + p
            r0 = w00 * r00[q] + w01 * r01[q] + w10 * r10[q] + w11 * r11[q]
            A[k, p] = v0
            dB[0, k, p] = -x0 / half
            dB[1, k, p] = -(x0 * xi + r0 * rho) / w
            dB[2, k, p] = r0 / half
        A[k, nb] = 1.0
        A[k, nb + 1] = pos[k] / max(abs(pos[0]), 1.0)
    # normal equations and their Cholesky factor
    for i in range(P):
        for j in range(i + 1):
            acc = 0.0
            for k in range(S):
                acc += W[k] * A[k, i] * A[k, j]
            L[i, j] = acc
    tr_h = 0.0
    for i in range(P):
        tr_h += L[i, i]
    for i in range(P):
        L[i, i] += 1e-9 * tr_h + 1e-300
    for j in range(P):
        d = L[j, j]
        for m in range(j):
            d -= L[j, m] * L[j, m]
        if d <= 0.0:
            return -1.0
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, P):
            e = L[i, j]
            for m in range(j):
                e -= L[i, m] * L[j, m]
            L[i, j] = e / L[j, j]
    for i in range(P):
        acc = 0.0
        for k in range(S):
            acc += W[k] * A[k, i] * g[k]
        rhs[i] = acc
    _chol_solve(L, rhs, out_beta, y)
    cost = 0.0
    for k in range(S):
        m = 0.0
        for p in range(P):
            m += A[k, p] * out_beta[p]
        r = g[k] - m
        cost += W[k] * r * r
    for q in range(3):
        for k in range(S):
            acc = 0.0
            for p in range(nb):
                acc += dB[q, k, p] * out_beta[p]
            V[q, k] = acc
    return cost


@njit(cache=True, nogil=True)
def _chol_solve(L, b, out, y):  # pragma: no cover - numba
    """Solve (L L^T) out = b; ``y`` is scratch of at least len(b)."""
    P = b.size
    for i in range(P):
        acc = b[i]
        for m in range(i):
            acc -= L[i, m] * y[m]
        y[i] = acc / L[i, i]
    for i in range(P - 1, -1, -1):
        acc = y[i]
        for m in range(i + 1, P):
            acc -= L[m, i] * out[m]
        out[i] = acc / L[i, i]


@njit(cache=True, nogil=True, parallel=False)
def _fit_all(G, pos, lo, hi, c0, w0, noise, sigma0, free_sigma, iterations, huber, tab, out):  # pragma: no cover
    """Levenberg-Marquardt over (c, w, sigma) (sigma held at ``sigma0[i]`` unless ``free_sigma``)
    of every profile (row i of G, samples lo[i]:hi[i]); out (K, 6): centre, width, sigma,
    contrast, rms, and 1 + the iterations taken (0: the design was singular)."""
    K, S = G.shape
    nb = tab.shape[2] // 3
    P = nb + 2
    W = np.ones(S)
    A = np.empty((S, P))
    V = np.empty((3, S))
    L = np.zeros((P, P))
    beta = np.empty(P)
    A2 = np.empty((S, P))
    V2 = np.empty((3, S))
    L2 = np.zeros((P, P))
    beta2 = np.empty(P)
    dB = np.empty((3, S, max(nb, P)))
    rhs = np.empty(P)
    tmp = np.empty(P)
    tmp2 = np.empty(P)
    y = np.empty(P)
    J = np.empty((S, 3))
    N = np.empty((3, 3))
    gr = np.empty(3)
    nq = 3 if free_sigma else 2
    for i in range(K):
        g = G[i, lo[i]:hi[i]]
        pi = pos[lo[i]:hi[i]]
        S = g.size
        W[:] = 1.0
        c, w, sg = c0[i], w0[i], sigma0[i]
        gmax = -1e300
        gmin = 1e300
        for k in range(S):
            gmax = max(gmax, g[k])
            gmin = min(gmin, g[k])
        # the Huber scale: the noise, or 2 % of the rod's contrast where the image is cleaner than
        # the model is exact (its shading is a few % off a real rod's: not outliers)
        hs = huber * max(noise, 0.02 * (gmax - gmin))
        lam = 1e-2
        cost = _model_at(g, pi, W, c, w, sg, tab, A, V, beta, L, dB, rhs, y)
        if cost < 0:
            out[i, 5] = 0.0
            continue
        weighted = False
        for it in range(iterations):
            if it == iterations - 3 and not weighted:
                reweight = True  # the last iterations weighted whatever happened before
            else:
                reweight = False
            if reweight:
                weighted = True
                for k in range(S):
                    m = 0.0
                    for p in range(P):
                        m += A[k, p] * beta[p]
                    r = abs(g[k] - m)
                    W[k] = min(1.0, hs / max(r, 1e-12))
                cost = _model_at(g, pi, W, c, w, sg, tab, A, V, beta, L, dB, rhs, y)
                if cost < 0:
                    break
                lam = 1e-2
            # Kaufman: J_q = -(V_q - A (A^T W A)^-1 A^T W V_q)
            for q in range(nq):
                for p in range(P):
                    acc = 0.0
                    for k in range(S):
                        acc += W[k] * A[k, p] * V[q, k]
                    tmp2[p] = acc
                _chol_solve(L, tmp2, tmp, y)
                for k in range(S):
                    m = 0.0
                    for p in range(P):
                        m += A[k, p] * tmp[p]
                    J[k, q] = -(V[q, k] - m)
            N[:, :] = 0.0
            gr[:] = 0.0
            for k in range(S):
                m = 0.0
                for p in range(P):
                    m += A[k, p] * beta[p]
                r = g[k] - m
                for a in range(nq):
                    gr[a] += W[k] * J[k, a] * r
                    for b in range(nq):
                        N[a, b] += W[k] * J[k, a] * J[k, b]
            if nq == 2:
                N[2, 2] = 1.0
            for a in range(nq):
                N[a, a] += lam * N[a, a] + 1e-12
            s0, s1, s2 = _solve3(N, gr)
            if abs(s0) < 2e-3 and abs(s1) < 4e-3 and abs(s2) < 4e-3:
                if weighted:
                    out[i, 5] = 1.0 + it  # converged: the next step would move nothing that matters
                    break
                # converged unweighted: Huber weights from here (a stripe's, a neighbour's
                # samples weigh less), computed at the fit rather than on the way to it
                weighted = True
                for k in range(S):
                    m = 0.0
                    for p in range(P):
                        m += A[k, p] * beta[p]
                    W[k] = min(1.0, hs / max(abs(g[k] - m), 1e-12))
                cost = _model_at(g, pi, W, c, w, sg, tab, A, V, beta, L, dB, rhs, y)
                lam = 1e-2
                continue
            dc = min(max(-s0, -0.5 * w0[i]), 0.5 * w0[i])
            cn = c + dc
            wn = min(max(w - s1, (1.0 - WIDTH_FREEDOM) * w0[i]), (1.0 + WIDTH_FREEDOM) * w0[i])
            sn = min(max(sg - s2, 0.25), 4.0)
            costn = _model_at(g, pi, W, cn, wn, sn, tab, A2, V2, beta2, L2, dB, rhs, y)
            if costn >= 0 and costn <= cost:
                c, w, sg, cost = cn, wn, sn, costn
                A, A2 = A2, A
                V, V2 = V2, V
                L, L2 = L2, L
                beta, beta2 = beta2, beta
                lam *= 0.3
            else:
                lam *= 10.0
        sw = 0.0
        for k in range(S):
            sw += W[k]
        out[i, 0] = c
        out[i, 1] = w
        out[i, 2] = sg
        out[i, 3] = beta[0] + (math.pi / 4.0) * beta[1] + (1.0 / 3.0) * beta[3]
        out[i, 4] = math.sqrt(cost / max(sw, 1e-12))
        if out[i, 5] == 0.0:
            out[i, 5] = 1.0 + iterations


@njit(cache=True, nogil=True)
def _solve3(N, b):  # pragma: no cover - numba
    """The solution of the 3 x 3 system N x = b (Cramer's rule; N is positive definite)."""
    a, bb, c = N[0, 0], N[0, 1], N[0, 2]
    d, e, f = N[1, 0], N[1, 1], N[1, 2]
    g, h, k = N[2, 0], N[2, 1], N[2, 2]
    det = a * (e * k - f * h) - bb * (d * k - f * g) + c * (d * h - e * g)
    if det == 0.0:
        return 0.0, 0.0, 0.0
    x0 = (b[0] * (e * k - f * h) - bb * (b[1] * k - f * b[2]) + c * (b[1] * h - e * b[2])) / det
    x1 = (a * (b[1] * k - f * b[2]) - b[0] * (d * k - f * g) + c * (d * b[2] - b[1] * g)) / det
    x2 = (a * (e * b[2] - b[1] * h) - bb * (d * b[2] - b[1] * g) + b[0] * (d * h - e * g)) / det
    return x0, x1, x2


_RHO_LO = float(_RHO[0])
_RHO_HI = float(_RHO[-1])
_LOG_RHO_LO = math.log(_RHO_LO)
_LOG_RHO_STEP = (math.log(_RHO_HI) - math.log(_RHO_LO)) / (_RHO.size - 1)


def fit_rod_profiles(
    samples: np.ndarray,
    positions: np.ndarray,
    centre0: np.ndarray,
    width0: np.ndarray,
    noise: float,
    *,
    sigma0: float | None = None,
    reach: float | np.ndarray | None = None,
    window_centre: np.ndarray | None = None,
    free_sigma: bool = False,
    iterations: int = 8,
    huber: float = 2.5,
) -> ProfileFit:
    """Fit the cylinder's image (module docstring) to each profile.

    ``samples`` (K, S) intensities at ``positions`` (S,) along each profile [px], evenly
    spaced; ``centre0`` (K,), ``width0`` (K,) the start (e.g. the model's centre and projected
    width [px]); ``noise``: the samples' noise level (their units), for the Huber scale and
    the contrast test. ``reach``: only the samples within half the width plus this of the
    start (or of ``window_centre`` (K,)) are fitted (None: all). ``sigma0``: the blur, held fixed (None: the blur is fitted
    on up to 48 of the profiles first, and their median held for all: a camera's blur is one
    number, and the fits are a third cheaper without it); ``free_sigma``: fitted per profile
    from ``sigma0`` (or 1 px) instead."""
    g = np.ascontiguousarray(samples, dtype=np.float64)
    K = g.shape[0]
    if K == 0:
        z = np.zeros(0)
        return ProfileFit(z, z, z, z, z, np.zeros(0, bool))
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    c0 = np.ascontiguousarray(centre0, dtype=np.float64)
    w0 = np.ascontiguousarray(width0, dtype=np.float64)
    scale = max(float(noise), 1e-3)
    step = float(pos[1] - pos[0]) if pos.size > 1 else 1.0
    if reach is None:
        lo = np.zeros(K, np.int64)
        hi = np.full(K, pos.size, np.int64)
    else:
        r = 0.5 * w0 + np.asarray(reach, float)
        mid = c0 if window_centre is None else np.asarray(window_centre, float)
        lo = np.clip(np.floor((mid - r - pos[0]) / step).astype(np.int64), 0, pos.size - 2)
        hi = np.clip(np.ceil((mid + r - pos[0]) / step).astype(np.int64) + 1, lo + 2, pos.size)
    tab = _tables()
    if free_sigma:
        out = np.zeros((K, 6))
        _fit_all(g, pos, lo, hi, c0, w0, scale, np.full(K, float(sigma0 or 1.0)), True, int(iterations),
                 float(huber), tab, out)
        return _result(out, c0, w0, scale)
    if sigma0 is None:
        pick = np.linspace(0, K - 1, min(K, 48)).astype(np.int64)
        trial = np.zeros((pick.size, 6))
        _fit_all(g[pick], pos, lo[pick], hi[pick], c0[pick], w0[pick], scale, np.ones(pick.size), True,
                 int(iterations), float(huber), tab, trial)
        good = (trial[:, 5] > 0) & (trial[:, 2] > 0.26) & (trial[:, 2] < 3.9)
        sigma0 = float(np.median(trial[good, 2])) if good.any() else 1.0
    out = np.zeros((K, 6))
    _fit_all(g, pos, lo, hi, c0, w0, scale, np.full(K, float(sigma0)), False, int(iterations), float(huber),
             tab, out)
    return _result(out, c0, w0, scale)


def _result(out: np.ndarray, c0: np.ndarray, w0: np.ndarray, scale: float) -> ProfileFit:
    c, w, sig, contrast, rms, done = out.T
    ok = (
        (done > 0) & np.isfinite(c) & (np.abs(c - c0) < 0.75 * w0 + 3.0)
        & (w > 0.5 * w0) & (w < 1.7 * w0 + 1.0)
        & (contrast > 4.0 * scale)
        # a structure that is not a rod (a finger's rim, a cable's edge) fits badly
        & (rms < 4.0 * scale + 0.15 * np.abs(contrast))
    )
    return ProfileFit(centre=c, width=w, sigma=sig, contrast=contrast, rms=rms, ok=ok)
