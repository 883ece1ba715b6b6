"""The lab scene: the twin's robot as a lab's cameras see it, not as a studio does.

The clean twin (:mod:`.twin`) draws the robot on black velvet under one steady lamp. A lab's
cameras see more (notes.md, issue 22): a dark fabric backdrop with folds and weave; the
robot's servo bodies, horns and bright screw heads at the pivots; cables and objects on the
table; lens distortion (the calibration knows it); rods lit unevenly along their length; an
illumination field that drifts between frames (daylight, auto exposure); now and then a
finger or a cable in front of a rod, motion blur, JPEG compression. A :class:`LabScene` is
one random draw of all of them (:func:`draw_lab_scene`, same seed, same scene);
:func:`lab_images` forms the cameras' 8-bit images of the twin's true robot in it.

How an image is formed (per camera): the twin's fast ray caster gives the robot's radiance
over black and its transparency (two casts, over backgrounds 0 and 1, unblurred); the static
layer (fabric, servos, horns, screws, cables, objects: :class:`CameraLayer`, made once per
scene and camera) is composited behind or in front of the robot by depth (both sides keep a
coarse depth per pixel: the robot's from its rasterised parts), occluders in front of all;
then the illumination field and the exposure gain, the twin's vignette, the camera's blur, a
motion blur, the twin's Poisson-Gaussian noise and 8-bit quantisation (its exposure kernel),
and JPEG. A bumped camera (:func:`bumped_camera`) sees the same room rotated: its layer is
made anew from the scene's world geometry and its fabric warped by the rotation.

Hand-written because no library draws this: it is a test harness for the estimators' image
front end, physically plausible rather than exact (the fabric under a rod's edge is taken at
the blurred transparency, the static parts are flat-shaded polygons).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import cv2
import numpy as np

from . import _twin_fast as fast
from .camera import Camera, with_pose
from .render import BASE_HEIGHT, scene_from_equilibrium
from .twin import Material, Twin, _generator, _noise_key, render_radiance, twin_equilibrium
from ..errors import InvalidRequest

SERVO_SIZE_M = (0.034, 0.0285, 0.0465)
"""XM430 body along (radial, tangential, vertical) [m]."""


@dataclass(frozen=True)
class LabLight:
    """The illumination of one frame: a smooth field over each image, times an exposure gain."""

    gain: float = 1.0
    """Exposure and overall light level (auto exposure, daylight) [relative]."""
    gradient: tuple[float, float] = (0.0, 0.0)
    """Linear change of the light across the image, per half width and half height [relative]."""
    spots: tuple[tuple[float, float, float, float], ...] = ()
    """Broad light spots: (u, v) in [-1, 1] image coordinates, sigma (same units), amplitude."""
    ambient: float = 0.0
    """Stray light added everywhere [radiance]."""


@dataclass(frozen=True)
class Occluder:
    """Something in front of a rod: a finger (a capsule) or a cable (a thin curve), world frame."""

    kind: str
    """'finger' or 'cable'."""
    points: np.ndarray = field(repr=False)
    """(n, 3) centreline [m]."""
    radius: float
    """[m]"""
    albedo: float


@dataclass(frozen=True)
class StaticObject:
    """A flat-shaded part of the room that does not move: its faces (polygons) in the world frame."""

    name: str
    faces: tuple[np.ndarray, ...] = field(repr=False)
    """Each (n, 3) [m], counter-clockwise seen from outside."""
    albedo: float
    specular: float = 0.0


@dataclass(frozen=True)
class LabScene:
    """One draw of a lab's room, lighting and camera artefacts (:func:`draw_lab_scene`)."""

    seed: int
    background_level: float
    """Mean radiance of the fabric backdrop (black velvet is 0.015)."""
    fold_amplitude: float
    weave_amplitude: float
    objects: tuple[StaticObject, ...] = field(repr=False)
    """Servo bodies, horns, screw heads, objects on the table."""
    cables: tuple[Occluder, ...] = field(repr=False)
    """Cables lying on the table (static)."""
    occluders: tuple[Occluder, ...] = field(repr=False)
    """In front of the rods (empty: none)."""
    lights: tuple[LabLight, ...]
    """The illumination of successive frames: ``light=k`` of :func:`lab_images` picks one
    (0: the first, e.g. the unloaded reference; 1: the light changed)."""
    rod_material: Material
    """The rods' surface (albedo, highlight) of this lab."""
    motion_blur_px: float = 0.0
    motion_blur_angle: float = 0.0
    jpeg_quality: int | None = None
    """None: PNG-like (lossless)."""

    def without_occluders(self) -> LabScene:
        return replace(self, occluders=())


# --- drawing a scene ------------------------------------------------------------------------


def _box(centre: np.ndarray, axes: np.ndarray, half: Sequence[float]) -> tuple[np.ndarray, ...]:
    """Six faces of a box with ``axes`` (3, 3) rows as its edge directions."""
    faces = []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        for s in (-1.0, 1.0):
            c = centre + s * half[k] * axes[k]
            u, v = half[i] * axes[i], half[j] * axes[j]
            quad = np.array([c - u - v, c + u - v, c + u + v, c - u + v])
            faces.append(quad if s > 0 else quad[::-1])
    return tuple(faces)


def _disc(centre: np.ndarray, normal: np.ndarray, radius: float, n: int = 16) -> np.ndarray:
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return centre + radius * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)


def _servo_parts(config, rng: np.random.Generator) -> list[StaticObject]:
    """Each actuator's servo body, horn and screw heads at its pivot A_i."""
    out = []
    albedo = float(rng.uniform(0.04, 0.12))
    for i in range(3):
        phi = 2 * np.pi * i / 3
        er = np.array([math.cos(phi), math.sin(phi), 0.0])
        et = np.array([-math.sin(phi), math.cos(phi), 0.0])
        ez = np.array([0.0, 0.0, 1.0])
        A = config.actuator_radius * er
        hr, ht, hz = (0.5 * s for s in SERVO_SIZE_M)
        centre = A - 0.010 * er - (0.004 + ht) * et - 0.012 * ez
        out.append(StaticObject(f"servo{i + 1}", _box(centre, np.stack([er, et, ez]), (hr, ht, hz)), albedo, 0.1))
        horn = A - 0.0035 * et
        out.append(StaticObject(f"horn{i + 1}", (_disc(horn, -et, 0.011, 24), _disc(horn, et, 0.011, 24)),
                                float(rng.uniform(0.25, 0.45)), 0.4))
        screws = [horn + 0.0004 * et]
        for k in range(4):
            a = 2 * np.pi * k / 4 + float(rng.uniform(0, 0.3))
            screws.append(horn + 0.0004 * et + 0.007 * (math.cos(a) * er + math.sin(a) * ez))
        for k, (sr, sz) in enumerate(((-1, -1), (-1, 1), (1, -1), (1, 1))):  # the body's face screws
            screws.append(centre + ht * et + 0.0003 * et + sr * (hr - 0.004) * er + sz * (hz - 0.004) * ez)
        bright = float(rng.uniform(0.6, 1.0))
        faces = []
        for s in screws:
            faces += [_disc(s, et, 0.0012, 10), _disc(s, -et, 0.0012, 10)]
        out.append(StaticObject(f"screws{i + 1}", tuple(faces), bright, 0.8))
    return out


def _table_objects(rng: np.random.Generator, n: int) -> list[StaticObject]:
    """Boxes on the table around the robot (a screwdriver, a power supply, a cup ...)."""
    out = []
    z_table = -BASE_HEIGHT
    for k in range(n):
        r = float(rng.uniform(0.12, 0.30))
        a = float(rng.uniform(0, 2 * np.pi))
        size = rng.uniform([0.01, 0.01, 0.008], [0.07, 0.05, 0.06])
        yaw = float(rng.uniform(0, np.pi))
        ax = np.array([[math.cos(yaw), math.sin(yaw), 0.0], [-math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        centre = np.array([r * math.cos(a), r * math.sin(a), z_table + 0.5 * size[2]])
        out.append(StaticObject(f"object{k + 1}", _box(centre, ax, 0.5 * size), float(rng.uniform(0.05, 0.6)), 0.2))
    return out


def _cables(config, rng: np.random.Generator) -> list[Occluder]:
    """A cable from each servo body across the table, in a wandering curve."""
    out = []
    z = -BASE_HEIGHT
    for i in range(3):
        phi = 2 * np.pi * i / 3 + float(rng.uniform(-0.6, 0.6))
        p = np.array([config.actuator_radius * math.cos(phi), config.actuator_radius * math.sin(phi), z])
        heading = phi + float(rng.uniform(-0.5, 0.5))
        radius = float(rng.uniform(0.0012, 0.0025))
        pts = [p.copy()]
        for _ in range(40):
            heading += float(rng.normal(0, 0.25))
            p = p + 0.008 * np.array([math.cos(heading), math.sin(heading), 0.0])
            pts.append(p.copy())
        pts = np.array(pts)
        pts[:, 2] = z + radius
        out.append(Occluder("cable", pts, radius, float(rng.uniform(0.02, 0.15))))
    return out


def occluder_for(eq, camera: Camera, rng: np.random.Generator) -> Occluder:
    """A finger or a cable across one rod, between the rod and ``camera``."""
    rods = np.asarray(eq.rod_points)
    r = int(rng.integers(0, rods.shape[0]))
    s = float(rng.uniform(0.3, 0.75))
    k = int(round(s * (rods.shape[1] - 1)))
    p = rods[r, k]
    to_cam = camera.center_world - p
    to_cam /= np.linalg.norm(to_cam)
    tangent = rods[r, min(k + 1, rods.shape[1] - 1)] - rods[r, max(k - 1, 0)]
    tangent /= np.linalg.norm(tangent)
    across = np.cross(to_cam, tangent)
    across /= np.linalg.norm(across)
    centre = p + float(rng.uniform(0.02, 0.06)) * to_cam
    if rng.uniform() < 0.5:
        length = float(rng.uniform(0.05, 0.07))
        tilt = float(rng.uniform(-0.5, 0.5))
        d = math.cos(tilt) * across + math.sin(tilt) * tangent
        tip = centre - float(rng.uniform(0.0, 0.5)) * length * d
        pts = np.array([tip, tip + length * d])
        return Occluder("finger", pts, float(rng.uniform(0.007, 0.009)), float(rng.uniform(0.3, 0.6)))
    t = np.linspace(-1.0, 1.0, 24)[:, None]
    sag = float(rng.uniform(0.0, 0.02))
    pts = centre + 0.06 * t * across - sag * (1 - t**2) * np.array([0.0, 0.0, 1.0])
    return Occluder("cable", pts, float(rng.uniform(0.0012, 0.002)), float(rng.uniform(0.03, 0.5)))


def draw_lab_light(rng: np.random.Generator, *, change: float = 0.0) -> LabLight:
    """A random illumination; ``change`` > 0 draws one that differs by about that much."""
    spots = tuple((float(rng.uniform(-1.2, 1.2)), float(rng.uniform(-1.2, 1.2)), float(rng.uniform(0.4, 1.2)),
                   float(rng.uniform(-0.3, 0.5))) for _ in range(int(rng.integers(0, 3))))
    return LabLight(gain=float(rng.uniform(0.75, 1.25)), gradient=(float(rng.uniform(-0.3, 0.3)),
                                                                 float(rng.uniform(-0.3, 0.3))),
                    spots=spots, ambient=float(rng.uniform(0.0, 0.02)))


def changed_light(light: LabLight, rng: np.random.Generator, amount: float = 1.0) -> LabLight:
    """The light a while later: exposure, gradient, spots and stray light drift by ``amount``
    x (15 to 30 %, 0.1 to 0.2, ...) of their range."""
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    gain = light.gain * (1.0 + sign * amount * float(rng.uniform(0.15, 0.30)))
    gx, gy = light.gradient
    spots = tuple((u + amount * float(rng.normal(0, 0.2)), v + amount * float(rng.normal(0, 0.2)), s,
                   a * (1.0 + amount * float(rng.uniform(-0.5, 0.5)))) for u, v, s, a in light.spots)
    return LabLight(gain=gain, gradient=(gx + amount * float(rng.uniform(-0.2, 0.2)),
                                         gy + amount * float(rng.uniform(-0.2, 0.2))),
                    spots=spots, ambient=max(0.0, light.ambient + amount * float(rng.uniform(-0.01, 0.01))))


def draw_lab_scene(
    seed: int,
    config,
    *,
    occluder_camera: Camera | None = None,
    occluded_equilibrium=None,
    artefacts: bool = True,
) -> LabScene:
    """A random lab scene (same seed, same scene) for the robot ``config`` (the twin's true one).

    ``occluder_camera`` with ``occluded_equilibrium``: put a finger or a cable in front of one
    rod of that equilibrium, between it and that camera. ``artefacts``: draw the motion blur
    and JPEG compression some scenes have (about one in three each); False: none."""
    rng = np.random.default_rng([int(seed), 0x1AB])
    light = draw_lab_light(rng)
    lights = (light, changed_light(light, rng))
    objects = _servo_parts(config, rng) + _table_objects(rng, int(rng.integers(1, 5)))
    occ = ()
    if occluder_camera is not None and occluded_equilibrium is not None:
        occ = (occluder_for(occluded_equilibrium, occluder_camera, rng),)
    blur = float(rng.uniform(1.0, 4.0)) if artefacts and rng.uniform() < 0.3 else 0.0
    jpeg = int(rng.integers(70, 96)) if artefacts and rng.uniform() < 0.35 else None
    rod = Material(float(rng.uniform(0.5, 0.85)), float(rng.uniform(0.3, 1.0)), float(rng.uniform(15, 60)),
                   float(rng.uniform(0.25, 0.45)))
    return LabScene(
        seed=int(seed), background_level=float(rng.uniform(0.03, 0.12)),
        fold_amplitude=float(rng.uniform(0.1, 0.35)), weave_amplitude=float(rng.uniform(0.05, 0.25)),
        objects=tuple(objects), cables=tuple(_cables(config, rng)), occluders=occ, lights=lights,
        rod_material=rod, motion_blur_px=blur, motion_blur_angle=float(rng.uniform(0, np.pi)), jpeg_quality=jpeg,
    )


def bumped_camera(camera: Camera, angle_rad: float, rng: np.random.Generator) -> Camera:
    """The camera turned by ``angle_rad`` about a random axis through its centre (knocked after
    its calibration)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR, _ = cv2.Rodrigues(axis * float(angle_rad))
    R = dR @ camera.R_cam_world
    return with_pose(camera, R, -R @ camera.center_world)


# --- the static layer of one camera -----------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CameraLayer:
    """What one camera sees of the room without the robot: the fabric and the static parts."""

    camera: Camera
    background: np.ndarray = field(repr=False)
    """(H, W) float32 radiance of the fabric backdrop and table."""
    radiance: np.ndarray = field(repr=False)
    """(H, W) float32: the static parts over the fabric (the room without the robot)."""
    alpha: np.ndarray = field(repr=False)
    """(H, W) float32 coverage of the static parts."""
    depth: np.ndarray = field(repr=False)
    """(H, W) float32 depth of the static parts [m] (inf where there are none)."""


def _fabric(camera: Camera, scene: LabScene, index: int) -> np.ndarray:
    """The backdrop's radiance: broad folds (shading) times a fine weave, at the scene's level."""
    rng = np.random.default_rng([scene.seed, 0xFAB, index])
    h, w = camera.height, camera.width
    scale = max(camera.fx / 3500.0, 0.2)  # texture sizes in the paper camera's pixels
    ys, xs = np.mgrid[0:h:8, 0:w:8].astype(np.float32)
    folds = np.zeros_like(xs)
    for _ in range(5):
        a = rng.uniform(0, np.pi)
        lam = rng.uniform(150, 700) * scale
        ph = rng.uniform(0, 2 * np.pi)
        c = np.cos(2 * np.pi * (xs * math.cos(a) + ys * math.sin(a)) / lam + ph)
        folds += rng.uniform(0.3, 1.0) * np.sign(c) * np.abs(c) ** 0.6  # folds: sharper crests than a sine
    folds = folds / max(float(np.abs(folds).max()), 1e-6)
    folds = cv2.resize(folds, (w, h), interpolation=cv2.INTER_CUBIC)
    weave = rng.standard_normal((h // 2 + 1, w // 2 + 1)).astype(np.float32)
    weave = cv2.GaussianBlur(weave, (0, 0), 0.8)
    weave = cv2.resize(weave, (w, h), interpolation=cv2.INTER_LINEAR)[:h, :w]
    weave /= max(float(weave.std()), 1e-6)
    out = scene.background_level * (1.0 + scene.fold_amplitude * folds) * (1.0 + scene.weave_amplitude * weave)
    return np.maximum(out, 0.002).astype(np.float32)


def _shade(normal: np.ndarray, light_dir: np.ndarray, view: np.ndarray, albedo: float, specular: float) -> float:
    n = normal / np.linalg.norm(normal)
    lam = max(0.0, float(n @ light_dir))
    hv = light_dir + view
    hv /= max(np.linalg.norm(hv), 1e-9)
    return albedo * (0.2 + 0.8 * lam) + specular * max(0.0, float(n @ hv)) ** 20


def _draw_aa(target_rad, target_alpha, target_depth, poly_px, value: float, depth: float, *, thickness=None,
             closed=True):
    """Composite one polygon (or, with ``thickness``, a polyline) of radiance ``value`` over the
    layer, antialiased (an 8-bit coverage mask of its bounding box, 4 fractional bits)."""
    h, w = target_rad.shape
    pts = np.asarray(poly_px, np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(pts)):
        return
    pad = (thickness or 0) / 2 + 2
    x0, y0 = np.floor(pts.min(axis=0) - pad).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0) + pad).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    p = np.round((pts - [x0, y0]) * 16).astype(np.int32)
    if thickness is None:
        cv2.fillPoly(mask, [p], 255, cv2.LINE_AA, 4)
    else:
        cv2.polylines(mask, [p], closed, 255, max(1, int(round(thickness))), cv2.LINE_AA, 4)
    cov = mask.astype(np.float32) / 255.0
    sl = (slice(y0, y1), slice(x0, x1))
    target_rad[sl] = cov * value + (1.0 - cov) * target_rad[sl]
    target_alpha[sl] = cov + (1.0 - cov) * target_alpha[sl]
    d = target_depth[sl]
    d[cov > 0.5] = np.minimum(d[cov > 0.5], depth)


def _tube_px(camera: Camera, points: np.ndarray, radius: float) -> tuple[np.ndarray, float, float]:
    px = camera.project(points)
    depth = camera.depth(points)
    return px, float(2 * radius * camera.fx / max(float(np.median(depth)), 1e-3)), float(np.median(depth))


def camera_layer(camera: Camera, scene: LabScene, index: int, light_dir, *,
                 fabric: np.ndarray | None = None) -> CameraLayer:
    """The room without the robot, as ``camera`` sees it (made once per scene and camera).
    ``fabric``: the backdrop's radiance to use (a bumped camera's, warped), else drawn."""
    bg = _fabric(camera, scene, index) if fabric is None else fabric
    rad = bg.copy()
    alpha = np.zeros_like(bg)
    depth = np.full(bg.shape, np.inf, np.float32)
    light = np.asarray(light_dir, float)
    light /= np.linalg.norm(light)
    items = []
    for obj in scene.objects:
        for face in obj.faces:
            c = face.mean(axis=0)
            n = np.cross(face[1] - face[0], face[2] - face[0])
            if np.linalg.norm(n) == 0:
                continue
            view = camera.center_world - c
            if float(n @ view) <= 0:  # back face
                continue
            d = float(camera.depth(c[None])[0])
            if d <= 0.01:
                continue
            items.append((d, "poly", face, _shade(n, light, view / np.linalg.norm(view), obj.albedo, obj.specular)))
    for cab in scene.cables:
        d = float(np.median(camera.depth(cab.points)))
        items.append((d, "tube", cab, cab.albedo))
    for d, kind, geom, value in sorted(items, key=lambda it: -it[0]):
        if kind == "poly":
            if np.any(camera.depth(geom) <= 0.01):
                continue
            _draw_aa(rad, alpha, depth, camera.project(geom), value, d)
        else:
            px, th, _ = _tube_px(camera, geom.points, geom.radius)
            _draw_aa(rad, alpha, depth, px, value, d, thickness=th, closed=False)
    return CameraLayer(camera, bg, rad, alpha, depth)


def _warp_fabric(layer: CameraLayer, bumped: Camera) -> np.ndarray:
    """The backdrop as the bumped camera sees it: the rotation's homography (distortion aside)."""
    H = bumped.K @ bumped.R_cam_world @ layer.camera.R_cam_world.T @ np.linalg.inv(layer.camera.K)
    return cv2.warpPerspective(layer.background, H, (bumped.width, bumped.height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)


def knocked_layer(layer: CameraLayer, camera: Camera, scene: LabScene, index: int, light_dir) -> CameraLayer:
    """The :class:`CameraLayer` of ``camera``, the camera of ``layer`` knocked (:func:`bumped_camera`):
    the same room, its fabric warped by the knock's rotation, its parts drawn anew."""
    return camera_layer(camera, scene, index, light_dir, fabric=_warp_fabric(layer, camera))


def lab_layers(twin: Twin, scene: LabScene, cameras: Sequence[Camera] | None = None) -> tuple[CameraLayer, ...]:
    """Every camera's :class:`CameraLayer`; ``cameras`` (default the twin's true ones) may hold
    bumped cameras, whose fabric is the unbumped one's warped."""
    out = []
    for i, (cam, opt) in enumerate(zip(twin.cameras, twin.optics)):
        actual = cam if cameras is None else cameras[i]
        fabric = None
        if actual is not cam and not np.allclose(actual.R_cam_world, cam.R_cam_world):
            out.append(knocked_layer(camera_layer(cam, scene, i, opt.light_dir), actual, scene, i, opt.light_dir))
            continue
        out.append(camera_layer(actual, scene, i, opt.light_dir, fabric=fabric))
    return tuple(out)


# --- forming an image -------------------------------------------------------------------------


def _robot_depth(camera: Camera, scene_r, h: int, w: int) -> np.ndarray:
    """(H, W) float32 depth of the robot's rasterised parts [m] (inf elsewhere): each rod and arm
    segment, the sphere and the base drawn with a label, the label's depth looked up."""
    labels = np.zeros((h, w), np.int32)
    depths = [np.inf]
    f = camera.fx

    def seg(a3, b3, radius):
        pa, pb = camera.project(np.stack([a3, b3]))
        d = float(camera.depth(0.5 * (a3 + b3)[None])[0])
        if d <= 0:
            return
        depths.append(d)
        th = max(1, int(round(2 * radius * f / d + 3)))
        cv2.line(labels, tuple(int(round(v)) for v in pa), tuple(int(round(v)) for v in pb), len(depths) - 1, th)

    if scene_r.base_radius is not None:
        from .render import _base_outline

        poly = _base_outline(camera, scene_r.base_radius, scene_r.base_height)
        depths.append(float(np.linalg.norm(camera.center_world[:2])))  # the base's near side, about
        cv2.fillConvexPoly(labels, np.round(poly).astype(np.int32), len(depths) - 1)
    if scene_r.arms is not None:
        for a, b in scene_r.arms:
            seg(a, b, 0.5 * scene_r.arm_diameter)
    for rod in scene_r.rods:
        for a, b in zip(rod[:-1], rod[1:]):
            seg(a, b, 0.5 * scene_r.rod_diameter)
    if scene_r.sphere_center is not None:
        c = camera.project(scene_r.sphere_center[None])[0]
        d = float(camera.depth(scene_r.sphere_center[None])[0])
        depths.append(d - scene_r.sphere_radius)
        cv2.circle(labels, (int(round(c[0])), int(round(c[1]))), int(round(scene_r.sphere_radius * f / d + 2)),
                   len(depths) - 1, -1)
    return np.asarray(depths, np.float32)[labels]


def _light_field(camera: Camera, light: LabLight) -> np.ndarray:
    """(H, W) float32 illumination gain of ``light`` (smooth: made at 1/16 and resized)."""
    h, w = camera.height, camera.width
    gh, gw = max(2, h // 16), max(2, w // 16)
    v, u = np.mgrid[0:gh, 0:gw].astype(np.float32)
    u = 2 * u / (gw - 1) - 1
    v = 2 * v / (gh - 1) - 1
    g = 1.0 + light.gradient[0] * u + light.gradient[1] * v
    for su, sv, s, a in light.spots:
        g = g + a * np.exp(-((u - su) ** 2 + (v - sv) ** 2) / (2 * s * s))
    g = np.maximum(g, 0.2) * light.gain
    return cv2.resize(g.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)


def _draw_occluders(camera: Camera, scene: LabScene, light_dir, L: np.ndarray, depth: np.ndarray) -> None:
    """Occluders over the image ``L`` where they are nearer than ``depth`` (shaded tubes)."""
    for occ in scene.occluders:
        px, th, d = _tube_px(camera, occ.points, occ.radius)
        if d <= 0.01:
            continue
        rad = np.zeros_like(L)
        alpha = np.zeros_like(L)
        dep = np.full(L.shape, np.inf, np.float32)
        # a rounded shading across the tube: three nested strokes, brighter inside
        for k, (frac, shade) in enumerate(((1.0, 0.55), (0.7, 0.8), (0.35, 1.0))):
            _draw_aa(rad, alpha, dep, px, occ.albedo * shade, d, thickness=max(1.0, th * frac), closed=False)
        a = np.where(dep < depth, alpha, 0.0).astype(np.float32)
        L *= 1.0 - a
        L += a * rad


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    n = int(math.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    dx, dy = math.cos(angle), math.sin(angle)
    for t in np.linspace(-length / 2, length / 2, 4 * n):
        x, y = c + t * dx, c + t * dy
        k[int(round(y)) % n, int(round(x)) % n] += 1.0
    return k / k.sum()


def mix_lights(a: LabLight, b: LabLight, s: float) -> LabLight:
    """The light a fraction ``s`` (0..1) of the way from ``a`` to ``b`` (a drift between frames;
    spots are paired in order, the longer list's extra ones fade in or out)."""
    s = float(min(max(s, 0.0), 1.0))
    lerp = lambda x, y: (1 - s) * x + s * y  # noqa: E731
    spots = []
    for k in range(max(len(a.spots), len(b.spots))):
        if k < len(a.spots) and k < len(b.spots):
            spots.append(tuple(lerp(x, y) for x, y in zip(a.spots[k], b.spots[k])))
        elif k < len(a.spots):
            u, v, sg, amp = a.spots[k]
            spots.append((u, v, sg, (1 - s) * amp))
        else:
            u, v, sg, amp = b.spots[k]
            spots.append((u, v, sg, s * amp))
    return LabLight(gain=lerp(a.gain, b.gain), gradient=(lerp(a.gradient[0], b.gradient[0]),
                                                          lerp(a.gradient[1], b.gradient[1])),
                    spots=tuple(spots), ambient=lerp(a.ambient, b.ambient))


def lab_mean_images(
    twin: Twin,
    scene: LabScene,
    q,
    force=(0.0, 0.0, 0.0),
    moment=(0.0, 0.0, 0.0),
    *,
    layers: Sequence[CameraLayer] | None = None,
    cameras: Sequence[Camera] | None = None,
    equilibrium=None,
    occluders: bool = True,
) -> list[np.ndarray]:
    """Per camera, the lab scene's image before its light, noise and compression: the
    composited radiance (robot, room, occluders), vignetted and blurred (float32). The light
    field is smooth, so it is applied after the blur (:func:`expose_lab`): a scene that stands
    still is composited once and exposed under a drifting light frame by frame."""
    cams = list(twin.cameras) if cameras is None else list(cameras)
    if len(cams) != len(twin.cameras):
        raise InvalidRequest(f"cameras: expected {len(twin.cameras)}, got {len(cams)}")
    eq = equilibrium if equilibrium is not None else twin_equilibrium(twin, q, force, moment)
    layers = lab_layers(twin, scene, cams) if layers is None else layers
    scene_r = scene_from_equilibrium(eq)
    materials = {**dict(twin.materials), "rod": scene.rod_material}
    out = []
    for i, (cam, opt, layer) in enumerate(zip(cams, twin.optics, layers)):
        grid = twin.ray_grids[i] if cam is twin.cameras[i] else None
        R0 = render_radiance(cam, scene_r, opt, grid=grid, materials=materials, background=0.0)
        R1 = render_radiance(cam, scene_r, opt, grid=grid, materials=materials, background=1.0)
        T = np.clip(R1 - R0, 0.0, 1.0)
        robot_depth = _robot_depth(cam, scene_r, cam.height, cam.width)
        front = layer.depth < robot_depth
        behind = R0 + T * layer.radiance
        # a static part nearer than the robot: its own radiance over the robot over the fabric
        # (layer.radiance is alpha P + (1 - alpha) fabric)
        ahead = layer.radiance + (1.0 - layer.alpha) * (R0 + (T - 1.0) * layer.background)
        L = np.where(front, ahead, behind).astype(np.float32)
        if occluders and scene.occluders:
            _draw_occluders(cam, scene, opt.light_dir, L, np.minimum(robot_depth, layer.depth))
        L *= twin.vignettes[i]  # the lens's fall-off: a bumped camera keeps its lens
        L = cv2.GaussianBlur(L, (0, 0), opt.blur_sigma, borderType=cv2.BORDER_REFLECT)
        if scene.motion_blur_px > 0:
            L = cv2.filter2D(L, -1, _motion_kernel(scene.motion_blur_px, scene.motion_blur_angle),
                             borderType=cv2.BORDER_REFLECT)
        L.flags.writeable = False
        out.append(L)
    return out


def expose_lab(twin: Twin, scene: LabScene, means: Sequence[np.ndarray], light: int | LabLight = 0,
               rng: np.random.Generator | int | None = 0) -> list[np.ndarray]:
    """8-bit images from :func:`lab_mean_images`: under ``light`` (an index into the scene's
    lights, or a :class:`LabLight`), the twin's Poisson-Gaussian noise and quantisation (its
    exposure kernel), then the scene's JPEG compression."""
    if isinstance(light, LabLight):
        lit = light
    else:
        if not 0 <= int(light) < len(scene.lights):
            raise InvalidRequest(f"light: expected 0..{len(scene.lights) - 1}, got {light!r}")
        lit = scene.lights[int(light)]
    rng = _generator(rng)
    out = []
    for i, (mean, cam, opt) in enumerate(zip(means, twin.cameras, twin.optics)):
        L = mean * _light_field(cam, lit) + np.float32(lit.ambient) * twin.vignettes[i]
        image = np.empty((cam.height, cam.width), np.uint8)
        fast.expose_mean(np.ascontiguousarray(L, np.float32), float(opt.full_well), float(opt.read_noise),
                         float(opt.black_level), rng is not None, _noise_key(rng), fast.NORMAL_TABLE, image)
        if scene.jpeg_quality is not None:
            _, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(scene.jpeg_quality)])
            image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        out.append(image)
    return out


def lab_images(
    twin: Twin,
    scene: LabScene,
    q,
    force=(0.0, 0.0, 0.0),
    moment=(0.0, 0.0, 0.0),
    rng: np.random.Generator | int | None = 0,
    *,
    light: int | LabLight = 0,
    layers: Sequence[CameraLayer] | None = None,
    cameras: Sequence[Camera] | None = None,
    equilibrium=None,
    occluders: bool = True,
) -> list[np.ndarray]:
    """The cameras' 8-bit images of the twin's true robot at ``q`` [rad] under ``force`` [N]
    in the lab ``scene``, under its ``light``-th illumination (or a :class:`LabLight`).

    ``layers``: :func:`lab_layers` of these cameras (made when not given: about 0.5 s per
    camera at 2560 x 1920; keep them for a scene's frames). ``cameras``: the cameras that
    form the images (default the twin's true ones; e.g. a :func:`bumped_camera`).
    ``occluders``: draw the scene's occluders. ``rng``: the sensor noise (None: noiseless).
    :func:`lab_mean_images` then :func:`expose_lab`."""
    if not isinstance(light, LabLight) and not 0 <= int(light) < len(scene.lights):
        raise InvalidRequest(f"light: expected 0..{len(scene.lights) - 1}, got {light!r}")
    cams = list(twin.cameras) if cameras is None else list(cameras)
    means = lab_mean_images(twin, scene, q, force, moment, layers=layers, cameras=cams, equilibrium=equilibrium,
                            occluders=occluders)
    return expose_lab(twin, scene, means, light, rng)
