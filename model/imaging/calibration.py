"""Camera calibration from views of a printed board: intrinsics, the cameras' poses in the
robot's world frame, and a quality report.

Inputs: views of a board (:mod:`model.imaging.boards`: a chessboard or, recommended, a
ChArUco board seen whole or in part) taken by every camera at the same instants, and one of
those views, the *reference view*, showing the board on its fixture on the robot's base at a
known :class:`FixturePose` (default: :data:`DEFAULT_FIXTURE`, upright on the base's axis,
centre 80 mm up, facing +x).

Steps (:func:`calibrate_from_detections`):

1. intrinsics of each camera: :func:`cv2.calibrateCameraExtended` on its own views (k1, k2,
   p1, p2, k3 held at 0 by default), once more without the views whose reprojection RMS
   exceeds three times the median (a corner on the wrong edge spoils a view);
2. first poses: each camera that sees the reference board is placed by :func:`cv2.solvePnP`
   of that view composed with the fixture pose; the others are chained to a placed camera
   by :func:`cv2.stereoCalibrate` on the views they share;
3. bundle adjustment (:func:`_bundle_adjust`): every camera's intrinsics and world pose and
   every other view's board pose, on all corners of all cameras, with the reference view's
   board held at the fixture pose. This uses each camera's reference view and the views the
   cameras share at once; OpenCV's ``stereoCalibrate`` handles two cameras with the same
   corners in both, ``calibrateMultiview`` no partial views across cameras and neither a
   board pose fixed in the world, hence the small hand-written solver
   (:func:`scipy.optimize.least_squares` with the analytic Jacobian of
   :func:`cv2.projectPoints`).

The :class:`CalibrationReport` gives the RMS per camera and per view, the views left out and
why, the image coverage of the corners, what each camera made of the reference view (seen,
from behind, out of its image) and the stereo consistency of every pair of cameras.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from ..errors import ConfigError, InvalidRequest, TriRodError
from .boards import Board, BoardDetection, detect_board, to_gray
from .camera import Camera, with_pose

__all__ = [
    "DEFAULT_FIXTURE",
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationReport",
    "CameraReport",
    "FixturePose",
    "ReferenceReport",
    "StereoReport",
    "ViewReport",
    "calibrate_cameras",
    "calibrate_from_detections",
    "facing_rotation",
    "fixture_from_dict",
    "load_fixture",
    "to_gray",
]


class CalibrationError(TriRodError):
    """Calibration could not be done from the given views; the message says why."""


# --- the fixture ------------------------------------------------------------------------------


def facing_rotation(azimuth: float, tilt: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """R_world_board of a board whose printed face looks towards ``azimuth`` [rad] (from +x
    towards +y), turned up by ``tilt`` [rad] (pi/2: lying flat, face up) and turned by
    ``roll`` [rad] about its face's normal (clockwise as a viewer in front sees it).

    At (0, 0, 0) the board stands upright facing +x and reads normally for a viewer on the
    +x axis: board x is world +y, board y is world -z, board z is world -x."""
    ca, sa, ct, st = math.cos(azimuth), math.sin(azimuth), math.cos(tilt), math.sin(tilt)
    out = np.array([ca * ct, sa * ct, st])  # the face's outward normal: board -z
    right = np.array([-sa, ca, 0.0])  # board x for a viewer in front, level
    down = np.cross(right, out)  # board y
    cr, sr = math.cos(roll), math.sin(roll)
    return np.column_stack([cr * right + sr * down, -sr * right + cr * down, -out])


def _finite_vector(where: str, v: Any, n: int) -> np.ndarray:
    if isinstance(v, (str, bytes)) or not hasattr(v, "__len__") or len(v) != n:
        raise ConfigError(f"{where}: expected {n} numbers, got {v!r}")
    out = []
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) or not math.isfinite(x):
            raise ConfigError(f"{where}[{i}]: expected a finite number, got {x!r}")
        out.append(float(x))
    return np.array(out)


@dataclass(frozen=True)
class FixturePose:
    """Where the reference board sits in the world frame: the centre of its squares
    ``center`` [m] and the rotation vector of R_world_board ``rotation_vector`` [rad]
    (board frame: :mod:`model.imaging.boards`). :meth:`facing` builds one from angles."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.080)
    rotation_vector: tuple[float, float, float] = tuple(cv2.Rodrigues(facing_rotation(0.0))[0].ravel())

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", tuple(_finite_vector("fixture.center_m", self.center, 3)))
        object.__setattr__(self, "rotation_vector",
                           tuple(_finite_vector("fixture.rotation_vector", self.rotation_vector, 3)))

    @classmethod
    def facing(cls, center=(0.0, 0.0, 0.080), azimuth: float = 0.0, tilt: float = 0.0,
               roll: float = 0.0) -> FixturePose:
        """The board centred at ``center`` [m], its face towards ``azimuth``, ``tilt``,
        ``roll`` [rad] (:func:`facing_rotation`)."""
        for name, v in (("azimuth", azimuth), ("tilt", tilt), ("roll", roll)):
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise InvalidRequest(f"fixture.{name}: expected a finite angle [rad], got {v!r}")
        rv, _ = cv2.Rodrigues(facing_rotation(float(azimuth), float(tilt), float(roll)))
        return cls(tuple(center), tuple(rv.ravel()))

    @property
    def R_world_board(self) -> np.ndarray:
        R, _ = cv2.Rodrigues(np.asarray(self.rotation_vector, float).reshape(3, 1))
        return R

    def t_world_board(self, board: Board) -> np.ndarray:
        """World position [m] of the board frame's origin (the corner of the black square)."""
        return np.asarray(self.center, float) - self.R_world_board @ board.center

    @property
    def normal_world(self) -> np.ndarray:
        """Outward normal of the printed face in the world (towards its viewers)."""
        return -self.R_world_board[:, 2]

    def to_dict(self) -> dict[str, Any]:
        n = self.normal_world
        return {"center_m": list(self.center), "rotation_vector": list(self.rotation_vector),
                "R_world_board": self.R_world_board.tolist(), "face_normal_world": n.tolist()}


DEFAULT_FIXTURE = FixturePose()
"""Upright on the robot's axis, centre of the squares at z = 80 mm, the printed face towards
+x (between the two default cameras, which both see it at 45 deg), board x along world +y."""


def fixture_from_dict(data: Any, where: str = "fixture") -> FixturePose:
    """A fixture pose from JSON data: ``center_m`` [3] and either ``rotation_vector`` [3]
    (of R_world_board) or any of ``azimuth_rad``, ``tilt_rad``, ``roll_rad`` (default 0)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected an object, got {type(data).__name__}")
    angles = {"azimuth_rad", "tilt_rad", "roll_rad"}
    known = {"center_m", "rotation_vector"} | angles | {"R_world_board", "face_normal_world"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: unknown field")
    if "center_m" not in data:
        raise ConfigError(f"{where}.center_m: missing")
    center = _finite_vector(f"{where}.center_m", data["center_m"], 3)
    if "rotation_vector" in data:
        if angles & set(data):
            raise ConfigError(f"{where}: give rotation_vector or the angles, not both")
        return FixturePose(tuple(center), tuple(_finite_vector(f"{where}.rotation_vector", data["rotation_vector"], 3)))
    vals = {}
    for key in sorted(angles):
        v = data.get(key, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where}.{key}: expected a finite angle [rad], got {v!r}")
        vals[key] = float(v)
    return FixturePose.facing(tuple(center), vals["azimuth_rad"], vals["tilt_rad"], vals["roll_rad"])


def load_fixture(path: str | Path) -> FixturePose:
    """Read a fixture pose JSON file (:func:`fixture_from_dict`)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"fixture file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON: {exc}") from None
    try:
        return fixture_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


# --- options and report -----------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationOptions:
    """How :func:`calibrate_from_detections` works."""

    fix_k3: bool = True
    """Hold k3 at 0: OpenCV's advice for lenses that are not wide-angle (the setup's lenses
    see +-20 deg, where a free k3 trades off against k1, k2 and the focal length)."""
    min_views: int = 3
    """Fewest usable views per camera."""
    outlier_factor: float = 3.0
    """A view whose median corner residual, or whose RMS once its outlier corners are left
    out, exceeds this times the median over the camera's views is left out..."""
    outlier_floor_px: float = 0.15
    """...unless its RMS is below this [px]."""
    corner_floor_px: float = 0.25
    """A single corner whose residual exceeds max(5 x the camera's RMS, this) [px] is left
    out (a corner refined onto a marker's edge on a very oblique view, a glint)."""
    coverage_warning: float = 0.5
    """Warn when a camera's corners cover less than this fraction of its image."""
    require_reference: bool = True
    """Every camera must see the reference board; otherwise a camera that does not is
    placed through the views it shares with the others (and a warning says so)."""
    bundle_adjust: bool = True
    """Refine everything jointly (step 3); False keeps step 2's chained poses."""

    def __post_init__(self) -> None:
        if isinstance(self.min_views, bool) or not isinstance(self.min_views, int) or self.min_views < 3:
            raise InvalidRequest(f"options.min_views: need an integer >= 3, got {self.min_views!r}")
        if not (self.outlier_factor > 1):
            raise InvalidRequest(f"options.outlier_factor: must be > 1, got {self.outlier_factor!r}")
        if not (0 <= self.coverage_warning <= 1):
            raise InvalidRequest(f"options.coverage_warning: must be in [0, 1], got {self.coverage_warning!r}")


@dataclass(frozen=True)
class ViewReport:
    """One view of one camera."""

    view: int
    name: str
    corners: int
    """Corners found (0 when the board was not found)."""
    used: bool
    corners_rejected: int
    """Corners found but left out as outliers."""
    rms_px: float | None
    """Reprojection RMS of this view under the final calibration [px] (None when not used)."""
    reason: str = ""
    """Why the view was left out (empty when used)."""


@dataclass(frozen=True)
class ReferenceReport:
    """What one camera made of the reference view."""

    seen: bool
    message: str
    """Empty when seen; else e.g. "sees the reference board from behind"."""
    corners: int = 0
    rms_px: float | None = None
    """Reprojection RMS of the reference corners with the board at the fixture pose [px]."""
    obliquity_deg: float | None = None
    """Angle between the board's face normal and the direction to the camera (> 90: behind)."""
    own_pose_position_mm: float | None = None
    """Distance between the calibrated camera centre and the one from this camera's own
    :func:`cv2.solvePnP` of the reference view [mm]."""
    own_pose_rotation_deg: float | None = None


@dataclass(frozen=True)
class CameraReport:
    name: str
    width: int
    height: int
    rms_px: float
    """Reprojection RMS over the camera's used views, final calibration [px]."""
    intrinsic_rms_px: float
    """RMS of its own intrinsic calibration (step 1) [px]."""
    views_used: int
    views: tuple[ViewReport, ...]
    coverage: float
    """Fraction of the image inside the convex hull of some used view's corners."""
    reference: ReferenceReport
    focal_std_px: tuple[float, float]
    """Standard deviations of fx, fy from step 1 (:func:`cv2.calibrateCameraExtended`)."""
    principal_point_std_px: tuple[float, float]


@dataclass(frozen=True)
class StereoReport:
    """Consistency of one pair of cameras (``second`` relative to ``first``)."""

    first: str
    second: str
    shared_views: int
    stereo_rms_px: float
    """RMS of :func:`cv2.stereoCalibrate` on the shared views, intrinsics of step 1 [px]."""
    baseline_mm: float
    vs_final_rotation_deg: float
    """stereoCalibrate's relative pose against the final cameras' relative pose."""
    vs_final_translation_mm: float
    vs_reference_rotation_deg: float | None
    """stereoCalibrate's relative pose against the one from the two cameras' own
    reference-view poses (None unless both see the reference)."""
    vs_reference_translation_mm: float | None
    epipolar_rms_px: float
    """RMS distance of the shared corners to their epipolar lines, final cameras
    (undistorted, symmetric, in the pixels of each image) [px]."""
    epipolar_max_px: float


@dataclass(frozen=True)
class CalibrationReport:
    """Everything a person needs to judge a calibration (:meth:`to_dict` for JSON)."""

    board: dict
    fixture: dict
    reference_view: int
    reference_name: str
    rms_px: float
    """Reprojection RMS over every used corner of every camera [px]."""
    cameras: tuple[CameraReport, ...]
    stereo: tuple[StereoReport, ...]
    warnings: tuple[str, ...]
    bundle_adjusted: bool
    options: dict = field(default_factory=dict)

    def camera(self, name: str) -> CameraReport:
        for c in self.cameras:
            if c.name == name:
                return c
        raise InvalidRequest(f"camera: no camera named {name!r} in the report")

    def to_dict(self) -> dict[str, Any]:
        def conv(x):
            if isinstance(x, tuple):
                return [conv(v) for v in x]
            if isinstance(x, dict):
                return {k: conv(v) for k, v in x.items()}
            if hasattr(x, "__dataclass_fields__"):
                return {k: conv(getattr(x, k)) for k in x.__dataclass_fields__}
            if isinstance(x, np.ndarray):
                return x.tolist()
            if isinstance(x, np.generic):
                return x.item()
            return x

        return conv(self)

    def file_entry(self, report_file: str | None = None, made_at: float | None = None) -> dict[str, Any]:
        """The calibration file's ``calibration`` entry: board, fixture (so the poses count as
        registered to the robot's frame, :func:`~model.imaging.camera.registered_to_robot`),
        RMS per camera, warnings, the full report's file name when it was written and
        ``made_at`` (Unix time [s], given by the caller that saves it) when given."""
        rep = self.to_dict()
        entry = {"board": rep["board"], "fixture": rep["fixture"], "rms_px": [c.rms_px for c in self.cameras],
                 "warnings": list(self.warnings)}
        if made_at is not None:
            entry = {"made_at": float(made_at), **entry}
        return entry if report_file is None else {"report": report_file, **entry}


# --- helpers ----------------------------------------------------------------------------------


def _rotation_deg(R: np.ndarray) -> float:
    """Angle of a rotation [deg] (from its rotation vector: exact down to 1e-12 deg)."""
    rv, _ = cv2.Rodrigues(np.asarray(R, float))
    return math.degrees(float(np.linalg.norm(rv)))


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _pose(R.T, -R.T @ t)


def _T_of(camera: Camera) -> np.ndarray:
    return _pose(camera.R_cam_world, camera.tvec)


def _pose_gap(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
    """(rotation [deg], translation [mm]) between two transforms of the same kind."""
    return _rotation_deg(Ta[:3, :3] @ Tb[:3, :3].T), 1e3 * float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))


def _object(board: Board, det: BoardDetection) -> np.ndarray:
    return board.corner_points()[det.ids]


def _view_rms(obj, img, rvec, tvec, K, dist) -> float:
    p, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - img) ** 2, axis=1))))


def _coverage(dets: list[BoardDetection], size: tuple[int, int]) -> float:
    w, h = size
    f = 8
    mask = np.zeros(((h + f - 1) // f, (w + f - 1) // f), np.uint8)
    for d in dets:
        hull = cv2.convexHull((d.points / f).astype(np.float32))
        cv2.fillConvexPoly(mask, np.round(hull * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    return float(mask.mean())


# --- step 1: intrinsics -----------------------------------------------------------------------


@dataclass
class _Intrinsics:
    K: np.ndarray
    dist: np.ndarray
    rms: float
    used: list[int]
    poses: dict[int, tuple[np.ndarray, np.ndarray]]  # view -> (rvec, tvec) of T_cam_board
    rejected: dict[int, str]
    std: np.ndarray
    dets: dict[int, BoardDetection]  # used views, without their outlier corners
    dropped: dict[int, int]  # view -> corners left out


def _subset(det: BoardDetection, keep: np.ndarray) -> BoardDetection:
    return BoardDetection(det.ids[keep], det.points[keep], det.image_size)


def _intrinsics(board: Board, dets: list[BoardDetection], size: tuple[int, int], views: list[int],
                options: CalibrationOptions, name: str) -> _Intrinsics:
    """calibrateCameraExtended, then again without outliers: views whose median corner
    residual is over ``outlier_factor`` x the views' median, then single corners over
    max(5 x RMS, ``corner_floor_px``), then views whose RMS is over ``outlier_factor`` x the
    median RMS (each limit at least ``outlier_floor_px``)."""
    flags = cv2.CALIB_FIX_K3 if options.fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rejected: dict[int, str] = {}
    cur = {v: dets[v] for v in views}

    def run():
        if len(cur) < options.min_views:
            raise CalibrationError(f"camera {name}: the board is usable in {len(cur)} views, need at least "
                                   f"{options.min_views}")
        vs = sorted(cur)
        obj = [_object(board, cur[v]).astype(np.float32) for v in vs]
        img = [cur[v].points.astype(np.float32).reshape(-1, 1, 2) for v in vs]
        try:
            rms, K, dist, rvecs, tvecs, std, _, per_view = cv2.calibrateCameraExtended(
                obj, img, size, None, None, flags=flags, criteria=crit)
        except cv2.error as exc:
            raise CalibrationError(f"camera {name}: OpenCV could not calibrate: {exc.err}") from None
        return vs, float(rms), K, dist, rvecs, tvecs, std, np.asarray(per_view, float).ravel()

    def residuals(vs, K, dist, rvecs, tvecs):
        out = []
        for v, r, t in zip(vs, rvecs, tvecs):
            p, _ = cv2.projectPoints(_object(board, cur[v]), r, t, K, dist)
            out.append(np.linalg.norm(p.reshape(-1, 2) - cur[v].points, axis=1))
        return out

    def drop_views(vs, values, what):
        med = float(np.median(values))
        limit = max(options.outlier_factor * med, options.outlier_floor_px)
        bad = [v for v, e in zip(vs, values) if e > limit]
        if not bad or len(vs) - len(bad) < options.min_views:
            return False
        for v, e in zip(vs, values):
            if e > limit:
                rejected[v] = f"{what} {e:.3f} px, over {options.outlier_factor:g} x the views' median {med:.3f} px"
                del cur[v]
        return True

    # 1. views that are wrong as a whole (a corner grid named in the wrong order): by the
    #    median of their corner residuals, which one bad corner does not move
    vs, rms, K, dist, rvecs, tvecs, std, per_view = run()
    if drop_views(vs, [float(np.median(e)) for e in residuals(vs, K, dist, rvecs, tvecs)], "median corner residual"):
        vs, rms, K, dist, rvecs, tvecs, std, per_view = run()
    # 2. single corners
    dropped: dict[int, int] = {}
    limit = max(5.0 * rms, options.corner_floor_px)
    for v, err in zip(vs, residuals(vs, K, dist, rvecs, tvecs)):
        keep = err <= limit
        if not keep.all():
            if keep.sum() < 6:
                rejected[v] = f"{int((~keep).sum())} of {keep.size} corners off by over {limit:.2f} px"
                del cur[v]
            else:
                dropped[v] = int((~keep).sum())
                cur[v] = _subset(cur[v], keep)
    if dropped or len(cur) != len(vs):
        vs, rms, K, dist, rvecs, tvecs, std, per_view = run()
    # 3. views still poor as a whole
    if drop_views(vs, per_view, "reprojection RMS"):
        vs, rms, K, dist, rvecs, tvecs, std, per_view = run()
    poses = {v: (np.asarray(r, float).ravel(), np.asarray(t, float).ravel()) for v, r, t in zip(vs, rvecs, tvecs)}
    d = np.zeros(5)
    flat = np.asarray(dist, float).ravel()
    d[: min(5, flat.size)] = flat[:5]
    return _Intrinsics(K, d, rms, vs, poses, rejected, np.asarray(std, float).ravel(), dict(cur), dropped)


def _pnp(board: Board, det: BoardDetection, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    obj = _object(board, det)
    ok, rvec, tvec = cv2.solvePnP(obj, det.points, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError("solvePnP failed on the reference view")
    rvec, tvec = cv2.solvePnPRefineLM(obj, det.points, K, dist, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return _pose(R, tvec)


# --- step 2: stereo ---------------------------------------------------------------------------


def _shared(da: BoardDetection, db: BoardDetection) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids, ia, ib = np.intersect1d(da.ids, db.ids, return_indices=True)
    return ids, da.points[ia], db.points[ib]


def _stereo(board: Board, dets_a, dets_b, views, ia: _Intrinsics, ib: _Intrinsics, size_a):
    obj, pa, pb = [], [], []
    pts = board.corner_points()
    for v in views:
        ids, a, b = _shared(dets_a[v], dets_b[v])
        if len(ids) < 6:
            continue
        obj.append(pts[ids].astype(np.float32))
        pa.append(a.astype(np.float32).reshape(-1, 1, 2))
        pb.append(b.astype(np.float32).reshape(-1, 1, 2))
    if len(obj) < 3:
        return None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, *_, R, T, _, _ = cv2.stereoCalibrate(obj, pa, pb, ia.K, ia.dist, ib.K, ib.dist, size_a, criteria=crit,
                                              flags=cv2.CALIB_FIX_INTRINSIC)
    return float(rms), _pose(R, T), len(obj)


# --- step 3: bundle adjustment ----------------------------------------------------------------


class _BundleProblem:
    """The joint least-squares problem of step 3.

    Unknowns ``x``: per camera fx, fy, cx, cy, k1, k2, p1, p2 (and k3 unless held at 0),
    the rotation vector and translation of T_cam_world; then per view but the reference the
    rotation vector and translation of T_world_board. Residuals: projected minus detected
    pixels of every used corner; the reference view's board stays at the fixture pose."""

    def __init__(self, board, dets, used, intr, T_cw, T_wb, reference, fix_k3):
        self.n_cam = len(intr)
        self.nd = 4 if fix_k3 else 5
        self.ncp = 4 + self.nd + 6
        self.reference = reference
        self.views = sorted(v for v in T_wb if v != reference)
        self.vcol = {v: i for i, v in enumerate(self.views)}
        self.T_ref = T_wb[reference]
        pts = board.corner_points()
        self.blocks = [(k, v, pts[dets[k][v].ids], dets[k][v].points) for k in range(self.n_cam) for v in used[k]]
        self.n_res = sum(2 * len(b[2]) for b in self.blocks)
        x0 = []
        for k in range(self.n_cam):
            K, d = intr[k].K, intr[k].dist
            rv, _ = cv2.Rodrigues(T_cw[k][:3, :3])
            x0 += [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[: self.nd], *rv.ravel(), *T_cw[k][:3, 3]]
        for v in self.views:
            rv, _ = cv2.Rodrigues(T_wb[v][:3, :3])
            x0 += [*rv.ravel(), *T_wb[v][:3, 3]]
        self.x0 = np.array(x0, float)

    def cameras(self, x):
        """Per camera (K, dist (5,), rvec, tvec of T_cam_world)."""
        out = []
        for k in range(self.n_cam):
            p = x[k * self.ncp:(k + 1) * self.ncp]
            K = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
            d = np.zeros(5)
            d[: self.nd] = p[4:4 + self.nd]
            out.append((K, d, p[4 + self.nd:7 + self.nd], p[7 + self.nd:10 + self.nd]))
        return out

    def board_pose(self, x, v):
        """(R_world_board, t_world_board, dR/drvec (3, 9) or None for the fixed reference)."""
        if v == self.reference:
            return self.T_ref[:3, :3], self.T_ref[:3, 3], None
        i = self.n_cam * self.ncp + 6 * self.vcol[v]
        R, dR = cv2.Rodrigues(x[i:i + 3])
        return R, x[i + 3:i + 6], dR

    def evaluate(self, x, jac: bool):
        """Residuals (n_res,) [px] and, with ``jac``, their analytic Jacobian (n_res, x.size)."""
        cams = self.cameras(x)
        res = np.empty(self.n_res)
        J = np.zeros((self.n_res, x.size)) if jac else None
        row, nd, ncp = 0, self.nd, self.ncp
        poses = {}
        for k, v, obj, img in self.blocks:
            if v not in poses:
                poses[v] = self.board_pose(x, v)
            R_wb, t_wb, dR = poses[v]
            Xw = obj @ R_wb.T + t_wb
            K, d, rv, tv = cams[k]
            p, Jp = cv2.projectPoints(Xw, rv, tv, K, d)
            n = len(obj)
            rows = slice(row, row + 2 * n)
            res[rows] = (p.reshape(-1, 2) - img).ravel()
            if jac:
                c0 = k * ncp  # projectPoints' columns: rvec, tvec, (fx, fy), (cx, cy), dist
                J[rows, c0:c0 + 4] = Jp[:, 6:10]
                J[rows, c0 + 4:c0 + 4 + nd] = Jp[:, 10:10 + nd]
                J[rows, c0 + 4 + nd:c0 + 10 + nd] = Jp[:, 0:6]
                if dR is not None:
                    R_cw, _ = cv2.Rodrigues(rv)
                    dp = (Jp[:, 3:6] @ R_cw).reshape(n, 2, 3)  # d pixel / d world point
                    dX_dr = np.einsum("irc,nc->nri", dR.reshape(3, 3, 3), obj)  # d(R_wb X) / d rvec
                    v0 = self.n_cam * ncp + 6 * self.vcol[v]
                    J[rows, v0:v0 + 3] = np.einsum("nax,nxi->nai", dp, dX_dr).reshape(2 * n, 3)
                    J[rows, v0 + 3:v0 + 6] = dp.reshape(2 * n, 3)
            row += 2 * n
        return res, J


def _bundle_adjust(board, dets, used, intr, T_cw, T_wb, reference, fix_k3):
    """Solve :class:`_BundleProblem` (Levenberg-Marquardt, analytic Jacobian); returns
    (K, dist, T_cam_world) per camera and T_world_board per view."""
    prob = _BundleProblem(board, dets, used, intr, T_cw, T_wb, reference, fix_k3)
    sol = least_squares(lambda x: prob.evaluate(x, False)[0], prob.x0, jac=lambda x: prob.evaluate(x, True)[1],
                        method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    out_cams = []
    for K, d, rv, tv in prob.cameras(sol.x):
        R, _ = cv2.Rodrigues(rv)
        out_cams.append((K, d, _pose(R, tv)))
    out_wb = {}
    for v in T_wb:
        R, t, _ = prob.board_pose(sol.x, v)
        out_wb[v] = _pose(R, t)
    return out_cams, out_wb


# --- the calibration --------------------------------------------------------------------------


def _diagnose_reference(camera: Camera, board: Board, fixture: FixturePose, det: BoardDetection,
                        ref_name: str) -> tuple[str, float]:
    """Why a placed camera does not see the reference board, and its obliquity [deg]."""
    c = fixture.center
    to_cam = camera.center_world - np.asarray(c)
    cos_ob = float(fixture.normal_world @ to_cam / np.linalg.norm(to_cam))
    obliquity = math.degrees(math.acos(max(-1.0, min(1.0, cos_ob))))
    if cos_ob <= 0:
        return "sees the reference board from behind", obliquity
    w, h = board.extent
    R, t = fixture.R_world_board, fixture.t_world_board(board)
    corners = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0], [w / 2, h / 2, 0]]) @ R.T + t
    if np.any(camera.depth(corners) <= 0):
        return "has the reference board behind it", obliquity
    px = camera.project(corners)
    inside = (px[:, 0] >= 0) & (px[:, 0] < camera.width) & (px[:, 1] >= 0) & (px[:, 1] < camera.height)
    if not inside.any():
        return "does not have the reference board in its image", obliquity
    part = "" if inside.all() else " (the board is partly out of its image)"
    return (f"does not find the reference board in view {ref_name}{part}: {det.message or 'not usable'}; it faces "
            f"the camera at {obliquity:.0f} deg"), obliquity


def calibrate_from_detections(
    detections: Sequence[Sequence[BoardDetection]],
    board: Board,
    fixture: FixturePose = DEFAULT_FIXTURE,
    *,
    names: Sequence[str] | None = None,
    reference: int = 0,
    view_names: Sequence[str] | None = None,
    options: CalibrationOptions = CalibrationOptions(),
) -> tuple[tuple[Camera, ...], CalibrationReport]:
    """Cameras in the robot's world frame and the quality report, from board detections.

    ``detections[k][v]``: :func:`detect_board` of view ``v`` by camera ``k``; views with the
    same index were taken at the same instant (the board did not move). View ``reference``
    shows the board at ``fixture``. ``names``: the cameras' names (default camera0, ...);
    ``view_names``: labels of the views in the report (default 000, 001, ...).
    Raises :class:`CalibrationError` (the message names the camera and the view) when it
    cannot be done, :class:`InvalidRequest` on malformed input."""
    if not isinstance(options, CalibrationOptions):
        raise InvalidRequest("options: expected CalibrationOptions")
    if not isinstance(fixture, FixturePose):
        raise InvalidRequest("fixture: expected a FixturePose")
    n_cam = len(detections)
    if n_cam == 0:
        raise InvalidRequest("detections: need at least one camera")
    n_view = len(detections[0])
    if any(len(d) != n_view for d in detections):
        raise InvalidRequest("images: every camera needs the same number of views")
    if isinstance(reference, bool) or not isinstance(reference, (int, np.integer)) or not 0 <= reference < n_view:
        raise InvalidRequest(f"reference: view {reference} does not exist ({n_view} views)")
    names = list(names) if names is not None else [f"camera{k}" for k in range(n_cam)]
    if len(names) != n_cam or len(set(names)) != n_cam:
        raise InvalidRequest(f"names: need {n_cam} distinct camera names, got {names!r}")
    view_names = list(view_names) if view_names is not None else [f"{v:03d}" for v in range(n_view)]
    if len(view_names) != n_view:
        raise InvalidRequest(f"view_names: need {n_view} names, got {len(view_names)}")
    sizes = []
    for k, dets in enumerate(detections):
        for v, d in enumerate(dets):
            if not isinstance(d, BoardDetection):
                raise InvalidRequest(f"detections[{k}][{v}]: expected a BoardDetection")
            if d.image_size != dets[0].image_size:
                raise InvalidRequest(f"images: camera {names[k]} view {view_names[v]} is {d.image_size[0]}x"
                                     f"{d.image_size[1]}, its first view {dets[0].image_size[0]}x"
                                     f"{dets[0].image_size[1]}")
            if d.found and d.ids.size and (d.ids.min() < 0 or d.ids.max() >= board.n_corners):
                raise InvalidRequest(f"detections[{k}][{v}]: corner ids outside the board")
        sizes.append(tuple(dets[0].image_size))
    ref_name = view_names[reference]

    # step 1: intrinsics
    intr = []
    for k in range(n_cam):
        found = [v for v in range(n_view) if detections[k][v].found]
        intr.append(_intrinsics(board, list(detections[k]), sizes[k], found, options, names[k]))
    used = [list(i.used) for i in intr]
    clean = [i.dets for i in intr]  # per camera: view -> detection without outlier corners

    # step 2: first poses
    T_wb_fix = _pose(fixture.R_world_board, fixture.t_world_board(board))
    own: dict[int, np.ndarray] = {}  # camera -> T_cam_world from its own reference PnP
    for k in range(n_cam):
        if reference in intr[k].used:
            T_cb = _pnp(board, clean[k][reference], intr[k].K, intr[k].dist)
            own[k] = T_cb @ _inv(T_wb_fix)
    if not own:
        why = "; ".join(f"{names[k]}: {intr[k].rejected.get(reference) or detections[k][reference].message}"
                        for k in range(n_cam))
        raise CalibrationError(f"no camera sees the reference board in view {ref_name} ({why})")
    T_cw: dict[int, np.ndarray] = {}
    anchor = min(own)
    T_cw[anchor] = own[anchor]
    stereo: dict[tuple[int, int], tuple[float, np.ndarray, int]] = {}
    for a in range(n_cam):
        for b in range(a + 1, n_cam):
            both = sorted(set(used[a]) & set(used[b]))
            r = _stereo(board, clean[a], clean[b], both, intr[a], intr[b], sizes[a]) if len(both) >= 3 else None
            if r is not None:
                stereo[(a, b)] = r
    while len(T_cw) < n_cam:
        best = None
        for (a, b), (rms, T_ba, n) in stereo.items():
            if (a in T_cw) != (b in T_cw) and (best is None or n > best[0]):
                best = (n, a, b, T_ba)
        if best is None:
            lost = [names[k] for k in range(n_cam) if k not in T_cw]
            raise CalibrationError(f"camera {lost[0]}: shares fewer than 3 usable views with the placed cameras "
                                   f"({', '.join(names[k] for k in T_cw)}); take views that both see")
        _, a, b, T_ba = best
        if a in T_cw:
            T_cw[b] = T_ba @ T_cw[a]
        else:
            T_cw[a] = _inv(T_ba) @ T_cw[b]
    for k in range(n_cam):  # cameras that see the reference start from their own pose
        if k in own:
            T_cw[k] = own[k]

    # reference: every camera must see it (or is placed through the others)
    warnings: list[str] = []
    ref_msgs: dict[int, tuple[str, float]] = {}
    for k in range(n_cam):
        if k in own:
            continue
        placed = with_pose(Camera(names[k], *sizes[k], intr[k].K, intr[k].dist, np.zeros(3), np.zeros(3)),
                           T_cw[k][:3, :3], T_cw[k][:3, 3])
        det = detections[k][reference]
        if reference in intr[k].rejected:
            det = BoardDetection(det.ids, det.points, det.image_size, intr[k].rejected[reference])
        msg, ob = _diagnose_reference(placed, board, fixture, det, ref_name)
        ref_msgs[k] = (msg, ob)
        if options.require_reference:
            raise CalibrationError(f"camera {names[k]} {msg}")
        warnings.append(f"camera {names[k]} {msg}; placed through the views it shares with the other cameras")

    # board poses of the other views, from the first placed camera that saw each
    T_wb: dict[int, np.ndarray] = {reference: T_wb_fix}
    for v in range(n_view):
        if v == reference:
            continue
        for k in range(n_cam):
            if v in intr[k].poses:
                rv, tv = intr[k].poses[v]
                R, _ = cv2.Rodrigues(rv)
                T_wb[v] = _inv(T_cw[k]) @ _pose(R, tv)
                break

    # step 3: bundle adjustment
    if options.bundle_adjust:
        final, T_wb = _bundle_adjust(board, clean, used, intr, [T_cw[k] for k in range(n_cam)], T_wb,
                                     reference, options.fix_k3)
    else:
        final = [(intr[k].K, intr[k].dist, T_cw[k]) for k in range(n_cam)]
        # without refinement every view's board pose is the one seen by its camera
    cameras = []
    for k, (K, d, T) in enumerate(final):
        rv, _ = cv2.Rodrigues(T[:3, :3])
        cameras.append(Camera(names[k], sizes[k][0], sizes[k][1], K, d, rv.ravel(), T[:3, 3]))

    # report
    pts = board.corner_points()
    cam_reports, all_sq, all_n = [], 0.0, 0
    for k, cam in enumerate(cameras):
        T_c = _T_of(cam)
        views, sq, n = [], 0.0, 0
        for v in range(n_view):
            det = clean[k].get(v, detections[k][v])
            if v in intr[k].used:
                if options.bundle_adjust or v == reference:
                    T_cb = T_c @ T_wb[v]
                else:
                    R, _ = cv2.Rodrigues(intr[k].poses[v][0])
                    T_cb = _pose(R, intr[k].poses[v][1])
                rv, _ = cv2.Rodrigues(T_cb[:3, :3])
                e = _view_rms(pts[det.ids], det.points, rv, T_cb[:3, 3], cam.K, cam.dist)
                sq += e * e * det.count
                n += det.count
                views.append(ViewReport(v, view_names[v], detections[k][v].count, True, intr[k].dropped.get(v, 0), e))
            else:
                reason = intr[k].rejected.get(v) or det.message
                views.append(ViewReport(v, view_names[v], det.count, False, 0, None, reason))
        all_sq += sq
        all_n += n
        cov = _coverage([clean[k][v] for v in intr[k].used], sizes[k])
        if cov < options.coverage_warning:
            warnings.append(f"camera {cam.name}: the corners cover {100 * cov:.0f} % of the image, less than "
                            f"{100 * options.coverage_warning:.0f} %: add views with the board near the image's "
                            f"edges and corners")
        to_cam = cam.center_world - np.asarray(fixture.center)
        ob = math.degrees(math.acos(float(np.clip(fixture.normal_world @ to_cam / np.linalg.norm(to_cam), -1, 1))))
        if k in own:
            rot, pos = _pose_gap(_inv(own[k]), _inv(T_c))
            ref = ReferenceReport(True, "", detections[k][reference].count, views[reference].rms_px, ob, pos, rot)
        else:
            ref = ReferenceReport(False, ref_msgs[k][0], detections[k][reference].count, None, ob)
        std = intr[k].std
        cam_reports.append(CameraReport(
            cam.name, cam.width, cam.height, math.sqrt(sq / max(n, 1)), intr[k].rms, len(intr[k].used),
            tuple(views), cov, ref, (float(std[0]), float(std[1])), (float(std[2]), float(std[3]))))
    stereo_reports = []
    for (a, b), (rms, T_ba, n) in sorted(stereo.items()):
        T_final = _T_of(cameras[b]) @ _inv(_T_of(cameras[a]))
        rot_f, pos_f = _pose_gap(T_ba, T_final)
        if a in own and b in own:
            rot_r, pos_r = _pose_gap(T_ba, own[b] @ _inv(own[a]))
        else:
            rot_r = pos_r = None
        shared_views = sorted(set(used[a]) & set(used[b]))
        ep = _epipolar(cameras[a], cameras[b], [clean[a][v] for v in shared_views], [clean[b][v] for v in shared_views])
        stereo_reports.append(StereoReport(
            names[a], names[b], n, rms, 1e3 * float(np.linalg.norm(T_final[:3, 3])), rot_f, pos_f, rot_r, pos_r,
            *ep))
    report = CalibrationReport(
        board=board.to_dict(), fixture=fixture.to_dict(), reference_view=int(reference), reference_name=ref_name,
        rms_px=math.sqrt(all_sq / max(all_n, 1)), cameras=tuple(cam_reports), stereo=tuple(stereo_reports),
        warnings=tuple(warnings), bundle_adjusted=bool(options.bundle_adjust),
        options={k: getattr(options, k) for k in options.__dataclass_fields__})
    return tuple(cameras), report


def _epipolar(ca: Camera, cb: Camera, dets_a, dets_b) -> tuple[float, float]:
    """RMS and max symmetric distance of corresponding corners to their epipolar lines [px]."""
    T = _T_of(cb) @ _inv(_T_of(ca))
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(cb.K).T @ tx @ R @ np.linalg.inv(ca.K)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    d2 = []
    for da, db in zip(dets_a, dets_b):
        _, a, b = _shared(da, db)
        if not len(a):
            continue
        ua = cv2.undistortPoints(a.reshape(-1, 1, 2), ca.K, ca.dist, None, None, ca.K, crit).reshape(-1, 2)
        ub = cv2.undistortPoints(b.reshape(-1, 1, 2), cb.K, cb.dist, None, None, cb.K, crit).reshape(-1, 2)
        ha = np.column_stack([ua, np.ones(len(ua))])
        hb = np.column_stack([ub, np.ones(len(ub))])
        lb = ha @ F.T  # lines in b
        la = hb @ F  # lines in a
        db_ = np.abs(np.sum(hb * lb, axis=1)) / np.hypot(lb[:, 0], lb[:, 1])
        da_ = np.abs(np.sum(ha * la, axis=1)) / np.hypot(la[:, 0], la[:, 1])
        d2.append(np.concatenate([da_, db_]))
    if not d2:
        return float("nan"), float("nan")
    d = np.concatenate(d2)
    return float(np.sqrt(np.mean(d**2))), float(d.max())


def calibrate_cameras(
    images: Sequence[Sequence[np.ndarray]],
    board: Board,
    fixture: FixturePose = DEFAULT_FIXTURE,
    *,
    names: Sequence[str] | None = None,
    reference: int = 0,
    view_names: Sequence[str] | None = None,
    options: CalibrationOptions = CalibrationOptions(),
) -> tuple[tuple[Camera, ...], CalibrationReport]:
    """:func:`calibrate_from_detections` on ``images[k][v]`` (view ``v`` of camera ``k``,
    8-bit grey or colour), detecting the board with :func:`detect_board` first."""
    if not images or any(isinstance(v, np.ndarray) for v in images):
        raise InvalidRequest("images: expected one list of views per camera")
    n_view = len(images[0])
    if any(len(v) != n_view for v in images):
        raise InvalidRequest("images: every camera needs the same number of views")
    dets = [[detect_board(im, board) for im in views] for views in images]
    return calibrate_from_detections(dets, board, fixture, names=names, reference=reference,
                                     view_names=view_names, options=options)

