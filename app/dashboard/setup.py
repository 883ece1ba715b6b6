"""Composition: the robot, cameras, calibration and estimators a :class:`Settings` asks for.

Each piece comes from the package that owns it (``hardware`` for the robot and cameras,
``model.imaging.twin`` for the simulated images, ``model.estimation`` for the estimators). A piece
that cannot be had becomes an :class:`~app.dashboard.interfaces.Unavailable` with the reason (the
API then answers 503), except the robot: without a robot the server does not start.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from model import RobotConfig, load_config
from model.errors import ConfigError, TriRodError
from model.imaging.camera import Camera, default_cameras, load_camera_file
from model.imaging.views import check_cameras_see_robot

from .board_holder import SimulatedBoardHolder
from .devices import HardwareRobot, PreviewSource, RigCameras
from .interfaces import CameraSource, RobotDriver, Unavailable
from .settings import Settings

log = logging.getLogger("trirod.setup")


@dataclass
class Setup:
    config: RobotConfig
    config_source: str
    robot: RobotDriver
    cameras: CameraSource | Unavailable
    calibration: list[Camera]
    calibration_source: str
    estimators_unavailable: str | None
    description: str
    board_holder: Any = None
    """Simulated setup only: a simulated person who holds the printed board for the camera
    calibration's captures (:class:`~app.dashboard.board_holder.SimulatedBoardHolder`); None on a
    real robot, where a person holds it."""
    model_uncertainty: Any = None
    """What the saved model calibration left of the model's errors (:func:`load_model_uncertainty`)."""
    calibration_entry: dict | None = None
    """The calibration file's ``calibration`` entry (how the cameras were calibrated; with a
    fixture their poses are registered to the robot's frame: :func:`registered_to_robot`)."""
    model_record: dict | None = None
    """The saved model calibration's record (:func:`load_model_record`)."""
    truth: Any = None
    """Simulated setup only: ``() -> (q, force, moment) | None``, what the latest frames
    really show (recordings keep it to score estimates); None on a real robot."""
    replay: Any = None
    """A replay of a recording (:class:`app.dashboard.replay.Replay`): nothing commands a robot."""


def load_calibration(settings: Settings, fallback: list[Camera] | None,
                     config: RobotConfig) -> tuple[list[Camera], str, dict | None]:
    """Calibration file flag, else the one saved by ``PUT /api/calibration``, else ``fallback``:
    the cameras, where they come from, and the file's ``calibration`` entry (None: none).
    Every camera of a file must see the robot (:func:`check_cameras_see_robot`)."""
    if settings.calibration_file is not None:
        cams, extra = load_camera_file(settings.calibration_file)
        try:
            check_cameras_see_robot(cams, config)
        except ConfigError as exc:
            raise ConfigError(f"--calibration {settings.calibration_file}: {exc}") from None
        return cams, str(settings.calibration_file), _entry(extra)
    saved = settings.saved_calibration_path
    if saved.is_file():
        try:
            cams, extra = load_camera_file(saved)
            check_cameras_see_robot(cams, config)
        except ConfigError as exc:
            raise ConfigError(f"the calibration saved in the data directory is unusable ({exc}); "
                              "move it away or pass --calibration FILE") from None
        return cams, str(saved), _entry(extra)
    if fallback is None:
        raise ConfigError("--camera needs --calibration FILE (the cameras' calibration JSON, design.md section 5)")
    return fallback, "nominal cameras of the simulated setup (model.imaging.camera.default_cameras)", None


def _entry(extra: dict) -> dict | None:
    return extra["calibration"] if isinstance(extra.get("calibration"), dict) else None


def check_store(settings: Settings) -> None:
    """The run store opens (a ``TriRodError`` naming the file if not): checked before the server starts."""
    from .store import RunStore

    RunStore(settings.db_path).close()


def load_robot_config(settings: Settings) -> tuple[RobotConfig, str]:
    """Config file flag, else the one a confirmed model calibration saved in the data
    directory, else the design.md defaults."""
    if settings.config_file is None and settings.saved_config_path.is_file():
        saved = settings.saved_config_path
        try:
            return load_config(saved), str(saved)
        except ConfigError as exc:
            raise ConfigError(f"the robot configuration saved in the data directory is unusable ({exc}); "
                              "move it away or pass --config FILE") from None
    return load_config(settings.config_file), _config_source(settings)


def build_setup(settings: Settings) -> Setup:
    config, _ = load_robot_config(settings)
    setup = _simulated(settings, config) if settings.simulated else _real(settings, config)
    return replace(setup, model_uncertainty=load_model_uncertainty(settings, len(setup.calibration)),
                   model_record=load_model_record(settings))


def load_model_record(settings: Settings) -> dict | None:
    """The record a confirmed model calibration saved beside its configuration (when it was made,
    by which run, the residuals it reached) when that configuration is the one in use (no
    ``--config`` flag); else None. An unreadable record is ignored with a warning: it only
    tells people about the calibration."""
    path = settings.saved_model_record_path
    if settings.config_file is not None or not settings.saved_config_path.is_file() or not path.is_file():
        return None
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        log.warning("ignoring the saved model calibration record %s (%s)", path, exc)
        return None
    return record if isinstance(record, dict) else None


def load_model_uncertainty(settings: Settings, n_cameras: int) -> Any:
    """The uncertainty a confirmed model calibration saved beside its configuration, when that
    configuration and those cameras are the ones in use (no ``--config`` / ``--calibration``
    flag); else None (the estimates assume the design spread). An unreadable file is ignored
    with a warning: it only widens the covariances."""
    path = settings.saved_uncertainty_path
    if settings.config_file is not None or settings.calibration_file is not None or not path.is_file():
        return None
    from model.estimation import uncertainty_from_dict

    try:
        return uncertainty_from_dict(json.loads(path.read_text(encoding="utf-8")), n_cameras)
    except (OSError, ValueError, TriRodError) as exc:
        log.warning("ignoring the saved model uncertainty %s (%s): estimates assume the design spread", path, exc)
        return None


def _config_source(settings: Settings) -> str:
    if settings.config_file is None and settings.saved_config_path.is_file():
        return str(settings.saved_config_path)
    return "design.md defaults" if settings.config_file is None else str(settings.config_file)


def _simulated(settings: Settings, config: RobotConfig) -> Setup:
    from hardware import make_simulated_robot

    robot = make_simulated_robot(config, twin_seed=settings.twin_seed, scene=settings.twin_scene)
    world = robot.simulator
    world.set_load(settings.sim_force)
    preview = PreviewSource(settings.twin_seed, config, lambda: (world.true_q(), world.external_force()),
                            process=settings.preview_process,
                            light=world.lab_light if settings.twin_scene == "lab" else None)
    calibration, source, entry = load_calibration(settings, default_cameras(), config)
    return Setup(
        config=config,
        config_source=_config_source(settings),
        robot=HardwareRobot(robot, "simulated XM430-W210 x3 (hardware.make_simulated_robot)"),
        cameras=RigCameras(robot, preview=preview),
        calibration=calibration,
        calibration_source=source,
        calibration_entry=entry,
        estimators_unavailable=estimators_unavailable(),
        description=f"simulated robot and the twin's cameras (seed {settings.twin_seed}"
                    + (", a lab's room and light)" if settings.twin_scene == "lab" else ")"),
        board_holder=SimulatedBoardHolder(world, seed=settings.twin_seed),
        truth=world.last_exposure,
    )


def _real(settings: Settings, config: RobotConfig) -> Setup:
    from hardware import OpenCVCamera, open_robot

    calibration, source, entry = load_calibration(settings, None if settings.camera_devices else default_cameras(), config)
    cams = []
    for i, dev in enumerate(settings.camera_devices):
        name = calibration[i].name if i < len(calibration) else f"camera{i}"
        cams.append(OpenCVCamera(int(dev) if dev.isdigit() else dev, name))
    if cams and len(cams) != len(calibration):
        raise ConfigError(f"{len(cams)} cameras given but the calibration has {len(calibration)}")
    robot = _open_robot_retrying(open_robot, settings.serial_port, config, cams)
    cameras: CameraSource | Unavailable = (
        RigCameras(robot) if cams else Unavailable("cameras", "no --camera given")
    )
    return Setup(
        config=config,
        config_source=_config_source(settings),
        robot=HardwareRobot(robot, f"XM430-W210 x3 on {settings.serial_port}"),
        cameras=cameras,
        calibration=calibration,
        calibration_source=source,
        calibration_entry=entry,
        estimators_unavailable=estimators_unavailable(),
        description=f"real robot on {settings.serial_port}, {len(cams)} cameras",
    )


START_ATTEMPTS = 3


def _open_robot_retrying(open_robot, port: str, config: RobotConfig, cams):
    """The servos' start-up sequence (ping, limits, torque) again after a failed transaction:
    a bus that loses the odd packet must not keep the server from starting."""
    from hardware.errors import CommError

    for attempt in range(1, START_ATTEMPTS + 1):
        try:
            return open_robot(port, config=config, cameras=cams or None)
        except CommError as exc:
            if attempt == START_ATTEMPTS:
                raise CommError(f"the servos on {port} did not complete their start-up in {START_ATTEMPTS} "
                                f"attempts: {exc}") from None
            log.warning("servo start-up failed (%s); trying again", exc)
    raise AssertionError("unreachable")


def estimators_unavailable() -> str | None:
    """Why the estimators cannot be used (None: they can)."""
    try:
        import model.estimation  # noqa: F401
    except ImportError as exc:
        return str(Unavailable("estimators", f"model.estimation cannot be imported ({exc})"))
    return None
