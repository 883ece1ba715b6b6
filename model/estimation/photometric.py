"""Tared photometric refinement of the force: every pixel of the rods, against the unloaded image.

With the unloaded reference image ``I_ref`` of the same robot at the same joints, the
loaded image is, up to noise, the reference warped by the rods' image displacement:
``I(x) = I_ref(x - u(x))``, where ``u(x)`` is the displacement, between the model at zero
force and at force ``f``, of the rod point that ``x`` shows: the nearest point of the loaded
model's projected centreline (:func:`_loaded_feet`). Gauss-Newton on
``e(x) = I(x) - I_ref(x - u(x; f))`` over the pixels of a band around the rods
(Lucas-Kanade with the model's displacement field as the motion model) uses every rod
pixel's intensity slope, not only the edge positions: it comes within a small factor of the
Cramer-Rao bound of the pixel noise. Shading, blur and vignetting need no model: they are
in the reference. It starts from the geometric estimate (within a few mN), where the warp
is already nearly right, so two or three iterations suffice.

The light changes between the reference and the measurement in a lab (daylight, auto
exposure, a lamp moved): the reference is compared through an affine intensity map per
camera whose gain and offset vary linearly across the image, ``I(x) = (1 + a(x)) I_ref(x - u)
+ b(x)`` (six numbers a camera: the reference's values and ones, times 1, x, y), fitted by
robust least squares on the band at the start and again after the first step, and the
observed intensities mapped back through it; the force's iterations then run as under one
light (the map changes intensities, the force positions: the two hardly mix, and fitted
jointly the nine-column products cost 4 times the refinement). Without it a 20 % change of
exposure moved a tared fz by 8 to 14 mN on the lab scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import cv2
import numpy as np

from numba import njit

from ..mechanics.config import RobotConfig
from ..mechanics.solver import Equilibrium
from . import geometric as geo
from ._image_kernels import nearest_segments
from .observe import Observation


@njit(cache=True, nogil=True)
def _residuals(xy, seg, t, M, D, dD, ref, gx, gy, origin, observed, e, J):  # pragma: no cover - numba
    """Per band pixel: e = I(x) - I_ref(x - u(x)) and its Jacobian grad I_ref(x - u) . du/dp,
    u interpolated along the segment from the node displacements D (nodes, 2) and their
    derivatives dD (nodes, 2, n); bilinear sampling of the reference and its gradient."""
    h, w = ref.shape
    n = dD.shape[2]
    for k in range(seg.size):
        s = seg[k]
        r = s // (M - 1)
        i0 = r * M + s % (M - 1)
        tt = t[k]
        ux = (1.0 - tt) * D[i0, 0] + tt * D[i0 + 1, 0]
        uy = (1.0 - tt) * D[i0, 1] + tt * D[i0 + 1, 1]
        px = min(max(xy[k, 0] - ux - origin[0], 0.0), w - 1.000001)
        py = min(max(xy[k, 1] - uy - origin[1], 0.0), h - 1.000001)
        ix = int(px)
        iy = int(py)
        fx = px - ix
        fy = py - iy
        w00 = (1.0 - fx) * (1.0 - fy)
        w01 = fx * (1.0 - fy)
        w10 = (1.0 - fx) * fy
        w11 = fx * fy
        val = w00 * ref[iy, ix] + w01 * ref[iy, ix + 1] + w10 * ref[iy + 1, ix] + w11 * ref[iy + 1, ix + 1]
        gxv = w00 * gx[iy, ix] + w01 * gx[iy, ix + 1] + w10 * gx[iy + 1, ix] + w11 * gx[iy + 1, ix + 1]
        gyv = w00 * gy[iy, ix] + w01 * gy[iy, ix + 1] + w10 * gy[iy + 1, ix] + w11 * gy[iy + 1, ix + 1]
        e[k] = observed[k] - val
        for j in range(n):
            dux = (1.0 - tt) * dD[i0, 0, j] + tt * dD[i0 + 1, 0, j]
            duy = (1.0 - tt) * dD[i0, 1, j] + tt * dD[i0 + 1, 1, j]
            J[k, j] = gxv * dux + gyv * duy


MAX_SEGMENT_SEARCH = 64
"""How many segments either side of a band pixel's drawn label its nearest is searched among."""

FEET_REFRESH_PX = 0.1
"""The band's feet on the loaded rods are found again once a node has moved this far [px]
since (a foot stale by 0.1 px misplaces the warp by the rod's image rotation times that:
thousandths of a pixel)."""

SETTLED_N = 2e-4
"""A step of the force below this [N] counts as settled whatever the estimate's sd."""


@dataclass(frozen=True, eq=False)
class PhotometricResult:
    x: np.ndarray  # the free parameters
    force: np.ndarray  # (3,) [N]
    covariance: np.ndarray  # (n_free, n_free): the pixel model's (the cameras' disagreement: ``camera_split``)
    n_pixels: int
    rms_dn: float
    iterations: int
    converged: bool
    n_solves: int
    eq: Equilibrium | None
    model_gain: np.ndarray | None = None
    """(n_free, P): how the estimate moves per unit error of the model's parameters (truth
    minus model), from the ``shifts`` given (:func:`model.estimation.uncertainty.model_gain`)."""
    light_map: dict | None = None
    """Per camera index, the light map's six numbers (gain on 1, x, y; offset on 1, x, y)."""
    camera_split: dict | None = None
    """The cameras held against each other (:func:`camera_split`): None with one camera."""


@dataclass(eq=False)
class _Band:
    xy: np.ndarray  # (K, 2) pixel coordinates
    seg: np.ndarray  # (K,) global segment index r * (M - 1) + m (the reference's nearest)
    t: np.ndarray  # (K,)
    seg_ok: np.ndarray  # (R, M - 1) the selected segments
    yx: tuple  # integer pixel indices (rows, cols) in the full image
    gx: np.ndarray  # (H', W') reference gradient crop
    gy: np.ndarray
    ref: np.ndarray  # reference grey crop
    origin: np.ndarray  # (2,) crop origin


def _band(view_ref, pix: np.ndarray, use: np.ndarray, half_width: np.ndarray, extra: float,
          min_slope_fraction: float = 0.0) -> _Band | None:
    """Pixels within (half width + extra) of the selected centreline segments."""
    cam = view_ref.camera
    R, M = pix.shape[:2]
    seg_ok = use[:, :-1] & use[:, 1:]
    if not seg_ok.any():
        return None
    pts = pix[np.concatenate([seg_ok, np.zeros((R, 1), bool)], 1) | np.concatenate([np.zeros((R, 1), bool), seg_ok], 1)]
    reach = float(half_width.max()) + extra + 2.0
    x0 = int(max(0, np.floor(pts[:, 0].min() - reach)))
    y0 = int(max(0, np.floor(pts[:, 1].min() - reach)))
    x1 = int(min(cam.width, np.ceil(pts[:, 0].max() + reach) + 1))
    y1 = int(min(cam.height, np.ceil(pts[:, 1].max() + reach) + 1))
    lab = np.zeros((y1 - y0, x1 - x0), np.uint16)
    shift = 4
    scale = 1 << shift
    idx = 0
    th_max = 1
    for r in range(R):
        for m in range(M - 1):
            idx += 1
            if not seg_ok[r, m]:
                continue
            a = np.round((pix[r, m] - [x0, y0]) * scale).astype(int)
            b = np.round((pix[r, m + 1] - [x0, y0]) * scale).astype(int)
            th = int(2 * np.ceil(max(half_width[r, m], half_width[r, m + 1]) + extra) + 1)
            th_max = max(th_max, th)
            cv2.line(lab, tuple(int(v) for v in a), tuple(int(v) for v in b), idx, th, cv2.LINE_8, shift)
    ys, xs = np.nonzero(lab)
    if xs.size == 0:
        return None
    xy = np.column_stack([xs + x0, ys + y0]).astype(np.float64)
    # A thick line's label is the last segment drawn over the pixel, often one a few segments
    # along whose end is farther than the band reaches (segments of 1 px, lines 11 px wide:
    # four fifths of a webcam's band was lost that way). The nearest segment is searched
    # among the label's neighbours along the rod, as many as the line's radius spans.
    span = _segment_span(pix, seg_ok, 0.5 * th_max) + 1
    seg, t, dist = nearest_segments(xy, lab[ys, xs].astype(np.int64) - 1, pix, seg_ok, span)
    r, m = np.divmod(seg, M - 1)
    hw = (1 - t) * half_width[r, m] + t * half_width[r, m + 1]
    keep = dist <= hw + extra
    ref = view_ref.grey[y0:y1, x0:x1].astype(np.float64)
    gx = cv2.Sobel(ref, cv2.CV_64F, 1, 0, ksize=3, scale=1.0 / 8.0)
    gy = cv2.Sobel(ref, cv2.CV_64F, 0, 1, ksize=3, scale=1.0 / 8.0)
    # optionally drop the flat pixels (background, the rod's plateau): faster, but the
    # plateau's shading helps against the edges' bias (0 keeps every band pixel, the default)
    if min_slope_fraction > 0 and keep.any():
        slope2 = gx[ys, xs] ** 2 + gy[ys, xs] ** 2
        keep &= slope2 > min_slope_fraction**2 * np.percentile(slope2[keep], 99)
    return _Band(xy=xy[keep], seg=seg[keep], t=t[keep], seg_ok=seg_ok, yx=(ys[keep] + y0, xs[keep] + x0), gx=gx,
                 gy=gy, ref=ref, origin=np.array([x0, y0], float))


def _loaded_feet(band: _Band, pix: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each band pixel's nearest segment and foot on the loaded centreline ``pix`` (R, M, 2),
    ``D`` (R M, 2) the nodes' displacement from the reference [px].

    The warp maps a loaded pixel back through the displacement of the rod point it shows:
    the loaded centreline's nearest, not the reference's. The two differ by the
    displacement's component along the rod, and the displacement changes along the rod, so
    the reference's foot misplaces the warp by about the rod's image rotation times that
    component: an error that grows with the square of the load."""
    moved = float(np.max(np.abs(D))) if D.size else 0.0
    seg, t, _ = nearest_segments(band.xy, band.seg, pix, band.seg_ok, _segment_span(pix, band.seg_ok, moved) + 2)
    return seg, t


def _segment_span(pix: np.ndarray, seg_ok: np.ndarray, reach_px: float) -> int:
    """How many segments along a rod ``reach_px`` [px] can span at most (the shortest
    selected segment's count), capped at :data:`MAX_SEGMENT_SEARCH`."""
    lengths = np.linalg.norm(np.diff(pix, axis=1), axis=-1)[seg_ok]
    shortest = max(float(lengths.min()), 0.05) if lengths.size else 1.0
    return int(min(MAX_SEGMENT_SEARCH, math.ceil(reach_px / shortest)))


def refine_force(
    obs: Observation,
    ref_obs: Observation,
    config: RobotConfig,
    params: geo.Parameters,
    x0: np.ndarray,
    ref_eq: Equilibrium,
    selection: geo.NodeSelection,
    *,
    sampling: geo.Sampling,
    extra_px: float = 3.0,
    iterations: int = 8,
    huber_sigmas: float = 3.0,
    cache: dict | None = None,
    shifts: list[np.ndarray] | None = None,
    light: bool = True,
    light_steps: int = 2,
) -> PhotometricResult | None:
    """Gauss-Newton on the pixel intensities over the free force components of ``params``.

    ``shifts``: per camera, the derivatives (3 M, 2, P) of the model's node displacements
    (loaded minus unloaded, [px]) with respect to P model parameters; the result's
    ``model_gain`` then says how the estimate follows an error of those parameters: the
    intensity residuals move by ``grad I_ref . du`` (the same warp Jacobian as the force's).
    ``light``: map the observed intensities through the light map between the reference and
    these images (module docstring); False: the same light is assumed. ``light_steps``: fit it
    at the first this many iterates (a tracked frame, started at the last estimate: 1).
    """
    q = np.asarray(ref_eq.q, float)
    key = ("photometric", sampling, config, round(extra_px, 6))
    if cache is not None and key in cache:
        mv_ref, bands = cache[key]
    else:
        mv_ref = geo.evaluate(config, geo.Parameters((0, 1, 2), np.concatenate([q, np.zeros(3)])), q, ref_obs,
                              initial=ref_eq, jacobian=False, sampling=sampling)
        if mv_ref is None:
            return None
        bands = []
        for ci, vr in enumerate(ref_obs.views):
            hw = 0.5 * config.rod_diameter * vr.camera.fx / np.maximum(mv_ref.depth[ci], 1e-3)
            bands.append(_band(vr, mv_ref.pix[ci], selection.use[ci], hw, extra_px))
        if cache is not None:
            cache[key] = (mv_ref, bands)
    if all(b is None for b in bands):
        return None
    raw = [None if b is None else v.grey[b.yx].astype(np.float64) for v, b in zip(obs.views, bands)]
    observed = list(raw)
    lbasis = [None if b is None else np.column_stack([np.ones(b.t.size), (b.xy[:, 0] - 0.5 * v.camera.width) / v.camera.width,
                                                      (b.xy[:, 1] - 0.5 * v.camera.height) / v.camera.height])
              for v, b in zip(obs.views, bands)]
    light_maps: dict[int, np.ndarray] = {}
    x = np.array(x0, float)
    n_solves = 0
    last = ref_eq
    cov = None
    rms = np.nan
    converged = False
    dD_fixed = None
    dus: dict[int, np.ndarray] = {}
    feet: dict[int, tuple] = {}  # per camera, the band's (segment, t) on the loaded rods and the nodes' D then
    for it in range(iterations + 1):
        # chord Gauss-Newton: the displacement field's Jacobian of the first iterate is kept
        mv = geo.evaluate(config, params, x, obs, initial=last, jacobian=dD_fixed is None, sampling=sampling)
        n_solves += 1
        if mv is None:
            return None
        last = mv.eq
        es, Js, cams = [], [], []
        for ci, band in enumerate(bands):
            if band is None:
                continue
            M = mv.pix[ci].shape[1]
            D = np.ascontiguousarray((mv.pix[ci] - mv_ref.pix[ci]).reshape(-1, 2))
            if dD_fixed is None:
                dus[ci] = np.ascontiguousarray(mv.dpix[ci].reshape(-1, 2, x.size))
            if ci not in feet or np.max(np.abs(D - feet[ci][2])) > FEET_REFRESH_PX:
                feet[ci] = (*_loaded_feet(band, mv.pix[ci], D), D)
            seg, t, _ = feet[ci]
            e = np.empty(band.t.size)
            Jc = np.empty((band.t.size, x.size))
            if light and it < light_steps:  # the light map, at the start and after the first step
                _residuals(band.xy, seg, t, M, D, dus[ci], band.ref, band.gx, band.gy,
                           band.origin, raw[ci], e, Jc)
                observed[ci] = _map_light(raw[ci], raw[ci] - e, lbasis[ci], huber_sigmas, light_maps, ci)
                # the Jacobian is the reference's alone: only the residual changes with the map
                e += observed[ci] - raw[ci]
            else:
                _residuals(band.xy, seg, t, M, D, dus[ci], band.ref, band.gx, band.gy,
                           band.origin, observed[ci], e, Jc)
            es.append(e)
            Js.append(Jc)
            cams.append(ci)
        dD_fixed = True
        e = np.concatenate(es)
        J = np.concatenate(Js)
        sub = e[:: max(1, e.size // 5000)]
        sigma = 1.4826 * float(np.median(np.abs(sub - np.median(sub)))) + 1e-9
        w = np.minimum(1.0, huber_sigmas * sigma / np.maximum(np.abs(e), 1e-12))
        # the normal equations per camera, summed: the split below holds the cameras' shares apart
        normal = []
        for Jc, ec, wc in zip(Js, es, np.split(w, np.cumsum([ec.size for ec in es])[:-1])):
            Jw = Jc * wc[:, None]
            normal.append((Jw.T @ Jc, Jw.T @ ec))
        H = sum(h for h, _ in normal)
        g_ = sum(g for _, g in normal)
        rms = float(np.sqrt(np.mean(e**2)))
        s2 = float(np.sum(w * e**2) / max(e.size - x.size, 1))
        try:
            Hinv = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return None
        cov = s2 * Hinv
        if it == iterations:
            # settled: the last step small against the estimate's sd, or below 0.2 mN (tenths of
            # a mN are noise)
            converged = bool(np.all(np.abs(step) < np.maximum(0.3 * np.sqrt(np.diag(cov)), SETTLED_N))) \
                if it > 0 else False
            break
        step = -Hinv @ g_
        x = x + step
        if it >= 1 and np.all(np.abs(step) < np.maximum(0.05 * np.sqrt(np.diag(cov)), 0.25 * SETTLED_N)):
            converged = True
            break
    split = camera_split(normal, s2, cams)
    gain = None
    if shifts is not None:
        # The residuals move by grad I_ref(x - u) . du per parameter, du interpolated along each
        # segment from the nodes' derivatives: J^T W S is summed per node first (bincount),
        # never forming the (pixels x parameters) matrix (a skinny product that OpenBLAS's
        # threads made take up to 1.5 s on the shared machine).
        Jw = J * w[:, None]  # the last iterate's Jacobian and weights
        B = 0.0
        start = 0
        for ci, band in enumerate(bands):
            if band is None:
                continue
            M = mv.pix[ci].shape[1]
            n_nodes = mv.pix[ci].shape[0] * M
            D = np.ascontiguousarray((mv.pix[ci] - mv_ref.pix[ci]).reshape(-1, 2))
            unit = np.zeros((n_nodes, 2, 2))
            unit[:, 0, 0] = unit[:, 1, 1] = 1.0
            e_c = np.empty(band.t.size)
            grad = np.empty((band.t.size, 2))  # grad I_ref at the warped pixels
            seg, t, _ = feet[ci]
            _residuals(band.xy, seg, t, M, D, unit, band.ref, band.gx, band.gy, band.origin, observed[ci], e_c, grad)
            Jc = Jw[start:start + band.t.size]
            start += band.t.size
            i0 = (seg // (M - 1)) * M + seg % (M - 1)
            dD = shifts[ci]  # (nodes, 2, P)
            for axis in (0, 1):
                wa = Jc * grad[:, axis:axis + 1]  # (K, n)
                A = np.stack([np.bincount(i0, wa[:, j] * (1.0 - t), minlength=n_nodes)
                              + np.bincount(i0 + 1, wa[:, j] * t, minlength=n_nodes)
                              for j in range(wa.shape[1])], axis=1)  # (nodes, n)
                B = B + A.T @ dD[:, axis, :]
        gain = Hinv @ B
    return PhotometricResult(x=x, force=params.full(x)[3:], covariance=cov, n_pixels=int(e.size), rms_dn=rms,
                             iterations=it, converged=converged, n_solves=n_solves, eq=last, model_gain=gain,
                             light_map={ci: m.tolist() for ci, m in light_maps.items()},
                             camera_split=split)


def camera_split(normal: list[tuple[np.ndarray, np.ndarray]], s2: float, cameras: list[int]) -> dict | None:
    """The estimate's two cameras held against each other, from the last Gauss-Newton iterate.

    ``normal``: per camera its share ``(H_c, g_c)`` of the normal equations. Each camera's own
    linearised estimate is ``x - H_c^-1 g_c``; under the pixel model their difference ``d``
    has covariance ``s2 (H_1^-1 + H_2^-1)``, so ``chi2 = d^T cov^-1 d`` follows a chi-square
    with n degrees of freedom when the pixels' errors are independent. Misfits correlated along
    a rod (the light's curvature, compression, a shading the reference does not share) move a
    view's estimate more than the pixel model allows; ``chi2`` says so where the residual RMS
    cannot. ``offsets`` are per camera, in the free parameters' units.

    ``scale`` = max(1, chi2 / n): the Particle Data Group's scale factor for measurements
    that disagree (Review of Particle Physics, "Introduction: averaging procedures"), the two
    cameras being the measurements; the pixel covariance times it is what the cameras
    evidence (:func:`model.estimation.geom_lm.cameras_misfit` adds it to the estimate's)."""
    if len(normal) != 2:
        return None
    offsets, covs = [], []
    for H, g in normal:
        try:
            Hi = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return None
        offsets.append(-Hi @ g)
        covs.append(s2 * Hi)
    d = offsets[0] - offsets[1]
    C = covs[0] + covs[1]
    try:
        chi2 = float(d @ np.linalg.solve(C, d))
    except np.linalg.LinAlgError:
        return None
    return {"cameras": list(cameras), "offsets": [o.tolist() for o in offsets], "difference": d.tolist(),
            "difference_sd": np.sqrt(np.diag(C)).tolist(), "chi2": chi2, "dof": int(d.size),
            "scale": max(1.0, chi2 / d.size)}


LIGHT_SAMPLE = 6000
"""Pixels per camera the light map is fitted on (:func:`_map_light`)."""


def _map_light(observed: np.ndarray, warped_ref: np.ndarray, basis: np.ndarray, huber_sigmas: float,
               maps: dict, ci: int) -> np.ndarray:
    """The observed intensities mapped back to the reference's light: the robust (Huber, two
    passes) least-squares ``observed ~ (1 + a(x)) warped_ref + b(x)``, a and b linear in the
    ``basis`` (1, x, y); ``maps[ci]`` keeps the six numbers. A map that would take a gain
    below 0.2 is not used (no light makes the images that dark)."""
    # six numbers from a sample of the band's pixels (every k-th of 36k: a light map is smooth,
    # and 6000 pixels fix it to a hundredth of a DN; the whole band cost 4 ms a camera and step)
    k = max(1, observed.size // LIGHT_SAMPLE)
    A = np.concatenate([warped_ref[::k, None] * basis[::k], basis[::k]], axis=1)
    r0 = observed[::k] - warped_ref[::k]
    w = np.ones_like(r0)
    coef = np.zeros(6)
    for _ in range(2):
        Aw = A * w[:, None]
        try:
            coef = np.linalg.solve(np.einsum("ki,kj->ij", Aw, A), np.einsum("ki,k->i", Aw, r0))
        except np.linalg.LinAlgError:
            return observed
        res = r0 - A @ coef
        sub = res[:: max(1, res.size // 2000)]  # the scale from a sample: a median of 36k costs 2 ms
        s = 1.4826 * float(np.median(np.abs(sub - np.median(sub)))) + 1e-9
        w = np.minimum(1.0, huber_sigmas * s / np.maximum(np.abs(res), 1e-12))
    gain = 1.0 + basis @ coef[:3]
    if np.min(gain) < 0.2:
        return observed
    maps[ci] = coef
    return (observed - basis @ coef[3:]) / gain
