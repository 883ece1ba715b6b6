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
sigma), all profiles at once (batched 3 x 3 systems), with Huber weights on the samples so a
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
from scipy.ndimage import gaussian_filter1d

N_SHADING = 5
"""Shading terms: 1, cos theta, sin theta, cos 2 theta, sin 2 theta."""
_XI_STEP = 0.004
_XI_MAX = 8.0
_RHO = np.geomspace(0.03, 1.5, 56)
"""Blurs of the table, as sigma over the rod's half width."""


@lru_cache(maxsize=1)
def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(value, d/dxi, d/drho) of the blurred basis, each (N_SHADING, len(_RHO), n_xi)."""
    xi = np.arange(-_XI_MAX, _XI_MAX + _XI_STEP / 2, _XI_STEP)
    inside = np.abs(xi) < 1.0
    st = np.clip(xi, -1.0, 1.0)
    ct = np.sqrt(np.maximum(0.0, 1.0 - st * st))
    base = np.stack([np.ones_like(xi), ct, st, ct * ct - st * st, 2.0 * st * ct]) * inside
    # the box's ends at sub-step positions: half weight at the step that holds xi = +-1
    edge = np.isclose(np.abs(xi), 1.0, atol=_XI_STEP / 2)
    base[:, edge] = 0.5 * np.stack([np.ones(edge.sum()), np.zeros(edge.sum()), np.sign(xi[edge]),
                                    -np.ones(edge.sum()), np.zeros(edge.sum())])
    val = np.stack([np.stack([gaussian_filter1d(b, rho / _XI_STEP, mode="constant", truncate=6.0) for rho in _RHO])
                    for b in base])
    d_xi = np.gradient(val, _XI_STEP, axis=2)
    d_rho = np.gradient(val, _RHO, axis=1)
    return val, d_xi, d_rho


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


def _lookup(xi: np.ndarray, rho: np.ndarray):
    """Bilinear look-up of the three tables at (xi (K, S), rho (K,)): each (K, S, N_SHADING)."""
    val, dx, dr = _tables()
    n_xi = val.shape[2]
    fx = (np.clip(xi, -_XI_MAX, _XI_MAX - 1e-9) + _XI_MAX) / _XI_STEP
    ix = np.minimum(fx.astype(np.int64), n_xi - 2)
    tx = fx - ix
    lr = np.interp(np.log(np.clip(rho, _RHO[0], _RHO[-1])), np.log(_RHO), np.arange(_RHO.size))
    ir = np.minimum(lr.astype(np.int64), _RHO.size - 2)
    tr = (lr - ir)[:, None]
    out = []
    for tab in (val, dx, dr):
        t0 = tab[:, ir[:, None], ix]
        t1 = tab[:, ir[:, None], ix + 1]
        t2 = tab[:, ir[:, None] + 1, ix]
        t3 = tab[:, ir[:, None] + 1, ix + 1]
        v = (t0 * (1 - tx) + t1 * tx) * (1 - tr) + (t2 * (1 - tx) + t3 * tx) * tr
        out.append(np.moveaxis(v, 0, -1))
    return out


def _design(s, c, w, sig, sb):
    """Design matrix (K, S, P) at (c, w, sigma) and its three derivatives (d/dc, d/dw, d/dsigma)."""
    half = 0.5 * w[:, None]
    xi = (s - c[:, None]) / half
    rho = sig / (0.5 * w)
    B, Bx, Br = _lookup(xi, rho)
    K, S = xi.shape
    P = N_SHADING + 2
    A = np.empty((K, S, P))
    A[..., :N_SHADING] = B
    A[..., N_SHADING] = 1.0
    A[..., N_SHADING + 1] = sb
    dc = np.zeros_like(A)
    dw = np.zeros_like(A)
    ds = np.zeros_like(A)
    dc[..., :N_SHADING] = -Bx / half[..., None]
    dw[..., :N_SHADING] = -(Bx * xi[..., None] + Br * rho[:, None, None]) / w[:, None, None]
    ds[..., :N_SHADING] = Br / half[..., None]
    return A, (dc, dw, ds)


def _solve_linear(A, g, W):
    """Weighted least squares per profile: beta (K, P), residual (K, S), (A^T W A)^-1, W A."""
    Aw = A * W[..., None]
    H = np.einsum("ksp,ksq->kpq", Aw, A)
    H += 1e-9 * np.eye(H.shape[1])[None] * np.maximum(np.einsum("kii->k", H), 1e-12)[:, None, None]
    Hinv = np.linalg.inv(H)
    beta = np.einsum("kpq,kq->kp", Hinv, np.einsum("ksp,ks->kp", Aw, g))
    r = g - np.einsum("ksp,kp->ks", A, beta)
    return beta, r, Hinv, Aw


def fit_rod_profiles(
    samples: np.ndarray,
    positions: np.ndarray,
    centre0: np.ndarray,
    width0: np.ndarray,
    noise: float,
    *,
    sigma0: float = 1.0,
    iterations: int = 8,
    huber: float = 2.5,
) -> ProfileFit:
    """Fit the cylinder's image (module docstring) to each profile.

    ``samples`` (K, S) intensities at ``positions`` (S,) along each profile [px];
    ``centre0`` (K,), ``width0`` (K,) the start (e.g. the model's centre and projected
    width [px]); ``noise``: the samples' noise level (their units), for the Huber scale and
    the contrast test."""
    g = np.asarray(samples, float)
    K, S = g.shape
    if K == 0:
        z = np.zeros(0)
        return ProfileFit(z, z, z, z, z, np.zeros(0, bool))
    pos = np.asarray(positions, float)
    s = np.broadcast_to(pos[None, :], (K, S))
    c = np.asarray(centre0, float).copy()
    w0 = np.asarray(width0, float)
    w = w0.copy()
    sig = np.full(K, float(sigma0))
    sb = s / max(float(np.abs(pos).max()), 1.0)
    W = np.ones_like(g)
    lam = np.full(K, 1e-2)
    scale = max(float(noise), 1e-3)
    A, dA = _design(s, c, w, sig, sb)
    beta, r, Hinv, Aw = _solve_linear(A, g, W)
    cost = np.sum(W * r * r, axis=1)
    for it in range(iterations):
        if it == 2 or it == 4:  # Huber weights once near (a stripe, a neighbour's pixels weigh less)
            W = np.minimum(1.0, huber * scale / np.maximum(np.abs(r), 1e-12))
            beta, r, Hinv, Aw = _solve_linear(A, g, W)
            cost = np.sum(W * r * r, axis=1)
        # Kaufman's Jacobian of the projected residual: -(I - A H^-1 A^T W) dA beta
        J = np.empty((K, S, 3))
        for k, d in enumerate(dA):
            v = np.einsum("ksp,kp->ks", d, beta)
            proj = np.einsum("ksp,kp->ks", A, np.einsum("kpq,kq->kp", Hinv, np.einsum("ksp,ks->kp", Aw, v)))
            J[..., k] = -(v - proj)
        JW = J * W[..., None]
        N = np.einsum("ksi,ksj->kij", JW, J)
        grad = np.einsum("ksi,ks->ki", JW, r)
        diag = np.einsum("kii->ki", N)
        N_damped = N + (lam[:, None] * diag + 1e-12)[:, :, None] * np.eye(3)[None]
        step = -np.linalg.solve(N_damped, grad[..., None])[..., 0]
        step[:, 0] = np.clip(step[:, 0], -0.5 * w0, 0.5 * w0)
        c_new = c + step[:, 0]
        w_new = np.clip(w + step[:, 1], 0.4 * w0, 2.0 * w0)
        s_new = np.clip(sig + step[:, 2], 0.25, 4.0)
        A_n, dA_n = _design(s, c_new, w_new, s_new, sb)
        beta_n, r_n, Hinv_n, Aw_n = _solve_linear(A_n, g, W)
        cost_n = np.sum(W * r_n * r_n, axis=1)
        better = cost_n <= cost
        lam = np.where(better, lam * 0.3, lam * 10.0)
        c, w, sig = (np.where(better, new, old) for new, old in ((c_new, c), (w_new, w), (s_new, sig)))
        b3 = better[:, None, None]
        A = np.where(b3, A_n, A)
        dA = tuple(np.where(b3, dn, do) for dn, do in zip(dA_n, dA))
        beta = np.where(better[:, None], beta_n, beta)
        r = np.where(better[:, None], r_n, r)
        Hinv = np.where(b3, Hinv_n, Hinv)
        Aw = np.where(b3, Aw_n, Aw)
        cost = np.where(better, cost_n, cost)
    # the rod's mean radiance above the background: the shading terms' mean over the width
    # (the mean of 1, cos, sin, cos 2, sin 2 theta over u = sin theta in [-1, 1])
    contrast = beta[:, 0] + (math.pi / 4.0) * beta[:, 1] + (1.0 / 3.0) * beta[:, 3]
    rms = np.sqrt(np.sum(W * r * r, axis=1) / np.maximum(W.sum(axis=1), 1e-12))
    ok = (
        np.isfinite(c) & (np.abs(c - centre0) < 0.75 * w0 + 3.0)
        & (w > 0.5 * w0) & (w < 1.7 * w0 + 1.0)
        & (sig > 0.26) & (sig < 3.9)
        & (contrast > 4.0 * scale)
    )
    return ProfileFit(centre=c, width=w, sigma=sig, contrast=contrast, rms=rms, ok=ok)
