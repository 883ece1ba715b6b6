"""Compiled inner loops of the geometric estimator's image side (Numba).

Loops that a tracked frame runs tens of times and that NumPy spends most of its time on
building temporaries for:

- :func:`profile_samples`: the grey levels along each node's normal, averaged over a strip
  of offsets along the rod's tangent, bilinear with exact weights (``cv2.remap`` quantises
  them to 1/32 px, too coarse for sub-pixel residuals). The arithmetic is that of
  :func:`.observe.sample_bilinear` in the same order, so the samples are the same numbers.
- :func:`segment_clearance`: each point's smallest distance to a set of segments, less a
  radius per segment (the node selection's "is another rod, an arm, near this node?").
- :func:`nearest_segments`: each band pixel's nearest centreline segment of its rod, from a
  first guess (the photometric band's drawn labels).

Hand-written: neither is a library call (OpenCV's remap quantises its weights, and SciPy has
no point-to-segments distance); NumPy forms a (points x segments) array for each.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _profile_samples(img, pix, normals, s, strip, out):  # pragma: no cover - numba
    h, w = img.shape
    K = pix.shape[0]
    S = s.shape[0]
    umax = w - 1.000001
    vmax = h - 1.000001
    for k in range(K):
        nx = normals[k, 0]
        ny = normals[k, 1]
        tx = ny  # the tangent (n_y, -n_x), as edge_offsets forms it
        ty = -nx
        for j in range(S):
            acc = 0.0
            for o in strip:
                x = (pix[k, 0] + o * tx) + s[j] * nx
                y = (pix[k, 1] + o * ty) + s[j] * ny
                u = min(max((x + 0.5) / 1.0 - 0.5, 0.0), umax)
                v = min(max((y + 0.5) / 1.0 - 0.5, 0.0), vmax)
                i0 = int(u)
                j0 = int(v)
                fu = u - i0
                fv = v - j0
                a = float(img[j0, i0])
                b = float(img[j0, i0 + 1])
                c = float(img[j0 + 1, i0])
                d = float(img[j0 + 1, i0 + 1])
                acc = acc + ((a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv)
            out[k, j] = acc / strip.shape[0]


def profile_samples(img: np.ndarray, pix: np.ndarray, normals: np.ndarray, s: np.ndarray,
                    strip) -> np.ndarray:
    """(K, S) mean grey level over the ``strip`` offsets [px] along each node's tangent, at the
    positions ``pix + s * normal`` (``pix``, ``normals`` (K, 2); ``s`` (S,) [px]), float64."""
    pix = np.ascontiguousarray(pix, dtype=np.float64)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    out = np.empty((pix.shape[0], len(s)), np.float64)
    if pix.shape[0]:
        _profile_samples(np.ascontiguousarray(img), pix, normals, np.ascontiguousarray(s, dtype=np.float64),
                         np.asarray(strip, dtype=np.float64), out)
    return out


@njit(cache=True, nogil=True)
def _segment_clearance(p, a, b, radius, out):  # pragma: no cover - numba
    for k in range(p.shape[0]):
        best = np.inf
        px = p[k, 0]
        py = p[k, 1]
        for i in range(a.shape[0]):
            dx = b[i, 0] - a[i, 0]
            dy = b[i, 1] - a[i, 1]
            ll = max(dx * dx + dy * dy, 1e-12)
            t = ((px - a[i, 0]) * dx + (py - a[i, 1]) * dy) / ll
            t = min(max(t, 0.0), 1.0)
            ex = px - (a[i, 0] + t * dx)
            ey = py - (a[i, 1] + t * dy)
            d = np.sqrt(ex * ex + ey * ey) - radius[i]
            if d < best:
                best = d
        out[k] = best


def segment_clearance(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(K,) the smallest ``distance(point, segment a_i -> b_i) - radius_i`` over the segments
    (``points`` (K, 2), ``a``, ``b`` (S, 2), ``radius`` (S,)); inf without segments."""
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.empty(p.shape[0], np.float64)
    _segment_clearance(p, np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 2),
                       np.ascontiguousarray(b, dtype=np.float64).reshape(-1, 2),
                       np.ascontiguousarray(np.broadcast_to(radius, (np.shape(a)[0],)), dtype=np.float64), out)
    return out


@njit(cache=True, nogil=True)
def _nearest_segments(p, seg0, pix, M, seg_ok, reach, seg_out, t_out, d_out):  # pragma: no cover - numba
    for k in range(p.shape[0]):
        px = p[k, 0]
        py = p[k, 1]
        r = seg0[k] // (M - 1)
        m0 = seg0[k] % (M - 1)
        best = np.inf
        best_m = m0
        best_t = 0.0
        for m in range(max(0, m0 - reach), min(M - 1, m0 + reach + 1)):
            if not seg_ok[r, m]:
                continue
            ax = pix[r, m, 0]
            ay = pix[r, m, 1]
            dx = pix[r, m + 1, 0] - ax
            dy = pix[r, m + 1, 1] - ay
            t = ((px - ax) * dx + (py - ay) * dy) / max(dx * dx + dy * dy, 1e-12)
            t = min(max(t, 0.0), 1.0)
            ex = px - (ax + t * dx)
            ey = py - (ay + t * dy)
            d = ex * ex + ey * ey
            if d < best:
                best = d
                best_m = m
                best_t = t
        seg_out[k] = r * (M - 1) + best_m
        t_out[k] = best_t
        d_out[k] = np.sqrt(best)


def nearest_segments(points: np.ndarray, seg0: np.ndarray, pix: np.ndarray, seg_ok: np.ndarray,
                     reach: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's nearest selected segment of its own rod, searched within ``reach``
    segments of a first guess ``seg0`` (a global index ``r (M - 1) + m``, e.g. a thick line's
    label, which the last segment drawn over a pixel wins): the segment, the foot's position
    ``t`` along it and the distance [px]. ``pix`` (R, M, 2) the centrelines' image points,
    ``seg_ok`` (R, M - 1) the selected segments."""
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    n = p.shape[0]
    seg, t, d = np.empty(n, np.int64), np.empty(n, np.float64), np.empty(n, np.float64)
    if n:
        _nearest_segments(p, np.ascontiguousarray(seg0, dtype=np.int64), np.ascontiguousarray(pix, dtype=np.float64),
                          int(pix.shape[1]), np.ascontiguousarray(seg_ok), int(reach), seg, t, d)
    return seg, t, d
