"""The synthetic twin: a "true" TriRod and true cameras, and realistic images of them.

No physical robot is at hand, so the project scores its estimators on a twin whose
parameters differ from the nominal model by one draw of the fixed perturbation spread of
design.md section 8 (uniform within the stated bounds):

====================  =============================  ===================================
quantity              spread                         where
====================  =============================  ===================================
Young's modulus       +-3 %                          ``youngs_modulus``
rod diameter          +-1 %                          ``rod_diameter`` (common to the rods)
rod length            +-0.3 mm per rod               ``rod_length_offsets``
joint offsets         +-0.5 deg per joint            ``joint_offsets``
attachment points     +-0.2 mm per axis              ``base_offsets``, ``attachment_offsets``
platform mass         +-5 %                          ``platform_mass``
camera extrinsics     +-0.05 deg, +-0.2 mm per axis  rotation in the camera frame, centre
focal length          +-0.2 %                        fx and fy together, per camera
====================  =============================  ===================================

Image formation (:func:`render_radiance`, :func:`expose`): every pixel's viewing ray is
cast against the true geometry (rod and arm tubes as chains of capsules, the sphere, the
base cylinder). Each part contributes its area coverage of the pixel from the analytic
signed distance between the ray and the part (``clip(d + 0.5, 0, 1)`` in pixels, the
area of a straight edge crossing the pixel), and the parts are composited front to back by
depth, so occlusion and the true rod diameter's anti-aliasing are exact up to edge
curvature within a pixel. Shading: Lambert plus a Blinn-Phong highlight from one key
light, which draws the specular stripe along each polished rod. Then natural vignetting
(cos^4 of the ray angle, scaled), Gaussian blur (sigma drawn in 0.7 to 1.5 px per camera),
Poisson shot noise plus Gaussian read noise in electrons, and 8-bit quantisation.

A second, named image formation (``make_twin(seed, formation="matte")``, :data:`FORMATIONS`)
draws the same robot and cameras otherwise, to score the estimators on images they were not
tuned on: a defocus pillbox on top of a weak Gaussian blur, no specular stripe (matte rods
and arms), the sphere drawn flat (uniform, unshaded), a brighter background, more noise and
another lamp.

The ray caster is a small Numba kernel: OpenCV rasterises polygons but has no
depth-ordered, anti-aliased shading of 3-D primitives.

Two paths form these images (docs/twin.md). The default one (:mod:`._twin_fast`) starts
from a per-camera static layer (background and base, blurred once: blur is linear), casts
rays only in the 8 x 8 px tiles that the moving parts' projected outlines reach, blurs
only near them and forms noise and 8-bit levels in the same pass; an image pair at
2560 x 1920 takes some tens of milliseconds. ``reference=True`` selects the first
implementation (rays in every 16 px tile of each primitive's box, golden-section search
for the base, full-image blur, numpy's normal sampler), kept as the slow reference that
the tests compare the fast path with: the same radiance to 1e-3 of full scale before
noise, the same noise law after. Both shade the base's rim pixels with the face turned
to the camera and a joint of two capsules with the first of them (ties that the first
version left to rounding).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numba
import numpy as np
from numba import njit, prange

from . import _twin_fast as fast
from .camera import Camera, camera_to_dict, default_cameras, with_pose
from ..mechanics.config import DEFAULT_CONFIG, RobotConfig, to_dict
from ..errors import InvalidRequest
from ..tolerances import DESIGN_SPREAD
from .render import BASE_HEIGHT, Scene, _base_outline, _sphere_outline, scene_from_equilibrium

SPREAD = DESIGN_SPREAD
"""Perturbation half ranges (design.md section 8; :data:`model.tolerances.DESIGN_SPREAD`)."""
BLUR_SIGMA_RANGE = (0.7, 1.5)


@dataclass(frozen=True)
class Optics:
    """Image formation of one simulated camera (noise in electrons, levels 0..1 = white)."""

    blur_sigma: float = 1.0
    """Gaussian point-spread sigma [px]."""
    vignetting: float = 0.8
    """Fraction of the natural cos^4 fall-off applied (0: none, 1: full)."""
    full_well: float = 6000.0
    """Electrons at radiance 1 (white, 255 DN)."""
    read_noise: float = 6.0
    """Read noise [e-], Gaussian."""
    black_level: float = 3.0
    """Offset added before quantisation [DN]."""
    light_dir: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Direction towards the key light, world frame (normalised on use)."""
    defocus_px: float = 0.0
    """Radius of a defocus pillbox (uniform disk) applied after the Gaussian [px]; 0: none."""
    background: float = 0.015
    """Radiance of the empty background (:data:`BACKGROUND`, black velvet, by default)."""


@dataclass(frozen=True)
class Material:
    albedo: float
    specular: float
    shininess: float
    ambient: float = 0.12


MATERIALS = {
    "rod": Material(0.75, 0.6, 30.0, 0.35),  # polished spring steel: bright, sharp highlight
    "arm": Material(0.30, 0.15, 12.0),  # bead-blasted aluminium
    "sphere": Material(0.55, 0.35, 25.0),  # white printed sphere
    "base": Material(0.07, 0.05, 8.0),  # black anodised base
}
BACKGROUND = 0.015  # black velvet


@dataclass(frozen=True)
class Formation:
    """A named image formation of the twin: how its cameras draw the scene (the robot and
    the cameras' geometry are the seed's whatever the formation)."""

    blur_sigma_range: tuple[float, float] = BLUR_SIGMA_RANGE
    """Gaussian sigma drawn per camera [px]."""
    defocus_range_px: tuple[float, float] = (0.0, 0.0)
    """Defocus pillbox radius drawn per camera [px] (not drawn when the range is (0, 0))."""
    optics: Optics = Optics()
    """Template of every camera's optics (its blur and lamp are set per camera)."""
    materials: tuple[tuple[str, Material], ...] = ()
    """Overrides of :data:`MATERIALS` by part name."""
    lamp_offset_deg: tuple[float, float] = (25.0, 20.0)
    """Lamp direction from the camera's: (azimuth to the side, elevation above) [deg]."""


FORMATIONS = {
    "standard": Formation(),
    "matte": Formation(
        blur_sigma_range=(0.4, 0.7),
        defocus_range_px=(1.5, 2.5),
        optics=Optics(vignetting=0.4, full_well=2500.0, read_noise=10.0, black_level=8.0, background=0.05),
        materials=(
            ("rod", Material(0.65, 0.0, 1.0, 0.45)),  # matte (bead-blasted) rods: no stripe
            ("arm", Material(0.35, 0.0, 1.0)),
            ("sphere", Material(0.6, 0.0, 1.0, 1.0)),  # ambient only: drawn flat
        ),
        lamp_offset_deg=(-15.0, 45.0),
    ),
}
"""The twin's image formations: "standard" (design.md section 8) and "matte" (the second
one the estimators are scored on: other blur, no specular stripe, flat sphere, other
background level and noise)."""


@dataclass(frozen=True, eq=False)
class StaticLayer:
    """One camera's blurred, vignetted image of the part of the scene that does not move:
    the background and the base cylinder (:func:`static_layer`). The fast path adds the
    moving parts to it and casts rays only where they are; it applies to a scene whose
    base, base material, background and optics are those it was made with."""

    image: np.ndarray = field(repr=False)
    """(H, W) float32 [radiance]: blur(vignette x radiance of the background and base)."""
    base_radius: float
    base_height: float
    base_material: Material
    background: float
    optics: Optics

    def fits(self, scene: Scene, table: dict[str, Material], background: float, optics: Optics) -> bool:
        """Whether this layer is the static part of ``scene`` under these settings."""
        return (
            scene.base_radius is not None
            and float(scene.base_radius) == self.base_radius
            and float(scene.base_height) == self.base_height
            and table["base"] == self.base_material
            and float(background) == self.background
            and optics == self.optics
        )


@dataclass(frozen=True, eq=False)
class Twin:
    """One draw of the twin: true robot and cameras next to the nominal ones."""

    seed: int
    config: RobotConfig
    """The true robot."""
    nominal_config: RobotConfig
    cameras: tuple[Camera, ...]
    """The true cameras (what forms the images)."""
    nominal_cameras: tuple[Camera, ...]
    """The calibration the estimators are given."""
    optics: tuple[Optics, ...]
    ray_grids: tuple[np.ndarray, ...] = field(repr=False)
    """Per camera, unit world rays at every ``RAY_STEP``-th pixel (for the ray caster)."""
    vignettes: tuple[np.ndarray, ...] = field(repr=False)
    """Per camera, the relative illumination map (H, W) float32."""
    formation: str = "standard"
    """Name of the image formation (:data:`FORMATIONS`)."""
    materials: tuple[tuple[str, Material], ...] = ()
    """Overrides of :data:`MATERIALS` used to draw the images."""
    blurred_vignettes: tuple[np.ndarray, ...] = field(default=(), repr=False)
    """Per camera, the vignette blurred by the camera's optics (the background's image per
    unit radiance, for the fast path); empty: computed on use."""
    static_layers: tuple[StaticLayer, ...] = field(default=(), repr=False)
    """Per camera, the image of what does not move (background and base), for the fast
    path; empty: the base is cast in every image."""

    def to_dict(self) -> dict[str, Any]:
        """The twin's parameters as plain JSON-ready data (truth of a dataset)."""
        return {
            "seed": self.seed,
            "true_config": to_dict(self.config),
            "nominal_config": to_dict(self.nominal_config),
            "true_cameras": [camera_to_dict(c) for c in self.cameras],
            "nominal_cameras": [camera_to_dict(c) for c in self.nominal_cameras],
            "optics": [
                {"name": c.name, **{k: (list(v) if isinstance(v, tuple) else v) for k, v in o.__dict__.items()}}
                for c, o in zip(self.cameras, self.optics)
            ],
            "spread": dict(SPREAD),
            "formation": self.formation,
        }


RAY_STEP = fast.TILE  # the fast path's tiles are the cells of the ray grid


def ray_grid(camera: Camera, step: int = RAY_STEP) -> np.ndarray:
    """Unit world rays (gh, gw, 3) at pixels (step * j, step * i), covering the image."""
    gw = (camera.width - 1) // step + 2
    gh = (camera.height - 1) // step + 2
    u, v = np.meshgrid(np.arange(gw) * float(step), np.arange(gh) * float(step))
    return np.ascontiguousarray(camera.rays(np.stack([u, v], -1)))


def perturb_config(nominal: RobotConfig, rng: np.random.Generator) -> RobotConfig:
    """One draw of the robot perturbation spread (uniform within the bounds)."""
    s = SPREAD

    def uni(half, shape=None):
        return rng.uniform(-half, half, shape)

    return nominal.replace(
        youngs_modulus=nominal.youngs_modulus * (1 + uni(s["youngs_modulus_rel"])),
        rod_diameter=nominal.rod_diameter * (1 + uni(s["rod_diameter_rel"])),
        rod_length_offsets=tuple(np.asarray(nominal.rod_length_offsets) + uni(s["rod_length_m"], 3)),
        joint_offsets=tuple(np.asarray(nominal.joint_offsets) + uni(s["joint_offset_rad"], 3)),
        base_offsets=tuple(map(tuple, np.asarray(nominal.base_offsets) + uni(s["attachment_m"], (3, 3)))),
        attachment_offsets=tuple(
            map(tuple, np.asarray(nominal.attachment_offsets) + uni(s["attachment_m"], (3, 3)))
        ),
        platform_mass=nominal.platform_mass * (1 + uni(s["platform_mass_rel"])),
    )


def perturb_camera(nominal: Camera, rng: np.random.Generator) -> Camera:
    """One draw of the camera spread: small rotation (camera frame), centre shift, focal."""
    s = SPREAD
    dR, _ = cv2.Rodrigues(rng.uniform(-s["camera_rotation_rad"], s["camera_rotation_rad"], 3))
    centre = nominal.center_world + rng.uniform(-s["camera_position_m"], s["camera_position_m"], 3)
    R = dR @ nominal.R_cam_world
    cam = with_pose(nominal, R, -R @ centre)
    K = cam.K.copy()
    k = 1 + rng.uniform(-s["focal_rel"], s["focal_rel"])
    K[0, 0] *= k
    K[1, 1] *= k
    return replace(cam, K=K)


def make_twin(
    seed: int,
    *,
    nominal_config: RobotConfig = DEFAULT_CONFIG,
    nominal_cameras: list[Camera] | None = None,
    perturb: bool = True,
    formation: str = "standard",
) -> Twin:
    """Draw the twin of ``seed`` (same seed, same twin). ``perturb=False``: truth = nominal.
    ``formation``: how its images are drawn (:data:`FORMATIONS`; the robot and camera poses
    do not depend on it)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InvalidRequest(f"seed: expected an integer, got {seed!r}")
    if formation not in FORMATIONS:
        raise InvalidRequest(f"formation: expected one of {', '.join(FORMATIONS)}, got {formation!r}")
    form = FORMATIONS[formation]
    rng = np.random.default_rng([int(seed), 0x7717])
    cams = list(nominal_cameras) if nominal_cameras is not None else default_cameras()
    if not cams:
        raise InvalidRequest("nominal_cameras: need at least one camera")
    config = perturb_config(nominal_config, rng) if perturb else nominal_config
    true_cams = [perturb_camera(c, rng) if perturb else c for c in cams]
    optics = []
    for cam in cams:
        sigma = float(rng.uniform(*form.blur_sigma_range))
        defocus = float(rng.uniform(*form.defocus_range_px)) if form.defocus_range_px[1] > 0 else 0.0
        optics.append(replace(form.optics, blur_sigma=sigma, defocus_px=defocus,
                              light_dir=_lamp_beside(cam, *form.lamp_offset_deg)))
    materials = dict(form.materials) or None
    vignettes = tuple(vignetting_map(c, o.vignetting) for c, o in zip(true_cams, optics))
    blurred = tuple(fast.blurred_vignette(v, o.blur_sigma) for v, o in zip(vignettes, optics))
    grids = tuple(ray_grid(c) for c in true_cams)
    layers = tuple(
        static_layer(c, o, config.actuator_radius, BASE_HEIGHT, grid=g, vignette=v, blurred_vignette=b,
                     materials=materials, background=o.background)
        for c, o, g, v, b in zip(true_cams, optics, grids, vignettes, blurred)
    ) if all(o.defocus_px == 0 for o in optics) else ()
    return Twin(
        seed=int(seed),
        config=config,
        nominal_config=nominal_config,
        cameras=tuple(true_cams),
        nominal_cameras=tuple(cams),
        optics=tuple(optics),
        ray_grids=grids,
        vignettes=vignettes,
        blurred_vignettes=blurred,
        static_layers=layers,
        formation=formation,
        materials=form.materials,
    )


def _lamp_beside(camera: Camera, side_deg: float = 25.0, above_deg: float = 20.0) -> tuple[float, float, float]:
    """Direction to a lamp ``side_deg`` to the side of and ``above_deg`` above the camera's view."""
    v = camera.center_world / np.linalg.norm(camera.center_world)
    az = math.atan2(v[1], v[0]) + math.radians(side_deg)
    el = math.asin(v[2]) + math.radians(above_deg)
    return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


def twin_equilibrium(twin: Twin, q, force=(0.0, 0.0, 0.0), moment=(0.0, 0.0, 0.0), *, initial=None):
    """The true robot's equilibrium (raises :class:`NotConverged` if it has none)."""
    from ..mechanics.solver import solve

    return solve(twin.config, q, force, moment, initial=initial).require_converged()


# --- the ray caster ------------------------------------------------------------------------

_KIND_CAPSULE, _KIND_SPHERE, _KIND_BASE = 0, 1, 2


@njit(cache=True, fastmath=True, nogil=True)
def _prim_eval(kind, a, b, rad, ox, oy, oz, dx, dy, dz, fx, result):  # pragma: no cover - numba
    """Signed distance [px] (positive inside), depth [m] and unit normal of one primitive.

    result[0] = sd_px, result[1] = depth, result[2:5] = normal (world)."""
    if kind == 0:
        ex, ey, ez = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        wx, wy, wz = ox - a[0], oy - a[1], oz - a[2]
        bb = dx * ex + dy * ey + dz * ez
        cc = ex * ex + ey * ey + ez * ez
        dd = dx * wx + dy * wy + dz * wz
        ee = ex * wx + ey * wy + ez * wz
        den = cc - bb * bb
        u = (ee - bb * dd) / den if den > 1e-18 else 0.0
        # closest point of the ray line to the axis segment: clamp u, then t from u
        u = min(1.0, max(0.0, u))
        t = u * bb - dd
        if t < 0.0:
            t = 0.0
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        u = ((px - a[0]) * ex + (py - a[1]) * ey + (pz - a[2]) * ez) / cc
        u = min(1.0, max(0.0, u))
        qx, qy, qz = a[0] + u * ex, a[1] + u * ey, a[2] + u * ez
        mx, my, mz = px - qx, py - qy, pz - qz
        dist = math.sqrt(mx * mx + my * my + mz * mz)
        result[0] = (rad - dist) * fx / max(t, 1e-9)
        # normal: s m_hat - sqrt(1 - s^2) d_perp_hat
        s = min(1.0, dist / rad)
        if dist > 0:
            mx, my, mz = mx / dist, my / dist, mz / dist
        L = math.sqrt(cc)
        ux, uy, uz = ex / L, ey / L, ez / L
        du = dx * ux + dy * uy + dz * uz
        vx, vy, vz = dx - du * ux, dy - du * uy, dz - du * uz
        vn = math.sqrt(vx * vx + vy * vy + vz * vz) + 1e-300
        c = math.sqrt(max(0.0, 1.0 - s * s))
        result[2] = s * mx - c * vx / vn
        result[3] = s * my - c * vy / vn
        result[4] = s * mz - c * vz / vn
        result[1] = t - rad * c
    elif kind == 1:
        wx, wy, wz = a[0] - ox, a[1] - oy, a[2] - oz
        tc = wx * dx + wy * dy + wz * dz
        d2 = max(0.0, wx * wx + wy * wy + wz * wz - tc * tc)
        dist = math.sqrt(d2)
        result[0] = (rad - dist) * fx / tc
        th = tc - math.sqrt(max(0.0, rad * rad - d2))
        result[1] = th
        nx, ny, nz = ox + th * dx - a[0], oy + th * dy - a[1], oz + th * dz - a[2]
        nn = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-300
        result[2], result[3], result[4] = nx / nn, ny / nn, nz / nn
    else:
        # base cylinder about z: radius rad, z in [b[0], 0]; f(t) = max(|xy| - R, z, zb - z)
        # is convex along the ray: golden-section search for its minimum.
        zb = b[0]
        cx, cy, cz = a[0], a[1], a[2]
        tm = (cx - ox) * dx + (cy - oy) * dy + (cz - oz) * dz
        span = 2.0 * rad - zb
        lo, hi = tm - span, tm + span
        g = 0.6180339887498949
        x1 = hi - g * (hi - lo)
        x2 = lo + g * (hi - lo)
        f1 = _base_sdf(x1, ox, oy, oz, dx, dy, dz, rad, zb)
        f2 = _base_sdf(x2, ox, oy, oz, dx, dy, dz, rad, zb)
        for _ in range(28):
            if f1 < f2:
                hi, x2, f2 = x2, x1, f1
                x1 = hi - g * (hi - lo)
                f1 = _base_sdf(x1, ox, oy, oz, dx, dy, dz, rad, zb)
            else:
                lo, x1, f1 = x1, x2, f2
                x2 = lo + g * (hi - lo)
                f2 = _base_sdf(x2, ox, oy, oz, dx, dy, dz, rad, zb)
        tmin = 0.5 * (lo + hi)
        fmin = _base_sdf(tmin, ox, oy, oz, dx, dy, dz, rad, zb)
        result[0] = -fmin * fx / tmin
        te = tmin
        if fmin < 0.0:  # entry point: bisection on [tmin - span, tmin]
            l2, h2 = tmin - span, tmin
            for _ in range(28):
                mid = 0.5 * (l2 + h2)
                if _base_sdf(mid, ox, oy, oz, dx, dy, dz, rad, zb) > 0.0:
                    l2 = mid
                else:
                    h2 = mid
            te = h2
        result[1] = te
        px, py, pz = ox + te * dx, oy + te * dy, oz + te * dz
        result[2], result[3], result[4] = fast.base_normal(px, py, pz, dx, dy, dz, rad, zb)


@njit(cache=True, fastmath=True, nogil=True)
def _base_sdf(t, ox, oy, oz, dx, dy, dz, rad, zb):  # pragma: no cover - numba
    px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
    return max(math.sqrt(px * px + py * py) - rad, max(pz, zb - pz))


@njit(cache=True, parallel=True, fastmath=True, nogil=True)
def _raycast(tiles, tile_start, tile_prims, ntx, tile, W, H, grid, step, origin, fx,
             kind, obj, pa, pb, prad, nobj, mats, light, background, out):  # pragma: no cover
    ox, oy, oz = origin[0], origin[1], origin[2]
    lx, ly, lz = light[0], light[1], light[2]
    for ti in prange(tiles.shape[0]):
        tid = tiles[ti]
        ty, tx = tid // ntx, tid % ntx
        k0, k1 = tile_start[tid], tile_start[tid + 1]
        best_sd = np.empty(nobj)
        best_t = np.empty(nobj)
        best_c = np.empty(nobj)
        order = np.empty(nobj, np.int64)
        res = np.empty(5)
        for y in range(ty * tile, min(H, (ty + 1) * tile)):
            gy = y / step
            iy = min(int(gy), grid.shape[0] - 2)
            fy = gy - iy
            for x in range(tx * tile, min(W, (tx + 1) * tile)):
                gx = x / step
                ix = min(int(gx), grid.shape[1] - 2)
                fxx = gx - ix
                w00 = (1 - fxx) * (1 - fy)
                w01 = fxx * (1 - fy)
                w10 = (1 - fxx) * fy
                w11 = fxx * fy
                dx = w00 * grid[iy, ix, 0] + w01 * grid[iy, ix + 1, 0] + w10 * grid[iy + 1, ix, 0] + w11 * grid[iy + 1, ix + 1, 0]
                dy = w00 * grid[iy, ix, 1] + w01 * grid[iy, ix + 1, 1] + w10 * grid[iy + 1, ix, 1] + w11 * grid[iy + 1, ix + 1, 1]
                dz = w00 * grid[iy, ix, 2] + w01 * grid[iy, ix + 1, 2] + w10 * grid[iy + 1, ix, 2] + w11 * grid[iy + 1, ix + 1, 2]
                dn = math.sqrt(dx * dx + dy * dy + dz * dz)
                dx, dy, dz = dx / dn, dy / dn, dz / dn
                for o in range(nobj):
                    best_sd[o] = -1e9
                for k in range(k0, k1):
                    p = tile_prims[k]
                    _prim_eval(kind[p], pa[p], pb[p], prad[p], ox, oy, oz, dx, dy, dz, fx, res)
                    o = obj[p]
                    # a tie (a ray nearest to the joint of two capsules of a chain): the first shades
                    if res[0] > best_sd[o] + fast.TIE_PX and res[0] > -0.5:
                        best_sd[o] = res[0]
                        best_t[o] = res[1]
                        # shading: Lambert + Blinn-Phong, viewer direction -d
                        nx, ny, nz = res[2], res[3], res[4]
                        ndl = max(0.0, nx * lx + ny * ly + nz * lz)
                        hx, hy, hz = lx - dx, ly - dy, lz - dz
                        hn = math.sqrt(hx * hx + hy * hy + hz * hz) + 1e-300
                        ndh = max(0.0, (nx * hx + ny * hy + nz * hz) / hn)
                        alb, spec, shin, amb = mats[o, 0], mats[o, 1], mats[o, 2], mats[o, 3]
                        best_c[o] = alb * (amb + (1.0 - amb) * ndl) + spec * ndh**shin
                # composite the objects present, front to back
                n = 0
                for o in range(nobj):
                    if best_sd[o] > -0.5:
                        j = n
                        while j > 0 and best_t[order[j - 1]] > best_t[o]:
                            order[j] = order[j - 1]
                            j -= 1
                        order[j] = o
                        n += 1
                if n == 0:
                    continue
                acc = 0.0
                trans = 1.0
                for j in range(n):
                    o = order[j]
                    alpha = min(1.0, best_sd[o] + 0.5)
                    acc += trans * alpha * best_c[o]
                    trans *= 1.0 - alpha
                out[y, x] = acc + trans * out[y, x]


def _scene_primitives(camera: Camera, scene: Scene, materials: dict[str, Material] | None = None):
    """Primitive arrays and per-primitive pixel bounding boxes for the ray caster."""
    kinds, objs, A, B, rads, boxes = [], [], [], [], [], []
    table = {**MATERIALS, **(materials or {})}
    mats = []

    def tube(points, radius, obj_id):
        pa, pb = points[:-1], points[1:]
        px = camera.project(points)
        z = np.maximum(camera.depth(points), 1e-3)
        pad = camera.fx * radius / z + 3.0
        lo = np.minimum(px[:-1] - pad[:-1, None], px[1:] - pad[1:, None])
        hi = np.maximum(px[:-1] + pad[:-1, None], px[1:] + pad[1:, None])
        n = len(pa)
        kinds.append(np.zeros(n, np.int64))
        objs.append(np.full(n, obj_id, np.int64))
        A.append(pa)
        B.append(pb)
        rads.append(np.full(n, radius))
        boxes.append(np.concatenate([lo, hi], axis=1))

    nobj = 0
    for rod in scene.rods:
        tube(rod, 0.5 * scene.rod_diameter, nobj)
        mats.append(table["rod"])
        nobj += 1
    if scene.arms is not None:
        for arm in scene.arms:
            tube(arm, 0.5 * scene.arm_diameter, nobj)
            mats.append(table["arm"])
            nobj += 1
    from .render import _base_outline, _sphere_outline

    if scene.sphere_center is not None:
        poly = _sphere_outline(camera, scene.sphere_center, scene.sphere_radius, 32)
        kinds.append(np.array([_KIND_SPHERE]))
        objs.append(np.array([nobj]))
        A.append(scene.sphere_center[None])
        B.append(np.zeros((1, 3)))
        rads.append(np.array([scene.sphere_radius]))
        boxes.append(np.concatenate([poly.min(0) - 3, poly.max(0) + 3])[None])
        mats.append(table["sphere"])
        nobj += 1
    if scene.base_radius is not None:
        poly = _base_outline(camera, scene.base_radius, scene.base_height, 48)
        kinds.append(np.array([_KIND_BASE]))
        objs.append(np.array([nobj]))
        A.append(np.array([[0.0, 0.0, -0.5 * scene.base_height]]))
        B.append(np.array([[-scene.base_height, 0.0, 0.0]]))
        rads.append(np.array([scene.base_radius]))
        boxes.append(np.concatenate([poly.min(0) - 3, poly.max(0) + 3])[None])
        mats.append(table["base"])
        nobj += 1
    mat_arr = np.array([[m.albedo, m.specular, m.shininess, m.ambient] for m in mats])
    return (
        np.concatenate(kinds), np.concatenate(objs), np.ascontiguousarray(np.concatenate(A)),
        np.ascontiguousarray(np.concatenate(B)), np.concatenate(rads), np.concatenate(boxes), nobj, mat_arr,
    )


_TILE = 16


def _bin_tiles(boxes: np.ndarray, W: int, H: int, tile: int):
    """CSR lists of primitives per tile from pixel boxes (P, 4) = (x0, y0, x1, y1)."""
    ntx, nty = (W + tile - 1) // tile, (H + tile - 1) // tile
    tx0 = np.clip(np.floor(boxes[:, 0] / tile), 0, ntx - 1).astype(np.int64)
    ty0 = np.clip(np.floor(boxes[:, 1] / tile), 0, nty - 1).astype(np.int64)
    tx1 = np.clip(np.floor(boxes[:, 2] / tile), -1, ntx - 1).astype(np.int64)
    ty1 = np.clip(np.floor(boxes[:, 3] / tile), -1, nty - 1).astype(np.int64)
    valid = (boxes[:, 2] >= 0) & (boxes[:, 3] >= 0) & (boxes[:, 0] < W) & (boxes[:, 1] < H)
    tiles_l, prims_l = [], []
    for p in np.nonzero(valid)[0]:
        xs = np.arange(tx0[p], tx1[p] + 1)
        ys = np.arange(ty0[p], ty1[p] + 1)
        ids = (ys[:, None] * ntx + xs[None, :]).ravel()
        tiles_l.append(ids)
        prims_l.append(np.full(ids.size, p, np.int64))
    if not tiles_l:
        return np.zeros(0, np.int64), np.zeros(ntx * nty + 1, np.int64), np.zeros(0, np.int64), ntx
    tid = np.concatenate(tiles_l)
    pid = np.concatenate(prims_l)
    order = np.lexsort((pid, tid))
    tid, pid = tid[order], pid[order]
    counts = np.bincount(tid, minlength=ntx * nty)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return np.unique(tid), start, pid, ntx


def render_radiance(
    camera: Camera,
    scene: Scene,
    optics: Optics = Optics(),
    *,
    grid: np.ndarray | None = None,
    materials: dict[str, Material] | None = None,
    background: float = BACKGROUND,
    reference: bool = False,
) -> np.ndarray:
    """Noise-free, unblurred radiance image (H, W) float32 in [0, ~1.5] of a scene.

    ``grid``: the camera's :func:`ray_grid` (computed when not given); ``materials``
    overrides entries of :data:`MATERIALS` ("rod", "arm", "sphere", "base").
    ``reference``: the first implementation (slow), else the fast path (same radiance)."""
    g = grid if grid is not None else ray_grid(camera)
    out = np.full((camera.height, camera.width), background, np.float32)
    if not reference:
        pr, start, prims, tiles, mask = _culled(camera, scene, g, materials)
        fast.radiance_tiles(tiles, start, prims, fast.TILE, pr.kind, pr.obj, pr.prm, pr.nobj, pr.mats, g,
                            float(RAY_STEP), camera.center_world, camera.fx, _unit_light(optics),
                            float(background), out)
        return out
    kind, obj, A, B, rad, boxes, nobj, mats = _scene_primitives(camera, scene, materials)
    tiles, start, prims, ntx = _bin_tiles(boxes, camera.width, camera.height, _TILE)
    light = np.asarray(optics.light_dir, float)
    light = light / np.linalg.norm(light)
    _raycast(tiles, start, prims, ntx, _TILE, camera.width, camera.height, g, float(RAY_STEP),
             camera.center_world, camera.fx, kind, obj, A, B, rad, nobj, mats, light, background, out)
    return out


# --- the fast path (model.imaging._twin_fast) -----------------------------------------------


def _culled(camera, scene, grid, materials, *, movers=True, skip_base=False):
    """The fast path's primitives and their tile lists: (primitives, CSR start, primitive
    indices, cast tiles, tile mask (nty, ntx)). ``skip_base``: tiles where the base alone is
    listed are not cast (a static layer holds them)."""
    if grid.shape[:2] != ((camera.height - 1) // fast.TILE + 2, (camera.width - 1) // fast.TILE + 2):
        raise InvalidRequest(f"grid: expected the camera's ray_grid (step {RAY_STEP}), got shape {grid.shape}")
    table = {**MATERIALS, **(materials or {})}
    pr = fast.primitives(camera, scene, table, _sphere_outline, _base_outline, movers=movers)
    start, prims, tiles, mask = fast.cull_tiles(pr.fp_type, pr.fp_off, pr.fp_pts, pr.fp_pad, camera.width,
                                                camera.height, fast.TILE, pr.base if skip_base else -1)
    return pr, start, prims, tiles, mask


def _unit_light(optics: Optics) -> np.ndarray:
    light = np.asarray(optics.light_dir, float)
    return light / np.linalg.norm(light)


def _form_fast(camera, scene, optics, grid, vignette, blurred_vignette, materials, background, key, noisy,
               out_u8, out_f32, *, static=None, movers=True, parallel=False):
    """The fast path's image into ``out_u8`` (H, W) uint8, or its mean into ``out_f32``;
    over a :class:`StaticLayer` when it fits the scene (else the base is cast too)."""
    for name, m in (("vignette", vignette), ("blurred_vignette", blurred_vignette)):
        if m.shape != (camera.height, camera.width) or m.dtype != np.float32 or not m.flags.c_contiguous:
            raise InvalidRequest(f"{name}: expected a C-contiguous float32 map ({camera.height}, {camera.width}),"
                                 f" got {m.dtype} {m.shape}")
    table = {**MATERIALS, **(materials or {})}
    use = static is not None and movers and static.fits(scene, table, background, optics)
    if use and static.image.shape != (camera.height, camera.width):
        raise InvalidRequest(f"static: expected a layer of ({camera.height}, {camera.width}), got {static.image.shape}")
    pr, start, prims, tiles, mask = _culled(camera, scene, grid, materials, movers=movers, skip_base=use)
    kern = fast.blur_kernel(optics.blur_sigma)
    reach = -(-(kern.size // 2) // fast.TILE)  # kernel radius in tiles, rounded up
    fg_mask, row_mask, row_read, out_mask = fast.blur_masks(mask, reach)
    still, scale, static_obj = (static.image, 1.0, int(pr.obj[pr.base])) if use else (blurred_vignette, background, -1)
    bands = _bands(mask, start, parallel)
    form = fast.form_image if len(bands) > 2 else fast.form_image_serial
    form(bands, start, prims, mask, fg_mask, row_mask, row_read, out_mask, pr.kind, pr.obj, pr.prm, pr.nobj,
         pr.mats, grid, float(RAY_STEP), camera.center_world, camera.fx, _unit_light(optics), float(background),
         vignette, kern, still, float(scale), static_obj, float(optics.full_well), float(optics.read_noise),
         float(optics.black_level), noisy, key, fast.NORMAL_TABLE, out_u8, out_f32)


_PARALLEL_MIN_PIXELS = 1_000_000
"""Smaller images are formed in the calling thread even when ``parallel`` is asked for."""


def _bands(mask: np.ndarray, start: np.ndarray, parallel: bool) -> np.ndarray:
    """Bounds of bands of tile rows of about equal work: one band, or with ``parallel``
    two per Numba thread (each tile row costs its cast tiles plus its pixels' blur, noise
    and quantisation)."""
    nty, ntx = mask.shape
    threads = numba.get_num_threads()
    if not parallel or threads < 2 or mask.size * fast.TILE**2 < _PARALLEL_MIN_PIXELS:
        return np.array([0, nty], np.int64)
    pairs = np.diff(start).reshape(nty, ntx) * mask
    cost = np.cumsum(pairs.sum(axis=1) * 40.0 + ntx)  # a pair: 64 rays; a tile: 64 output pixels
    nb = min(nty, 2 * threads)
    cuts = np.searchsorted(cost, cost[-1] * np.arange(1, nb) / nb)
    return np.unique(np.concatenate([[0], cuts, [nty]])).astype(np.int64)


def _camera_maps(camera, optics, grid, vignette, blurred_vignette):
    g = grid if grid is not None else ray_grid(camera)
    v = vignette if vignette is not None else vignetting_map(camera, optics.vignetting)
    bv = blurred_vignette if blurred_vignette is not None else fast.blurred_vignette(v, optics.blur_sigma)
    return g, v, bv


def static_layer(
    camera: Camera,
    optics: Optics,
    base_radius: float,
    base_height: float = BASE_HEIGHT,
    *,
    grid: np.ndarray | None = None,
    vignette: np.ndarray | None = None,
    blurred_vignette: np.ndarray | None = None,
    materials: dict[str, Material] | None = None,
    background: float = BACKGROUND,
) -> StaticLayer:
    """The :class:`StaticLayer` of one camera: the blurred, vignetted image of the
    background and of the base cylinder (radius, height [m]) alone. Maps as for
    :func:`expected_image`."""
    g, v, bv = _camera_maps(camera, optics, grid, vignette, blurred_vignette)
    base_only = Scene(rods=np.zeros((1, 2, 3)), rod_diameter=1e-3, base_radius=float(base_radius),
                      base_height=float(base_height))  # (the rod is not drawn: movers=False)
    image = np.empty((camera.height, camera.width), np.float32)
    _form_fast(camera, base_only, optics, g, v, bv, materials, background, np.uint64(0), False,
               np.empty((0, 0), np.uint8), image, movers=False, parallel=True)
    table = {**MATERIALS, **(materials or {})}
    return StaticLayer(image, float(base_radius), float(base_height), table["base"], float(background), optics)


def expected_image(
    camera: Camera,
    scene: Scene,
    optics: Optics = Optics(),
    *,
    grid: np.ndarray | None = None,
    vignette: np.ndarray | None = None,
    blurred_vignette: np.ndarray | None = None,
    static: StaticLayer | None = None,
    materials: dict[str, Material] | None = None,
    background: float = BACKGROUND,
    reference: bool = False,
    parallel: bool = False,
) -> np.ndarray:
    """The image's expectation before noise and quantisation: vignetted, blurred radiance
    (H, W) float32 (x ``optics.full_well`` electrons; 1 = 255 DN above the black level).

    ``grid``, ``vignette``, ``blurred_vignette``, ``static``: the camera's :func:`ray_grid`,
    :func:`vignetting_map`, that map blurred by the optics and its :func:`static_layer`
    (a :class:`Twin` holds them; computed when not given, the static layer excepted: used
    when it fits the scene). ``reference``: the first implementation (full-image blur).
    ``parallel``: split the image over Numba's threads (faster on an idle machine, no
    faster on a busy one, where waiting threads spin)."""
    g, v, bv = _camera_maps(camera, optics, grid, vignette, blurred_vignette)
    if reference:
        rad = render_radiance(camera, scene, optics, grid=g, materials=materials, background=background,
                              reference=True)
        return cv2.GaussianBlur(cv2.multiply(rad, v), (0, 0), optics.blur_sigma, borderType=cv2.BORDER_REFLECT)
    out = np.empty((camera.height, camera.width), np.float32)
    _form_fast(camera, scene, optics, g, v, bv, materials, background, np.uint64(0), False,
               np.empty((0, 0), np.uint8), out, static=static, parallel=parallel)
    return out


def render_image(
    camera: Camera,
    scene: Scene,
    optics: Optics,
    rng: np.random.Generator | None,
    *,
    grid: np.ndarray | None = None,
    vignette: np.ndarray | None = None,
    blurred_vignette: np.ndarray | None = None,
    static: StaticLayer | None = None,
    materials: dict[str, Material] | None = None,
    background: float = BACKGROUND,
    reference: bool = False,
    parallel: bool = False,
) -> np.ndarray:
    """One camera's 8-bit image (H, W) of a scene: :func:`render_radiance` then
    :func:`expose`, by the fast path unless ``reference``.

    ``rng`` None: no noise. The fast path draws one 64-bit key per image from ``rng`` and
    the normal deviates from it (``_twin_fast.form_image``): same generator state, same
    image, whatever the number of threads; the law is that of :func:`expose`, the draws are
    not numpy's. Maps and ``parallel`` as for :func:`expected_image`."""
    if reference:
        g = grid if grid is not None else ray_grid(camera)
        rad = render_radiance(camera, scene, optics, grid=g, materials=materials, background=background,
                              reference=True)
        return expose(rad, camera, optics, rng, vignette=vignette)
    g, v, bv = _camera_maps(camera, optics, grid, vignette, blurred_vignette)
    key = _noise_key(rng)
    out = np.empty((camera.height, camera.width), np.uint8)
    _form_fast(camera, scene, optics, g, v, bv, materials, background, key, rng is not None, out,
               np.empty((0, 0), np.float32), static=static, parallel=parallel)
    return out


def _noise_key(rng: np.random.Generator | None) -> np.uint64:
    """The 64-bit key of one image's noise deviates, drawn from ``rng`` (0 without noise)."""
    return np.uint64(rng.integers(0, 2**64, dtype=np.uint64)) if rng is not None else np.uint64(0)


def vignetting_map(camera: Camera, strength: float) -> np.ndarray:
    """Relative illumination (H, W) float32: 1 - strength (1 - cos^4 theta)."""
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    x = ((np.arange(camera.width, dtype=np.float32) - np.float32(cx)) / np.float32(fx)) ** 2
    y = ((np.arange(camera.height, dtype=np.float32) - np.float32(cy)) / np.float32(fy)) ** 2
    cos2 = 1.0 / (1.0 + x[None, :] + y[:, None])
    return (1.0 - np.float32(strength) * (1.0 - cos2 * cos2)).astype(np.float32)


def defocus_kernel(radius: float) -> np.ndarray:
    """A pillbox (uniform disk of ``radius`` px, area-weighted edge pixels) summing to 1."""
    n = int(math.ceil(radius)) + 1
    sub = (np.arange(8) + 0.5) / 8 - 0.5  # 8 x 8 samples per pixel for the edge coverage
    y, x = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    yy = y[..., None, None] + sub[:, None]
    xx = x[..., None, None] + sub[None, :]
    k = ((xx * xx + yy * yy) <= radius * radius).mean(axis=(-2, -1)).astype(np.float32)
    return k / k.sum()


def expose(
    radiance: np.ndarray,
    camera: Camera,
    optics: Optics,
    rng: np.random.Generator | None,
    *,
    vignette: np.ndarray | None = None,
) -> np.ndarray:
    """Radiance (H, W) -> 8-bit image: vignetting, blur, shot and read noise, quantisation.

    Noise is Poisson-Gaussian in electrons, drawn in its Gaussian form
    N(lambda, lambda + read_noise^2): every pixel receives lambda > 50 e- (the background is
    not black), where the Poisson law and its normal approximation differ by far less than a
    quantisation step, and one normal draw is 4x cheaper than numpy's Poisson sampler.
    ``rng`` None: no noise (the expected image, still quantised).
    """
    vig = vignette if vignette is not None else vignetting_map(camera, optics.vignetting)
    img = cv2.multiply(radiance.astype(np.float32, copy=False), vig)
    img = cv2.GaussianBlur(img, (0, 0), optics.blur_sigma, borderType=cv2.BORDER_REFLECT)
    if optics.defocus_px > 0:
        img = cv2.filter2D(img, -1, defocus_kernel(optics.defocus_px), borderType=cv2.BORDER_REFLECT)
    electrons = np.maximum(img, 0.0, out=img)
    electrons *= np.float32(optics.full_well)
    if rng is not None:
        sd = np.sqrt(electrons + np.float32(optics.read_noise**2))
        electrons += rng.standard_normal(electrons.shape, dtype=np.float32) * sd
    dn = electrons * np.float32(255.0 / optics.full_well) + np.float32(optics.black_level)
    return cv2.convertScaleAbs(np.maximum(dn, 0.0, out=dn))


def twin_images(
    twin: Twin,
    q,
    force=(0.0, 0.0, 0.0),
    moment=(0.0, 0.0, 0.0),
    rng: np.random.Generator | int | None = 0,
    *,
    equilibrium=None,
    reference: bool = False,
    parallel: bool = False,
) -> list[np.ndarray]:
    """The true cameras' 8-bit images (H, W) of the true robot at joints ``q`` [rad] under
    ``force`` [N] and ``moment`` [N m], one per camera, in order.

    ``rng``: a Generator or seed for the noise (same seed, same images); None: noiseless.
    ``equilibrium``: an already solved true equilibrium to reuse (skips the solve).
    ``reference``: the first, slow implementation (same image formation, other noise draws).
    ``parallel``: each image split over Numba's threads (see :func:`expected_image`).
    """
    eq = equilibrium if equilibrium is not None else twin_equilibrium(twin, q, force, moment)
    rng = _generator(rng)
    scene = scene_from_equilibrium(eq)
    materials = dict(twin.materials) or None
    if reference or not _fast_path_applies(twin):
        # the slow, first implementation: the fast path has no defocus pillbox (the "matte"
        # formation only, a benchmark of robustness, not of speed)
        return [
            expose(render_radiance(cam, scene, opt, grid=g, materials=materials, background=opt.background,
                                   reference=True), cam, opt, rng, vignette=v)
            for cam, opt, g, v in zip(twin.cameras, twin.optics, twin.ray_grids, twin.vignettes)
        ]
    return [
        render_image(cam, scene, opt, rng, grid=g, vignette=v, blurred_vignette=bv, static=st, materials=materials,
                     background=opt.background, parallel=parallel)
        for cam, opt, g, v, bv, st in _camera_inputs(twin)
    ]


def _generator(rng: np.random.Generator | int | None) -> np.random.Generator | None:
    """A Generator from a Generator, a seed or None (noiseless)."""
    return rng if rng is None or isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _fast_path_applies(twin: Twin) -> bool:
    """The fast path forms this twin's images (it has no defocus pillbox)."""
    return not any(o.defocus_px > 0 for o in twin.optics)


def _camera_inputs(twin: Twin):
    """Per camera (camera, optics, ray grid, vignette, blurred vignette, static layer), in order."""
    n = len(twin.cameras)
    blurred = twin.blurred_vignettes or (None,) * n
    layers = twin.static_layers or (None,) * n
    return zip(twin.cameras, twin.optics, twin.ray_grids, twin.vignettes, blurred, layers)


def twin_expected_images(
    twin: Twin,
    q,
    force=(0.0, 0.0, 0.0),
    moment=(0.0, 0.0, 0.0),
    *,
    equilibrium=None,
) -> list[np.ndarray] | None:
    """The true cameras' images of the true robot before noise and quantisation: mean
    radiance (H, W) float32 per camera (:func:`expected_image`), for :func:`expose_expected`.
    A scene that stands still (the robot holding its joints and load) need not be cast again
    for each frame: only its sensor noise changes. None when the fast path does not apply
    (a twin with defocus, :func:`twin_images`' slow path)."""
    if not _fast_path_applies(twin):
        return None
    eq = equilibrium if equilibrium is not None else twin_equilibrium(twin, q, force, moment)
    scene = scene_from_equilibrium(eq)
    materials = dict(twin.materials) or None
    means = []
    for cam, opt, g, v, bv, st in _camera_inputs(twin):
        mean = expected_image(cam, scene, opt, grid=g, vignette=v, blurred_vignette=bv, static=st,
                              materials=materials, background=opt.background)
        mean.flags.writeable = False
        means.append(mean)
    return means


def expose_expected(twin: Twin, means: Sequence[np.ndarray], rng: np.random.Generator | int | None = 0) -> list[np.ndarray]:
    """8-bit images from :func:`twin_expected_images`' means: the noise and quantisation of
    the fast path, one key drawn from ``rng`` per image as :func:`render_image` draws it, so
    the same images as :func:`twin_images` of the same scene with the same generator state
    (``rng`` None: noiseless)."""
    if len(means) != len(twin.cameras):
        raise InvalidRequest(f"means: expected {len(twin.cameras)} images (one per camera), got {len(means)}")
    rng = _generator(rng)
    out = []
    for mean, cam, opt in zip(means, twin.cameras, twin.optics):
        if mean.shape != (cam.height, cam.width) or mean.dtype != np.float32 or not mean.flags.c_contiguous:
            raise InvalidRequest(f"means: expected C-contiguous float32 images ({cam.height}, {cam.width}), "
                                 f"got {mean.dtype} {mean.shape}")
        key = _noise_key(rng)
        image = np.empty((cam.height, cam.width), np.uint8)
        fast.expose_mean(mean, float(opt.full_well), float(opt.read_noise), float(opt.black_level), rng is not None,
                         key, fast.NORMAL_TABLE, image)
        out.append(image)
    return out
