"""Calibration from the dashboard: a camera calibration session with a printed board, and a
model calibration run (the paper's IV-A step). Request bodies (strict) and what the server
sends (SI units; ``*_deg`` / ``*_mm`` fields are for people and sit beside the SI ones).

Every constraint of a request is in its schema (JSON Schema can say it), so a request the
schema accepts is one the server can carry out unless the present state refuses it (409).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, StrictBool, model_validator
from pydantic import Strict as StrictTypes

from .commands import CameraCalibration, _integral
from .common import Public, Strict, Vec3

# --- the board and its fixture ----------------------------------------------------------------

MAX_CORNERS = 13
"""Most inner corners per side: with at most 14 x 14 squares every dictionary offered has a
marker for each white square (98 of them)."""

DICTIONARIES = ("DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000", "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000",
                "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000",
                "DICT_ARUCO_ORIGINAL")
"""ArUco dictionaries of 100 markers or more (OpenCV's names)."""

Corners = Annotated[int, Field(ge=3, le=MAX_CORNERS), BeforeValidator(_integral), StrictTypes()]
Square = Annotated[float, Field(ge=0.005, le=0.2, allow_inf_nan=False, description="side of a square [m]")]
_ODD = [n for n in range(3, MAX_CORNERS + 1) if n % 2]
_EVEN = [n for n in range(3, MAX_CORNERS + 1) if not n % 2]


class CharucoSpec(Strict):
    """A ChArUco board (recommended): ``cols`` x ``rows`` inner corners, ``(cols + 1) x (rows + 1)``
    squares, ArUco markers in the white squares as ``cv2.aruco.CharucoBoard`` lays them out.
    The default is the project's printed board (docs/calibration.md): 9 x 6, 20 mm squares,
    15 mm markers of DICT_5X5_100."""

    type: Literal["charuco"]
    cols: Corners = 9
    rows: Corners = 6
    square_m: Square = 0.020
    marker_ratio: Annotated[float, Field(ge=0.3, le=0.9, allow_inf_nan=False)] = Field(
        0.75, description="side of a marker / side of a square (15 mm markers in 20 mm squares: 0.75)")
    dictionary: Literal[DICTIONARIES] = "DICT_5X5_100"  # type: ignore[valid-type]


class ChessboardSpec(Strict):
    """A chessboard of ``cols`` x ``rows`` inner corners printed with the top-left square black.
    The counts must differ in parity (9 x 6): a board of equal parities prints the same turned by
    180 deg and its frame would be ambiguous."""

    type: Literal["chessboard"]
    cols: Corners = 9
    rows: Corners = 6
    square_m: Square = 0.020

    @model_validator(mode="after")
    def _parity(self) -> ChessboardSpec:
        if self.cols % 2 == self.rows % 2:
            raise ValueError(f"a {self.cols} x {self.rows} chessboard prints the same when turned by 180 deg, so its "
                             "frame is ambiguous; use counts of different parity (e.g. 9 x 6) or a ChArUco board")
        return self

    model_config = {**Strict.model_config, "json_schema_extra": {"anyOf": [  # noqa: RUF012 - pydantic's config
        # the defaults are 9 (odd) x 6 (even): an even cols needs an odd rows given with it
        {"properties": {"cols": {"enum": _ODD}, "rows": {"enum": _EVEN}}},
        {"required": ["cols", "rows"], "properties": {"cols": {"enum": _EVEN}, "rows": {"enum": _ODD}}},
    ]}}


BoardSpec = Annotated[CharucoSpec | ChessboardSpec, Field(discriminator="type")]

Coordinate = Annotated[float, Field(ge=-0.5, le=0.5, allow_inf_nan=False)]
Angle = Annotated[float, Field(ge=-2 * math.pi, le=2 * math.pi, allow_inf_nan=False)]


class FixtureSpec(Strict):
    """Where the reference board stands (docs/calibration.md, "The reference fixture"): the
    centre of its squares and the direction its printed face looks to. Default: centre
    (0, 0, 80) mm, upright, facing +x (both default cameras see it at 45 deg)."""

    center_m: Annotated[list[Coordinate], Field(min_length=3, max_length=3)] = Field(
        default_factory=lambda: [0.0, 0.0, 0.080], description="[x, y, z] of the centre of the squares [m]")
    azimuth_rad: Angle = Field(0.0, description="direction the face looks to, from +x towards +y [rad]")
    tilt_rad: Angle = Field(0.0, description="face turned up [rad] (pi/2: lying flat, face up)")
    roll_rad: Angle = Field(0.0, description="board turned about its normal, clockwise seen from the front [rad]")


class CameraSessionCreate(Strict):
    """``POST /api/calibration/camera``: open a camera calibration session."""

    board: BoardSpec = Field(default_factory=lambda: CharucoSpec(type="charuco"),  # type: ignore[assignment]
                             description="the printed board (default: the project's ChArUco 9 x 6)")
    fixture: FixtureSpec = Field(default_factory=FixtureSpec)
    free_k3: StrictBool = Field(False, description="fit k3 too (wide-angle lenses only)")
    allow_unseen_reference: StrictBool = Field(
        False, description="place a camera that does not see the reference board through the views it shares "
                           "with the others (a warning in the report) instead of refusing")


# --- what the server sends about a camera session -----------------------------------------------


class BoardPublic(Public):
    type: Literal["charuco", "chessboard"]
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None
    label: str = ""


class FixturePublic(Public):
    center_m: Vec3
    rotation_vector: Vec3
    """Rodrigues vector of R_world_board [rad]."""
    R_world_board: list[Vec3]
    face_normal_world: Vec3
    """Outward normal of the printed face (towards its viewers)."""


class ViewCameraPublic(Public):
    """What one camera found in one view."""

    camera: str
    found: bool
    """The view is usable for this camera (enough corners)."""
    corners: int
    message: str
    """Why not, when not found."""
    preview_url: str
    """JPEG of the captured image with the corners drawn (green usable, red not; the origin ringed)."""


class CalibrationViewPublic(Public):
    id: int
    """Stable within the session (a removed view's id is not reused)."""
    name: str
    reference: bool
    """The board stood on its fixture (the view that places the world)."""
    captured_at: float
    cameras: list[ViewCameraPublic]


class ViewReportPublic(Public):
    view: int
    name: str
    corners: int
    used: bool
    corners_rejected: int
    rms_px: float | None
    reason: str


class ReferenceReportPublic(Public):
    seen: bool
    message: str
    corners: int
    rms_px: float | None
    obliquity_deg: float | None
    own_pose_position_mm: float | None
    own_pose_rotation_deg: float | None


class CameraReportPublic(Public):
    name: str
    width: int
    height: int
    rms_px: float
    intrinsic_rms_px: float
    views_used: int
    views: list[ViewReportPublic]
    coverage: float
    """Fraction of the image inside the convex hull of some used view's corners (warned under 0.5)."""
    reference: ReferenceReportPublic
    focal_std_px: list[float | None]
    principal_point_std_px: list[float | None]


class StereoReportPublic(Public):
    first: str
    second: str
    shared_views: int
    stereo_rms_px: float | None
    baseline_mm: float
    vs_final_rotation_deg: float | None
    vs_final_translation_mm: float | None
    vs_reference_rotation_deg: float | None
    vs_reference_translation_mm: float | None
    epipolar_rms_px: float | None
    epipolar_max_px: float | None


class CalibrationOptionsPublic(Public):
    fix_k3: bool
    min_views: int
    outlier_factor: float
    outlier_floor_px: float
    corner_floor_px: float
    coverage_warning: float
    require_reference: bool
    bundle_adjust: bool


class CameraCalibrationReport(Public):
    """The quality report of a camera calibration (``model.imaging.calibration.CalibrationReport``;
    docs/calibration.md, "The report")."""

    board: BoardPublic
    fixture: FixturePublic
    reference_view: int
    reference_name: str
    rms_px: float
    cameras: list[CameraReportPublic]
    stereo: list[StereoReportPublic]
    warnings: list[str]
    bundle_adjusted: bool
    options: CalibrationOptionsPublic


class CameraChangePublic(Public):
    """How a camera of the new calibration differs from the one in use."""

    camera: str
    focal_change_percent: float
    centre_moved_mm: float
    rotation_deg: float


class CameraSessionPublic(Public):
    """A camera calibration session: views, then a calibration and its report, then save or discard."""

    id: str
    status: Literal["open", "capturing", "calibrating", "calibrated", "saving", "saved", "discarded"]
    created_at: float
    board: BoardPublic
    fixture: FixturePublic
    free_k3: bool
    allow_unseen_reference: bool
    simulated_holder: bool
    """A simulated person holds the board for each capture (simulated robot); else a person does."""
    cameras: list[str]
    views: list[CalibrationViewPublic]
    min_views: int
    needs_reference: bool
    """No view shows the board on its fixture yet: the next capture is the reference view."""
    report: CameraCalibrationReport | None
    result: list[CameraCalibration] | None
    """The calibrated cameras (design.md section 5) once calibrated; saved only on confirmation."""
    changes: list[CameraChangePublic] | None
    error: str
    """Why the last capture or calibration failed ('' if it did not)."""
    message: str
    """What to do next, for people."""


# --- model calibration ---------------------------------------------------------------------------

MAX_MASS_G = 200.0
"""Largest known mass [g] (about 2 N: the simulated load's bound)."""
Mass = Annotated[float, Field(gt=0.0, le=MAX_MASS_G, allow_inf_nan=False, description="[g]")]


class CalibrationPose(Strict):
    """One pose of a model calibration run: captured unloaded, and with ``load`` also with the known mass hanging."""

    q_rad: Vec3
    load: StrictBool = False


def default_poses() -> list[CalibrationPose]:
    """The poses of ``trirod dataset make`` in the CLI's model calibration test: standstill and
    two poses near the workspace centre, the known mass at the last two."""
    return [CalibrationPose(q_rad=[math.radians(v) for v in q], load=load)
            for q, load in (((0.0, 0.0, 0.0), False), ((25.0, 5.0, 15.0), True), ((10.0, 30.0, 20.0), True))]


DEFAULT_HELD_OUT_RAD = [math.radians(v) for v in (35.0, 20.0, 10.0)]


class ModelCalibrationCreate(Strict):
    """``POST /api/calibration/model``: a run that moves the robot through ``poses`` (each path
    checked as a joint command is), captures each unloaded, hangs (simulated robot) or asks for
    (``hang = "ask"``, and always on a real robot) the known mass at the poses with ``load``,
    captures again, then fits the joint offsets, the rods' EI scale and (``refine_cameras``)
    the camera poses, and measures the joints error at ``held_out_rad`` (a pose not fitted)
    before and after. Nothing changes until ``POST /api/calibration/model/apply``."""

    poses: list[CalibrationPose] = Field(default_factory=default_poses, min_length=2, max_length=8)
    held_out_rad: Vec3 | None = Field(default_factory=lambda: list(DEFAULT_HELD_OUT_RAD),
                                      description="a pose not used by the fit, where the joint error is measured "
                                                  "before and after (null: none)")
    mass_g: Mass = 50.0
    hang: Literal["auto", "ask"] = Field(
        "auto", description="auto: the simulated robot hangs the mass itself (a real robot always asks); ask: wait "
                            "for POST /api/calibration/model/mass at each loaded pose")
    refine_cameras: StrictBool | None = Field(
        None, description="also fit the camera poses on the rods. null (default): only when the cameras in use are not "
                          "registered to the robot's frame by a board on the reference fixture (registered poses are "
                          "kept: refined on the rods they absorb the model's mismatch, and the sphere is then measured "
                          "0.2 to 0.3 mm off instead of 0.02 mm)")


class MassHung(Strict):
    """The person has hung the known mass (give the mass actually hung)."""

    action: Literal["hung"]
    mass_g: Mass


class MassRemoved(Strict):
    action: Literal["removed"]


MassConfirmation = Annotated[MassHung | MassRemoved, Field(discriminator="action")]


class MassRequest(Public):
    """What the run waits for from a person."""

    action: Literal["hang", "remove"]
    mass_g: float
    """The mass asked for [g] (hang) or hanging (remove)."""
    pose: int
    q_deg: Vec3


class CalibrationSample(Public):
    """One capture of a model calibration run."""

    pose: int
    """Index in the run's poses (-1: the held-out pose)."""
    q_rad: Vec3
    """Joints read from the servos at the capture [rad] (what the fit takes as known)."""
    q_deg: Vec3
    loaded: bool
    mass_g: float | None
    captured_at: float


class PoseResidual(Public):
    """Joints estimated from a pose's unloaded images, with the model in use (before) and the
    calibrated one (after), against the joints read from the servos."""

    pose: int
    held_out: bool
    q_deg: Vec3
    error_before_deg: Vec3
    error_after_deg: Vec3
    rms_px_before: float | None
    rms_px_after: float | None


class ModelCalibrationResult(Public):
    joint_offsets_rad: Vec3
    joint_offsets_deg: Vec3
    stiffness_scale: float
    stiffness_calibrated: bool
    """False without a loaded pose (EI scale unchanged)."""
    force_model_error: float
    """Relative force error left at the calibration loads."""
    fit_rms_px: float
    """RMS of the fit's edge residuals over the unloaded poses [px]."""
    camera_rotation_deg: list[Vec3]
    camera_translation_mm: list[Vec3]
    force_errors_n: list[Vec3]
    """Tared force minus the known load at each loaded pose, calibrated model [N]."""
    residuals: list[PoseResidual]
    joint_error_rms_deg_before: float
    """RMS over the fitted poses and joints of the joints error, model in use [deg]."""
    joint_error_rms_deg_after: float
    held_out_error_max_deg_before: float | None
    """Largest joint error at the held-out pose, model in use [deg] (None: no held-out pose)."""
    held_out_error_max_deg_after: float | None
    rms_px_before: float | None
    """Mean RMS [px] of the joints estimates at every pose, model in use."""
    rms_px_after: float | None
    fit_time_s: float
    refined_cameras: bool
    """Whether the camera poses were fitted too (else the registered ones are kept)."""
    cameras: list[CameraCalibration]


class ModelCalibrationPublic(Public):
    """A model calibration run: its progress, what it waits for, its result."""

    id: str
    status: Literal["running", "waiting", "fitted", "applied", "failed", "cancelled"]
    """waiting: for a person (``waiting_for``); fitted: the result waits for apply or discard."""
    phase: Literal["move", "settle", "capture", "hang", "unhang", "fit", "evaluate", "finished"]
    progress: float
    created_at: float
    simulated: bool
    hang: Literal["auto", "ask"]
    mass_g: float
    poses: list[CalibrationPose]
    held_out_rad: Vec3 | None
    samples: list[CalibrationSample]
    waiting_for: MassRequest | None
    result: ModelCalibrationResult | None
    error: str
    message: str


# --- the calibration in use ------------------------------------------------------------------------


class CamerasInUse(Public):
    """The camera calibration in use: where it comes from, how and when it was made, what quality
    it reached (from the calibration file's ``calibration`` entry)."""

    source: str
    """The file it was read from, or the nominal cameras' description."""
    kind: Literal["board", "refined", "nominal", "file"]
    """board: a calibration with a printed board on the reference fixture (the page's or
    ``trirod calibrate cameras``); refined: poses a model calibration refined on the rods;
    nominal: the simulated setup's nominal cameras; file: a file that does not say how it was made."""
    registered: bool
    """The poses are the robot frame's own (a board on the reference fixture placed them)."""
    made_at: float | None
    """When it was made [Unix s] (None: not recorded)."""
    file_saved_at: float | None
    """When its file was last written [Unix s] (None: no file)."""
    cameras: list[str]
    board: str
    """The board it was made with ('' if none recorded)."""
    rms_px: list[float | None] | None
    """Per camera, the board calibration's reprojection RMS [px] (None: not recorded)."""
    fit_rms_px: float | None
    """refined: the model calibration fit's edge RMS [px]."""
    run_id: str | None
    """refined: the model calibration run that refined the poses."""
    warnings: list[str]
    report: str | None
    """The full report's file name beside the calibration file."""


class ModelInUse(Public):
    """The robot model in use: where it comes from and, after a model calibration, when it was
    made and the residuals it reached (from the record saved beside the configuration)."""

    source: str
    calibrated: bool
    """Joint offsets or the EI scale differ from nominal."""
    made_at: float | None
    """When the model calibration was applied [Unix s] (None: nominal, or not recorded)."""
    file_saved_at: float | None
    run_id: str | None
    joint_offsets_deg: Vec3
    stiffness_scale: float
    stiffness_calibrated: bool | None
    """False: the run had no loaded pose (EI scale unchanged). None: not recorded."""
    mass_g: float | None
    fit_rms_px: float | None
    joint_error_rms_deg_before: float | None
    """The joints error RMS over the fitted poses with the model that was in use before [deg]."""
    joint_error_rms_deg_after: float | None
    held_out_error_max_deg_before: float | None
    held_out_error_max_deg_after: float | None
    refined_cameras: bool | None
    uncertainty: bool
    """The calibration's remaining model uncertainty is in use (the estimates' model covariance)."""


class CalibrationInUse(Public):
    cameras: CamerasInUse
    model: ModelInUse


class CalibrationOverview(Public):
    """``GET /api/calibration/overview``: the calibration in use, the open camera session and the
    model calibration run (null when none), in one answer that is never a 404 (the page's card
    polls it while open)."""

    in_use: CalibrationInUse
    camera_session: CameraSessionPublic | None
    model_run: ModelCalibrationPublic | None
