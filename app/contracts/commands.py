"""Request bodies of the REST API and their small answers (SI units; ``*_deg`` for people)."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, StrictStr, field_validator, model_validator
from pydantic import Strict as StrictTypes

from .common import Public, Strict, Vec3
from .common import integral as _integral

MAX_SIM_FORCE_N = 2.0


class JointsCommand(Strict):
    """A joint goal, in radians or in degrees (exactly one of the two)."""

    # absent means not given; null is not a value (the schema's oneOf says exactly one is present)
    q_rad: Vec3 = Field(None, description="[q1, q2, q3] in rad")  # type: ignore[assignment]
    q_deg: Vec3 = Field(None, description="[q1, q2, q3] in deg")  # type: ignore[assignment]

    @model_validator(mode="after")
    def _one_of(self) -> JointsCommand:
        if (self.q_rad is None) == (self.q_deg is None):
            raise ValueError("give exactly one of q_rad or q_deg")
        return self

    def radians(self) -> list[float]:
        if self.q_rad is not None:
            return list(self.q_rad)
        return [math.radians(v) for v in self.q_deg or ()]

    model_config = {**Strict.model_config, "json_schema_extra": {
        "oneOf": [{"required": ["q_rad"]}, {"required": ["q_deg"]}]}}


class JointsAccepted(Public):
    accepted: bool = True
    q_rad: Vec3
    q_deg: Vec3
    max_joint_speed_rad_s: float


class StopRequest(Strict):
    reason: StrictStr = Field("emergency stop (API)", min_length=1, max_length=200)


class StopPublic(Public):
    stopped: bool
    reason: str


ForceComponent = Annotated[float, Field(ge=-MAX_SIM_FORCE_N, le=MAX_SIM_FORCE_N, allow_inf_nan=False)]
Force = Annotated[list[ForceComponent], Field(min_length=3, max_length=3, description=(
    f"[fx, fy, fz] in N, each within +-{MAX_SIM_FORCE_N:g} N (the rods' safe region ends well before)"))]


class SimulationLoad(Strict):
    """External force on the simulated sphere [N] (e.g. a hanging mass: (0, 0, -m g))."""

    force_n: Force


Coordinate = Annotated[float, Field(ge=-0.5, le=0.5, allow_inf_nan=False)]
_Normal = Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]


class SimulationWall(Strict):
    """A spring wall in the simulated world (``model.mechanics.contact.SpringWall``): the sphere's
    centre beyond the plane by ``d`` feels ``stiffness_n_m * d`` along ``normal``."""

    point_m: Annotated[list[Coordinate], Field(min_length=3, max_length=3,
                                               description="a point of the wall's surface [m]")]
    normal: Annotated[list[_Normal], Field(min_length=3, max_length=3,
                                           description="out of the wall, towards the free side (any length but "
                                                       "zero; normalised)",
                                           json_schema_extra={"not": {"items": {"const": 0}}})]
    stiffness_n_m: Annotated[float, Field(gt=0.0, le=20000.0, allow_inf_nan=False)] = Field(
        ..., description="[N/m] (the sphere's own lateral stiffness is about 280 N/m)")

    @field_validator("normal")
    @classmethod
    def _not_zero(cls, v: list[float]) -> list[float]:
        if not any(v):
            raise ValueError("the normal must not be the zero vector")
        return v


class SimulationPublic(Public):
    simulated: bool
    force_n: Vec3 | None
    """The true external force on the simulated sphere [N]: the load plus the wall's push."""
    load_n: Vec3 | None = None
    """The load set by ``PUT /api/simulation/load`` [N]."""
    wall: SimulationWall | None = None


_Zero = Annotated[float, StrictTypes(), Field(ge=0.0, le=0.0)]
_One = Annotated[float, StrictTypes(), Field(ge=1.0, le=1.0)]
_Focal = Annotated[float, StrictTypes(), Field(ge=1.0, le=1e6, allow_inf_nan=False)]
_Centre = Annotated[float, StrictTypes(), Field(ge=-1e5, le=1e5, allow_inf_nan=False)]


def _row(*items):  # a JSON array of fixed positions (a tuple; lax only in accepting a list for it)
    return Annotated[tuple[items], StrictTypes(False)]  # type: ignore[valid-type]


CameraMatrix = Annotated[tuple[_row(_Focal, _Zero, _Centre), _row(_Zero, _Focal, _Centre),  # type: ignore[valid-type]
                               _row(_Zero, _Zero, _One)], StrictTypes(False)]
"""[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy >= 1 px (no skew), as OpenCV's K."""
_Coefficient = Annotated[float, StrictTypes(), Field(ge=-1e3, le=1e3, allow_inf_nan=False)]
Distortion = Annotated[list[_Coefficient], Field(min_length=4, max_length=8, json_schema_extra={
    "description": "OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]): 4, 5 or 8 of them",
    "oneOf": [{"minItems": 4, "maxItems": 5}, {"minItems": 8, "maxItems": 8}]})]


Pixels = Annotated[int, Field(ge=16, le=20000), BeforeValidator(_integral), StrictTypes()]


class CameraCalibration(Strict):
    """One camera of the calibration file (design.md section 5, OpenCV conventions, metres)."""

    name: StrictStr = Field(..., min_length=1, max_length=64)
    width: Pixels
    height: Pixels
    K: CameraMatrix
    dist: Distortion
    rvec: Vec3
    tvec: Vec3


    @field_validator("dist")
    @classmethod
    def _distortion_lengths(cls, v: list[float]) -> list[float]:
        if len(v) not in (4, 5, 8):
            raise ValueError("4, 5 or 8 distortion coefficients")
        return v


class CalibrationUpdate(Strict):
    """``PUT /api/calibration``: as many cameras as the setup has, each of its live size."""

    cameras: list[CameraCalibration] = Field(..., min_length=1, max_length=8)
    calibration: dict[str, Any] | None = Field(
        None, description="how the cameras were calibrated, as `trirod calibrate cameras` writes it (board, fixture, "
                          "rms_px, ...): with a `fixture` the poses count as registered to the robot's frame by a "
                          "board on the reference fixture, and a model calibration keeps them")

    def as_file(self) -> dict[str, Any]:
        cams = {"cameras": [{**c.model_dump(), "K": [list(row) for row in c.K]} for c in self.cameras]}
        return cams if self.calibration is None else {**cams, "calibration": self.calibration}


class CalibrationPublic(Public):
    """The camera calibration in use, and where it came from."""

    cameras: list[CameraCalibration]
    source: str
    registered: bool
    """The poses come from a board on the reference fixture (the robot frame's own, kept by a
    model calibration); false: nominal poses, or poses refined on the rods."""


class CameraPublic(Public):
    index: int
    name: str
    width: int
    height: int
    frame_url: str


class CamerasPublic(Public):
    data: list[CameraPublic]
    count: int
    preview_size: list[int] | None
    unavailable: str | None


class HealthPublic(Public):
    status: Literal["ok"]
    version: str
    setup: str
    robot: str
    cameras: str
    estimators: str
    auth_required: bool
    """State-changing requests need the token."""
    read_requires_token: bool
    """Reads (state, streams, cameras, 3-D view) need the token too."""
    data_dir: str | None
    """The server's data directory; null for a caller without the token when one is needed."""
    view: str
    """The 3-D view: 'at /viser/' or why not."""
    replay: str | None = None
    """The recording this server replays (``trirod replay``: nothing commands a robot); null: live."""


class FieldError(Public):
    loc: list[str | int]
    msg: str
    type: str


class ErrorPublic(Public):
    """Every error answer: ``detail`` is one sentence a person can read; ``errors`` lists the
    fields at fault (422 only)."""

    detail: str
    errors: list[FieldError] = Field(default_factory=list)
    nearest_m: Vec3 | None = Field(None, description="a point the sphere cannot reach (PUT /api/platform): the "
                                                     "nearest it can, world frame [m]; send it to go there")




class PlatformCommand(Strict):
    """``PUT /api/platform``: put the sphere's centre at a point (world frame, metres)."""

    target_m: Annotated[list[Coordinate], Field(min_length=3, max_length=3,
                                                description="[x, y, z] in m, each within 0.5 m of the origin")]
    path: Literal["line", "joints"] = Field(
        "line", description="line: the centre moves on the straight line to the target, every 0.5 mm step inside "
                            "the safe region; joints: to the target's joints on the straight joint path")
    force_n: Force = Field(None, description="external force to solve the inverse kinematics under [N] "  # type: ignore[assignment]
                                             "(default: none; the model's own weight is always there)")


class PlatformAccepted(Public):
    accepted: bool = True
    target_m: Vec3
    q_rad: Vec3
    """The joints the robot moves to [rad]."""
    q_deg: Vec3
    waypoints: int
    """Joint waypoints of the path (1 for a joint-space move)."""
    model_position_m: Vec3
    """Where the model puts the centre at those joints [m] (the target, within 1 um)."""


class PositionCreate(Strict):
    """``POST /api/platform/corrected``: put the real sphere at a point, measured by the cameras."""

    target_m: Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
    tolerance_m: float = Field(0.05e-3, ge=0.01e-3, le=5e-3, description="stop once within this of the target [m]")
    max_corrections: Annotated[int, Field(ge=0, le=6), BeforeValidator(_integral), StrictTypes()] = Field(
        3, description="corrective moves after the open-loop one")
    force_n: Force = Field(None, description="external force to solve the inverse kinematics under [N]")  # type: ignore[assignment]
