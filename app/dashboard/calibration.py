"""The calibration service: the camera calibration and the robot model in use, and their changes.

It owns the :class:`SetupPart` on the hub. A new camera calibration is checked against the
live cameras (as many, each of its frame size) before it is saved in the data directory
and used by the overlays, the scene and the estimators.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import replace
from pathlib import Path

from model import RobotConfig, save_config
from model.errors import ConfigError
from model.estimation.uncertainty import uncertainty_to_dict
from model.imaging.camera import cameras_from_dict, cameras_to_dict
from model.imaging.views import check_cameras_see_robot

from .hub import Hub
from .motion import Refused
from .parts import SetupPart
from .previews import PreviewService
from .settings import model_record_path, uncertainty_path

log = logging.getLogger("trirod.calibration")


def check_against_cameras(cameras: list[dict], count: int, size: tuple[int, int] | None) -> None:
    """:class:`Refused` (a conflict with the setup) unless the calibration fits the live cameras."""
    if count and len(cameras) != count:
        raise Refused(f"the calibration has {len(cameras)} cameras, the setup has {count}")
    if size is not None:
        w, h = size
        for i, cam in enumerate(cameras):
            if (cam["width"], cam["height"]) != (w, h):
                raise Refused(f"cameras[{i}] ({cam['name']}): {cam['width']} x {cam['height']} px, but the live "
                              f"frames are {w} x {h} px")


def _file_dict(cams: list, data: dict) -> dict:
    """The saved calibration file: the validated cameras and ``data``'s ``calibration`` entry
    (how they were calibrated, e.g. the board's fixture: :func:`registered_to_robot`)."""
    extra = {"calibration": data["calibration"]} if isinstance(data.get("calibration"), dict) else {}
    return cameras_to_dict(cams, **extra)


class CalibrationService:
    """Swaps the camera calibration (and, after a model calibration, the robot configuration)."""

    def __init__(self, hub: Hub, previews: PreviewService, saved_path: Path,
                 uncertainty_path: Path | None = None) -> None:
        self.hub = hub
        self.previews = previews
        self.saved_path = Path(saved_path)
        self.uncertainty_path = Path(uncertainty_path) if uncertainty_path is not None else \
            self.saved_path.with_name("robot.uncertainty.json")
        """The saved model calibration's uncertainty (removed when the cameras are calibrated again)."""
        self._lock = threading.Lock()

    def _checked(self, data: dict, config: RobotConfig | None = None) -> list:
        """The cameras of ``data``, checked against the live cameras and against the robot
        (``config``, default the one in use): every camera must see it. :class:`Refused`."""
        check_against_cameras(data["cameras"], self.previews.count, self.previews.frame_size)
        try:
            cams = cameras_from_dict(data)
        except ConfigError as exc:
            raise Refused(str(exc), kind="invalid") from None
        try:
            check_cameras_see_robot(cams, config if config is not None else self.hub.setup.config)
        except ConfigError as exc:
            raise Refused(str(exc)) from None
        return cams

    def set_cameras(self, data: dict) -> SetupPart:
        """Validate ``{"cameras": [...]}`` (design.md section 5) against the live cameras, save it
        atomically in the data directory, use it from now on. :class:`Refused` changes nothing."""
        cams = self._checked(data)
        with self._lock:
            self.saved_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.saved_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(_file_dict(cams, data), indent=2) + "\n", encoding="utf-8")
            tmp.replace(self.saved_path)
            setup = self.hub.setup
            # a model calibration's uncertainty was of the cameras it refined: no longer in use
            self.uncertainty_path.unlink(missing_ok=True)
            part = replace(setup, cameras=tuple(cams), calibration_source=str(self.saved_path),
                           version=setup.version + 1, model_uncertainty=None,
                           calibration_entry=_file_dict(cams, data).get("calibration"))
            self.hub.publish(part)
        log.info("camera calibration replaced (%s)", self.saved_path)
        self.previews.refresh()
        return part

    def set_model(self, config: RobotConfig, data: dict, config_path: Path, uncertainty=None,
                  record: dict | None = None) -> SetupPart:
        """After a confirmed model calibration: the calibrated robot configuration (saved as TOML
        at ``config_path``) and cameras (``{"cameras": [...]}``, checked against the live ones,
        saved as the camera calibration) in use from now on, with ``uncertainty`` (what the
        calibration left of the model's errors, :class:`model.estimation.ModelUncertainty`,
        saved beside the configuration; None removes it) and ``record`` (when and how well it
        was made, saved beside it too; None removes it); the files are written atomically.
        The caller has given the configuration to the motion service first. :class:`Refused`
        changes nothing."""
        cams = self._checked(data, config)
        config_path = Path(config_path)
        with self._lock:
            config_path.parent.mkdir(parents=True, exist_ok=True)
            self.saved_path.parent.mkdir(parents=True, exist_ok=True)
            tmp_config = config_path.with_suffix(".toml.tmp")
            tmp_cams = self.saved_path.with_suffix(".json.tmp")
            save_config(config, tmp_config)
            tmp_cams.write_text(json.dumps(_file_dict(cams, data), indent=2) + "\n", encoding="utf-8")
            u_path = uncertainty_path(config_path)
            r_path = model_record_path(config_path)
            if uncertainty is not None:
                tmp_u = u_path.with_suffix(".json.tmp")
                tmp_u.write_text(json.dumps(uncertainty_to_dict(uncertainty)) + "\n", encoding="utf-8")
            if record is not None:
                tmp_r = r_path.with_suffix(".json.tmp")
                tmp_r.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
            tmp_config.replace(config_path)
            tmp_cams.replace(self.saved_path)
            if uncertainty is not None:
                tmp_u.replace(u_path)
            else:
                u_path.unlink(missing_ok=True)
            if record is not None:
                tmp_r.replace(r_path)
            else:
                r_path.unlink(missing_ok=True)
            self.uncertainty_path = u_path
            setup = self.hub.setup
            part = replace(setup, config=config, config_source=str(config_path), calibrated=config.calibrated,
                           cameras=tuple(cams), calibration_source=str(self.saved_path), version=setup.version + 1,
                           model_uncertainty=uncertainty, model_record=record,
                           calibration_entry=_file_dict(cams, data).get("calibration"))
            self.hub.publish(part)
        log.info("robot configuration and cameras replaced by a model calibration (%s, %s)", config_path,
                 self.saved_path)
        self.previews.refresh()
        return part
