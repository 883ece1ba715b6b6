"""The twin's image formation, computed only where the robot moves (the fast path).

Same image as :func:`~model.imaging.twin.render_radiance` (``reference=True``) followed by
:func:`~model.imaging.twin.expose`: the same rays, coverage anti-aliasing, depth
compositing, shading, vignetting, blur, noise law and quantisation, with less work:

- **culled tiles**: the image is cut into 8 x 8 px tiles (one cell of the ray grid); a
  primitive is listed in a tile only if the tile's centre is within its padded footprint
  (a polyline of projected points along a capsule, the convex outline of the sphere or the
  base) plus the tile's half diagonal, found row by row as x intervals; the reference
  lists a primitive in every 16 px tile of its bounding box.
- **SIMD over a tile**: each listed primitive is evaluated over the tile's 64 rays in one
  vectorised loop (a capsule first checks whether it covers any of them), the best per
  object kept, shaded and composited as the reference does, pixel by pixel.
- **the base in closed form**: along a ray, ``g(t) = max(|xy| - R, z, z_b - z)`` is convex,
  so its minimum lies at the minimum of ``|xy|`` or where two of the three pieces meet
  (roots of two quadratics); the entry point is the largest lower end of the pieces'
  intervals ``<= 0``. The reference brackets both by golden-section search and bisection
  (56 evaluations per ray). Rays well inside the outline need only the entry point.
- **linear blur, static layer**: ``blur(vignette * radiance) = blur(vignette * static)
  + blur(vignette * (radiance - static))``, the static radiance being the background seen
  through the base (which does not move). The first term is computed once per camera
  (``twin.static_layer``; or ``background * blur(vignette)`` without a base); the second
  is non-zero only within the kernel radius of the tiles where moving parts are, and is
  computed there only, separably, with the kernel of ``cv2.GaussianBlur`` (its size rule,
  reflected borders), band of tile rows by band (no full-image float buffer).
- **noise and quantisation in the same pass**: the Gaussian form of the Poisson-Gaussian
  noise, N(lambda, lambda + read_noise^2) electrons, as in :func:`expose`; the standard
  normal deviates come from a counter-based generator (SplitMix64 of the pixel index offset
  by a key drawn from the caller's ``numpy`` Generator, so the same seed gives the same
  image on any number of threads) through a 65536-entry table of the normal law (the
  conditional means of its equal-probability bins, scaled to unit variance: steps of 4e-5
  sigma near the centre, tails to 4.5 sigma).
- **a scene that stands still**: :func:`expose_mean` runs that noise and 8-bit pass alone
  over a mean image formed before (``form_image`` into ``out_f32``), with the same deviates
  for the same key: the same image, without casting, blurring or compositing again.

Hand-written Numba kernels: OpenCV has no depth-ordered anti-aliased ray casting of 3-D
primitives, nor a blur restricted to a sparse set of tiles fused with noise and
quantisation. Numba notes: the kernels use ``error_model="numpy"`` (Python's division
checks stop LLVM from vectorising) and index views from 0 in their hot loops (a possibly
negative index costs a wrap-around test per element, which also stops vectorisation).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np
from numba import njit, prange
from scipy.special import ndtri

TILE = 8
"""Tile size [px] of the fast path: one cell of the ray grid (``RAY_STEP``)."""
TUBE_SPREAD = 1.15
"""Bound of a tube's projected radius over f r / depth: off the optical axis by theta the
image of a small sphere spreads by 1 / cos theta (1.10 in the corners of the default
cameras, f = 3500 px over 2560 x 1920; barrel distortion narrows it)."""
CULL_PAD = 1.5
"""Pad [px] of the culling footprints beyond the parts' projected radius (coverage reaches
0.5 px beyond a silhouette; outlines sampled at 32 to 48 points lie up to 0.7 px inside)."""
_SUB_PX = 16.0
"""Capsules whose projection is longer than this are culled against a polyline of
projected points along the axis (distortion bends long straight parts)."""

TIE_PX = 1e-9
"""Signed distances [px] of two primitives of one object closer than this are a tie (a
ray nearest to the joint of two capsules of a chain): the first listed shades the pixel,
whatever the rounding."""

_KIND_CAPSULE, _KIND_SPHERE, _KIND_BASE = 0, 1, 2
_NPRM = 13
MISS = -1e30  # signed distance of a primitive that does not cover the pixel
_CHUNKS = 64  # work units of the parallel loops (each allocates its scratch once)


def _normal_table(n: int = 65536) -> np.ndarray:
    """Conditional means of the standard normal on its ``n`` equal-probability bins,
    scaled to unit variance (float32, ascending)."""
    edges = ndtri(np.linspace(0.0, 1.0, n + 1))  # -inf ... inf
    pdf = np.exp(-0.5 * edges**2) / math.sqrt(2 * math.pi)
    means = (pdf[:-1] - pdf[1:]) * n  # E[Z | bin] = (phi(a) - phi(b)) / P(bin)
    means -= means.mean()
    means /= math.sqrt(np.mean(means * means))
    return means.astype(np.float32)


NORMAL_TABLE = _normal_table()
NORMAL_TABLE.flags.writeable = False


def blur_kernel(sigma: float) -> np.ndarray:
    """The 1-D kernel (float32, odd size) that ``cv2.GaussianBlur`` uses on float32 images
    for ``sigma`` [px] when no size is given: size ``round(8 sigma + 1) | 1``."""
    size = int(np.rint(sigma * 8.0 + 1.0)) | 1
    return np.ascontiguousarray(cv2.getGaussianKernel(size, float(sigma), cv2.CV_32F).ravel())


def blurred_vignette(vignette: np.ndarray, sigma: float) -> np.ndarray:
    """``cv2.GaussianBlur`` of a relative illumination map (the background's blurred image
    per unit background radiance), float32 (H, W)."""
    return cv2.GaussianBlur(np.asarray(vignette, np.float32), (0, 0), float(sigma), borderType=cv2.BORDER_REFLECT)


# --- primitives and culling --------------------------------------------------------------


class Primitives(NamedTuple):
    """The scene's primitives for one camera, as arrays for the kernels (P primitives)."""

    kind: np.ndarray
    """(P,) capsule 0, sphere 1, base 2."""
    obj: np.ndarray
    """(P,) object of each primitive (rods, arms, sphere, base), ascending."""
    prm: np.ndarray
    """(P, 13) parameters: capsule a, b - a, |b - a|^2, radius, unit axis, 1 / |b - a|^2;
    sphere centre - optical centre, radius at [7]; base radius at [7], bottom z at [12]."""
    nobj: int
    mats: np.ndarray
    """(nobj, 4) albedo, specular, shininess, ambient."""
    fp_type: np.ndarray
    """(P,) culling footprint: 0 polyline, 1 convex polygon."""
    fp_off: np.ndarray
    """(P + 1,) footprint points of primitive p: fp_pts[fp_off[p]:fp_off[p + 1]]."""
    fp_pts: np.ndarray
    """(K, 2) footprint points [px]."""
    fp_pad: np.ndarray
    """(P,) footprint pad [px]."""
    base: int
    """Index of the base's primitive (the last one), -1 without a base."""


def primitives(camera, scene, table: dict, sphere_outline, base_outline, *, movers: bool = True) -> Primitives:
    """Primitive parameters and culling footprints of a scene (rods, arms, sphere, base:
    one object each, in that order, as the reference numbers them).

    ``table``: materials by part name; ``sphere_outline(camera, c, r, n)`` and
    ``base_outline(camera, r, h, n)``: the projected outlines (render's). ``movers`` False:
    the base alone (the static part of the scene)."""
    o = camera.center_world
    fx = camera.fx
    kinds, objs, prms, mats = [], [], [], []
    fp_type, fp_pts, fp_pad, fp_len = [], [], [], []

    def tubes(chains: np.ndarray, radius: float, material) -> None:
        # chains (n, M, 3): each chain one object, each interval one capsule
        n, M = chains.shape[:2]
        px = camera.project(chains)  # (n, M, 2)
        z = np.maximum(camera.depth(chains), 1e-3)
        pad = TUBE_SPREAD * fx * radius / z + CULL_PAD
        a = chains[:, :-1].reshape(-1, 3)
        b = chains[:, 1:].reshape(-1, 3)
        e = b - a
        cc = np.einsum("ij,ij->i", e, e)
        L = np.sqrt(cc)
        prm = np.zeros((len(a), _NPRM))
        prm[:, 0:3] = a
        prm[:, 3:6] = e
        prm[:, 6] = cc
        prm[:, 7] = radius
        prm[:, 8:11] = e / L[:, None]
        prm[:, 11] = 1.0 / cc
        prms.append(prm)
        kinds.append(np.full(len(a), _KIND_CAPSULE, np.int64))
        base_obj = len(mats)
        objs.append(np.repeat(np.arange(base_obj, base_obj + n, dtype=np.int64), M - 1))
        mats.extend([material] * n)
        p0 = px[:, :-1].reshape(-1, 2)
        p1 = px[:, 1:].reshape(-1, 2)
        segpad = np.maximum(pad[:, :-1], pad[:, 1:]).ravel()
        pts = np.stack([p0, p1], axis=1)  # (S, 2, 2): each capsule's footprint, end to end
        long = np.flatnonzero(np.linalg.norm(p1 - p0, axis=1) > _SUB_PX)
        if long.size == 0:
            fp_pts.append(pts.reshape(-1, 2))
            fp_pad.append(segpad)
            fp_len.append(np.full(len(a), 2, np.int64))
        else:  # a long capsule's projection is a curve: a polyline of projected points
            lens = np.full(len(a), 2, np.int64)
            chunks = list(pts)
            for s_ in long:
                k = int(math.ceil(np.linalg.norm(p1[s_] - p0[s_]) / _SUB_PX))
                pts3 = a[s_] + np.linspace(0.0, 1.0, k + 1)[:, None] * e[s_]
                chunks[s_] = camera.project(pts3)
                zz = np.maximum(camera.depth(pts3), 1e-3)
                segpad[s_] = float(np.max(TUBE_SPREAD * fx * radius / zz)) + CULL_PAD
                lens[s_] = k + 1
            fp_pts.append(np.concatenate(chunks))
            fp_pad.append(segpad)
            fp_len.append(lens)
        fp_type.append(np.zeros(len(a), np.int64))

    if movers:
        tubes(scene.rods, 0.5 * scene.rod_diameter, table["rod"])
    if movers and scene.arms is not None:
        tubes(scene.arms, 0.5 * scene.arm_diameter, table["arm"])
    if movers and scene.sphere_center is not None:
        c = np.asarray(scene.sphere_center, float)
        prm = np.zeros((1, _NPRM))
        prm[0, 0:3] = c - o
        prm[0, 7] = scene.sphere_radius
        prms.append(prm)
        kinds.append(np.array([_KIND_SPHERE]))
        objs.append(np.array([len(mats)]))
        mats.append(table["sphere"])
        poly = sphere_outline(camera, c, scene.sphere_radius, 32)
        fp_pts.append(poly)
        fp_pad.append([CULL_PAD])
        fp_len.append([len(poly)])
        fp_type.append([1])
    if scene.base_radius is not None:
        prm = np.zeros((1, _NPRM))
        prm[0, 7] = scene.base_radius
        prm[0, 12] = -scene.base_height
        prms.append(prm)
        kinds.append(np.array([_KIND_BASE]))
        objs.append(np.array([len(mats)]))
        mats.append(table["base"])
        poly = base_outline(camera, scene.base_radius, scene.base_height, 48)
        fp_pts.append(poly)
        fp_pad.append([CULL_PAD])
        fp_len.append([len(poly)])
        fp_type.append([1])
    if not kinds:
        raise ValueError("primitives: nothing to draw")
    mat_arr = np.array([[m.albedo, m.specular, m.shininess, m.ambient] for m in mats], dtype=np.float64)
    n_prims = sum(len(k) for k in kinds)
    return Primitives(
        np.concatenate(kinds).astype(np.int64),
        np.concatenate(objs).astype(np.int64),
        np.ascontiguousarray(np.concatenate(prms)),
        len(mats),
        mat_arr.reshape(-1, 4),
        np.concatenate(fp_type).astype(np.int64),
        np.concatenate([[0], np.cumsum(np.concatenate(fp_len))]).astype(np.int64),
        np.ascontiguousarray(np.concatenate(fp_pts), dtype=np.float64),
        np.concatenate(fp_pad).astype(np.float64),
        n_prims - 1 if scene.base_radius is not None else -1,
    )


@njit(cache=True, error_model="numpy", inline="always")
def _hull(lo, hi, a, b):  # pragma: no cover - numba
    """Interval hull of [lo, hi] and [a, b] (an empty interval has lo > hi)."""
    if a > b:
        return lo, hi
    if lo > hi:
        return a, b
    return min(lo, a), max(hi, b)


@njit(cache=True, error_model="numpy")
def _stadium_span(ax, ay, bx, by, R, cy):  # pragma: no cover - numba
    """x interval of the line y = cy within distance R of the segment a b (the stadium is
    convex: the hull of its end discs' and its rectangle's intervals); empty: lo > hi."""
    lo, hi = 1.0, -1.0
    for px, py in ((ax, ay), (bx, by)):
        h = R * R - (cy - py) * (cy - py)
        if h >= 0.0:
            w = math.sqrt(h)
            lo, hi = _hull(lo, hi, px - w, px + w)
    dx, dy = bx - ax, by - ay
    L = math.sqrt(dx * dx + dy * dy)
    if L > 1e-12:
        ux, uy = dx / L, dy / L
        # 0 <= (x - ax) ux + (cy - ay) uy <= L and |-(x - ax) uy + (cy - ay) ux| <= R
        rl, rh = -1e300, 1e300
        for k in range(2):
            g, c0, c1 = (ux, -(cy - ay) * uy, L - (cy - ay) * uy) if k == 0 else \
                (-uy, -R - (cy - ay) * ux, R - (cy - ay) * ux)
            if abs(g) < 1e-12:
                if c0 > 0.0 or c1 < 0.0:
                    rl, rh = 1.0, -1.0
            else:
                e0, e1 = c0 / g, c1 / g
                rl = max(rl, min(e0, e1))
                rh = min(rh, max(e0, e1))
        if rl <= rh:
            lo, hi = _hull(lo, hi, ax + rl, ax + rh)
    return lo, hi


@njit(cache=True, error_model="numpy")
def _polygon_span(pts, o0, o1, P, cy):  # pragma: no cover - numba
    """x interval of the line y = cy where every edge line of the convex polygon
    pts[o0:o1] is at most P outside (the max of the edges' signed distances <= P: a
    lower bound of the distance to the polygon, so the interval holds the P-neighbourhood)."""
    area = 0.0
    for i in range(o0, o1):
        j = i + 1 if i + 1 < o1 else o0
        area += pts[i, 0] * pts[j, 1] - pts[j, 0] * pts[i, 1]
    sgn = 1.0 if area > 0 else -1.0
    lo, hi = -1e300, 1e300
    for i in range(o0, o1):
        j = i + 1 if i + 1 < o1 else o0
        ex, ey = pts[j, 0] - pts[i, 0], pts[j, 1] - pts[i, 1]
        el = math.sqrt(ex * ex + ey * ey)
        if el < 1e-12:
            continue
        # inside(x) = (ex (cy - yi) - ey (x - xi)) sgn / el >= -P
        k = -ey * sgn / el
        c = (ex * (cy - pts[i, 1]) + ey * pts[i, 0]) * sgn / el
        if abs(k) < 1e-15:
            if c < -P:
                return 1.0, -1.0
        elif k > 0.0:
            lo = max(lo, (-P - c) / k)
        else:
            hi = min(hi, (-P - c) / k)
    return lo, hi


@njit(cache=True, error_model="numpy", nogil=True)
def cull_tiles(fp_type, fp_off, fp_pts, fp_pad, W, H, tile, skip):  # pragma: no cover - numba
    """CSR lists of primitives per tile (ascending primitive index) and the tiles to cast.

    A primitive is listed in a tile when the tile's centre is within its pad plus the
    tile's half diagonal of its footprint (polyline: the distance; convex polygon: the
    max of the edges' signed distances), found tile row by tile row as x intervals. A
    tile is cast when it lists a primitive other than ``skip`` (the base when its image
    is precomputed; -1: none). Returns (start (ntiles + 1,), prims, tiles (cast tiles,
    ascending), mask (nty, ntx) uint8 of the cast tiles)."""
    ntx, nty = (W + tile - 1) // tile, (H + tile - 1) // tile
    nt = ntx * nty
    half = 0.5 * (tile - 1)
    hd = half * math.sqrt(2.0)
    P = fp_type.shape[0]
    counts = np.zeros(nt, np.int64)
    stamp = np.full(nt, -1, np.int64)
    start = np.zeros(nt + 1, np.int64)
    prims = np.empty(0, np.int64)
    fill = np.empty(0, np.int64)
    for stage in range(2):
        if stage == 1:
            for i in range(nt):
                start[i + 1] = start[i] + counts[i]
            prims = np.empty(start[nt], np.int64)
            fill = start[:nt].copy()
            stamp[:] = -1
        for p in range(P):
            o0, o1 = fp_off[p], fp_off[p + 1]
            R = fp_pad[p] + hd
            y0, y1 = 1e30, -1e30
            for i in range(o0, o1):
                y0 = min(y0, fp_pts[i, 1])
                y1 = max(y1, fp_pts[i, 1])
            ty0 = max(0, int(math.ceil((y0 - R - half) / tile)))
            ty1 = min(nty - 1, int(math.floor((y1 + R - half) / tile)))
            for ty in range(ty0, ty1 + 1):
                cy = ty * tile + half
                nseg = o1 - o0 - 1 if fp_type[p] == 0 else 1
                for sgi in range(nseg):
                    if fp_type[p] == 0:
                        i = o0 + sgi
                        lo, hi = _stadium_span(fp_pts[i, 0], fp_pts[i, 1], fp_pts[i + 1, 0], fp_pts[i + 1, 1], R, cy)
                    else:
                        lo, hi = _polygon_span(fp_pts, o0, o1, R, cy)
                    if lo > hi:
                        continue
                    tx0 = max(0, int(math.ceil((lo - half) / tile)))
                    tx1 = min(ntx - 1, int(math.floor((hi - half) / tile)))
                    for tx in range(tx0, tx1 + 1):
                        t = ty * ntx + tx
                        if stamp[t] == p:
                            continue
                        stamp[t] = p
                        if stage == 0:
                            counts[t] += 1
                        else:
                            prims[fill[t]] = p
                            fill[t] += 1
    mask = np.zeros((nty, ntx), np.uint8)
    n = 0
    for t in range(nt):
        if counts[t] > 1 or (counts[t] == 1 and prims[start[t]] != skip):
            mask[t // ntx, t % ntx] = 1
            n += 1
    tiles = np.empty(n, np.int64)
    n = 0
    for t in range(nt):
        if mask[t // ntx, t % ntx]:
            tiles[n] = t
            n += 1
    return start, prims, tiles, mask


# --- primitive evaluation --------------------------------------------------------------------


BASE_EDGE_M = 1e-6
"""Faces of the base within this distance [m] of the nearest count as met at an edge."""


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def base_normal(px, py, pz, dx, dy, dz, R, zb):  # pragma: no cover - numba
    """Normal of the base cylinder's face at or nearest to the point p on a ray d: the face
    whose slab distance (top z, bottom zb - z, side |xy| - R) is largest; where faces meet
    (within :data:`BASE_EDGE_M`), the one turned to the camera (the largest of those, the
    top before the bottom before the side). Rays that pass just outside an edge (the partly
    covered pixels along the outline's rims) then take the face they graze, not whichever
    side of the edge a search ended on. Branch-free (it runs in SIMD loops)."""
    r = math.sqrt(px * px + py * py)
    ftop, fbot, fside = pz, zb - pz, r - R
    lim = max(ftop, max(fbot, fside)) - BASE_EDGE_M
    c0 = (ftop >= lim) & (dz < 0.0)
    c1 = (fbot >= lim) & (dz > 0.0)
    c2 = (fside >= lim) & (px * dx + py * dy < 0.0)
    f0 = ftop if c0 else -1e300
    f1 = fbot if c1 else -1e300
    f2 = fside if c2 else -1e300
    face = 1.0 if f1 > f0 else 0.0
    face = 2.0 if f2 > max(f0, f1) else face
    plain = 0.0 if ((ftop >= fside) & (ftop >= fbot)) else (1.0 if fbot >= fside else 2.0)
    face = face if (c0 | c1 | c2) else plain
    ir = 1.0 / (r + 1e-300)
    return (px * ir if face == 2.0 else 0.0, py * ir if face == 2.0 else 0.0,
            1.0 if face == 0.0 else (-1.0 if face == 1.0 else 0.0))


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _base_g(t, ox, oy, oz, dx, dy, dz, R, zb):  # pragma: no cover - numba
    px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
    return max(math.sqrt(px * px + py * py) - R, max(pz, zb - pz))


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _base(R, zb, ox, oy, oz, dx, dy, dz, fx):  # pragma: no cover - numba
    """The base cylinder (z axis, radius R, z in [zb, 0]) along a ray in closed form:
    (sd [px], depth [m], normal) with sd <= -0.5 px where it does not cover.

    g(t) = max(|xy| - R, z, zb - z) is convex, so its minimum is at the minimum of |xy|
    or where two of the three pieces meet: the candidates t are -B / A, the plane midway
    between top and bottom, and the roots of |xy| = R + z (top) and |xy| = R + zb - z
    (bottom), squared to A t^2 + 2 b t + c = 0; the smallest g over them is the minimum.
    The entry point is the largest lower end of the pieces' intervals <= 0. Branch-free."""
    A = dx * dx + dy * dy
    B = ox * dx + oy * dy
    C = ox * ox + oy * oy
    tmin, gmin = 0.0, 1e300
    t = -B / max(A, 1e-300)
    g = _base_g(t, ox, oy, oz, dx, dy, dz, R, zb)
    take = (A > 1e-12) & (g < gmin)
    tmin, gmin = (t, g) if take else (tmin, gmin)
    t = (0.5 * zb - oz) / (dz if abs(dz) > 1e-12 else 1.0)
    g = _base_g(t, ox, oy, oz, dx, dy, dz, R, zb)
    take = (abs(dz) > 1e-12) & (g < gmin)
    tmin, gmin = (t, g) if take else (tmin, gmin)
    qa = A - dz * dz
    for j in range(2):
        s = R + oz if j == 0 else R + zb - oz  # |xy| = s + dz t (top) or s - dz t (bottom)
        qb = B - s * (dz if j == 0 else -dz)
        qc = C - s * s
        # roots of qa t^2 + 2 qb t + qc = 0, stable; nearly linear: -qc / (2 qb)
        linear = abs(qa) < 1e-14 * (abs(qb) + abs(qc) + 1e-300)
        disc = qb * qb - qa * qc
        q = -(qb + math.copysign(math.sqrt(max(disc, 0.0)), qb))
        t1 = (-0.5 * qc / (qb if abs(qb) >= 1e-300 else 1.0)) if linear else q / (qa if qa != 0.0 else 1.0)
        ok1 = (abs(qb) >= 1e-300) if linear else (disc >= 0.0)
        t1 = t1 if (linear | (abs(q) >= 1e-300)) else 0.0
        t2 = qc / (q if abs(q) >= 1e-300 else 1.0)
        ok2 = (~linear) & (disc >= 0.0) & (abs(q) >= 1e-300)
        g = _base_g(t1, ox, oy, oz, dx, dy, dz, R, zb)
        take = ok1 & (g < gmin)
        tmin, gmin = (t1, g) if take else (tmin, gmin)
        g = _base_g(t2, ox, oy, oz, dx, dy, dz, R, zb)
        take = ok2 & (g < gmin)
        tmin, gmin = (t2, g) if take else (tmin, gmin)
    sd = -gmin * fx / tmin
    lo = tmin - (2.0 * R - zb)  # (the reference's bracket)
    disc = B * B - A * (C - R * R)
    side = (-B - math.sqrt(max(disc, 0.0))) / max(A, 1e-300)
    lo = max(lo, side) if ((A > 1e-12) & (disc > 0.0)) else lo
    iz = 1.0 / (dz if dz != 0.0 else 1.0)
    lo = max(lo, -oz * iz) if dz < 0.0 else (max(lo, (zb - oz) * iz) if dz > 0.0 else lo)
    te = lo if gmin < 0.0 else tmin
    nx, ny, nz = base_normal(ox + te * dx, oy + te * dy, oz + te * dz, dx, dy, dz, R, zb)
    return sd, te, nx, ny, nz


# --- the ray caster: one tile at a time, each primitive over the tile's 64 pixels ----------------


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _tile_rays(grid, ty, tx, tile, step, D):  # pragma: no cover - numba
    """Unit rays D (3, tile * tile) of a tile's pixels, row-major: the reference's bilinear
    interpolation of the ray grid (the tile is one cell of it), then normalised."""
    iy = min(ty, grid.shape[0] - 2)
    ix = min(tx, grid.shape[1] - 2)
    for r in range(tile):
        fy = (ty * tile + r) / step - iy
        ax = grid[iy, ix, 0] + fy * (grid[iy + 1, ix, 0] - grid[iy, ix, 0])
        ay = grid[iy, ix, 1] + fy * (grid[iy + 1, ix, 1] - grid[iy, ix, 1])
        az = grid[iy, ix, 2] + fy * (grid[iy + 1, ix, 2] - grid[iy, ix, 2])
        bx = grid[iy, ix + 1, 0] + fy * (grid[iy + 1, ix + 1, 0] - grid[iy, ix + 1, 0]) - ax
        by = grid[iy, ix + 1, 1] + fy * (grid[iy + 1, ix + 1, 1] - grid[iy, ix + 1, 1]) - ay
        bz = grid[iy, ix + 1, 2] + fy * (grid[iy + 1, ix + 1, 2] - grid[iy, ix + 1, 2]) - az
        for c in range(tile):
            fxx = (tx * tile + c) / step - ix
            dx, dy, dz = ax + fxx * bx, ay + fxx * by, az + fxx * bz
            dn = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
            D[0, r * tile + c] = dx * dn
            D[1, r * tile + c] = dy * dn
            D[2, r * tile + c] = dz * dn


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _capsule_tile(prm, p, ox, oy, oz, fx, D, n, out):  # pragma: no cover - numba
    """The reference's capsule evaluation (one alternation of closest points between the
    ray and the axis segment) over n rays: out = (sd [px], depth [m], normal) (5, n).
    False (out untouched) if it covers none of them (sd <= -0.5 px everywhere)."""
    ax, ay, az = prm[p, 0], prm[p, 1], prm[p, 2]
    ex, ey, ez = prm[p, 3], prm[p, 4], prm[p, 5]
    cc, rad, icc = prm[p, 6], prm[p, 7], prm[p, 11]
    ux, uy, uz = prm[p, 8], prm[p, 9], prm[p, 10]
    wx, wy, wz = ox - ax, oy - ay, oz - az
    ee = ex * wx + ey * wy + ez * wz
    half_fx = 0.5 / fx
    hits = 0
    for i in range(n):  # covered anywhere? sd > -0.5 px <=> |m| < rad + 0.5 t / fx
        dx, dy, dz = D[0, i], D[1, i], D[2, i]
        bb = dx * ex + dy * ey + dz * ez
        dd = dx * wx + dy * wy + dz * wz
        den = cc - bb * bb
        u = (ee - bb * dd) / max(den, 1e-18)
        u = min(1.0, max(0.0, u)) if den > 1e-18 else 0.0
        t = max(u * bb - dd, 0.0)
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        u = ((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) * icc
        u = min(1.0, max(0.0, u))
        mx, my, mz = px - (ax + u * ex), py - (ay + u * ey), pz - (az + u * ez)
        lim = rad + max(t, 1e-9) * half_fx
        hits += 1 if mx * mx + my * my + mz * mz < lim * lim else 0
    if hits == 0:
        return False
    for i in range(n):  # (unconditional stores, no division checks: one SIMD loop)
        dx, dy, dz = D[0, i], D[1, i], D[2, i]
        bb = dx * ex + dy * ey + dz * ez
        dd = dx * wx + dy * wy + dz * wz
        den = cc - bb * bb
        u = (ee - bb * dd) / max(den, 1e-18)
        u = min(1.0, max(0.0, u)) if den > 1e-18 else 0.0
        t = max(u * bb - dd, 0.0)
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        u = ((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) * icc
        u = min(1.0, max(0.0, u))
        mx, my, mz = px - (ax + u * ex), py - (ay + u * ey), pz - (az + u * ez)
        tt = max(t, 1e-9)
        dist = math.sqrt(mx * mx + my * my + mz * mz)
        s = min(1.0, dist / rad)
        c = math.sqrt(max(0.0, 1.0 - s * s))
        du = dx * ux + dy * uy + dz * uz
        vx, vy, vz = dx - du * ux, dy - du * uy, dz - du * uz
        vn = math.sqrt(vx * vx + vy * vy + vz * vz) + 1e-300
        # the reference's normal s m / |m| - c v / |v|, and s / |m| = 1 / max(rad, |m|); one
        # division for the three quotients (1 / t, 1 / max(rad, |m|), 1 / |v|)
        big = max(rad, dist)
        q = 1.0 / (tt * big * vn)
        out[0, i] = (rad - dist) * fx * (big * vn * q)
        out[1, i] = t - rad * c
        sm, cv = tt * vn * q, c * tt * big * q
        out[2, i] = mx * sm - vx * cv
        out[3, i] = my * sm - vy * cv
        out[4, i] = mz * sm - vz * cv
    return True


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _merge(n, new, o, BS, BT, BN):  # pragma: no cover - numba
    """Keep a primitive's result (5, n) where it covers (sd > -0.5 px) more than the best
    so far of its object o; ties (within TIE_PX): the first listed stays."""
    for i in range(n):
        better = new[0, i] > -0.5 and new[0, i] > BS[o, i] + TIE_PX
        BS[o, i] = new[0, i] if better else BS[o, i]
        BT[o, i] = new[1, i] if better else BT[o, i]
        BN[o, 0, i] = new[2, i] if better else BN[o, 0, i]
        BN[o, 1, i] = new[3, i] if better else BN[o, 1, i]
        BN[o, 2, i] = new[4, i] if better else BN[o, 2, i]


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _sphere_tile(prm, p, ox, oy, oz, fx, D, n, out):  # pragma: no cover - numba
    """The reference's sphere evaluation over n rays: out (5, n) as :func:`_capsule_tile`."""
    wx, wy, wz = prm[p, 0], prm[p, 1], prm[p, 2]  # centre - origin
    rad = prm[p, 7]
    w2 = wx * wx + wy * wy + wz * wz
    for i in range(n):
        dx, dy, dz = D[0, i], D[1, i], D[2, i]
        tc = wx * dx + wy * dy + wz * dz
        d2 = max(0.0, w2 - tc * tc)
        th = tc - math.sqrt(max(0.0, rad * rad - d2))
        nx, ny, nz = th * dx - wx, th * dy - wy, th * dz - wz
        inn = 1.0 / (math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-300)
        out[0, i] = (rad - math.sqrt(d2)) * fx / tc
        out[1, i] = th
        out[2, i] = nx * inn
        out[3, i] = ny * inn
        out[4, i] = nz * inn


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _base_tile(prm, p, ox, oy, oz, fx, D, n, out, slow, idx, Ds, Os):  # pragma: no cover - numba
    """The base over n rays: out (5, n) as :func:`_capsule_tile`. Most rays cross it well
    inside its outline: the coverage is then full (sd >= 0.5 px, whatever its exact value)
    and the entry point and its face are all that is needed; the others (``slow``) take
    the closed form of :func:`_base` (``idx``, ``Ds`` (3, n), ``Os`` (5, n): work arrays)."""
    R, zb = prm[p, 7], prm[p, 12]
    C = ox * ox + oy * oy
    for i in range(n):
        dx, dy, dz = D[0, i], D[1, i], D[2, i]
        A = dx * dx + dy * dy
        B = ox * dx + oy * dy
        disc = B * B - A * (C - R * R)
        sq = math.sqrt(max(disc, 0.0))
        ia = 1.0 / max(A, 1e-300)
        iz = 1.0 / (dz if dz != 0.0 else 1.0)
        t_top, t_bot = -oz * iz, (zb - oz) * iz
        lo = max((-B - sq) * ia, t_top if dz < 0.0 else t_bot)
        hi = min((-B + sq) * ia, t_bot if dz < 0.0 else t_top)
        # sd = -min g * fx / argmin >= -g(mid) fx / hi: >= 0.5 px if the middle of the
        # chord is deeper than 0.5 hi / fx inside all three pieces
        delta = 0.5 * hi / fx
        tm = 0.5 * (lo + hi)
        mx, my, mz = ox + tm * dx, oy + tm * dy, oz + tm * dz
        rin = R - delta
        inside = ((A > 1e-12) & (disc > 0.0) & (dz != 0.0) & (hi > lo) & (lo > 0.0) & (rin > 0.0)
                  & (mx * mx + my * my <= rin * rin) & (mz <= -delta) & (mz >= zb + delta))
        nx, ny, nz = base_normal(ox + lo * dx, oy + lo * dy, oz + lo * dz, dx, dy, dz, R, zb)
        slow[i] = not inside
        out[0, i] = 0.5 if inside else MISS
        out[1, i] = lo
        out[2, i] = nx
        out[3, i] = ny
        out[4, i] = nz
    # the others in closed form, gathered into one SIMD loop
    ns = 0
    for i in range(n):
        if slow[i]:
            idx[ns] = i
            for k in range(3):
                Ds[k, ns] = D[k, i]
            ns += 1
    for j in range(ns):
        sd, t, nx, ny, nz = _base(R, zb, ox, oy, oz, Ds[0, j], Ds[1, j], Ds[2, j], fx)
        Os[0, j], Os[1, j], Os[2, j], Os[3, j], Os[4, j] = sd, t, nx, ny, nz
    for j in range(ns):
        for k in range(5):
            out[k, idx[j]] = Os[k, j]


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _power_tile(WK, s, n):  # pragma: no cover - numba
    """WK[4] = WK[3] ** s (WK[3] >= 0, destroyed) over n values: by squaring when s is a
    whole number below 1024 (the materials' shininess), else pow."""
    if s == math.floor(s) and 0.0 <= s < 1024.0:
        for i in range(n):
            WK[4, i] = 1.0
        k = int(s)
        while k:
            if k & 1:
                for i in range(n):
                    WK[4, i] *= WK[3, i]
            for i in range(n):
                WK[3, i] *= WK[3, i]
            k >>= 1
    else:
        for i in range(n):
            WK[4, i] = WK[3, i] ** s


@njit(cache=True, error_model="numpy", inline="always")
def _scratch(nobj, tile):  # pragma: no cover - numba
    """Work arrays of :func:`_cast_tile` (one set per thread), P = tile * tile pixels: rays
    D (3, P); per object the best signed distance BS, depth BT, normal BN (3, P) and
    colour COL; WK (5, P) half vectors, n.h and its power; NEW (5, P) one primitive's result;
    TMP (5, P) and IDX (P,) the base's gathered slow rays; slow-path flags; object lists."""
    P = tile * tile
    return (np.empty((3, P)), np.empty((nobj, P)), np.empty((nobj, P)), np.empty((nobj, 3, P)),
            np.empty((nobj, P)), np.empty((5, P)), np.empty((5, P)), np.empty((5, P)), np.empty(P, np.int64),
            np.empty(P, np.bool_), np.empty(nobj, np.int64), np.empty(nobj, np.int64))


@njit(cache=True, fastmath=True, error_model="numpy")
def _cast_tile(ty, tx, tile, W, H, tile_start, tile_prims, kind, obj, prm, mats, grid, step,
               origin, fx, light, background, vig, mode, static_obj, out, y_out,
               D, BS, BT, BN, COL, WK, NEW, TMP, IDX, slow, present, order):  # pragma: no cover - numba
    """Cast the rays of tile (ty, tx) against its listed primitives: ``mode`` 0:
    out[y - y_out, x] = radiance; 1: (radiance - static radiance) * vig[y, x], the static
    radiance being the background seen through object ``static_obj`` alone (-1: the
    background). Each primitive is evaluated over the tile's pixels in one loop (SIMD), the
    best per object kept, the objects shaded and composited front to back as the reference."""
    ox, oy, oz = origin[0], origin[1], origin[2]
    lx, ly, lz = light[0], light[1], light[2]
    n = tile * tile
    tid = ty * ((W + tile - 1) // tile) + tx
    k0, k1 = tile_start[tid], tile_start[tid + 1]
    _tile_rays(grid, ty, tx, tile, step, D)
    m = 0  # the objects listed in this tile (primitives ascend, so do their objects)
    for k in range(k0, k1):
        o = obj[tile_prims[k]]
        if m == 0 or present[m - 1] != o:
            present[m] = o
            m += 1
            for i in range(n):
                BS[o, i] = -1e9
                BT[o, i] = BN[o, 0, i] = BN[o, 1, i] = BN[o, 2, i] = 0.0
    for k in range(k0, k1):
        p = tile_prims[k]
        if kind[p] == 0:
            if not _capsule_tile(prm, p, ox, oy, oz, fx, D, n, NEW):
                continue
        elif kind[p] == 1:
            _sphere_tile(prm, p, ox, oy, oz, fx, D, n, NEW)
        else:
            _base_tile(prm, p, ox, oy, oz, fx, D, n, NEW, slow, IDX, WK, TMP)
        _merge(n, NEW, obj[p], BS, BT, BN)
    # shade the objects present: Lambert + Blinn-Phong, viewer direction -d
    for i in range(n):
        a, b, c = lx - D[0, i], ly - D[1, i], lz - D[2, i]
        ih = 1.0 / (math.sqrt(a * a + b * b + c * c) + 1e-300)
        WK[0, i], WK[1, i], WK[2, i] = a * ih, b * ih, c * ih
    for j in range(m):
        o = present[j]
        alb, spec, shin, amb = mats[o, 0], mats[o, 1], mats[o, 2], mats[o, 3]
        for i in range(n):  # n.h into WK[3], its power into WK[4]
            WK[3, i] = max(0.0, BN[o, 0, i] * WK[0, i] + BN[o, 1, i] * WK[1, i] + BN[o, 2, i] * WK[2, i])
        _power_tile(WK, shin, n)
        for i in range(n):
            ndl = max(0.0, BN[o, 0, i] * lx + BN[o, 1, i] * ly + BN[o, 2, i] * lz)
            COL[o, i] = alb * (amb + (1.0 - amb) * ndl) + spec * WK[4, i]
    # composite front to back, write
    bg = background
    y0, x0 = ty * tile, tx * tile
    nr = min(tile, H - y0)
    nc = min(tile, W - x0)
    static_here = False
    for j in range(m):
        static_here = static_here or present[j] == static_obj
    if m == 1 and not static_here:
        o = present[0]
        for r in range(nr):
            for c in range(nc):
                i = r * tile + c
                alpha = min(1.0, BS[o, i] + 0.5) if BS[o, i] > -0.5 else 0.0
                if mode == 0:
                    out[y0 + r - y_out, x0 + c] = alpha * COL[o, i] + (1.0 - alpha) * bg
                else:
                    out[y0 + r - y_out, x0 + c] = alpha * (COL[o, i] - bg) * vig[y0 + r, x0 + c]
        return
    if m == 2:  # two objects (a rod over the sphere, an arm over the base): without a sort
        a, b = present[0], present[1]
        for r in range(nr):
            for c in range(nc):
                i = r * tile + c
                aa = min(1.0, BS[a, i] + 0.5) if BS[a, i] > -0.5 else 0.0
                ab = min(1.0, BS[b, i] + 0.5) if BS[b, i] > -0.5 else 0.0
                a_first = BT[a, i] <= BT[b, i]  # equal depths keep the object order
                f_alpha, f_col = (aa, COL[a, i]) if a_first else (ab, COL[b, i])
                k_alpha, k_col = (ab, COL[b, i]) if a_first else (aa, COL[a, i])
                acc = f_alpha * f_col + (1.0 - f_alpha) * k_alpha * k_col
                trans = (1.0 - f_alpha) * (1.0 - k_alpha)
                if mode == 0:
                    out[y0 + r - y_out, x0 + c] = acc + trans * bg
                else:
                    s_alpha = (aa if static_obj == a else ab) if static_here else 0.0
                    s_col = (COL[a, i] if static_obj == a else COL[b, i]) if static_here else 0.0
                    still = s_alpha * s_col + (1.0 - s_alpha) * bg
                    out[y0 + r - y_out, x0 + c] = (acc + trans * bg - still) * vig[y0 + r, x0 + c]
        return
    for r in range(nr):
        for c in range(nc):
            i = r * tile + c
            q = 0
            for j in range(m):
                o = present[j]
                if BS[o, i] > -0.5:
                    jj = q  # insertion by depth; equal depths keep the object order
                    while jj > 0 and BT[order[jj - 1], i] > BT[o, i]:
                        order[jj] = order[jj - 1]
                        jj -= 1
                    order[jj] = o
                    q += 1
            acc = 0.0
            trans = 1.0
            for jj in range(q):
                o = order[jj]
                alpha = min(1.0, BS[o, i] + 0.5)
                acc += trans * alpha * COL[o, i]
                trans *= 1.0 - alpha
            if mode == 0:
                out[y0 + r - y_out, x0 + c] = acc + trans * bg
            elif static_here and BS[static_obj, i] > -0.5:
                alpha = min(1.0, BS[static_obj, i] + 0.5)
                still = alpha * COL[static_obj, i] + (1.0 - alpha) * bg
                out[y0 + r - y_out, x0 + c] = (acc + trans * bg - still) * vig[y0 + r, x0 + c]
            else:
                out[y0 + r - y_out, x0 + c] = (acc - (1.0 - trans) * bg) * vig[y0 + r, x0 + c]


@njit(cache=True, parallel=True, fastmath=True, error_model="numpy", nogil=True)
def radiance_tiles(tiles, tile_start, tile_prims, tile, kind, obj, prm, nobj, mats, grid, step, origin,
                   fx, light, background, out):  # pragma: no cover - numba
    """The radiance of the listed tiles into ``out`` (H, W) (the rest is left as it is)."""
    H, W = out.shape
    ntx = (W + tile - 1) // tile
    nt = tiles.shape[0]
    for chunk in prange(_CHUNKS):  # interleaved: the costly base tiles spread over threads
        D, BS, BT, BN, COL, WK, NEW, TMP, IDX, slow, present, order = _scratch(nobj, tile)
        for ti in range(chunk, nt, _CHUNKS):
            ty, tx = tiles[ti] // ntx, tiles[ti] % ntx
            _cast_tile(ty, tx, tile, W, H, tile_start, tile_prims, kind, obj, prm, mats, grid, step,
                       origin, fx, light, background, out, 0, -1, out, 0,
                       D, BS, BT, BN, COL, WK, NEW, TMP, IDX, slow, present, order)


# --- blur, noise and quantisation, band by band ----------------------------------------------------


@njit(cache=True, error_model="numpy", inline="always")
def _reflect(i, n):  # pragma: no cover - numba
    """cv2.BORDER_REFLECT index: fedcba|abcdefgh|hgfedcb."""
    while i < 0 or i >= n:
        i = -i - 1 if i < 0 else 2 * n - i - 1
    return i


@njit(cache=True, error_model="numpy")
def dilate_tiles(mask, rx, ry):  # pragma: no cover - numba
    """Tile mask (nty, ntx) dilated by ``rx`` tiles across and ``ry`` tiles down (box);
    only the set tiles' bounding box is visited."""
    nty, ntx = mask.shape
    out = np.zeros_like(mask)
    y0, y1, x0, x1 = nty, -1, ntx, -1
    for ty in range(nty):
        for tx in range(ntx):
            if mask[ty, tx]:
                y0, y1, x0, x1 = min(y0, ty), max(y1, ty), min(x0, tx), max(x1, tx)
    if y1 < 0:
        return out
    tmp = np.zeros((y1 - y0 + 1, ntx), mask.dtype)
    for ty in range(y0, y1 + 1):
        last = -(1 << 30)  # across: a tile is set if a set tile is within rx, before or after
        for tx in range(x0, min(ntx, x1 + rx + 1)):
            if tx <= x1 and mask[ty, tx]:
                last = tx
            if tx - last <= rx:
                tmp[ty - y0, tx] = 1
        last = 1 << 30
        for tx in range(x1, max(-1, x0 - rx - 1), -1):
            if tx >= x0 and mask[ty, tx]:
                last = tx
            if last - tx <= rx:
                tmp[ty - y0, tx] = 1
    for ty in range(y0, y1 + 1):
        for tx in range(max(0, x0 - rx), min(ntx, x1 + rx + 1)):
            if tmp[ty - y0, tx]:
                for k in range(max(0, ty - ry), min(nty, ty + ry + 1)):
                    out[k, tx] = 1
    return out


@njit(cache=True, error_model="numpy")
def blur_masks(cast_mask, reach):  # pragma: no cover - numba
    """The tile masks of :func:`form_image` for a kernel reaching ``reach`` tiles:
    (fg_mask, row_mask, row_read_mask, out_mask)."""
    row_mask = dilate_tiles(cast_mask, reach, 0)
    return (dilate_tiles(cast_mask, 3 * reach, 0), row_mask, dilate_tiles(row_mask, 0, 3 * reach),
            dilate_tiles(row_mask, 0, reach))


@njit(cache=True, error_model="numpy", inline="always")
def _run_end(mask_row, tx):  # pragma: no cover - numba
    """End (exclusive) of the run of set tiles of a mask row starting at ``tx``."""
    n = mask_row.shape[0]
    while tx < n and mask_row[tx]:
        tx += 1
    return tx


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _filter_span(src, xa, xb, n, kern, acc):  # pragma: no cover - numba
    """acc[x] += sum_j kern[j] src[reflect(x + j - r)] for x in [xa, xb) (src of length n)."""
    r = kern.shape[0] // 2
    ia = min(max(xa, r), xb)  # [ia, ib): every tap inside the line
    ib = max(min(xb, n - r), ia)
    m = ib - ia
    dst = acc[ia:ib]
    for j in range(2 * r + 1):
        kj = kern[j]
        sj = src[ia + j - r: ib + j - r]
        for x in range(m):  # (views from 0: numba then knows no index is negative, and vectorises)
            dst[x] += kj * sj[x]
    for x in range(xa, ia):
        for j in range(2 * r + 1):
            acc[x] += kern[j] * src[_reflect(x + j - r, n)]
    for x in range(ib, xb):
        for j in range(2 * r + 1):
            acc[x] += kern[j] * src[_reflect(x + j - r, n)]


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, error_model="numpy", inline="always")
def _mix64(z):  # pragma: no cover - numba
    """SplitMix64 output function."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _expose_row(row, y, W, nq, noisy, key, table, fw, rn2, gain, black, z, out_row):  # pragma: no cover - numba
    """Row ``y`` of mean radiance ``row`` (W values) to DN in ``out_row``: electrons
    max(mean, 0) * full_well plus N(0, electrons + read_noise^2) when ``noisy`` (deviates
    from ``table`` by SplitMix64 of ``key`` and the pixel index, four pixels per draw, into
    the scratch ``z`` of 4 ceil(W / 4) values; zeros when not ``noisy``), rounded, saturated.
    One definition for :func:`_form_band` and :func:`expose_mean` (the same image from both)."""
    zero = np.float32(0.0)
    top = np.float32(255.0)
    if noisy:
        base = np.uint64(key) + np.uint64(y) * np.uint64(nq) * _GOLDEN
        for q in range(nq):
            h = _mix64(base + np.uint64(q) * _GOLDEN)
            z[4 * q] = table[np.int64(h & np.uint64(0xFFFF))]
            z[4 * q + 1] = table[np.int64((h >> np.uint64(16)) & np.uint64(0xFFFF))]
            z[4 * q + 2] = table[np.int64((h >> np.uint64(32)) & np.uint64(0xFFFF))]
            z[4 * q + 3] = table[np.int64(h >> np.uint64(48))]
    for x in range(W):
        e = max(row[x], zero) * fw
        e += z[x] * math.sqrt(e + rn2)
        dn = min(max(e * gain + black, zero), top)
        out_row[x] = np.uint8(np.rint(dn))


@njit(cache=True, fastmath=True, error_model="numpy")
def _form_band(ty0, ty1, tile_start, tile_prims, cast_mask, fg_mask, row_mask, row_read_mask, out_mask,
               kind, obj, prm, nobj, mats, grid, step, origin, fx, light, background, vig, kern, still,
               still_scale, static_obj, full_well, read_noise, black_level, noisy, key, table, out_u8,
               out_f32):  # pragma: no cover - numba
    """Tile rows [ty0, ty1) of the image (see :func:`form_image`).

    Per tile row: cast its tiles of ``cast_mask`` into a one-tile-row buffer of the
    foreground (radiance - background) * vig, zero elsewhere in ``fg_mask``; filter it along
    x in ``row_mask`` into a ring of 2 reach + 1 tile rows (zero elsewhere in
    ``row_read_mask``); once the rows a kernel radius below are in, form the tile row a
    reach above: ``still_scale * still`` (the blurred image of what the cast tiles leave
    out: background * blurred vignette, or a precomputed static layer with the object
    ``static_obj`` in it) plus the filter along y in ``out_mask``,
    then either (``out_f32`` of full size) that mean radiance, or (``out_u8``) electrons
    max(mean, 0) * full_well plus N(0, electrons + read_noise^2) when ``noisy`` (deviates:
    table[16 bits of SplitMix64(key + index)], four pixels per draw), to DN (255 /
    full_well per electron plus the black level), rounded to nearest and saturated."""
    H, W = still.shape
    nty, ntx = cast_mask.shape
    tile = TILE
    r = kern.shape[0] // 2
    reach = (r + tile - 1) // tile
    S = 2 * reach + 1
    to_u8 = out_u8.shape[0] == H
    ss = np.float32(still_scale)
    fw = np.float32(full_well)
    rn2 = np.float32(read_noise * read_noise)
    gain = np.float32(255.0 / full_well)
    black = np.float32(black_level)
    nq = (W + 3) // 4
    D, BS, BT, BN, COL, WK, NEW, TMP, IDX, slow, present, order = _scratch(nobj, tile)
    fgs = np.empty((tile, W), np.float32)
    ring = np.empty((S, tile, W), np.float32)
    row = np.zeros(4 * nq, np.float32)
    z = np.zeros(4 * nq, np.float32)
    for tc in range(max(0, ty0 - reach), min(nty, ty1 + reach) + reach):
        if tc < min(nty, ty1 + reach):
            yc0 = tc * tile
            nr = min(tile, H - yc0)
            for tx in range(ntx):
                if cast_mask[tc, tx]:
                    _cast_tile(tc, tx, tile, W, H, tile_start, tile_prims, kind, obj, prm, mats, grid,
                               step, origin, fx, light, background, vig, 1, static_obj, fgs, yc0,
                               D, BS, BT, BN, COL, WK, NEW, TMP, IDX, slow, present, order)
                elif fg_mask[tc, tx]:
                    fgs[:nr, tx * tile: min(W, (tx + 1) * tile)] = 0.0
            slot = ring[tc % S]
            for rr in range(nr):
                tx = 0
                while tx < ntx:
                    if row_mask[tc, tx]:
                        te = _run_end(row_mask[tc], tx)
                        xa, xb = tx * tile, min(W, te * tile)
                        slot[rr, xa:xb] = 0.0
                        _filter_span(fgs[rr], xa, xb, W, kern, slot[rr])
                        tx = te
                    else:
                        if row_read_mask[tc, tx]:
                            slot[rr, tx * tile: min(W, (tx + 1) * tile)] = 0.0
                        tx += 1
        to = tc - reach
        if to < ty0 or to >= ty1:
            continue
        for y in range(to * tile, min(H, (to + 1) * tile)):
            for x in range(W):
                row[x] = ss * still[y, x]
            tx = 0
            while tx < ntx:
                if not out_mask[to, tx]:
                    tx += 1
                    continue
                te = _run_end(out_mask[to], tx)
                xa, xb = tx * tile, min(W, te * tile)
                dst = row[xa:xb]
                for j in range(2 * r + 1):
                    kj = kern[j]
                    yy = _reflect(y - r + j, H)
                    src = ring[(yy // tile) % S, yy % tile, xa:xb]
                    for x in range(xb - xa):
                        dst[x] += kj * src[x]
                tx = te
            if not to_u8:
                for x in range(W):
                    out_f32[y, x] = row[x]
                continue
            _expose_row(row, y, W, nq, noisy, key, table, fw, rn2, gain, black, z, out_u8[y])


@njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def form_image(bands, tile_start, tile_prims, cast_mask, fg_mask, row_mask, row_read_mask, out_mask, kind, obj,
               prm, nobj, mats, grid, step, origin, fx, light, background, vig, kern, still, still_scale,
               static_obj, full_well, read_noise, black_level, noisy, key, table, out_u8,
               out_f32):  # pragma: no cover - numba
    """The image, band of tile rows by band in parallel (``bands``: tile-row bounds, one
    per work unit; see :func:`_form_band`)."""
    for b in prange(bands.shape[0] - 1):
        _form_band(bands[b], bands[b + 1], tile_start, tile_prims, cast_mask, fg_mask, row_mask, row_read_mask,
                   out_mask, kind, obj, prm, nobj, mats, grid, step, origin, fx, light, background, vig, kern,
                   still, still_scale, static_obj, full_well, read_noise, black_level, noisy, key, table,
                   out_u8, out_f32)


@njit(cache=True, error_model="numpy", nogil=True)
def form_image_serial(bands, tile_start, tile_prims, cast_mask, fg_mask, row_mask, row_read_mask, out_mask, kind,
                      obj, prm, nobj, mats, grid, step, origin, fx, light, background, vig, kern, still,
                      still_scale, static_obj, full_well, read_noise, black_level, noisy, key, table,
                      out_u8, out_f32):  # pragma: no cover - numba
    """:func:`form_image` in the calling thread (small images: no threads to wake)."""
    for b in range(bands.shape[0] - 1):
        _form_band(bands[b], bands[b + 1], tile_start, tile_prims, cast_mask, fg_mask, row_mask, row_read_mask,
                   out_mask, kind, obj, prm, nobj, mats, grid, step, origin, fx, light, background, vig, kern,
                   still, still_scale, static_obj, full_well, read_noise, black_level, noisy, key, table,
                   out_u8, out_f32)


@njit(cache=True, fastmath=True, error_model="numpy", nogil=True)
def expose_mean(mean, full_well, read_noise, black_level, noisy, key, table, out_u8):  # pragma: no cover - numba
    """An 8-bit image into ``out_u8`` (H, W) from the mean radiance ``mean`` (H, W) float32 that
    :func:`form_image` gives into its ``out_f32``: the noise and quantisation of its ``out_u8``
    path, the same deviates for the same ``key``, so the same image as :func:`form_image` with
    ``out_u8``, at the cost of the exposure alone (a scene that has not moved is not cast again)."""
    H, W = mean.shape
    nq = (W + 3) // 4
    fw = np.float32(full_well)
    rn2 = np.float32(read_noise * read_noise)
    gain = np.float32(255.0 / full_well)
    black = np.float32(black_level)
    z = np.zeros(4 * nq, np.float32)
    for y in range(H):
        _expose_row(mean[y], y, W, nq, noisy, key, table, fw, rn2, gain, black, z, out_u8[y])
