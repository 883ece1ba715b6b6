from __future__ import annotations

from fastapi import APIRouter, Request

from app.contracts.calibration import CalibrationOverview
from app.contracts.commands import CalibrationPublic, CalibrationUpdate
from model.imaging.camera import cameras_to_dict

from ...calibration_in_use import calibration_in_use
from ...motion import Refused
from ..deps import HubDep, TokenDep
from ._calibration_common import SessionsDep
from ._common import errors, refused_to_http

router = APIRouter(prefix="/api/calibration", tags=["calibration"])


def _public(setup) -> CalibrationPublic:
    data = {"cameras": cameras_to_dict(list(setup.cameras))["cameras"], "source": setup.calibration_source,
            "registered": setup.cameras_registered}
    return CalibrationPublic.model_validate(data, strict=False)


@router.get("", response_model=CalibrationPublic)
def get_calibration(hub: HubDep) -> CalibrationPublic:
    """The camera calibration in use (design.md section 5: K, dist, rvec, tvec per camera)."""
    return _public(hub.setup)


@router.get("/overview", response_model=CalibrationOverview)
def get_overview(hub: HubDep, sessions: SessionsDep) -> CalibrationOverview:
    """The calibration in use (cameras: how and when they were calibrated, the reprojection RMS,
    registered or not; the model: nominal or calibrated, when, by which run, the joints error
    before and after), with the open camera calibration session and the model calibration run,
    each null when there is none (never a 404: the page polls this while its card is open)."""
    session, run = sessions.under_way()
    return CalibrationOverview(in_use=calibration_in_use(hub.setup), camera_session=session, model_run=run)


@router.put("", response_model=CalibrationPublic,
            responses=errors(401, 409, 413, 422, e409="the calibration does not fit the live cameras (their number, "
                                                      "their frame size)"))
def put_calibration(body: CalibrationUpdate, request: Request, _auth: TokenDep) -> CalibrationPublic:
    """Replace the camera calibration: checked against the live cameras (as many cameras, each
    of its frame size), then saved in the data directory and used from now on by the
    overlay, the scene and the estimators. A refused calibration changes nothing."""
    try:
        setup = request.app.state.calibration.set_cameras(body.as_file())
    except Refused as exc:
        raise refused_to_http(exc) from None
    return _public(setup)
