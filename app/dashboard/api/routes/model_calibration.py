"""Model calibration from the dashboard (the paper's IV-A step): joint offsets, EI scale, camera poses."""

from __future__ import annotations

from fastapi import APIRouter, status

from app.contracts.calibration import (
    MassConfirmation,
    ModelCalibrationCreate,
    ModelCalibrationPublic,
)

from ..deps import CommandsRobotDep, TokenDep
from ._calibration_common import SessionsDep, call
from ._common import errors

router = APIRouter(prefix="/api/calibration/model", tags=["calibration"])

NO_RUN = "no model calibration run"


@router.post("", response_model=ModelCalibrationPublic, status_code=status.HTTP_201_CREATED,
             responses=errors(401, 409, 413, 422, 503,
                              e409="a pose outside the joint box, the robot stopped, a run or a camera calibration "
                                   "session under way, a load hanging on the simulated sphere (hang = ask), a replay",
                              e503="no cameras or no estimators"))
def start_run(body: ModelCalibrationCreate, sessions: SessionsDep, _auth: TokenDep,
              _robot: CommandsRobotDep) -> ModelCalibrationPublic:
    """Start a model calibration run: the robot moves through the poses (each move checked as a
    joint command is; the run fails with the reason if one is refused), captures each unloaded,
    hangs the known mass at the poses with ``load`` (the simulated robot itself; a real robot,
    or ``hang = "ask"``, waits for POST /api/calibration/model/mass), then fits the joint
    offsets, the EI scale and the camera poses and estimates the joints at every pose and at the
    held-out one with the model in use and the calibrated one. Follow it with GET; nothing
    changes until POST /api/calibration/model/apply."""
    return call(sessions.model.start, body)


@router.get("/plan", response_model=ModelCalibrationCreate)
def default_plan() -> ModelCalibrationCreate:
    """The default run: the poses the robot will be moved through (and at which the mass hangs),
    the held-out pose, the mass. The page shows them and asks before it POSTs them; send this
    body (changed or not) to POST /api/calibration/model. Moves nothing."""
    return ModelCalibrationCreate()


@router.get("", response_model=ModelCalibrationPublic, responses=errors(404, e404=NO_RUN))
def get_run(sessions: SessionsDep) -> ModelCalibrationPublic:
    """The run: phase and progress, what it waits for, its samples, and once fitted the result
    (offsets, EI scale, camera corrections, residuals before and after)."""
    return call(sessions.model.current)


@router.post("/mass", response_model=ModelCalibrationPublic,
             responses=errors(401, 404, 409, 413, 422, e404=NO_RUN, e409="the run does not wait for this"))
def confirm_mass(body: MassConfirmation, sessions: SessionsDep, _auth: TokenDep) -> ModelCalibrationPublic:
    """Tell a waiting run the mass hangs (``{"action": "hung", "mass_g": 50}``, the mass actually
    hung) or was removed (``{"action": "removed"}``)."""
    return call(sessions.model.confirm, body)


@router.post("/apply", response_model=ModelCalibrationPublic,
             responses=errors(401, 404, 409, 422, e404=NO_RUN,
                              e409="not fitted, or the calibration in use changed since the run started"))
def apply_result(sessions: SessionsDep, _auth: TokenDep) -> ModelCalibrationPublic:
    """Use the fitted result from now on: the robot configuration (joint offsets, EI scale) goes to
    the motion service and the estimators, the refined cameras replace the camera calibration;
    both are saved in the data directory (``robot.toml``, ``calibration.json``). The state's
    ``robot.calibrated`` turns true."""
    return call(sessions.model.apply)


@router.delete("", response_model=ModelCalibrationPublic, responses=errors(401, 404, e404=NO_RUN))
def discard_run(sessions: SessionsDep, _auth: TokenDep) -> ModelCalibrationPublic:
    """Cancel the run (at its next step) or discard its result: nothing changes."""
    return call(sessions.model.discard)
