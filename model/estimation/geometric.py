"""Geometric residuals between the model's projected rods and the observed images.

Two stages, both robust Gauss-Newton / Levenberg-Marquardt (:func:`scipy.optimize.least_squares`,
trust-region reflective, Huber loss) on the analytic Jacobian: the model's sensitivities
d(rod points)/d(q, f) chained with the cameras' d(pixel)/d(point).

- coarse (large displacements, basin of tens of pixels): the distance transform of the
  observed thin-structure mask (1/4 resolution) sampled bilinearly at the model's projected
  centreline nodes, plus the reverse term: the distance of observed rod pixels to the
  model's projected centrelines.
- fine (sub-pixel): at each visible node, the observed rod's two edges are located along
  the model's image normal in the grey image (gradient extrema, parabolic sub-sample
  refinement) and the residual is the offset of the model node from the edges' midpoint:
  the distance from the node to the observed centreline, sub-pixel and insensitive to the
  rods' uneven shading (a specular stripe moves an intensity centroid, not the edges).

Node selection excludes nodes outside the image, hidden (occlusion by rods, arms, sphere,
base), near an arm or the sphere, or near another rod's projection (crossings), where the
edge search would see a second structure.

Force estimation can be *tared*: the fine residuals of a reference fit (the same robot
unloaded, same joints) are subtracted node by node, so the model's static mismatch with
the real robot (lengths, attachments, camera extrinsics: pixels) cancels and only the
load's deflection (tenths of a pixel) is fitted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ..mechanics.config import RobotConfig
from ..mechanics.geometry import arm_geometry
from ..imaging.render import hermite_upsample, project_centrelines, scene_from_equilibrium
from ..mechanics.sensitivity import sensitivities
from ..mechanics.solver import Equilibrium, solve
from ._image_kernels import profile_samples, segment_clearance
from .observe import Observation, View, sample_bilinear
from .profiles import fit_rod_profiles

ARM_RADIUS = 0.004
"""Radius of the arm bars used to exclude nodes near them [m] (render.Scene default)."""
PROFILE_STEP = 0.5
"""Sample spacing along the normal profiles [px]."""
EDGE_HALF = 2.0
"""Half window of the edge centroid [px]."""
START_MARGIN = 1e-4
"""Each least-squares stage starts at least this far inside the joint box [rad]: trust-region
reflective scales its steps by the distance to the bounds (Coleman-Li), so a start on a
bound (the standstill q = 0) froze the coarse stage there after two evaluations."""


@dataclass(frozen=True)
class Sampling:
    """Where the rods are measured: ``subdivide`` residual nodes per solver interval
    (Hermite interpolation of the centreline, linear interpolation of its sensitivities),
    each node's profile averaged over ``strip`` offsets along the rod's tangent [px]."""

    subdivide: int = 3
    strip: tuple[float, ...] = (-1.0, 0.0, 1.0)


JOINT_SAMPLING = Sampling(3, (-1.0, 0.0, 1.0))
"""Joints: nodes 2 mm apart, 3-pixel strips (the errors are the model's, not the noise)."""
FORCE_SAMPLING = Sampling(6, (-2.0, -1.0, 0.0, 1.0, 2.0))
"""Force: nodes 1 mm apart, 5-pixel strips, about half of the rods' pixels (noise-limited)."""


class Stopped(Exception):
    """Raised inside an optimisation when ``should_stop()`` turns true."""


@dataclass(frozen=True)
class Parameters:
    """Which of the six parameters (q1, q2, q3 [rad], fx, fy, fz [N]) are free."""

    free: tuple[int, ...]
    base: np.ndarray  # (6,) values of the fixed ones

    def full(self, x: np.ndarray) -> np.ndarray:
        v = np.array(self.base, dtype=float)
        v[list(self.free)] = x
        return v

    def initial(self) -> np.ndarray:
        return np.asarray(self.base, dtype=float)[list(self.free)]

    def bounds(self, config: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
        """Joint box for the joints, unbounded forces."""
        lo = np.array([config.joint_min if i < 3 else -np.inf for i in self.free])
        hi = np.array([config.joint_max if i < 3 else np.inf for i in self.free])
        return lo, hi

    @property
    def scale(self) -> np.ndarray:
        """Typical magnitude per free parameter (trust-region scaling): 0.01 rad, 0.05 N."""
        return np.array([0.01 if i < 3 else 0.05 for i in self.free])


@dataclass(eq=False)
class ModelView:
    """The model evaluated at one parameter vector, projected into every camera.

    ``dpix`` is formed when first read (the rods' sensitivities, 0.7 ms an evaluation): a
    least-squares step that is rejected, or a look at where the model is, needs none."""

    eq: Equilibrium
    sampling: Sampling
    points: np.ndarray  # (3, M, 3) residual nodes [m]
    pix: list[np.ndarray]  # per camera (3, M, 2)
    depth: list[np.ndarray]  # per camera (3, M)
    dpix_of: Callable[[], list[np.ndarray]] | None = field(default=None, repr=False)
    """Makes ``dpix``; None: this view has no Jacobian."""
    _dpix: list[np.ndarray] | None = field(default=None, repr=False)

    @property
    def dpix(self) -> list[np.ndarray] | None:
        """Per camera (3, M, 2, n_free): d pixel / d free parameters (None: not evaluated with one)."""
        if self._dpix is None and self.dpix_of is not None:
            self._dpix, self.dpix_of = self.dpix_of(), None
        return self._dpix


def evaluate(config: RobotConfig, params: Parameters, x: np.ndarray, obs: Observation, *,
             initial: Equilibrium | None, jacobian: bool, sampling: Sampling = JOINT_SAMPLING) -> ModelView | None:
    """Solve the model at ``x`` and project it; None if the solve does not converge.
    ``jacobian``: the view's ``dpix`` can be read (formed when it first is)."""
    v = params.full(x)
    q = v[:3]
    if np.any(q < config.joint_min - 0.05) or np.any(q > config.joint_max + 0.05):
        return None
    eq = solve(config, np.clip(q, config.joint_min, config.joint_max), v[3:], initial=initial)
    if not eq.converged:
        return None
    k = sampling.subdivide
    P = _upsample_points(eq, k)
    pix, jac, depth = [], [], []
    for view in obs.views:
        p, J = view.camera.project_with_jacobian(P)
        pix.append(p)
        jac.append(J)
        depth.append(view.camera.depth(P))

    def dpix_of() -> list[np.ndarray]:
        s = sensitivities(eq)
        full = np.concatenate([s.drods_dq, s.drods_dforce], axis=-1)  # (3, N+1, 3, 6)
        dP = _upsample_linear(full[..., list(params.free)], k)
        return [np.einsum("rmij,rmjk->rmik", J, dP) for J in jac]

    return ModelView(eq=eq, sampling=sampling, points=P, pix=pix, depth=depth,
                     dpix_of=dpix_of if jacobian else None)


def _upsample_points(eq: Equilibrium, k: int) -> np.ndarray:
    if k <= 1:
        return np.asarray(eq.rod_points)
    return hermite_upsample(np.asarray(eq.rod_points), np.asarray(eq.rod_frames)[..., :, 2],
                            np.asarray(eq.arc_length), k)


def _upsample_linear(a: np.ndarray, k: int) -> np.ndarray:
    """Linear interpolation along axis 1 (nodes), k points per interval."""
    if k <= 1:
        return a
    u = np.arange(k) / k
    shape = (1, 1, k) + (1,) * (a.ndim - 2)
    u = u.reshape(shape)
    seg = (1 - u) * a[:, :-1, None] + u * a[:, 1:, None]
    out = seg.reshape((a.shape[0], -1) + a.shape[2:])
    return np.concatenate([out, a[:, -1:]], axis=1)


def _normals(pix: np.ndarray) -> np.ndarray:
    """Unit image normals (3, M, 2) of projected centrelines (3, M, 2)."""
    t = np.gradient(pix, axis=1)
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


# --- node selection ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class NodeSelection:
    """Per camera, the nodes (3, M) bool used by the fine stage, and why others are not."""

    use: tuple[np.ndarray, ...]
    counts: dict = field(default_factory=dict)


def select_nodes(mv: ModelView, obs: Observation, *, window: float, skip_ends: int = 1) -> NodeSelection:
    """Nodes whose edge search sees only their own rod (see the module docstring)."""
    eq = mv.eq
    scene = scene_from_equilibrium(eq, subdivide=1)  # occlusion on the solver's nodes, spread below
    k = mv.sampling.subdivide
    A, B = arm_geometry(eq.config, eq.q)
    uses, counts = [], {}
    for ci, view in enumerate(obs.views):
        cam = view.camera
        pix = mv.pix[ci]
        R, M = pix.shape[:2]
        cp = project_centrelines(cam, scene)
        vis = cp.visible
        # a residual node is visible when both solver nodes of its interval are
        both = np.concatenate([vis[:, :-1] & vis[:, 1:], vis[:, -1:]], axis=1)
        use = np.repeat(both, k, axis=1)[:, :M] if k > 1 else vis.copy()
        use[:, -1] = vis[:, -1]
        use[:, :skip_ends * mv.sampling.subdivide] = False
        use[:, M - skip_ends * mv.sampling.subdivide:] = False
        hw = 0.5 * eq.config.rod_diameter * cam.fx / np.maximum(mv.depth[ci], 1e-3)
        margin = window + 3.0
        inside = ((pix[..., 0] > margin) & (pix[..., 0] < cam.width - 1 - margin)
                  & (pix[..., 1] > margin) & (pix[..., 1] < cam.height - 1 - margin))
        use &= inside
        flat = pix.reshape(-1, 2)
        # arms
        pa, pb = cam.project(A), cam.project(B)
        arm_r = ARM_RADIUS * cam.fx / np.maximum(cam.depth(0.5 * (A + B)), 1e-3)
        near_arm = segment_clearance(flat, pa, pb, arm_r).reshape(R, M) < window + 2.0
        # sphere
        c = cam.project(np.asarray(eq.platform_position)[None])[0]
        sph_r = eq.config.platform_radius * cam.fx / max(float(cam.depth(np.asarray(eq.platform_position))), 1e-3)
        near_sphere = (np.linalg.norm(pix - c, axis=-1) - sph_r) < window + 2.0
        # other rods
        near_rod = np.zeros((R, M), bool)
        for r in range(R):
            others = [o for o in range(R) if o != r]
            a = np.concatenate([pix[o, :-1] for o in others])
            b = np.concatenate([pix[o, 1:] for o in others])
            hwo = np.concatenate([hw[o, :-1] for o in others])
            near_rod[r] = segment_clearance(pix[r], a, b, hwo) < window + hw[r] + 3.0
        counts[cam.name] = {
            "visible": int(use.sum()), "near_arm": int((near_arm & use).sum()),
            "near_sphere": int((near_sphere & use).sum()), "near_other_rod": int((near_rod & use).sum()),
        }
        use &= ~near_arm & ~near_sphere & ~near_rod
        counts[cam.name]["used"] = int(use.sum())
        uses.append(use)
    return NodeSelection(tuple(uses), counts)


# --- the sub-pixel edge search ----------------------------------------------------------------


def edge_offsets(view: View, pix: np.ndarray, normals: np.ndarray, half_width: np.ndarray,
                 window: float, strip: tuple[float, ...] = (0.0,), *,
                 precise: bool = True, sigma: float | None = None,
                 free_sigma: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observed rod centre along each node's normal.

    ``pix`` (K, 2), ``normals`` (K, 2), ``half_width`` (K,) model half widths [px].
    ``precise``: the rod's image fitted across the profile (:mod:`.profiles`: a cylinder's
    shading, blur and a background ramp; free of the shading's bias, 20 to 40 us a node);
    else the midpoint of the two edges' gradient centroids (a few us a node, biased towards
    the lit side by 0.1 to 0.3 px: good enough to converge on, not to measure with).
    ``sigma``: the blur the precise fit holds (None: the median of free fits on a few of the
    profiles; :func:`blur_sigmas` measures it once per fit); ``free_sigma``: fitted per profile.
    Returns (offset (K,) [px] of the observed centre from the node along the normal,
    width (K,) [px] of the rod, ok (K,) bool).
    """
    K = pix.shape[0]
    if K == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, bool)
    h = PROFILE_STEP
    n_s = int(math.ceil(window / h))
    s = np.arange(-n_s, n_s + 1) * h  # (S,)
    g = profile_samples(view.grey, pix, normals, s, strip)
    # the local background: the profile's darker end (a lab's backdrop is not one level)
    q = max(2, int(round(2.0 / h)))
    base = np.minimum(g[:, :q].mean(axis=1), g[:, -q:].mean(axis=1))
    g = g - base[:, None]  # (K, S)
    # rough centre: best box of the rod's width near the model (within a half width and 3 px)
    wbox = np.maximum(np.rint(2.0 * half_width / h).astype(int), 2)
    cs = np.concatenate([np.zeros((K, 1)), np.cumsum(g, axis=1)], axis=1)
    idx = np.arange(g.shape[1])
    lo = np.clip(idx[None, :] - wbox[:, None] // 2, 0, g.shape[1])
    hi = np.clip(lo + wbox[:, None], 0, g.shape[1])
    box = (np.take_along_axis(cs, hi, 1) - np.take_along_axis(cs, lo, 1)) / np.maximum(hi - lo, 1)
    near = np.abs(s)[None, :] <= (half_width + 3.0)[:, None]
    c0 = np.argmax(np.where(near, box, -np.inf), axis=1)
    noise = view.noise / math.sqrt(len(strip))
    if precise:
        # the window about the model's node, not the rough centre: a window that jumps with the
        # rough centre by a sample moved the fitted centre by hundredths of a pixel
        fit = fit_rod_profiles(g, s, s[c0], 2.0 * half_width, noise, reach=4.0 + np.abs(s[c0]),
                               window_centre=np.zeros(K), sigma0=sigma, free_sigma=free_sigma)
        ok = fit.ok & (fit.width > 0.5 * 2 * half_width) & (fit.width < 1.6 * 2 * half_width + 2.0)
        # the whole rod inside the profile (both edges and a blur's reach beyond them)
        ok &= (np.abs(fit.centre) + 0.5 * fit.width + 2.0 * fit.sigma) < s[-1]
        return fit.centre, fit.width, ok
    bright = box[np.arange(K), c0] > 6.0 * noise
    d = np.zeros_like(g)
    d[:, 1:-1] = (g[:, 2:] - g[:, :-2]) / (2 * h)
    reach = np.rint((half_width + 3.0) / h).astype(int)
    left_win = (idx[None, :] >= (c0 - reach)[:, None]) & (idx[None, :] <= c0[:, None])
    right_win = (idx[None, :] >= c0[:, None]) & (idx[None, :] <= (c0 + reach)[:, None])
    iL = np.argmax(np.where(left_win, d, -np.inf), axis=1)
    iR = np.argmin(np.where(right_win, d, np.inf), axis=1)
    rows = np.arange(K)
    # sub-pixel edge: centroid of the gradient magnitude in a window of +-EDGE_HALF px,
    # re-centred on the centroid itself (twice, with fractional end weights): the window then
    # sits symmetrically on the edge wherever the samples fall (no "window pull")
    m = int(math.ceil(EDGE_HALF / h)) + 2
    offs = np.arange(-m, m + 1)
    n_samples = g.shape[1]

    def centroid(i, sign):
        j = np.clip(i[:, None] + offs[None, :], 0, n_samples - 1)
        val = np.maximum(sign * d[rows[:, None], j], 0.0)
        c = i.astype(float)
        for _ in range(3):
            wgt = np.clip(EDGE_HALF / h + 0.5 - np.abs(j - c[:, None]), 0.0, 1.0) * val
            c = (wgt * j).sum(axis=1) / np.maximum(wgt.sum(axis=1), 1e-12)
        return c * h - n_s * h, sign * d[rows, i]

    sL, gL = centroid(iL, 1.0)
    sR, gR = centroid(iR, -1.0)
    width = sR - sL
    grad_min = 4.0 * view.noise / h
    ok = (
        bright
        & (gL > grad_min) & (gR > grad_min)
        & (width > 0.5 * 2 * half_width) & (width < 1.6 * 2 * half_width + 2.0)
        & (iL > 1) & (iR < g.shape[1] - 2)
    )
    return 0.5 * (sL + sR), width, ok


# --- residuals ---------------------------------------------------------------------------------


@dataclass(eq=False)
class FineResiduals:
    """Fine-stage residuals of one model evaluation, in a fixed layout (cameras x rods x nodes)."""

    r: np.ndarray  # (N,) [px]  r = n . (p_model - o_observed)
    ok: np.ndarray  # (N,) bool
    J: np.ndarray | None  # (N, n_free)
    width: np.ndarray  # (N,) observed width [px]
    sigmas: tuple = ()  # per camera, the blur the precise measurement held [px] (None: not measured)


PRECISE_REANCHOR_PX = 0.15
"""A precise measurement is made again at the solution until the model moved less than this [px]."""
TRACKED_REANCHOR_PX = 0.15
"""The same for a tracked frame. Each precise measurement is a fresh draw of the pixels' noise,
so a looser rule is faster but makes a tracked result lean more on where its frame started:
0.3 px took a static robot's tracked frame from 112 to 72 ms (quiet, in process) with the same
estimates to 0.02 sd, but a recording that starts inside a tracking run (its offline tracker
has not seen the run's earlier frames) was then re-estimated 0.17 sd from the live estimates,
against 0.08 sd at 0.15 px and the 0.1 sd a recording must hold (``trirod bench recording``,
tests/app/dashboard/test_recordings.py). Kept equal to the single estimate's."""
PRECISE_EVERY = 3
"""In a precise measurement, one node in this many has its profile fitted; the others take
the cheap edges' offsets corrected by the fitted nodes' (the edges' bias is the shading's: it
changes slowly along a rod, a tenth of a pixel over its length)."""


def _precise_offsets(view: View, pix: np.ndarray, nrm: np.ndarray, hw: np.ndarray, use: np.ndarray,
                     window: float, strip: tuple[float, ...], sigma: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (R, M) of the rods' observed centres at the used nodes: the profile fit at every
    :data:`PRECISE_EVERY`-th used node of each rod, the cheap edges elsewhere, corrected by the
    difference of the two interpolated along the rod from its fitted nodes."""
    R, M = use.shape
    flat = use.ravel()
    o_c, w_c, k_c = edge_offsets(view, pix.reshape(-1, 2)[flat], nrm.reshape(-1, 2)[flat], hw.ravel()[flat], window,
                                 strip, precise=False)
    off = np.zeros(R * M)
    wid = np.zeros(R * M)
    ok = np.zeros(R * M, bool)
    off[flat], wid[flat], ok[flat] = o_c, w_c, k_c
    off, wid, ok = off.reshape(R, M), wid.reshape(R, M), ok.reshape(R, M)
    pick = np.zeros((R, M), bool)
    for r in range(R):
        nodes = np.flatnonzero(use[r])
        pick[r, nodes[::PRECISE_EVERY]] = True
        if nodes.size:
            pick[r, nodes[-1]] = True
    pf = pick.ravel()
    if not pf.any():
        return off, wid, ok
    o_p, w_p, k_p = edge_offsets(view, pix.reshape(-1, 2)[pf], nrm.reshape(-1, 2)[pf], hw.ravel()[pf], window,
                                 strip, precise=True, sigma=sigma)
    prec = np.full(R * M, np.nan)
    prec[pf] = np.where(k_p, o_p, np.nan)
    prec = prec.reshape(R, M)
    wp = np.full(R * M, np.nan)
    wp[pf] = w_p
    wp = wp.reshape(R, M)
    fallback = None
    both = np.isfinite(prec) & ok
    if both.any():
        fallback = float(np.median((prec - off)[both]))
    for r in range(R):
        good = np.flatnonzero(np.isfinite(prec[r]) & ok[r])
        if good.size >= 2:
            corr = np.interp(np.arange(M), good, (prec[r] - off[r])[good])
        elif good.size == 1:
            corr = np.full(M, (prec[r] - off[r])[good[0]])
        elif fallback is not None:
            corr = np.full(M, fallback)
        else:
            corr = np.zeros(M)
        off[r] = off[r] + corr
        # the fitted nodes keep their own fit, and the width it found
        fitted = np.isfinite(prec[r])
        off[r, fitted] = prec[r, fitted]
        wid[r, fitted] = wp[r, fitted]
        ok[r] |= fitted
    return off, wid, ok & use


BLUR_NODES = 64
"""Nodes per camera on which :func:`blur_sigmas` fits the blur."""


def blur_sigmas(mv: ModelView, obs: Observation, sel: NodeSelection, *, window: float) -> tuple:
    """Per camera, the optics' blur sigma [px]: the median of the blur fitted freely across the
    rod at :data:`BLUR_NODES` of the used nodes (the model converged on the cheap edges, so the
    profiles are across the rods). One number per camera and fit, held by every precise
    measurement of it and of a force tared on it: fitted anew each time the model moved, it
    made a shaded rod's centre jitter by a few hundredths of a pixel. None: too few fits."""
    out = []
    for ci, view in enumerate(obs.views):
        pix = mv.pix[ci].reshape(-1, 2)
        use = np.flatnonzero(sel.use[ci].ravel())
        if use.size < 8:
            out.append(None)
            continue
        pick = use[np.linspace(0, use.size - 1, min(use.size, BLUR_NODES)).astype(np.int64)]
        nrm = _normals(mv.pix[ci]).reshape(-1, 2)
        hw = (0.5 * mv.eq.config.rod_diameter * view.camera.fx / np.maximum(mv.depth[ci], 1e-3)).ravel()
        _, _, ok, sig = _profile_blur(view, pix[pick], nrm[pick], hw[pick], window, mv.sampling.strip)
        good = ok & (sig > 0.26) & (sig < 3.9)
        out.append(float(np.median(sig[good])) if good.sum() >= 8 else None)
    return tuple(out)


def _profile_blur(view, pix, nrm, hw, window, strip):
    from .profiles import fit_rod_profiles as _fit  # (the same fit, the blur free)

    h = PROFILE_STEP
    n_s = int(math.ceil(window / h))
    s = np.arange(-n_s, n_s + 1) * h
    g = profile_samples(view.grey, pix, nrm, s, strip)
    q = max(2, int(round(2.0 / h)))
    g = g - np.minimum(g[:, :q].mean(axis=1), g[:, -q:].mean(axis=1))[:, None]
    fit = _fit(g, s, np.zeros(len(pix)), 2.0 * hw, view.noise / math.sqrt(len(strip)), reach=4.0, free_sigma=True)
    return fit.centre, fit.width, fit.ok, fit.sigma


def fine_residuals(mv: ModelView, obs: Observation, sel: NodeSelection, *, window: float,
                   precise: bool = True, sigmas=None) -> FineResiduals:
    """The fine stage's residuals at the model view ``mv`` (``precise``: see :func:`edge_offsets`
    and :func:`_precise_offsets`; else the cheap edges alone). ``sigmas``: per camera, the blur
    the precise fits hold (:func:`blur_sigmas`; a tared measurement takes its reference's)."""
    rs, oks, Js, ws, used = [], [], [], [], []
    for ci, view in enumerate(obs.views):
        sigma = sigmas[ci] if sigmas is not None else None
        used.append(sigma)
        pix = mv.pix[ci]
        nrm = _normals(pix)
        hw = 0.5 * mv.eq.config.rod_diameter * view.camera.fx / np.maximum(mv.depth[ci], 1e-3)
        use2 = sel.use[ci]
        use = use2.ravel()
        if precise and use.any():
            o, w_, k = _precise_offsets(view, pix, nrm, hw, use2, window, mv.sampling.strip, sigma)
            off, wid, ok = o.ravel(), w_.ravel(), k.ravel()
        else:
            off = np.zeros(use.size)
            wid = np.zeros(use.size)
            ok = np.zeros(use.size, bool)
            if use.any():
                o, w_, k = edge_offsets(view, pix.reshape(-1, 2)[use], nrm.reshape(-1, 2)[use], hw.ravel()[use],
                                        window, mv.sampling.strip, precise=False)
                off[use], wid[use], ok[use] = o, w_, k
        rs.append(-off)
        oks.append(ok)
        ws.append(wid)
        if mv.dpix is not None:
            J = np.einsum("rmi,rmik->rmk", nrm, mv.dpix[ci]).reshape(use.size, -1)
            Js.append(J)
    return FineResiduals(r=np.concatenate(rs), ok=np.concatenate(oks),
                         J=np.concatenate(Js) if Js else None, width=np.concatenate(ws), sigmas=tuple(used))


def _nearest_on_polylines(x: np.ndarray, pix: np.ndarray):
    """Closest points on the polylines pix (R, M, 2) to points x (K, 2): global segment index
    (r * (M - 1) + m), parameter, distance and closest point."""
    R, M = pix.shape[:2]
    flat = pix.reshape(-1, 2)
    _, node = cKDTree(flat).query(x)
    r, m = np.divmod(node, M)
    best = None
    for mm in (np.clip(m - 1, 0, M - 2), np.clip(m, 0, M - 2)):
        a = pix[r, mm]
        b = pix[r, mm + 1]
        d = b - a
        ll = np.maximum(np.sum(d * d, -1), 1e-12)
        t = np.clip(np.sum((x - a) * d, -1) / ll, 0.0, 1.0)
        c = a + t[:, None] * d
        e = x - c
        dist = np.sqrt(np.sum(e * e, -1))
        if best is None:
            best = [r * (M - 1) + mm, t, dist, c]
        else:
            better = dist < best[2]
            best[0] = np.where(better, r * (M - 1) + mm, best[0])
            best[1] = np.where(better, t, best[1])
            best[2] = np.where(better, dist, best[2])
            best[3] = np.where(better[:, None], c, best[3])
    return tuple(best)


def _coarse_nodes(mv: ModelView, ci: int, view: View) -> tuple[np.ndarray, np.ndarray]:
    """Camera ``ci``'s model nodes (R M, 2) [px] and which of them the coarse terms count:
    inside the image and away from the base clamps (at the arms)."""
    pix = mv.pix[ci]
    R, M = pix.shape[:2]
    flat = pix.reshape(-1, 2)
    cam = view.camera
    inside = ((flat[:, 0] > 0) & (flat[:, 0] < cam.width - 1) & (flat[:, 1] > 0) & (flat[:, 1] < cam.height - 1))
    inside[np.arange(R * M) % M < mv.sampling.subdivide] = False  # base clamp: at the arm
    return flat, inside


def coarse_residuals(mv: ModelView, obs: Observation, *, reverse_weight: float = 0.5,
                     cap: float = 300.0, reverse: bool = True, forward: bool = True,
                     jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Forward (observed DT at model nodes) and reverse (observed rod pixels to the model's
    centrelines) terms [px], per camera in that order, with their Jacobian when ``jacobian``
    and the model view has one; ``forward``/``reverse`` False leave a term out."""
    rs, Js = [], []
    dpix = mv.dpix if jacobian else None
    for ci, view in enumerate(obs.views):
        pix = mv.pix[ci]
        R, M = pix.shape[:2]
        flat, inside = _coarse_nodes(mv, ci, view)
        if forward:
            dt = np.minimum(sample_bilinear(view.coarse_dt, flat, view.coarse), cap)
            rs.append(np.where(inside, dt, 0.0))
            if dpix is not None:
                gx = sample_bilinear(view.coarse_dt_grad[0], flat, view.coarse)
                gy = sample_bilinear(view.coarse_dt_grad[1], flat, view.coarse)
                g = np.stack([gx, gy], -1) * (inside & (dt < cap))[:, None]
                Js.append(np.einsum("ki,kij->kj", g, dpix[ci].reshape(R * M, 2, -1)))
        if not reverse:
            continue
        # reverse term: nearest model node (k-d tree), then the closer of its two segments
        x = view.rod_pixels
        j, tt, dmin, c = _nearest_on_polylines(x, pix)
        rs.append(reverse_weight * np.minimum(dmin, cap))
        if dpix is not None:
            seg_r, seg_m = np.divmod(j, M - 1)
            dpa = dpix[ci][seg_r, seg_m]
            dpb = dpix[ci][seg_r, seg_m + 1]
            u = (c - x) / np.maximum(dmin, 1e-9)[:, None]
            u *= (dmin < cap)[:, None]
            dc = (1 - tt)[:, None, None] * dpa + tt[:, None, None] * dpb
            Js.append(reverse_weight * np.einsum("ki,kij->kj", u, dc))
    return np.concatenate(rs), (np.concatenate(Js) if Js else None)


def on_rods_fraction(mv: ModelView, obs: Observation) -> float:
    """The fraction of the model's nodes within :data:`.observe.NEAR_RODS_PX` of the observed
    rods (nodes outside an image, and those at the base clamps, count as on them)."""
    near, total = 0, 0
    for ci, view in enumerate(obs.views):
        pix = mv.pix[ci]
        R, M = pix.shape[:2]
        flat, inside = _coarse_nodes(mv, ci, view)
        mask = view.near_rods
        h, w = mask.shape
        c = np.rint((flat[inside] + 0.5) / view.coarse - 0.5).astype(np.int64)
        on = mask[np.clip(c[:, 1], 0, h - 1), np.clip(c[:, 0], 0, w - 1)] > 0
        near += int(on.sum()) + int((~inside).sum())
        total += R * M
    return near / max(total, 1)


# --- the optimiser ----------------------------------------------------------------------------


@dataclass
class FitResult:
    """Outcome of :func:`fit`."""

    x: np.ndarray
    eq: Equilibrium | None
    success: bool
    message: str
    n_solves: int
    covariance: np.ndarray | None
    rms_px: float
    inlier_fraction: float
    n_used: int
    coverage: float
    residuals: FineResiduals | None
    selection: NodeSelection | None
    inflation: float
    stages: list = field(default_factory=list)
    covariance_noise: np.ndarray | None = None
    covariance_pixel: np.ndarray | None = None
    """The pixel noise's alone (:func:`pixel_noise_covariance`), without the misfit."""
    """The Gauss-Newton covariance alone (the pixel noise, AR(1) along the rods); ``covariance``
    is the cluster-robust one of an absolute fit when that is larger (it then holds the model's
    misfit too, which :mod:`.uncertainty` models on its own)."""


class _Evaluator:
    """Caches model views by parameter vector (least_squares calls fun, then jac, at one x)."""

    def __init__(self, config, params, obs, initial, should_stop, sampling):
        self.config, self.params, self.obs = config, params, obs
        self.sampling = sampling
        self.last_eq = initial
        self.cache: dict[bytes, ModelView | None] = {}
        self.n_solves = 0
        self.should_stop = should_stop
        self._last_key = None
        self._last_x = None
        self.prev_x = None

    def view(self, x: np.ndarray) -> ModelView | None:
        key = np.asarray(x, float).tobytes()
        if self._last_key != key:
            self.prev_x, self._last_key = self._last_x, key
            self._last_x = np.array(x, float)
        if key not in self.cache:
            if self.should_stop is not None and self.should_stop():
                raise Stopped()
            if len(self.cache) > 8:
                self.cache.clear()
            self.n_solves += 1
            mv = evaluate(self.config, self.params, x, self.obs, initial=self.last_eq, jacobian=True,
                          sampling=self.sampling)
            if mv is not None:
                self.last_eq = mv.eq
            self.cache[key] = mv
        return self.cache[key]


def _ar1_inflation(r: np.ndarray, ok: np.ndarray, layout: tuple[int, int, int]) -> float:
    """Variance inflation (1 + rho) / (1 - rho) for residuals correlated along each rod."""
    C, R, M = layout
    rr = r.reshape(C, R, M)
    kk = ok.reshape(C, R, M)
    num = den = 0.0
    for c in range(C):
        for i in range(R):
            v = rr[c, i][kk[c, i]]
            if v.size < 3:
                continue
            v = v - v.mean()
            num += float(np.sum(v[1:] * v[:-1]))
            den += float(np.sum(v * v))
    if den <= 0:
        return 1.0
    rho = float(np.clip(num / den, 0.0, 0.9))
    return (1 + rho) / (1 - rho)


def fit(
    config: RobotConfig,
    obs: Observation,
    params: Parameters,
    *,
    initial: Equilibrium | None = None,
    coarse: bool | None = None,
    window: float | None = None,
    reference: FineResiduals | None = None,
    selection: NodeSelection | None = None,
    sampling: Sampling = JOINT_SAMPLING,
    huber_px: float = 1.5,
    max_nfev: int = 30,
    max_outer: int = 4,
    reanchor_px: float = 0.3,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[str, float], None] | None = None,
    blur: tuple | None = None,
    precise_first: bool = False,
    precise_reanchor_px: float = PRECISE_REANCHOR_PX,
) -> FitResult:
    """Robust least squares of the geometric residuals over the free parameters.

    ``coarse`` None: run the coarse stage when the start is more than ~6 px off.
    ``reference``: tare residuals to subtract node by node (same layout; force estimation).
    ``blur``: per camera, the blur the precise measurement holds (None: :func:`blur_sigmas`);
    ``precise_first``: measure precisely from the first anchor (a start already close);
    ``precise_reanchor_px``: the model's motion that makes a precise measurement again.
    """
    ev = _Evaluator(config, params, obs, initial, should_stop, sampling)
    lo, hi = params.bounds(config)
    x = np.clip(params.initial(), lo + START_MARGIN, hi - START_MARGIN)
    stages = []
    mv0 = ev.view(x)
    if mv0 is None:
        return FitResult(x, None, False, "the model has no equilibrium at the initial guess", ev.n_solves,
                         None, math.inf, 0.0, 0, 0.0, None, None, 1.0)
    hw_px = 0.5 * config.rod_diameter * obs.views[0].camera.fx / float(np.median(mv0.depth[0]))
    win = window if window is not None else hw_px + 7.0
    if coarse is None:
        # the coarse stage unless most nodes start on the observed rods (the mask is a rod's
        # core: gaps where it breaks, at the arms, the sphere, crossings, do not count unless
        # they are the majority)
        coarse = on_rods_fraction(mv0, obs) < 0.5
    if coarse:
        t0 = time.perf_counter()

        def fun_c(x):
            mv = ev.view(x)
            if mv is None:
                return np.full(n_c, 1e3)
            return coarse_residuals(mv, obs, jacobian=False)[0]

        def jac_c(x):
            mv = ev.view(x)
            if mv is None:
                return np.zeros((n_c, x.size))
            return coarse_residuals(mv, obs)[1]

        n_c = coarse_residuals(mv0, obs, jacobian=False)[0].size
        res = least_squares(fun_c, x, jac_c, method="trf", loss="soft_l1", f_scale=8.0, bounds=(lo, hi),
                            x_scale=params.scale, max_nfev=40, xtol=1e-6, ftol=1e-6)
        x = res.x
        stages.append({"stage": "coarse", "nfev": int(res.nfev), "time_s": time.perf_counter() - t0,
                       "cost": float(res.cost)})
        if progress is not None:
            progress("coarse", 0.4)
    mv = ev.view(x)
    if mv is None:
        return FitResult(x, None, False, "the model has no equilibrium after the coarse stage", ev.n_solves,
                         None, math.inf, 0.0, 0, 0.0, None, None, 1.0, stages)
    sel = selection if selection is not None else select_nodes(mv, obs, window=win)
    # Fine stage on anchored measurement lines: the observed rod centre is located once
    # along each node's normal at the anchor state; the residual n_a . (p(x) - o) is then a
    # smooth (nearly linear) function of the parameters. Re-anchor when the model moved.
    t0 = time.perf_counter()
    anchor = mv
    res = None
    total_nfev = 0
    converged = False
    # converge on the cheap edges (their shading bias is a tenth of a pixel), then measure once
    # more with the rod's profile fitted (:func:`edge_offsets`) and solve from there. A tared
    # fit measures once with the cheap edges, as its reference was measured: the edges' bias
    # is the shading's, the same in both images, and cancels in the tare
    absolute = reference is None
    precise = absolute and precise_first
    sigmas = blur if blur is not None and all(b is not None for b in blur) else None
    n_outer = 1 if reference is not None else max_outer + 1
    for outer in range(n_outer):
        precise = absolute and (precise or outer == n_outer - 1)
        if precise and sigmas is None:
            sigmas = blur_sigmas(anchor, obs, sel, window=win)
        meas = fine_residuals(anchor, obs, sel, window=win, precise=precise, sigmas=sigmas)
        ok = meas.ok.copy()
        off = -meas.r  # observed centre offset along the anchor normal [px]
        if reference is not None:
            ok &= reference.ok
            off = off - np.where(ok, -reference.r, 0.0)
        if int(ok.sum()) < x.size + 2:
            return FitResult(x, anchor.eq, False, "too few rod nodes found in the images for the fine fit",
                             ev.n_solves, None, math.inf, 0.0, 0, 0.0, None, sel, 1.0, stages)
        normals = [_normals(p) for p in anchor.pix]
        pix_a = anchor.pix
        n_f = ok.size

        def lines(x, jac=False, normals=normals, pix_a=pix_a, ok=ok, off=off):
            mv = ev.view(x)
            if mv is None:
                return np.full(n_f, 50.0) if not jac else np.zeros((n_f, x.size))
            if jac:
                J = np.concatenate([np.einsum("rmi,rmik->rmk", nr, dp).reshape(-1, x.size)
                                    for nr, dp in zip(normals, mv.dpix)])
                return J * ok[:, None]
            d = np.concatenate([np.sum(nr * (p - pa), axis=-1).ravel()
                                for nr, p, pa in zip(normals, mv.pix, pix_a)])
            return np.where(ok, d - off, 0.0)

        x = np.clip(x, lo + START_MARGIN, hi - START_MARGIN)
        res = least_squares(lambda x: lines(x), x, lambda x: lines(x, True), method="trf", loss="huber",
                            f_scale=huber_px, bounds=(lo, hi), x_scale=params.scale, max_nfev=max_nfev,
                            xtol=1e-6, ftol=1e-8, gtol=1e-10)
        total_nfev += int(res.nfev)
        x = res.x
        new = ev.view(x)
        if new is None:
            break
        moved = max(float(np.max(np.abs(np.sum(nr * (p - pa), axis=-1))[sel.use[ci]], initial=0.0))
                    for ci, (nr, p, pa) in enumerate(zip(normals, new.pix, pix_a)))
        converged = res.status > 0
        anchor = new
        # the precise measurement's lines are re-anchored until the model sits on them to a
        # tenth of a pixel: the result is then the same from any start (its profile fits move
        # by hundredths of a pixel with where they were made)
        if moved < (precise_reanchor_px if precise else reanchor_px):
            if precise or not absolute:
                break
            precise = True
    stages.append({"stage": "fine", "nfev": total_nfev, "anchors": outer + 1, "time_s": time.perf_counter() - t0})
    if progress is not None:
        progress("fine", 0.9)
    if res is None or ev.view(x) is None:
        return FitResult(x, None, False, "the model has no equilibrium at the solution", ev.n_solves,
                         None, math.inf, 0.0, 0, 0.0, None, sel, 1.0, stages)
    r = lines(x)
    J = lines(x, True)
    # the residuals as measured at the final state (a later tare measures its own lines)
    fr = FineResiduals(r=r, ok=ok, J=J, width=meas.width, sigmas=meas.sigmas)
    n_ok = int(ok.sum())
    rok = r[ok]
    layout = (len(obs.views), 3, mv.pix[0].shape[1])
    infl = _ar1_inflation(r, ok, layout)
    try:
        cov, sandwich = robust_covariance(J, r, ok, huber_px, layout, clustered=reference is None)
        cov_noise = cov
        cov_pixel = pixel_noise_covariance(J, r, ok, huber_px, layout)
        # absolute fits: the misfit is the model's (lengths, shading), smooth along each rod:
        # the cluster-robust covariance when it is the larger
        if sandwich is not None and np.trace(sandwich) > np.trace(cov):
            cov = sandwich
    except np.linalg.LinAlgError:
        cov = cov_noise = cov_pixel = None
    n_sel = int(sum(u.sum() for u in sel.use))
    coverage = n_ok / max(n_sel, 1)
    rms = float(np.sqrt(np.mean(rok**2))) if n_ok else math.inf
    inl = float(np.mean(np.abs(rok) < 3 * huber_px)) if n_ok else 0.0
    return FitResult(x=x, eq=ev.view(x).eq, success=bool(converged), message=res.message,
                     n_solves=ev.n_solves, covariance=cov, rms_px=rms, inlier_fraction=inl, n_used=n_ok,
                     coverage=coverage, residuals=fr, selection=sel, inflation=infl, stages=stages,
                     covariance_noise=cov_noise, covariance_pixel=cov_pixel)


def _huber_normal_inverse(J: np.ndarray, rok: np.ndarray, ok: np.ndarray,
                          huber_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Huber weights of the used residuals ``rok``, the weighted Jacobian and ``(J^T W J)^-1``."""
    w = np.minimum(1.0, huber_px / np.maximum(np.abs(rok), 1e-12))
    Jw = J[ok] * np.sqrt(w)[:, None]
    return w, Jw, np.linalg.inv(Jw.T @ Jw)


def pixel_noise_covariance(J: np.ndarray, r: np.ndarray, ok: np.ndarray, huber_px: float,
                           layout: tuple[int, int, int]) -> np.ndarray:
    """The Gauss-Newton covariance ``s^2 (J^T W J)^-1`` of the pixel noise alone: ``s^2`` from
    the differences of neighbouring nodes' residuals along each rod (``mean(dr^2) / 2``),
    which a misfit smooth along the rod (edge bias from shading, the model's mismatch) leaves
    out. On the twin an absolute fit's residuals are 0.4 to 0.5 px RMS, correlated along the
    rods (rho > 0.9), around 0.09 px of noise: the misfit is the model covariance's to carry
    (:mod:`.uncertainty`), not this one's. Raises :class:`numpy.linalg.LinAlgError` when
    ``J^T W J`` is singular."""
    rok = r[ok]
    w, _, Hinv = _huber_normal_inverse(J, rok, ok, huber_px)
    C, R, M = layout
    rr, kk = r.reshape(C, R, M), ok.reshape(C, R, M)
    both = kk[:, :, 1:] & kk[:, :, :-1]
    d = (rr[:, :, 1:] - rr[:, :, :-1])[both]
    if d.size < 2:
        dof = max(int(ok.sum()) - J.shape[1], 1)
        return float(np.sum(w * rok**2) / dof) * Hinv
    wd = np.minimum(1.0, huber_px / np.maximum(np.abs(d) / math.sqrt(2.0), 1e-12))
    return float(np.sum(wd * d**2) / (2.0 * max(d.size - 1, 1))) * Hinv


def robust_covariance(J: np.ndarray, r: np.ndarray, ok: np.ndarray, huber_px: float, layout: tuple[int, int, int],
                      *, clustered: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Covariances of a robust (Huber) least-squares fit with residuals ``r`` (N,), Jacobian
    ``J`` (N, n) and mask ``ok`` in the (cameras, rods, nodes) ``layout``: the Gauss-Newton
    one ``s^2 (1 + rho) / (1 - rho) (J^T W J)^-1`` (AR(1) correlation along the rods) and, with
    ``clustered``, the cluster-robust (sandwich) one with a cluster per camera and rod (else
    None). Raises :class:`numpy.linalg.LinAlgError` when ``J^T W J`` is singular."""
    rok = r[ok]
    n = J.shape[1]
    w, Jw, Hinv = _huber_normal_inverse(J, rok, ok, huber_px)
    dof = max(int(ok.sum()) - n, 1)
    s2 = float(np.sum(w * rok**2) / dof)
    cov = s2 * _ar1_inflation(r, ok, layout) * Hinv
    if not clustered:
        return cov, None
    C, R, M = layout
    wr = np.sqrt(w) * rok
    cl = np.repeat(np.arange(C * R), M)[ok]
    meat = np.zeros((n, n))
    for c in np.unique(cl):
        g = Jw[cl == c].T @ wr[cl == c]
        meat += np.outer(g, g)
    n_cl = len(np.unique(cl))
    return cov, Hinv @ meat @ Hinv * (n_cl / max(n_cl - n, 1))
