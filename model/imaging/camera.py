"""Pinhole cameras with OpenCV conventions: projection, its Jacobian, the calibration JSON.

A world point ``X`` [m] maps to camera coordinates ``X_cam = R(rvec) X + tvec`` (camera z
forward, x right, y down), then through the distortion model ``dist`` and the intrinsic
matrix ``K`` to pixels, exactly as :func:`cv2.projectPoints`. Pixel (0, 0) is the centre of
the top-left pixel (OpenCV). The JSON file is that of design.md section 5.

Supported distortion vectors: empty (none), 4, 5 or 8 coefficients
``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``; thin-prism and tilt terms are refused, since the
analytic Jacobian below does not model them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import ConfigError, InvalidRequest

_DIST_LENGTHS = (0, 4, 5, 8)


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera (OpenCV model). Arrays are read-only float64.

    ``K`` (3, 3) intrinsics [px]; ``dist`` distortion coefficients; ``rvec`` (3,) Rodrigues
    vector and ``tvec`` (3,) [m] of the world-to-camera transform ``X_cam = R X + t``.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray

    def __post_init__(self) -> None:
        for field_name in ("K", "dist", "rvec", "tvec"):
            arr = np.array(getattr(self, field_name), dtype=np.float64)
            arr.flags.writeable = False
            object.__setattr__(self, field_name, arr)
        R, _ = cv2.Rodrigues(self.rvec.reshape(3, 1))
        R.flags.writeable = False
        object.__setattr__(self, "_R", R)

    # --- derived quantities ----------------------------------------------------------
    @property
    def R_cam_world(self) -> np.ndarray:
        """Rotation (3, 3) of world vectors into the camera frame."""
        return self._R  # type: ignore[attr-defined]

    @property
    def center_world(self) -> np.ndarray:
        """Optical centre in the world frame [m], shape (3,)."""
        return -self.R_cam_world.T @ self.tvec

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, the OpenCV order."""
        return (self.width, self.height)

    def __repr__(self) -> str:
        return (
            f"Camera({self.name!r}, {self.width}x{self.height}, f=({self.fx:.1f}, {self.fy:.1f}),"
            f" c=({self.K[0, 2]:.1f}, {self.K[1, 2]:.1f}), centre={np.round(self.center_world, 4)})"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.name == other.name
            and self.size == other.size
            and all(
                np.array_equal(getattr(self, f), getattr(other, f)) for f in ("K", "dist", "rvec", "tvec")
            )
        )

    __hash__ = None  # type: ignore[assignment]

    # --- geometry --------------------------------------------------------------------
    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) [m] in the camera frame (..., 3) [m]."""
        p = np.asarray(points_world, dtype=np.float64)
        return p @ self.R_cam_world.T + self.tvec

    def depth(self, points_world: np.ndarray) -> np.ndarray:
        """Camera-frame z of world points (...,) [m]; positive in front of the camera."""
        p = np.asarray(points_world, dtype=np.float64)
        return p @ self.R_cam_world[2] + self.tvec[2]

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of world points (..., 3) [m], via :func:`cv2.projectPoints`.

        Points behind the camera give meaningless pixels: check :meth:`depth` first.
        """
        p = np.asarray(points_world, dtype=np.float64)
        if p.shape[-1] != 3:
            raise InvalidRequest(f"points: expected shape (..., 3), got {p.shape}")
        flat = np.ascontiguousarray(p.reshape(-1, 3))
        if flat.shape[0] == 0:
            return np.zeros(p.shape[:-1] + (2,))
        pix, _ = cv2.projectPoints(flat, self.rvec, self.tvec, self.K, self.dist)
        return pix.reshape(p.shape[:-1] + (2,))

    def project_with_jacobian(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) and the analytic Jacobian d(pixel)/d(point) (..., 2, 3) [px/m].

        Evaluates the same model as :func:`cv2.projectPoints` (the pixels agree with it to
        rounding); the Jacobian is the chain rule through ``R``, the perspective division,
        the distortion polynomial and ``K``.
        """
        p = np.asarray(points_world, dtype=np.float64)
        if p.shape[-1] != 3:
            raise InvalidRequest(f"points: expected shape (..., 3), got {p.shape}")
        shape = p.shape[:-1]
        pc = self.to_camera(p.reshape(-1, 3))
        X, Y, Z = pc[:, 0], pc[:, 1], pc[:, 2]
        iz = 1.0 / Z
        x, y = X * iz, Y * iz
        k = np.zeros(8)
        k[: self.dist.size] = self.dist
        k1, k2, p1, p2, k3, k4, k5, k6 = k
        r2 = x * x + y * y
        r4 = r2 * r2
        num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        radial = num / den
        dnum = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4
        dden = k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4
        dradial = (dnum * den - num * dden) / (den * den)  # d radial / d r2
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        pix = np.stack([fx * xd + cx, fy * yd + cy], axis=-1)
        # d(xd, yd)/d(x, y)
        a11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        a12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        a21 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        a22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        # d(x, y)/d(X, Y, Z) = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
        n = pc.shape[0]
        J = np.empty((n, 2, 3))
        J[:, 0, 0] = fx * a11 * iz
        J[:, 0, 1] = fx * a12 * iz
        J[:, 0, 2] = -fx * (a11 * x + a12 * y) * iz
        J[:, 1, 0] = fy * a21 * iz
        J[:, 1, 1] = fy * a22 * iz
        J[:, 1, 2] = -fy * (a21 * x + a22 * y) * iz
        J = J @ self.R_cam_world  # chain through X_cam = R X + t
        return pix.reshape(shape + (2,)), J.reshape(shape + (2, 3))

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit viewing directions (..., 3) in the world frame through pixels (..., 2)."""
        px = np.asarray(pixels, dtype=np.float64)
        flat = np.ascontiguousarray(px.reshape(-1, 1, 2))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        norm = cv2.undistortPoints(flat, self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        d = np.column_stack([norm, np.ones(len(norm))])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return (d @ self.R_cam_world).reshape(px.shape[:-1] + (3,))

    def scaled(self, factor: float) -> Camera:
        """The same camera with its image resampled by ``factor`` (0.5: half resolution).

        Pixel centres map as ``u' = factor * (u + 0.5) - 0.5`` (OpenCV's resize convention).
        """
        if not (factor > 0 and math.isfinite(factor)):
            raise InvalidRequest(f"factor: must be > 0, got {factor!r}")
        K = self.K.copy()
        K[0, 0] *= factor
        K[1, 1] *= factor
        K[0, 2] = factor * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = factor * (K[1, 2] + 0.5) - 0.5
        return replace(
            self, width=int(round(self.width * factor)), height=int(round(self.height * factor)), K=K
        )


# --- construction ---------------------------------------------------------------------


def look_at(
    name: str,
    eye: np.ndarray,
    target: np.ndarray,
    *,
    focal_px: float,
    width: int,
    height: int,
    up: np.ndarray = (0.0, 0.0, 1.0),
    dist: np.ndarray = (),
    principal_point: tuple[float, float] | None = None,
) -> Camera:
    """A camera at ``eye`` [m] looking at ``target`` [m], ``up`` appearing upward."""
    eye = np.asarray(eye, dtype=float)
    fwd = np.asarray(target, dtype=float) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, dtype=float))
    if np.linalg.norm(right) < 1e-9:
        raise InvalidRequest("up: must not be parallel to the viewing direction")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])  # rows: camera axes in world coordinates
    rvec, _ = cv2.Rodrigues(R)
    cx, cy = principal_point if principal_point is not None else ((width - 1) / 2.0, (height - 1) / 2.0)
    K = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    return Camera(name, int(width), int(height), K, np.asarray(dist, float), rvec.ravel(), -R @ eye)


def with_pose(camera: Camera, R_cam_world: np.ndarray, tvec: np.ndarray) -> Camera:
    """A copy of ``camera`` with another world-to-camera transform."""
    rvec, _ = cv2.Rodrigues(np.asarray(R_cam_world, dtype=float))
    return replace(camera, rvec=rvec.ravel(), tvec=np.asarray(tvec, dtype=float))


# --- JSON (design.md section 5) --------------------------------------------------------


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(f"{where}: must be finite, got {v!r}")
    return x


def _vector(where: str, v: Any, lengths: tuple[int, ...]) -> np.ndarray:
    if not isinstance(v, list):
        raise ConfigError(f"{where}: expected a list of numbers, got {type(v).__name__}")
    if len(v) not in lengths:
        want = " or ".join(str(n) for n in lengths)
        raise ConfigError(f"{where}: expected {want} numbers, got {len(v)}")
    return np.array([_number(f"{where}[{i}]", x) for i, x in enumerate(v)])


def camera_from_dict(data: Any, where: str = "camera") -> Camera:
    """Build and validate one camera from its JSON mapping; errors name the field."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected an object, got {type(data).__name__}")
    known = {"name", "width", "height", "K", "dist", "rvec", "tvec"}
    for key in ("name", "width", "height", "K", "dist", "rvec", "tvec"):
        if key not in data:
            raise ConfigError(f"{where}.{key}: missing")
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: unknown field")
    name = data["name"]
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}.name: expected a non-empty string, got {name!r}")
    size = {}
    for key in ("width", "height"):
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ConfigError(f"{where}.{key}: expected a positive integer, got {v!r}")
        size[key] = v
    K_rows = data["K"]
    if not isinstance(K_rows, list) or len(K_rows) != 3:
        raise ConfigError(f"{where}.K: expected 3 rows of 3 numbers")
    K = np.stack([_vector(f"{where}.K[{i}]", r, (3,)) for i, r in enumerate(K_rows)])
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"{where}.K: focal lengths K[0][0], K[1][1] must be > 0")
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ConfigError(f"{where}.K: must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    dist = _vector(f"{where}.dist", data["dist"], _DIST_LENGTHS)
    rvec = _vector(f"{where}.rvec", data["rvec"], (3,))
    tvec = _vector(f"{where}.tvec", data["tvec"], (3,))
    return Camera(name, size["width"], size["height"], K, dist, rvec, tvec)


def camera_to_dict(camera: Camera) -> dict[str, Any]:
    """The JSON mapping of one camera (plain lists of floats)."""
    return {
        "name": camera.name,
        "width": int(camera.width),
        "height": int(camera.height),
        "K": camera.K.tolist(),
        "dist": camera.dist.tolist(),
        "rvec": camera.rvec.tolist(),
        "tvec": camera.tvec.tolist(),
    }


def cameras_from_dict(data: Any) -> list[Camera]:
    """Validate a ``{"cameras": [...]}`` mapping; at least one camera, unique names."""
    if not isinstance(data, dict) or "cameras" not in data:
        raise ConfigError('cameras: expected an object {"cameras": [...]}')
    items = data["cameras"]
    if not isinstance(items, list) or not items:
        raise ConfigError("cameras: expected a non-empty list")
    cams = [camera_from_dict(c, f"cameras[{i}]") for i, c in enumerate(items)]
    names = [c.name for c in cams]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ConfigError(f"cameras[{i}].name: duplicate name {n!r}")
    return cams


def cameras_to_dict(cameras: list[Camera], **extra: Any) -> dict[str, Any]:
    """``{"cameras": [...]}`` plus any extra top-level entries (e.g. calibration residuals)."""
    return {"cameras": [camera_to_dict(c) for c in cameras], **extra}


def registered_to_robot(data: Any) -> bool:
    """Whether a calibration mapping's cameras were placed in the robot's frame by a board on
    the reference fixture: its ``calibration`` entry names the fixture (``trirod calibrate
    cameras`` and the page's camera calibration write it; docs/calibration.md).

    Such poses are the robot frame's own, to the board calibration's accuracy (0.01 deg,
    0.03 mm on the twin). A model calibration keeps them: refined on the rods they absorb the
    model's mismatch and move the sphere's measured position by 0.2 to 0.3 mm (docs/ik.md)."""
    if not isinstance(data, dict):
        return False
    cal = data.get("calibration")
    return isinstance(cal, dict) and cal.get("fixture") is not None


def load_camera_file(path: str | Path) -> tuple[list[Camera], dict[str, Any]]:
    """Read and validate a calibration JSON file (design.md section 5): the cameras and the
    file's other top-level entries (e.g. ``calibration``: how the cameras were calibrated)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"calibration file not found: {path}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON: {exc}") from None
    try:
        cams = cameras_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return cams, {k: v for k, v in data.items() if k != "cameras"}


def load_cameras(path: str | Path) -> list[Camera]:
    """Read and validate a calibration JSON file (design.md section 5)."""
    return load_camera_file(path)[0]


def save_cameras(cameras: list[Camera], path: str | Path, **extra: Any) -> None:
    """Write cameras as the calibration JSON that :func:`load_cameras` reads."""
    text = json.dumps(cameras_to_dict(list(cameras), **extra), indent=2)
    Path(path).write_text(text + "\n", encoding="utf-8")


def default_cameras(*, width: int = 2560, height: int = 1920) -> list[Camera]:
    """The setup's nominal cameras: two views 90 deg apart in azimuth, about 0.13 mm/px.

    Each is 0.46 m from the point (0, 0, 0.056) m between the arms' lowest reach and the
    platform's highest, looks down by 12 deg, has f = 3500 px at 2560 x 1920 (a 7.7 mm lens
    on 2.2 um pixels) and a mild barrel distortion. The whole robot stays in both views over
    the whole 0 to 90 deg joint box (arm tips at 90 deg 54 mm below the base top, the sphere
    at 172 mm), with at least 50 px to spare; the robot is taller (226 mm) than the 1920 px
    side allows at 0.1 mm/px. ``width``/``height`` other than the default rescale the camera.
    """
    cams = ring_cameras((math.radians(-45.0), math.radians(45.0)), ("left", "right"))
    if (width, height) != (2560, 1920):
        if abs(width / 2560 - height / 1920) > 1e-9:
            raise InvalidRequest(f"width, height: must keep the 4:3 aspect, got {width}x{height}")
        cams = [c.scaled(width / 2560) for c in cams]
    return cams


def webcam_cameras(
    *,
    width: int = 1920,
    height: int = 1080,
    hfov_deg: float = 65.0,
    distance: float = 0.40,
    k1: float = -0.22,
    k2: float = 0.08,
    azimuths_deg: tuple[float, float] = (-45.0, 45.0),
) -> list[Camera]:
    """Two webcam-class cameras (1280 x 720 to 1920 x 1080, 60 to 70 deg horizontal field of
    view, a wide lens's barrel distortion) in the default cameras' places but nearer, so that
    the robot (226 mm tall over the joint box) fills the shorter side: at 1920 x 1080 and 65
    deg, 0.27 mm per pixel at the robot (the paper's cameras: 0.13 mm), a rod 3.8 px wide."""
    if not (1 <= width <= 8192 and 1 <= height <= 8192):
        raise InvalidRequest(f"width, height: expected 1..8192 px, got {width} x {height}")
    if not 20.0 <= hfov_deg <= 120.0:
        raise InvalidRequest(f"hfov_deg: expected 20 to 120 deg, got {hfov_deg!r}")
    focal = 0.5 * width / math.tan(math.radians(0.5 * hfov_deg))
    return ring_cameras(tuple(math.radians(a) for a in azimuths_deg), ("left", "right"), distance=distance,
                        focal_px=focal, width=width, height=height, dist=(k1, k2, 0.0, 0.0, 0.0))


def ring_cameras(
    azimuths: tuple[float, ...] | list[float],
    names: tuple[str, ...] | list[str],
    *,
    target=(0.0, 0.0, 0.056),
    distance: float = 0.46,
    elevation: float = math.radians(12.0),
    focal_px: float = 3500.0,
    width: int = 2560,
    height: int = 1920,
    dist=(-0.05, 0.08, 0.0, 0.0, 0.0),
) -> list[Camera]:
    """Cameras on a ring around the robot, like :func:`default_cameras` (its parameters are
    the defaults) but at any ``azimuths`` [rad] (from +x towards +y): each ``distance`` [m]
    from ``target``, ``elevation`` [rad] above it, looking at it with z up."""
    if len(azimuths) != len(names) or not names:
        raise InvalidRequest(f"azimuths, names: need as many names as azimuths, got {len(names)} and {len(azimuths)}")
    target = np.asarray(target, float)
    cams = []
    for name, az in zip(names, azimuths):
        eye = target + distance * np.array(
            [math.cos(elevation) * math.cos(az), math.cos(elevation) * math.sin(az), math.sin(elevation)]
        )
        cams.append(look_at(name, eye, target, focal_px=focal_px, width=width, height=height, dist=dist))
    return cams
