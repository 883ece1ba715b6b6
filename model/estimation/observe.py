"""Observed images: validation and the preprocessing both estimators share.

An :class:`Observation` holds, per camera, the grey image (float32), its background
level and noise, and a coarse (1/``COARSE``) binary mask of the *thin* bright structures
(the rods: bright pixels minus the morphological opening that keeps the thick arms and
the sphere) with its distance transform (made when a stage first asks for it), for the coarse
geometric stage, the global search and the MI ROI.
Images come one per camera, in the calibration's order; colour is converted to grey.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import math

import cv2
import numpy as np

from ..imaging.camera import Camera
from ..errors import InvalidRequest

MAX_COARSE = 4
"""Largest downsampling factor of the coarse mask and its distance transform; the factor
is chosen so the rods stay about two coarse pixels wide (4 at 2560 x 1920, 0.1 mm/px)."""
ROD_DIAMETER = 0.001
"""Nominal rod diameter used to size the preprocessing [m] (design.md)."""


def coarse_factor(camera: Camera) -> int:
    """Downsampling of the coarse stage: the rods' expected width in pixels / 2, in [1, 4]."""
    distance = float(np.linalg.norm(camera.center_world))
    rod_px = camera.fx * ROD_DIAMETER / max(distance, 1e-3)
    return int(np.clip(int(rod_px / 2.0), 1, MAX_COARSE))
MIN_CONTRAST = 20.0
"""Required brightness of the rods above the background [DN], else the image is refused."""


@dataclass(frozen=True, eq=False)
class View:
    """One camera's preprocessed image."""

    camera: Camera
    grey: np.ndarray = field(repr=False)
    """(H, W) grey levels [DN]: the 8-bit input itself (not copied), else float32."""
    background: float
    """Median grey level of the image [DN]."""
    noise: float
    """Robust standard deviation of the background [DN]."""
    threshold: float
    """Grey level separating rods from background [DN]."""
    coarse_mask: np.ndarray = field(repr=False)
    """(H/coarse, W/coarse) uint8 0/1: thin bright structures (rods)."""
    coarse: int
    """Downsampling factor of the coarse images."""
    rod_pixels: np.ndarray = field(repr=False)
    """(K, 2) full-resolution pixel coordinates of (subsampled) coarse rod pixels."""
    coarse_bright: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.uint8), repr=False)
    """(H/coarse, W/coarse) uint8 0/1: every bright structure (rods, arms, sphere, anything
    else), for the check of foreign objects."""

    # The distance transform and its gradient are made when first asked for: the coarse
    # stage and the global search use them, a tracked frame that starts on the rods does
    # not (3 to 4 ms a camera at 2560 x 1920).
    @cached_property
    def coarse_dt(self) -> np.ndarray:
        """Distance to the nearest coarse_mask pixel, in full-resolution pixels, float32."""
        if self.coarse_mask.size == 0:
            return np.zeros((0, 0), np.float32)
        dt = cv2.distanceTransform((1 - self.coarse_mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
        return dt.astype(np.float32) * self.coarse

    @cached_property
    def coarse_dt_grad(self) -> np.ndarray:
        """(2, h, w) gradient of coarse_dt per full-resolution pixel (d/du, d/dv)."""
        dt = self.coarse_dt
        if dt.size == 0:
            return np.zeros((2, 0, 0), np.float32)
        gx = cv2.Sobel(dt, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / (8.0 * self.coarse))
        gy = cv2.Sobel(dt, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / (8.0 * self.coarse))
        return np.stack([gx, gy])

    @cached_property
    def near_rods(self) -> np.ndarray:
        """(H/coarse, W/coarse) uint8 0/1: coarse pixels whose centre lies within
        :data:`NEAR_RODS_PX` full-resolution pixels of a coarse_mask pixel's (the fit's "does
        the model start on the rods?" test, without a distance transform)."""
        if self.coarse_mask.size == 0:
            return self.coarse_mask
        r = NEAR_RODS_PX / self.coarse
        k = 2 * int(math.floor(r)) + 1
        yy, xx = np.mgrid[:k, :k] - k // 2
        disk = ((xx * xx + yy * yy) <= r * r).astype(np.uint8)
        return cv2.dilate(self.coarse_mask, disk)


NEAR_RODS_PX = 6.0
"""A model node this close to the observed rods [full-resolution px] is on them."""


@dataclass(frozen=True, eq=False)
class Observation:
    """Preprocessed images of all cameras, ready for the estimators."""

    views: tuple[View, ...]

    @property
    def cameras(self) -> tuple[Camera, ...]:
        return tuple(v.camera for v in self.views)


def as_grey(image: np.ndarray, where: str) -> np.ndarray:
    """A 2-D uint8/float image from grey or colour input; refuses NaN and bad shapes."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2:
        raise InvalidRequest(f"{where}: expected a grey or colour image, got shape {img.shape}")
    if img.dtype.kind == "f" and not np.all(np.isfinite(img)):
        raise InvalidRequest(f"{where}: contains NaN or infinity")
    if img.dtype == np.uint16:
        img = (img / 257.0).astype(np.float32)
    return img


def percentiles(values: np.ndarray, q) -> np.ndarray:
    """``np.percentile(values, q)`` (its linear rule); 8-bit values through their histogram.

    An 8-bit image's levels are 256 integers: the order statistics come from a cumulative
    histogram in one pass, where ``np.percentile`` partitions the array once per percentile
    (1 ms for a coarse image's quarter; the preprocessing takes four of them a frame)."""
    v = np.asarray(values)
    qs = np.atleast_1d(np.asarray(q, dtype=np.float64))
    if v.dtype != np.uint8 or v.size == 0:
        return np.percentile(v, qs)
    cum = np.cumsum(np.bincount(v.ravel(), minlength=256))
    rank = qs / 100.0 * (v.size - 1)
    lo = np.floor(rank)
    a = np.searchsorted(cum, lo, side="right").astype(np.float64)
    b = np.searchsorted(cum, np.minimum(lo + 1, v.size - 1), side="right").astype(np.float64)
    return a + (b - a) * (rank - lo)


def robust_spread(values: np.ndarray) -> float:
    """1.4826 times the median absolute deviation (a normal law's sigma); 8-bit values through
    :func:`percentiles`: their deviations in half levels are integers again, those past 255
    held at 255 (a median below the clip is unchanged by it)."""
    v = np.asarray(values)
    if v.dtype != np.uint8:
        return 1.4826 * float(np.median(np.abs(v - np.median(v))))
    med = float(percentiles(v, 50.0)[0])
    dev = np.abs(2 * v.astype(np.int16) - int(round(2 * med)))
    return 1.4826 * 0.5 * float(percentiles(np.minimum(dev, 255).astype(np.uint8), 50.0)[0])


MIN_ROD_PIECE_M = 0.006
"""Shortest piece of rod the coarse mask keeps [m at the robot]: screw heads, highlights of the
fabric's weave and other small bright spots are shorter."""


def rod_mask(small: np.ndarray, rod_px: float, noise: float, min_length_px: float) -> np.ndarray:
    """Bright thin lines of a (coarse) grey image: the rods, and little else of a lab's scene.

    Three tests, each against what a lab puts beside the rods (issue 22):

    - a white top-hat (the image minus its opening by a disk of three rod widths): the
      backdrop's folds, the light's gradient and everything wider than a rod (servo bodies,
      the sphere, the arms, objects on the table) are taken away with the local background;
    - a ridge across the line's normal (the Hessian's most negative eigenvector at the rod's
      scale): both sides a rod width and a half away darker than the centre by the threshold
      and by 60 % of its level, which a step (the bright side of an object's edge), a broad
      highlight and a line wider than a rod (a cable, a finger's rim) do not pass;
    - pieces at least ``min_length_px`` long (a window of that size holds half of such a line
      at least): screw heads, the weave's bright spots and specks of noise are shorter.

    The threshold is 6 times the top-hat's robust spread over the image (the backdrop's
    texture and the noise together), at least 5 noise sigmas. Hand-written from OpenCV's
    filters: OpenCV has no ridge detector of this kind (its ximgproc is not in the wheel).
    """
    k = int(2 * round(1.5 * max(rod_px, 1.0)) + 1)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    if small.dtype == np.uint8:  # an 8-bit image's block means come as 8 bits: its opening 3x faster
        top8 = cv2.subtract(small, cv2.morphologyEx(small, cv2.MORPH_OPEN, disk))
        spread = robust_spread(top8[::4, ::4])
        top = top8.astype(np.float32)
    else:
        img = small.astype(np.float32, copy=False)
        top = cv2.subtract(img, cv2.morphologyEx(img, cv2.MORPH_OPEN, disk))
        spread = robust_spread(top[::4, ::4])
    sig = max(0.45 * rod_px, 0.7)
    blurred = cv2.GaussianBlur(top, (0, 0), sig)
    thr = max(6.0 * spread, 5.0 * noise, 2.0)
    # the curvature and the side test only where the top-hat is bright (a few % of the pixels;
    # OpenCV's list of them, in np.nonzero's order, 10x faster)
    found = cv2.findNonZero((blurred > thr).view(np.uint8))
    mask = np.zeros(top.shape, np.uint8)
    if found is None:
        return mask
    xs, ys = found.reshape(-1, 2).T
    dxx = cv2.Sobel(blurred, cv2.CV_32F, 2, 0, ksize=3)[ys, xs]
    dyy = cv2.Sobel(blurred, cv2.CV_32F, 0, 2, ksize=3)[ys, xs]
    dxy = cv2.Sobel(blurred, cv2.CV_32F, 1, 1, ksize=3)[ys, xs]
    half_diff = np.sqrt(0.25 * (dxx - dyy) ** 2 + dxy * dxy)
    lam1 = 0.5 * (dxx + dyy) - half_diff  # the most negative curvature (across a bright line)
    nx, ny = dxy, lam1 - dxx  # its eigenvector: the line's normal
    flat = (np.abs(nx) + np.abs(ny)) < 1e-12
    nx = np.where(flat, 1.0, nx)
    ny = np.where(flat, 0.0, ny)
    norm = np.sqrt(nx * nx + ny * ny)
    d = 1.5 * max(1.0, rod_px) + 0.5
    # both sides at the nearest pixel (a rod and a half away, a pixel either way does not
    # change the test; bilinear samples of the 10k candidates cost a third of the mask)
    h, w = blurred.shape
    sx = np.rint(d * nx / norm).astype(np.int64)
    sy = np.rint(d * ny / norm).astype(np.int64)
    side = np.maximum(blurred[np.clip(ys + sy, 0, h - 1), np.clip(xs + sx, 0, w - 1)],
                      blurred[np.clip(ys - sy, 0, h - 1), np.clip(xs - sx, 0, w - 1)])
    centre = blurred[ys, xs]
    ridge = centre - side
    # a rod's sides are dark a rod width and a half away; a cable or a finger's rim is still bright there
    keep = (ridge > thr) & (lam1 < 0) & (top[ys, xs] > thr) & (ridge > 0.6 * centre)
    mask[ys[keep], xs[keep]] = 1
    # long pieces only: a line through a window of the minimum length fills about that length
    # times its width; a screw head or a speck a few pixels (a box filter: connected components
    # cost ten times more at this size)
    L = max(3, int(round(min_length_px)) | 1)
    count = cv2.boxFilter(mask, cv2.CV_32F, (L, L), normalize=False)
    width = max(1.0, 0.8 * rod_px)
    return (mask & (count >= 0.5 * L * width)).astype(np.uint8)


def prepare_view(image: np.ndarray, camera: Camera, where: str = "image", *, coarse: bool = True) -> View:
    """Validate one image against its camera and preprocess it; ``coarse=False`` skips the
    coarse mask and distance transform (a tared force fit needs neither)."""
    img = as_grey(image, where)
    if img.shape != (camera.height, camera.width):
        raise InvalidRequest(
            f"{where}: size {img.shape[1]}x{img.shape[0]} does not match camera {camera.name!r} "
            f"({camera.width}x{camera.height})"
        )
    COARSE = coarse_factor(camera)
    grey = img if img.dtype == np.uint8 else img.astype(np.float32, copy=False)  # no copy of 8-bit input
    # exact COARSE x COARSE block means (the image cropped to a multiple of COARSE): the
    # coarse pixel centres map to full resolution as COARSE (u + 0.5) - 0.5 exactly, and
    # OpenCV's area resampling at an integer factor is ~3x faster than at a fractional one
    hc, wc = camera.height // COARSE, camera.width // COARSE
    if coarse:
        small_raw = cv2.resize(grey[: hc * COARSE, : wc * COARSE], (wc, hc), interpolation=cv2.INTER_AREA)
        small = small_raw.astype(np.float32)
        sub = small_raw[::2, ::2]
    else:  # the levels alone (a tared force needs no coarse image): as many pixels, no resampling (8 ms)
        sub = grey[COARSE // 2: hc * COARSE: 2 * COARSE, COARSE // 2: wc * COARSE: 2 * COARSE]
    background, peak = (float(v) for v in percentiles(sub, [50.0, 99.9]))
    rows = grey[::32, ::2]  # background noise from neighbour differences
    eight = rows.dtype == np.uint8
    d = np.diff(rows.astype(np.int16 if eight else np.float32), axis=1)
    dark = (rows[:, 1:] < background + 10.0) & (rows[:, :-1] < background + 10.0)
    step = np.abs(d[dark]).astype(np.uint8 if eight else np.float32)
    # neighbours 2 px apart: the blur does not correlate the noise (it is added after the blur)
    noise = max(1.4826 * float(percentiles(step, 50.0)[0]) / math.sqrt(2.0), 0.3) if dark.any() else 1.0
    if peak - background < MIN_CONTRAST:
        raise InvalidRequest(
            f"{where}: no bright rods on the background (contrast {peak - background:.1f} DN, "
            f"need {MIN_CONTRAST:.0f}): image black, overexposed or empty"
        )
    # rods are ~10 px wide at full resolution: at 1/4 they stay above a threshold of
    # background + 30 % of the contrast; the base (dark) stays below it
    threshold = background + max(0.3 * (peak - background), 8.0 * noise / COARSE)
    if not coarse:
        return View(camera=camera, grey=grey, background=background, noise=noise, threshold=threshold,
                    coarse_mask=np.zeros((0, 0), np.uint8), coarse=COARSE, rod_pixels=np.zeros((0, 2)))
    binary = (small > threshold).astype(np.uint8)
    distance = float(np.linalg.norm(camera.center_world))
    px_per_m = camera.fx / max(distance, 1e-3) / COARSE
    thin = rod_mask(small_raw, ROD_DIAMETER * px_per_m, noise / COARSE, MIN_ROD_PIECE_M * px_per_m)
    if thin.sum() < 10:
        raise InvalidRequest(f"{where}: no rod found in the image")
    found = cv2.findNonZero(thin)  # (K, 1, 2) x, y in row order, as np.nonzero's, 3x faster
    found = found.reshape(-1, 2) if found is not None else np.zeros((0, 2), np.int32)
    stride = max(1, len(found) // 600)
    pix = found[::stride].astype(np.float64)
    pix = COARSE * (pix + 0.5) - 0.5  # coarse pixel centre in full-resolution coordinates
    return View(camera=camera, grey=grey, background=background, noise=noise, threshold=threshold,
                coarse_mask=thin, coarse=COARSE, rod_pixels=pix, coarse_bright=binary)


def prepare(images, cameras, *, coarse: bool = True) -> Observation:
    """Validate and preprocess one image per camera (same order)."""
    cams = list(cameras)
    ims = list(images)
    if not cams:
        raise InvalidRequest("cameras: need at least one camera")
    if len(ims) != len(cams):
        raise InvalidRequest(f"images: expected {len(cams)} (one per camera), got {len(ims)}")
    return Observation(tuple(prepare_view(im, cam, f"images[{i}]", coarse=coarse) for i, (im, cam) in enumerate(zip(ims, cams))))


def sample_bilinear(img: np.ndarray, pts: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Bilinear samples of ``img`` at full-resolution pixels ``pts`` (..., 2), float64.

    The image is at 1/``scale`` resolution (OpenCV pixel-centre convention); points outside
    are clamped to the border. Exact weights (cv2.remap quantises them to 1/32 px, too
    coarse for the sub-pixel residuals).
    """
    p = np.asarray(pts, dtype=np.float64)
    h, w = img.shape[:2]
    u = np.clip((p[..., 0] + 0.5) / scale - 0.5, 0.0, w - 1.000001)
    v = np.clip((p[..., 1] + 0.5) / scale - 0.5, 0.0, h - 1.000001)
    i0 = u.astype(np.int64)
    j0 = v.astype(np.int64)
    fu = u - i0
    fv = v - j0
    a = img[j0, i0]
    b = img[j0, i0 + 1]
    c = img[j0 + 1, i0]
    d = img[j0 + 1, i0 + 1]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


def sample_bilinear_many(images: list[np.ndarray], pts: np.ndarray) -> list[np.ndarray]:
    """:func:`sample_bilinear` of several equally shaped images at the same points."""
    p = np.asarray(pts, dtype=np.float64)
    h, w = images[0].shape[:2]
    u = np.clip(p[..., 0], 0.0, w - 1.000001)
    v = np.clip(p[..., 1], 0.0, h - 1.000001)
    i0 = u.astype(np.int64)
    j0 = v.astype(np.int64)
    fu = u - i0
    fv = v - j0
    k = j0 * w + i0
    w00 = (1 - fu) * (1 - fv)
    w01 = fu * (1 - fv)
    w10 = (1 - fu) * fv
    w11 = fu * fv
    out = []
    for img in images:
        flat = img.reshape(-1)
        out.append(flat[k] * w00 + flat[k + 1] * w01 + flat[k + w] * w10 + flat[k + w + 1] * w11)
    return out
