"""The photometric tare's band: every pixel near a rod, each on its nearest segment (its
displacement interpolated there)."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from model.estimation import photometric as ph
from model.estimation._image_kernels import nearest_segments

H, W = 120, 160


def _polyline(n: int = 120) -> np.ndarray:
    """One rod's image centreline (1, n, 2): a gentle arc across the crop, 1 px a segment."""
    s = np.linspace(0.0, 1.0, n)
    x = 20.0 + 120.0 * s
    y = 60.0 + 25.0 * np.sin(2.5 * s)
    return np.stack([x, y], -1)[None]


def test_nearest_segments_is_the_brute_force_nearest_of_the_rods_selected_segments():
    rng = np.random.default_rng(7)
    pix = np.concatenate([_polyline(), _polyline() + [0.0, 30.0]])  # two rods
    seg_ok = np.ones((2, pix.shape[1] - 1), bool)
    seg_ok[0, 40:50] = False  # a lost part
    M = pix.shape[1]
    rod = rng.integers(0, 2, 400)
    m0 = rng.integers(0, M - 1, 400)
    pts = pix[rod, m0] + rng.normal(0.0, 3.0, (400, 2))
    guess = rod * (M - 1) + np.clip(m0 + rng.integers(-8, 9, 400), 0, M - 2)  # a label a few segments off
    seg, t, d = nearest_segments(pts, guess, pix, seg_ok, reach=64)
    for k in range(0, 400, 7):
        a, b = pix[rod[k], :-1][seg_ok[rod[k]]], pix[rod[k], 1:][seg_ok[rod[k]]]
        ab = b - a
        tt = np.clip(np.sum((pts[k] - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
        dist = np.linalg.norm(pts[k] - (a + tt[:, None] * ab), axis=-1)
        assert abs(d[k] - dist.min()) < 1e-9
        assert seg[k] // (M - 1) == rod[k]  # its own rod
        assert seg_ok[rod[k], seg[k] % (M - 1)]
        r, m = divmod(int(seg[k]), M - 1)
        foot = pix[r, m] + t[k] * (pix[r, m + 1] - pix[r, m])
        assert abs(np.linalg.norm(pts[k] - foot) - d[k]) < 1e-9


def _scene(shift_px: float, texture: float, rng: np.random.Generator):
    """A bright rod 3 px wide over a background (a level plus ``texture`` DN of fabric-like
    noise, blurred), the rod moved by ``shift_px`` across it (+y), the optics' blur on both."""
    bg = 30.0 + texture * cv2.GaussianBlur(rng.normal(0.0, 1.0, (H, W)), (0, 0), 1.5)
    pix = _polyline()

    def image(dy: float) -> np.ndarray:
        cover = np.zeros((H * 8, W * 8), np.uint8)
        pts = np.round((pix[0] + [0.0, dy]) * 8 * 16).astype(np.int32)
        cv2.polylines(cover, [pts], False, 255, 3 * 8, cv2.LINE_8, 4)
        a = cv2.resize(cover.astype(np.float64) / 255.0, (W, H), interpolation=cv2.INTER_AREA)
        img = (1.0 - a) * bg + a * 150.0
        return cv2.GaussianBlur(img, (0, 0), 0.8)

    return pix, image(0.0), image(shift_px)


def _band(pix, ref):
    view = SimpleNamespace(camera=SimpleNamespace(width=W, height=H), grey=ref)
    return ph._band(view, pix, np.ones(pix.shape[:2], bool), np.full(pix.shape[:2], 1.5), 3.0)


def _fit_shift(band, pix, loaded) -> float:
    """Gauss-Newton on one displacement (every node moved the same across, +y)."""
    M, n = pix.shape[1], pix.shape[0] * pix.shape[1]
    dD = np.zeros((n, 2, 1))
    dD[:, 1, 0] = 1.0
    observed = loaded[band.yx]
    u = 0.0
    for _ in range(12):
        D = np.zeros((n, 2))
        D[:, 1] = u
        e, J = np.empty(band.t.size), np.empty((band.t.size, 1))
        ph._residuals(band.xy, band.seg, band.t, M, D, dD, band.ref, band.gx, band.gy, band.origin, observed, e, J)
        u -= float(J[:, 0] @ e) / float(J[:, 0] @ J[:, 0])
    return u


def test_the_band_holds_every_pixel_within_its_reach_on_its_nearest_segment():
    rng = np.random.default_rng(1)
    pix, ref, _ = _scene(0.0, 12.0, rng)
    band = _band(pix, ref)
    # the rod's segments are 1 px long and its band's lines 11 px wide: a pixel's drawn label
    # is a segment up to 5 along, whose end is farther than the band reaches
    s = np.linspace(0.0, pix.shape[1] - 1, 20 * pix.shape[1])
    dense = np.stack([np.interp(s, np.arange(pix.shape[1]), pix[0, :, i]) for i in (0, 1)], -1)
    grid = np.stack(np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float)), -1).reshape(-1, 2)
    d = cKDTree(dense).query(grid)[0]
    inside = d <= 1.5 + 3.0 - 0.02  # (dense sampling: the distance to within 0.02 px)
    held = np.zeros(H * W, bool)
    held[band.yx[0] * W + band.yx[1]] = True
    assert held[inside].all()
    assert not held[d > 1.5 + 3.0 + 0.02].any()
    # each pixel's foot on its segment is its nearest point of the rod
    M = pix.shape[1]
    r, m = np.divmod(band.seg, M - 1)
    foot = pix[r, m] + band.t[:, None] * (pix[r, m + 1] - pix[r, m])
    k = np.flatnonzero(held)
    order = np.argsort(band.yx[0] * W + band.yx[1])
    np.testing.assert_allclose(np.linalg.norm(band.xy[order] - foot[order], axis=1), d[k], atol=0.02)


def test_the_band_finds_a_rods_shift_across_it():
    rng = np.random.default_rng(3)
    pix, ref, loaded = _scene(0.6, 0.0, rng)
    assert abs(_fit_shift(_band(pix, ref), pix, loaded) - 0.6) < 0.03


def _render(pix: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """A bright rod 3 px wide along ``pix`` (1, n, 2) over ``bg``, blurred by the optics."""
    cover = np.zeros((H * 8, W * 8), np.uint8)
    cv2.polylines(cover, [np.round(pix[0] * 8 * 16).astype(np.int32)], False, 255, 3 * 8, cv2.LINE_8, 4)
    a = cv2.resize(cover.astype(np.float64) / 255.0, (W, H), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur((1.0 - a) * bg + a * 150.0, (0, 0), 0.8)


def _fit_scale(band, pix, D_true, loaded, *, loaded_feet: bool) -> float:
    """Gauss-Newton on ``a`` in the displacement field ``a D_true``, the band's feet on the
    loaded centreline (``pix + a D_true``) or kept on the reference's."""
    M = pix.shape[1]
    D_flat = D_true.reshape(-1, 2)
    dD = np.ascontiguousarray(D_flat[:, :, None])
    observed = loaded[band.yx]
    a = 0.9
    for _ in range(15):
        D = np.ascontiguousarray(a * D_flat)
        seg, t = ph._loaded_feet(band, pix + a * D_true, D) if loaded_feet else (band.seg, band.t)
        e, J = np.empty(band.t.size), np.empty((band.t.size, 1))
        ph._residuals(band.xy, seg, t, M, D, dD, band.ref, band.gx, band.gy, band.origin, observed, e, J)
        a -= float(J[:, 0] @ e) / float(J[:, 0] @ J[:, 0])
    return a


def test_the_warp_follows_the_rod_point_each_loaded_pixel_shows():
    """A displacement that slides along the rod and turns it (as a load does): each loaded
    pixel is mapped back through the displacement of the loaded rod's nearest point. Through
    the reference's nearest point instead, the warp is off by the rod's turn times the slide,
    and the load is read a few per cent wrong."""
    bg = np.full((H, W), 30.0)
    pix = _polyline()
    s = np.linspace(0.0, 1.0, pix.shape[1])[None, :, None]
    D_true = s * np.array([5.0, 4.0])  # 0 at the clamp, (5, 4) px at the tip: a slide and a turn
    ref, loaded = _render(pix, bg), _render(pix + D_true, bg)
    band = _band(pix, ref)
    followed = _fit_scale(band, pix, D_true, loaded, loaded_feet=True)
    kept = _fit_scale(band, pix, D_true, loaded, loaded_feet=False)
    assert abs(followed - 1.0) < 0.01  # (this crop's rod, 3 px wide, is read to 1 % when it only moves across)
    assert abs(kept - 1.0) > 0.02  # the reference's feet: the error the loaded ones remove
