"""The calibration work a person does from the dashboard, composed: the camera calibration
session (:mod:`.camera_session`) and the model calibration run (:mod:`.model_calibration`).
One of the two at a time: a person holding a board in the workspace while the robot moves
through its calibration poses is what this rules out."""

from __future__ import annotations

from dataclasses import dataclass

from app.contracts.calibration import CameraSessionPublic, ModelCalibrationPublic

from .calibration import CalibrationService
from .camera_session import CameraCalibrationService, NotFound
from .hub import Hub
from .model_calibration import ModelCalibrationService
from .motion import MotionService
from .previews import PreviewService
from .settings import Settings


@dataclass
class CalibrationSessions:
    camera: CameraCalibrationService
    model: ModelCalibrationService

    @classmethod
    def build(cls, hub: Hub, motion: MotionService, previews: PreviewService, calibration: CalibrationService,
              settings: Settings, *, board_holder=None, estimators_unavailable: str | None = None,
              ) -> CalibrationSessions:
        """``board_holder``: the simulated setup's (:attr:`app.dashboard.setup.Setup.board_holder`)."""
        holder: dict = {}
        camera = CameraCalibrationService(
            hub, previews, calibration, report_path=settings.saved_calibration_path.with_suffix(".report.json"),
            holder=board_holder, busy_elsewhere=lambda: holder["model"].busy())
        model = ModelCalibrationService(
            hub, motion, previews, calibration, config_path=settings.saved_config_path,
            estimators_unavailable=estimators_unavailable, busy_elsewhere=camera.busy)
        holder["model"] = model
        return cls(camera, model)

    def under_way(self) -> tuple[CameraSessionPublic | None, ModelCalibrationPublic | None]:
        """The open camera session and the model calibration run, each None when there is none."""
        try:
            session = self.camera.current()
        except NotFound:
            session = None
        try:
            run = self.model.current()
        except NotFound:
            run = None
        return session, run

    def close(self) -> None:
        """Cancel what runs (before the motion service and the cameras close)."""
        self.model.close()
        self.camera.close()
